//! [`Conditions`]: one motion source per study condition behind one [`MotionSource`], so the
//! stepper stays generic — it drives a single source, and that source steps each condition's
//! sessions in one batch of their own per tick. A session's condition is fixed when its state is
//! made ([`ConditionState`]).

use touchwalker_motion::AvatarFrame;
use touchwalker_proto::Condition;

use super::source::{MotionSource, Snapshot, SourceInfo};
use crate::runtime::{PoseFrame, Relocation, StepError, StepInput, StepTimings};

/// TouchWalker's source and, when the server has its clips, the joystick baseline's.
pub struct Conditions<T, J> {
    /// Steps `touchwalker` sessions (MotionNet).
    pub touchwalker: T,
    /// Steps `joystick` sessions (the clip player); `None`: the condition is not offered.
    pub joystick: Option<J>,
}

/// Why two sources cannot share a stepper.
#[derive(Debug, thiserror::Error)]
#[error(
    "the joystick source runs at {joystick_fps} fps and turns {joystick_turn} rad per step, the touchwalker source at {touchwalker_fps} fps and {touchwalker_turn} rad: one stepper cannot tick both"
)]
pub struct ConditionsMismatch {
    touchwalker_fps: f32,
    touchwalker_turn: f32,
    joystick_fps: f32,
    joystick_turn: f32,
}

impl<T: MotionSource, J: MotionSource> Conditions<T, J> {
    /// Both sources, checked to tick at one rate and turn alike.
    pub fn new(touchwalker: T, joystick: Option<J>) -> Result<Self, ConditionsMismatch> {
        if let Some(j) = &joystick {
            let (t, j) = (touchwalker.info(), j.info());
            if (t.fps - j.fps).abs() > 1e-3 || (t.max_turn_rad - j.max_turn_rad).abs() > 1e-6 {
                return Err(ConditionsMismatch {
                    touchwalker_fps: t.fps,
                    touchwalker_turn: t.max_turn_rad,
                    joystick_fps: j.fps,
                    joystick_turn: j.max_turn_rad,
                });
            }
        }
        Ok(Self { touchwalker, joystick })
    }
}

/// A session's state in its condition's source.
pub enum ConditionState<A, B> {
    /// A TouchWalker session.
    Touchwalker(A),
    /// A joystick session.
    Joystick(B),
}

impl<T: MotionSource, J: MotionSource> MotionSource for Conditions<T, J> {
    type State = ConditionState<T::State, J::State>;

    fn info(&self) -> SourceInfo {
        self.touchwalker.info()
    }

    fn offers(&self) -> Vec<(Condition, SourceInfo)> {
        let mut offers = vec![(Condition::Touchwalker, self.touchwalker.info())];
        offers.extend(self.joystick.as_ref().map(|j| (Condition::Joystick, j.info())));
        offers
    }

    fn new_state(&self, start: AvatarFrame, condition: Condition) -> Self::State {
        match (&self.joystick, condition) {
            (Some(joystick), Condition::Joystick) => ConditionState::Joystick(joystick.new_state(start, condition)),
            _ => ConditionState::Touchwalker(self.touchwalker.new_state(start, Condition::Touchwalker)),
        }
    }

    fn pose(&self, state: &Self::State) -> PoseFrame {
        match (state, &self.joystick) {
            (ConditionState::Touchwalker(s), _) => self.touchwalker.pose(s),
            (ConditionState::Joystick(s), Some(joystick)) => joystick.pose(s),
            (ConditionState::Joystick(_), None) => unreachable!("joystick states are only made with a joystick source"),
        }
    }

    fn steps(&self, state: &Self::State) -> u64 {
        match (state, &self.joystick) {
            (ConditionState::Touchwalker(s), _) => self.touchwalker.steps(s),
            (ConditionState::Joystick(s), Some(joystick)) => joystick.steps(s),
            (ConditionState::Joystick(_), None) => unreachable!("joystick states are only made with a joystick source"),
        }
    }

    fn relocate(&self, state: &mut Self::State, relocation: Relocation) {
        match (state, &self.joystick) {
            (ConditionState::Touchwalker(s), _) => self.touchwalker.relocate(s, relocation),
            (ConditionState::Joystick(s), Some(joystick)) => joystick.relocate(s, relocation),
            (ConditionState::Joystick(_), None) => unreachable!("joystick states are only made with a joystick source"),
        }
    }

