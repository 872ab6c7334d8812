//! One connection's session after its [`handshake`](super::handshake), in `proto` terms only:
//! inputs validated (by the [`adapter`](super::adapter)) and applied (realtime: the latest goes
//! to the stepper's next tick; lockstep: one step per input), events for anything refused, and
//! the end (client bye, server shutdown with a bye, idle timeout, takeover by a resuming
//! connection, or a drop that leaves the session resumable for the grace period).
//!
//! The connection splits into this receive loop and a send task; whichever ends first ends both.
//! Every await that can wait long (a lockstep reply, a full outgoing queue) sits in a `select!`
//! beside shutdown, the idle timeout and takeover ([`Watch::guard`]).

use std::future::{Future, poll_fn};
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use tokio::sync::{Notify, mpsc, oneshot, watch};
use tokio::time::{Instant, sleep_until, timeout};
use touchwalker_proto::{Bye, ClientMessage, Event, EventCode, Input, Mode, ServerMessage, close};
use tracing::{Instrument, debug, info};

use super::App;
use super::adapter::{InputCheck, event, input_from_wire, loggable, relocation_from_wire, step_error_event};
use super::budget::{MarkBudget, RefusalLog};
use super::clock::ClockProbes;
use super::config::Config;
use super::connection::{Connection, Reader, Received, Writer};
use super::gate::Gated;
use super::handshake::{FLUSH_TIMEOUT, admit};
use super::lifetime::{detach, stopping};
use super::link::{SessionLink, lock};
use super::listener::HelloGuard;
use super::registry::Claimed;
use super::stepper::Command;
use super::tap::TapEvent;

/// What the send task sends.
enum Outgoing {
    Message(ServerMessage),
    /// The last messages, then the close frame (one item, so nothing slips in between).
    Close {
        last: Vec<ServerMessage>,
        code: u16,
        reason: String,
    },
}

/// Why the receive loop ended.
enum End {
    ClientBye,
    TakenOver,
    Shutdown,
    /// The server drains: the session is saved for another server and the client told to move.
    Moved,
    Idle,
    /// The client sent what the transport cannot take; close with this code.
    Violation(u16, String),
    Dropped(String),
}

/// What the session's client may still make the server store: its mark budget and its
/// refusals on their way to the recording ([`super::budget`]).
struct Budget {
    marks: MarkBudget,
    refusals: RefusalLog,
}

impl Budget {
    fn new(config: &Config) -> Self {
        let marks = MarkBudget::new(config.max_marks_per_sec, config.max_mark_bytes_per_sec, std::time::Instant::now());
        Self { marks, refusals: RefusalLog::default() }
    }

    /// Records `mark` if the budget has room; otherwise counts it and returns the event to send
    /// the client, if one is due.
    fn record_mark(&mut self, app: &App, id: &str, mark: TapEvent) -> Option<Event> {
        let size = match &mark {
            TapEvent::Mark { label, data, .. } => label.len() + data.as_ref().map_or(0, String::len),
            _ => 0,
        };
        match self.spend(app, id, size) {
            Ok(()) => {
                app.record(mark);
                None
            }
            Err(tell) => tell,
        }
    }

    /// Spends the budget on one mark (or move) of `size` bytes; a refusal is counted and gathered
    /// for the recording here, and the event to tell the client, if due, returned.
    fn spend(&mut self, app: &App, id: &str, size: usize) -> Result<(), Option<Event>> {
        let now = std::time::Instant::now();
        let Err(tell) = self.marks.spend(size, now) else { return Ok(()) };
        if tell.is_none() {
            app.metrics.count_event(EventCode::RateLimited);
            let notice = || {
                TapEvent::happened(id, EventCode::RateLimited.as_str(), "marks over the session's budget not recorded")
            };
            self.refusals.note(EventCode::RateLimited, now, notice, |row| app.record(row));
        }
        Err(tell)
    }
}

/// What ends a session while it waits: shutdown, takeover, the idle deadline. One long-lived
/// future watches all three (no timer or waiter registered anew per message); the loop only
/// notes when it last heard from the client.
struct Watch {
    ends: Gated<Pin<Box<dyn Future<Output = End> + Send>>>,
    heard: Arc<Heard>,
}

/// When the client was last heard from, in milliseconds after `since`.
struct Heard {
    since: Instant,
    ms: AtomicU64,
}

impl Heard {
    fn at(&self) -> Instant {
        self.since + Duration::from_millis(self.ms.load(Ordering::Relaxed))
    }
}

