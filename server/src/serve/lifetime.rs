//! What happens to a session when its connection goes: it is detached and waits out its resume
//! grace (a timer that also ends at shutdown), then ends in the stepper unless another connection
//! resumed it, or unless a new session evicted it first (the server or its cap was full).

use std::sync::Arc;

use tokio::sync::watch;
use tracing::info;

use super::App;
use super::config::Config;
use super::link::lock;
use super::registry::{Claimed, Evicted};
use super::stepper::Command;

/// Completes once the server is shutting down.
pub(crate) async fn stopping(shutdown: &mut watch::Receiver<bool>) {
    let _ = shutdown.wait_for(|stopping| *stopping).await;
}

/// Marks the session's connection gone and starts its grace timer (unless another connection
/// has resumed it meanwhile).
pub(crate) fn detach(app: &Arc<App>, claimed: &Claimed) {
    let Some(detached_ms) = lock(&app.registry).detach(&claimed.id, claimed.epoch) else {
        return;
    };
    let grace = Config::secs(app.config.resume_grace_secs);
    let (app, id, epoch) = (Arc::clone(app), claimed.id.clone(), claimed.epoch);
    tokio::spawn(async move {
        let mut shutdown = app.shutdown.clone();
        tokio::select! {
            () = tokio::time::sleep(grace) => {}
            // The stepper ends every session at shutdown.
            () = stopping(&mut shutdown) => return,
        }
        if lock(&app.registry).expire(&id, epoch) {
            info!(session_id = id.as_str(), "resume grace expired; session ended");
            // It ended when its connection went: the grace it waited is no part of it.
            let reason = "resume grace expired".into();
            let close = app.stepper.send(Command::Close { id, reason, ended_ms: Some(detached_ms) });
            tokio::select! {
                _ = close => {}
                () = stopping(&mut shutdown) => {}
            }
        }
    });
}

/// Ends sessions the registry evicted to make room for a new one (each was detached: it ended
/// when its connection went).
pub(crate) fn end_evicted(app: &Arc<App>, evicted: Vec<Evicted>) {
    for Evicted { id, detached_ms } in evicted {
        info!(session_id = id.as_str(), "detached session evicted: a new session needed its place");
        let app = Arc::clone(app);
        tokio::spawn(async move {
            let mut shutdown = app.shutdown.clone();
            let reason = "evicted while detached: a new session needed its place".to_owned();
            tokio::select! {
                _ = app.stepper.send(Command::Close { id, reason, ended_ms: Some(detached_ms) }) => {}
                () = stopping(&mut shutdown) => {}
            }
        });
    }
}
