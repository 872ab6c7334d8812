//! A finger-walking synthesizer: touch snapshots like a person's two fingers make on the touch
//! region, for the bot, load tests and browser tests. It owns the gait patterns (walk, run, side
//! steps, backwards, turning, standing) and samples them at any time, so any frame rate works.
//!
//! Each pattern is laid out in avatar-local ground metres and mapped to the region through
//! [`TouchRegion::region_from_avatar`], so it exercises the real mapping. A planted finger lands
//! ahead of where the body goes and slides back under it during its stance (the body moves over
//! it); the swinging finger is lifted and lands again ahead with a new touch id.

use std::fmt;
use std::str::FromStr;

use glam::Vec2;

use crate::ui::{TouchFrame, TouchRegion};

/// A named gait, as the bot's `--gait` takes it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Gait {
    /// Walking forward: the next finger lands before the other lifts (double stance).
    Walk,
    /// Running: no overlap, a moment with no finger down between steps.
    Run,
    /// Side steps to the avatar's left (lateral strokes).
    Side,
    /// Walking backwards.
    Back,
    /// Walking while the facing joystick turns left.
    Turn,
    /// A scripted loop of all of them, with stops and starts.
    Mixed,
}

impl Gait {
    /// Every gait, in the order [`Gait::NAMES`] lists them.
    pub const ALL: [Gait; 6] = [Gait::Walk, Gait::Run, Gait::Side, Gait::Back, Gait::Turn, Gait::Mixed];
    /// Their names.
    pub const NAMES: [&'static str; 6] = ["walk", "run", "side", "back", "turn", "mixed"];

    /// This gait's name.
    pub fn name(self) -> &'static str {
        let index = Self::ALL.iter().position(|&g| g == self).unwrap_or(0);
        Self::NAMES[index]
    }
}

impl fmt::Display for Gait {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A gait name that is not one of [`Gait::NAMES`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UnknownGait(pub String);

impl fmt::Display for UnknownGait {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "unknown gait {:?}; the gaits are {}", self.0, Gait::NAMES.join(", "))
    }
}

impl std::error::Error for UnknownGait {}

impl FromStr for Gait {
    type Err = UnknownGait;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let wanted = s.trim().to_ascii_lowercase();
        Gait::NAMES.iter().position(|&n| n == wanted).map(|i| Gait::ALL[i]).ok_or_else(|| UnknownGait(s.to_string()))
    }
}

/// A steady stepping pattern, in the avatar's frame (x = left, z = front, metres).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stride {
    /// Direction the body travels (unit, avatar-local ground); stance feet slide the other way.
    pub travel: Vec2,
    /// Body speed (m/s): how fast a stance foot slides.
    pub speed_m_per_s: f32,
    /// Steps per second (two steps make one stride cycle).
    pub cadence_steps_per_sec: f32,
    /// Share of a stride cycle each finger is down: above 0.5 gives double stance (walking),
    /// below it an airborne gap (running).
    pub stance_fraction: f32,
    /// Each finger's distance from the centre line (m; left at +x, right at -x).
    pub half_spacing_m: f32,
    /// Facing joystick deflection held meanwhile (unit disc, x right, y up).
    pub joystick: Vec2,
}

impl Stride {
    /// Forward walking as the server's synthetic walk: 1.2 m/s, 2 steps/s, each foot down 17 of
    /// 30 frames, feet ±0.1 m, landing 0.34 m ahead and lifting 0.34 m behind.
    pub fn walk() -> Self {
        Self {
            travel: Vec2::Y,
            speed_m_per_s: 1.2,
            cadence_steps_per_sec: 2.0,
            stance_fraction: 17.0 / 30.0,
            half_spacing_m: 0.1,
            joystick: Vec2::ZERO,
        }
    }

    /// Running: 3 m/s, 2.8 steps/s, each finger down 35 % of the cycle (an airborne gap of about
    /// 0.1 s between steps).
    pub fn run() -> Self {
        Self {
            speed_m_per_s: 3.0,
            cadence_steps_per_sec: 2.8,
            stance_fraction: 0.35,
            half_spacing_m: 0.08,
            ..Self::walk()
        }
    }

    /// Side steps to the avatar's left (`left`) or right at 0.4 m/s; the fingers stroke sideways
    /// and stay on their own side of the centre line.
    pub fn side(left: bool) -> Self {
        Self {
            travel: if left { Vec2::X } else { Vec2::NEG_X },
            speed_m_per_s: 0.4,
            cadence_steps_per_sec: 1.6,
            stance_fraction: 0.55,
            half_spacing_m: 0.18,
            ..Self::walk()
        }
    }

