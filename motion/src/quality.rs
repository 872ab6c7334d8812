//! Clip-quality figures: the paper's FCPE, FCTE, MPJPE and FS (plus airborne shares) of generated
//! motion against the clip it follows. Owns [`ClipMetrics`] and the sums behind it; the tools'
//! `eval` drives a model and feeds every step in here.
//!
//! - FCPE: cm between a generated foot point and the input stance position, per foot per contact frame.
//! - FCTE: % of foot-frames whose generated contact state differs from the clip's.
//! - MPJPE: cm per joint, each pose in its own root (avatar) frame.
//! - FS: cm per frame that a generated foot moves horizontally while the clip's foot is planted.

use glam::Vec2;
use serde::{Deserialize, Serialize};

use crate::contact::foot_point;
use crate::features::FrameState;
use crate::profile::JointRoles;

/// The paper's full-model figures (FCPE cm, FCTE %, MPJPE cm, FS cm/frame).
pub const PAPER_FULL_MODEL: ClipMetrics = ClipMetrics {
    fcpe_cm: 7.04,
    fcte_pct: 24.42,
    mpjpe_cm: 17.47,
    fs_cm: 1.68,
    airborne_generated_pct: None,
    airborne_input_pct: None,
};

/// The quality figures of one clip, a content group or a whole evaluation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ClipMetrics {
    /// Foot contact position error (cm).
    pub fcpe_cm: f32,
    /// Foot contact timing error (%).
    pub fcte_pct: f32,
    /// Mean per-joint position error in the root frame (cm).
    pub mpjpe_cm: f32,
    /// Foot skating (cm per frame).
    pub fs_cm: f32,
    /// Frames with neither generated foot in contact (%): the airborne phases of running.
    pub airborne_generated_pct: Option<f32>,
    /// Frames with neither input foot in contact (%).
    pub airborne_input_pct: Option<f32>,
}

/// One generated step beside the clip it follows.
pub struct QualityStep<'a> {
    /// The stance feet the input asked for at t+1 (avatar-local ground x, z in frame {t}).
    pub asked_feet: [Option<Vec2>; 2],
    /// The generated frame t the step started from.
    pub generated_before: &'a FrameState,
    /// The generated frame t+1.
    pub generated: &'a FrameState,
    /// The generated contacts of t+1 `[left, right]`.
    pub generated_contacts: [bool; 2],
    /// The clip's frame t.
    pub truth_before: &'a FrameState,
    /// The clip's frame t+1.
    pub truth: &'a FrameState,
}

/// Sums behind the figures, so groups add up frame-weighted.
#[derive(Clone, Copy, Debug, Default)]
pub struct QualitySums {
    contact_error_cm: f64,
    contact_frames: usize,
    timing_mismatches: usize,
    foot_frames: usize,
    joint_error_cm: f64,
    pose_frames: usize,
    skate_cm: f64,
    planted_frames: usize,
    airborne_generated: usize,
    airborne_input: usize,
}

impl QualitySums {
    /// Adds another group's sums.
    pub fn add(&mut self, o: &QualitySums) {
        self.contact_error_cm += o.contact_error_cm;
        self.contact_frames += o.contact_frames;
        self.timing_mismatches += o.timing_mismatches;
        self.foot_frames += o.foot_frames;
        self.joint_error_cm += o.joint_error_cm;
        self.pose_frames += o.pose_frames;
        self.skate_cm += o.skate_cm;
        self.planted_frames += o.planted_frames;
        self.airborne_generated += o.airborne_generated;
        self.airborne_input += o.airborne_input;
    }

