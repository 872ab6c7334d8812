//! The clip-rollout driver shared by `eval` and the rollout samples: runs the server's own
//! runtime over many clips at once, each seeded with its first k+1 frames and driven only by the
//! inputs TouchWalker-UI would send for it ([`clip_input`]), and shows every step to a visitor.

use indicatif::ProgressBar;
use touchwalker_motion::clip::Clip;
use touchwalker_motion::features::{FrameState, K};

use super::clips::clip_input;
use crate::runtime::{Engine, MotionState, PoseFrame, StepInput};

/// Where each step starts from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum History {
    /// The model's own output (autoregressive).
    Generated,
    /// The clip's own frames (teacher forced: the one-step error).
    Clip,
}

/// One clip's step, as the visitor sees it.
pub struct DrivenStep<'a> {
    /// Index of the clip in the driven list.
    pub clip: usize,
    /// The clip frame t the step starts from.
    pub t: usize,
    /// The input sent.
    pub input: &'a StepInput,
    /// The generated frame t.
    pub before: &'a FrameState,
    /// The generated frame t+1 (frame t again if the runtime refused the output).
    pub after: &'a FrameState,
    /// The pose the runtime gave (the kept state's if it refused the output).
    pub pose: PoseFrame,
    /// True if the runtime refused the model's output for this step.
    pub refused: bool,
    /// The x_t the runtime built for this step.
    pub features: &'a [f32],
}

/// Steps `engine` over all `clips` together until the longest ends (each clip stops at its
/// second-to-last frame), calling `visit` for every clip's every step.
pub fn drive_clips(
    engine: &mut Engine,
    clips: &[&Clip],
    history: History,
    progress: &ProgressBar,
    mut visit: impl FnMut(DrivenStep<'_>),
) {
    let input_size = engine.model.layout.input_size();
    let mut states: Vec<MotionState> = clips.iter().map(|c| engine.state_from_history(&c.frames[..=K])).collect();
    let longest = clips.iter().map(|c| c.frames.len()).max().unwrap_or(0);
    progress.set_length(longest as u64);
    for t in K..longest.saturating_sub(1) {
        progress.set_position(t as u64);
        let active: Vec<usize> = (0..clips.len()).filter(|&i| t + 1 < clips[i].frames.len()).collect();
        let inputs: Vec<StepInput> = active.iter().map(|&i| clip_input(clips[i], t)).collect();
        if history == History::Clip {
            for &i in &active {
                states[i] = engine.state_from_history(&clips[i].frames[t - K..=t]);
            }
        }
        let before: Vec<FrameState> = active.iter().map(|&i| states[i].current().clone()).collect();
        let mut refs: Vec<&mut MotionState> =
            states.iter_mut().zip(clips).filter(|(_, c)| t + 1 < c.frames.len()).map(|(s, _)| s).collect();
        let (results, _) = engine.step(&mut refs, &inputs);
        drop(refs);
        let features = engine.last_features();
        for (row, ((&i, result), (input, before))) in
            active.iter().zip(results).zip(inputs.iter().zip(&before)).enumerate()
        {
            let state = &states[i];
            let (pose, refused) = match result {
                Ok(pose) => (pose, false),
                Err(_) => (engine.pose(state), true),
            };
            let features = features.get(row * input_size..(row + 1) * input_size).unwrap_or(&[]);
            visit(DrivenStep { clip: i, t, input, before, after: state.current(), pose, refused, features });
        }
    }
}
