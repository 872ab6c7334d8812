//! The whole service the `serve` command runs: the motion server ([`crate::serve`]) with the
//! recorder ([`crate::record`]) on its tap and, when `cluster` names one, the shared
//! session-state store ([`crate::cluster`]), until SIGINT or SIGTERM (or a finished drain).

use std::sync::Arc;

use tokio::net::TcpListener;
use tracing::info;

use crate::serve::{self, Config, Hooks};

/// Binds the configured address and serves until SIGINT or SIGTERM, recording every session
/// (`config.record`); after the last client's bye the recorder writes everything queued.
pub async fn serve_recorded(config: Config) -> anyhow::Result<()> {
    let listener = TcpListener::bind(config.listen)
        .await
        .map_err(|e| anyhow::anyhow!("cannot listen on {}: {e}", config.listen))?;
    let for_recorder = config.clone();
    let recorder = tokio::task::spawn_blocking(move || crate::record::start(&for_recorder)).await??;
    let cluster = if config.cluster == "off" {
        None
    } else {
        let identity = crate::cluster::Identity {
            instance_id: if config.instance.is_empty() {
                // The bound port (a `:0` listen gets its own).
                format!("{}:{}", host_name(), listener.local_addr().map_or(config.listen.port(), |a| a.port()))
            } else {
                config.instance.clone()
            },
            address: listener.local_addr().map(|a| a.to_string()).unwrap_or_default(),
            host: host_name(),
        };
        let (url, grace_ms) = (config.cluster.clone(), (f64::from(config.resume_grace_secs) * 1e3) as i64);
        let store =
            tokio::task::spawn_blocking(move || crate::cluster::ClusterStore::start(&url, identity, grace_ms)).await?;
        Some(Arc::new(store.map_err(|e| anyhow::anyhow!("{e}"))?))
    };
    let hooks = Hooks { tap: recorder.as_ref().map(crate::record::Recorder::tap) };
    let sessions = cluster.clone().map(|c| c as Arc<dyn serve::SessionStore>);
    let served = serve::run_clustered(listener, config, hooks, sessions, serve::shutdown_signal()).await;
    if let Some(cluster) = cluster {
        tokio::task::spawn_blocking(move || cluster.finish()).await?;
    }
    if let Some(recorder) = recorder {
        let summary = tokio::task::spawn_blocking(move || recorder.finish()).await?;
        info!(frames = summary.frames_written, lost = summary.frames_lost, "recording complete");
    }
    served
}

/// This machine's name (the container's, under Docker), for the instance's default name.
fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_owned())
        .ok()
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".into())
}
