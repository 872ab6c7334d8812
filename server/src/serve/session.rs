//! One connection's session logic, in `proto` terms only: the hello (version, token, new session
//! or resume), then inputs validated and applied (realtime: the latest goes to the stepper's next
//! tick; lockstep: one step per input), events for anything refused, and the end (client bye,
//! server shutdown with a bye, idle timeout, or a drop that leaves the session resumable for the
//! grace period).
//!
//! The connection splits into this receive loop and a send task; whichever ends first ends both.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio::time::{Instant, sleep_until, timeout};
use touchwalker_proto::{
    Bye, ClientHello, ClientMessage, Event, EventCode, Input, Mode, PROTOCOL_VERSION, ServerHello, ServerMessage, close,
};
use tracing::{Instrument, debug, info, warn};

use super::App;
use super::config::Config;
use super::connection::{Connection, Reader, Received, Writer};
use super::registry::{ClaimError, Claimed};
use super::stepper::{Command, SessionLabels, SessionLink, lock, step_error_event};
use super::tap::TapEvent;
use crate::runtime::StepInput;
use glam::Vec2;

/// How long a finished session's send task may take to flush its last messages.
const FLUSH_TIMEOUT: Duration = Duration::from_secs(2);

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
    Idle,
    Dropped(String),
}

/// An event for `code` with `message`.
fn event(code: EventCode, message: impl Into<String>, seq: Option<u64>) -> Event {
    Event { code, message: message.into(), seq }
}

/// Checks an input against the session's last sequence number and the position limit, and turns
/// it into the runtime's input. The error names the field and what was wrong.
pub(crate) fn validate_input(
    input: &Input,
    last_seq: Option<u64>,
    max_foot_distance_m: f32,
) -> Result<StepInput, Event> {
    let seq = Some(input.seq);
    if let Some(last) = last_seq
        && input.seq <= last
    {
        return Err(event(
            EventCode::OutOfOrder,
            format!("input seq {} is not after the last accepted seq {last}; it was not applied", input.seq),
            seq,
        ));
    }
    let bad = |message: String| {
        Err(event(EventCode::BadInput, format!("input {}: {message}; it was not applied", input.seq), seq))
    };
    if !input.client_time_ms.is_finite() {
        return bad(format!("client_time_ms is {}, not a finite number", input.client_time_ms));
    }
    let mut feet = [None; 2];
    for (i, (side, foot)) in [("left", input.left), ("right", input.right)].into_iter().enumerate() {
        if let Some([x, z]) = foot {
            if !(x.is_finite() && z.is_finite()) {
                return bad(format!("{side} foot [{x}, {z}] is not finite"));
            }
            let p = Vec2::new(x, z);
            if p.length() > max_foot_distance_m {
                return bad(format!(
                    "{side} foot is {:.2} m from the avatar, the limit is {max_foot_distance_m} m",
                    p.length()
                ));
            }
            feet[i] = Some(p);
        }
    }
    if let Some(facing) = input.facing_rad
        && !facing.is_finite()
    {
        return bad(format!("facing_rad is {facing}, not a finite number"));
    }
    Ok(StepInput { feet, turn_rad: input.facing_rad, frame_tick: None })
}

/// Serves one upgraded connection until it ends.
pub(crate) async fn run(connection: Connection, app: Arc<App>) {
    let span = tracing::info_span!("session", id = tracing::field::Empty);
    async move {
        let (mut reader, mut writer) = connection.split();
        let Some(claimed) = admit(&app, &mut reader, &mut writer).await else {
            return;
        };
        serve_session(&app, claimed, reader, writer).await;
    }
    .instrument(span)
    .await;
}

/// Sends a refusal (an event, then a close with its code).
async fn refuse(app: &App, reader: &mut Reader, writer: &mut Writer, refusal: Event) {
    info!(code = refusal.code.as_str(), "refused: {}", refusal.message);
    app.metrics.count_event(refusal.code);
    let code = refusal.code.close_code().unwrap_or(close::BAD_HELLO);
    let reason = refusal.message.clone();
    if writer.send(&ServerMessage::Event(refusal)).await.is_ok() && writer.close(code, &reason).await.is_ok() {
        reader.finish(FLUSH_TIMEOUT).await;
    }
}

