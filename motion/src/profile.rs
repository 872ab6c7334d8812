//! Skeleton profiles: per-dataset facts as data (TOML), not code — which joints are the pelvis,
//! hips, feet and toes, which to drop, the up axis and the unit. Built in: `bandai`, `lafan1`.

use std::path::Path;

use glam::Quat;
use serde::{Deserialize, Serialize};

use crate::bvh::Bvh;
use crate::skeleton::{Motion, MotionFrame, Skeleton};

/// The joints the motion core needs by role, as indices into a skeleton. Pairs are `[left, right]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct JointRoles {
    /// The pelvis (root) joint.
    pub pelvis: usize,
    /// Hip joints.
    pub hips: [usize; 2],
    /// Ankle joints.
    pub feet: [usize; 2],
    /// Toe joints.
    pub toes: [usize; 2],
}

/// A dataset's skeleton conventions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkeletonProfile {
    /// Profile name.
    pub name: String,
    /// Who made the data, as attribution must read.
    #[serde(default)]
    pub attribution: String,
    /// The data's licence.
    #[serde(default)]
    pub licence: String,
    /// Metres per file unit (0.01 for centimetres).
    pub unit_m: f32,
    /// `"y"` or `"z"`: the file's up axis; motion is converted to Y up.
    pub up_axis: String,
    /// Joints to fold away: a root with one child, or a leaf.
    #[serde(default)]
    pub drop: Vec<String>,
    /// Pelvis joint name (must be the root after dropping).
    pub pelvis: String,
    /// `[left, right]` hip joint names.
    pub hips: [String; 2],
    /// `[left, right]` ankle joint names.
    pub feet: [String; 2],
    /// `[left, right]` toe joint names.
    pub toes: [String; 2],
    /// `[left, right]` name parts that tell the sides apart, for mirroring.
    pub side_markers: [String; 2],
}

/// A profile that cannot be loaded or does not fit a skeleton.
#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    /// Neither a built-in name nor a readable file.
    #[error("unknown profile `{0}` (built in: bandai, lafan1; or give a .toml file)")]
    Unknown(String),
    /// The file is not a valid profile.
    #[error("profile {path}: {message}")]
    Invalid {
        /// File.
        path: String,
        /// Why.
        message: String,
    },
    /// The skeleton lacks a joint the profile names, or has the wrong shape.
    #[error("skeleton does not fit profile `{profile}`: {message}")]
    Mismatch {
        /// Profile name.
        profile: String,
        /// Why.
        message: String,
    },
}

impl SkeletonProfile {
    /// A built-in profile by name, or a TOML file by path.
    pub fn resolve(name_or_path: &str) -> Result<Self, ProfileError> {
        let builtin = match name_or_path {
            "bandai" => Some(include_str!("../profiles/bandai.toml")),
            "lafan1" => Some(include_str!("../profiles/lafan1.toml")),
            _ => None,
        };
        if let Some(text) = builtin {
            return Self::parse(text, name_or_path);
        }
        let path = Path::new(name_or_path);
        if !path.is_file() {
            return Err(ProfileError::Unknown(name_or_path.into()));
        }
        let text = std::fs::read_to_string(path)
            .map_err(|e| ProfileError::Invalid { path: name_or_path.into(), message: e.to_string() })?;
        Self::parse(&text, name_or_path)
    }

