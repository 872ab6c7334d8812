//! The autoregressive step, batched over sessions: input -> x_t (shared feature code) -> one
//! MotionNet call for every session -> decode -> new frame {t+1} from the predicted hips ->
//! exponential smoothing -> foot locking -> history and pose. A session whose input or prediction
//! is bad keeps its last good state; the others step on.
//!
//! Foot locking and standing (they live here, so every client gets them): a finger that stays
//! planted keeps its foot where it landed (leg IK) and the body is moved over it as the finger
//! slides ([`EngineOptions::foot_lock`]; for inputs given in the current frame only, so lockstep
//! clients), so two still fingers hold it still; and a hand lifted
//! for longer than a running flight ([`EngineOptions::stand_after_steps`]) brings it to a stand
//! over two feet planted where it will stop, instead of running on.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use glam::{Quat, Vec2, Vec3};
use serde::{Deserialize, Serialize};
use touchwalker_motion::AvatarFrame;
use touchwalker_motion::contact::foot_point;
use touchwalker_motion::features::{self, FrameState, HISTORY, K, Prediction};
use touchwalker_motion::ik::ik_two_bone;
use touchwalker_motion::profile::JointRoles;
use touchwalker_motion::rotation::{nlerp, wrap_angle};
use touchwalker_motion::skeleton::{Skeleton, fk_rigid};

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

/// The largest correction planted fingers may make to the root in one frame (m; 5 m/s at 30
/// fps): a finger that lifts and another that lands nearby in the same snapshot reads as a slide,
/// and must not throw the body.
pub const MAX_FINGER_STEP_M: f32 = 0.17;

/// Per frame, how much of its last step a body keeps while it comes to a stand (0.85: from a
/// 3.5 m/s run to under 0.1 m/s in about 0.7 s, stopping within about 0.7 m).
pub const STAND_DECAY: f32 = 0.85;

/// Ticks in a row a reused input carries the last step on in full (a late input's wait); after
/// them the body slows by [`STAND_DECAY`] a tick, as for a lifted hand.
pub const CARRY_REUSED_STEPS: u32 = 3;

/// Half the distance between the feet of a standing avatar (m).
pub const STAND_HALF_SPACING_M: f32 = 0.1;

/// One frame of user input, in the avatar's current frame {t}.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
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
    /// The stepper repeats the last input because the next one is late (a realtime tick with no
    /// new input); it then names in `frame_tick` the frame the input was first applied in.
    #[serde(default)]
    pub reused: bool,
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
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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

/// One session's motion: the k+1-frame history and the last input. Serializable, so a session can
/// be saved and resumed on another server (`serve::handoff`).
#[derive(Clone, Debug, Serialize, Deserialize)]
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
    /// The world ground positions of the stance feet the last step applied (with foot locking,
    /// where each planted foot is held).
    stance_world_m: [Option<Vec2>; 2],
    /// The last root step, in the avatar frame it started from (m): what a body in flight keeps.
    last_step_local_m: Vec2,
    /// Steps in a row with no finger down.
    lifted_steps: u32,
    /// Steps in a row that reused the last input (a realtime client's next one was late).
    #[serde(default)]
    reused_steps: u32,
    /// While the avatar stands for a lifted hand: the world positions of its planted feet.
    standing_feet_m: Option<[Vec2; 2]>,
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

    /// Moves the whole state rigidly (history, recent frames, foot points, planted and standing
    /// feet, facing target) so that frame t lands where `relocation` asks. Every feature MotionNet sees is in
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
        self.standing_feet_m = self.standing_feet_m.map(|feet| feet.map(ground));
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
    /// Foot locking, 0..=1: how much of the gap between where a planted finger says the body is
    /// (relative to its held foot) and where it is gets closed each step, and how far a held
    /// foot is pulled back to where it landed. At 1 the body follows the fingers' slide and planted
    /// feet stay put; at 0 the model alone moves the body (the runtime before foot locking).
    /// See `docs/evaluation.md`.
    pub foot_lock: f32,
    /// With no finger down for more than this many steps the avatar comes to a stand (`None`:
    /// never; the model then reads the lifted hand as a flight and runs on). 10 steps at 30 fps
    /// is 0.33 s, longer than a running flight; 8 cut into the clips' labelled flights and made
    /// the clip figures worse.
    pub stand_after_steps: Option<u32>,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self { smoothing_beta: 0.7, foot_lock: 1.0, stand_after_steps: Some(10) }
    }
}

