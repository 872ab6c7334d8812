//! TouchWalker-UI: the paper's foot-assignment rules over the touch region, and the facing
//! joystick's deflection. It owns the touch state of one screen and turns it into a [`FeetInput`]
//! per frame; the region's mapping and the joystick's curve are the motion core's
//! ([`touchwalker_motion::touch`], re-exported here).
//!
//! Touch positions are in normalised region coordinates: `(0, 0)` is the region's bottom-left
//! corner, `(1, 1)` its top-right, y grows upwards and "up" on screen is the avatar's front. The
//! browser converts pixels to these.

use glam::Vec2;

use crate::input::FeetInput;
pub use touchwalker_motion::touch::{FacingJoystick, LINEAR_SHARE, MAX_TURN_RATE_RAD_PER_S, TouchFrame, TouchRegion};

/// Feet are indexed `[left, right]` everywhere.
const LEFT: usize = 0;
const RIGHT: usize = 1;

/// One touch point assigned to a foot.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FootTouch {
    /// The browser's touch identifier.
    pub id: u32,
    /// Where the finger is, in region coordinates (clamped into the region).
    pub region_pos: Vec2,
}

/// The paper's foot-assignment rules, applied to touch events.
///
/// - The first touch in the left half of the region is the left foot, in the right half the right
///   foot (a touch exactly on the midline counts as right).
/// - A touch that lands while one foot is assigned is the other foot, whichever half it is in.
/// - An assignment lasts until that finger lifts: a finger sliding across the midline keeps its
///   foot. A foot finger that slides out of the region keeps its foot at the nearest edge point.
/// - With one finger down the other foot swings; with none, both do.
/// - A third simultaneous touch is ignored for its whole life (it does not take over a foot when
///   one of the others lifts), and so is a touch that lands outside the region.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FootAssigner {
    feet: [Option<FootTouch>; 2],
    ignored: Vec<u32>,
}

impl FootAssigner {
    /// A finger lands at `region_pos`. A known id is treated as a move.
    pub fn touch_down(&mut self, id: u32, region_pos: Vec2) {
        if self.is_known(id) {
            self.touch_move(id, region_pos);
            return;
        }
        // Region coordinates are `[0, 1]²` whatever the region's size.
        let in_region = TouchRegion::default().contains(region_pos);
        let foot = match self.feet {
            _ if !in_region => None,
            [None, None] => Some(if region_pos.x < 0.5 { LEFT } else { RIGHT }),
            [Some(_), None] => Some(RIGHT),
            [None, Some(_)] => Some(LEFT),
            [Some(_), Some(_)] => None,
        };
        match foot {
            Some(foot) => self.feet[foot] = Some(FootTouch { id, region_pos }),
            None => self.ignored.push(id),
        }
    }

    /// A finger moves; unknown and ignored touches change nothing.
    pub fn touch_move(&mut self, id: u32, region_pos: Vec2) {
        if let Some(touch) = self.feet.iter_mut().flatten().find(|t| t.id == id) {
            touch.region_pos = region_pos.clamp(Vec2::ZERO, Vec2::ONE);
        }
    }

    /// A finger lifts: its foot (if any) swings from now on.
    pub fn touch_up(&mut self, id: u32) {
        for foot in &mut self.feet {
            if foot.is_some_and(|t| t.id == id) {
                *foot = None;
            }
        }
        self.ignored.retain(|&i| i != id);
    }

    /// Forgets every touch (a browser `touchcancel`, lost focus): both feet swing.
    pub fn cancel_all(&mut self) {
        *self = Self::default();
    }

    /// The touch on each foot `[left, right]`, `None` while it swings.
    pub fn feet(&self) -> [Option<FootTouch>; 2] {
        self.feet
    }

    /// True if `id` is down, as a foot or ignored.
    pub fn is_known(&self, id: u32) -> bool {
        self.feet.iter().flatten().any(|t| t.id == id) || self.ignored.contains(&id)
    }

    /// Ids of the touches that are down but ignored (third fingers, touches that began outside).
    pub fn ignored(&self) -> &[u32] {
        &self.ignored
    }
}

/// TouchWalker-UI for one screen: region, foot assignment and joystick together.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TouchWalkerUi {
    /// The region's mapping to the ground.
    pub region: TouchRegion,
    /// The joystick's mapping to a turn.
    pub joystick: FacingJoystick,
    assigner: FootAssigner,
    deflection: Vec2,
}

impl TouchWalkerUi {
    /// A UI with the given region and the default joystick.
    pub fn new(region: TouchRegion) -> Self {
        Self { region, ..Self::default() }
    }

