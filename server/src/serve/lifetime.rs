//! What happens to a session when its connection goes: it is detached and waits out its resume
//! grace (a timer that also ends at shutdown), then ends in the stepper unless another connection
//! resumed it.

use std::sync::Arc;

use tokio::sync::watch;
use tracing::info;

use super::App;
use super::config::Config;
use super::link::lock;
use super::registry::Claimed;
use super::stepper::Command;

/// Completes once the server is shutting down.
pub(crate) async fn stopping(shutdown: &mut watch::Receiver<bool>) {
    let _ = shutdown.wait_for(|stopping| *stopping).await;
}

/// Marks the session's connection gone and starts its grace timer (unless another connection
/// has resumed it meanwhile).
pub(crate) fn detach(app: &Arc<App>, claimed: &Claimed) {
    if !lock(&app.registry).detach(&claimed.id, claimed.epoch) {
        return;
    }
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
            let close = app.stepper.send(Command::Close { id, reason: "resume grace expired".into() });
            tokio::select! {
                _ = close => {}
                () = stopping(&mut shutdown) => {}
            }
        }
    });
}
