//! From the wire to joints in the world: the skeleton the server announces ([`AvatarSkeleton`],
//! with its legs found and checked), a decoded wire pose ([`LocalPose`]), forward kinematics and
//! interpolation between two poses for rendering at display rate.

use std::fmt;

use glam::{Quat, Vec3};
use touchwalker_motion::rotation::nlerp;
use touchwalker_motion::skeleton::{GlobalPose, Skeleton, fk_rigid};
use touchwalker_proto::{Pose, SkeletonInfo};

/// The joints of one leg, as skeleton indices.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Leg {
    /// Hip (the knee's parent).
    pub hip: usize,
    /// Knee (the ankle's parent).
    pub knee: usize,
    /// Ankle.
    pub ankle: usize,
    /// Toe.
    pub toe: usize,
}

/// The announced skeleton, checked, with its root and legs `[left, right]`.
#[derive(Clone, Debug, PartialEq)]
pub struct AvatarSkeleton {
    /// The joint hierarchy with rest offsets.
    pub skeleton: Skeleton,
    /// The root joint.
    pub root: usize,
    /// The legs `[left, right]`.
    pub legs: [Leg; 2],
}

/// What was wrong with a [`SkeletonInfo`] or a [`Pose`].
#[derive(Clone, Debug, PartialEq)]
pub enum PoseError {
    /// The skeleton is malformed: the message names the field and the joint.
    Skeleton(String),
    /// A pose does not fit the skeleton or holds a bad number.
    Pose(String),
}

impl fmt::Display for PoseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Skeleton(message) => write!(f, "bad skeleton: {message}"),
            Self::Pose(message) => write!(f, "bad pose: {message}"),
        }
    }
}

impl std::error::Error for PoseError {}

impl AvatarSkeleton {
    /// Checks `info` and builds the skeleton: equal lengths, one root, every parent before its
    /// child, indices in range, finite offsets, and each foot's parent chain ankle -> knee -> hip
    /// matching `info.hips`.
    pub fn from_info(info: &SkeletonInfo) -> Result<Self, PoseError> {
        let bad = |message: String| PoseError::Skeleton(message);
        let n = info.names.len();
        if n == 0 {
            return Err(bad("it has no joints".into()));
        }
        if info.parents.len() != n || info.offsets_m.len() != n {
            return Err(bad(format!(
                "{n} names but {} parents and {} offsets",
                info.parents.len(),
                info.offsets_m.len()
            )));
        }
        let mut parents = Vec::with_capacity(n);
        for (j, &p) in info.parents.iter().enumerate() {
            let parent = match p {
                -1 => None,
                p if p >= 0 && (p as usize) < j => Some(p as usize),
                p => {
                    return Err(bad(format!(
                        "joint {j} ({}) has parent {p}; parents must be -1 or an earlier joint",
                        info.names[j]
                    )));
                }
            };
            parents.push(parent);
        }
        let roots: Vec<usize> = (0..n).filter(|&j| parents[j].is_none()).collect();
        if roots.len() != 1 {
            return Err(bad(format!("it has {} roots (joints with parent -1), wanted one", roots.len())));
        }
        if let Some(j) = info.offsets_m.iter().position(|o| !o.iter().all(|v| v.is_finite())) {
            return Err(bad(format!("joint {j} ({}) has a non-finite offset", info.names[j])));
        }
        let index = |what: &str, side: usize, i: u32| {
            let i = i as usize;
            if i < n { Ok(i) } else { Err(bad(format!("{what}[{side}] = {i} is out of range for {n} joints"))) }
        };
        let mut legs = [Leg { hip: 0, knee: 0, ankle: 0, toe: 0 }; 2];
        for (side, leg) in legs.iter_mut().enumerate() {
            let hip = index("hips", side, info.hips[side])?;
            let ankle = index("feet", side, info.feet[side])?;
            let toe = index("toes", side, info.toes[side])?;
            let knee = parents[ankle]
                .ok_or_else(|| bad(format!("feet[{side}] = {ankle} is the root; an ankle needs a knee")))?;
            let knee_parent = parents[knee];
            if knee_parent != Some(hip) {
                return Err(bad(format!(
                    "the knee of feet[{side}] ({}) has parent {knee_parent:?}, but hips[{side}] is {hip} ({})",
                    info.names[knee], info.names[hip]
                )));
            }
            *leg = Leg { hip, knee, ankle, toe };
        }
        let skeleton = Skeleton {
            names: info.names.clone(),
            parents,
            offsets_m: info.offsets_m.iter().map(|&o| Vec3::from(o)).collect(),
            end_sites_m: vec![None; n],
        };
        Ok(Self { skeleton, root: roots[0], legs })
    }

    /// Number of joints.
    pub fn len(&self) -> usize {
        self.skeleton.len()
    }

    /// True if there are no joints (never, for a checked skeleton).
    pub fn is_empty(&self) -> bool {
        self.skeleton.is_empty()
    }