    /// Walking backwards at 0.6 m/s: stance feet slide forward.
    pub fn back() -> Self {
        Self {
            travel: Vec2::NEG_Y,
            speed_m_per_s: 0.6,
            cadence_steps_per_sec: 1.6,
            stance_fraction: 0.6,
            ..Self::walk()
        }
    }

    /// Walking at 1 m/s while holding the joystick a little over half left (≈ 40°/s to the left).
    pub fn turn_left() -> Self {
        Self { speed_m_per_s: 1.0, joystick: Vec2::new(-0.6, 0.3), ..Self::walk() }
    }

    /// The same pattern `tempo` times as fast (speed and cadence both; stride lengths kept).
    pub fn with_tempo(self, tempo: f32) -> Self {
        let tempo = if tempo.is_finite() && tempo > 0.0 { tempo } else { 1.0 };
        Self {
            speed_m_per_s: self.speed_m_per_s * tempo,
            cadence_steps_per_sec: self.cadence_steps_per_sec * tempo,
            ..self
        }
    }

    /// How far a stance foot slides (m).
    pub fn slide_m(&self) -> f32 {
        self.speed_m_per_s * self.stance_secs() as f32
    }

    fn cycle_secs(&self) -> f64 {
        2.0 / f64::from(self.cadence_steps_per_sec.max(0.05))
    }

    fn stance_secs(&self) -> f64 {
        self.cycle_secs() * f64::from(self.stance_fraction.clamp(0.05, 0.95))
    }
}

/// What the fingers do for a while.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Motion {
    /// Both fingers rest under the body, `half_spacing_m` either side of the centre line.
    Stand {
        /// Each finger's distance from the centre line (m).
        half_spacing_m: f32,
    },
    /// Stepping.
    Step(Stride),
}

/// One part of a script.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Segment {
    /// What the fingers do.
    pub motion: Motion,
    /// For how long (s; infinite for a gait that never ends).
    pub duration_secs: f64,
}

/// Synthesizes touch snapshots for a script of segments, looping it when it is finite.
#[derive(Clone, Debug, PartialEq)]
pub struct GaitSynth {
    /// The region the fingers touch.
    pub region: TouchRegion,
    /// The script; every segment starts with fresh touches.
    pub segments: Vec<Segment>,
}

impl GaitSynth {
    /// The named gait on `region`; [`Gait::Mixed`] is [`GaitSynth::mixed_script`] on a loop.
    pub fn new(gait: Gait, region: TouchRegion) -> Self {
        let forever = |stride| vec![Segment { motion: Motion::Step(stride), duration_secs: f64::INFINITY }];
        let segments = match gait {
            Gait::Walk => forever(Stride::walk()),
            Gait::Run => forever(Stride::run()),
            Gait::Side => forever(Stride::side(true)),
            Gait::Back => forever(Stride::back()),
            Gait::Turn => forever(Stride::turn_left()),
            Gait::Mixed => Self::mixed_script(),
        };
        Self { region, segments }
    }

    /// One stride pattern forever.
    pub fn steady(stride: Stride, region: TouchRegion) -> Self {
        Self { region, segments: vec![Segment { motion: Motion::Step(stride), duration_secs: f64::INFINITY }] }
    }

    /// The mixed script (27 s): stand, walk, turn, walk faster, stop, side steps left and right,
    /// backwards, stop, run, walk.
    pub fn mixed_script() -> Vec<Segment> {
        let step = |stride, duration_secs| Segment { motion: Motion::Step(stride), duration_secs };
        let stand = |duration_secs| Segment { motion: Motion::Stand { half_spacing_m: 0.1 }, duration_secs };
        vec![
            stand(1.5),
            step(Stride::walk(), 3.0),
            step(Stride::turn_left(), 3.0),
            step(Stride::walk().with_tempo(1.3), 2.0),
            stand(1.5),
            step(Stride::side(true), 2.5),
            step(Stride::side(false), 2.5),
            step(Stride::back(), 3.0),
            stand(1.0),
            step(Stride::run(), 3.0),
            step(Stride::walk(), 4.0),
        ]
    }

    /// The script's length (s; infinite if a segment is).
    pub fn duration_secs(&self) -> f64 {
        self.segments.iter().map(|s| s.duration_secs).sum()
    }