    /// Parses profile TOML; `origin` labels errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self, ProfileError> {
        let profile: Self =
            toml::from_str(text).map_err(|e| ProfileError::Invalid { path: origin.into(), message: e.to_string() })?;
        if !(profile.unit_m > 0.0 && profile.unit_m.is_finite()) {
            return Err(ProfileError::Invalid { path: origin.into(), message: "unit_m must be positive".into() });
        }
        if !matches!(profile.up_axis.as_str(), "y" | "z") {
            return Err(ProfileError::Invalid {
                path: origin.into(),
                message: "up_axis must be \"y\" or \"z\"".into(),
            });
        }
        Ok(profile)
    }

    fn mismatch(&self, message: String) -> ProfileError {
        ProfileError::Mismatch { profile: self.name.clone(), message }
    }

    /// Converts a parsed file to a Y-up motion in metres with the dropped joints folded away.
    pub fn motion_from_bvh(&self, bvh: &Bvh) -> Result<Motion, ProfileError> {
        let mut motion = bvh.to_motion(self.unit_m);
        for name in &self.drop {
            let joint = motion
                .skeleton
                .index_of(name)
                .ok_or_else(|| self.mismatch(format!("joint `{name}` to drop is not in the file")))?;
            drop_joint(&mut motion, joint).map_err(|m| self.mismatch(m))?;
        }
        if self.up_axis == "z" {
            let z_up_to_y_up = Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2);
            let root = root_of(&motion.skeleton);
            for frame in &mut motion.frames {
                frame.translations_m[root] = z_up_to_y_up * frame.translations_m[root];
                frame.rotations[root] = z_up_to_y_up * frame.rotations[root];
            }
        }
        let roles = self.roles(&motion.skeleton)?;
        if motion.skeleton.parents[roles.pelvis].is_some() {
            return Err(self.mismatch(format!("pelvis `{}` is not the root after dropping joints", self.pelvis)));
        }
        Ok(motion)
    }

    /// Finds the joints by role in `skeleton`.
    pub fn roles(&self, skeleton: &Skeleton) -> Result<JointRoles, ProfileError> {
        let find = |name: &str| {
            skeleton.index_of(name).ok_or_else(|| {
                self.mismatch(format!("no joint named `{name}` (joints: {})", skeleton.names.join(", ")))
            })
        };
        let pair =
            |names: &[String; 2]| -> Result<[usize; 2], ProfileError> { Ok([find(&names[0])?, find(&names[1])?]) };
        Ok(JointRoles {
            pelvis: find(&self.pelvis)?,
            hips: pair(&self.hips)?,
            feet: pair(&self.feet)?,
            toes: pair(&self.toes)?,
        })
    }

    /// For each joint, the index of its mirror partner (itself for centre joints).
    pub fn mirror_partners(&self, skeleton: &Skeleton) -> Result<Vec<usize>, ProfileError> {
        let [left, right] = &self.side_markers;
        skeleton
            .names
            .iter()
            .map(|name| {
                let partner = if name.contains(left.as_str()) {
                    name.replace(left.as_str(), right)
                } else if name.contains(right.as_str()) {
                    name.replace(right.as_str(), left)
                } else {
                    name.clone()
                };
                skeleton
                    .index_of(&partner)
                    .ok_or_else(|| self.mismatch(format!("`{name}` has no mirror joint `{partner}`")))
            })
            .collect()
    }
}

fn root_of(skeleton: &Skeleton) -> usize {
    skeleton.parents.iter().position(Option::is_none).unwrap_or(0)
}

/// Removes `joint`: a root with exactly one child (its transform folds into the child) or a leaf.
fn drop_joint(motion: &mut Motion, joint: usize) -> Result<(), String> {
    let skeleton = &motion.skeleton;
    let children: Vec<usize> = skeleton.children(joint).collect();
    let name = skeleton.names[joint].clone();
    match (skeleton.parents[joint], children.as_slice()) {
        (None, [child]) => {
            let child = *child;
            for frame in &mut motion.frames {
                let (t, q) = (frame.translations_m[joint], frame.rotations[joint]);
                frame.translations_m[child] = t + q * frame.translations_m[child];
                frame.rotations[child] = q * frame.rotations[child];
            }
            let s = &mut motion.skeleton;
            s.offsets_m[child] = s.offsets_m[joint] + s.offsets_m[child];
        }
        (_, []) => {}
        _ => return Err(format!("joint `{name}` can be dropped only if it is a root with one child, or a leaf")),
    }
    let remap = |p: Option<usize>| -> Option<usize> {
        match p {
            Some(p) if p == joint => None,
            Some(p) if p > joint => Some(p - 1),
            other => other,
        }
    };
    let s = &mut motion.skeleton;
    s.names.remove(joint);
    s.parents.remove(joint);
    s.offsets_m.remove(joint);
    s.end_sites_m.remove(joint);
    s.parents = s.parents.iter().map(|&p| remap(p)).collect();
    for frame in &mut motion.frames {
        let MotionFrame { translations_m, rotations } = frame;
        translations_m.remove(joint);
        rotations.remove(joint);
    }
    Ok(())
}

