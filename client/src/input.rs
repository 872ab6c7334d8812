//! What one frame of finger walking amounts to: the stance feet in the avatar's frame and the
//! facing target. TouchWalker-UI produces it, the protocol client sends it.

use glam::Vec2;

/// One frame of finger input, in the avatar's current frame (x = the avatar's left, z = its
/// front, metres; see [`touchwalker_motion::avatar`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FeetInput {
    /// Avatar-local ground position of each stance foot `[left, right]`; `None` while it swings.
    pub feet: [Option<Vec2>; 2],
    /// Wanted heading relative to the current one (rad, positive = left); `None` keeps it.
    pub turn_rad: Option<f32>,
}

impl FeetInput {
    /// No finger down and no turn: both feet swing.
    pub const NONE: Self = Self { feet: [None, None], turn_rad: None };
}
