//! The stepper: one thread that owns the motion source and every session's motion state. It
//! steps all attached realtime sessions together at the source's frame rate (one batched
//! inference call per tick, each with its latest input) and answers lockstep steps as they come,
//! each in a batch of its own so that a lockstep session's poses do not depend on what else the
//! server is doing.
//!
//! Connections talk to it through [`StepperHandle`] (commands in, oneshot replies out) and, for
//! realtime sessions, through their [`SessionLink`]: the connection writes the latest input
//! there, the stepper writes the latest pose and any step errors into its outbox. The command
//! channel needs no bound of its own: a connection has at most one request in flight (it awaits
//! the reply), and connections are capped.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tokio::sync::{Notify, oneshot};
use touchwalker_motion::AvatarFrame;
use touchwalker_proto::{AvatarInfo, Event, EventCode, Input, Mode, Pose};

use super::metrics::Metrics;
use super::source::{MotionSource, SourceInfo};
use super::tap::{Tap, TapEvent};
use crate::runtime::{PoseFrame, StepError, StepInput};

/// Step errors a realtime session's outbox keeps before dropping the oldest.
const OUTBOX_EVENTS: usize = 16;

/// Locks a mutex, taking the data even if a holder panicked (the data stays consistent: every
/// critical section here is a plain assignment).
pub(crate) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The latest realtime input of a session.
#[derive(Debug, Default)]
struct LatestInput {
    /// The input to apply at the next tick (kept and reused until a newer one arrives).
    input: Option<(StepInput, Input)>,
    /// Whether it has not been applied yet.
    fresh: bool,
    /// When it arrived (for the recorded input-to-pose latency).
    received: Option<Instant>,
}

/// What the stepper has for a realtime session's connection: the newest pose (a slow reader
/// only ever gets the newest; replaced ones are counted) and step errors.
#[derive(Debug, Default)]
pub(crate) struct Outbox {
    /// The newest unsent pose.
    pub pose: Option<Pose>,
    /// Unsent step-error events.
    pub events: VecDeque<Event>,
}

/// What a session's connection and the stepper share. It outlives connections: a resumed
/// session's new connection picks up the same link.
#[derive(Debug, Default)]
pub(crate) struct SessionLink {
    latest: Mutex<LatestInput>,
    outbox: Mutex<Outbox>,
    /// Signalled whenever the outbox gains something.
    pub ready: Notify,
    /// Whether a connection is attached (realtime sessions are stepped only then).
    pub attached: AtomicBool,
    /// Poses replaced before they were sent.
    pub dropped_poses: AtomicU64,
    /// The last accepted input sequence number (`u64::MAX` for none).
    last_seq: AtomicU64,
}

impl SessionLink {
    pub fn new() -> Self {
        Self { last_seq: AtomicU64::new(u64::MAX), ..Self::default() }
    }

    /// Sets the input the next realtime tick applies.
    pub fn set_latest(&self, step: StepInput, wire: Input) {
        *lock(&self.latest) = LatestInput { input: Some((step, wire)), fresh: true, received: Some(Instant::now()) };
    }

    /// Forgets the pending input (on disconnect: a resumed avatar waits for new input).
    pub fn clear_latest(&self) {
        *lock(&self.latest) = LatestInput::default();
    }

    /// Takes what is waiting to be sent.
    pub fn take_outbox(&self) -> Outbox {
        std::mem::take(&mut *lock(&self.outbox))
    }

    /// The last accepted input sequence number.
    pub fn last_seq(&self) -> Option<u64> {
        let v = self.last_seq.load(Ordering::Relaxed);
        (v != u64::MAX).then_some(v)
    }

    /// Records an accepted input sequence number.
    pub fn set_last_seq(&self, seq: u64) {
        self.last_seq.store(seq, Ordering::Relaxed);
    }

    fn put_pose(&self, pose: Pose) -> bool {
        let replaced = lock(&self.outbox).pose.replace(pose).is_some();
        self.ready.notify_one();
        replaced
    }

