//! The recorder: a thread that drains the tap into a [`Store`], one transaction per batch
//! (`record_batch_ms`, 200 ms by default), so a crash loses at most one batch of each session.
//! It never blocks the stepper (the tap drops and counts what its queue cannot hold), and a
//! failed write (full disk, read-only file, lost database) is logged, counted, reported on
//! `/healthz` and `/metrics`, and counted as lost in the sessions' rows once writing works again;
//! sessions keep running throughout.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tracing::{error, info, warn};

use super::rows::{Batch, ClockOffsetRow, EndRow, EventRow, FrameRow, LostRow, ModelRow, RunRow, SessionRow};
use super::store::{Store, StoreError};
use crate::serve::tap::{Lost, RecorderHealth, TapShared};
use crate::serve::{Tap, TapEvent};

/// Frames in one transaction at most (a backlog is written in several).
const MAX_BATCH_FRAMES: usize = 20_000;
/// Losses and skipped duplicates are logged at most this often (each warning carries totals).
pub(crate) const LOSS_WARN_EVERY: Duration = Duration::from_secs(5);
/// How often an idle recorder says its run is alive.
const HEARTBEAT: Duration = Duration::from_secs(1);
/// A run that has not said so for this long is gone (its open sessions were cut); a run of this
/// host whose process is gone is gone at once.
pub const STALE_RUN: Duration = Duration::from_secs(3);

/// What the recorder wrote, when it stops.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RecorderSummary {
    /// Frames written.
    pub frames_written: u64,
    /// Frames lost (queue full or failed writes).
    pub frames_lost: u64,
    /// Failed writes.
    pub write_errors: u64,
    /// Frames skipped because their (session, tick) was already recorded.
    pub frames_duplicate: u64,
}

/// A running recorder.
pub struct Recorder {
    tap: Tap,
    health: Arc<RecorderHealth>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    /// Sessions the start marked interrupted.
    pub interrupted: u64,
}

impl Recorder {
    /// Registers `run` in `store` (marking sessions cut by an earlier crash as interrupted) and
    /// starts the thread; `queue` events fit in the tap.
    pub fn start(mut store: Box<dyn Store>, run: RunRow, batch: Duration, queue: usize) -> Result<Self, StoreError> {
        let stale = super::now_ms() - i64::try_from(STALE_RUN.as_millis()).unwrap_or(i64::MAX);
        let gone: Vec<String> =
            store.open_runs()?.into_iter().filter(|r| r.is_gone(stale, &run.host)).map(|r| r.run_id).collect();
        let interrupted = store.begin_run(&run, &gone)?;
        if interrupted > 0 {
            warn!(sessions = interrupted, "marked sessions cut by an earlier crash as interrupted");
        }
        let (tap, events) = Tap::channel(queue);
        let health = Arc::new(RecorderHealth::default());
        let shared = tap.shared();
        let _ = shared.health.set(Arc::clone(&health));
        let stop = Arc::new(AtomicBool::new(false));
        let writer = Writer {
            store,
            shared,
            health: Arc::clone(&health),
            run_id: run.run_id,
            batch_interval: batch,
            known: HashSet::new(),
            open: HashSet::new(),
            models: HashSet::new(),
            pending_lost: HashMap::new(),
            degraded: false,
            duplicate_warned: None,
        };
        let flag = Arc::clone(&stop);
        let thread = std::thread::Builder::new()
            .name("touchwalker-recorder".into())
            .spawn(move || writer.run(&events, &flag))
            .map_err(|e| StoreError::Backend {
                backend: "recorder",
                message: format!("cannot start its thread: {e}"),
            })?;
        Ok(Self { tap, health, stop, thread: Some(thread), interrupted })
    }

    /// The tap to give the server (`Hooks { tap }`).
    pub fn tap(&self) -> Tap {
        self.tap.clone()
    }

    /// What both ends of the tap share (health, losses).
    pub fn shared(&self) -> Arc<TapShared> {
        self.tap.shared()
    }

    /// Writes everything queued, ends the run and stops the thread (blocking). Call after the
    /// server has stopped, so every frame it made is queued.
    pub fn finish(mut self) -> RecorderSummary {
        self.stop.store(true, Ordering::Release);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
        RecorderSummary {
            frames_written: self.health.frames_written.load(Ordering::Relaxed),
            frames_lost: self.health.frames_lost.load(Ordering::Relaxed),
            write_errors: self.health.write_errors.load(Ordering::Relaxed),
            frames_duplicate: self.health.frames_duplicate.load(Ordering::Relaxed),
        }
    }
}