    fn snapshot(&self, state: &Self::State) -> Option<Snapshot> {
        match (state, &self.joystick) {
            (ConditionState::Touchwalker(s), _) => self.touchwalker.snapshot(s),
            (ConditionState::Joystick(s), Some(joystick)) => joystick.snapshot(s),
            (ConditionState::Joystick(_), None) => unreachable!("joystick states are only made with a joystick source"),
        }
    }

    fn restore(&self, condition: Condition, bytes: &[u8], steps: u64) -> Result<Self::State, String> {
        match (condition, &self.joystick) {
            (Condition::Touchwalker, _) => {
                self.touchwalker.restore(condition, bytes, steps).map(ConditionState::Touchwalker)
            }
            (Condition::Joystick, Some(joystick)) => {
                joystick.restore(condition, bytes, steps).map(ConditionState::Joystick)
            }
            (Condition::Joystick, None) => {
                Err("this server does not offer the joystick condition (its clips are not installed)".into())
            }
        }
    }

    fn step(
        &mut self,
        states: &mut [&mut Self::State],
        inputs: &[StepInput],
    ) -> (Vec<Result<PoseFrame, StepError>>, StepTimings) {
        let count = states.len();
        let mut touchwalker = (Vec::new(), Vec::new(), Vec::new());
        let mut joystick = (Vec::new(), Vec::new(), Vec::new());
        for (i, (state, input)) in states.iter_mut().zip(inputs).enumerate() {
            match &mut **state {
                ConditionState::Touchwalker(s) => {
                    touchwalker.0.push(i);
                    touchwalker.1.push(s);
                    touchwalker.2.push(*input);
                }
                ConditionState::Joystick(s) => {
                    joystick.0.push(i);
                    joystick.1.push(s);
                    joystick.2.push(*input);
                }
            }
        }
        let mut results: Vec<Option<Result<PoseFrame, StepError>>> = vec![None; count];
        let mut timings = StepTimings::default();
        let mut gather = |order: Vec<usize>, (stepped, took): (Vec<Result<PoseFrame, StepError>>, StepTimings)| {
            for (i, result) in order.into_iter().zip(stepped) {
                results[i] = Some(result);
            }
            timings.features += took.features;
            timings.inference += took.inference;
            timings.decode += took.decode;
        };
        if !touchwalker.0.is_empty() {
            let stepped = self.touchwalker.step(&mut touchwalker.1, &touchwalker.2);
            gather(touchwalker.0, stepped);
        }
        if !joystick.0.is_empty() {
            match &mut self.joystick {
                Some(source) => {
                    let stepped = source.step(&mut joystick.1, &joystick.2);
                    gather(joystick.0, stepped);
                }
                None => unreachable!("joystick states are only made with a joystick source"),
            }
        }
        let results =
            results.into_iter().map(|r| r.unwrap_or_else(|| Err(StepError::Inference("not stepped".into())))).collect();
        (results, timings)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serve::scripted::ScriptedSource;

    #[test]
    fn each_condition_steps_in_its_own_source_and_results_keep_their_order() {
        let fails = ScriptedSource { fails_on: |input| input.turn_rad == Some(0.05) };
        let mut both = Conditions::new(ScriptedSource::default(), Some(fails)).unwrap();
        assert_eq!(
            both.offers().iter().map(|(c, _)| *c).collect::<Vec<_>>(),
            [Condition::Touchwalker, Condition::Joystick]
        );
        let mut a = both.new_state(AvatarFrame::IDENTITY, Condition::Touchwalker);
        let mut b = both.new_state(AvatarFrame::IDENTITY, Condition::Joystick);
        let mut c = both.new_state(AvatarFrame::IDENTITY, Condition::Touchwalker);
        assert!(matches!(b, ConditionState::Joystick(_)));
        let input = StepInput { turn_rad: Some(0.05), ..StepInput::default() };
        let (results, _) = both.step(&mut [&mut a, &mut b, &mut c], &[input; 3]);
        assert!(results[0].is_ok() && results[1].is_err() && results[2].is_ok(), "{results:?}");
        assert_eq!((both.steps(&a), both.steps(&b), both.steps(&c)), (1, 0, 1));
        let only: Conditions<ScriptedSource, ScriptedSource> =
            Conditions::new(ScriptedSource::default(), None).unwrap();
        assert_eq!(only.offers().len(), 1);
        assert!(matches!(only.new_state(AvatarFrame::IDENTITY, Condition::Joystick), ConditionState::Touchwalker(_)));
    }
}
