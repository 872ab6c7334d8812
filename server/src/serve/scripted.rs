//! [`ScriptedSource`]: a model-free [`MotionSource`] whose motion is a rule, not a network, so the
//! protocol, session and stepper can be tested (and a client developed) without ONNX Runtime or a
//! model file. A stance foot stays where it was planted and the body moves over it by as much as
//! the finger slid; the facing turn is applied as asked (clamped). Its poses use a seven-joint
//! skeleton (pelvis, hips, ankles, toes) and are deterministic.

use std::collections::VecDeque;

use glam::{Quat, Vec2, Vec3};
use touchwalker_motion::profile::JointRoles;
use touchwalker_motion::rotation::wrap_angle;
use touchwalker_motion::skeleton::fk_rigid;
use touchwalker_motion::{AvatarFrame, Skeleton};
use touchwalker_proto::{Condition, ModelInfo};

use super::adapter::skeleton_info;
use super::source::{MotionSource, Snapshot, SourceInfo};
use crate::runtime::{PoseFrame, Relocation, StepError, StepInput, StepTimings};

/// Frames per second of the scripted motion.
const FPS: f32 = 30.0;
/// The most the heading turns per step (rad).
const MAX_TURN_RAD: f32 = 0.1;
/// The most the body moves per step (m).
const MAX_STEP_M: f32 = 0.2;
/// Pelvis height above the ground (m).
const PELVIS_HEIGHT_M: f32 = 0.9;
/// Recent avatar frames kept for inputs given in an earlier frame.
const RECENT_FRAMES: usize = 32;

/// A scripted motion source (see the module documentation).
#[derive(Clone, Copy, Debug)]
pub struct ScriptedSource {
    /// Steps whose input this returns `true` for are refused (`StepError::BadOutput`), to test
    /// how failures reach clients.
    pub fails_on: fn(&StepInput) -> bool,
}

impl Default for ScriptedSource {
    fn default() -> Self {
        Self { fails_on: |_| false }
    }
}

/// One scripted session.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct ScriptedState {
    frames: VecDeque<AvatarFrame>,
    steps: u64,
    planted_world_m: [Option<Vec2>; 2],
}

fn skeleton() -> (Skeleton, JointRoles) {
    let names = ["Hips", "LeftUpLeg", "LeftFoot", "LeftToe", "RightUpLeg", "RightFoot", "RightToe"];
    let skeleton = Skeleton {
        names: names.iter().map(|n| (*n).to_owned()).collect(),
        parents: vec![None, Some(0), Some(1), Some(2), Some(0), Some(4), Some(5)],
        offsets_m: vec![
            Vec3::ZERO,
            Vec3::new(0.1, 0.0, 0.0),
            Vec3::new(0.0, -0.8, 0.0),
            Vec3::new(0.0, -0.05, 0.15),
            Vec3::new(-0.1, 0.0, 0.0),
            Vec3::new(0.0, -0.8, 0.0),
            Vec3::new(0.0, -0.05, 0.15),
        ],
        end_sites_m: vec![None; names.len()],
    };
    (skeleton, JointRoles { pelvis: 0, hips: [1, 4], feet: [2, 5], toes: [3, 6] })
}

impl ScriptedState {
    fn current(&self) -> AvatarFrame {
        self.frames.back().copied().unwrap_or(AvatarFrame::IDENTITY)
    }

    fn frame_at(&self, tick: u64) -> Result<AvatarFrame, StepError> {
        if tick > self.steps {
            return Err(StepError::BadInput(format!("frame_tick {tick} is ahead of the session (at {})", self.steps)));
        }
        let back = usize::try_from(self.steps - tick).unwrap_or(usize::MAX).min(self.frames.len() - 1);
        Ok(self.frames[self.frames.len() - 1 - back])
    }
}

impl MotionSource for ScriptedSource {
    type State = ScriptedState;

    fn info(&self) -> SourceInfo {
        let (skeleton, roles) = skeleton();
        SourceInfo {
            model: ModelInfo { name: "scripted".into(), hash: "scripted-v1".into() },
            skeleton: skeleton_info(&skeleton, roles),
            fps: FPS,
            max_turn_rad: MAX_TURN_RAD,
            stick_speeds: None,
        }
    }

    fn new_state(&self, start: AvatarFrame, _condition: Condition) -> ScriptedState {
        ScriptedState { frames: VecDeque::from([start]), steps: 0, planted_world_m: [None; 2] }
    }