impl Watch {
    fn new(
        mut shutdown: watch::Receiver<bool>,
        mut draining: watch::Receiver<bool>,
        taken_over: Arc<Notify>,
        idle: Duration,
    ) -> Self {
        let heard = Arc::new(Heard { since: Instant::now(), ms: AtomicU64::new(0) });
        let last = Arc::clone(&heard);
        let ends = Box::pin(async move {
            tokio::select! {
                biased;
                () = stopping(&mut shutdown) => End::Shutdown,
                () = stopping(&mut draining) => End::Moved,
                () = taken_over.notified() => End::TakenOver,
                () = async {
                    // Sleeps to the deadline of the last message seen, and again while newer ones came.
                    while Instant::now() < last.at() + idle {
                        sleep_until(last.at() + idle).await;
                    }
                } => End::Idle,
            }
        });
        Self { ends: Gated::new(ends), heard }
    }

    /// The client was heard from now (the idle deadline moves).
    fn heard(&self) {
        let ms = self.heard.since.elapsed().as_millis();
        self.heard.ms.store(u64::try_from(ms).unwrap_or(u64::MAX), Ordering::Relaxed);
    }

    /// `work`, unless the session must end first.
    async fn guard<T>(&mut self, work: impl Future<Output = T>) -> Result<T, End> {
        tokio::select! {
            biased;
            end = &mut self.ends => Err(end),
            value = work => Ok(value),
        }
    }
}

/// Serves one upgraded connection until it ends; `pending` counts it among the connections that
/// have not said hello until the handshake is over (or a newer one evicts it).
pub(crate) async fn run(connection: Connection, app: Arc<App>, pending: HelloGuard) {
    let span = tracing::info_span!("session", id = tracing::field::Empty);
    async move {
        let (mut reader, mut writer) = connection.split();
        let admitted = tokio::select! {
            admitted = admit(&app, &mut reader, &mut writer, pending.ip()) => admitted,
            () = pending.evicted() => {
                // No flush wait: its slot is what the newer connection waits for.
                let message = "too many connections are waiting to say hello and this one waited longest; connect again";
                info!("refused: {message}");
                app.metrics.count_event(EventCode::ServerFull);
                let refusal = ServerMessage::Event(event(EventCode::ServerFull, message, None));
                if writer.send(&refusal).await.is_ok() {
                    let _ = writer.close(close::SERVER_FULL, message).await;
                }
                None
            }
        };
        drop(pending);
        let Some((claimed, clock_probes)) = admitted else {
            return;
        };
        let probes = clock_probes.then(|| Arc::new(ClockProbes::default()));
        serve_session(&app, claimed, probes, reader, writer).await;
    }
    .instrument(span)
    .await;
}

async fn serve_session(
    app: &Arc<App>,
    claimed: Claimed,
    probes: Option<Arc<ClockProbes>>,
    mut reader: Reader,
    writer: Writer,
) {
    let (out, queue) = mpsc::channel(app.config.outgoing_queue);
    let heartbeat = Config::secs(app.config.heartbeat_secs);
    let sending = send_loop(writer, queue, Arc::clone(&claimed.link), heartbeat, probes.clone());
    let mut sender = Gated::new(tokio::spawn(sending.in_current_span()));
    let idle = Config::secs(app.config.idle_timeout_secs);
    let mut watch = Watch::new(app.shutdown.clone(), app.draining.subscribe(), Arc::clone(&claimed.taken_over), idle);
    let mut sender_finished = false;
    let mut budget = Budget::new(&app.config);
    let end = loop {
        let received = tokio::select! {
            biased;
            end = &mut watch.ends => break end,
            _ = &mut sender => {
                sender_finished = true;
                break End::Dropped("send task ended".into());
            }
            received = reader.next() => received,
        };
        watch.heard();
        budget.refusals.flush_due(std::time::Instant::now(), |row| app.record(row));
        if let Err(end) = handle(app, &claimed, probes.as_deref(), received, &out, &mut watch, &mut budget).await {
            break end;
        }
    };
    if let Some(estimate) = probes.as_ref().and_then(|p| p.finish()) {
        app.record(TapEvent::clock_offset(&claimed.id, estimate));
    }
    budget.refusals.flush(|row| app.record(row));
    let gone = match &end {
        End::TakenOver => Some("another connection resumed the session".to_owned()),
        End::Idle => Some("idle timeout".to_owned()),
        End::Violation(_, why) | End::Dropped(why) => Some(why.clone()),
        End::ClientBye | End::Shutdown | End::Moved => None,
    };
    if let Some(why) = gone {
        app.record(TapEvent::happened(&claimed.id, "disconnected", why));
    }
    let closing = closing(app, &claimed, end).await;
    let handshake = closing.is_some();
    if let Some(item) = closing {
        let _ = timeout(FLUSH_TIMEOUT, out.send(item)).await;
    }
    drop(out);
    if sender_finished {
        return;
    }
    if timeout(FLUSH_TIMEOUT, &mut sender).await.is_err() {
        sender.get_mut().abort();
    } else if handshake {
        finish_keeping_marks(app, &claimed.id, &mut reader, &mut budget).await;
    }
    budget.refusals.flush(|row| app.record(row));
}

