//! The tap on the frame path: every session start, applied input with the pose it produced,
//! notice (refused input, resume, disconnect), client mark and session end, as [`TapEvent`]s on
//! a bounded channel. The recorder (`crate::record`) consumes it on its own thread; the stepper
//! and the sessions never wait for it: a full queue drops the event, counts it in
//! `touchwalker_tap_dropped_total` and, per session, in [`TapShared::take_lost`], so the record
//! says what it is missing, and says so in the log (at most every few seconds).
//!
//! The queue is shared fairly: what clients cause (notices and marks) may fill at most a quarter
//! of it, and one session at most [`SESSION_EVENT_SHARE`] of that quarter, so a session flooding
//! it loses its own rows first and never another session's frames.
//!
//! Beside the channel, [`TapShared`] carries what both ends share: the motion source's
//! description (skeleton, rate: set once when the server starts), the per-session losses, and
//! the recorder's health for `/healthz` and `/metrics`.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

use touchwalker_proto::{Condition, Event, EventCode, Input, Mark, Mode, Pose};

use super::clock::ClockEstimate;
use super::metrics::Metrics;
use super::source::SourceInfo;
use crate::runtime::StepInput;

/// Something the recorder may want to keep.
// Frames are nearly every event: boxing them to shrink the rare ones would allocate per frame.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq)]
pub enum TapEvent {
    /// A session began.
    SessionStarted {
        /// Its id.
        session_id: String,
        /// How it is stepped.
        mode: Mode,
        /// Its study condition (what moves it; a joystick session's inputs carry `stick`).
        condition: Condition,
        /// The client's name.
        client: String,
        /// Participant label from the hello.
        participant: Option<String>,
        /// Session label from the hello.
        session_label: Option<String>,
        /// The motion source's name and hash.
        model: String,
    },
    /// One step: the input applied (`None` when a realtime tick had no new input and reused
    /// the last) and the pose that came out.
    Frame {
        /// The session.
        session_id: String,
        /// The input that produced this pose.
        input: Option<Input>,
        /// The step input exactly as the runtime applied it (for a reused input: with the
        /// `frame_tick` its feet are in). Replaying these reproduces the poses.
        step: StepInput,
        /// Microseconds from the input's arrival at the server to this pose (`None` when the
        /// input was reused).
        latency_us: Option<u64>,
        /// The pose.
        pose: Pose,
        /// LSL's clock as the pose was offered (s), stamped by the tap when a
        /// [`TapShared::clock`] is set (docs/lsl.md); `None` otherwise.
        lsl_time_s: Option<f64>,
    },
    /// Something that happened to a session that is not a frame: a refused message, a resume,
    /// a dropped connection.
    Notice {
        /// The session.
        session_id: String,
        /// Server clock (ms since the Unix epoch).
        time_ms: u64,
        /// What: an event code (`bad_input`, `out_of_order`, ...) or `resumed`, `disconnected`.
        kind: String,
        /// The detail (the event's message, the disconnect's cause).
        message: String,
        /// The input it concerns, if any.
        seq: Option<u64>,
    },
    /// A client's labelled mark (task and stage markers, answers), validated.
    Mark {
        /// The session.
        session_id: String,
        /// Server clock when it arrived (ms since the Unix epoch).
        time_ms: u64,
        /// The client's clock, if it sent one.
        client_time_ms: Option<f64>,
        /// The label.
        label: String,
        /// Its data as JSON text, if any.
        data: Option<String>,
    },
    /// One window of clock probes' estimate of the session's client clock (`serve::clock`).
    ClockOffset {
        /// The session.
        session_id: String,
        /// The estimate.
        estimate: ClockEstimate,
    },
    /// A session ended (its state is gone).
    SessionEnded {
        /// The session.
        session_id: String,
        /// Why (`"bye"`, `"resume grace expired"`, `"shutdown"`).
        reason: String,
        /// When it ended (ms since the Unix epoch) if not when this is taken: a session whose
        /// connection went ends when it went, not after its resume grace.
        ended_ms: Option<u64>,
    },
    /// A session left this server alive (a drain saved it for another server to go on with):
    /// its recording stays open.
    SessionMoved {
        /// The session.
        session_id: String,
        /// Why, and what was saved.
        reason: String,
    },
}