    /// The lap, the segment's index and the time into it at `time_secs` (a finite script loops,
    /// negative times read 0).
    fn locate(&self, time_secs: f64) -> (f64, usize, f64) {
        let t = if time_secs.is_finite() { time_secs.max(0.0) } else { 0.0 };
        let total = self.duration_secs();
        let (lap, mut local) =
            if total.is_finite() && total > 0.0 { ((t / total).floor(), t % total) } else { (0.0, t) };
        let mut index = 0;
        while index + 1 < self.segments.len() && local >= self.segments[index].duration_secs {
            local -= self.segments[index].duration_secs;
            index += 1;
        }
        (lap, index, local)
    }

    /// What the fingers ask for at `time_secs`, as a movement stick would: the body's velocity in
    /// the avatar frame (x = left, z = front, m/s; zero while standing) and the facing joystick's
    /// deflection. The joystick condition's bot follows the same paths with it.
    pub fn intent_at(&self, time_secs: f64) -> (Vec2, Vec2) {
        let (_, index, _) = self.locate(time_secs);
        match self.segments.get(index).map(|s| s.motion) {
            Some(Motion::Step(stride)) => (stride.travel.normalize_or(Vec2::Y) * stride.speed_m_per_s, stride.joystick),
            Some(Motion::Stand { .. }) | None => (Vec2::ZERO, Vec2::ZERO),
        }
    }

    /// The touch snapshot at `time_secs` (from 0; a finite script loops, negative times read 0).
    pub fn frame_at(&self, time_secs: f64) -> TouchFrame {
        let (lap, index, local) = self.locate(time_secs);
        let Some(segment) = self.segments.get(index) else {
            return TouchFrame { time_secs, ..TouchFrame::default() };
        };
        // Touch ids: unique per segment run (lap, segment), finger and landing.
        let run = (lap as u64).wrapping_mul(self.segments.len() as u64).wrapping_add(index as u64);
        let id = |landing: u64, finger: u64| {
            (run.wrapping_shl(20).wrapping_add(landing.wrapping_mul(2)).wrapping_add(finger).wrapping_add(1)) as u32
        };
        let side_x = |finger: u64, half_spacing_m: f32| if finger == 0 { half_spacing_m } else { -half_spacing_m };
        let mut touches = Vec::with_capacity(2);
        let joystick = match segment.motion {
            Motion::Stand { half_spacing_m } => {
                for finger in 0..2 {
                    touches.push((id(0, finger), Vec2::new(side_x(finger, half_spacing_m), 0.0)));
                }
                Vec2::ZERO
            }
            Motion::Step(stride) => {
                let (cycle, stance) = (stride.cycle_secs(), stride.stance_secs());
                let slide_m = stride.slide_m();
                let travel = stride.travel.normalize_or(Vec2::Y);
                for finger in 0..2 {
                    // The right finger is half a cycle behind the left.
                    let phase_secs = local - cycle / 2.0 * finger as f64;
                    let cycles = (phase_secs / cycle).floor();
                    let in_cycle = phase_secs - cycles * cycle;
                    if in_cycle < stance {
                        let through = (in_cycle / stance) as f32;
                        let along_m = slide_m * (0.5 - through);
                        let foot = Vec2::new(side_x(finger, stride.half_spacing_m), 0.0) + travel * along_m;
                        touches.push((id((cycles + 1.0) as u64, finger), foot));
                    }
                }
                stride.joystick
            }
        };
        let touches = touches
            .into_iter()
            .map(|(id, avatar_m)| (id, self.region.region_from_avatar(avatar_m).clamp(Vec2::ZERO, Vec2::ONE)))
            .collect();
        TouchFrame { time_secs, touches, joystick }
    }