    /// A finger lands in (or near) the region.
    pub fn touch_down(&mut self, id: u32, region_pos: Vec2) {
        self.assigner.touch_down(id, region_pos);
    }

    /// A finger moves.
    pub fn touch_move(&mut self, id: u32, region_pos: Vec2) {
        self.assigner.touch_move(id, region_pos);
    }

    /// A finger lifts.
    pub fn touch_up(&mut self, id: u32) {
        self.assigner.touch_up(id);
    }

    /// Forgets all touches and centres the joystick.
    pub fn cancel_all(&mut self) {
        self.assigner.cancel_all();
        self.deflection = Vec2::ZERO;
    }

    /// Sets the joystick deflection (unit disc; longer ones are shortened to the rim).
    pub fn set_joystick(&mut self, deflection: Vec2) {
        self.deflection = if deflection.is_finite() { deflection.clamp_length_max(1.0) } else { Vec2::ZERO };
    }

    /// Applies a full snapshot: touches gone since the last one lift (first, so a finger landing
    /// in the same snapshot can take the freed foot), known ones move, new ones land in the
    /// snapshot's order.
    pub fn apply_frame(&mut self, frame: &TouchFrame) {
        let down: Vec<u32> =
            self.assigner.feet.iter().flatten().map(|t| t.id).chain(self.assigner.ignored.iter().copied()).collect();
        for id in down {
            if !frame.touches.iter().any(|&(i, _)| i == id) {
                self.assigner.touch_up(id);
            }
        }
        for &(id, pos) in &frame.touches {
            self.assigner.touch_down(id, pos);
        }
        self.set_joystick(frame.joystick);
    }

    /// The touch on each foot `[left, right]` (for drawing markers), `None` while it swings.
    pub fn foot_touches(&self) -> [Option<FootTouch>; 2] {
        self.assigner.feet()
    }

    /// The foot assignment state.
    pub fn assigner(&self) -> &FootAssigner {
        &self.assigner
    }

    /// The current joystick deflection.
    pub fn joystick_deflection(&self) -> Vec2 {
        self.deflection
    }

