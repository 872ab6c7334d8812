//! The feet while no finger is on the region. The model reads "both feet in the air" as a flight
//! phase and keeps running, so a lifted hand would send the avatar off; a real flight phase is
//! brief, so once no finger has been down for [`IdleStance::after_ms`] the feet are planted
//! side by side under the avatar, and it stands.

use glam::Vec2;
use touchwalker_client::FeetInput;

/// Turns a long "no finger down" into standing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IdleStance {
    /// How long both feet may be in the air before the avatar is made to stand (ms): longer
    /// than a running flight phase.
    pub after_ms: f64,
    /// Half the distance between the standing feet (m).
    pub half_spacing_m: f32,
    /// Since when no finger has been down.
    lifted_since_ms: Option<f64>,
}

impl Default for IdleStance {
    fn default() -> Self {
        Self { after_ms: 250.0, half_spacing_m: 0.1, lifted_since_ms: None }
    }
}

impl IdleStance {
    /// The input to send at `now_ms` for the UI's `input`: unchanged while a finger is down or
    /// for a short flight, else both feet planted (the facing target is kept).
    pub fn apply(&mut self, input: FeetInput, now_ms: f64) -> FeetInput {
        if input.feet.iter().any(Option::is_some) {
            self.lifted_since_ms = None;
            return input;
        }
        let since = *self.lifted_since_ms.get_or_insert(now_ms);
        if now_ms - since < self.after_ms {
            return input;
        }
        let h = self.half_spacing_m;
        FeetInput { feet: [Some(Vec2::new(h, 0.0)), Some(Vec2::new(-h, 0.0))], ..input }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_short_flight_passes_and_a_long_one_becomes_standing() {
        let mut idle = IdleStance::default();
        let step = FeetInput { feet: [Some(Vec2::new(0.1, 0.2)), None], turn_rad: None };
        assert_eq!(idle.apply(step, 0.0), step);
        let flight = FeetInput { feet: [None, None], turn_rad: Some(0.5) };
        assert_eq!(idle.apply(flight, 10.0), flight, "a flight phase is sent as it is");
        assert_eq!(idle.apply(flight, 200.0), flight);
        let standing = idle.apply(flight, 300.0);
        assert_eq!(standing.feet, [Some(Vec2::new(0.1, 0.0)), Some(Vec2::new(-0.1, 0.0))]);
        assert_eq!(standing.turn_rad, Some(0.5), "the joystick still turns a standing avatar");
        assert_eq!(idle.apply(step, 310.0), step, "a finger down walks again at once");
        assert_eq!(idle.apply(flight, 320.0), flight, "and the next flight is timed afresh");
    }
}
