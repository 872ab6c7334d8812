//! The stepper: one thread that owns the motion source and every session's motion state, and only
//! schedules. It steps all attached realtime sessions together at the source's frame rate (one
//! batched call per tick, each with its latest input from its [`SessionLink`]) and answers
//! lockstep steps as they come, each in a batch of its own so that a lockstep session's poses do
//! not depend on what else the server is doing. Conversions to and from the wire are the
//! [`adapter`](super::adapter)'s.
//!
//! Connections talk to it through [`StepperHandle`]: commands on a bounded queue (a sender waits
//! for a free slot, inside its own `select!`), replies on oneshot channels.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, sync_channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::{OwnedSemaphorePermit, Semaphore, oneshot};
use touchwalker_motion::AvatarFrame;
use touchwalker_proto::{Condition, EventCode, Input, Mode, Pose};

use super::adapter::{step_error_event, wire_pose};
use super::awake::KeepAwake;
use super::handoff::{SaveRow, SavedSession, SessionStore, monotonic_ms};
use super::link::{SessionLink, lock};
use super::metrics::Metrics;
use super::source::{MotionSource, SourceInfo};
use super::tap::{Tap, TapEvent};
use crate::runtime::{Relocation, StepError, StepInput};

/// Commands queued for the stepper at most; a further sender waits for a slot.
pub(crate) const COMMAND_QUEUE: usize = 256;

/// Labels a new session carries into the tap.
#[derive(Clone, Debug)]
pub(crate) struct SessionLabels {
    pub client: String,
    pub participant: Option<String>,
    pub session_label: Option<String>,
    /// The participant whose token opened it (kept with its saved state).
    pub owner: Option<String>,
}

/// Where the stepper saves every session's motion state, and how often.
pub(crate) struct Saving {
    pub store: Arc<dyn SessionStore>,
    /// Each session is saved once in this many ticks; a tick saves the sessions of one group.
    pub every_ticks: u64,
    /// How long each save lets this server go on stepping the session ([`super::handoff::Lease`]).
    pub lease_ms: u64,
}

/// A session saved elsewhere, to continue here.
pub(crate) struct Restoring {
    pub session: SavedSession,
    pub state: Vec<u8>,
    /// The step count it continues from.
    pub steps: u64,
    /// What the recording notes about where it came from.
    pub detail: String,
}

/// A request to the stepper thread.
pub(crate) enum Command {
    /// Create a session of a condition standing at the origin; replies with its first pose.
    Open {
        id: String,
        mode: Mode,
        condition: Condition,
        labels: SessionLabels,
        link: Arc<SessionLink>,
        reply: oneshot::Sender<Pose>,
    },
    /// Continue a session another server saved; replies with its pose, or why it cannot.
    Restore { restoring: Box<Restoring>, link: Arc<SessionLink>, reply: oneshot::Sender<Result<Pose, String>> },
    /// Let a session go to another server: forget it here without ending it, replying with its
    /// last state to save (`None` if it is gone).
    Release { id: String, reason: String, reply: oneshot::Sender<Option<SaveRow>> },
    /// The pose a session shows now (`None` if it is gone).
    Current { id: String, reply: oneshot::Sender<Option<Pose>> },
    /// Step a lockstep session once.
    Lockstep { id: String, step: StepInput, wire: Input, reply: oneshot::Sender<Result<Pose, StepError>> },
    /// Move a session's avatar where a scene asks (recorded as a `moved` notice).
    Move { id: String, relocation: Relocation, wire: touchwalker_proto::Move },
    /// Forget a session.
    Close { id: String, reason: String, ended_ms: Option<u64> },
    /// End the thread (every session ends with reason `shutdown`).
    Stop,
}

/// A command with the queue slot it holds until the stepper takes it.
struct Queued {
    command: Command,
    _slot: Option<OwnedSemaphorePermit>,
}

/// The async side's handle on the stepper thread.
pub(crate) struct StepperHandle {
    commands: SyncSender<Queued>,
    slots: Arc<Semaphore>,
    thread: Mutex<Option<JoinHandle<()>>>,
    /// What the source says about itself.
    pub info: SourceInfo,
    /// The conditions the source steps and what the hello says about each.
    pub offers: Vec<(Condition, SourceInfo)>,
}

