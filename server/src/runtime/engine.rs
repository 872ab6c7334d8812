//! The autoregressive step, batched over sessions: input -> x_t (shared feature code) -> one
//! MotionNet call for every session -> decode -> new frame {t+1} from the predicted hips ->
//! exponential smoothing -> history and pose. A session whose input or prediction is bad keeps its
//! last good state; the others step on.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use glam::{Quat, Vec2, Vec3};
use touchwalker_motion::AvatarFrame;
use touchwalker_motion::contact::foot_point;
use touchwalker_motion::features::{self, FrameState, HISTORY, K, Prediction};
use touchwalker_motion::rotation::{nlerp, wrap_angle};

use super::model::{Model, ModelError};

/// How far the held facing target may lead the avatar's heading beyond this frame's asked turn
/// (rad): enough to steer a drifting heading back, little enough that releasing the joystick
/// stops the turn at once. Without it a straight finger walk curved by ~0.8 rad per 10 s; with it
/// the validation figures move by under 4 % (docs/evaluation.md).
pub const MAX_FACING_CORRECTION_RAD: f32 = 0.05;

/// How far a stance foot may move between two steps and still be the same stance (m): a foot
/// that jumps farther was lifted and put down elsewhere, so it is stepped as a swing first and
/// lands at the next step (the model never saw a planted foot teleport).
pub const MAX_STANCE_MOVE_M: f32 = 0.5;

/// One frame of user input, in the avatar's current frame {t}.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepInput {
    /// Each touched (stance) foot's avatar-local ground position (x = left, z = forward), `None`
    /// for a foot in swing.
    pub feet: [Option<Vec2>; 2],
    /// How far to turn the facing target this frame (radians, positive turns left toward +x;
    /// clamped per frame); `None` or 0 holds it. The session keeps the target, so an avatar
    /// whose heading drifts while walking straight is steered back to it.
    pub turn_rad: Option<f32>,
    /// The step (frame count) whose avatar frame `feet` are in; `None`: the current one. Feet
    /// given in an earlier frame are moved into the current one through the ground: the stepper
    /// uses it when a tick reuses an input, so a planted foot stays in place.
    pub frame_tick: Option<u64>,
    /// The movement stick of a joystick session (avatar frame: x = left, z = front; length =
    /// deflection, at most 1); `None` for TouchWalker sessions, which MotionNet steps by `feet`.
    pub stick: Option<Vec2>,
}

impl StepInput {
    /// Refuses non-finite values, which would poison a session's history. (Range limits are the
    /// server's, checked where input enters: `serve::adapter`.)
    pub fn validate(&self) -> Result<(), StepError> {
        for (side, foot) in ["left", "right"].iter().zip(self.feet) {
            if foot.is_some_and(|p| !p.is_finite()) {
                return Err(StepError::BadInput(format!("{side} foot position is not finite")));
            }
        }
        if self.turn_rad.is_some_and(|turn| !turn.is_finite()) {
            return Err(StepError::BadInput("facing turn is not finite".into()));
        }
        if self.stick.is_some_and(|stick| !stick.is_finite()) {
            return Err(StepError::BadInput("stick is not finite".into()));
        }
        Ok(())
    }
}

/// Why a session did not advance this step. Its state is unchanged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StepError {
    /// The input was refused.
    #[error("bad input: {0}")]
    BadInput(String),
    /// The network's output was non-finite or implausible.
    #[error("model output refused: {0}")]
    BadOutput(String),
    /// Inference failed for the whole batch.
    #[error("{0}")]
    Inference(String),
}

/// A move of an avatar in the world that a scene asks for (see [`MotionState::relocate`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Relocation {
    /// Put the avatar frame here (a spawn point).
    To(AvatarFrame),
    /// Shift it by this world (x, z) offset (m): wind, a bounce.
    By(Vec2),
}

impl Relocation {
    /// The frame an avatar standing in `current` ends in.
    pub fn target(self, current: AvatarFrame) -> AvatarFrame {
        match self {
            Self::To(frame) => frame,
            Self::By(offset_m) => AvatarFrame { origin_m: current.origin_m + offset_m, ..current },
        }
    }

    /// The rigid world-to-world move taking `current` to its target, applied to a world point.
    pub fn point_mover(self, current: AvatarFrame) -> impl Fn(Vec3) -> Vec3 {
        let target = self.target(current);
        move |p| target.world_from_local_point(current.local_from_world_point(p))
    }

