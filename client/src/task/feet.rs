//! Observations for the stage rules from wire poses: each pose fitted to the scene's heights by
//! the leg IK ([`LegAdjuster`]), then each foot point (the ankle-toe midpoint) on the ground and
//! its contact flag, beside the avatar frame. The renderer fits the same way, so the rules judge
//! the feet the participant sees.

use glam::Vec2;
use touchwalker_motion::AvatarFrame;
use touchwalker_motion::contact::foot_point;
use touchwalker_proto::Pose;

use super::scene::Scene;
use super::stage::{FootSample, Observation};
use crate::legs::LegAdjuster;
use crate::pose::{AvatarSkeleton, LocalPose, PoseError};
use crate::terrain::Terrain;

/// The grid spacing of a scene's heights for the legs (m).
pub const SCENE_CELL_M: f32 = 0.05;
/// A foot point this low above the ground (m) and this slow (m/s) stands, whatever the pose's
/// own contact flag says (a model standing still may hold its feet a little above its 0.10 m
/// threshold).
pub const STANDING_FOOT: (f32, f32) = (0.16, 0.3);
/// Time constant of the foot-point smoothing the standing speed is judged on (s): the model's
/// feet jitter by a centimetre or two from frame to frame.
pub const FOOT_SMOOTHING_S: f32 = 0.1;

/// Turns poses into [`Observation`]s on one scene.
#[derive(Clone, Debug)]
pub struct SceneFeet {
    skeleton: AvatarSkeleton,
    legs: LegAdjuster,
    terrain: Terrain,
    last_time_s: Option<f64>,
    last_feet_m: Option<[Vec2; 2]>,
}

impl SceneFeet {
    /// For poses of `skeleton` on `scene`.
    pub fn new(skeleton: AvatarSkeleton, scene: &Scene) -> Self {
        Self {
            skeleton,
            legs: LegAdjuster::default(),
            terrain: scene.terrain(SCENE_CELL_M),
            last_time_s: None,
            last_feet_m: None,
        }
    }

    /// The scene's heights.
    pub fn terrain(&self) -> &Terrain {
        &self.terrain
    }

    /// Forgets the legs' smoothing (after a teleport).
    pub fn reset(&mut self) {
        self.legs.reset();
        self.last_feet_m = None;
    }

    /// The observation of `pose` received at `time_s`.
    pub fn observe(&mut self, pose: &Pose, time_s: f64) -> Result<Observation, PoseError> {
        let local = LocalPose::from_wire(pose, &self.skeleton)?;
        let dt = self.last_time_s.map_or(0.0, |t| (time_s - t).max(0.0)) as f32;
        self.last_time_s = Some(time_s);
        let adjusted = self.legs.adjust(&self.skeleton, &local, pose.contacts, pose.foot_heights_m, &self.terrain, dt);
        let p = &adjusted.world.positions_m;
        let ground = [0, 1].map(|s| {
            let leg = self.skeleton.legs[s];
            let point = foot_point(p[leg.ankle], p[leg.toe]);
            Vec2::new(point.x, point.z)
        });
        let (low_m, slow_m_per_s) = STANDING_FOOT;
        let follow = 1.0 - (-dt / FOOT_SMOOTHING_S).exp();
        let smoothed = match self.last_feet_m {
            Some(last) => [0, 1].map(|s| last[s] + (ground[s] - last[s]) * follow),
            None => ground,
        };
        let feet = [0, 1].map(|s| {
            let speed = match (self.last_feet_m, dt > 0.0) {
                (Some(last), true) => last[s].distance(smoothed[s]) / dt,
                _ => f32::INFINITY,
            };
            let standing = pose.foot_heights_m[s] < low_m && speed < slow_m_per_s;
            FootSample { ground_m: ground[s], contact: pose.contacts[s] || standing }
        });
        self.last_feet_m = Some(smoothed);
        let avatar = AvatarFrame { origin_m: Vec2::from(pose.avatar.origin_m), heading_rad: pose.avatar.heading_rad };
        Ok(Observation { time_s, avatar, feet })
    }
}
