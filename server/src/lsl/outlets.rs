//! The live LSL outlets: a tap observer that opens a pose and an input outlet per session as it
//! starts, pushes every frame to them stamped with the LSL clock reading the tap gave it, and
//! puts session starts and ends, resumes, and client marks (task and stage markers with their
//! metrics) on the server's one marker stream. It runs on the offering thread (the stepper's, a
//! session's) and only pushes into liblsl's buffers; a session's outlets open on a thread of
//! their own (liblsl takes milliseconds to open one), and its poses go out from then on. A failed
//! push is counted and logged once.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use serde_json::json;
use touchwalker_lsl::{Format, Library, Outlet, StreamSpec};
use touchwalker_proto::Mode;
use tracing::warn;

use super::layout;
use crate::basics::lock;
use crate::serve::tap::{TapClock, TapShared};
use crate::serve::{TapEvent, TapObserver};

/// One session's two outlets.
struct SessionOutlets {
    pose: Outlet,
    input: Outlet,
}

/// A live session: its participant, and its outlets once they are open.
struct Entry {
    participant: Option<String>,
    /// Which start of the session this is (a restored session starts again).
    start: u64,
    outlets: Option<SessionOutlets>,
}

/// The sessions by id.
type Sessions = Arc<Mutex<HashMap<String, Entry>>>;

/// Publishes the tap's events as LSL streams.
pub struct Publisher {
    library: Arc<Library>,
    shared: Arc<TapShared>,
    markers: Outlet,
    sessions: Sessions,
    starts: AtomicU64,
    /// Pushes or outlets that failed.
    pub failures: Arc<AtomicU64>,
}

impl std::fmt::Debug for Publisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Publisher").field("library", &self.library).finish_non_exhaustive()
    }
}

/// The marker stream's source id for a server named `instance`.
pub fn markers_source_id(instance: &str) -> String {
    format!("touchwalker/{instance}/markers")
}

impl Publisher {
    /// Opens the server's marker outlet; sessions' outlets open as they start. `shared` says
    /// what the motion source is (skeleton, rate).
    pub fn start(library: Arc<Library>, shared: Arc<TapShared>, instance: &str) -> anyhow::Result<Self> {
        let spec = StreamSpec {
            name: format!("TouchWalker markers {instance}"),
            kind: layout::MARKER_TYPE.into(),
            channel_count: 1,
            rate_hz: 0.0,
            format: Format::String,
            source_id: markers_source_id(instance),
            desc: vec![layout::channels_element(&[layout::Channel {
                label: "event".into(),
                unit: "json",
                kind: "Marker",
            }])],
        };
        let markers = library.outlet(&spec).map_err(|e| anyhow::anyhow!("LSL marker outlet: {e}"))?;
        Ok(Self {
            library,
            shared,
            markers,
            sessions: Sessions::default(),
            starts: AtomicU64::new(0),
            failures: Arc::default(),
        })
    }

    fn failed(&self, what: &str, error: &dyn std::fmt::Display) {
        failed(&self.failures, what, error);
    }

    /// A study step's start or end (`event`: `study_step_start`, `study_step_end`) on the marker
    /// stream: no session, the participant's, with `fields` (the step's index, kind, condition).
    pub fn study_step(&self, event: &str, participant: &str, fields: serde_json::Value) {
        let mut marker = json!({ "event": event, "session": null, "participant": participant });
        if let (Some(map), serde_json::Value::Object(more)) = (marker.as_object_mut(), fields) {
            map.extend(more);
        }
        self.marker(&marker.to_string());
    }

    fn marker(&self, text: &str) {
        if let Err(e) = self.markers.push_strings(&[text], self.library.local_clock()) {
            self.failed("marker", &e);
        }
    }

    fn participant(&self, session_id: &str) -> Option<String> {
        lock(&self.sessions).get(session_id).and_then(|s| s.participant.clone())
    }

    /// Opens a starting session's outlets on a thread of their own; they serve its poses once
    /// open, unless the session ended (or started again) meanwhile.
    fn open_outlets(&self, session_id: &str, participant: Option<&str>, condition: &str) {
        let start = self.starts.fetch_add(1, Ordering::Relaxed);
        let entry = Entry { participant: participant.map(str::to_owned), start, outlets: None };
        lock(&self.sessions).insert(session_id.to_owned(), entry);
        let (library, shared, sessions, failures) = (
            Arc::clone(&self.library),
            Arc::clone(&self.shared),
            Arc::clone(&self.sessions),
            Arc::clone(&self.failures),
        );
        let (id, participant, condition) =
            (session_id.to_owned(), participant.map(str::to_owned), condition.to_owned());
        let spawned = std::thread::Builder::new().name("touchwalker-lsl-open".into()).spawn(move || {
            match open(&library, &shared, &id, participant.as_deref(), &condition) {
                Ok(outlets) => {
                    if let Some(entry) = lock(&sessions).get_mut(&id).filter(|e| e.start == start) {
                        entry.outlets = Some(outlets);
                    }
                }
                Err(e) => failed(&failures, "session outlets", &e),
            }
        });
        if let Err(e) = spawned {
            self.failed("session outlets", &e);
        }
    }
}