/// After our close frame: reads until the client's close (or [`FLUSH_TIMEOUT`]), recording the
/// marks it sent before it saw ours, so a study's last markers are kept; inputs are no longer
/// applied.
async fn finish_keeping_marks(app: &App, id: &str, reader: &mut Reader, budget: &mut Budget) {
    let _ = timeout(FLUSH_TIMEOUT, async {
        loop {
            match reader.next().await {
                Received::Message(ClientMessage::Mark(mark)) => {
                    if let Ok(mark) = TapEvent::mark(id, mark) {
                        // Within the budget still; the client is no longer told.
                        let _ = budget.record_mark(app, id, mark);
                    }
                }
                Received::Closed(_) | Received::Violation { .. } => return,
                _ => {}
            }
        }
    })
    .await;
}

/// Ends the session as `end` asks; the last item for the send task, if any.
async fn closing(app: &Arc<App>, claimed: &Claimed, end: End) -> Option<Outgoing> {
    match end {
        End::ClientBye => {
            if lock(&app.registry).remove(&claimed.id, claimed.epoch) {
                let close =
                    app.stepper.send(Command::Close { id: claimed.id.clone(), reason: "bye".into(), ended_ms: None });
                let _ = timeout(FLUSH_TIMEOUT, close).await;
            }
            info!("session ended: client bye");
            Some(Outgoing::Close { last: Vec::new(), code: close::NORMAL, reason: "bye".into() })
        }
        End::TakenOver => {
            info!("another connection resumed the session; closing this one");
            let reason = "another connection resumed this session".to_owned();
            Some(Outgoing::Close { last: Vec::new(), code: close::TAKEN_OVER, reason })
        }
        End::Shutdown => {
            info!("session ended: server shutting down");
            let reason = "the server is shutting down".to_owned();
            let last = vec![ServerMessage::Bye(Bye { reason: reason.clone() })];
            Some(Outgoing::Close { last, code: close::GOING_AWAY, reason })
        }
        End::Moved => {
            if move_session(app, &claimed.id, claimed.epoch).await {
                info!("session moved: saved for another server");
                let reason = "this server is draining; reconnect with your resume token to go on elsewhere".to_owned();
                Some(Outgoing::Close { last: Vec::new(), code: close::MOVED, reason })
            } else {
                info!("session ended: the server drains and could not save it");
                let reason = "the server is shutting down".to_owned();
                let last = vec![ServerMessage::Bye(Bye { reason: reason.clone() })];
                Some(Outgoing::Close { last, code: close::GOING_AWAY, reason })
            }
        }
        End::Idle => {
            let message =
                format!("no message or pong for {} s; the session can be resumed", app.config.idle_timeout_secs);
            info!("{message}");
            app.metrics.count_event(EventCode::IdleTimeout);
            detach(app, claimed);
            let last = vec![ServerMessage::Event(event(EventCode::IdleTimeout, message.clone(), None))];
            Some(Outgoing::Close { last, code: close::IDLE_TIMEOUT, reason: message })
        }
        End::Violation(code, reason) => {
            info!("closing: {reason}; resumable for {} s", app.config.resume_grace_secs);
            detach(app, claimed);
            Some(Outgoing::Close { last: Vec::new(), code, reason })
        }
        End::Dropped(why) => {
            info!("connection dropped ({why}); resumable for {} s", app.config.resume_grace_secs);
            detach(app, claimed);
            None
        }
    }
}

/// Hands session `id` (attach `epoch`) to the shared store for another server: stops it here and
/// waits until its last state is saved; whether it was (otherwise it is ended here).
pub(crate) async fn move_session(app: &Arc<App>, id: &str, epoch: u64) -> bool {
    let Some(store) = app.sessions.clone() else {
        if lock(&app.registry).remove(id, epoch) {
            let close =
                app.stepper.send(Command::Close { id: id.to_owned(), reason: "shutdown".into(), ended_ms: None });
            let _ = timeout(FLUSH_TIMEOUT, close).await;
        }
        return false;
    };
    if !lock(&app.registry).remove(id, epoch) {
        return false;
    }
    let reason = "the server drained; saved for another server".to_owned();
    let released = app.stepper.request(|reply| Command::Release { id: id.to_owned(), reason, reply }).await;
    let Ok(Some(row)) = released else {
        return false;
    };
    match tokio::task::spawn_blocking(move || store.save_now(vec![row])).await {
        Ok(Ok(())) => true,
        Ok(Err(e)) => {
            tracing::warn!("could not save a draining session: {e}");
            false
        }
        Err(e) => {
            tracing::warn!("could not save a draining session: {e}");
            false
        }
    }
}