pub use crate::basics::now_ms;

impl TapEvent {
    /// A notice of an event sent to the session's client.
    pub fn notice(session_id: &str, event: &Event) -> Self {
        Self::Notice {
            session_id: session_id.to_owned(),
            time_ms: now_ms(),
            kind: event.code.as_str().to_owned(),
            message: event.message.clone(),
            seq: event.seq,
        }
    }

    /// A notice of something that is not an event sent to the client (`resumed`, `disconnected`).
    pub fn happened(session_id: &str, kind: &str, message: impl Into<String>) -> Self {
        Self::Notice {
            session_id: session_id.to_owned(),
            time_ms: now_ms(),
            kind: kind.to_owned(),
            message: message.into(),
            seq: None,
        }
    }

    /// A validated client mark; the refusal is a `bad_message` event naming the field.
    pub fn mark(session_id: &str, mark: Mark) -> Result<Self, Event> {
        mark.validate().map_err(|message| Event {
            code: EventCode::BadMessage,
            message: format!("{message}; the mark was not recorded"),
            seq: None,
        })?;
        Ok(Self::Mark {
            session_id: session_id.to_owned(),
            time_ms: now_ms(),
            client_time_ms: mark.client_time_ms,
            label: mark.label,
            data: mark.data.map(|d| d.to_string()),
        })
    }

    /// A clock offset estimate of session `session_id`.
    pub fn clock_offset(session_id: &str, estimate: ClockEstimate) -> Self {
        Self::ClockOffset { session_id: session_id.to_owned(), estimate }
    }

    /// Whether a client's messages cause it (a notice or a mark: the kinds a client could send
    /// without end); these take places in the queue's client-caused share.
    pub fn is_client_caused(&self) -> bool {
        matches!(self, Self::Notice { .. } | Self::Mark { .. })
    }

    /// The session the event belongs to.
    pub fn session_id(&self) -> &str {
        match self {
            Self::SessionStarted { session_id, .. }
            | Self::Frame { session_id, .. }
            | Self::Notice { session_id, .. }
            | Self::Mark { session_id, .. }
            | Self::ClockOffset { session_id, .. }
            | Self::SessionEnded { session_id, .. }
            | Self::SessionMoved { session_id, .. } => session_id,
        }
    }
}

/// Events a session lost on the way to the recorder.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Lost {
    /// Frames.
    pub frames: u64,
    /// Anything else (notices, marks, starts, ends).
    pub events: u64,
}

/// What the recorder reports about itself.
#[derive(Debug, Default)]
pub struct RecorderHealth {
    /// Why the recording is degraded (the last write error), `None` while healthy.
    pub degraded: Mutex<Option<String>>,
    /// Frames written to storage.
    pub frames_written: AtomicU64,
    /// Frames lost between the tap and storage (queue full or failed writes).
    pub frames_lost: AtomicU64,
    /// Failed batch writes.
    pub write_errors: AtomicU64,
    /// Frames skipped because their (session, tick) was already recorded.
    pub frames_duplicate: AtomicU64,
    /// Batches committed.
    pub batches: AtomicU64,
}

/// Something that watches every tap event as it is offered (the study dashboard's live view):
/// called on the offering thread (the stepper's, a session's), so it must only note and return.
pub trait TapObserver: Send + Sync + std::fmt::Debug {
    /// An event offered to the tap.
    fn observe(&self, event: &TapEvent);
    /// An event the tap's full queue dropped (it never reaches the recording).
    fn dropped(&self, session_id: &str, frame: bool);
}

/// A clock the tap stamps each frame with as it is offered (LSL's, docs/lsl.md).
pub trait TapClock: Send + Sync + std::fmt::Debug {
    /// Seconds now.
    fn now_s(&self) -> f64;
}

/// Several observers watching the same tap, in order.
#[derive(Debug)]
pub struct TapObservers(pub Vec<Arc<dyn TapObserver>>);

impl TapObserver for TapObservers {
    fn observe(&self, event: &TapEvent) {
        self.0.iter().for_each(|o| o.observe(event));
    }

    fn dropped(&self, session_id: &str, frame: bool) {
        self.0.iter().for_each(|o| o.dropped(session_id, frame));
    }
}

