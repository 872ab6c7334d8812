//! Analytic two-joint IK ([`ik_two_bone`]): a leg's ankle moved to a target, bone lengths and
//! bending plane kept. The server's foot locking holds planted feet with it; the client fits legs
//! to the terrain with it.

use glam::{Mat3, Quat, Vec3};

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

#[cfg(test)]
mod tests {
    use super::*;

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
}