struct Writer {
    store: Box<dyn Store>,
    shared: Arc<TapShared>,
    health: Arc<RecorderHealth>,
    run_id: String,
    batch_interval: Duration,
    /// Sessions with a row (or one in the pending batch).
    known: HashSet<String>,
    /// Sessions started and not ended.
    open: HashSet<String>,
    /// Models with a row.
    models: HashSet<(String, String)>,
    /// Losses not yet written.
    pending_lost: HashMap<String, Lost>,
    degraded: bool,
    /// When skipped duplicates were last logged.
    duplicate_warned: Option<Instant>,
}

/// `"name hash"` → (name, hash).
fn split_model(model: &str) -> (String, String) {
    match model.rsplit_once(' ') {
        Some((name, hash)) => (name.to_owned(), hash.to_owned()),
        None => (model.to_owned(), String::new()),
    }
}

impl Writer {
    fn run(mut self, events: &Receiver<TapEvent>, stop: &AtomicBool) {
        let mut batch = Batch::default();
        let mut batch_started: Option<Instant> = None;
        let mut last_write = Instant::now();
        loop {
            let now = Instant::now();
            let due = batch_started.map_or(last_write + HEARTBEAT, |t| t + self.batch_interval);
            let disconnected =
                match events.recv_timeout(due.saturating_duration_since(now).max(Duration::from_millis(1))) {
                    Ok(event) => {
                        self.add(event, &mut batch);
                        batch_started.get_or_insert_with(Instant::now);
                        false
                    }
                    Err(RecvTimeoutError::Timeout) => false,
                    Err(RecvTimeoutError::Disconnected) => true,
                };
            let stopping = disconnected || stop.load(Ordering::Acquire);
            if stopping {
                while let Ok(event) = events.try_recv() {
                    self.add(event, &mut batch);
                    if batch.frames.len() >= MAX_BATCH_FRAMES {
                        self.flush(&mut batch);
                    }
                }
                self.end_open_sessions(&mut batch);
                self.flush(&mut batch);
                break;
            }
            let now = Instant::now();
            let batch_due = batch_started.is_some_and(|t| now >= t + self.batch_interval);
            if batch_due || batch.frames.len() >= MAX_BATCH_FRAMES || now >= last_write + HEARTBEAT {
                self.flush(&mut batch);
                batch_started = None;
                last_write = now;
            }
        }
        if let Err(e) = self.store.stop_run(&self.run_id, super::now_ms()) {
            warn!("recording: could not mark the run stopped: {e}");
        }
        info!(
            frames = self.health.frames_written.load(Ordering::Relaxed),
            lost = self.health.frames_lost.load(Ordering::Relaxed),
            "recorder stopped"
        );
    }

    /// A session row for an id the recorder has not seen start (its start was lost).
    fn ensure_session(&mut self, session_id: &str, time_ms: i64, batch: &mut Batch) {
        if self.known.contains(session_id) {
            return;
        }
        let (model_name, model_hash) =
            self.shared.source().map(|s| (s.model.name.clone(), s.model.hash.clone())).unwrap_or_default();
        batch.sessions.push(SessionRow {
            session_id: session_id.to_owned(),
            run_id: self.run_id.clone(),
            participant: None,
            session_label: None,
            client: String::new(),
            model_name,
            model_hash,
            mode: "unknown".into(),
            started_ms: time_ms,
            condition: touchwalker_proto::Condition::Touchwalker.as_str().into(),
        });
        self.known.insert(session_id.to_owned());
        self.open.insert(session_id.to_owned());
    }

    fn ensure_model(&mut self, name: &str, hash: &str, batch: &mut Batch) {
        if self.models.contains(&(name.to_owned(), hash.to_owned())) {
            return;
        }
        let Some(source) = self.shared.source() else {
            return;
        };
        // A joystick session names its clips, not the model; the clips pose the model's skeleton
        // at its rate (checked when the server loads them), so the row describes both.
        batch.models.push(ModelRow {
            name: name.to_owned(),
            hash: hash.to_owned(),
            fps: source.fps,
            max_turn_rad: source.max_turn_rad,
            skeleton_json: serde_json::to_string(&source.skeleton).unwrap_or_default(),
        });
        self.models.insert((name.to_owned(), hash.to_owned()));
    }