    /// Snapshots at `rate_hz` from 0 for `duration_secs`.
    pub fn frames(&self, rate_hz: f64, duration_secs: f64) -> Vec<TouchFrame> {
        let count = if rate_hz > 0.0 && duration_secs > 0.0 { (duration_secs * rate_hz).ceil() as usize } else { 0 };
        (0..count).map(|i| self.frame_at(i as f64 / rate_hz)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::FeetInput;
    use crate::ui::TouchWalkerUi;

    #[test]
    fn the_intent_is_the_gaits_body_velocity_and_standing_asks_for_none() {
        let synth = GaitSynth::new(Gait::Side, TouchRegion::default());
        let (velocity, joystick) = synth.intent_at(3.0);
        assert!((velocity - Vec2::new(0.4, 0.0)).length() < 1e-6, "side steps go left: {velocity}");
        assert_eq!(joystick, Vec2::ZERO);
        let mixed = GaitSynth::new(Gait::Mixed, TouchRegion::default());
        assert_eq!(mixed.intent_at(0.5).0, Vec2::ZERO, "the mixed script starts standing");
        assert!((mixed.intent_at(2.0).0 - Vec2::new(0.0, 1.2)).length() < 1e-6, "then walks");
        let (_, turning) = GaitSynth::new(Gait::Turn, TouchRegion::default()).intent_at(1.0);
        assert!(turning.x < 0.0, "the turn gait holds the facing stick left: {turning}");
    }

    /// The feet input and foot touch ids per frame of `gait` through TouchWalker-UI.
    fn through_ui(synth: &GaitSynth, rate_hz: f64, secs: f64) -> Vec<(FeetInput, [Option<u32>; 2])> {
        let mut ui = TouchWalkerUi::new(synth.region);
        synth
            .frames(rate_hz, secs)
            .iter()
            .map(|frame| {
                ui.apply_frame(frame);
                (ui.input(), ui.foot_touches().map(|t| t.map(|t| t.id)))
            })
            .collect()
    }

    fn gait(gait: Gait) -> GaitSynth {
        GaitSynth::new(gait, TouchRegion::default())
    }

    /// Per-frame motion of each stance foot held by the same touch: (dx, dz) pairs.
    fn stance_slides(frames: &[(FeetInput, [Option<u32>; 2])]) -> Vec<Vec2> {
        frames
            .windows(2)
            .flat_map(|w| {
                (0..2).filter_map(move |i| match (w[0].0.feet[i], w[1].0.feet[i]) {
                    (Some(a), Some(b)) if w[0].1[i] == w[1].1[i] => Some(b - a),
                    _ => None,
                })
            })
            .collect()
    }

    #[test]
    fn walking_has_double_stance_and_always_a_foot_down() {
        for rate in [30.0, 60.0] {
            let frames = through_ui(&gait(Gait::Walk), rate, 4.0);
            assert!(frames.iter().all(|(f, _)| f.feet.iter().any(Option::is_some)), "{rate} Hz: a foot is always down");
            assert!(frames.iter().any(|(f, _)| f.feet.iter().all(Option::is_some)), "{rate} Hz: double stance");
            assert!(frames.iter().any(|(f, _)| f.feet[0].is_none()) && frames.iter().any(|(f, _)| f.feet[1].is_none()));
            assert!(stance_slides(&frames).iter().all(|d| d.y < 0.0 && d.x.abs() < 1e-5), "stance feet slide back");
        }
    }

    #[test]
    fn running_has_airborne_gaps_and_never_both_feet() {
        for rate in [30.0, 60.0] {
            let frames = through_ui(&gait(Gait::Run), rate, 4.0);
            assert!(frames.iter().any(|(f, _)| f.feet == [None, None]), "{rate} Hz: airborne frames");
            assert!(!frames.iter().any(|(f, _)| f.feet.iter().all(Option::is_some)), "{rate} Hz: never both down");
            assert!(frames.iter().any(|(f, _)| f.feet[0].is_some()) && frames.iter().any(|(f, _)| f.feet[1].is_some()));
        }
    }

    #[test]
    fn side_steps_move_the_feet_along_x() {
        for (synth, sign) in
            [(gait(Gait::Side), -1.0), (GaitSynth::steady(Stride::side(false), TouchRegion::default()), 1.0)]
        {
            let frames = through_ui(&synth, 30.0, 4.0);
            let slides = stance_slides(&frames);
            assert!(!slides.is_empty());
            assert!(slides.iter().all(|d| d.x * sign > 0.0 && d.y.abs() < 1e-5), "lateral strokes: {slides:?}");
            // Each foot stays on its own side.
            assert!(
                frames.iter().all(|(f, _)| f.feet[0].is_none_or(|p| p.x > 0.0) && f.feet[1].is_none_or(|p| p.x < 0.0))
            );
        }
    }

    #[test]
    fn walking_backwards_slides_stance_feet_forward() {
        let frames = through_ui(&gait(Gait::Back), 30.0, 4.0);
        let slides = stance_slides(&frames);
        assert!(!slides.is_empty() && slides.iter().all(|d| d.y > 0.0), "{slides:?}");
    }

    #[test]
    fn turning_asks_for_a_left_turn_while_walking() {
        let frames = through_ui(&gait(Gait::Turn), 30.0, 3.0);
        assert!(frames.iter().all(|(f, _)| f.turn_rad.is_some_and(|t| t > 0.01)), "{:?}", frames[0].0);
        assert!(frames.iter().any(|(f, _)| f.feet.iter().all(Option::is_some)));
        assert!(through_ui(&gait(Gait::Walk), 30.0, 1.0).iter().all(|(f, _)| f.turn_rad.is_none()));
    }

    #[test]
    fn every_landing_is_a_new_touch() {
        let synth = gait(Gait::Walk);
        let frames = synth.frames(30.0, 5.0);
        let mut landings = Vec::new();
        let mut previous: Vec<u32> = Vec::new();
        for frame in &frames {
            for &(id, _) in &frame.touches {
                if !previous.contains(&id) {
                    landings.push(id);
                }
            }
            previous = frame.touches.iter().map(|t| t.0).collect();
        }
        let mut unique = landings.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), landings.len(), "no id comes back: {landings:?}");
        assert!((9..=11).contains(&landings.len()), "2 steps per second for 5 s: {}", landings.len());
    }

