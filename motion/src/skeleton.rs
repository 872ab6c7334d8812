//! Joint hierarchies, poses and forward kinematics. Units are metres; joints are ordered so that
//! every parent comes before its children.

use glam::{Quat, Vec3};
use serde::{Deserialize, Serialize};

/// A joint hierarchy with rest offsets (metres, in the parent's frame).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Skeleton {
    /// Joint names, unique.
    pub names: Vec<String>,
    /// Parent index of each joint; `None` for the root.
    pub parents: Vec<Option<usize>>,
    /// Offset of each joint from its parent at rest, in metres.
    pub offsets_m: Vec<Vec3>,
    /// End-site offset per joint, where the file gives one (kept for writing).
    pub end_sites_m: Vec<Option<Vec3>>,
}

impl Skeleton {
    /// Number of joints.
    pub fn len(&self) -> usize {
        self.names.len()
    }

    /// True if there are no joints.
    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    /// Index of the joint called `name`.
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }

    /// Children of `joint`, in order.
    pub fn children(&self, joint: usize) -> impl Iterator<Item = usize> + '_ {
        self.parents.iter().enumerate().filter(move |(_, p)| **p == Some(joint)).map(|(i, _)| i)
    }
}

/// One frame of a [`Motion`] (not the wire `Pose` a client renders): each joint's local
/// translation (metres) and local rotation. The root's are in world space.
#[derive(Clone, Debug, PartialEq)]
pub struct MotionFrame {
    /// Local translation of each joint from its parent (metres).
    pub translations_m: Vec<Vec3>,
    /// Local rotation of each joint relative to its parent.
    pub rotations: Vec<Quat>,
}

/// A skeleton and a sequence of poses at a fixed rate.
#[derive(Clone, Debug, PartialEq)]
#[allow(missing_docs)] // fields named for what they hold go undocumented
pub struct Motion {
    /// The hierarchy all frames share.
    pub skeleton: Skeleton,
    /// Seconds per frame.
    pub frame_time_secs: f32,
    pub frames: Vec<MotionFrame>,
}

/// World-space joint transforms of one pose.
#[derive(Clone, Debug, PartialEq)]
pub struct GlobalPose {
    /// World position of each joint (metres).
    pub positions_m: Vec<Vec3>,
    /// World rotation of each joint.
    pub rotations: Vec<Quat>,
}

/// Forward kinematics: world positions and rotations from local ones. `translations_m` gives each
/// joint's local translation; pass the skeleton offsets for all but the root to pose a rigid body.
pub fn fk(parents: &[Option<usize>], translations_m: &[Vec3], rotations: &[Quat]) -> GlobalPose {
    let n = parents.len();
    let mut positions_m = Vec::with_capacity(n);
    let mut world_rotations: Vec<Quat> = Vec::with_capacity(n);
    for j in 0..n {
        match parents[j] {
            None => {
                positions_m.push(translations_m[j]);
                world_rotations.push(rotations[j]);
            }
            Some(p) => {
                positions_m.push(positions_m[p] + world_rotations[p] * translations_m[j]);
                world_rotations.push(world_rotations[p] * rotations[j]);
            }
        }
    }
    GlobalPose { positions_m, rotations: world_rotations }
}

/// Forward kinematics of a rigid skeleton: the root at `root_position_m`, every other joint at its
/// rest offset, rotations as given (the root's in world space).
pub fn fk_rigid(skeleton: &Skeleton, root_position_m: Vec3, rotations: &[Quat]) -> GlobalPose {
    let mut translations = skeleton.offsets_m.clone();
    if let Some(root) = skeleton.parents.iter().position(Option::is_none) {
        translations[root] = root_position_m;
    }
    fk(&skeleton.parents, &translations, rotations)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::FRAC_PI_2;

    fn chain() -> Skeleton {
        Skeleton {
            names: vec!["a".into(), "b".into(), "c".into()],
            parents: vec![None, Some(0), Some(1)],
            offsets_m: vec![Vec3::ZERO, Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, 2.0, 0.0)],
            end_sites_m: vec![None; 3],
        }
    }

    #[test]
    fn fk_on_a_hand_made_chain() {
        let s = chain();
        // Root at (0,1,0) turned 90 degrees about Y; the middle joint bends 90 degrees about Z.
        let rotations = [Quat::from_rotation_y(FRAC_PI_2), Quat::from_rotation_z(FRAC_PI_2), Quat::IDENTITY];
        let g = fk_rigid(&s, Vec3::new(0.0, 1.0, 0.0), &rotations);
        // b = root + Ry(90) (1,0,0) = (0,1,-1); c = b + Ry(90) Rz(90) (0,2,0) = b + Ry(90)(-2,0,0) = (0,1,1)
        assert!((g.positions_m[1] - Vec3::new(0.0, 1.0, -1.0)).length() < 1e-6);
        assert!((g.positions_m[2] - Vec3::new(0.0, 1.0, 1.0)).length() < 1e-6, "{:?}", g.positions_m);
        assert_eq!(s.children(0).collect::<Vec<_>>(), vec![1]);
    }
}
