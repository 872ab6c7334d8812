//! The whole service the `serve` command runs: the motion server ([`crate::serve`]) with the
//! recorder ([`crate::record`]) on its tap, until SIGINT or SIGTERM.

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
    let hooks = Hooks { tap: recorder.as_ref().map(crate::record::Recorder::tap) };
    let served = serve::run(listener, config, hooks, serve::shutdown_signal()).await;
    if let Some(recorder) = recorder {
        let summary = tokio::task::spawn_blocking(move || recorder.finish()).await?;
        info!(frames = summary.frames_written, lost = summary.frames_lost, "recording complete");
    }
    served
}