impl EngineOptions {
    /// The runtime as it was before foot locking and the standing rule (for comparisons).
    pub const MODEL_ONLY: Self = Self { smoothing_beta: 0.7, foot_lock: 0.0, stand_after_steps: None };

    /// A short description for reports: `beta 0.7, foot lock 1, stand after 10 steps`.
    pub fn describe(&self) -> String {
        let stand =
            self.stand_after_steps.map_or_else(|| "no standing rule".to_owned(), |n| format!("stand after {n} steps"));
        format!("beta {}, foot lock {}, {stand}", self.smoothing_beta, self.foot_lock)
    }
}

/// How the root moves this step, decided before the model runs.
#[derive(Clone, Copy, Debug)]
enum RootPlan {
    /// The model's own step.
    Model,
    /// This world step (m), blended with the model's by [`EngineOptions::foot_lock`].
    Step(Vec2),
    /// The model's step plus this world correction (m), scaled by [`EngineOptions::foot_lock`].
    Correct(Vec2),
}

/// What the step does beside the model: how the root moves, and where each locked foot is held
/// (world ground position of its foot point; `None`: as the model puts it).
#[derive(Clone, Copy, Debug)]
struct Plan {
    root: RootPlan,
    hold: [Option<Vec2>; 2],
}

/// The farthest a held foot is pulled by leg IK in one frame (m); beyond it the leg would bend
/// into poses the model never saw.
pub const MAX_HOLD_PULL_M: f32 = 0.15;

/// Foot locking on the legs: bends each held foot's leg (two-joint IK, ankle orientation kept) so
/// its foot point goes `share` of the way to where it is held, then re-poses the body by FK.
fn hold_feet(frame: &mut FrameState, skeleton: &Skeleton, roles: JointRoles, hold: [Option<Vec2>; 2], share: f32) {
    let parents = &skeleton.parents;
    let mut world_rotations = frame.joint_rotations.clone();
    for j in 0..world_rotations.len() {
        if let Some(parent) = parents[j] {
            world_rotations[j] = world_rotations[parent] * frame.joint_rotations[j];
        }
    }
    let p = &frame.joint_positions_m;
    let mut changed = false;
    for (s, target) in hold.into_iter().enumerate() {
        let Some(target) = target else { continue };
        let (ankle, toe) = (roles.feet[s], roles.toes[s]);
        let Some(knee) = parents[ankle] else { continue };
        let Some(hip) = parents[knee] else { continue };
        let point = foot_point(p[ankle], p[toe]);
        let pull = ((target - Vec2::new(point.x, point.z)) * share).clamp_length_max(MAX_HOLD_PULL_M);
        let front = (p[roles.hips[0]] - p[roles.hips[1]]).cross(Vec3::Y);
        let ik = ik_two_bone(p[hip], p[knee], p[ankle], p[ankle] + Vec3::new(pull.x, 0.0, pull.y), front);
        let hip_world = (ik.hip_turn * world_rotations[hip]).normalize();
        let knee_world = (ik.knee_turn * world_rotations[knee]).normalize();
        let hip_parent = parents[hip].map_or(Quat::IDENTITY, |q| world_rotations[q]);
        frame.joint_rotations[hip] = (hip_parent.inverse() * hip_world).normalize();
        frame.joint_rotations[knee] = (hip_world.inverse() * knee_world).normalize();
        frame.joint_rotations[ankle] = (knee_world.inverse() * world_rotations[ankle]).normalize();
        world_rotations[hip] = hip_world;
        world_rotations[knee] = knee_world;
        changed = true;
    }
    if changed {
        frame.joint_positions_m = fk_rigid(skeleton, frame.joint_positions_m[0], &frame.joint_rotations).positions_m;
    }
}