    fn add(&mut self, event: TapEvent, batch: &mut Batch) {
        self.shared.taken(&event);
        let now = super::now_ms();
        match event {
            TapEvent::SessionStarted { session_id, mode, condition, client, participant, session_label, model } => {
                let (model_name, model_hash) = split_model(&model);
                self.ensure_model(&model_name, &model_hash, batch);
                if self.known.insert(session_id.clone()) {
                    self.open.insert(session_id.clone());
                    let mode = match mode {
                        touchwalker_proto::Mode::Realtime => "realtime",
                        touchwalker_proto::Mode::Lockstep => "lockstep",
                    };
                    batch.sessions.push(SessionRow {
                        session_id,
                        run_id: self.run_id.clone(),
                        participant,
                        session_label,
                        client,
                        model_name,
                        model_hash,
                        mode: mode.into(),
                        started_ms: now,
                        condition: condition.as_str().into(),
                    });
                }
            }
            TapEvent::Frame { session_id, input, step, latency_us, pose, lsl_time_s } => {
                self.ensure_session(&session_id, i64::try_from(pose.server_time_ms).unwrap_or(now), batch);
                let frame =
                    FrameRow { lsl_time_s, ..FrameRow::new(&session_id, input.as_ref(), &step, latency_us, &pose) };
                batch.frames.push(frame);
            }
            TapEvent::Notice { session_id, time_ms, kind, message, seq } => {
                let time_ms = i64::try_from(time_ms).unwrap_or(now);
                self.ensure_session(&session_id, time_ms, batch);
                batch.events.push(EventRow {
                    session_id,
                    time_ms,
                    kind,
                    message: Some(message),
                    seq: seq.and_then(|s| i64::try_from(s).ok()),
                    label: None,
                    data: None,
                    client_time_ms: None,
                });
            }
            TapEvent::Mark { session_id, time_ms, client_time_ms, label, data } => {
                let time_ms = i64::try_from(time_ms).unwrap_or(now);
                self.ensure_session(&session_id, time_ms, batch);
                batch.events.push(EventRow {
                    session_id,
                    time_ms,
                    kind: "mark".into(),
                    message: None,
                    seq: None,
                    label: Some(label),
                    data,
                    client_time_ms,
                });
            }
            TapEvent::SessionMoved { session_id, reason } => {
                // Another server goes on with it (and ends it): not ended here, not at a stop.
                self.ensure_session(&session_id, now, batch);
                self.open.remove(&session_id);
                batch.events.push(EventRow {
                    session_id,
                    time_ms: now,
                    kind: "moved".into(),
                    message: Some(reason),
                    seq: None,
                    label: None,
                    data: None,
                    client_time_ms: None,
                });
            }
            TapEvent::ClockOffset { session_id, estimate } => {
                self.ensure_session(&session_id, now, batch);
                batch.clocks.push(ClockOffsetRow {
                    session_id,
                    server_time_ms: estimate.server_time_ms,
                    offset_ms: estimate.offset_ms,
                    uncertainty_ms: estimate.uncertainty_ms,
                    probes: i64::from(estimate.probes),
                });
            }
            TapEvent::SessionEnded { session_id, reason, ended_ms } => {
                self.ensure_session(&session_id, now, batch);
                self.open.remove(&session_id);
                let ended_ms = ended_ms.and_then(|t| i64::try_from(t).ok()).map_or(now, |t| t.min(now));
                batch.ended.push(EndRow { session_id, ended_ms, reason });
            }
        }
    }

    /// At a clean stop, sessions whose end never arrived (it was dropped) end here.
    fn end_open_sessions(&mut self, batch: &mut Batch) {
        let now = super::now_ms();
        for session_id in self.open.drain() {
            batch.ended.push(EndRow { session_id, ended_ms: now, reason: "shutdown (end not recorded)".into() });
        }
    }