    /// Adds one generated step.
    pub fn add_step(&mut self, step: &QualityStep, roles: JointRoles) {
        let points = |f: &FrameState| {
            [0, 1].map(|s| foot_point(f.joint_positions_m[roles.feet[s]], f.joint_positions_m[roles.toes[s]]))
        };
        let (generated, previous, truth) = (step.generated, step.generated_before, step.truth);
        let (gen_feet, gen_prev_feet) = (points(generated), points(previous));
        for s in 0..2 {
            if let Some(target) = step.asked_feet[s] {
                let local = previous.avatar.local_from_world_point(gen_feet[s]);
                self.contact_error_cm += f64::from((Vec2::new(local.x, local.z) - target).length() * 100.0);
                self.contact_frames += 1;
            }
            self.timing_mismatches += usize::from(step.generated_contacts[s] != truth.feet[s].is_some());
            self.foot_frames += 1;
            if truth.feet[s].is_some() && step.truth_before.feet[s].is_some() {
                let moved = gen_feet[s] - gen_prev_feet[s];
                self.skate_cm += f64::from(Vec2::new(moved.x, moved.z).length() * 100.0);
                self.planted_frames += 1;
            }
        }
        let error: f32 = generated
            .joint_positions_m
            .iter()
            .zip(&truth.joint_positions_m)
            .map(|(g, r)| {
                (generated.avatar.local_from_world_point(*g) - truth.avatar.local_from_world_point(*r)).length()
            })
            .sum::<f32>()
            / generated.joint_positions_m.len() as f32;
        self.airborne_generated += usize::from(!step.generated_contacts[0] && !step.generated_contacts[1]);
        self.airborne_input += usize::from(step.asked_feet.iter().all(Option::is_none));
        self.joint_error_cm += f64::from(error * 100.0);
        self.pose_frames += 1;
    }

    /// The figures these sums give.
    pub fn metrics(&self) -> ClipMetrics {
        let ratio = |a: f64, n: usize| if n == 0 { 0.0 } else { (a / n as f64) as f32 };
        ClipMetrics {
            fcpe_cm: ratio(self.contact_error_cm, self.contact_frames),
            fcte_pct: 100.0 * ratio(self.timing_mismatches as f64, self.foot_frames),
            mpjpe_cm: ratio(self.joint_error_cm, self.pose_frames),
            fs_cm: ratio(self.skate_cm, self.planted_frames),
            airborne_generated_pct: Some(100.0 * ratio(self.airborne_generated as f64, self.pose_frames)),
            airborne_input_pct: Some(100.0 * ratio(self.airborne_input as f64, self.pose_frames)),
        }
    }
}

/// The paper's content groups for a Bandai content label.
pub fn content_group(content: &str) -> &'static str {
    match content {
        "walk" => "walk",
        "run" => "run",
        "walk-turn-left" | "walk-turn-right" => "turns",
        "walk-left" | "walk-right" => "side steps",
        "walk-back" => "backwards",
        "dash" => "dash",
        _ => "other",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::avatar::AvatarFrame;
    use glam::{Quat, Vec3};

    fn standing(x: f32) -> FrameState {
        FrameState {
            avatar: AvatarFrame { origin_m: Vec2::new(x, 0.0), heading_rad: 0.0 },
            joint_positions_m: vec![Vec3::new(x, 0.9, 0.0), Vec3::new(x, 0.05, 0.0), Vec3::new(x, 0.0, 0.1)],
            joint_rotations: vec![Quat::IDENTITY; 3],
            feet: [Some(Vec2::new(x, 0.05)), None],
        }
    }

    #[test]
    fn a_generated_copy_of_the_clip_scores_zero_and_a_sliding_foot_skates() {
        let roles = JointRoles { pelvis: 0, hips: [0, 0], feet: [1, 1], toes: [2, 2] };
        let (now, next) = (standing(0.0), standing(0.0));
        let asked = [Some(Vec2::new(0.0, 0.05)), None];
        let exact = QualityStep {
            asked_feet: asked,
            generated_before: &now,
            generated: &next,
            generated_contacts: [true, false],
            truth_before: &now,
            truth: &next,
        };
        let mut sums = QualitySums::default();
        sums.add_step(&exact, roles);
        let m = sums.metrics();
        assert_eq!((m.fcpe_cm, m.fcte_pct, m.mpjpe_cm, m.fs_cm), (0.0, 0.0, 0.0, 0.0));
        let slid = standing(0.1);
        let mut sliding = QualitySums::default();
        sliding.add_step(&QualityStep { generated: &slid, ..exact }, roles);
        let m = sliding.metrics();
        assert!((m.fs_cm - 10.0).abs() < 1e-3 && (m.fcpe_cm - 10.0).abs() < 1e-3, "{m:?}");
        assert_eq!(m.airborne_generated_pct, Some(0.0));
    }
}
