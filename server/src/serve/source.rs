//! What moves a session's avatar: the [`MotionSource`] trait the stepper drives, and its
//! MotionNet implementation over the runtime's [`Engine`]. A source offers one or more study
//! conditions ([`MotionSource::offers`]); the clip-playing virtual-joystick baseline
//! ([`ClipSource`](crate::serve::baseline::ClipSource)) implements the same trait, as the model-free
//! [`ScriptedSource`](super::scripted::ScriptedSource) for tests does, and
//! [`Conditions`](super::conditions::Conditions) puts one source per condition behind one.

use touchwalker_motion::AvatarFrame;
use touchwalker_proto::{Condition, ModelInfo, SkeletonInfo, StickSpeeds};

use super::adapter::skeleton_info;
use crate::runtime::{Engine, PoseFrame, Relocation, StepError, StepInput, StepTimings};

/// A copy of one session's motion state, taken on the stepper thread (a clone) and encoded
/// elsewhere (MessagePack), so saving sessions for another server costs the tick only the copy.
pub struct Snapshot(Box<dyn FnOnce() -> Result<Vec<u8>, String> + Send>);

impl Snapshot {
    /// A snapshot of `state` (already a copy).
    pub fn of<T: serde::Serialize + Send + 'static>(state: T) -> Self {
        Self(Box::new(move || rmp_serde::to_vec_named(&state).map_err(|e| e.to_string())))
    }

    /// The encoded bytes.
    pub fn encode(self) -> Result<Vec<u8>, String> {
        (self.0)()
    }

    /// A state decoded from [`Self::encode`]'s bytes; the error says what did not fit.
    pub fn decode<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, String> {
        rmp_serde::from_slice(bytes).map_err(|e| format!("the saved motion state does not decode: {e}"))
    }
}

/// What a source tells clients about itself (in the server hello).
#[derive(Clone, Debug, PartialEq)]
pub struct SourceInfo {
    /// Name and hash.
    pub model: ModelInfo,
    /// The skeleton its poses use.
    pub skeleton: SkeletonInfo,
    /// Frames per second it is made for: the realtime tick rate.
    pub fps: f32,
    /// The most it turns per step (rad).
    pub max_turn_rad: f32,
    /// What its movement stick asks for, if it is moved by one (the joystick baseline).
    pub stick_speeds: Option<StickSpeeds>,
}

/// A motion source: makes per-session states and steps many of them at once. The stepper owns
/// it on its own thread, so it may block and need not be `Sync`.
pub trait MotionSource: Send + 'static {
    /// One session's motion state.
    type State: Send;

    /// Name, skeleton and rates (of its first condition).
    fn info(&self) -> SourceInfo;

    /// The conditions it steps, each with what the hello says about it; by default only
    /// [`Condition::Touchwalker`]. Every condition of one source has the same frame rate and turn
    /// limit (one stepper ticks them all).
    fn offers(&self) -> Vec<(Condition, SourceInfo)> {
        vec![(Condition::Touchwalker, self.info())]
    }

    /// A new session of `condition` standing at `start`. A source offering one condition may
    /// ignore it: the handshake only asks for conditions [`Self::offers`] lists.
    fn new_state(&self, start: AvatarFrame, condition: Condition) -> Self::State;

    /// The pose a state shows now.
    fn pose(&self, state: &Self::State) -> PoseFrame;

    /// Steps a state has taken (its pose's `tick`).
    fn steps(&self, state: &Self::State) -> u64;

    /// Moves a state's avatar in the world as a scene asks (a spawn point, a push), rigidly, so
    /// its motion goes on as it would have; its pose shows the move at once, its step count
    /// stays.
    fn relocate(&self, state: &mut Self::State, relocation: Relocation);

    /// A copy of a state to save, so another server can resume the session (`None`: this
    /// source's sessions cannot move).
    fn snapshot(&self, _state: &Self::State) -> Option<Snapshot> {
        None
    }

    /// A state of `condition` from a [`Self::snapshot`]'s bytes, its step count set to `steps`;
    /// the error says why it cannot be used.
    fn restore(&self, _condition: Condition, _bytes: &[u8], _steps: u64) -> Result<Self::State, String> {
        Err("this motion source cannot restore saved sessions".into())
    }

    /// Steps every state with its input, in one batch where the source can; results in order.
    /// A state whose result is an error is unchanged.
    fn step(
        &mut self,
        states: &mut [&mut Self::State],
        inputs: &[StepInput],
    ) -> (Vec<Result<PoseFrame, StepError>>, StepTimings);
}

impl MotionSource for Engine {
    type State = crate::runtime::MotionState;

    fn info(&self) -> SourceInfo {
        let m = &self.model;
        SourceInfo {
            model: ModelInfo { name: m.name.clone(), hash: m.manifest_sha256.clone() },
            skeleton: skeleton_info(&m.skeleton, m.roles),
            fps: m.fps,
            max_turn_rad: m.max_turn_rad,
            stick_speeds: None,
        }
    }

    fn new_state(&self, start: AvatarFrame, _condition: Condition) -> Self::State {
        Engine::new_state(self, start)
    }

    fn pose(&self, state: &Self::State) -> PoseFrame {
        Engine::pose(self, state)
    }

    fn steps(&self, state: &Self::State) -> u64 {
        state.frame
    }

    fn relocate(&self, state: &mut Self::State, relocation: Relocation) {
        state.relocate(relocation);
    }

    fn snapshot(&self, state: &Self::State) -> Option<Snapshot> {
        Some(Snapshot::of(state.clone()))
    }

    fn restore(&self, _condition: Condition, bytes: &[u8], steps: u64) -> Result<Self::State, String> {
        let mut state: Self::State = Snapshot::decode(bytes)?;
        let joints = self.model.skeleton.len();
        if state.history().len() != touchwalker_motion::features::HISTORY
            || state.history().iter().any(|f| f.joint_positions_m.len() != joints || f.joint_rotations.len() != joints)
        {
            return Err(format!(
                "the saved motion state holds {} frames of {:?} joints; this model needs {} frames of {joints}",
                state.history().len(),
                state.history().front().map(|f| f.joint_positions_m.len()),
                touchwalker_motion::features::HISTORY
            ));
        }
        state.frame = steps;
        Ok(state)
    }

    fn step(
        &mut self,
        states: &mut [&mut Self::State],
        inputs: &[StepInput],
    ) -> (Vec<Result<PoseFrame, StepError>>, StepTimings) {
        Engine::step(self, states, inputs)
    }
}
