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

    fn step(
        &mut self,
        states: &mut [&mut Self::State],
        inputs: &[StepInput],
    ) -> (Vec<Result<PoseFrame, StepError>>, StepTimings) {
        Engine::step(self, states, inputs)
    }
}
