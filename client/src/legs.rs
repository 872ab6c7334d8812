//! Fitting a predicted pose (made for flat ground) to the terrain, as the paper's runtime does on
//! the device: the root follows the contacting foot's ground height, each foot is lifted to its
//! predicted height above the ground under it, and two-joint IK bends each leg to get it there.
//! It owns the root height offset carried from frame to frame ([`LegAdjuster`]).

use glam::{Mat3, Quat, Vec2, Vec3};
use touchwalker_motion::contact::foot_point;
use touchwalker_motion::skeleton::GlobalPose;

use crate::pose::{AvatarSkeleton, LocalPose};
use crate::terrain::Terrain;

/// The result of [`ik_two_bone`]: where the knee and ankle go and the world-space turns that
/// take the thigh and the shin there (pre-multiply them onto the hip's and the knee's world
/// rotations).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TwoBoneIk {
    /// New knee position (m).
    pub knee_m: Vec3,
    /// New ankle position (m): the target, or the nearest point the leg reaches toward it.
    pub ankle_m: Vec3,
    /// World-space turn of the thigh.
    pub hip_turn: Quat,
    /// World-space turn of the shin.
    pub knee_turn: Quat,
}

/// Analytic two-joint IK: moves the ankle of the chain hip-knee-ankle to `target_m`, keeping the
/// bone lengths and the plane the knee bends in. The knee bends toward the side it bends in the
/// given pose; for a straight leg, toward `bend_hint` (the avatar's front, for knees). A target
/// out of reach gets the straight leg pointing at it; one closer than the legs can fold gets the
/// most folded leg; a target at the hip keeps the pose's hip-to-ankle direction. Never NaN for
/// finite input.
pub fn ik_two_bone(hip_m: Vec3, knee_m: Vec3, ankle_m: Vec3, target_m: Vec3, bend_hint: Vec3) -> TwoBoneIk {
    let unchanged = TwoBoneIk { knee_m, ankle_m, hip_turn: Quat::IDENTITY, knee_turn: Quat::IDENTITY };
    let (thigh, shin) = (knee_m - hip_m, ankle_m - knee_m);
    let (thigh_m, shin_m) = (thigh.length(), shin.length());
    if !(thigh_m > 1e-6 && shin_m > 1e-6 && target_m.is_finite() && (hip_m + thigh + shin).is_finite()) {
        return unchanged;
    }
    let old_dir = (ankle_m - hip_m).try_normalize().unwrap_or(thigh / thigh_m);
    let old_pole = bend_direction(thigh, old_dir, bend_hint);

    let to_target = target_m - hip_m;
    let new_dir = to_target.try_normalize().unwrap_or(old_dir);
    let reach_m = to_target.length().clamp((thigh_m - shin_m).abs().max(1e-4), thigh_m + shin_m);
    let new_pole = bend_direction(old_pole, new_dir, bend_hint);

    // Law of cosines: the angle between the thigh and the hip-ankle line.
    let cos_hip =
        ((thigh_m * thigh_m + reach_m * reach_m - shin_m * shin_m) / (2.0 * thigh_m * reach_m)).clamp(-1.0, 1.0);
    let sin_hip = (1.0 - cos_hip * cos_hip).max(0.0).sqrt();
    let new_knee = hip_m + (new_dir * cos_hip + new_pole * sin_hip) * thigh_m;
    let new_ankle = hip_m + new_dir * reach_m;

    let (old_normal, new_normal) = (old_dir.cross(old_pole), new_dir.cross(new_pole));
    let turn = |old_bone: Vec3, new_bone: Vec3| {
        let frame = |bone: Vec3, normal: Vec3| {
            let bone = bone.normalize_or(old_dir);
            Mat3::from_cols(bone, normal, bone.cross(normal))
        };
        Quat::from_mat3(&(frame(new_bone, new_normal) * frame(old_bone, old_normal).transpose())).normalize()
    };
    TwoBoneIk {
        knee_m: new_knee,
        ankle_m: new_ankle,
        hip_turn: turn(thigh, new_knee - hip_m),
        knee_turn: turn(shin, new_ankle - new_knee),
    }
}

