//! A scripted two-finger walk in the avatar's frame: each stance foot lands ahead, slides back
//! under the body as the avatar moves (as a planted fingertip does in TouchWalker-UI) and lifts
//! behind; the other foot lands before it lifts (double stance). For tests and benchmarks.

use glam::Vec2;

use super::engine::StepInput;

/// Gait parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SyntheticWalk {
    /// Walking speed (m/s): how fast a stance foot slides back.
    pub speed_m_per_s: f32,
    /// Frames a foot stays down.
    pub stance_frames: u32,
    /// Frames a foot is in the air.
    pub swing_frames: u32,
    /// Distance of each foot from the centre line (m).
    pub half_width_m: f32,
    /// Heading change asked for every frame (rad).
    pub turn_rad: f32,
    /// Frames per second.
    pub fps: f32,
}

impl Default for SyntheticWalk {
    fn default() -> Self {
        Self { speed_m_per_s: 1.2, stance_frames: 17, swing_frames: 13, half_width_m: 0.1, turn_rad: 0.0, fps: 30.0 }
    }
}

impl SyntheticWalk {
    /// The input for `frame` (left foot first; the right is half a cycle behind).
    pub fn input(&self, frame: u64) -> StepInput {
        let cycle = u64::from(self.stance_frames + self.swing_frames);
        let step = self.speed_m_per_s / self.fps;
        let land_z = step * self.stance_frames as f32 / 2.0;
        let feet = [0u64, 1].map(|side| {
            let phase = (frame + side * cycle / 2) % cycle;
            (phase < u64::from(self.stance_frames)).then(|| {
                let x = if side == 0 { self.half_width_m } else { -self.half_width_m };
                Vec2::new(x, land_z - step * phase as f32)
            })
        });
        StepInput { feet, turn_rad: Some(self.turn_rad), ..StepInput::default() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn walk_has_double_stance_and_alternates() {
        let walk = SyntheticWalk::default();
        let inputs: Vec<StepInput> = (0..120).map(|f| walk.input(f)).collect();
        assert!(inputs.iter().all(|i| i.feet.iter().any(Option::is_some)), "walking always has a foot down");
        assert!(inputs.iter().any(|i| i.feet.iter().all(Option::is_some)), "walking has double stance");
        assert!(inputs.iter().any(|i| i.feet[0].is_none()) && inputs.iter().any(|i| i.feet[1].is_none()));
        // A stance foot slides backwards in the avatar frame.
        let (a, b) = (inputs[1].feet[0].unwrap(), inputs[2].feet[0].unwrap());
        assert!(b.y < a.y && (a.y - b.y - 0.04).abs() < 1e-6);
    }
}
