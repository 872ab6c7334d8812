//! Fitting a predicted pose (made for flat ground) to the terrain, as the paper's runtime does on
//! the device: the root follows the contacting foot's ground height, each foot is lifted to its
//! predicted height above the ground under it, and two-joint IK bends each leg to get it there.
//! It owns the root height offset carried from frame to frame ([`LegAdjuster`]).

use glam::{Quat, Vec2, Vec3};
use touchwalker_motion::contact::foot_point;
use touchwalker_motion::ik::ik_two_bone;
use touchwalker_motion::skeleton::GlobalPose;

use crate::pose::{AvatarSkeleton, LocalPose};
use crate::terrain::Terrain;

/// A pose fitted to the terrain.
#[derive(Clone, Debug, PartialEq)]
pub struct AdjustedPose {
    /// World joint positions and rotations, ready to render.
    pub world: GlobalPose,
    /// The same as joint rotations (the root raised by the offset).
    pub local: LocalPose,
    /// How far the root was raised (m; negative lowers it).
    pub root_offset_m: f32,
    /// Where each ankle was sent `[left, right]` (m); the ankle is there unless out of reach.
    pub ankle_targets_m: [Vec3; 2],
}

/// Fits each frame's predicted pose to the terrain; holds the root offset between frames.
#[derive(Clone, Debug, PartialEq)]
pub struct LegAdjuster {
    /// Time constant of the root offset following the contacting foot's ground (s); 0 jumps.
    pub contact_time_constant_secs: f32,
    /// Time constant of the root offset sinking toward the ground under the root while both feet
    /// are in the air (s).
    pub airborne_time_constant_secs: f32,
    root_offset_m: Option<f32>,
}

impl Default for LegAdjuster {
    fn default() -> Self {
        Self { contact_time_constant_secs: 0.05, airborne_time_constant_secs: 0.25, root_offset_m: None }
    }
}

impl LegAdjuster {
    /// The root offset now (m); `None` before the first frame.
    pub fn root_offset_m(&self) -> Option<f32> {
        self.root_offset_m
    }

    /// Forgets the offset (a new session or a teleport): the next frame takes its target at once.
    pub fn reset(&mut self) {
        self.root_offset_m = None;
    }