    /// This frame's input: stance feet in the avatar's frame and the facing target.
    pub fn input(&self) -> FeetInput {
        FeetInput {
            feet: self.assigner.feet().map(|t| t.map(|t| self.region.avatar_from_region(t.region_pos))),
            turn_rad: self.joystick.turn_rad(self.deflection),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LEFT_HALF: Vec2 = Vec2::new(0.3, 0.5);
    const RIGHT_HALF: Vec2 = Vec2::new(0.7, 0.5);

    fn ids(ui: &TouchWalkerUi) -> [Option<u32>; 2] {
        ui.foot_touches().map(|t| t.map(|t| t.id))
    }

    #[test]
    fn first_touch_on_the_left_half_is_the_left_foot() {
        let mut ui = TouchWalkerUi::default();
        ui.touch_down(7, LEFT_HALF);
        assert_eq!(ids(&ui), [Some(7), None]);
        let input = ui.input();
        assert!(input.feet[0].is_some_and(|p| p.x > 0.0), "left half is the avatar's left (+x): {input:?}");
        assert_eq!(input.feet[1], None, "the other foot swings");
    }

    #[test]
    fn first_touch_on_the_right_half_is_the_right_foot() {
        let mut ui = TouchWalkerUi::default();
        ui.touch_down(3, RIGHT_HALF);
        assert_eq!(ids(&ui), [None, Some(3)]);
        assert!(ui.input().feet[1].is_some_and(|p| p.x < 0.0));
    }

    #[test]
    fn second_touch_is_the_other_foot_even_in_the_same_half() {
        let mut ui = TouchWalkerUi::default();
        ui.touch_down(1, RIGHT_HALF);
        ui.touch_down(2, RIGHT_HALF + Vec2::new(0.1, 0.2));
        assert_eq!(ids(&ui), [Some(2), Some(1)]);
        let mut ui = TouchWalkerUi::default();
        ui.touch_down(1, LEFT_HALF);
        ui.touch_down(2, LEFT_HALF - Vec2::new(0.1, 0.2));
        assert_eq!(ids(&ui), [Some(1), Some(2)]);
    }

    #[test]
    fn assignment_persists_across_the_midline() {
        let mut ui = TouchWalkerUi::default();
        ui.touch_down(1, LEFT_HALF);
        ui.touch_move(1, Vec2::new(0.9, 0.4));
        assert_eq!(ids(&ui), [Some(1), None]);
        let left = ui.input().feet[0].unwrap();
        assert!((left - Vec2::new(-0.8, -0.2)).length() < 1e-6, "the left foot follows the finger: {left}");
    }

    #[test]
    fn lifting_one_foot_leaves_the_other_and_the_lifted_one_swings() {
        let mut ui = TouchWalkerUi::default();
        ui.touch_down(1, LEFT_HALF);
        ui.touch_down(2, RIGHT_HALF);
        ui.touch_up(1);
        assert_eq!(ids(&ui), [None, Some(2)]);
        let input = ui.input();
        assert!(input.feet[0].is_none() && input.feet[1].is_some());
    }

    #[test]
    fn a_new_touch_after_lifting_gets_the_free_foot() {
        let mut ui = TouchWalkerUi::default();
        ui.touch_down(1, LEFT_HALF);
        ui.touch_down(2, RIGHT_HALF);
        ui.touch_up(2);
        // Lands on the left half, but the left foot is taken: it is the right foot.
        ui.touch_down(3, LEFT_HALF + Vec2::new(0.05, 0.1));
        assert_eq!(ids(&ui), [Some(1), Some(3)]);
        // With no finger down the half decides again.
        ui.touch_up(1);
        ui.touch_up(3);
        ui.touch_down(4, RIGHT_HALF);
        assert_eq!(ids(&ui), [None, Some(4)]);
    }

    #[test]
    fn a_third_touch_is_ignored_even_after_a_foot_lifts() {
        let mut ui = TouchWalkerUi::default();
        ui.touch_down(1, LEFT_HALF);
        ui.touch_down(2, RIGHT_HALF);
        ui.touch_down(3, Vec2::new(0.5, 0.9));
        assert_eq!(ids(&ui), [Some(1), Some(2)]);
        ui.touch_up(1);
        ui.touch_move(3, LEFT_HALF);
        assert_eq!(ids(&ui), [None, Some(2)], "the ignored finger does not take the freed foot");
        ui.touch_up(3);
        ui.touch_down(4, LEFT_HALF);
        assert_eq!(ids(&ui), [Some(4), Some(2)]);
    }

    #[test]
    fn a_touch_outside_the_region_is_not_a_foot() {
        let mut ui = TouchWalkerUi::default();
        ui.touch_down(1, Vec2::new(1.2, 0.5));
        ui.touch_down(2, Vec2::new(0.5, -0.01));
        assert_eq!(ids(&ui), [None, None]);
        ui.touch_move(1, LEFT_HALF);
        assert_eq!(ui.input().feet, [None, None], "sliding in does not make it a foot");
        ui.touch_down(3, LEFT_HALF);
        assert_eq!(ids(&ui), [Some(3), None], "ignored touches do not count as a first foot");
    }

    #[test]
    fn cancel_all_lifts_every_foot_and_centres_the_stick() {
        let mut ui = TouchWalkerUi::default();
        ui.touch_down(1, LEFT_HALF);
        ui.touch_down(2, RIGHT_HALF);
        ui.set_joystick(Vec2::new(-1.0, 0.0));
        ui.cancel_all();
        assert_eq!(ui.input(), FeetInput::NONE);
    }

    #[test]
    fn the_joystick_turns_the_input() {
        let mut ui = TouchWalkerUi::default();
        ui.set_joystick(Vec2::new(-0.8, 0.5));
        assert!(ui.input().turn_rad.unwrap() > 0.0);
    }

    #[test]
    fn snapshots_diff_into_downs_moves_and_ups() {
        let mut ui = TouchWalkerUi::default();
        let frame = |touches: Vec<(u32, Vec2)>| TouchFrame { time_secs: 0.0, touches, joystick: Vec2::ZERO };
        ui.apply_frame(&frame(vec![(10, RIGHT_HALF)]));
        assert_eq!(ids(&ui), [None, Some(10)]);
        ui.apply_frame(&frame(vec![(10, LEFT_HALF), (11, LEFT_HALF)]));
        assert_eq!(ids(&ui), [Some(11), Some(10)], "10 moved across the midline, 11 is the other foot");
        // 11 lifts and 12 lands in one snapshot: 12 takes the freed foot.
        ui.apply_frame(&frame(vec![(10, LEFT_HALF), (12, RIGHT_HALF)]));
        assert_eq!(ids(&ui), [Some(12), Some(10)]);
        ui.apply_frame(&frame(vec![]));
        assert_eq!(ui.input(), FeetInput::NONE);
    }
}
