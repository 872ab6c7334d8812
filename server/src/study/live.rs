//! The dashboard's live view of every session: a [`TapObserver`] that notes, per session, who
//! and what it is (participant, condition), its task and stage from the latest marks, its recent
//! latencies and pose rate, frames and losses, and a short top-down trail of the avatar. It only
//! notes and returns (it runs on the stepper's thread); the dashboard reads a snapshot.

use std::collections::{HashMap, VecDeque};
use std::sync::Mutex;

use serde::Serialize;
use touchwalker_proto::{Condition, STAGE_END_LABEL, StageEnd};

use crate::serve::{TapEvent, TapObserver};

/// Latencies kept per session for its percentiles.
const LATENCY_SAMPLES: usize = 300;
/// The window the pose rate is counted over (ms).
const RATE_WINDOW_MS: u64 = 2_000;
/// Trail points kept (one every [`TRAIL_EVERY`] frames).
const TRAIL_POINTS: usize = 240;
const TRAIL_EVERY: u64 = 5;
/// How long an ended session stays on the dashboard (ms).
const ENDED_KEPT_MS: u64 = 60_000;
/// Most sessions kept (the oldest ended ones go first).
const MAX_SESSIONS: usize = 512;

#[derive(Debug, Default)]
struct Watched {
    participant: Option<String>,
    session_label: Option<String>,
    condition: String,
    mode: String,
    started_ms: u64,
    frames: u64,
    frames_lost: u64,
    events_lost: u64,
    latencies_us: VecDeque<u64>,
    frame_times_ms: VecDeque<u64>,
    trail: VecDeque<[f32; 2]>,
    position_m: [f32; 2],
    heading_rad: f32,
    contacts: [bool; 2],
    task: Option<String>,
    stage: Option<String>,
    last_mark: Option<String>,
    ended_ms: Option<u64>,
    end_reason: Option<String>,
}

/// What the dashboard shows of one session.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct LiveSession {
    /// Its id.
    pub session_id: String,
    /// The participant label from its hello.
    pub participant: Option<String>,
    /// The session label from its hello.
    pub session_label: Option<String>,
    /// `touchwalker` or `joystick`.
    pub condition: String,
    /// `realtime` or `lockstep`.
    pub mode: String,
    /// When it started (ms since the Unix epoch).
    pub started_ms: u64,
    /// The task of its latest stage mark (the stage file's task, if the mark says), and stage.
    pub task: Option<String>,
    /// The stage of its latest `task:` mark.
    pub stage: Option<String>,
    /// The latest mark's label.
    pub last_mark: Option<String>,
    /// Median input-to-pose latency of the recent frames (ms).
    pub latency_p50_ms: Option<f64>,
    /// 99th percentile.
    pub latency_p99_ms: Option<f64>,
    /// Poses per second over the last two seconds.
    pub pose_rate_hz: f64,
    /// Frames offered to the recording.
    pub frames: u64,
    /// Frames that did not reach the recording (the tap's queue was full).
    pub frames_lost: u64,
    /// Other events that did not.
    pub events_lost: u64,
    /// The avatar's position on the ground (world x, z; m) and heading (rad, 0 faces +z).
    pub position_m: [f32; 2],
    /// Heading.
    pub heading_rad: f32,
    /// Feet in contact (left, right).
    pub contacts: [bool; 2],
    /// Recent positions (x, z), oldest first.
    pub trail: Vec<[f32; 2]>,
    /// When it ended, if it did.
    pub ended_ms: Option<u64>,
    /// Why.
    pub end_reason: Option<String>,
}

/// Every session's live figures.
#[derive(Debug, Default)]
pub struct Live {
    sessions: Mutex<HashMap<String, Watched>>,
}

fn condition_name(condition: Condition) -> String {
    serde_json::to_value(condition).ok().and_then(|v| v.as_str().map(str::to_owned)).unwrap_or_default()
}

fn percentile_ms(sorted_us: &[u64], q: f64) -> Option<f64> {
    if sorted_us.is_empty() {
        return None;
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss, clippy::cast_precision_loss)]
    let at = ((q * sorted_us.len() as f64).ceil() as usize).clamp(1, sorted_us.len()) - 1;
    #[allow(clippy::cast_precision_loss)]
    Some(sorted_us[at] as f64 / 1000.0)
}

impl Live {
    fn with<R>(&self, f: impl FnOnce(&mut HashMap<String, Watched>) -> R) -> R {
        f(&mut self.sessions.lock().unwrap_or_else(|e| e.into_inner()))
    }

