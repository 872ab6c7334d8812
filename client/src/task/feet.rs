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

/// Turns poses into [`Observation`]s on one scene.
#[derive(Clone, Debug)]
pub struct SceneFeet {
    skeleton: AvatarSkeleton,
    legs: LegAdjuster,
    terrain: Terrain,
    last_time_s: Option<f64>,
}

impl SceneFeet {
    /// For poses of `skeleton` on `scene`.
    pub fn new(skeleton: AvatarSkeleton, scene: &Scene) -> Self {
        Self { skeleton, legs: LegAdjuster::default(), terrain: scene.terrain(SCENE_CELL_M), last_time_s: None }
    }

    /// The scene's heights.
    pub fn terrain(&self) -> &Terrain {
        &self.terrain
    }

    /// Forgets the legs' smoothing (after a teleport).
    pub fn reset(&mut self) {
        self.legs.reset();
    }

    /// The observation of `pose` received at `time_s`.
    pub fn observe(&mut self, pose: &Pose, time_s: f64) -> Result<Observation, PoseError> {
        let local = LocalPose::from_wire(pose, &self.skeleton)?;
        let dt = self.last_time_s.map_or(0.0, |t| (time_s - t).max(0.0)) as f32;
        self.last_time_s = Some(time_s);
        let adjusted = self.legs.adjust(&self.skeleton, &local, pose.contacts, pose.foot_heights_m, &self.terrain, dt);
        let p = &adjusted.world.positions_m;
        let feet = [0, 1].map(|s| {
            let leg = self.skeleton.legs[s];
            let point = foot_point(p[leg.ankle], p[leg.toe]);
            FootSample { ground_m: Vec2::new(point.x, point.z), contact: pose.contacts[s] }
        });
        let avatar = AvatarFrame { origin_m: Vec2::from(pose.avatar.origin_m), heading_rad: pose.avatar.heading_rad };
        Ok(Observation { time_s, avatar, feet })
    }
}
