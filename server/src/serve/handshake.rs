//! The handshake: a new connection's hello checked (version, token: [`super::access`]) and
//! turned into a claimed session (a new one, or a resumed one with its current pose), answered with the
//! server's hello; or refused with an event and a close code. Waiting for the hello sits beside
//! the hello timeout and shutdown.

use std::net::IpAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::time::Instant;
use touchwalker_proto::{
    Bye, ClientHello, ClientMessage, Event, EventCode, NOT_A_VERSION, PROTOCOL_VERSION, Pose, Secret, ServerHello,
    ServerMessage, close,
};
use tracing::{debug, info, warn};

use super::App;
use super::access::Grant;
use super::adapter::{event, loggable};
use super::config::Config;
use super::connection::{Reader, Received, Writer};
use super::handoff::{ClaimOutcome, ClaimedState, SavedSession, SessionStore, check_compatible, token_sha256};
use super::lifetime::{detach, end_evicted, stopping};
use super::link::SessionLink;
use super::link::lock;
use super::listener::address_limit;
use super::registry::{Caps, ClaimError, Claimed, OpenedBy, random_hex};
use super::stepper::{Command, Restoring, SessionLabels};
use super::tap::TapEvent;

/// How long a refused connection's last messages may take to flush.
pub(crate) const FLUSH_TIMEOUT: Duration = Duration::from_secs(2);

/// Sends a refusal (an event, then a close with its code).
pub(crate) async fn refuse(app: &App, reader: &mut Reader, writer: &mut Writer, refusal: Event) {
    info!(code = refusal.code.as_str(), "refused: {}", loggable(&refusal.message));
    app.metrics.count_event(refusal.code);
    let code = refusal.code.close_code().unwrap_or(close::BAD_HELLO);
    let reason = refusal.message.clone();
    if writer.send(&ServerMessage::Event(refusal)).await.is_ok() && writer.close(code, &reason).await.is_ok() {
        reader.finish(FLUSH_TIMEOUT).await;
    }
}