/// The unit direction perpendicular to `axis` that `wanted` leans to (else `hint`'s, else any).
fn bend_direction(wanted: Vec3, axis: Vec3, hint: Vec3) -> Vec3 {
    let perpendicular = |v: Vec3| {
        let v = v.normalize_or_zero();
        let off_axis = v - axis * v.dot(axis);
        (off_axis.length() > 1e-4).then(|| off_axis.normalize())
    };
    perpendicular(wanted).or_else(|| perpendicular(hint)).unwrap_or_else(|| axis.any_orthonormal_vector())
}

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

    const THIGH: Vec3 = Vec3::new(0.0, -0.45, 0.0);
    const SHIN: Vec3 = Vec3::new(0.0, -0.42, 0.0);

    /// A leg from the origin bent by `knee_rad` (knee forward, +z).
    fn leg(knee_rad: f32) -> (Vec3, Vec3, Vec3) {
        let hip = Vec3::ZERO;
        let knee = hip + Quat::from_rotation_x(-knee_rad / 2.0) * THIGH;
        let ankle = knee + Quat::from_rotation_x(knee_rad / 2.0) * SHIN;
        (hip, knee, ankle)
    }

    fn assert_bones_kept(hip: Vec3, ik: &TwoBoneIk) {
        assert!(((ik.knee_m - hip).length() - 0.45).abs() < 1e-4, "thigh length {:?}", ik);
        assert!(((ik.ankle_m - ik.knee_m).length() - 0.42).abs() < 1e-4, "shin length {:?}", ik);
    }

    #[test]
    fn ik_reaches_reachable_targets_within_a_millimetre() {
        let (hip, knee, ankle) = leg(0.6);
        let targets = [
            Vec3::new(0.0, -0.8, 0.1),
            Vec3::new(0.1, -0.6, 0.2),   // bent
            Vec3::new(0.0, -0.3, 0.1),   // deep crouch
            Vec3::new(0.0, -0.869, 0.0), // nearly straight
            Vec3::new(-0.2, -0.7, -0.3),
        ];
        for target in targets {
            let ik = ik_two_bone(hip, knee, ankle, target, Vec3::Z);
            assert!((ik.ankle_m - target).length() < 1e-3, "{target} -> {:?}", ik.ankle_m);
            assert_bones_kept(hip, &ik);
            // The turns move the bones where the positions say.
            assert!((ik.hip_turn * (knee - hip) - (ik.knee_m - hip)).length() < 1e-4);
            assert!((ik.knee_turn * (ankle - knee) - (ik.ankle_m - ik.knee_m)).length() < 1e-4);
        }
    }

    #[test]
    fn unreachable_targets_get_the_straight_leg_pointing_at_them() {
        let (hip, knee, ankle) = leg(0.6);
        let target = Vec3::new(0.3, -2.0, 0.5);
        let ik = ik_two_bone(hip, knee, ankle, target, Vec3::Z);
        let dir = target.normalize();
        assert!((ik.ankle_m - dir * 0.87).length() < 1e-4, "{:?}", ik.ankle_m);
        assert!((ik.knee_m - dir * 0.45).length() < 1e-4, "the knee is on the line: {:?}", ik.knee_m);
        assert!(ik.hip_turn.is_finite() && ik.knee_turn.is_finite());
    }

    #[test]
    fn a_target_at_the_hip_gives_no_nan() {
        let (hip, knee, ankle) = leg(0.6);
        let ik = ik_two_bone(hip, knee, ankle, hip, Vec3::Z);
        assert!(ik.knee_m.is_finite() && ik.ankle_m.is_finite() && ik.hip_turn.is_finite() && ik.knee_turn.is_finite());
        assert_bones_kept(hip, &ik);
        // A straight leg and a target straight along it: still no NaN.
        let (hip, knee, ankle) = leg(0.0);
        let ik = ik_two_bone(hip, knee, ankle, Vec3::new(0.0, -0.87, 0.0), Vec3::ZERO);
        assert!(ik.knee_m.is_finite() && ik.hip_turn.is_finite());
    }

    #[test]
    fn the_knee_bends_to_the_side_it_bends_in_the_pose() {
        for knee_rad in [0.6f32, -0.6] {
            let (hip, knee, ankle) = leg(knee_rad);
            let ik = ik_two_bone(hip, knee, ankle, Vec3::new(0.0, -0.6, 0.0), Vec3::Z);
            assert!(ik.knee_m.z * knee.z > 0.0, "bent {knee_rad}: knee went to {:?}", ik.knee_m);
            assert!(ik.knee_m.x.abs() < 1e-5, "stays in the pose's plane");
        }
        // A straight leg bends toward the hint.
        let (hip, knee, ankle) = leg(0.0);
        let ik = ik_two_bone(hip, knee, ankle, Vec3::new(0.0, -0.6, 0.0), Vec3::Z);
        assert!(ik.knee_m.z > 0.1, "{:?}", ik.knee_m);
    }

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