    /// World joint positions and rotations of a pose.
    pub fn world_pose(&self, pose: &LocalPose) -> GlobalPose {
        fk_rigid(&self.skeleton, pose.root_position_m, &pose.local_rotations)
    }
}

/// A pose as joint rotations: the root's world position and every joint's rotation relative to
/// its parent (the root's is its world rotation).
#[derive(Clone, Debug, PartialEq)]
pub struct LocalPose {
    /// Root world position (m).
    pub root_position_m: Vec3,
    /// Local rotation per joint, normalised.
    pub local_rotations: Vec<Quat>,
}

impl LocalPose {
    /// Decodes a wire pose for `skeleton`: one finite, non-zero quaternion per joint (normalised
    /// here) and a finite root position.
    pub fn from_wire(pose: &Pose, skeleton: &AvatarSkeleton) -> Result<Self, PoseError> {
        let bad = |message: String| PoseError::Pose(message);
        if pose.local_rotations.len() != skeleton.len() {
            return Err(bad(format!(
                "tick {}: {} rotations for {} joints",
                pose.tick,
                pose.local_rotations.len(),
                skeleton.len()
            )));
        }
        let root_position_m = Vec3::from(pose.root_position_m);
        if !root_position_m.is_finite() {
            return Err(bad(format!("tick {}: root position {root_position_m} is not finite", pose.tick)));
        }
        let mut local_rotations = Vec::with_capacity(pose.local_rotations.len());
        for (j, &[x, y, z, w]) in pose.local_rotations.iter().enumerate() {
            let q = Quat::from_xyzw(x, y, z, w);
            let length = q.length();
            if !length.is_finite() || length < 1e-6 {
                return Err(bad(format!(
                    "tick {}: joint {j} ({}) has rotation {:?}, not a rotation",
                    pose.tick,
                    skeleton.skeleton.names[j],
                    [x, y, z, w]
                )));
            }
            local_rotations.push(q / length);
        }
        Ok(Self { root_position_m, local_rotations })
    }