/// The hello from `peer`: checks it and claims a new or resumed session; `None` when refused.
pub(crate) async fn admit(
    app: &Arc<App>,
    reader: &mut Reader,
    writer: &mut Writer,
    peer: IpAddr,
) -> Option<(Claimed, bool)> {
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
            Ok(Received::Violation { code, reason }) => {
                info!("closed before its hello: {reason}");
                if writer.close(code, &reason).await.is_ok() {
                    reader.finish(FLUSH_TIMEOUT).await;
                }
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
                ClientMessage::Move(_) => "move",
                ClientMessage::ClockEcho(_) => "clock_echo",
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
        Received::Heartbeat | Received::Closed(_) | Received::Violation { .. } => return None,
    };
    let grant = match check_hello(app, &hello, peer) {
        Ok(grant) => grant,
        Err(refusal) => {
            refuse(app, reader, writer, refusal).await;
            return None;
        }
    };
    let owner = match grant {
        Grant::Participant(label) => Some(label),
        Grant::Any => None,
    };
    // A participant token's hello without a label is its participant's.
    let participant = hello.participant.clone().or_else(|| owner.clone());
    let asked = hello.condition.unwrap_or_default();
    if hello.resume_token.is_none() && app.stepper.offer(asked).is_none() {
        let message = format!(
            "this server does not offer the `{asked}` condition (its joystick clips are not installed); it offers {}",
            app.stepper.offers.iter().map(|(c, _)| format!("`{c}`")).collect::<Vec<_>>().join(", ")
        );
        refuse(app, reader, writer, event(EventCode::BadHello, message, None)).await;
        return None;
    }
    if app.is_draining() {
        // A draining server takes no session, not even a resume: the client goes to another.
        let reason = "this server is draining; connect again to reach another";
        info!("refused: {reason}");
        if writer.close(close::MOVED, reason).await.is_ok() {
            reader.finish(FLUSH_TIMEOUT).await;
        }
        return None;
    }
    let claim = {
        let mut registry = lock(&app.registry);
        match &hello.resume_token {
            Some(token) => registry.resume(token, owner.as_deref()),
            None => registry.open(hello.mode, asked, session_caps(app, peer), owner.clone(), peer).map(|opened| {
                end_evicted(app, opened.evicted);
                opened.claimed
            }),
        }
    };
    let mut restored = None;
    let claim = match (claim, &hello.resume_token, &app.sessions) {
        (Err(ClaimError::UnknownToken), Some(token), Some(store)) => {
            match resume_saved(app, store, token, owner.clone(), peer).await {
                Ok(Some((claimed, pose))) => {
                    restored = Some(pose);
                    Ok(claimed)
                }
                Ok(None) => Err(ClaimError::UnknownToken),
                Err(refusal) => {
                    refuse(app, reader, writer, refusal).await;
                    return None;
                }
            }
        }
        (Ok(claimed), Some(_), Some(store)) => {
            // The store must know the fresh token before the client does.
            let (store, id, hash) = (Arc::clone(store), claimed.id.clone(), claimed.link.resume_sha256());
            match tokio::task::spawn_blocking(move || store.rotate_token(&id, &hash)).await {
                Ok(Ok(())) => {}
                Ok(Err(e)) => warn!("the session-state store did not take the new resume token: {e}"),
                Err(e) => warn!("the session-state store did not take the new resume token: {e}"),
            }
            Ok(claimed)
        }
        (other, _, _) => other,
    };
    let claimed = match claim {
        Ok(claimed) => claimed,
        Err(full @ (ClaimError::Full(_) | ClaimError::AddressFull { .. } | ClaimError::TokenFull { .. })) => {
            refuse(app, reader, writer, event(EventCode::ServerFull, full.message(), None)).await;
            return None;
        }
        Err(unknown @ ClaimError::UnknownToken) => {
            // Guessing resume tokens counts where tokens guard the server (without any, a client
            // coming back after its grace is no attacker, and there is nothing to guess).
            if app.config.requires_tokens() {
                app.failures.failed(peer, Instant::now());
            }
            refuse(app, reader, writer, event(EventCode::UnknownResumeToken, unknown.message(), None)).await;
            return None;
        }
    };
    tracing::Span::current().record("id", claimed.id.as_str());
    let pose = if let Some(pose) = restored {
        Some(pose)
    } else if claimed.resumed {
        let id = claimed.id.clone();
        let current = app.stepper.request(|reply| Command::Current { id, reply });
        tokio::select! {
            pose = current => pose.ok().flatten(),
            () = stopping(&mut shutdown) => None,
        }
    } else {
        let labels = SessionLabels {
            client: hello.client.clone(),
            participant: participant.clone(),
            session_label: hello.session_label.clone(),
            owner: owner.clone(),
        };
        let (id, link, mode, condition) =
            (claimed.id.clone(), Arc::clone(&claimed.link), claimed.mode, claimed.condition);
        let open = app.stepper.request(|reply| Command::Open { id, mode, condition, labels, link, reply });
        tokio::select! {
            pose = open => pose.ok(),
            () = stopping(&mut shutdown) => None,
        }
    };
    let Some(pose) = pose else {
        lock(&app.registry).remove(&claimed.id, claimed.epoch);
        warn!("the stepper is gone or the server is stopping; refusing the session");
        let _ = writer.close(1011, "the server cannot step sessions now").await;
        return None;
    };
    let info = app.stepper.offer(claimed.condition).unwrap_or(&app.stepper.info);
    let reply = ServerHello {
        protocol: PROTOCOL_VERSION,
        session_id: claimed.id.clone(),
        resume_token: claimed.resume_token.clone(),
        resumed: claimed.resumed,
        mode: claimed.mode,
        condition: claimed.condition,
        tick_hz: info.fps,
        model: info.model.clone(),
        skeleton: info.skeleton.clone(),
        limits: app.limits.clone(),
        last_input_seq: claimed.link.last_seq(),
        pose,
        stick_speeds_m_per_s: info.stick_speeds,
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
        condition = claimed.condition.as_str(),
        client = loggable(&hello.client),
        participant = loggable(participant.as_deref().unwrap_or("-")),
        label = loggable(hello.session_label.as_deref().unwrap_or("-")),
        "session {}",
        if claimed.resumed { "resumed" } else { "opened" }
    );
    Some((claimed, hello.clock_probes))
}