fn failed(failures: &AtomicU64, what: &str, error: &dyn std::fmt::Display) {
    if failures.fetch_add(1, Ordering::Relaxed) == 0 {
        warn!("LSL: {what}: {error} (further failures are only counted)");
    }
}

/// A session's pose and input outlets, described from the motion source in `shared`.
fn open(
    library: &Library,
    shared: &TapShared,
    session_id: &str,
    participant: Option<&str>,
    condition: &str,
) -> anyhow::Result<SessionOutlets> {
    let source = shared.source().ok_or_else(|| anyhow::anyhow!("the motion source is not known yet"))?;
    let session = layout::session_elements(session_id, participant, condition);
    let pose_channels = layout::pose_channels(&source.skeleton);
    let mut pose_desc = vec![layout::channels_element(&pose_channels), layout::skeleton_element(&source.skeleton)];
    pose_desc.extend(session.iter().cloned());
    let pose = StreamSpec {
        name: layout::stream_name(participant, session_id, "pose"),
        kind: layout::POSE_TYPE.into(),
        channel_count: pose_channels.len(),
        rate_hz: f64::from(source.fps),
        format: Format::Float32,
        source_id: layout::source_id(participant, session_id, "pose"),
        desc: pose_desc,
    };
    let input_channels = layout::input_channels();
    let mut input_desc = vec![layout::channels_element(&input_channels)];
    input_desc.extend(session);
    let input = StreamSpec {
        name: layout::stream_name(participant, session_id, "input"),
        kind: layout::INPUT_TYPE.into(),
        channel_count: input_channels.len(),
        rate_hz: f64::from(source.fps),
        format: Format::Float32,
        source_id: layout::source_id(participant, session_id, "input"),
        desc: input_desc,
    };
    Ok(SessionOutlets { pose: library.outlet(&pose)?, input: library.outlet(&input)? })
}

impl TapClock for Publisher {
    fn now_s(&self) -> f64 {
        self.library.local_clock()
    }
}

impl TapObserver for Publisher {
    fn observe(&self, event: &TapEvent) {
        match event {
            TapEvent::Frame { session_id, input, step, pose, lsl_time_s, .. } => {
                let sessions = lock(&self.sessions);
                let Some(outlets) = sessions.get(session_id).and_then(|e| e.outlets.as_ref()) else { return };
                let at = lsl_time_s.unwrap_or_else(|| self.library.local_clock());
                let pushed = outlets.pose.push_f32(&layout::pose_sample(pose), at).and_then(|()| {
                    outlets.input.push_f32(&layout::input_sample(input.as_ref().map(|i| i.seq), step), at)
                });
                drop(sessions);
                if let Err(e) = pushed {
                    self.failed("frame", &e);
                }
            }
            TapEvent::SessionStarted { session_id, condition, client, participant, session_label, mode, .. } => {
                // A restored session starts again here: its outlets open again under the same ids.
                self.open_outlets(session_id, participant.as_deref(), condition.as_str());
                let mode = match mode {
                    Mode::Realtime => "realtime",
                    Mode::Lockstep => "lockstep",
                };
                let fields = json!({
                    "session_label": session_label, "condition": condition.as_str(), "client": client, "mode": mode,
                });
                self.marker(&layout::marker("session_start", session_id, participant.as_deref(), fields));
            }
            TapEvent::Mark { session_id, time_ms, client_time_ms, label, data } => {
                let fields = json!({
                    "label": label,
                    "data": layout::mark_data(data.as_deref()),
                    "server_time_ms": time_ms,
                    "client_time_ms": client_time_ms,
                });
                let participant = self.participant(session_id);
                self.marker(&layout::marker("mark", session_id, participant.as_deref(), fields));
            }
            TapEvent::Notice { session_id, kind, message, .. } => {
                if layout::notice_is_marker(kind) {
                    let participant = self.participant(session_id);
                    let fields = json!({ "detail": message });
                    self.marker(&layout::marker(kind, session_id, participant.as_deref(), fields));
                }
            }
            TapEvent::ClockOffset { session_id, estimate } => {
                let participant = self.participant(session_id);
                let fields = json!({
                    "offset_ms": estimate.offset_ms,
                    "uncertainty_ms": estimate.uncertainty_ms,
                    "server_time_ms": estimate.server_time_ms,
                    "probes": estimate.probes,
                });
                self.marker(&layout::marker("clock_offset", session_id, participant.as_deref(), fields));
            }
            TapEvent::SessionEnded { session_id, reason, .. } | TapEvent::SessionMoved { session_id, reason } => {
                let gone = lock(&self.sessions).remove(session_id);
                let event =
                    if matches!(event, TapEvent::SessionMoved { .. }) { "session_moved" } else { "session_end" };
                let participant = gone.as_ref().and_then(|g| g.participant.clone());
                // Closing an outlet joins liblsl's threads: not on the stepper's.
                if let Some(outlets) = gone.and_then(|g| g.outlets) {
                    let _ =
                        std::thread::Builder::new().name("touchwalker-lsl-close".into()).spawn(move || drop(outlets));
                }
                self.marker(&layout::marker(event, session_id, participant.as_deref(), json!({ "reason": reason })));
            }
        }
    }

    fn dropped(&self, _session_id: &str, _frame: bool) {}
}