/// The stepper thread has stopped (shutdown, or it panicked).
#[derive(Debug, thiserror::Error)]
#[error("the stepper has stopped")]
pub(crate) struct StepperGone;

impl StepperHandle {
    /// Starts the stepper thread with `source`.
    pub fn spawn<S: MotionSource>(
        source: S,
        metrics: Arc<Metrics>,
        tap: Option<Tap>,
        saving: Option<Saving>,
        awake: KeepAwake,
    ) -> std::io::Result<Self> {
        let info = source.info();
        let offers = source.offers();
        // One slot beyond the permits, for `Stop`.
        let (commands, receiver) = sync_channel(COMMAND_QUEUE + 1);
        let period = Duration::from_secs_f64(1.0 / f64::from(info.fps.max(1.0)));
        // What the tap records as each condition's motion source.
        let models = offers.iter().map(|(c, i)| (*c, format!("{} {}", i.model.name, i.model.hash))).collect();
        let thread = std::thread::Builder::new().name("touchwalker-stepper".into()).spawn(move || {
            let stepper = Stepper { source, sessions: HashMap::new(), metrics, tap, models, saving, awake, ticks: 0 };
            stepper.run(&receiver, period);
        })?;
        let slots = Arc::new(Semaphore::new(COMMAND_QUEUE));
        Ok(Self { commands, slots, thread: Mutex::new(Some(thread)), info, offers })
    }

    /// Queues a command that needs no answer, waiting for a free slot.
    pub async fn send(&self, command: Command) -> Result<(), StepperGone> {
        let slot = Arc::clone(&self.slots).acquire_owned().await.map_err(|_| StepperGone)?;
        // Never full: every queued command but `Stop` holds one of the permits.
        self.commands.try_send(Queued { command, _slot: Some(slot) }).map_err(|_| StepperGone)
    }

    /// Sends a command and waits for its reply.
    pub async fn request<T>(&self, make: impl FnOnce(oneshot::Sender<T>) -> Command) -> Result<T, StepperGone> {
        let (reply, answer) = oneshot::channel();
        self.send(make(reply)).await?;
        answer.await.map_err(|_| StepperGone)
    }

    /// What the hello says about `condition`, if the source offers it.
    pub fn offer(&self, condition: Condition) -> Option<&SourceInfo> {
        self.offers.iter().find(|(c, _)| *c == condition).map(|(_, info)| info)
    }

    /// Whether the thread is still running.
    pub fn is_running(&self) -> bool {
        lock(&self.thread).as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Stops the thread and waits for it (blocking; call from a blocking context).
    pub fn stop(&self) {
        self.slots.close();
        let _ = self.commands.send(Queued { command: Command::Stop, _slot: None });
        if let Some(thread) = lock(&self.thread).take() {
            let _ = thread.join();
        }
    }
}

struct Entry<St> {
    state: St,
    mode: Mode,
    condition: Condition,
    labels: SessionLabels,
    link: Arc<SessionLink>,
    /// Sequence number and client time of the last applied input.
    last_applied: Option<(u64, f64)>,
    /// The step at which the latest realtime input was first applied: a tick reusing it gives
    /// its feet in that step's frame, so planted feet stay on the ground.
    latest_applied_at: Option<u64>,
}

struct Stepper<S: MotionSource> {
    source: S,
    sessions: HashMap<String, Entry<S::State>>,
    metrics: Arc<Metrics>,
    tap: Option<Tap>,
    models: Vec<(Condition, String)>,
    saving: Option<Saving>,
    awake: KeepAwake,
    /// Realtime ticks so far (which save group is due).
    ticks: u64,
}

/// Which of `every` save groups a session is in (FNV-1a of its id).
fn save_group(id: &str, every: u64) -> u64 {
    let hash = id.bytes().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3));
    hash % every.max(1)
}

/// A realtime session due in this tick (its state and input go into the batch beside it).
struct Due<'a> {
    id: &'a str,
    link: &'a SessionLink,
    last_applied: &'a mut Option<(u64, f64)>,
    /// The input's wire form and arrival, on its first application.
    fresh: Option<(Input, Instant)>,
    /// The pose's `next_input_by_ms`.
    next_input_by_ms: Option<f64>,
}

