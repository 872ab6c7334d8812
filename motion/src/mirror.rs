//! Left/right mirroring of a motion across the world YZ plane (x -> -x), swapping left and right
//! joints. Each joint mirrors across its own local plane; which one is fitted once per skeleton
//! from its rest offsets and a sample motion, since datasets orient left and right joint frames
//! differently (Bandai's right limbs point along -x, its left ones along +x).

use glam::{Mat3, Quat, Vec3};
use serde::{Deserialize, Serialize};

use crate::skeleton::{Motion, MotionFrame};

/// How each joint mirrors: its partner and the signs of its local reflection (det = -1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MirrorMap {
    /// Mirror partner per joint (itself for centre joints).
    pub partners: Vec<usize>,
    /// Diagonal of each joint's local reflection.
    pub local_signs: Vec<[f32; 3]>,
}

const CANDIDATES: [[f32; 3]; 4] = [[-1.0, 1.0, 1.0], [1.0, -1.0, 1.0], [1.0, 1.0, -1.0], [-1.0, -1.0, -1.0]];
const WORLD_SIGNS: [f32; 3] = [-1.0, 1.0, 1.0];
const OFFSET_TOLERANCE_M: f32 = 0.01;

fn diag(signs: [f32; 3]) -> Mat3 {
    Mat3::from_diagonal(Vec3::from_array(signs))
}

impl MirrorMap {
    /// Fits the local reflections: each must map every child's offset onto the partner child's
    /// offset; where several do, the one whose mirrored rotations best match the partner's
    /// rotations in `sample` wins.
    pub fn fit(sample: &Motion, partners: Vec<usize>) -> Result<Self, String> {
        let s = &sample.skeleton;
        let mut local_signs = vec![[1.0f32; 3]; s.len()];
        for j in 0..s.len() {
            let fits_offsets = |signs: [f32; 3]| {
                s.children(j)
                    .all(|c| (diag(signs) * s.offsets_m[c] - s.offsets_m[partners[c]]).length() < OFFSET_TOLERANCE_M)
            };
            let parent_reflection = s.parents[j].map(|p| diag(local_signs[p])).unwrap_or(diag(WORLD_SIGNS));
            let score = |signs: [f32; 3]| -> f32 {
                sample
                    .frames
                    .iter()
                    .map(|f| {
                        let m = parent_reflection * Mat3::from_quat(f.rotations[partners[j]]) * diag(signs);
                        Quat::from_mat3(&m).dot(f.rotations[j]).abs()
                    })
                    .sum()
            };
            let best = CANDIDATES
                .into_iter()
                .filter(|c| fits_offsets(*c))
                .map(|c| (c, score(c)))
                .max_by(|a, b| a.1.total_cmp(&b.1))
                .ok_or_else(|| {
                    format!("joint `{}`: no reflection maps its children onto their mirror joints", s.names[j])
                })?;
            local_signs[j] = best.0;
        }
        Ok(Self { partners, local_signs })
    }
}

/// Mirrors `motion` across the world YZ plane with `map`.
pub fn mirror_motion(motion: &Motion, map: &MirrorMap) -> Motion {
    let s = &motion.skeleton;
    let frames = motion
        .frames
        .iter()
        .map(|f| {
            let mut translations_m = Vec::with_capacity(s.len());
            let mut rotations = Vec::with_capacity(s.len());
            for j in 0..s.len() {
                let partner = map.partners[j];
                let parent_reflection = s.parents[j].map(|p| diag(map.local_signs[p])).unwrap_or(diag(WORLD_SIGNS));
                let m = parent_reflection * Mat3::from_quat(f.rotations[partner]) * diag(map.local_signs[j]);
                rotations.push(Quat::from_mat3(&m).normalize());
                translations_m.push(parent_reflection * f.translations_m[partner]);
            }
            MotionFrame { translations_m, rotations }
        })
        .collect();
    Motion { skeleton: motion.skeleton.clone(), frame_time_secs: motion.frame_time_secs, frames }
}

/// Mirrors a world point across the YZ plane.
pub fn mirror_point(p: Vec3) -> Vec3 {
    Vec3::new(-p.x, p.y, p.z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clip::Clip;
    use crate::profile::SkeletonProfile;
    use std::path::Path;

    #[test]
    fn mirrored_clip_swaps_feet_contacts_and_facing() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../shared/data/bandai-namco-locomotion/dataset-2_walk-turn-left_normal_001.bvh.gz");
        let profile = SkeletonProfile::resolve("bandai").unwrap();
        let motion = profile.motion_from_bvh(&crate::bvh::read_bvh_file(&path).unwrap()).unwrap();
        let map = MirrorMap::fit(&motion, profile.mirror_partners(&motion.skeleton).unwrap()).unwrap();
        let mirrored = mirror_motion(&motion, &map);
        let roles = profile.roles(&motion.skeleton).unwrap();
        let clip = Clip::from_motion("a", &motion, &motion.skeleton, roles, Default::default());
        let mirror = Clip::from_motion("a", &mirrored, &motion.skeleton, roles, Default::default());
        let mut left_contacts = 0;
        for (a, b) in clip.frames.iter().zip(&mirror.frames) {
            for side in 0..2 {
                let foot = mirror_point(a.joint_positions_m[roles.feet[1 - side]]);
                assert!((foot - b.joint_positions_m[roles.feet[side]]).length() < 2e-3);
                assert_eq!(a.feet[1 - side].is_some(), b.feet[side].is_some());
            }
            left_contacts += usize::from(a.feet[0].is_some());
            assert!(crate::rotation::wrap_angle(a.avatar.heading_rad + b.avatar.heading_rad).abs() < 1e-3);
        }
        assert!(left_contacts > 10);
        // A left turn becomes a right turn.
        let turn = |c: &Clip| {
            crate::rotation::wrap_angle(c.frames.last().unwrap().avatar.heading_rad - c.frames[0].avatar.heading_rad)
        };
        assert!(turn(&clip) * turn(&mirror) < 0.0, "{} vs {}", turn(&clip), turn(&mirror));
        // Mirrored local rotations stay close to the partner's own (no flipped twists).
        let head = motion.skeleton.index_of("Head").unwrap();
        let same = clip
            .frames
            .iter()
            .zip(&mirror.frames)
            .filter(|(a, b)| a.joint_rotations[head].dot(b.joint_rotations[head]).abs() > 0.8)
            .count();
        assert!(same * 10 > clip.frames.len() * 9);
    }
}
