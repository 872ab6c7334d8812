//! Display-rate playback of 30 Hz poses: each new pose is blended in from whatever is on screen
//! over one tick period, so the avatar moves smoothly at any display rate and a late or early
//! pose never makes it jump.

use touchwalker_client::motion::avatar::AvatarFrame;
use touchwalker_client::motion::rotation::wrap_angle;
use touchwalker_client::pose::LocalPose;

/// What is drawn: a pose with its avatar frame, contacts and foot heights (for the leg IK).
#[derive(Clone, Debug, PartialEq)]
pub struct Shown {
    /// Joint rotations and root position.
    pub pose: LocalPose,
    /// The avatar frame (for the cameras and the region's ground view).
    pub avatar: AvatarFrame,
    /// Ground contact `[left, right]`.
    pub contacts: [bool; 2],
    /// Foot heights above the ground `[left, right]` (m).
    pub foot_heights_m: [f32; 2],
}

impl Shown {
    fn blend(&self, to: &Shown, weight: f32) -> Shown {
        let turn = wrap_angle(to.avatar.heading_rad - self.avatar.heading_rad);
        Shown {
            pose: self.pose.interpolate(&to.pose, weight),
            avatar: AvatarFrame {
                origin_m: self.avatar.origin_m.lerp(to.avatar.origin_m, weight),
                heading_rad: wrap_angle(self.avatar.heading_rad + turn * weight),
            },
            contacts: to.contacts,
            foot_heights_m: [0, 1]
                .map(|i| self.foot_heights_m[i] + (to.foot_heights_m[i] - self.foot_heights_m[i]) * weight),
        }
    }
}

/// The blend from the pose on screen when the newest pose came to the newest pose.
#[derive(Clone, Debug, Default)]
pub struct DisplayTrack {
    from: Option<Shown>,
    to: Option<Shown>,
    arrived_ms: f64,
    period_ms: f64,
}

impl DisplayTrack {
    /// A track for poses arriving `tick_hz` times a second.
    pub fn new(tick_hz: f32) -> Self {
        let tick_hz = f64::from(tick_hz);
        let period_ms = if tick_hz.is_finite() && tick_hz > 0.0 { 1000.0 / tick_hz } else { 1000.0 / 30.0 };
        Self { period_ms, ..Self::default() }
    }

    /// A new pose at `now_ms`: the blend restarts from what is shown now.
    pub fn push(&mut self, shown: Shown, now_ms: f64) {
        self.from = self.at(now_ms).or_else(|| Some(shown.clone()));
        self.to = Some(shown);
        self.arrived_ms = now_ms;
    }

    /// Jumps to `shown` without blending (a session start or resume).
    pub fn reset(&mut self, shown: Shown, now_ms: f64) {
        self.from = Some(shown.clone());
        self.to = Some(shown);
        self.arrived_ms = now_ms;
    }

    /// What to draw at `now_ms`; `None` before the first pose.
    pub fn at(&self, now_ms: f64) -> Option<Shown> {
        let (from, to) = (self.from.as_ref()?, self.to.as_ref()?);
        let weight = ((now_ms - self.arrived_ms) / self.period_ms).clamp(0.0, 1.0) as f32;
        Some(from.blend(to, weight))
    }
}

#[cfg(test)]
mod tests {
    use glam::{Quat, Vec2, Vec3};

    use super::*;

    fn shown(z: f32, heading_rad: f32) -> Shown {
        Shown {
            pose: LocalPose { root_position_m: Vec3::new(0.0, 0.9, z), local_rotations: vec![Quat::IDENTITY] },
            avatar: AvatarFrame { origin_m: Vec2::new(0.0, z), heading_rad },
            contacts: [true, false],
            foot_heights_m: [0.0, z],
        }
    }

    #[test]
    fn a_new_pose_is_reached_over_one_tick_from_what_is_on_screen() {
        let mut track = DisplayTrack::new(30.0);
        assert!(track.at(0.0).is_none());
        track.reset(shown(0.0, 0.0), 0.0);
        track.push(shown(0.3, 0.0), 100.0);
        let halfway = track.at(100.0 + 1000.0 / 60.0).unwrap();
        assert!((halfway.pose.root_position_m.z - 0.15).abs() < 1e-4, "{halfway:?}");
        assert_eq!(track.at(200.0).unwrap().avatar.origin_m.y, 0.3);
        // A pose arriving mid-blend starts from the blended pose, not the older one.
        let mut track = DisplayTrack::new(30.0);
        track.reset(shown(0.0, 0.0), 0.0);
        track.push(shown(0.3, 0.0), 0.0);
        track.push(shown(0.6, 0.0), 1000.0 / 60.0);
        let start = track.at(1000.0 / 60.0).unwrap();
        assert!((start.pose.root_position_m.z - 0.15).abs() < 1e-4, "{start:?}");
    }

    #[test]
    fn headings_blend_the_short_way_across_pi() {
        let mut track = DisplayTrack::new(30.0);
        track.reset(shown(0.0, 3.1), 0.0);
        track.push(shown(0.0, -3.1), 0.0);
        let halfway = track.at(1000.0 / 60.0).unwrap().avatar.heading_rad;
        assert!(halfway.abs() > 3.1, "{halfway}");
    }
}