    /// The same move applied to a frame.
    pub fn frame_mover(self, current: AvatarFrame) -> impl Fn(AvatarFrame) -> AvatarFrame {
        let target = self.target(current);
        move |f| {
            let (origin_local_m, turn_rad) = current.relative(&f);
            target.compose(origin_local_m, turn_rad)
        }
    }
}

/// A pose for clients and recording.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseFrame {
    /// Frames stepped so far.
    pub frame: u64,
    /// Root world position (m).
    pub root_position_m: Vec3,
    /// Root world rotation.
    pub root_rotation: Quat,
    /// Joint local rotations (the root's is `root_rotation`).
    pub local_rotations: Vec<Quat>,
    /// Joint world positions (m).
    pub joint_positions_m: Vec<Vec3>,
    /// The avatar frame {t}.
    pub avatar: AvatarFrame,
    /// Predicted contact per foot `[left, right]` (foot point low and slow).
    pub contacts: [bool; 2],
    /// Foot point heights above the ground (m).
    pub foot_heights_m: [f32; 2],
}

impl PoseFrame {
    /// This pose moved rigidly as `relocation` moves an avatar standing in its frame.
    pub fn relocate(&mut self, relocation: Relocation) {
        let current = self.avatar;
        let target = relocation.target(current);
        let point = relocation.point_mover(current);
        let turn = Quat::from_rotation_y(target.heading_rad - current.heading_rad);
        self.root_position_m = point(self.root_position_m);
        self.root_rotation = (turn * self.root_rotation).normalize();
        if let Some(root) = self.local_rotations.first_mut() {
            *root = self.root_rotation;
        }
        self.joint_positions_m.iter_mut().for_each(|p| *p = point(*p));
        self.avatar = target;
    }
}

/// How many recent avatar frames a session keeps for inputs given in an earlier frame (about a
/// second at 30 Hz).
pub const RECENT_FRAMES: usize = 32;

/// One session's motion: the k+1-frame history and the last input.
#[derive(Clone, Debug)]
pub struct MotionState {
    history: VecDeque<FrameState>,
    /// The last input applied.
    pub last_input: StepInput,
    /// Frames stepped.
    pub frame: u64,
    foot_points_m: [Vec3; 2],
    contacts: [bool; 2],
    /// The heading the user asks for (world yaw, rad); near the avatar's (see
    /// [`MAX_FACING_CORRECTION_RAD`]).
    target_heading_rad: f32,
    /// The avatar frames of the last [`RECENT_FRAMES`] steps, oldest first; the last is frame t.
    recent_frames: VecDeque<AvatarFrame>,
    /// The world ground positions of the stance feet the last step applied.
    stance_world_m: [Option<Vec2>; 2],
}

impl MotionState {
    /// Frame t, the newest in the history.
    pub fn current(&self) -> &FrameState {
        &self.history[K]
    }

    /// The history, oldest first.
    pub fn history(&self) -> &VecDeque<FrameState> {
        &self.history
    }

    /// Moves the whole state rigidly (history, recent frames, foot points, planted feet, facing
    /// target) so that frame t lands where `relocation` asks. Every feature MotionNet sees is in
    /// the avatar frame, so the next step is the one it would have taken without the move.
    pub fn relocate(&mut self, relocation: Relocation) {
        let current = self.current().avatar;
        let target = relocation.target(current);
        let point = relocation.point_mover(current);
        let frame = relocation.frame_mover(current);
        for state in &mut self.history {
            *state = state.relative_to(&current).placed_in(&target);
        }
        for f in &mut self.recent_frames {
            *f = frame(*f);
        }
        self.foot_points_m = self.foot_points_m.map(&point);
        let ground = |p: Vec2| {
            let moved = point(Vec3::new(p.x, 0.0, p.y));
            Vec2::new(moved.x, moved.z)
        };
        self.stance_world_m = self.stance_world_m.map(|f| f.map(ground));
        self.target_heading_rad = wrap_angle(self.target_heading_rad + (target.heading_rad - current.heading_rad));
    }