    /// The sessions now, newest first (ended ones for a minute after their end).
    pub fn snapshot(&self, now_ms: u64) -> Vec<LiveSession> {
        self.with(|sessions| {
            sessions.retain(|_, w| w.ended_ms.is_none_or(|end| now_ms.saturating_sub(end) < ENDED_KEPT_MS));
            let mut out: Vec<LiveSession> = sessions
                .iter()
                .map(|(id, w)| {
                    let mut sorted: Vec<u64> = w.latencies_us.iter().copied().collect();
                    sorted.sort_unstable();
                    let recent = w.frame_times_ms.iter().filter(|t| now_ms.saturating_sub(**t) < RATE_WINDOW_MS);
                    #[allow(clippy::cast_precision_loss)]
                    let pose_rate_hz = recent.count() as f64 / (RATE_WINDOW_MS as f64 / 1000.0);
                    LiveSession {
                        session_id: id.clone(),
                        participant: w.participant.clone(),
                        session_label: w.session_label.clone(),
                        condition: w.condition.clone(),
                        mode: w.mode.clone(),
                        started_ms: w.started_ms,
                        task: w.task.clone(),
                        stage: w.stage.clone(),
                        last_mark: w.last_mark.clone(),
                        latency_p50_ms: percentile_ms(&sorted, 0.5),
                        latency_p99_ms: percentile_ms(&sorted, 0.99),
                        pose_rate_hz,
                        frames: w.frames,
                        frames_lost: w.frames_lost,
                        events_lost: w.events_lost,
                        position_m: w.position_m,
                        heading_rad: w.heading_rad,
                        contacts: w.contacts,
                        trail: w.trail.iter().copied().collect(),
                        ended_ms: w.ended_ms,
                        end_reason: w.end_reason.clone(),
                    }
                })
                .collect();
            out.sort_by(|a, b| b.started_ms.cmp(&a.started_ms).then_with(|| a.session_id.cmp(&b.session_id)));
            out
        })
    }
}

impl TapObserver for Live {
    fn observe(&self, event: &TapEvent) {
        let now = crate::serve::tap::now_ms();
        self.with(|sessions| match event {
            TapEvent::SessionStarted { session_id, mode, condition, participant, session_label, .. } => {
                if sessions.len() >= MAX_SESSIONS {
                    let oldest = sessions
                        .iter()
                        .filter(|(_, w)| w.ended_ms.is_some())
                        .min_by_key(|(_, w)| w.started_ms)
                        .map(|(id, _)| id.clone());
                    match oldest {
                        Some(id) => {
                            sessions.remove(&id);
                        }
                        None => return,
                    }
                }
                let watched = sessions.entry(session_id.clone()).or_default();
                watched.participant.clone_from(participant);
                watched.session_label.clone_from(session_label);
                watched.condition = condition_name(*condition);
                watched.mode =
                    serde_json::to_value(mode).ok().and_then(|v| v.as_str().map(str::to_owned)).unwrap_or_default();
                watched.started_ms = now;
                watched.ended_ms = None;
            }
            TapEvent::Frame { session_id, latency_us, pose, .. } => {
                let Some(w) = sessions.get_mut(session_id) else { return };
                w.frames += 1;
                if let Some(us) = latency_us {
                    if w.latencies_us.len() == LATENCY_SAMPLES {
                        w.latencies_us.pop_front();
                    }
                    w.latencies_us.push_back(*us);
                }
                w.frame_times_ms.push_back(now);
                while w.frame_times_ms.front().is_some_and(|t| now.saturating_sub(*t) >= RATE_WINDOW_MS) {
                    w.frame_times_ms.pop_front();
                }
                w.position_m = [pose.root_position_m[0], pose.root_position_m[2]];
                w.heading_rad = pose.avatar.heading_rad;
                w.contacts = pose.contacts;
                if w.frames % TRAIL_EVERY == 1 {
                    if w.trail.len() == TRAIL_POINTS {
                        w.trail.pop_front();
                    }
                    w.trail.push_back(w.position_m);
                }
            }
            TapEvent::Mark { session_id, label, data, .. } => {
                let Some(w) = sessions.get_mut(session_id) else { return };
                w.last_mark = Some(label.clone());
                if label.starts_with("task:") {
                    let data: Option<serde_json::Value> = data.as_deref().and_then(|d| serde_json::from_str(d).ok());
                    let field =
                        |key: &str| data.as_ref().and_then(|d| d.get(key)).and_then(|v| v.as_str()).map(str::to_owned);
                    if let Some(stage) = field("stage") {
                        w.stage = Some(stage);
                    }
                    if let Some(task) = field("task") {
                        w.task = Some(task);
                    }
                    if label == STAGE_END_LABEL {
                        let ended = data.clone().and_then(|d| serde_json::from_value::<StageEnd>(d).ok());
                        let stage = ended.map(|end| end.metrics.stage).or_else(|| w.stage.clone());
                        w.last_mark = Some(format!("{label} ({})", stage.unwrap_or_default()));
                    }
                }
            }
            // Moved to another server (a drain): it ends here.
            TapEvent::SessionEnded { session_id, reason, .. } | TapEvent::SessionMoved { session_id, reason } => {
                if let Some(w) = sessions.get_mut(session_id) {
                    w.ended_ms = Some(now);
                    w.end_reason = Some(reason.clone());
                }
            }
            TapEvent::Notice { .. } | TapEvent::ClockOffset { .. } => {}
        });
    }

    fn dropped(&self, session_id: &str, frame: bool) {
        self.with(|sessions| {
            if let Some(w) = sessions.get_mut(session_id) {
                if frame {
                    w.frames_lost += 1;
                } else {
                    w.events_lost += 1;
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_take_the_nearest_rank() {
        let us: Vec<u64> = (1..=100).map(|i| i * 1000).collect();
        assert_eq!(percentile_ms(&us, 0.5), Some(50.0));
        assert_eq!(percentile_ms(&us, 0.99), Some(99.0));
        assert_eq!(percentile_ms(&[], 0.5), None);
        assert_eq!(percentile_ms(&[7000], 0.99), Some(7.0));
    }
}