/// Microseconds since `then`.
fn micros_since(then: Instant) -> u64 {
    u64::try_from(then.elapsed().as_micros()).unwrap_or(u64::MAX)
}

impl<S: MotionSource> Stepper<S> {
    fn run(mut self, commands: &Receiver<Queued>, period: Duration) {
        let mut next_tick = Instant::now() + period;
        loop {
            let now = Instant::now();
            if now >= next_tick {
                self.tick(next_tick + period);
                self.save_due();
                next_tick += period;
                let after = Instant::now();
                if next_tick <= after {
                    // A whole period late: skip the missed ticks rather than bunch them up.
                    let behind = after.duration_since(next_tick).as_secs_f64() / period.as_secs_f64();
                    self.metrics.ticks_skipped.fetch_add(behind as u64 + 1, Ordering::Relaxed);
                    next_tick = after + period;
                }
                continue;
            }
            match commands.recv_timeout(next_tick - now) {
                Ok(Queued { command: Command::Stop, .. }) | Err(RecvTimeoutError::Disconnected) => break,
                Ok(queued) => self.handle(queued.command),
                Err(RecvTimeoutError::Timeout) => {}
            }
        }
        for id in self.sessions.keys() {
            self.offer(TapEvent::SessionEnded { session_id: id.clone(), reason: "shutdown".into(), ended_ms: None });
            if let Some(saving) = &self.saving {
                saving.store.forget(id);
            }
        }
    }

    /// What a session's save holds now, asking for a lease of `lease_ms` (0: let go); `None`
    /// for a source whose states cannot move.
    fn save_row(&self, id: &str, entry: &Entry<S::State>, lease_ms: u64) -> Option<SaveRow> {
        let state = self.source.snapshot(&entry.state)?;
        let (model_name, model_hash) = self
            .models
            .iter()
            .find(|(c, _)| *c == entry.condition)
            .and_then(|(_, m)| m.split_once(' '))
            .map(|(n, h)| (n.to_owned(), h.to_owned()))
            .unwrap_or_default();
        let session = SavedSession {
            session_id: id.to_owned(),
            token_sha256: entry.link.resume_sha256(),
            mode: entry.mode,
            condition: entry.condition,
            model_name,
            model_hash,
            owner: entry.labels.owner.clone(),
            client: entry.labels.client.clone(),
            participant: entry.labels.participant.clone(),
            session_label: entry.labels.session_label.clone(),
            last_seq: entry.link.last_seq(),
            steps: self.source.steps(&entry.state),
        };
        Some(SaveRow { session, state, lease: Arc::clone(&entry.link.lease), made_ms: monotonic_ms(), lease_ms })
    }

    /// Saves the sessions whose group is due this tick (each once per `every_ticks`), queued
    /// for the store's own thread: the tick pays only for the copies.
    fn save_due(&mut self) {
        self.ticks += 1;
        let Some(saving) = &self.saving else { return };
        let group = self.ticks % saving.every_ticks.max(1);
        let rows: Vec<SaveRow> = self
            .sessions
            .iter()
            .filter(|(id, _)| save_group(id, saving.every_ticks) == group)
            .filter_map(|(id, entry)| self.save_row(id, entry, saving.lease_ms))
            .collect();
        if !rows.is_empty() {
            saving.store.save(rows);
        }
    }

    fn offer(&self, event: TapEvent) {
        if let Some(tap) = &self.tap {
            tap.offer(event, &self.metrics);
        }
    }