/// The hello: checks it and claims a new or resumed session; `None` when refused.
async fn admit(app: &Arc<App>, reader: &mut Reader, writer: &mut Writer) -> Option<Claimed> {
    let hello_timeout = Config::secs(app.config.hello_timeout_secs);
    let deadline = Instant::now() + hello_timeout;
    let mut shutdown = app.shutdown.clone();
    let first = loop {
        let received = tokio::select! {
            received = tokio::time::timeout_at(deadline, reader.next()) => received,
            () = stopping(&mut shutdown) => {
                let reason = "the server is shutting down";
                let bye = ServerMessage::Bye(Bye { reason: reason.into() });
                if writer.send(&bye).await.is_ok() && writer.close(close::GOING_AWAY, reason).await.is_ok() {
                    reader.finish(FLUSH_TIMEOUT).await;
                }
                return None;
            }
        };
        match received {
            Err(_) => {
                let message = format!("no hello within {} s", app.config.hello_timeout_secs);
                refuse(app, reader, writer, event(EventCode::BadHello, message, None)).await;
                return None;
            }
            Ok(Received::Heartbeat) => continue,
            Ok(Received::Closed(why)) => {
                debug!("closed before its hello: {why}");
                return None;
            }
            Ok(other) => break other,
        }
    };
    let hello = match first {
        Received::Message(ClientMessage::Hello(hello)) => hello,
        Received::Message(other) => {
            let kind = match other {
                ClientMessage::Input(_) => "input",
                ClientMessage::Mark(_) => "mark",
                _ => "bye",
            };
            let message = format!("the first message must be a hello, not {kind}");
            refuse(app, reader, writer, event(EventCode::BadHello, message, None)).await;
            return None;
        }
        Received::Refused(e) => {
            let message = format!("the first message must be a valid hello: {}", e.message);
            refuse(app, reader, writer, event(EventCode::BadHello, message, None)).await;
            return None;
        }
        Received::Heartbeat | Received::Closed(_) => return None,
    };
    if let Err(refusal) = check_hello(app, &hello) {
        refuse(app, reader, writer, refusal).await;
        return None;
    }
    let claim = {
        let mut registry = lock(&app.registry);
        match &hello.resume_token {
            Some(token) => registry.resume(token),
            None => registry.open(hello.mode, app.config.max_sessions),
        }
    };
    let claimed = match claim {
        Ok(claimed) => claimed,
        Err(ClaimError::Full(n)) => {
            let message = format!("the server holds its maximum of {n} sessions; try again later");
            refuse(app, reader, writer, event(EventCode::ServerFull, message, None)).await;
            return None;
        }
        Err(ClaimError::UnknownToken) => {
            let message = "no session has this resume token (unknown, expired, or replaced by a newer one)";
            refuse(app, reader, writer, event(EventCode::UnknownResumeToken, message, None)).await;
            return None;
        }
    };
    tracing::Span::current().record("id", claimed.id.as_str());
    let pose = if claimed.resumed {
        let id = claimed.id.clone();
        app.stepper.request(|reply| Command::Current { id, reply }).await.ok().flatten()
    } else {
        let labels = SessionLabels {
            client: hello.client.clone(),
            participant: hello.participant.clone(),
            session_label: hello.session_label.clone(),
        };
        let (id, link, mode) = (claimed.id.clone(), Arc::clone(&claimed.link), claimed.mode);
        app.stepper.request(|reply| Command::Open { id, mode, labels, link, reply }).await.ok()
    };
    let Some(pose) = pose else {
        lock(&app.registry).remove(&claimed.id, claimed.epoch);
        warn!("the stepper is gone; refusing the session");
        let _ = writer.close(1011, "the server cannot step sessions now").await;
        return None;
    };
    let reply = ServerHello {
        protocol: PROTOCOL_VERSION,
        session_id: claimed.id.clone(),
        resume_token: claimed.resume_token.clone(),
        resumed: claimed.resumed,
        mode: claimed.mode,
        tick_hz: app.stepper.info.fps,
        model: app.stepper.info.model.clone(),
        skeleton: app.stepper.info.skeleton.clone(),
        limits: app.limits.clone(),
        last_input_seq: claimed.link.last_seq(),
        pose,
    };
    if writer.send(&ServerMessage::Hello(Box::new(reply))).await.is_err() {
        detach(app, &claimed);
        return None;
    }
    if claimed.resumed {
        app.record(TapEvent::happened(&claimed.id, "resumed", format!("client {}", hello.client)));
    }
    info!(
        mode = ?claimed.mode,
        client = hello.client.as_str(),
        participant = hello.participant.as_deref().unwrap_or("-"),
        label = hello.session_label.as_deref().unwrap_or("-"),
        "session {}",
        if claimed.resumed { "resumed" } else { "opened" }
    );
    Some(claimed)
}