    fn put_event(&self, event: Event) {
        let mut outbox = lock(&self.outbox);
        if outbox.events.len() >= OUTBOX_EVENTS {
            outbox.events.pop_front();
        }
        outbox.events.push_back(event);
        drop(outbox);
        self.ready.notify_one();
    }
}

/// Labels a new session carries into the tap.
#[derive(Clone, Debug)]
pub(crate) struct SessionLabels {
    pub client: String,
    pub participant: Option<String>,
    pub session_label: Option<String>,
}

/// A request to the stepper thread.
pub(crate) enum Command {
    /// Create a session standing at the origin; replies with its first pose.
    Open { id: String, mode: Mode, labels: SessionLabels, link: Arc<SessionLink>, reply: oneshot::Sender<Pose> },
    /// The pose a session shows now (`None` if it is gone).
    Current { id: String, reply: oneshot::Sender<Option<Pose>> },
    /// Step a lockstep session once.
    Lockstep { id: String, step: StepInput, wire: Input, reply: oneshot::Sender<Result<Pose, StepError>> },
    /// Forget a session.
    Close { id: String, reason: String },
    /// End the thread (every session ends with reason `shutdown`).
    Stop,
}

/// The async side's handle on the stepper thread.
pub(crate) struct StepperHandle {
    commands: Sender<Command>,
    thread: Mutex<Option<JoinHandle<()>>>,
    /// What the source says about itself.
    pub info: SourceInfo,
}

/// The stepper thread has stopped (shutdown, or it panicked).
#[derive(Debug, thiserror::Error)]
#[error("the stepper has stopped")]
pub(crate) struct StepperGone;

impl StepperHandle {
    /// Starts the stepper thread with `source`.
    pub fn spawn<S: MotionSource>(source: S, metrics: Arc<Metrics>, tap: Option<Tap>) -> std::io::Result<Self> {
        let info = source.info();
        let (commands, receiver) = channel();
        let period = Duration::from_secs_f64(1.0 / f64::from(info.fps.max(1.0)));
        let model = format!("{} {}", info.model.name, info.model.hash);
        let thread = std::thread::Builder::new().name("touchwalker-stepper".into()).spawn(move || {
            Stepper { source, sessions: HashMap::new(), metrics, tap, model }.run(&receiver, period);
        })?;
        Ok(Self { commands, thread: Mutex::new(Some(thread)), info })
    }

    /// Sends a command that needs no answer.
    pub fn send(&self, command: Command) -> Result<(), StepperGone> {
        self.commands.send(command).map_err(|_| StepperGone)
    }

    /// Sends a command and waits for its reply.
    pub async fn request<T>(&self, make: impl FnOnce(oneshot::Sender<T>) -> Command) -> Result<T, StepperGone> {
        let (reply, answer) = oneshot::channel();
        self.send(make(reply))?;
        answer.await.map_err(|_| StepperGone)
    }

    /// Whether the thread is still running.
    pub fn is_running(&self) -> bool {
        lock(&self.thread).as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Stops the thread and waits for it (blocking; call from a blocking context).
    pub fn stop(&self) {
        let _ = self.commands.send(Command::Stop);
        if let Some(thread) = lock(&self.thread).take() {
            let _ = thread.join();
        }
    }
}

struct Entry<St> {
    state: St,
    mode: Mode,
    link: Arc<SessionLink>,
    /// Sequence number and client time of the last applied input.
    last_applied: Option<(u64, f64)>,
    /// Steps taken (the pose's `tick`).
    steps: u64,
    /// The step at which the latest realtime input was first applied: a tick reusing it gives
    /// its feet in that step's frame, so planted feet stay on the ground.
    latest_applied_at: Option<u64>,
}

struct Stepper<S: MotionSource> {
    source: S,
    sessions: HashMap<String, Entry<S::State>>,
    metrics: Arc<Metrics>,
    tap: Option<Tap>,
    model: String,
}

fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX)).unwrap_or(0)
}