    fn handle(&mut self, command: Command) {
        match command {
            Command::Open { id, mode, condition, labels, link, reply } => {
                let state = self.source.new_state(AvatarFrame::IDENTITY, condition);
                let pose = wire_pose(&self.source.pose(&state), None, 0);
                self.offer(TapEvent::SessionStarted {
                    session_id: id.clone(),
                    mode,
                    condition,
                    client: labels.client.clone(),
                    participant: labels.participant.clone(),
                    session_label: labels.session_label.clone(),
                    model: self
                        .models
                        .iter()
                        .find(|(c, _)| *c == condition)
                        .map(|(_, m)| m.clone())
                        .unwrap_or_default(),
                });
                let entry = Entry { state, mode, condition, labels, link, last_applied: None, latest_applied_at: None };
                self.sessions.insert(id, entry);
                let _ = reply.send(pose);
            }
            Command::Restore { restoring, link, reply } => {
                let _ = reply.send(self.restore(*restoring, link));
            }
            Command::Release { id, reason, reply } => {
                let row = self.sessions.remove(&id).map(|entry| {
                    let row = self.save_row(&id, &entry, 0);
                    self.offer(TapEvent::SessionMoved { session_id: id.clone(), reason });
                    row
                });
                let _ = reply.send(row.flatten());
            }
            Command::Current { id, reply } => {
                let pose = self.sessions.get(&id).map(|e| {
                    wire_pose(&self.source.pose(&e.state), e.last_applied, e.link.dropped_poses.load(Ordering::Relaxed))
                });
                let _ = reply.send(pose);
            }
            Command::Lockstep { id, step, wire, reply } => {
                let received = Instant::now();
                let _ = reply.send(self.lockstep(&id, step, wire, received));
            }
            Command::Move { id, relocation, wire } => {
                if let Some(entry) = self.sessions.get_mut(&id) {
                    // Shifts add up: where they lead is held to the limit `to` has.
                    let target = relocation.target(self.source.pose(&entry.state).avatar).origin_m;
                    if target.length() > touchwalker_proto::MOVE_TO_MAX_M {
                        let message = format!(
                            "move by_m would put the avatar {:.0} m from the origin, the limit is {} m; the avatar was not moved",
                            target.length(),
                            touchwalker_proto::MOVE_TO_MAX_M
                        );
                        self.metrics.count_event(EventCode::BadMessage);
                        let event = super::adapter::event(EventCode::BadMessage, message, None);
                        if let Some(tap) = &self.tap {
                            tap.offer(TapEvent::notice(&id, &event), &self.metrics);
                        }
                        entry.link.put_event(event);
                        return;
                    }
                    self.source.relocate(&mut entry.state, relocation);
                    let detail = serde_json::to_string(&wire).unwrap_or_default();
                    self.offer(TapEvent::happened(&id, "moved", detail));
                }
            }
            Command::Close { id, reason, ended_ms } => {
                if self.sessions.remove(&id).is_some() {
                    if let Some(saving) = &self.saving {
                        saving.store.forget(&id);
                    }
                    self.offer(TapEvent::SessionEnded { session_id: id, reason, ended_ms });
                }
            }
            Command::Stop => {}
        }
    }

    /// A saved session made live here (its recording goes on under the same id).
    fn restore(&mut self, restoring: Restoring, link: Arc<SessionLink>) -> Result<Pose, String> {
        let Restoring { session, state, steps, detail } = restoring;
        if self.sessions.contains_key(&session.session_id) {
            return Err(format!("session {} is already live on this server", session.session_id));
        }
        let state = self.source.restore(session.condition, &state, steps)?;
        let id = session.session_id.clone();
        self.offer(TapEvent::SessionStarted {
            session_id: id.clone(),
            mode: session.mode,
            condition: session.condition,
            client: session.client.clone(),
            participant: session.participant.clone(),
            session_label: session.session_label.clone(),
            model: format!("{} {}", session.model_name, session.model_hash),
        });
        self.offer(TapEvent::happened(&id, "restored", detail));
        if let Some(seq) = session.last_seq {
            link.set_last_seq(seq);
        }
        let pose = wire_pose(&self.source.pose(&state), None, 0);
        link.set_latest_tick(pose.tick);
        link.lease.stepped(pose.tick);
        let labels = SessionLabels {
            client: session.client,
            participant: session.participant,
            session_label: session.session_label,
            owner: session.owner,
        };
        let entry = Entry {
            state,
            mode: session.mode,
            condition: session.condition,
            labels,
            link,
            last_applied: None,
            latest_applied_at: None,
        };
        self.sessions.insert(id, entry);
        Ok(pose)
    }

