//! Rollout samples for training against drift (DAgger-style): a model runs autoregressively on
//! each clip through the server's own runtime, driven by the clip's inputs as in `eval`; every
//! step yields x_t built from the *generated* history (exactly as the runtime builds it) and, as
//! its target, the clip's next frame placed relative to the generated frame {t}: the GT step and
//! pose, with the stance foot where the input put it, and the clip's own joint velocities.

use touchwalker_motion::clip::Clip;
use touchwalker_motion::features::{self, FrameState, K};

use crate::eval::clip_input;
use crate::runtime::{Engine, MotionState, StepInput};

/// Runs `engine` over all `clips` at once and appends each clip's rollout samples to `x` and `y`;
/// returns each clip's sample frames t, in the order written.
pub fn rollout_samples(
    engine: &mut Engine,
    clips: &[&Clip],
    x: &mut Vec<f32>,
    y: &mut Vec<f32>,
    progress: &indicatif::ProgressBar,
) -> Vec<Vec<usize>> {
    let input_size = engine.model.layout.input_size();
    let output_size = engine.model.layout.output_size();
    let v_segment = engine.model.layout.segment(false, "v");
    let v = v_segment.offset..v_segment.offset + v_segment.size;
    let mut states: Vec<MotionState> = clips.iter().map(|c| engine.state_from_history(&c.frames[..=K])).collect();
    // Rows gathered per clip, then written clip by clip.
    let mut rows_x: Vec<Vec<f32>> = vec![Vec::new(); clips.len()];
    let mut rows_y: Vec<Vec<f32>> = vec![Vec::new(); clips.len()];
    let mut frames: Vec<Vec<usize>> = vec![Vec::new(); clips.len()];
    let longest = clips.iter().map(|c| c.frames.len()).max().unwrap_or(0);
    progress.set_length(longest as u64);
    for t in K..longest.saturating_sub(1) {
        progress.set_position(t as u64);
        let active: Vec<usize> = (0..clips.len()).filter(|&i| t + 1 < clips[i].frames.len()).collect();
        let inputs: Vec<StepInput> = active.iter().map(|&i| clip_input(clips[i], t)).collect();
        let before: Vec<FrameState> = active.iter().map(|&i| states[i].current().clone()).collect();
        let mut refs: Vec<&mut MotionState> =
            states.iter_mut().zip(clips).filter(|(_, c)| t + 1 < c.frames.len()).map(|(s, _)| s).collect();
        engine.step(&mut refs, &inputs);
        drop(refs);
        let stepped = engine.last_features();
        for (row, (&i, current)) in active.iter().zip(&before).enumerate() {
            let clip = clips[i];
            let gt_frame = &clip.frames[t].avatar;
            let target = clip.frames[t + 1].relative_to(gt_frame).placed_in(&current.avatar);
            rows_x[i].extend_from_slice(&stepped[row * input_size..(row + 1) * input_size]);
            let start = rows_y[i].len();
            features::build_target(current, &target, clip.fps, &mut rows_y[i]);
            // Velocities stay the clip's own (not the jump from the generated pose to the target).
            let gt_now = clip.frames[t].relative_to(gt_frame).placed_in(&current.avatar);
            let mut own = Vec::with_capacity(output_size);
            features::build_target(&gt_now, &target, clip.fps, &mut own);
            rows_y[i][start + v.start..start + v.end].copy_from_slice(&own[v.clone()]);
            frames[i].push(t);
        }
    }
    for i in 0..clips.len() {
        x.extend_from_slice(&rows_x[i]);
        y.extend_from_slice(&rows_y[i]);
    }
    frames
}
