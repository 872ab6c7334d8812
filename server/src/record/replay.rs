//! `replay`: re-runs a recorded session's step inputs, exactly as the runtime applied them,
//! through a model in lockstep (one session, batch of one) and says how far the replayed poses
//! are from the recorded ones. A lockstep session replayed with its own model gives them back
//! bit for bit; a realtime one (stepped in batches with other sessions) or another model gives
//! a per-frame deviation. A joystick session is replayed through the clip player
//! ([`replay_with`] and the baseline's `ClipSource`), the same way.

use serde::Serialize;
use touchwalker_motion::AvatarFrame;
use touchwalker_proto::Condition;

use super::rows::FrameRow;
use crate::runtime::{Engine, PoseFrame};
use crate::serve::MotionSource;

/// How one replayed frame differs from the recorded one.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct FrameDeviation {
    /// The frame's tick.
    pub tick: i64,
    /// Root position distance (m).
    pub root_m: f32,
    /// Largest joint rotation difference (rad).
    pub rotation_rad: f32,
    /// Whether every number is the same bit for bit.
    pub identical: bool,
}

/// A replay's outcome.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ReplayReport {
    /// The session.
    pub session_id: String,
    /// Its mode.
    pub mode: String,
    /// The model it was recorded with (`name hash`).
    pub recorded_model: String,
    /// The model it was replayed with.
    pub replay_model: String,
    /// Frames recorded.
    pub frames: usize,
    /// Frames replayed (up to the first gap in the ticks, where an input is missing).
    pub replayed: usize,
    /// Frames identical bit for bit.
    pub identical: usize,
    /// Whether every replayed frame is identical.
    pub bit_identical: bool,
    /// Largest root position deviation (m).
    pub max_root_m: f32,
    /// Mean root position deviation (m).
    pub mean_root_m: f32,
    /// Largest joint rotation deviation (rad).
    pub max_rotation_rad: f32,
    /// Mean of the per-frame largest rotation deviations (rad).
    pub mean_rotation_rad: f32,
    /// Frames whose contacts differ.
    pub contact_mismatches: usize,
    /// Where replay stopped early and why.
    pub stopped: Option<String>,
    /// Per frame.
    pub per_frame: Vec<FrameDeviation>,
}

impl ReplayReport {
    /// A short human summary.
    pub fn describe(&self) -> String {
        let mut text = format!(
            "session {} ({}) recorded with {}\nreplayed with {}: {} of {} frames, {} identical bit for bit\n\
             root deviation: max {:.6} m, mean {:.6} m; rotation deviation: max {:.6} rad, mean {:.6} rad; \
             contacts differ in {} frames\n",
            self.session_id,
            self.mode,
            self.recorded_model,
            self.replay_model,
            self.replayed,
            self.frames,
            self.identical,
            self.max_root_m,
            self.mean_root_m,
            self.max_rotation_rad,
            self.mean_rotation_rad,
            self.contact_mismatches
        );
        if let Some(why) = &self.stopped {
            let _ = std::fmt::Write::write_fmt(&mut text, format_args!("stopped early: {why}\n"));
        }
        text.push_str(if self.bit_identical { "result: identical\n" } else { "result: deviates\n" });
        text
    }
}

/// The angle between two rotations (rad), from the chord between the quaternions (exact 0 for
/// equal ones, accurate for small angles where `acos` of the dot product is not).
fn angle_rad(a: [f32; 4], b: [f32; 4]) -> f32 {
    let (a, b) = (a.map(f64::from), b.map(f64::from));
    let dot: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
    let sign = if dot < 0.0 { -1.0 } else { 1.0 };
    let chord = a.iter().zip(&b).map(|(x, y)| (x - sign * y).powi(2)).sum::<f64>().sqrt();
    (4.0 * (chord / 2.0).min(1.0).asin()) as f32
}

fn compare(frame: &FrameRow, replayed: &PoseFrame) -> (FrameDeviation, bool) {
    let root = replayed.root_position_m.to_array();
    let rotations: Vec<[f32; 4]> = replayed.local_rotations.iter().map(|q| q.to_array()).collect();
    let root_m = root.iter().zip(&frame.root_m).map(|(a, b)| (a - b) * (a - b)).sum::<f32>().sqrt();
    let rotation_rad = rotations.iter().zip(&frame.rotations).map(|(a, b)| angle_rad(*a, *b)).fold(0.0, f32::max);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let identical = bits(&root) == bits(&frame.root_m)
        && rotations.len() == frame.rotations.len()
        && rotations.iter().zip(&frame.rotations).all(|(a, b)| bits(a) == bits(b))
        && bits(&replayed.avatar.origin_m.to_array()) == bits(&frame.avatar_m)
        && replayed.avatar.heading_rad.to_bits() == frame.heading_rad.to_bits()
        && bits(&replayed.foot_heights_m) == bits(&frame.foot_heights_m)
        && replayed.contacts == frame.contacts;
    (FrameDeviation { tick: frame.tick, root_m, rotation_rad, identical }, replayed.contacts != frame.contacts)
}

/// Replays `frames` (one session's, in tick order) through `engine` from the start pose.
pub fn replay(engine: &mut Engine, frames: &[FrameRow]) -> ReplayReport {
    replay_with(engine, Condition::Touchwalker, frames)
}

/// Replays `frames` of a `condition` session through any motion source from the start pose.
pub fn replay_with<S: MotionSource>(engine: &mut S, condition: Condition, frames: &[FrameRow]) -> ReplayReport {
    let mut report = ReplayReport { frames: frames.len(), ..ReplayReport::default() };
    let mut state = engine.new_state(AvatarFrame::IDENTITY, condition);
    for (expected_tick, frame) in (1..).zip(frames) {
        if frame.tick != expected_tick {
            report.stopped = Some(format!(
                "frame {} is missing from the recording (the next recorded is {}); the inputs after it cannot be replayed",
                expected_tick, frame.tick
            ));
            break;
        }
        let (mut results, _) = engine.step(&mut [&mut state], &[frame.step()]);
        let replayed = match results.pop() {
            Some(Ok(pose)) => pose,
            Some(Err(e)) => {
                report.stopped = Some(format!("the model refused frame {}: {e}", frame.tick));
                break;
            }
            None => {
                report.stopped = Some("the model returned nothing".into());
                break;
            }
        };
        let (deviation, contacts_differ) = compare(frame, &replayed);
        report.contact_mismatches += usize::from(contacts_differ);
        report.identical += usize::from(deviation.identical);
        report.max_root_m = report.max_root_m.max(deviation.root_m);
        report.max_rotation_rad = report.max_rotation_rad.max(deviation.rotation_rad);
        report.mean_root_m += deviation.root_m;
        report.mean_rotation_rad += deviation.rotation_rad;
        report.per_frame.push(deviation);
        report.replayed += 1;
    }
    if report.replayed > 0 {
        report.mean_root_m /= report.replayed as f32;
        report.mean_rotation_rad /= report.replayed as f32;
    }
    report.bit_identical = report.stopped.is_none() && report.identical == report.frames;
    report
}