    /// One lockstep step, in a batch of its own.
    fn lockstep(&mut self, id: &str, step: StepInput, wire: Input, received: Instant) -> Result<Pose, StepError> {
        let Some(entry) = self.sessions.get_mut(id) else {
            return Err(StepError::Inference(format!("session {id} is gone")));
        };
        if !entry.link.lease.allows(monotonic_ms()) {
            return Err(StepError::Inference(format!("session {id} is held by another server now")));
        }
        let (mut results, timings) = self.source.step(&mut [&mut entry.state], &[step]);
        self.metrics.observe_batch(1, timings.inference);
        let frame = results.pop().unwrap_or_else(|| Err(StepError::Inference("no result".into())))?;
        self.metrics.lockstep_steps.fetch_add(1, Ordering::Relaxed);
        entry.last_applied = Some((wire.seq, wire.client_time_ms));
        let pose = wire_pose(&frame, entry.last_applied, 0);
        entry.link.set_latest_tick(pose.tick);
        entry.link.lease.stepped(pose.tick);
        if let Some(tap) = &self.tap {
            let event = TapEvent::Frame {
                session_id: id.to_owned(),
                input: Some(wire),
                step,
                latency_us: Some(micros_since(received)),
                pose: pose.clone(),
                lsl_time_s: None,
            };
            tap.offer(event, &self.metrics);
        }
        Ok(pose)
    }

    /// One realtime tick: every attached realtime session with an input, in one batch; the next
    /// is due at `next_tick`.
    fn tick(&mut self, next_tick: Instant) {
        let started = Instant::now();
        let now_ms = monotonic_ms();
        // The next tick on the playout's clock, which each session's deadline is worked out on.
        let next_tick_ms =
            super::playout::monotonic_ms() + next_tick.saturating_duration_since(started).as_secs_f64() * 1e3;
        let mut due = Vec::new();
        let mut states = Vec::new();
        let mut inputs = Vec::new();
        for (id, entry) in &mut self.sessions {
            let Entry { state, mode, link, last_applied, latest_applied_at, .. } = entry;
            // A session another server claimed (or whose lease ran out) is not stepped here.
            if *mode != Mode::Realtime || !link.attached.load(Ordering::Relaxed) || !link.lease.allows(now_ms) {
                continue;
            }
            let Some(taken) = link.take_latest(next_tick_ms) else {
                continue;
            };
            let mut step = taken.step;
            if taken.fresh.is_some() {
                *latest_applied_at = Some(self.source.steps(state));
            }
            // A fresh input without a frame is in the current one; a reused one names the frame
            // it was first applied in, so its feet stay where they were put.
            if taken.fresh.is_none() && step.frame_tick.is_none() {
                step.frame_tick = *latest_applied_at;
            }
            step.reused = taken.fresh.is_none();
            due.push(Due { id, link, last_applied, fresh: taken.fresh, next_input_by_ms: taken.next_input_by_ms });
            inputs.push(step);
            states.push(state);
        }
        self.awake.observe(states.len(), started);
        self.metrics.kept_awake.store(u64::from(self.awake.is_held()), Ordering::Relaxed);
        if states.is_empty() {
            return;
        }
        let (results, timings) = self.source.step(&mut states, &inputs);
        self.metrics.observe_batch(states.len(), timings.inference);
        for ((session, result), step) in due.into_iter().zip(results).zip(&inputs) {
            let link = session.link;
            match result {
                Ok(frame) => {
                    self.metrics.realtime_steps.fetch_add(1, Ordering::Relaxed);
                    if let Some((wire, _)) = &session.fresh {
                        *session.last_applied = Some((wire.seq, wire.client_time_ms));
                    }
                    let mut pose = wire_pose(&frame, *session.last_applied, link.dropped_poses.load(Ordering::Relaxed));
                    link.lease.stepped(pose.tick);
                    if let Some(tap) = &self.tap {
                        let (input, received) = session.fresh.unzip();
                        let event = TapEvent::Frame {
                            session_id: session.id.to_owned(),
                            input,
                            step: *step,
                            latency_us: received.map(micros_since),
                            pose: pose.clone(),
                            lsl_time_s: None,
                        };
                        tap.offer(event, &self.metrics);
                    }
                    // The schedule is the connection's, not the motion's: not recorded.
                    pose.next_input_by_ms = session.next_input_by_ms;
                    if link.put_pose(pose) {
                        link.dropped_poses.fetch_add(1, Ordering::Relaxed);
                        self.metrics.dropped_poses.fetch_add(1, Ordering::Relaxed);
                    }
                }
                Err(error) => {
                    // Stop reusing an input the source refused; the next input restarts stepping.
                    link.clear_latest();
                    let seq = session.fresh.as_ref().map(|(w, _)| w.seq);
                    self.metrics.count_event(EventCode::StepFailed);
                    let event = step_error_event(&error, seq);
                    if let Some(tap) = &self.tap {
                        tap.offer(TapEvent::notice(session.id, &event), &self.metrics);
                    }
                    link.put_event(event);
                }
            }
        }
        self.metrics.tick_seconds.observe_duration(started.elapsed());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serve::scripted::ScriptedSource;

    fn input(seq: u64, left: [f32; 2]) -> Input {
        Input {
            seq,
            client_time_ms: seq as f64,
            left: Some(left),
            right: None,
            turn_rad: None,
            frame_tick: None,
            stick: None,
        }
    }

    fn runtime() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
    }

