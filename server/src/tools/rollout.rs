//! Rollout samples for training against drift (DAgger-style): a model runs autoregressively on
//! each clip through the server's own runtime ([`super::drive`]), driven by the clip's inputs as
//! in `eval`; every step yields x_t built from the *generated* history (exactly as the runtime
//! builds it) and, as its target, the clip's next frame placed relative to the generated frame
//! {t}: the GT step and pose, with the stance foot where the input put it, and the clip's own
//! joint velocities.

use touchwalker_motion::clip::Clip;
use touchwalker_motion::features;

use super::drive::{DrivenStep, History, drive_clips};
use crate::runtime::Engine;

/// Runs `engine` over all `clips` at once and appends each clip's rollout samples to `x` and `y`;
/// returns each clip's sample frames t, in the order written.
pub fn rollout_samples(
    engine: &mut Engine,
    clips: &[&Clip],
    x: &mut Vec<f32>,
    y: &mut Vec<f32>,
    progress: &indicatif::ProgressBar,
) -> Vec<Vec<usize>> {
    let output_size = engine.model.layout.output_size();
    let v_segment = engine.model.layout.segment(false, "v");
    let v = v_segment.offset..v_segment.offset + v_segment.size;
    // Rows gathered per clip, then written clip by clip.
    let mut rows_x: Vec<Vec<f32>> = vec![Vec::new(); clips.len()];
    let mut rows_y: Vec<Vec<f32>> = vec![Vec::new(); clips.len()];
    let mut frames: Vec<Vec<usize>> = vec![Vec::new(); clips.len()];
    drive_clips(engine, clips, History::Generated, progress, |step: DrivenStep| {
        let (i, t, current) = (step.clip, step.t, step.before);
        let clip = clips[i];
        let gt_frame = &clip.frames[t].avatar;
        let target = clip.frames[t + 1].relative_to(gt_frame).placed_in(&current.avatar);
        rows_x[i].extend_from_slice(step.features);
        let start = rows_y[i].len();
        features::build_target(current, &target, clip.fps, &mut rows_y[i]);
        // Velocities stay the clip's own (not the jump from the generated pose to the target).
        let gt_now = clip.frames[t].relative_to(gt_frame).placed_in(&current.avatar);
        let mut own = Vec::with_capacity(output_size);
        features::build_target(&gt_now, &target, clip.fps, &mut own);
        rows_y[i][start + v.start..start + v.end].copy_from_slice(&own[v.clone()]);
        frames[i].push(t);
    });
    for i in 0..clips.len() {
        x.extend_from_slice(&rows_x[i]);
        y.extend_from_slice(&rows_y[i]);
    }
    frames
}