/// The wire form of a pose.
fn wire_pose(frame: &PoseFrame, last_applied: Option<(u64, f64)>, dropped_poses: u64) -> Pose {
    Pose {
        tick: frame.frame,
        input_seq: last_applied.map(|(seq, _)| seq),
        client_time_ms: last_applied.map(|(_, t)| t),
        server_time_ms: now_ms(),
        root_position_m: frame.root_position_m.to_array(),
        root_rotation: frame.root_rotation.to_array(),
        local_rotations: frame.local_rotations.iter().map(|q| q.to_array()).collect(),
        avatar: AvatarInfo { origin_m: frame.avatar.origin_m.to_array(), heading_rad: frame.avatar.heading_rad },
        contacts: frame.contacts,
        foot_heights_m: frame.foot_heights_m,
        dropped_poses,
    }
}

/// The event a refused step becomes.
pub(crate) fn step_error_event(error: &StepError, seq: Option<u64>) -> Event {
    Event {
        code: EventCode::StepFailed,
        message: format!("the step was not taken (the avatar keeps its last pose): {error}"),
        seq,
    }
}

impl<S: MotionSource> Stepper<S> {
    fn run(mut self, commands: &Receiver<Command>, period: Duration) {
        let mut next_tick = Instant::now() + period;
        loop {
            let now = Instant::now();
            if now >= next_tick {
                self.tick();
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
                Ok(Command::Stop) | Err(RecvTimeoutError::Disconnected) => break,
                Ok(command) => self.handle(command),
                Err(RecvTimeoutError::Timeout) => {}
            }
        }
        for id in self.sessions.keys() {
            self.offer(TapEvent::SessionEnded { session_id: id.clone(), reason: "shutdown".into() });
        }
    }

    fn offer(&self, event: TapEvent) {
        if let Some(tap) = &self.tap {
            tap.offer(event, &self.metrics);
        }
    }

    fn handle(&mut self, command: Command) {
        match command {
            Command::Open { id, mode, labels, link, reply } => {
                let state = self.source.new_state(AvatarFrame::IDENTITY);
                let pose = wire_pose(&self.source.pose(&state), None, 0);
                self.offer(TapEvent::SessionStarted {
                    session_id: id.clone(),
                    mode,
                    client: labels.client,
                    participant: labels.participant,
                    session_label: labels.session_label,
                    model: self.model.clone(),
                });
                self.sessions
                    .insert(id, Entry { state, mode, link, last_applied: None, steps: 0, latest_applied_at: None });
                let _ = reply.send(pose);
            }
            Command::Current { id, reply } => {
                let pose = self.sessions.get(&id).map(|e| {
                    wire_pose(&self.source.pose(&e.state), e.last_applied, e.link.dropped_poses.load(Ordering::Relaxed))
                });
                let _ = reply.send(pose);
            }
            Command::Lockstep { id, step, wire, reply } => {
                let received = Instant::now();
                let Some(entry) = self.sessions.get_mut(&id) else {
                    let _ = reply.send(Err(StepError::Inference(format!("session {id} is gone"))));
                    return;
                };
                let (mut results, timings) = self.source.step(&mut [&mut entry.state], &[step]);
                self.metrics.observe_batch(1, timings.inference);
                let result = results.pop().unwrap_or_else(|| Err(StepError::Inference("no result".into())));
                let answer = result.map(|frame| {
                    entry.steps += 1;
                    self.metrics.lockstep_steps.fetch_add(1, Ordering::Relaxed);
                    entry.last_applied = Some((wire.seq, wire.client_time_ms));
                    let pose = wire_pose(&frame, entry.last_applied, 0);
                    if let Some(tap) = &self.tap {
                        tap.offer(
                            TapEvent::Frame {
                                session_id: id.clone(),
                                input: Some(wire),
                                step,
                                latency_us: Some(received.elapsed().as_micros() as u64),
                                pose: pose.clone(),
                            },
                            &self.metrics,
                        );
                    }
                    pose
                });
                let _ = reply.send(answer);
            }
            Command::Close { id, reason } => {
                if self.sessions.remove(&id).is_some() {
                    self.offer(TapEvent::SessionEnded { session_id: id, reason });
                }
            }
            Command::Stop => {}
        }
    }