/// Version and study token.
fn check_hello(app: &App, hello: &ClientHello) -> Result<(), Event> {
    if hello.protocol != PROTOCOL_VERSION {
        return Err(event(
            EventCode::UnsupportedVersion,
            format!("this server speaks protocol version {PROTOCOL_VERSION}, the hello asked for {}", hello.protocol),
            None,
        ));
    }
    if let Some(required) = &app.config.study_token {
        match &hello.token {
            None => {
                return Err(event(
                    EventCode::BadToken,
                    "this server requires a study token in the hello (`token`)",
                    None,
                ));
            }
            Some(token) if !token.matches(required) => {
                return Err(event(EventCode::BadToken, "the study token is wrong", None));
            }
            Some(_) => {}
        }
    }
    Ok(())
}

/// Marks the session's connection gone and starts its grace timer (unless another connection
/// has resumed it meanwhile).
fn detach(app: &Arc<App>, claimed: &Claimed) {
    if !lock(&app.registry).detach(&claimed.id, claimed.epoch) {
        return;
    }
    let grace = Config::secs(app.config.resume_grace_secs);
    let (app, id, epoch) = (Arc::clone(app), claimed.id.clone(), claimed.epoch);
    tokio::spawn(async move {
        tokio::time::sleep(grace).await;
        if lock(&app.registry).expire(&id, epoch) {
            info!(session_id = id.as_str(), "resume grace expired; session ended");
            let _ = app.stepper.send(Command::Close { id, reason: "resume grace expired".into() });
        }
    });
}