/// Mean over frames of the distance between each non-root joint's translation and its offset:
/// how far a file's per-frame translations leave the rigid skeleton (metres).
pub fn mean_translation_drift_m(motion: &Motion) -> f32 {
    let mut total = 0.0;
    let mut count = 0usize;
    for frame in &motion.frames {
        for (j, t) in frame.translations_m.iter().enumerate() {
            if motion.skeleton.parents[j].is_some() {
                total += (*t - motion.skeleton.offsets_m[j]).length();
                count += 1;
            }
        }
    }
    if count == 0 { 0.0 } else { total / count as f32 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bvh::read_bvh_str;
    use crate::skeleton::fk_rigid;
    use glam::Vec3;

    /// A two-frame BVH with LaFAN1's hierarchy and channel layout, written here by hand.
    pub(crate) fn lafan1_bvh() -> String {
        let legs = |side: &str, x: f32| {
            format!(
                "  JOINT {side}UpLeg\n  {{\n    OFFSET {x} -5 0\n    CHANNELS 3 Zrotation Yrotation Xrotation\n    JOINT {side}Leg\n    {{\n      OFFSET 0 -43 0\n      CHANNELS 3 Zrotation Yrotation Xrotation\n      JOINT {side}Foot\n      {{\n        OFFSET 0 -42 0\n        CHANNELS 3 Zrotation Yrotation Xrotation\n        JOINT {side}Toe\n        {{\n          OFFSET 0 -8 12\n          CHANNELS 3 Zrotation Yrotation Xrotation\n          End Site\n          {{\n            OFFSET 0 0 4\n          }}\n        }}\n      }}\n    }}\n  }}\n"
            )
        };
        let arm = |side: &str, x: f32| {
            format!(
                "        JOINT {side}Shoulder\n        {{\n          OFFSET {x} 10 0\n          CHANNELS 3 Zrotation Yrotation Xrotation\n          JOINT {side}Arm\n          {{\n            OFFSET {} 0 0\n            CHANNELS 3 Zrotation Yrotation Xrotation\n            JOINT {side}ForeArm\n            {{\n              OFFSET {} 0 0\n              CHANNELS 3 Zrotation Yrotation Xrotation\n              JOINT {side}Hand\n              {{\n                OFFSET {} 0 0\n                CHANNELS 3 Zrotation Yrotation Xrotation\n              }}\n            }}\n          }}\n        }}\n",
                x * 3.0,
                x * 6.0,
                x * 5.0
            )
        };
        let mut text = String::from(
            "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 95 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation\n",
        );
        text += &legs("Left", 10.0);
        text += &legs("Right", -10.0);
        text += "  JOINT Spine\n  {\n    OFFSET 0 10 0\n    CHANNELS 3 Zrotation Yrotation Xrotation\n    JOINT Spine1\n    {\n      OFFSET 0 12 0\n      CHANNELS 3 Zrotation Yrotation Xrotation\n      JOINT Spine2\n      {\n        OFFSET 0 12 0\n        CHANNELS 3 Zrotation Yrotation Xrotation\n        JOINT Neck\n        {\n          OFFSET 0 15 0\n          CHANNELS 3 Zrotation Yrotation Xrotation\n          JOINT Head\n          {\n            OFFSET 0 10 0\n            CHANNELS 3 Zrotation Yrotation Xrotation\n          }\n        }\n";
        text += &arm("Left", 5.0);
        text += &arm("Right", -5.0);
        text += "      }\n    }\n  }\n}\nMOTION\nFrames: 2\nFrame Time: 0.0333333\n";
        let channels = 6 + 21 * 3;
        for frame in 0..2 {
            let mut values = vec!["0".to_owned(); channels];
            values[0] = format!("{}", frame * 3);
            values[1] = "95".into();
            values[3] = "90".into(); // Zrotation of the root
            text += &values.join(" ");
            text += "\n";
        }
        text
    }

    #[test]
    fn lafan1_profile_fits_a_lafan1_hierarchy() {
        let bvh = read_bvh_str(&lafan1_bvh(), "lafan1.bvh").unwrap();
        assert_eq!(bvh.joints.len(), 22);
        let profile = SkeletonProfile::resolve("lafan1").unwrap();
        let motion = profile.motion_from_bvh(&bvh).unwrap();
        let roles = profile.roles(&motion.skeleton).unwrap();
        assert_eq!(motion.skeleton.names[roles.feet[0]], "LeftFoot");
        let partners = profile.mirror_partners(&motion.skeleton).unwrap();
        assert_eq!(motion.skeleton.names[partners[roles.toes[1]]], "LeftToe");
        // Root turned 90 degrees about Z: the left hip (+x offset) ends up above the pelvis.
        let g = fk_rigid(&motion.skeleton, motion.frames[1].translations_m[0], &motion.frames[1].rotations);
        assert!((g.positions_m[0] - Vec3::new(0.03, 0.95, 0.0)).length() < 1e-5);
        assert!(
            (g.positions_m[roles.hips[0]] - Vec3::new(0.08, 1.05, 0.0)).length() < 1e-5,
            "{:?}",
            g.positions_m[roles.hips[0]]
        );
    }

    #[test]
    fn bandai_profile_drops_the_static_root() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../shared/data/bandai-namco-locomotion/dataset-1_walk_normal_001.bvh.gz");
        let bvh = crate::bvh::read_bvh_file(&path).unwrap();
        let profile = SkeletonProfile::resolve("bandai").unwrap();
        let motion = profile.motion_from_bvh(&bvh).unwrap();
        assert_eq!(motion.skeleton.len(), 21);
        assert_eq!(motion.skeleton.names[0], "Hips");
        assert!(mean_translation_drift_m(&motion) < 1e-3);
    }

    #[test]
    fn unknown_profiles_and_missing_joints_are_named() {
        assert!(SkeletonProfile::resolve("nope").unwrap_err().to_string().contains("unknown profile `nope`"));
        let bvh = read_bvh_str(&lafan1_bvh(), "lafan1.bvh").unwrap();
        let err = SkeletonProfile::resolve("bandai").unwrap().motion_from_bvh(&bvh).unwrap_err();
        assert!(err.to_string().contains("`joint_Root`"), "{err}");
    }
}
