//! The virtual-joystick baseline, the study's comparison condition: a movement stick drives a
//! clip-playing locomotion blend space, as in a game engine, beside MotionNet.
//!
//! # Layout
//! - [`clips`]: the clip file (`models/joystick-clips.json.gz`): one looped gait cycle per kind
//!   on MotionNet's skeleton, typed and versioned, and `baseline build`, which cuts them out of
//!   the motion capture.
//! - [`player`]: [`ClipSource`], the [`MotionSource`](crate::serve::MotionSource) that blends
//!   them by the stick with phase-matched crossfades and clip root motion.

pub mod clips;
pub mod player;

pub use clips::{ClipKind, ClipSet, DEFAULT_CLIPS, LoopClip};
pub use player::{ClipSource, ClipState};