    /// One realtime tick: every attached realtime session with an input, in one batch.
    fn tick(&mut self) {
        let started = Instant::now();
        let mut ids = Vec::new();
        let mut states = Vec::new();
        let mut inputs = Vec::new();
        let mut wires = Vec::new();
        let mut links = Vec::new();
        let mut lasts = Vec::new();
        let mut steps = Vec::new();
        let mut received = Vec::new();
        for (id, entry) in &mut self.sessions {
            if entry.mode != Mode::Realtime || !entry.link.attached.load(Ordering::Relaxed) {
                continue;
            }
            let mut latest = lock(&entry.link.latest);
            let Some((mut step, wire)) = latest.input.clone() else {
                continue;
            };
            let fresh = std::mem::replace(&mut latest.fresh, false);
            received.push(latest.received.filter(|_| fresh));
            drop(latest);
            if fresh {
                entry.latest_applied_at = Some(entry.steps);
            } else {
                step.frame_tick = entry.latest_applied_at;
            }
            ids.push(id);
            inputs.push(step);
            wires.push(fresh.then_some(wire));
            links.push(Arc::clone(&entry.link));
            lasts.push(&mut entry.last_applied);
            steps.push(&mut entry.steps);
            states.push(&mut entry.state);
        }
        if states.is_empty() {
            return;
        }
        let (results, timings) = self.source.step(&mut states, &inputs);
        self.metrics.observe_batch(states.len(), timings.inference);
        for (i, result) in results.into_iter().enumerate() {
            let link = &links[i];
            match result {
                Ok(frame) => {
                    *steps[i] += 1;
                    self.metrics.realtime_steps.fetch_add(1, Ordering::Relaxed);
                    if let Some(wire) = &wires[i] {
                        *lasts[i] = Some((wire.seq, wire.client_time_ms));
                    }
                    let dropped = link.dropped_poses.load(Ordering::Relaxed);
                    let pose = wire_pose(&frame, *lasts[i], dropped);
                    if let Some(tap) = &self.tap {
                        tap.offer(
                            TapEvent::Frame {
                                session_id: ids[i].clone(),
                                input: wires[i].clone(),
                                step: inputs[i],
                                latency_us: received[i].map(|r| r.elapsed().as_micros() as u64),
                                pose: pose.clone(),
                            },
                            &self.metrics,
                        );
                    }
                    if link.put_pose(pose) {
                        link.dropped_poses.fetch_add(1, Ordering::Relaxed);
                        self.metrics.dropped_poses.fetch_add(1, Ordering::Relaxed);
                    }
                }
                Err(error) => {
                    // Stop reusing an input the source refused; the next input restarts stepping.
                    link.clear_latest();
                    let seq = wires[i].as_ref().map(|w| w.seq);
                    self.metrics.count_event(EventCode::StepFailed);
                    let event = step_error_event(&error, seq);
                    if let Some(tap) = &self.tap {
                        tap.offer(TapEvent::notice(ids[i], &event), &self.metrics);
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

    fn pose(tick: u64) -> Pose {
        Pose {
            tick,
            input_seq: None,
            client_time_ms: None,
            server_time_ms: 0,
            root_position_m: [0.0; 3],
            root_rotation: [0.0, 0.0, 0.0, 1.0],
            local_rotations: Vec::new(),
            avatar: AvatarInfo { origin_m: [0.0; 2], heading_rad: 0.0 },
            contacts: [false; 2],
            foot_heights_m: [0.0; 2],
            dropped_poses: 0,
        }
    }

    #[test]
    fn a_slow_reader_gets_only_the_newest_pose_and_replacements_are_reported() {
        let link = SessionLink::new();
        assert!(!link.put_pose(pose(1)));
        assert!(link.put_pose(pose(2)), "pose 1 was never sent: replaced");
        for i in 0..20 {
            link.put_event(step_error_event(&StepError::BadOutput("x".into()), Some(i)));
        }
        let outbox = link.take_outbox();
        assert_eq!(outbox.pose.map(|p| p.tick), Some(2));
        assert_eq!(outbox.events.len(), OUTBOX_EVENTS, "events are bounded");
        assert_eq!(outbox.events.back().and_then(|e| e.seq), Some(19), "the newest are kept");
        assert!(!link.put_pose(pose(3)), "after a send nothing is replaced");
    }
}