async fn serve_session(app: &Arc<App>, claimed: Claimed, mut reader: Reader, writer: Writer) {
    let (out, queue) = mpsc::channel(app.config.outgoing_queue);
    let heartbeat = Config::secs(app.config.heartbeat_secs);
    let mut sender = tokio::spawn(send_loop(writer, queue, Arc::clone(&claimed.link), heartbeat).in_current_span());
    let idle = Config::secs(app.config.idle_timeout_secs);
    let mut deadline = Instant::now() + idle;
    let mut shutdown = app.shutdown.clone();
    let mut sender_finished = false;
    let end = loop {
        tokio::select! {
            received = reader.next() => {
                deadline = Instant::now() + idle;
                let message = match received {
                    Received::Message(message) => message,
                    Received::Heartbeat => continue,
                    Received::Refused(e) => {
                        app.metrics.count_event(e.code);
                        app.record(TapEvent::notice(&claimed.id, &e));
                        if out.send(Outgoing::Message(ServerMessage::Event(e))).await.is_err() {
                            break End::Dropped("send task ended".into());
                        }
                        continue;
                    }
                    Received::Closed(why) => break End::Dropped(why),
                };
                match message {
                    ClientMessage::Bye(bye) => {
                        info!("client bye: {}", bye.reason);
                        break End::ClientBye;
                    }
                    ClientMessage::Hello(_) => {
                        let e = event(EventCode::UnexpectedMessage, "the session has already started; send input or bye", None);
                        app.metrics.count_event(e.code);
                        app.record(TapEvent::notice(&claimed.id, &e));
                        if out.send(Outgoing::Message(ServerMessage::Event(e))).await.is_err() {
                            break End::Dropped("send task ended".into());
                        }
                    }
                    ClientMessage::Input(input) => {
                        if let Err(why) = apply_input(app, &claimed, input, &out).await {
                            break End::Dropped(why);
                        }
                    }
                    ClientMessage::Mark(mark) => match TapEvent::mark(&claimed.id, mark) {
                        Ok(mark) => app.record(mark),
                        Err(e) => {
                            app.metrics.count_event(e.code);
                            app.record(TapEvent::notice(&claimed.id, &e));
                            if out.send(Outgoing::Message(ServerMessage::Event(e))).await.is_err() {
                                break End::Dropped("send task ended".into());
                            }
                        }
                    },
                }
            }
            _ = sleep_until(deadline) => break End::Idle,
            () = claimed.taken_over.notified() => break End::TakenOver,
            () = stopping(&mut shutdown) => break End::Shutdown,
            _ = &mut sender => {
                sender_finished = true;
                break End::Dropped("send task ended".into());
            }
        }
    };
    if let End::TakenOver | End::Idle | End::Dropped(_) = &end {
        let why = match &end {
            End::TakenOver => "another connection resumed the session".to_owned(),
            End::Idle => "idle timeout".to_owned(),
            End::Dropped(why) => why.clone(),
            _ => String::new(),
        };
        app.record(TapEvent::happened(&claimed.id, "disconnected", why));
    }
    let closing = match end {
        End::ClientBye => {
            if lock(&app.registry).remove(&claimed.id, claimed.epoch) {
                let _ = app.stepper.send(Command::Close { id: claimed.id.clone(), reason: "bye".into() });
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
        End::Idle => {
            let message =
                format!("no message or pong for {} s; the session can be resumed", app.config.idle_timeout_secs);
            info!("{message}");
            app.metrics.count_event(EventCode::IdleTimeout);
            detach(app, &claimed);
            let last = vec![ServerMessage::Event(event(EventCode::IdleTimeout, message.clone(), None))];
            Some(Outgoing::Close { last, code: close::IDLE_TIMEOUT, reason: message })
        }
        End::Dropped(why) => {
            info!("connection dropped ({why}); resumable for {} s", app.config.resume_grace_secs);
            detach(app, &claimed);
            None
        }
    };
    let handshake = closing.is_some();
    if let Some(item) = closing {
        let _ = out.send(item).await;
    }
    drop(out);
    if sender_finished {
        return;
    }
    if timeout(FLUSH_TIMEOUT, &mut sender).await.is_err() {
        sender.abort();
    } else if handshake {
        reader.finish(FLUSH_TIMEOUT).await;
    }
}

/// Completes once the server is shutting down.
async fn stopping(shutdown: &mut tokio::sync::watch::Receiver<bool>) {
    let _ = shutdown.wait_for(|stopping| *stopping).await;
}

/// Validates an input and applies it; `Err` only when the connection must end.
async fn apply_input(app: &App, claimed: &Claimed, input: Input, out: &mpsc::Sender<Outgoing>) -> Result<(), String> {
    let link: &SessionLink = &claimed.link;
    let reply = match validate_input(&input, link.last_seq(), app.config.max_foot_distance_m) {
        Err(e) => {
            debug!(code = e.code.as_str(), "{}", e.message);
            Some(ServerMessage::Event(e))
        }
        Ok(step) => {
            link.set_last_seq(input.seq);
            match claimed.mode {
                Mode::Realtime => {
                    link.set_latest(step, input);
                    None
                }
                Mode::Lockstep => {
                    let (id, seq) = (claimed.id.clone(), input.seq);
                    let result = app
                        .stepper
                        .request(|reply| Command::Lockstep { id, step, wire: input, reply })
                        .await
                        .map_err(|e| e.to_string())?;
                    Some(match result {
                        Ok(pose) => ServerMessage::Pose(pose),
                        Err(error) => ServerMessage::Event(step_error_event(&error, Some(seq))),
                    })
                }
            }
        }
    };
    if let Some(message) = reply {
        if let ServerMessage::Event(e) = &message {
            app.metrics.count_event(e.code);
            app.record(TapEvent::notice(&claimed.id, e));
        }
        out.send(Outgoing::Message(message)).await.map_err(|_| "send task ended".to_owned())?;
    }
    Ok(())
}

/// Sends queued messages, the realtime outbox and heartbeat pings until the queue closes or a
/// write fails.
async fn send_loop(
    mut writer: Writer,
    mut queue: mpsc::Receiver<Outgoing>,
    link: Arc<SessionLink>,
    heartbeat: Duration,
) {
    let mut ping = tokio::time::interval_at(Instant::now() + heartbeat, heartbeat);
    loop {
        let result = tokio::select! {
            biased;
            item = queue.recv() => match item {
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
            () = link.ready.notified() => {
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
            _ = ping.tick() => writer.ping().await,
        };
        if let Err(e) = result {
            debug!("{e}");
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input(seq: u64, left: Option<[f32; 2]>) -> Input {
        Input { seq, client_time_ms: 0.0, left, right: None, facing_rad: None }
    }

    #[test]
    fn inputs_are_refused_naming_the_field() {
        let e = validate_input(&input(3, Some([f32::NAN, 0.0])), Some(2), 1.5).unwrap_err();
        assert_eq!(e.code, EventCode::BadInput);
        assert!(e.message.contains("left foot") && e.message.contains("not finite"), "{}", e.message);
        let e = validate_input(&input(3, Some([0.0, 2.0])), Some(2), 1.5).unwrap_err();
        assert!(e.message.contains("2.00 m") && e.message.contains("1.5 m"), "{}", e.message);
        let e = validate_input(&input(2, None), Some(2), 1.5).unwrap_err();
        assert_eq!((e.code, e.seq), (EventCode::OutOfOrder, Some(2)));
        let ok = validate_input(&input(3, Some([0.1, 0.2])), Some(2), 1.5).unwrap();
        assert_eq!(ok.feet, [Some(Vec2::new(0.1, 0.2)), None]);
        assert!(validate_input(&input(0, None), None, 1.5).is_ok(), "any first seq is fine");
    }
}