/// The part of the client-caused share one session may hold (1/8: a flooder leaves the rest to
/// the others).
pub const SESSION_EVENT_SHARE: usize = 8;
/// Drops are logged at most this often (each warning carries the totals).
const DROP_WARN_EVERY: Duration = Duration::from_secs(5);

/// Which client-caused events (notices, marks) are in the queue, overall and per session.
#[derive(Debug, Default)]
struct EventShare {
    /// Client-caused events the queue may hold.
    limit: usize,
    /// A session's part of `limit`.
    per_session: usize,
    queued: usize,
    by_session: HashMap<String, usize>,
}

/// What the tap's two ends share.
#[derive(Debug, Default)]
pub struct TapShared {
    source: OnceLock<SourceInfo>,
    lost: Mutex<HashMap<String, Lost>>,
    share: Mutex<EventShare>,
    /// Drops so far (frames, other events), and when they were last logged.
    dropped_frames: AtomicU64,
    dropped_events: AtomicU64,
    drop_warned: Mutex<Option<Instant>>,
    /// Set by a recorder that consumes this tap.
    pub health: OnceLock<Arc<RecorderHealth>>,
    /// Set (once) by whoever watches the events live.
    pub observer: OnceLock<Arc<dyn TapObserver>>,
    /// Set (once) by whoever publishes frames on another clock: each frame carries its reading.
    pub clock: OnceLock<Arc<dyn TapClock>>,
}

impl TapShared {
    /// The motion source's description, once the server has started.
    pub fn source(&self) -> Option<&SourceInfo> {
        self.source.get()
    }

    /// Takes the losses counted since the last call, per session.
    pub fn take_lost(&self) -> HashMap<String, Lost> {
        std::mem::take(&mut *self.lost.lock().unwrap_or_else(|e| e.into_inner()))
    }

    /// The recorder took `event` off the queue (its place in the client-caused share is free).
    pub fn taken(&self, event: &TapEvent) {
        if !event.is_client_caused() {
            return;
        }
        let mut share = self.share.lock().unwrap_or_else(|e| e.into_inner());
        share.queued = share.queued.saturating_sub(1);
        let id = event.session_id();
        if let Some(n) = share.by_session.get_mut(id) {
            *n -= 1;
            if *n == 0 {
                share.by_session.remove(id);
            }
        }
    }

    /// Takes a place for a client-caused event of `session_id`; `false` when the share (overall or
    /// the session's) is full.
    fn reserve(&self, session_id: &str) -> bool {
        let mut share = self.share.lock().unwrap_or_else(|e| e.into_inner());
        let mine = share.by_session.get(session_id).copied().unwrap_or(0);
        if share.queued >= share.limit || mine >= share.per_session {
            return false;
        }
        share.queued += 1;
        *share.by_session.entry(session_id.to_owned()).or_default() += 1;
        true
    }

    /// Counts a dropped event and says so in the log (at most every [`DROP_WARN_EVERY`]).
    fn note_drop(&self, frame: bool) {
        let counter = if frame { &self.dropped_frames } else { &self.dropped_events };
        counter.fetch_add(1, Ordering::Relaxed);
        let mut warned = self.drop_warned.lock().unwrap_or_else(|e| e.into_inner());
        if warned.is_none_or(|t| t.elapsed() >= DROP_WARN_EVERY) {
            *warned = Some(Instant::now());
            tracing::warn!(
                frames = self.dropped_frames.load(Ordering::Relaxed),
                events = self.dropped_events.load(Ordering::Relaxed),
                "recording queue full: frames and events dropped so far (counted per session in the recording)"
            );
        }
    }

    /// Counts a loss the recorder itself had (a failed write).
    pub fn add_lost(&self, session_id: &str, lost: Lost) {
        let mut map = self.lost.lock().unwrap_or_else(|e| e.into_inner());
        let entry = map.entry(session_id.to_owned()).or_default();
        entry.frames += lost.frames;
        entry.events += lost.events;
    }

    /// `None` while the recording is healthy (or there is no recorder), else why not.
    pub fn degraded(&self) -> Option<String> {
        self.health.get().and_then(|h| h.degraded.lock().unwrap_or_else(|e| e.into_inner()).clone())
    }