    /// The avatar frame after `frame_tick` steps, if still kept; the oldest kept for an older
    /// one; an error for one not reached yet.
    pub fn avatar_at(&self, frame_tick: u64) -> Result<AvatarFrame, StepError> {
        if frame_tick > self.frame {
            return Err(StepError::BadInput(format!(
                "frame_tick {frame_tick} is ahead of the session, which is at step {}",
                self.frame
            )));
        }
        let back = usize::try_from(self.frame - frame_tick).unwrap_or(usize::MAX);
        let kept = self.recent_frames.len();
        Ok(self.recent_frames[kept - 1 - back.min(kept - 1)])
    }
}

/// Runtime settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EngineOptions {
    /// Weight of the new prediction in exponential smoothing (1 = none); the paper's 0.7.
    pub smoothing_beta: f32,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self { smoothing_beta: 0.7 }
    }
}

/// Time spent in each part of a batched step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepTimings {
    /// Building x_t.
    pub features: Duration,
    /// The ort call.
    pub inference: Duration,
    /// Decoding, FK, smoothing, history.
    pub decode: Duration,
}

/// The model plus reusable buffers; steps any number of sessions per call.
pub struct Engine {
    /// The loaded model.
    pub model: Model,
    /// Settings.
    pub options: EngineOptions,
    x: Vec<f32>,
    y: Vec<f32>,
}

impl Engine {
    /// An engine over `model`.
    pub fn new(model: Model, options: EngineOptions) -> Self {
        Self { model, options, x: Vec::new(), y: Vec::new() }
    }

    /// x_t of the last [`Self::step`], one row per session whose input was accepted, in order.
    pub fn last_features(&self) -> &[f32] {
        &self.x
    }

    /// A new session standing at `start` (world origin facing +Z by default).
    pub fn new_state(&self, start: AvatarFrame) -> MotionState {
        let frames: Vec<FrameState> = self.model.seed.iter().map(|f| f.placed_in(&start)).collect();
        self.state_from_history(&frames)
    }

    /// A session seeded from k+1 world-space frames (oldest first).
    pub fn state_from_history(&self, frames: &[FrameState]) -> MotionState {
        assert_eq!(frames.len(), HISTORY, "a history holds k + 1 frames");
        let r = self.model.roles;
        let points =
            |f: &FrameState| [0, 1].map(|s| foot_point(f.joint_positions_m[r.feet[s]], f.joint_positions_m[r.toes[s]]));
        let last = &frames[K];
        let foot_points_m = points(last);
        MotionState {
            history: frames.iter().cloned().collect(),
            last_input: StepInput::default(),
            frame: 0,
            foot_points_m,
            contacts: foot_points_m.map(|p| p.y < self.model.contact.height_m),
            target_heading_rad: last.avatar.heading_rad,
            recent_frames: VecDeque::from([last.avatar]),
            stance_world_m: [None; 2],
        }
    }

    /// The pose a state shows now.
    pub fn pose(&self, state: &MotionState) -> PoseFrame {
        let current = state.current();
        PoseFrame {
            frame: state.frame,
            root_position_m: current.joint_positions_m[0],
            root_rotation: current.joint_rotations[0],
            local_rotations: current.joint_rotations.clone(),
            joint_positions_m: current.joint_positions_m.clone(),
            avatar: current.avatar,
            contacts: state.contacts,
            foot_heights_m: state.foot_points_m.map(|p| p.y),
        }
    }