    /// Fits `pose` (predicted for flat ground, with its `contacts` and foot-point heights above
    /// that ground, `[left, right]`) to `terrain`, `dt_secs` after the previous frame.
    ///
    /// The root rises by the terrain height under the contacting foot (the lower one if both
    /// touch); with both feet in the air the offset eases toward the height under the root. Each
    /// foot point goes to its predicted height plus the terrain under it, by IK on its leg; the
    /// ankles keep their predicted world rotations, so the feet stay oriented and the toes follow.
    pub fn adjust(
        &mut self,
        skeleton: &AvatarSkeleton,
        pose: &LocalPose,
        contacts: [bool; 2],
        foot_heights_m: [f32; 2],
        terrain: &Terrain,
        dt_secs: f32,
    ) -> AdjustedPose {
        let world = skeleton.world_pose(pose);
        let ground_xz = |p: Vec3| Vec2::new(p.x, p.z);
        let foot_points_m =
            skeleton.legs.map(|leg| foot_point(world.positions_m[leg.ankle], world.positions_m[leg.toe]));
        let ground_under_feet_m = foot_points_m.map(|p| terrain.height_at(ground_xz(p)));

        let contact_ground_m = (0..2).filter(|&i| contacts[i]).map(|i| ground_under_feet_m[i]).reduce(f32::min);
        let (target_m, time_constant_secs) = match contact_ground_m {
            Some(ground) => (ground, self.contact_time_constant_secs),
            None => (terrain.height_at(ground_xz(pose.root_position_m)), self.airborne_time_constant_secs),
        };
        let dt_secs = if dt_secs.is_finite() { dt_secs.max(0.0) } else { 0.0 };
        let offset_m = match self.root_offset_m {
            Some(previous) if previous.is_finite() && time_constant_secs > 0.0 => {
                previous + (target_m - previous) * (1.0 - (-dt_secs / time_constant_secs).exp())
            }
            _ => target_m,
        };
        self.root_offset_m = Some(offset_m);

        let lift = Vec3::Y * offset_m;
        let mut local = LocalPose { root_position_m: pose.root_position_m + lift, ..pose.clone() };
        let positions_m: Vec<Vec3> = world.positions_m.iter().map(|&p| p + lift).collect();
        let mut rotations = world.rotations.clone();
        let right_to_left_hip = positions_m[skeleton.legs[0].hip] - positions_m[skeleton.legs[1].hip];
        let front = right_to_left_hip.cross(Vec3::Y);
        let mut ankle_targets_m = [Vec3::ZERO; 2];
        for (side, leg) in skeleton.legs.iter().enumerate() {
            let (hip, knee, ankle) = (positions_m[leg.hip], positions_m[leg.knee], positions_m[leg.ankle]);
            let wanted_y = foot_heights_m[side] + ground_under_feet_m[side];
            let raise = if wanted_y.is_finite() { wanted_y - (foot_points_m[side].y + offset_m) } else { 0.0 };
            let target = ankle + Vec3::Y * raise;
            ankle_targets_m[side] = target;
            let ik = ik_two_bone(hip, knee, ankle, target, front);
            let hip_rotation = (ik.hip_turn * rotations[leg.hip]).normalize();
            let knee_rotation = (ik.knee_turn * rotations[leg.knee]).normalize();
            let hip_parent_rotation =
                skeleton.skeleton.parents[leg.hip].map_or(Quat::IDENTITY, |parent| rotations[parent]);
            local.local_rotations[leg.hip] = (hip_parent_rotation.inverse() * hip_rotation).normalize();
            local.local_rotations[leg.knee] = (hip_rotation.inverse() * knee_rotation).normalize();
            local.local_rotations[leg.ankle] = (knee_rotation.inverse() * rotations[leg.ankle]).normalize();
            rotations[leg.hip] = hip_rotation;
            rotations[leg.knee] = knee_rotation;
        }
        let world = skeleton.world_pose(&local);
        AdjustedPose { world, local, root_offset_m: offset_m, ankle_targets_m }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::tests::{crouch, legs_info};

    /// The crouch with foot heights read off its own FK, as the server computes them.
    fn predicted(root_m: Vec3) -> (AvatarSkeleton, LocalPose, [f32; 2]) {
        let skeleton = AvatarSkeleton::from_info(&legs_info()).unwrap();
        let pose = crouch(root_m);
        let world = skeleton.world_pose(&pose);
        let heights = skeleton.legs.map(|leg| foot_point(world.positions_m[leg.ankle], world.positions_m[leg.toe]).y);
        (skeleton, pose, heights)
    }

    #[test]
    fn flat_ground_changes_nothing() {
        let (skeleton, pose, heights) = predicted(Vec3::new(0.3, 0.95, -0.2));
        let before = skeleton.world_pose(&pose);
        let mut adjuster = LegAdjuster::default();
        for contacts in [[true, true], [true, false], [false, false]] {
            let after = adjuster.adjust(&skeleton, &pose, contacts, heights, &Terrain::flat(), 1.0 / 30.0);
            for j in 0..skeleton.len() {
                assert!((after.world.positions_m[j] - before.positions_m[j]).length() < 1e-5, "joint {j}");
                assert!(after.world.rotations[j].dot(before.rotations[j]).abs() > 1.0 - 1e-5, "joint {j}");
            }
        }
    }

    /// Ground 0.15 m higher from world x = 0.03 on: under the left foot (x = 0.1), not under the
    /// root (x = 0) or the right foot (x = -0.1).
    fn step_under_the_left_foot() -> Terrain {
        Terrain::steps(Vec2::new(0.03, 0.0), Vec2::X, 0.15, 2.0, 1)
    }

    #[test]
    fn on_a_step_the_contacting_foot_and_the_root_rise_by_its_height() {
        let (skeleton, pose, heights) = predicted(Vec3::new(0.0, 0.95, 0.0));
        let before = skeleton.world_pose(&pose);
        let terrain = step_under_the_left_foot();
        let mut adjuster = LegAdjuster::default();
        let mut after = None;
        for _ in 0..30 {
            after = Some(adjuster.adjust(&skeleton, &pose, [true, false], heights, &terrain, 1.0 / 30.0));
        }
        let after = after.unwrap();
        let rise = |j: usize| after.world.positions_m[j].y - before.positions_m[j].y;
        assert!((rise(skeleton.root) - 0.15).abs() < 1e-3, "root rose {}", rise(skeleton.root));
        let left = skeleton.legs[0];
        assert!((rise(left.ankle) - 0.15).abs() < 1e-3, "left ankle rose {}", rise(left.ankle));
        assert!((rise(left.toe) - 0.15).abs() < 1e-3, "the toe follows: {}", rise(left.toe));
        assert!(after.world.rotations[left.ankle].dot(before.rotations[left.ankle]).abs() > 1.0 - 1e-5);
        // The right foot reaches down toward the lower ground as far as its leg allows.
        let right = skeleton.legs[1];
        assert!(after.world.positions_m.iter().all(|p| p.is_finite()));
        assert!(rise(right.ankle) < 0.15 - 0.03, "right ankle rose {}", rise(right.ankle));
    }

    #[test]
    fn both_feet_airborne_lowers_the_root_gradually() {
        let (skeleton, pose, heights) = predicted(Vec3::new(0.0, 0.95, 0.0));
        let terrain = step_under_the_left_foot();
        let dt = 1.0 / 30.0;
        let mut adjuster = LegAdjuster::default();
        adjuster.adjust(&skeleton, &pose, [true, false], heights, &terrain, dt);
        assert!((adjuster.root_offset_m().unwrap() - 0.15).abs() < 1e-4);
        let mut halves = adjuster.clone();
        let one = adjuster.adjust(&skeleton, &pose, [false, false], heights, &terrain, dt).root_offset_m;
        assert!(one > 0.05 && one < 0.149, "one frame in the air does not drop to the ground: {one}");
        halves.adjust(&skeleton, &pose, [false, false], heights, &terrain, dt / 2.0);
        let two_halves = halves.adjust(&skeleton, &pose, [false, false], heights, &terrain, dt / 2.0).root_offset_m;
        assert!((one - two_halves).abs() < 1e-5, "frame-rate independent: {one} vs {two_halves}");
        let mut last = one;
        for _ in 0..60 {
            last = adjuster.adjust(&skeleton, &pose, [false, false], heights, &terrain, dt).root_offset_m;
        }
        assert!(last.abs() < 1e-3, "after two seconds it has reached the ground under the root: {last}");
    }
}