/// One thing the client sent; `Err` when the session must end.
async fn handle(
    app: &App,
    claimed: &Claimed,
    probes: Option<&ClockProbes>,
    received: Received,
    out: &mpsc::Sender<Outgoing>,
    watch: &mut Watch,
    budget: &mut Budget,
) -> Result<(), End> {
    let message = match received {
        Received::Message(message) => message,
        Received::Heartbeat => return Ok(()),
        Received::Refused(e) => {
            return queue(app, &claimed.id, out, watch, &mut budget.refusals, ServerMessage::Event(e)).await;
        }
        Received::Closed(why) => return Err(End::Dropped(why)),
        Received::Violation { code, reason } => return Err(End::Violation(code, reason)),
    };
    match message {
        ClientMessage::Bye(bye) => {
            info!("client bye: {}", loggable(&bye.reason));
            Err(End::ClientBye)
        }
        ClientMessage::Hello(_) => {
            let e = event(EventCode::UnexpectedMessage, "the session has already started; send input or bye", None);
            queue(app, &claimed.id, out, watch, &mut budget.refusals, ServerMessage::Event(e)).await
        }
        ClientMessage::Input(input) => apply_input(app, claimed, input, out, watch, &mut budget.refusals).await,
        ClientMessage::ClockEcho(echo) => {
            let answer = match probes {
                Some(probes) => probes.echo(&echo),
                None => Err(format!(
                    "clock_echo for probe {}, but this connection's hello did not ask for clock probes; it was ignored",
                    echo.probe
                )),
            };
            match answer {
                Ok(Some(estimate)) => {
                    app.record(TapEvent::clock_offset(&claimed.id, estimate));
                    Ok(())
                }
                Ok(None) => Ok(()),
                Err(message) => {
                    let e = event(EventCode::BadMessage, message, None);
                    queue(app, &claimed.id, out, watch, &mut budget.refusals, ServerMessage::Event(e)).await
                }
            }
        }
        ClientMessage::Mark(mark) => match TapEvent::mark(&claimed.id, mark) {
            Ok(mark) => match budget.record_mark(app, &claimed.id, mark) {
                None => Ok(()),
                Some(e) => queue(app, &claimed.id, out, watch, &mut budget.refusals, ServerMessage::Event(e)).await,
            },
            Err(e) => queue(app, &claimed.id, out, watch, &mut budget.refusals, ServerMessage::Event(e)).await,
        },
        ClientMessage::Move(wire) => match relocation_from_wire(&wire) {
            // A move is recorded as a notice: it spends the mark budget (a small fixed size).
            Ok(relocation) => match budget.spend(app, &claimed.id, MOVE_BYTES) {
                Ok(()) => {
                    let command = Command::Move { id: claimed.id.clone(), relocation, wire };
                    watch.guard(app.stepper.send(command)).await?.map_err(|e| End::Dropped(e.to_string()))
                }
                Err(None) => Ok(()),
                Err(Some(e)) => {
                    queue(app, &claimed.id, out, watch, &mut budget.refusals, ServerMessage::Event(e)).await
                }
            },
            Err(e) => queue(app, &claimed.id, out, watch, &mut budget.refusals, ServerMessage::Event(e)).await,
        },
    }
}

/// What a scene move costs of the mark budget (its recorded notice is about this long).
const MOVE_BYTES: usize = 128;

/// Queues a message for session `id`'s send task (waiting while the queue is full); counts
/// events and gathers them for the recording (one row per kind a second).
async fn queue(
    app: &App,
    id: &str,
    out: &mpsc::Sender<Outgoing>,
    watch: &mut Watch,
    refusals: &mut RefusalLog,
    message: ServerMessage,
) -> Result<(), End> {
    if let ServerMessage::Event(e) = &message {
        app.metrics.count_event(e.code);
        refusals.note(e.code, std::time::Instant::now(), || TapEvent::notice(id, e), |row| app.record(row));
    }
    watch.guard(out.send(Outgoing::Message(message))).await?.map_err(|_| End::Dropped("send task ended".into()))
}