    /// Steps every state with its input in one inference call. Results are per state, in order.
    pub fn step(
        &mut self,
        states: &mut [&mut MotionState],
        inputs: &[StepInput],
    ) -> (Vec<Result<PoseFrame, StepError>>, StepTimings) {
        assert_eq!(states.len(), inputs.len());
        let mut timings = StepTimings::default();
        let started = Instant::now();
        let mut results: Vec<Option<Result<PoseFrame, StepError>>> = vec![None; states.len()];
        let mut batch: Vec<usize> = Vec::with_capacity(states.len());
        let mut next_feet: Vec<[Option<Vec2>; 2]> = Vec::with_capacity(states.len());
        let mut next_targets: Vec<f32> = Vec::with_capacity(states.len());
        self.x.clear();
        for (i, (state, input)) in states.iter_mut().zip(inputs).enumerate() {
            if let Err(e) = input.validate() {
                results[i] = Some(Err(e));
                continue;
            }
            let current = state.current().avatar;
            let reference = match input.frame_tick.map(|t| state.avatar_at(t)).transpose() {
                Ok(frame) => frame.unwrap_or(current),
                Err(e) => {
                    results[i] = Some(Err(e));
                    continue;
                }
            };
            let asked_feet = input.feet.map(|f| f.map(|p| reference.world_from_local_ground(p)));
            let feet = [0, 1].map(|s| match (state.stance_world_m[s], asked_feet[s]) {
                (Some(before), Some(now)) if before.distance(now) > MAX_STANCE_MOVE_M => None,
                (_, now) => now,
            });
            let max_turn = self.model.max_turn_rad;
            let asked = input.turn_rad.unwrap_or(0.0).clamp(-max_turn, max_turn);
            // Released (a turn asked last step, none now): the held target had run ahead of the
            // heading while turning; it is dropped to where the heading is, so the turn ends here.
            if asked == 0.0 && state.last_input.turn_rad.is_some_and(|t| t != 0.0) {
                state.target_heading_rad = current.heading_rad;
            }
            let lead = wrap_angle(state.target_heading_rad + asked - current.heading_rad)
                .clamp(-(asked.abs() + MAX_FACING_CORRECTION_RAD), asked.abs() + MAX_FACING_CORRECTION_RAD);
            let turn = lead.clamp(-max_turn, max_turn);
            features::build_input(state.history.make_contiguous(), feet, turn, self.model.fps, &mut self.x);
            batch.push(i);
            next_feet.push(feet);
            next_targets.push(wrap_angle(current.heading_rad + lead));
        }
        timings.features = started.elapsed();
        if !batch.is_empty() {
            let inference_started = Instant::now();
            let inferred = self.model.infer(&self.x, batch.len(), &mut self.y);
            timings.inference = inference_started.elapsed();
            let decode_started = Instant::now();
            match inferred {
                Err(e) => {
                    let message = match e {
                        ModelError::Inference(message) => message,
                        other => other.to_string(),
                    };
                    for &i in &batch {
                        results[i] = Some(Err(StepError::Inference(message.clone())));
                    }
                }
                Ok(()) => {
                    let out_size = self.model.layout.output_size();
                    for (row, &i) in batch.iter().enumerate() {
                        let y = &self.y[row * out_size..(row + 1) * out_size];
                        let outcome =
                            features::decode_output(&self.model.layout, y).map_err(StepError::BadOutput).map(|p| {
                                states[i].target_heading_rad = next_targets[row];
                                self.advance(states[i], &p, next_feet[row], inputs[i])
                            });
                        results[i] = Some(outcome);
                    }
                }
            }
            timings.decode = decode_started.elapsed();
        }
        let results =
            results.into_iter().map(|r| r.unwrap_or_else(|| Err(StepError::Inference("not stepped".into())))).collect();
        (results, timings)
    }

    /// Applies a decoded prediction: smoothing, the new frame, contacts, history.
    fn advance(
        &self,
        state: &mut MotionState,
        prediction: &Prediction,
        feet: [Option<Vec2>; 2],
        input: StepInput,
    ) -> PoseFrame {
        let m = &self.model;
        let current = state.current();
        let beta = self.options.smoothing_beta;
        let mut smoothed = prediction.clone();
        let previous_root = current.avatar.rotation().inverse() * current.joint_rotations[0];
        for (j, q) in smoothed.rotations.iter_mut().enumerate() {
            let before = if j == 0 { previous_root } else { current.joint_rotations[j] };
            *q = nlerp(before, *q, beta);
        }
        smoothed.root_height_m =
            current.joint_positions_m[0].y + beta * (prediction.root_height_m - current.joint_positions_m[0].y);
        let next = features::frame_from_prediction(&current.avatar, &smoothed, &m.skeleton, m.roles, feet);
        let points = [0, 1]
            .map(|s| foot_point(next.joint_positions_m[m.roles.feet[s]], next.joint_positions_m[m.roles.toes[s]]));
        let contacts = [0, 1].map(|s| {
            points[s].y < m.contact.height_m
                && (points[s] - state.foot_points_m[s]).length() * m.fps < m.contact.speed_m_per_s
        });
        if state.recent_frames.len() == RECENT_FRAMES {
            state.recent_frames.pop_front();
        }
        state.recent_frames.push_back(next.avatar);
        state.history.pop_front();
        state.history.push_back(next);
        state.foot_points_m = points;
        state.stance_world_m = feet;
        state.contacts = contacts;
        state.last_input = input;
        state.frame += 1;
        self.pose(state)
    }
}