/// A session another server saved, claimed from the shared store with a fresh resume token and
/// made live here: the claimed session and its pose; `None` when no saved session has the token;
/// a refusal when one has but cannot continue here (another model, the server full).
async fn resume_saved(
    app: &Arc<App>,
    store: &Arc<dyn SessionStore>,
    token: &Secret,
    owner: Option<String>,
    peer: IpAddr,
) -> Result<Option<(Claimed, Pose)>, Event> {
    let room = lock(&app.registry).room_for_one(app.config.max_sessions);
    match room {
        Ok(evicted) => end_evicted(app, evicted),
        Err(full) => return Err(event(EventCode::ServerFull, full.message(), None)),
    }
    let fresh = Secret::new(random_hex(16));
    let (old_hash, new_hash) = (token_sha256(token), token_sha256(&fresh));
    let offers = app.stepper.offers.clone();
    let (store_for_claim, participant) = (Arc::clone(store), owner.clone());
    let lease_ms = super::handoff::lease_ms(app.config.state_save_ms);
    let outcome = tokio::task::spawn_blocking(move || {
        let check = |saved: &SavedSession, format: i32| check_compatible(saved, format, &offers);
        store_for_claim.claim(&old_hash, &new_hash, participant.as_deref(), lease_ms, &check)
    })
    .await
    .map_err(|e| e.to_string())
    .and_then(|r| r);
    let claimed = match outcome {
        Ok(ClaimOutcome::Claimed(claimed)) => claimed,
        Ok(ClaimOutcome::Unknown) => return Ok(None),
        Ok(ClaimOutcome::Incompatible(why)) => {
            warn!("a saved session cannot resume here: {why}");
            return Err(event(EventCode::UnknownResumeToken, format!("this session cannot resume here: {why}"), None));
        }
        Err(e) => {
            warn!("the session-state store failed: {e}");
            let message = format!("this session cannot be looked up in the shared session store now: {e}");
            return Err(event(EventCode::UnknownResumeToken, message, None));
        }
    };
    let ClaimedState { session, state, from_instance, saved_ms, recorded_steps, previous, lease_from_ms } = *claimed;
    // Ticks stay unique: the session goes on after its save, after every tick its previous server
    // can have stepped, and after its last recorded frame.
    let fps = app.stepper.offer(session.condition).map_or(app.stepper.info.fps, |i| i.fps);
    let after_previous = previous.continue_from(session.steps, fps);
    let steps = recorded_steps.map_or(after_previous, |r| after_previous.max(r + 1));
    let age_ms = i64::try_from(super::tap::now_ms()).unwrap_or(i64::MAX).saturating_sub(saved_ms);
    let detail = serde_json::json!({
        "from_instance": from_instance,
        "saved_steps": session.steps,
        "saved_age_ms": age_ms,
        "recorded_steps": recorded_steps,
        "previous": format!("{previous:?}"),
        "steps": steps,
    })
    .to_string();
    info!(
        session_id = session.session_id.as_str(),
        from = from_instance.as_str(),
        saved_steps = session.steps,
        age_ms,
        "restoring a saved session"
    );
    let (id, mode, condition) = (session.session_id.clone(), session.mode, session.condition);
    let link = Arc::new(SessionLink::new());
    link.lease.renew(lease_from_ms, lease_ms);
    let restoring = Box::new(Restoring { session, state, steps, detail });
    let reply = app.stepper.request(|reply| Command::Restore { restoring, link: Arc::clone(&link), reply }).await;
    let pose = match reply {
        Ok(Ok(pose)) => pose,
        Ok(Err(why)) => {
            warn!("a saved session cannot resume here: {why}");
            return Err(event(EventCode::UnknownResumeToken, format!("this session cannot resume here: {why}"), None));
        }
        Err(_) => return Err(event(EventCode::ServerFull, "the server is stopping", None)),
    };
    let adopted = lock(&app.registry).adopt(&id, mode, condition, OpenedBy { owner, ip: peer }, fresh, link);
    match adopted {
        Some(claimed) => Ok(Some((claimed, pose))),
        None => Err(event(EventCode::UnknownResumeToken, format!("session {id} is already live on this server"), None)),
    }
}

/// The session caps for a new session from `peer` (a loopback or proxy address is not limited
/// per address unless `address_limits_on_loopback`, as at accept).
fn session_caps(app: &App, peer: IpAddr) -> Caps {
    let per_address = if app.proxies.contains(peer) {
        usize::MAX
    } else {
        address_limit(peer, app.config.max_sessions_per_address, app.config.address_limits_on_loopback)
    };
    Caps { total: app.config.max_sessions, per_address, per_token: app.config.max_sessions_per_token }
}

/// Version and token; what the token allows. A wrong token counts against `peer` (a voided
/// participant link does not), and an address that spent its failed attempts is refused before
/// its token is looked at.
fn check_hello(app: &App, hello: &ClientHello, peer: IpAddr) -> Result<Grant, Event> {
    if hello.protocol == NOT_A_VERSION {
        return Err(event(
            EventCode::UnsupportedVersion,
            format!(
                "the hello's `protocol` is not a version number; this server speaks protocol version {PROTOCOL_VERSION}"
            ),
            None,
        ));
    }
    if hello.protocol != PROTOCOL_VERSION {
        return Err(event(
            EventCode::UnsupportedVersion,
            format!("this server speaks protocol version {PROTOCOL_VERSION}, the hello asked for {}", hello.protocol),
            None,
        ));
    }
    let now = Instant::now();
    if let Some(wait) = app.failures.blocked(peer, now) {
        let message = format!(
            "too many failed token attempts from this address ({} a minute at most); try again in {} s",
            app.config.max_failed_tokens_per_minute,
            wait.as_secs().max(1)
        );
        return Err(event(EventCode::BadToken, message, None));
    }
    app.tokens.grant(hello.token.as_ref(), hello.participant.as_deref()).map_err(|denied| {
        if denied.counts_as_failure() {
            app.failures.failed(peer, now);
        }
        event(EventCode::BadToken, denied.message(), None)
    })
}