    /// A stepper over the scripted source, with no tap, saving or latency request.
    fn scripted_stepper() -> StepperHandle {
        StepperHandle::spawn(ScriptedSource::default(), Arc::new(Metrics::default()), None, None, KeepAwake::new(0))
            .unwrap()
    }

    #[test]
    fn lockstep_steps_answer_in_order_and_realtime_sessions_tick_with_their_latest_input() {
        let stepper = scripted_stepper();
        runtime().block_on(async {
            let labels = SessionLabels { client: "test".into(), participant: None, session_label: None, owner: None };
            let lockstep = Arc::new(SessionLink::new());
            let (id, link) = ("a".to_string(), Arc::clone(&lockstep));
            let first = stepper
                .request(|reply| Command::Open {
                    id,
                    mode: Mode::Lockstep,
                    condition: Condition::Touchwalker,
                    labels: labels.clone(),
                    link,
                    reply,
                })
                .await
                .unwrap();
            assert_eq!(first.tick, 0);
            for seq in 1..=3 {
                let wire = input(seq, [0.1, 0.3 - 0.02 * seq as f32]);
                let step = StepInput {
                    feet: [Some(glam::Vec2::new(wire.left.unwrap()[0], wire.left.unwrap()[1])), None],
                    ..StepInput::default()
                };
                let id = "a".to_string();
                let pose = stepper.request(|reply| Command::Lockstep { id, step, wire, reply }).await.unwrap().unwrap();
                assert_eq!((pose.tick, pose.input_seq), (seq, Some(seq)));
            }
            let realtime = Arc::new(SessionLink::new());
            realtime.attached.store(true, Ordering::Relaxed);
            let (id, link) = ("b".to_string(), Arc::clone(&realtime));
            stepper
                .request(|reply| Command::Open {
                    id,
                    mode: Mode::Realtime,
                    condition: Condition::Touchwalker,
                    labels,
                    link,
                    reply,
                })
                .await
                .unwrap();
            realtime.set_latest(StepInput::default(), input(9, [0.0, 0.0]));
            tokio::time::timeout(Duration::from_secs(2), realtime.ready.notified()).await.unwrap();
            let pose = realtime.take_outbox().pose.unwrap();
            assert_eq!(pose.input_seq, Some(9), "the tick applied the latest input");
            let id = "b".to_string();
            let current = stepper.request(|reply| Command::Current { id, reply }).await.unwrap().unwrap();
            assert!(current.tick >= pose.tick, "a reused input keeps the session ticking");
        });
        stepper.stop();
        assert!(!stepper.is_running());
    }

    #[test]
    fn commands_after_stop_report_the_stepper_gone() {
        let stepper = scripted_stepper();
        stepper.stop();
        let answer = runtime().block_on(stepper.request(|reply| Command::Current { id: "x".into(), reply }));
        assert!(answer.is_err());
    }
}