    fn pose(&self, state: &ScriptedState) -> PoseFrame {
        let (skeleton, _) = skeleton();
        let avatar = state.current();
        let root_rotation = avatar.rotation();
        let mut rotations = vec![Quat::IDENTITY; skeleton.len()];
        rotations[0] = root_rotation;
        let root = Vec3::new(avatar.origin_m.x, PELVIS_HEIGHT_M, avatar.origin_m.y);
        let global = fk_rigid(&skeleton, root, &rotations);
        let contacts = state.planted_world_m.map(|p| p.is_some());
        PoseFrame {
            frame: state.steps,
            root_position_m: root,
            root_rotation,
            local_rotations: rotations,
            joint_positions_m: global.positions_m,
            avatar,
            contacts,
            foot_heights_m: contacts.map(|c| if c { 0.05 } else { 0.15 }),
        }
    }

    fn steps(&self, state: &ScriptedState) -> u64 {
        state.steps
    }

    fn snapshot(&self, state: &ScriptedState) -> Option<Snapshot> {
        Some(Snapshot::of(state.clone()))
    }

    fn restore(&self, _condition: Condition, bytes: &[u8], steps: u64) -> Result<ScriptedState, String> {
        let mut state: ScriptedState = Snapshot::decode(bytes)?;
        if state.frames.is_empty() {
            return Err("the saved scripted state has no frames".into());
        }
        state.steps = steps;
        Ok(state)
    }

    fn relocate(&self, state: &mut ScriptedState, relocation: Relocation) {
        let current = state.current();
        let frame = relocation.frame_mover(current);
        let point = relocation.point_mover(current);
        state.frames.iter_mut().for_each(|f| *f = frame(*f));
        state.planted_world_m = state.planted_world_m.map(|p| {
            p.map(|p| {
                let moved = point(Vec3::new(p.x, 0.0, p.y));
                Vec2::new(moved.x, moved.z)
            })
        });
    }

    fn step(
        &mut self,
        states: &mut [&mut ScriptedState],
        inputs: &[StepInput],
    ) -> (Vec<Result<PoseFrame, StepError>>, StepTimings) {
        let results = states
            .iter_mut()
            .zip(inputs)
            .map(|(state, input)| {
                if (self.fails_on)(input) {
                    return Err(StepError::BadOutput("the scripted source refuses this step".into()));
                }
                let reference = match input.frame_tick {
                    Some(tick) => state.frame_at(tick)?,
                    None => state.current(),
                };
                let current = state.current();
                let world = input.feet.map(|f| f.map(|p| reference.world_from_local_ground(p)));
                let slid: Vec<Vec2> = (0..2).filter_map(|s| Some(state.planted_world_m[s]? - world[s]?)).collect();
                let advance = if slid.is_empty() {
                    Vec2::ZERO
                } else {
                    (slid.iter().sum::<Vec2>() / slid.len() as f32).clamp_length_max(MAX_STEP_M)
                };
                let turn = input.turn_rad.unwrap_or(0.0).clamp(-MAX_TURN_RAD, MAX_TURN_RAD);
                let next = AvatarFrame {
                    origin_m: current.origin_m + advance,
                    heading_rad: wrap_angle(current.heading_rad + turn),
                };
                if state.frames.len() == RECENT_FRAMES {
                    state.frames.pop_front();
                }
                state.frames.push_back(next);
                state.planted_world_m = world.map(|w| w.map(|p| p + advance));
                state.steps += 1;
                Ok(self.pose(state))
            })
            .collect();
        (results, StepTimings::default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sliding_stance_foot_moves_the_body_forward_and_refusals_keep_the_state() {
        let mut source = ScriptedSource { fails_on: |input| input.turn_rad == Some(0.5) };
        let mut state = source.new_state(AvatarFrame::IDENTITY, Condition::Touchwalker);
        for i in 0..10 {
            let foot = Vec2::new(0.1, 0.3 - 0.04 * i as f32);
            let input = StepInput { feet: [Some(foot), None], ..StepInput::default() };
            let (results, _) = source.step(&mut [&mut state], &[input]);
            assert!(results[0].is_ok());
        }
        let pose = source.pose(&state);
        assert_eq!(pose.frame, 10);
        assert!((pose.avatar.origin_m.y - 0.36).abs() < 1e-5, "9 slides of 4 cm: {:?}", pose.avatar);
        let refused = StepInput { turn_rad: Some(0.5), ..StepInput::default() };
        let (results, _) = source.step(&mut [&mut state], &[refused]);
        assert!(matches!(results[0], Err(StepError::BadOutput(_))));
        assert_eq!(source.steps(&state), 10, "a refused step leaves the state as it was");
    }
}