    fn flush(&mut self, batch: &mut Batch) {
        for (session_id, lost) in self.shared.take_lost() {
            let entry = self.pending_lost.entry(session_id).or_default();
            entry.frames += lost.frames;
            entry.events += lost.events;
        }
        // Only losses of sessions that have a row (or get one in this batch) can be written.
        batch.lost = self
            .pending_lost
            .iter()
            .filter(|(id, _)| self.known.contains(*id))
            .map(|(id, l)| LostRow {
                session_id: id.clone(),
                frames: i64::try_from(l.frames).unwrap_or(i64::MAX),
                events: i64::try_from(l.events).unwrap_or(i64::MAX),
            })
            .collect();
        batch.heartbeat = Some((self.run_id.clone(), super::now_ms()));
        match self.store.write(batch) {
            Ok(duplicates) => {
                for l in &batch.lost {
                    self.pending_lost.remove(&l.session_id);
                }
                if duplicates > 0 {
                    self.health.frames_duplicate.fetch_add(duplicates, Ordering::Relaxed);
                    let total = self.health.frames_duplicate.load(Ordering::Relaxed);
                    if self.duplicate_warned.is_none_or(|t| t.elapsed() >= LOSS_WARN_EVERY) {
                        self.duplicate_warned = Some(Instant::now());
                        warn!(
                            skipped = duplicates,
                            total,
                            "recording: frames whose (session, tick) was already recorded were skipped (two servers stepped one session?)"
                        );
                    }
                }
                let written = (batch.frames.len() as u64).saturating_sub(duplicates);
                self.health.frames_written.fetch_add(written, Ordering::Relaxed);
                self.health.batches.fetch_add(1, Ordering::Relaxed);
                // Only a batch that carried frames or events proves the store takes them again
                // (a heartbeat or an ended session fits where a frame no longer does).
                if self.degraded && !(batch.frames.is_empty() && batch.events.is_empty()) {
                    self.degraded = false;
                    *self.health.degraded.lock().unwrap_or_else(|e| e.into_inner()) = None;
                    info!("recording works again");
                }
                *batch = Batch::default();
            }
            Err(e) => {
                self.health.write_errors.fetch_add(1, Ordering::Relaxed);
                self.health.frames_lost.fetch_add(batch.frames.len() as u64, Ordering::Relaxed);
                let message = format!("recording write failed ({} frames lost): {e}", batch.frames.len());
                if !self.degraded {
                    error!("{message}; sessions go on, their losses are counted");
                }
                self.degraded = true;
                *self.health.degraded.lock().unwrap_or_else(|e| e.into_inner()) = Some(message);
                // Frames and events are dropped (and counted per session); session starts, ends
                // and losses are kept for the next try.
                for f in &batch.frames {
                    self.pending_lost.entry(f.session_id.clone()).or_default().frames += 1;
                }
                for e in &batch.events {
                    self.pending_lost.entry(e.session_id.clone()).or_default().events += 1;
                }
                batch.frames.clear();
                batch.events.clear();
                batch.lost.clear();
                // A model row that failed is written again with the next batch (kept in it).
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::rows::FrameRow;
    use super::super::store::{SessionFilter, Target};
    use super::*;
    use crate::runtime::StepInput;
    use crate::serve::metrics::Metrics;
    use touchwalker_proto::{AvatarInfo, Mode, Pose};

    fn pose(tick: u64) -> Pose {
        Pose {
            tick,
            input_seq: None,
            client_time_ms: None,
            server_time_ms: 1_000 + tick,
            root_position_m: [0.0, 0.9, tick as f32],
            root_rotation: [0.0, 0.0, 0.0, 1.0],
            local_rotations: vec![[0.0, 0.0, 0.0, 1.0]; 3],
            avatar: AvatarInfo { origin_m: [0.0, tick as f32], heading_rad: 0.0 },
            contacts: [true, false],
            foot_heights_m: [0.0, 0.1],
            dropped_poses: 0,
            next_input_by_ms: None,
        }
    }

    #[test]
    fn a_recorder_that_falls_behind_counts_every_lost_frame_in_the_session_row() {
        let path = std::env::temp_dir().join(format!("touchwalker-recorder-loss-{}.db", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let target = Target::Sqlite(path);
        let run = super::super::run_row(&crate::serve::Config::default());
        // A queue of 8 and a tight loop: the recorder cannot keep up and the tap drops frames.
        let recorder = Recorder::start(target.open().unwrap(), run, Duration::from_millis(10), 8).unwrap();
        let tap = recorder.tap();
        let metrics = Arc::new(Metrics::default());
        let start = TapEvent::SessionStarted {
            session_id: "s1".into(),
            mode: Mode::Realtime,
            condition: touchwalker_proto::Condition::Touchwalker,
            client: "test".into(),
            participant: None,
            session_label: None,
            model: "m.onnx h".into(),
        };
        tap.offer(start, &metrics);
        let offered = 20_000;
        for tick in 1..=offered {
            let event = TapEvent::Frame {
                session_id: "s1".into(),
                input: None,
                step: StepInput::default(),
                latency_us: None,
                pose: pose(tick),
                lsl_time_s: None,
            };
            tap.offer(event, &metrics);
        }
        std::thread::sleep(Duration::from_millis(100));
        tap.offer(TapEvent::SessionEnded { session_id: "s1".into(), reason: "bye".into(), ended_ms: None }, &metrics);
        let summary = recorder.finish();
        let dropped = metrics.tap_dropped.load(Ordering::Relaxed);
        assert!(dropped > 0, "the queue overflowed");
        let mut store = target.open().unwrap();
        let session = &store.sessions(&SessionFilter::default()).unwrap()[0];
        assert_eq!(session.frames + session.frames_lost, offered as i64, "recorded + lost = offered: {session:?}");
        assert_eq!(session.frames as u64, summary.frames_written);
        let frames = store.frames("s1").unwrap();
        assert_eq!(
            FrameRow::poses(&frames).first().map(|p| p.root_position_m),
            Some([0.0, 0.9, frames[0].tick as f32])
        );
    }

    fn offer_frames(tap: &Tap, metrics: &Arc<Metrics>, id: &str, ticks: std::ops::RangeInclusive<u64>) {
        for tick in ticks {
            let pose = pose(tick);
            let event = TapEvent::Frame {
                session_id: id.into(),
                input: None,
                step: StepInput::default(),
                latency_us: None,
                lsl_time_s: None,
                pose,
            };
            tap.offer(event, metrics);
        }
    }

    #[test]
    fn a_frame_already_recorded_is_skipped_and_counted_and_the_rest_of_its_batch_is_written() {
        let path = std::env::temp_dir().join(format!("touchwalker-recorder-dup-{}.db", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let target = Target::Sqlite(path.clone());
        let metrics = Arc::new(Metrics::default());
        let config = crate::serve::Config::default();
        let first =
            Recorder::start(target.open().unwrap(), super::super::run_row(&config), Duration::from_millis(10), 1024)
                .unwrap();
        offer_frames(&first.tap(), &metrics, "s1", 1..=10);
        assert_eq!(first.finish().frames_duplicate, 0);
        // Another run on the same file writes ticks 5..=15 of s1 (6 of them recorded already) in
        // the same batches as s2's.
        let second =
            Recorder::start(target.open().unwrap(), super::super::run_row(&config), Duration::from_millis(10), 1024)
                .unwrap();
        let tap = second.tap();
        offer_frames(&tap, &metrics, "s2", 1..=10);
        offer_frames(&tap, &metrics, "s1", 5..=15);
        let summary = second.finish();
        assert_eq!((summary.frames_duplicate, summary.frames_written, summary.write_errors), (6, 15, 0), "{summary:?}");
        let mut store = target.open().unwrap();
        assert_eq!(store.frames("s1").unwrap().len(), 15);
        assert_eq!(store.frames("s2").unwrap().len(), 10, "the other session's frames in the same batch are written");
        drop(store);
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn a_session_flooding_notices_loses_its_own_and_never_another_sessions_frames() {
        let (tap, events) = Tap::channel(64);
        let metrics = Arc::new(Metrics::default());
        // The client-caused share is 16 places, one session's 2.
        for i in 0..100 {
            tap.offer(TapEvent::happened("flooder", "bad_message", format!("{i}")), &metrics);
        }
        offer_frames(&tap, &metrics, "canary", 1..=40);
        tap.offer(TapEvent::happened("canary", "bad_input", "one"), &metrics);
        let lost = tap.shared().take_lost();
        assert_eq!(lost.get("flooder").map(|l| (l.frames, l.events)), Some((0, 98)));
        assert!(!lost.contains_key("canary"), "{lost:?}");
        let queued: Vec<TapEvent> = events.try_iter().collect();
        assert_eq!(queued.iter().filter(|e| matches!(e, TapEvent::Frame { .. })).count(), 40);
        // Taking events off the queue frees their places.
        for event in &queued {
            tap.shared().taken(event);
        }
        tap.offer(TapEvent::happened("flooder", "bad_message", "again"), &metrics);
        assert_eq!(events.try_iter().count(), 1);
    }
}
