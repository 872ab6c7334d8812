//! A motion clip prepared for learning and evaluation: every frame's world joint positions, local
//! rotations, avatar frame and foot contacts, posed on one reference skeleton.

use glam::{Vec2, Vec3};

use crate::avatar::AvatarFrame;
use crate::contact::{ContactThresholds, contact_labels, foot_point};
use crate::features::FrameState;
use crate::profile::JointRoles;
use crate::skeleton::{Motion, Skeleton, fk_rigid};

/// A clip as per-frame [`FrameState`]s.
#[derive(Clone, Debug)]
pub struct Clip {
    /// Clip name (the file stem).
    pub name: String,
    /// Frames per second.
    pub fps: f32,
    /// Per-frame states; `feet` holds the labelled contact positions.
    pub frames: Vec<FrameState>,
    /// Per-frame foot points `[left, right]`, world metres.
    pub foot_points_m: Vec<[Vec3; 2]>,
}

impl Clip {
    /// Poses `motion` on `skeleton` (its offsets for every joint but the root) and labels contacts.
    pub fn from_motion(
        name: &str,
        motion: &Motion,
        skeleton: &Skeleton,
        roles: JointRoles,
        thresholds: ContactThresholds,
    ) -> Self {
        let fps = 1.0 / motion.frame_time_secs;
        let globals: Vec<_> =
            motion.frames.iter().map(|f| fk_rigid(skeleton, f.translations_m[roles.pelvis], &f.rotations)).collect();
        let foot_points_m: Vec<[Vec3; 2]> = globals
            .iter()
            .map(|g| [0, 1].map(|side| foot_point(g.positions_m[roles.feet[side]], g.positions_m[roles.toes[side]])))
            .collect();
        let labels = [0, 1].map(|side| {
            let points: Vec<Vec3> = foot_points_m.iter().map(|p| p[side]).collect();
            contact_labels(&points, fps, thresholds)
        });
        let frames = globals
            .into_iter()
            .zip(&motion.frames)
            .enumerate()
            .map(|(t, (g, pose))| {
                let p = &g.positions_m;
                FrameState {
                    avatar: AvatarFrame::from_hips(p[roles.pelvis], p[roles.hips[0]], p[roles.hips[1]]),
                    feet: [0, 1].map(|side| {
                        labels[side][t].then(|| Vec2::new(foot_points_m[t][side].x, foot_points_m[t][side].z))
                    }),
                    joint_positions_m: g.positions_m,
                    joint_rotations: pose.rotations.clone(),
                }
            })
            .collect();
        Self { name: name.to_owned(), fps, frames, foot_points_m }
    }

    /// Fraction of frames in contact per foot `[left, right]`.
    pub fn contact_ratio(&self) -> [f32; 2] {
        let n = self.frames.len().max(1) as f32;
        [0, 1].map(|side| self.frames.iter().filter(|f| f.feet[side].is_some()).count() as f32 / n)
    }
}

/// The content label of a clip file name `dataset-{1|2}_{content}_{style}_{id}` (`walk`,
/// `walk-turn-left`, ...); the stem itself if it has no such shape.
pub fn content_of(name: &str) -> &str {
    let stem = name.trim_end_matches(".gz").trim_end_matches(".bvh");
    let mut parts = stem.split('_');
    match (parts.next(), parts.next()) {
        (Some(d), Some(content)) if d.starts_with("dataset-") => content,
        _ => stem,
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn content_from_bandai_names() {
        assert_eq!(super::content_of("dataset-2_walk-turn-left_elderly_012.bvh.gz"), "walk-turn-left");
        assert_eq!(super::content_of("mine.bvh"), "mine");
    }
}