/// Validates an input and applies it.
async fn apply_input(
    app: &App,
    claimed: &Claimed,
    input: Input,
    out: &mpsc::Sender<Outgoing>,
    watch: &mut Watch,
    refusals: &mut RefusalLog,
) -> Result<(), End> {
    let link: &SessionLink = &claimed.link;
    let check = InputCheck {
        condition: claimed.condition,
        last_seq: link.last_seq(),
        latest_tick: link.latest_tick(),
        max_foot_distance_m: app.config.max_foot_distance_m,
    };
    let step = match input_from_wire(&input, check) {
        Ok(step) => step,
        Err(e) => {
            debug!(code = e.code.as_str(), "{}", e.message);
            return queue(app, &claimed.id, out, watch, refusals, ServerMessage::Event(e)).await;
        }
    };
    link.set_last_seq(input.seq);
    match claimed.mode {
        Mode::Realtime => {
            link.set_latest(step, input);
            Ok(())
        }
        Mode::Lockstep => {
            let (id, seq) = (claimed.id.clone(), input.seq);
            let (reply, mut answer) = oneshot::channel();
            let command = Command::Lockstep { id, step, wire: input, reply };
            watch.guard(app.stepper.send(command)).await?.map_err(|e| End::Dropped(e.to_string()))?;
            let result = match watch.guard(&mut answer).await {
                Ok(result) => result.map_err(|_| End::Dropped("the stepper has stopped".into()))?,
                Err(end) => {
                    // The step may be taken (and recorded) already: the client gets its pose
                    // before the session ends.
                    if let Ok(Ok(Ok(pose))) = timeout(FLUSH_TIMEOUT, answer).await {
                        let _ = out.try_send(Outgoing::Message(ServerMessage::Pose(pose)));
                    }
                    return Err(end);
                }
            };
            let message = match result {
                Ok(pose) => ServerMessage::Pose(pose),
                Err(error) => ServerMessage::Event(step_error_event(&error, Some(seq))),
            };
            queue(app, &claimed.id, out, watch, refusals, message).await
        }
    }
}

/// Sends queued messages, clock probes (when the hello asked for them), the realtime outbox and
/// heartbeat pings until the queue closes or a write fails.
async fn send_loop(
    mut writer: Writer,
    mut queue: mpsc::Receiver<Outgoing>,
    link: Arc<SessionLink>,
    heartbeat: Duration,
    probes: Option<Arc<ClockProbes>>,
) {
    // The first probe at once; the next as `next_delay` says (gated like the heartbeat).
    let mut next_probe = Gated::new(Box::pin(tokio::time::sleep(Duration::ZERO)));
    let mut ping = tokio::time::interval_at(Instant::now() + heartbeat, heartbeat);
    // The queue and the heartbeat are polled only when they woke the task (most wake-ups are the
    // outbox's, once a tick).
    let mut next_item = Gated::new(poll_fn(move |cx| queue.poll_recv(cx)));
    let mut next_ping = Gated::new(poll_fn(move |cx| ping.poll_tick(cx).map(drop)));
    // One waiter on the outbox, kept registered across loop turns (renewed once it fires).
    let mut ready = std::pin::pin!(link.ready.notified());
    loop {
        let result = tokio::select! {
            biased;
            item = &mut next_item => match item {
                None => return,
                Some(Outgoing::Message(message)) => writer.send(&message).await,
                Some(Outgoing::Close { last, code, reason }) => {
                    for message in &last {
                        if writer.send(message).await.is_err() {
                            return;
                        }
                    }
                    let _ = writer.close(code, &reason).await;
                    return;
                }
            },
            () = &mut next_probe, if probes.is_some() => match &probes {
                Some(probes) => {
                    // Stamped as it goes out, on the network path: never behind a tick.
                    let probe = probes.next_probe();
                    next_probe.get_mut().as_mut().reset(Instant::now() + probes.next_delay());
                    writer.send(&ServerMessage::ClockProbe(probe)).await
                }
                None => Ok(()),
            },
            () = &mut ready => {
                ready.set(link.ready.notified());
                let outbox = link.take_outbox();
                let mut result = Ok(());
                for e in outbox.events {
                    result = result.and(writer.send(&ServerMessage::Event(e)).await);
                }
                if let Some(pose) = outbox.pose {
                    result = result.and(writer.send(&ServerMessage::Pose(pose)).await);
                }
                result
            }
            () = &mut next_ping => writer.ping().await,
        };
        if let Err(e) = result {
            debug!("{e}");
            return;
        }
    }
}