    /// The recorder's Prometheus metrics (nothing without a recorder).
    pub fn render_metrics(&self, out: &mut String) {
        let Some(h) = self.health.get() else {
            return;
        };
        let healthy = u64::from(self.degraded().is_none());
        for (name, help, kind, value) in [
            ("touchwalker_recorder_healthy", "1 while recording works, 0 after a failed write.", "gauge", healthy),
            (
                "touchwalker_recorder_frames_written_total",
                "Frames written to the recording.",
                "counter",
                h.frames_written.load(Ordering::Relaxed),
            ),
            (
                "touchwalker_recorder_frames_lost_total",
                "Frames that did not reach the recording (queue full or write failed).",
                "counter",
                h.frames_lost.load(Ordering::Relaxed),
            ),
            (
                "touchwalker_recorder_write_errors_total",
                "Failed recording writes (disk full, read-only file, lost database).",
                "counter",
                h.write_errors.load(Ordering::Relaxed),
            ),
            (
                "touchwalker_recorder_frames_duplicate_total",
                "Frames skipped because their (session, tick) was already recorded.",
                "counter",
                h.frames_duplicate.load(Ordering::Relaxed),
            ),
            (
                "touchwalker_recorder_batches_total",
                "Transactions committed to the recording.",
                "counter",
                h.batches.load(Ordering::Relaxed),
            ),
        ] {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {value}");
        }
    }
}

/// The sending end the stepper and sessions hold.
#[derive(Clone)]
pub struct Tap {
    sender: SyncSender<TapEvent>,
    shared: Arc<TapShared>,
}

impl Tap {
    /// A tap and its receiving end with room for `capacity` events.
    pub fn channel(capacity: usize) -> (Self, Receiver<TapEvent>) {
        let (sender, receiver) = sync_channel(capacity);
        let limit = (capacity / 4).max(1);
        let share = EventShare { limit, per_session: (limit / SESSION_EVENT_SHARE).max(1), ..EventShare::default() };
        let shared = TapShared { share: Mutex::new(share), ..TapShared::default() };
        (Self { sender, shared: Arc::new(shared) }, receiver)
    }

    /// What both ends share.
    pub fn shared(&self) -> Arc<TapShared> {
        Arc::clone(&self.shared)
    }

    /// Tells the recorder what the motion source is (once; later calls are ignored).
    pub(crate) fn set_source(&self, info: &SourceInfo) {
        let _ = self.shared.source.set(info.clone());
    }

    /// Offers an event without waiting; counts it as dropped (overall and for its session) when
    /// the queue is full. A gone receiver is not an error (the recorder may have stopped).
    pub(crate) fn offer(&self, mut event: TapEvent, metrics: &Arc<Metrics>) {
        if let (TapEvent::Frame { lsl_time_s, .. }, Some(clock)) = (&mut event, self.shared.clock.get()) {
            *lsl_time_s = Some(clock.now_s());
        }
        let observer = self.shared.observer.get();
        if let Some(observer) = observer {
            observer.observe(&event);
        }
        let client_caused = event.is_client_caused();
        let refused = if client_caused && !self.shared.reserve(event.session_id()) {
            Some(event)
        } else {
            match self.sender.try_send(event) {
                Ok(()) => None,
                Err(TrySendError::Disconnected(event)) => {
                    if client_caused {
                        self.shared.taken(&event);
                    }
                    None
                }
                Err(TrySendError::Full(event)) => {
                    if client_caused {
                        self.shared.taken(&event);
                    }
                    Some(event)
                }
            }
        };
        if let Some(event) = refused {
            metrics.tap_dropped.fetch_add(1, Ordering::Relaxed);
            let frame = matches!(event, TapEvent::Frame { .. });
            self.shared.note_drop(frame);
            if let Some(observer) = observer {
                observer.dropped(event.session_id(), frame);
            }
            if let Some(health) = self.shared.health.get()
                && frame
            {
                health.frames_lost.fetch_add(1, Ordering::Relaxed);
            }
            let lost = if frame { Lost { frames: 1, events: 0 } } else { Lost { frames: 0, events: 1 } };
            self.shared.add_lost(event.session_id(), lost);
        }
    }
}

impl super::App {
    /// Offers an event to the recorder, if there is one (never waits).
    pub(crate) fn record(&self, event: TapEvent) {
        if let Some(tap) = &self.tap {
            tap.offer(event, &self.metrics);
        }
    }
}