    #[test]
    fn the_default_walk_matches_the_servers_synthetic_walk() {
        // server/src/runtime/synthetic.rs at its defaults: the left foot's phase is frame % 30, the
        // right's (frame + 15) % 30; down for phases 0..17 at (±0.1, 0.34 - 0.04 * phase).
        let frames = through_ui(&gait(Gait::Walk), 30.0, 3.0);
        for (frame, (input, _)) in frames.iter().enumerate() {
            for (side, x) in [(0usize, 0.1f32), (1, -0.1)] {
                let phase = (frame + side * 15) % 30;
                let expected = (phase < 17).then(|| Vec2::new(x, 0.34 - 0.04 * phase as f32));
                match (input.feet[side], expected) {
                    (Some(got), Some(want)) => assert!((got - want).length() < 1e-4, "frame {frame}: {got} vs {want}"),
                    (got, want) => assert_eq!(got, want, "frame {frame} side {side}"),
                }
            }
        }
    }

    #[test]
    fn mixed_stands_still_then_walks_and_covers_every_pattern() {
        let synth = gait(Gait::Mixed);
        let frames = through_ui(&synth, 30.0, synth.duration_secs());
        // Standing: both feet down and still for the first second and a half.
        let standing = &frames[..45];
        assert!(standing.iter().all(|(f, _)| f.feet.iter().all(Option::is_some) && f.feet == standing[0].0.feet));
        let slides = stance_slides(&frames);
        assert!(slides.iter().any(|d| d.y < -0.01), "walks forward");
        assert!(slides.iter().any(|d| d.y > 0.01), "walks backwards");
        assert!(slides.iter().any(|d| d.x > 0.005) && slides.iter().any(|d| d.x < -0.005), "side steps both ways");
        assert!(frames.iter().any(|(f, _)| f.turn_rad.is_some()), "turns");
        assert!(frames.iter().any(|(f, _)| f.feet == [None, None]), "runs");
        // It loops: the second lap starts standing again.
        assert_eq!(synth.frame_at(synth.duration_secs() + 0.5).touches.len(), 2);
    }

    #[test]
    fn gait_names_parse_and_a_bad_one_lists_the_valid_names() {
        for (name, gait) in Gait::NAMES.iter().zip(Gait::ALL) {
            assert_eq!(name.parse::<Gait>(), Ok(gait));
            assert_eq!(gait.to_string(), *name);
        }
        assert_eq!(" Walk ".parse::<Gait>(), Ok(Gait::Walk));
        let message = "jog".parse::<Gait>().unwrap_err().to_string();
        assert_eq!(message, "unknown gait \"jog\"; the gaits are walk, run, side, back, turn, mixed");
    }

    #[test]
    fn tempo_speeds_up_without_longer_strides() {
        let fast = Stride::walk().with_tempo(1.5);
        assert!((fast.speed_m_per_s - 1.8).abs() < 1e-6 && (fast.cadence_steps_per_sec - 3.0).abs() < 1e-6);
        assert!((fast.slide_m() - Stride::walk().slide_m()).abs() < 1e-5);
    }
}