/// A ground vector of `frame`'s (x, z) in world (x, z).
fn world_from_local_vector(frame: &AvatarFrame, local: Vec2) -> Vec2 {
    let v = frame.rotation() * Vec3::new(local.x, 0.0, local.y);
    Vec2::new(v.x, v.z)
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
        let step = last.avatar.origin_m - frames[K - 1].avatar.origin_m;
        let last_step_local_m = frames[K - 1].avatar.local_from_world_ground(frames[K - 1].avatar.origin_m + step);
        MotionState {
            history: frames.iter().cloned().collect(),
            last_input: StepInput::default(),
            frame: 0,
            foot_points_m,
            contacts: foot_points_m.map(|p| p.y < self.model.contact.height_m),
            target_heading_rad: last.avatar.heading_rad,
            recent_frames: VecDeque::from([last.avatar]),
            stance_world_m: [None; 2],
            last_step_local_m,
            lifted_steps: 0,
            reused_steps: 0,
            standing_feet_m: None,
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
        let mut plans: Vec<Plan> = Vec::with_capacity(states.len());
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
            let (feet, plan) = self.plan_feet_and_root(state, input, asked_feet);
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
            plans.push(plan);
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
                                self.advance(states[i], p, next_feet[row], plans[row], inputs[i])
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

    /// The stance feet the model is given (world) and how the root will move, from the asked
    /// feet (world, `None` in swing): the standing rule, the stance-jump rule, foot locking.
    fn plan_feet_and_root(
        &self,
        state: &mut MotionState,
        input: &StepInput,
        asked_feet: [Option<Vec2>; 2],
    ) -> ([Option<Vec2>; 2], Plan) {
        let current = state.current().avatar;
        let lock = self.options.foot_lock.clamp(0.0, 1.0);
        let last_step = world_from_local_vector(&current, state.last_step_local_m);
        let lifted = asked_feet.iter().all(Option::is_none);
        let lifted_steps = if lifted { state.lifted_steps.saturating_add(1) } else { 0 };
        if self.options.stand_after_steps.is_some_and(|after| lifted_steps > after) {
            // A lifted hand: two feet planted where the body will stop, and the body slowing.
            let feet = *state.standing_feet_m.get_or_insert_with(|| {
                let stop = state.last_step_local_m * (STAND_DECAY / (1.0 - STAND_DECAY));
                let h = STAND_HALF_SPACING_M;
                [h, -h].map(|x| current.world_from_local_ground(stop + Vec2::new(x, 0.0)))
            });
            let root = if lock > 0.0 { RootPlan::Step(last_step * STAND_DECAY) } else { RootPlan::Model };
            return (feet.map(Some), Plan { root, hold: [None; 2] });
        }
        if !lifted {
            state.standing_feet_m = None;
        }
        let mut feet = [0, 1].map(|s| match (state.stance_world_m[s], asked_feet[s]) {
            (Some(before), Some(now)) if before.distance(now) > MAX_STANCE_MOVE_M => None,
            (_, now) => now,
        });
        // Foot locking reads the fingers against the body as it is now: inputs that name no frame
        // (lockstep, and a realtime tick's fresh input). A tick that repeats such an input (the
        // next one is late: the stepper marks it `reused` and names the frame it was applied in)
        // carries the last step on, the planted feet held, for a few ticks. An input a client gave
        // in a frame of its own (answering the newest pose it has) is left to the model alone,
        // repeated or not: its feet are where the client saw them, not where the body is now
        // (docs/evaluation.md, "Foot locking").
        let in_current_frame = input.frame_tick.is_none();
        let reused = input.reused && (state.last_input.frame_tick.is_none() || state.reused_steps > 0);
        state.reused_steps = if reused { state.reused_steps.saturating_add(1) } else { 0 };
        if lock == 0.0 || !(in_current_frame || reused) {
            return (feet, Plan { root: RootPlan::Model, hold: [None; 2] });
        }
        if reused {
            let mut hold = [None; 2];
            for s in 0..2 {
                if let (Some(held), Some(_)) = (state.stance_world_m[s], feet[s]) {
                    hold[s] = Some(held);
                    feet[s] = Some(held);
                }
            }
            let carry = if state.reused_steps <= CARRY_REUSED_STEPS { 1.0 } else { STAND_DECAY };
            let root =
                if hold.iter().any(Option::is_some) { RootPlan::Step(last_step * carry) } else { RootPlan::Model };
            return (feet, Plan { root, hold });
        }
        // A foot planted last step and still planted is locked: held where it is (blended toward
        // the finger when the lock is partial). Where its finger now is tells how far the body is
        // off the foot; the body is moved by that much on top of the model's own step.
        let seen_now = |p: Vec2| current.world_from_local_ground(p);
        let mut error = Vec2::ZERO;
        let mut locked = 0;
        let mut held_feet = [None; 2];
        for s in 0..2 {
            if let (Some(held), Some(asked), Some(now), Some(before)) =
                (state.stance_world_m[s], feet[s], input.feet[s], state.last_input.feet[s])
                // A finger that jumps farther than a slide lifted and landed between two ticks.
                && now.distance(before) <= MAX_FINGER_STEP_M
            {
                held_feet[s] = Some(held);
                feet[s] = Some(held + (1.0 - lock) * (asked - held));
                error += held - seen_now(now);
                locked += 1;
            }
        }
        // Between strides (a flight, a landing) the model steps on its own: carrying the last
        // step through flights, or capping the step at it, was worse on the clips
        // (docs/evaluation.md).
        let root = if locked == 0 {
            RootPlan::Model
        } else {
            RootPlan::Correct((error / locked as f32).clamp_length_max(MAX_FINGER_STEP_M))
        };
        let plan = Plan { root, hold: held_feet };
        // A landing foot is held where its finger puts it relative to the body now.
        for ((foot, held), finger) in feet.iter_mut().zip(held_feet).zip(input.feet) {
            if held.is_none()
                && let (Some(_), Some(now)) = (*foot, finger)
            {
                *foot = Some(seen_now(now));
            }
        }
        (feet, plan)
    }

    /// Applies a decoded prediction: smoothing, the new frame, foot locking, contacts, history.
    fn advance(
        &self,
        state: &mut MotionState,
        prediction: Prediction,
        feet: [Option<Vec2>; 2],
        plan: Plan,
        input: StepInput,
    ) -> PoseFrame {
        let m = &self.model;
        let beta = self.options.smoothing_beta;
        let current = state.current();
        let mut smoothed = prediction;
        let previous_root = current.avatar.rotation().inverse() * current.joint_rotations[0];
        for (j, q) in smoothed.rotations.iter_mut().enumerate() {
            let before = if j == 0 { previous_root } else { current.joint_rotations[j] };
            *q = nlerp(before, *q, beta);
        }
        let height_before = current.joint_positions_m[0].y;
        smoothed.root_height_m = height_before + beta * (smoothed.root_height_m - height_before);
        let mut next = features::frame_from_prediction(&current.avatar, &smoothed, &m.skeleton, m.roles, feet);
        // Frame t's avatar (a copy): the borrow of the history ends here, before `state` changes.
        let current = current.avatar;
        let lock = self.options.foot_lock.clamp(0.0, 1.0);
        let shift = match plan.root {
            RootPlan::Model => None,
            RootPlan::Step(step) => Some(lock * (step - (next.avatar.origin_m - current.origin_m))),
            RootPlan::Correct(error) => Some(lock * error),
        };
        if let Some(shift) = shift {
            // Foot locking: the whole body moves, so the pose and the history stay consistent.
            next.avatar.origin_m += shift;
            for p in &mut next.joint_positions_m {
                *p += Vec3::new(shift.x, 0.0, shift.y);
            }
        }
        if lock > 0.0 && plan.hold.iter().any(Option::is_some) {
            hold_feet(&mut next, &m.skeleton, m.roles, plan.hold, lock);
        }
        let final_step = next.avatar.origin_m - current.origin_m;
        state.last_step_local_m = current.local_from_world_ground(current.origin_m + final_step);
        state.lifted_steps =
            if input.feet.iter().all(Option::is_none) { state.lifted_steps.saturating_add(1) } else { 0 };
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