    /// The pose `weight` of the way from `self` to `to` (0 gives `self`, 1 gives `to`): root
    /// position lerped, each rotation nlerped the short way round. Poses of different lengths
    /// blend over the common joints and keep `self`'s others.
    pub fn interpolate(&self, to: &LocalPose, weight: f32) -> LocalPose {
        let weight = weight.clamp(0.0, 1.0);
        let mut local_rotations = self.local_rotations.clone();
        for (q, &target) in local_rotations.iter_mut().zip(&to.local_rotations) {
            *q = nlerp(*q, target, weight);
        }
        LocalPose { root_position_m: self.root_position_m.lerp(to.root_position_m, weight), local_rotations }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small humanoid lower body: root, spine, and two legs hip-knee-ankle-toe (Y up, facing
    /// +Z, left = +x), 0.45 m thighs and 0.42 m shins.
    pub(crate) fn legs_info() -> SkeletonInfo {
        let names = [
            "Hips",
            "Spine",
            "LeftUpLeg",
            "LeftLeg",
            "LeftFoot",
            "LeftToe",
            "RightUpLeg",
            "RightLeg",
            "RightFoot",
            "RightToe",
        ];
        SkeletonInfo {
            names: names.iter().map(|s| s.to_string()).collect(),
            parents: vec![-1, 0, 0, 2, 3, 4, 0, 6, 7, 8],
            offsets_m: vec![
                [0.0, 0.0, 0.0],
                [0.0, 0.1, 0.0],
                [0.1, -0.05, 0.0],
                [0.0, -0.45, 0.0],
                [0.0, -0.42, 0.0],
                [0.0, -0.05, 0.13],
                [-0.1, -0.05, 0.0],
                [0.0, -0.45, 0.0],
                [0.0, -0.42, 0.0],
                [0.0, -0.05, 0.13],
            ],
            hips: [2, 6],
            feet: [4, 8],
            toes: [5, 9],
        }
    }

    /// A slightly crouched standing pose of [`legs_info`] at `root_position_m`: knees bent forward.
    pub(crate) fn crouch(root_position_m: Vec3) -> LocalPose {
        let mut local_rotations = vec![Quat::IDENTITY; 10];
        for (hip, knee, ankle) in [(2, 3, 4), (6, 7, 8)] {
            local_rotations[hip] = Quat::from_rotation_x(-0.3);
            local_rotations[knee] = Quat::from_rotation_x(0.6);
            local_rotations[ankle] = Quat::from_rotation_x(-0.3);
        }
        LocalPose { root_position_m, local_rotations }
    }

    fn wire(pose: &LocalPose) -> Pose {
        Pose {
            tick: 4,
            input_seq: None,
            client_time_ms: None,
            server_time_ms: 0,
            root_position_m: pose.root_position_m.to_array(),
            root_rotation: pose.local_rotations[0].to_array(),
            local_rotations: pose.local_rotations.iter().map(|q| (*q * 2.0).to_array()).collect(),
            avatar: touchwalker_proto::AvatarInfo { origin_m: [0.0, 0.0], heading_rad: 0.0 },
            contacts: [true, true],
            foot_heights_m: [0.0, 0.0],
            dropped_poses: 0,
            next_input_by_ms: None,
        }
    }

    #[test]
    fn skeleton_info_gives_legs_and_forward_kinematics() {
        let skeleton = AvatarSkeleton::from_info(&legs_info()).unwrap();
        assert_eq!(skeleton.root, 0);
        assert_eq!(skeleton.legs[0], Leg { hip: 2, knee: 3, ankle: 4, toe: 5 });
        assert_eq!(skeleton.legs[1], Leg { hip: 6, knee: 7, ankle: 8, toe: 9 });
        let rest = LocalPose { root_position_m: Vec3::new(1.0, 0.92, 2.0), local_rotations: vec![Quat::IDENTITY; 10] };
        let world = skeleton.world_pose(&rest);
        assert!((world.positions_m[4] - Vec3::new(1.1, 0.0, 2.0)).length() < 1e-6, "{:?}", world.positions_m[4]);
        // Turned to face world +X, the left leg is at world -Z.
        let mut turned = rest.clone();
        turned.local_rotations[0] = Quat::from_rotation_y(std::f32::consts::FRAC_PI_2);
        let world = skeleton.world_pose(&turned);
        assert!((world.positions_m[4] - Vec3::new(1.0, 0.0, 1.9)).length() < 1e-6, "{:?}", world.positions_m[4]);
    }

    #[test]
    fn malformed_skeleton_info_is_refused_with_the_reason() {
        let mut short = legs_info();
        short.offsets_m.pop();
        let message = AvatarSkeleton::from_info(&short).unwrap_err().to_string();
        assert!(message.contains("10 names but 10 parents and 9 offsets"), "{message}");

        let mut late_parent = legs_info();
        late_parent.parents[3] = 5;
        let message = AvatarSkeleton::from_info(&late_parent).unwrap_err().to_string();
        assert!(message.contains("joint 3 (LeftLeg) has parent 5"), "{message}");

        let mut out_of_range = legs_info();
        out_of_range.toes[1] = 10;
        let message = AvatarSkeleton::from_info(&out_of_range).unwrap_err().to_string();
        assert!(message.contains("toes[1] = 10 is out of range"), "{message}");

        let mut wrong_hip = legs_info();
        wrong_hip.hips = [6, 2];
        let message = AvatarSkeleton::from_info(&wrong_hip).unwrap_err().to_string();
        assert!(message.contains("hips[0] is 6"), "{message}");
    }

    #[test]
    fn wire_pose_decodes_normalised_and_checks_its_length() {
        let skeleton = AvatarSkeleton::from_info(&legs_info()).unwrap();
        let pose = crouch(Vec3::new(0.0, 0.85, 0.0));
        let decoded = LocalPose::from_wire(&wire(&pose), &skeleton).unwrap();
        for (a, b) in decoded.local_rotations.iter().zip(&pose.local_rotations) {
            assert!(a.dot(*b) > 1.0 - 1e-6);
        }
        let mut short = wire(&pose);
        short.local_rotations.pop();
        let message = LocalPose::from_wire(&short, &skeleton).unwrap_err().to_string();
        assert!(message.contains("9 rotations for 10 joints"), "{message}");
        let mut zero = wire(&pose);
        zero.local_rotations[3] = [0.0; 4];
        let message = LocalPose::from_wire(&zero, &skeleton).unwrap_err().to_string();
        assert!(message.contains("joint 3 (LeftLeg)"), "{message}");
    }

    #[test]
    fn interpolation_blends_root_and_rotations() {
        let a = crouch(Vec3::new(0.0, 0.8, 0.0));
        let mut b = crouch(Vec3::new(0.2, 0.9, 0.4));
        b.local_rotations[3] = Quat::from_rotation_x(1.0);
        let start = a.interpolate(&b, 0.0);
        let end = a.interpolate(&b, 1.0);
        let mid = a.interpolate(&b, 0.5);
        assert_eq!(start.root_position_m, a.root_position_m);
        assert!((end.root_position_m - b.root_position_m).length() < 1e-6);
        assert!((mid.root_position_m - Vec3::new(0.1, 0.85, 0.2)).length() < 1e-6);
        let knee_angle = mid.local_rotations[3].to_axis_angle().1;
        assert!((knee_angle - 0.8).abs() < 1e-3, "halfway between 0.6 and 1.0 rad: {knee_angle}");
        // The short way round: q and -q are the same rotation.
        let mut flipped = a.clone();
        flipped.local_rotations[3] = -flipped.local_rotations[3];
        let same = a.interpolate(&flipped, 0.5);
        assert!(same.local_rotations[3].dot(a.local_rotations[3]).abs() > 1.0 - 1e-6);
    }
}
