//! The whole service the `serve` command runs: the motion server ([`crate::serve`]) with the
//! recorder ([`crate::record`]) on its tap, when `cluster` names one the shared session-state
//! store ([`crate::cluster`]), and with a study file the study ([`crate::study`]: its
//! participants' tokens, its dashboard and API), with `lsl` on the LSL outlets ([`crate::lsl`])
//! on the same tap, until SIGINT or SIGTERM (or a finished drain).

use std::sync::Arc;

use tokio::net::TcpListener;
use tracing::info;

use crate::serve::tap::{TapClock, TapObservers};
use crate::serve::{self, Config, Extensions, Hooks, ParticipantBook, Tap, TapObserver};
use crate::study::Study;

/// Binds the configured address and serves until SIGINT or SIGTERM, recording every session
/// (`config.record`); after the last client's bye the recorder writes everything queued.
pub async fn serve_recorded(config: Config) -> anyhow::Result<()> {
    let listener = TcpListener::bind(config.listen)
        .await
        .map_err(|e| anyhow::anyhow!("cannot listen on {}: {e}", config.listen))?;
    serve_on(listener, config, serve::shutdown_signal()).await
}

/// [`serve_recorded`] on a bound listener until `shutdown` (for tests).
pub async fn serve_on(
    listener: TcpListener,
    config: Config,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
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
    let mut study_handle = None;
    let mut observers: Vec<Arc<dyn TapObserver>> = Vec::new();
    let mut hooks = Hooks { tap: recorder.as_ref().map(crate::record::Recorder::tap) };
    let mut lsl_publisher = None;
    if config.lsl {
        // Without a recording the outlets still need the tap: one whose queue nobody drains.
        let tap = hooks.tap.get_or_insert_with(|| Tap::channel(1).0).clone();
        let publisher = Arc::new(crate::lsl::start(&config, tap.shared())?);
        let _ = tap.shared().clock.set(Arc::clone(&publisher) as Arc<dyn TapClock>);
        lsl_publisher = Some(Arc::clone(&publisher));
        observers.push(publisher);
    }
    let mut extensions =
        Extensions { sessions: cluster.clone().map(|c| c as Arc<dyn serve::SessionStore>), ..Extensions::default() };
    if let Some(path) = config.study.clone() {
        let (Some(_), Some(target)) = (&hooks.tap, crate::record::target_of(&config)) else {
            anyhow::bail!("a study ({}) needs recording on: its answers and steps go to the recording", path.display());
        };
        let scenes = config.scenes_dir.clone();
        let study = Arc::new(tokio::task::spawn_blocking(move || Study::open(&path, &scenes, &target)).await??);
        observers.push(Arc::clone(&study.live) as Arc<dyn TapObserver>);
        if let Some(publisher) = &lsl_publisher {
            let _ = study.step_observer.set(Arc::new(StepMarkers(Arc::clone(publisher))));
        }
        info!(
            study = study.file.id.as_str(),
            participants = study.participants().len(),
            "study loaded: dashboard at /study/"
        );
        study_handle = Some(Arc::clone(&study));
        extensions.participants = Some(Arc::clone(&study) as Arc<dyn ParticipantBook>);
        extensions.routes = Some(Arc::new(move |gate| crate::study::api::routes(Arc::clone(&study), gate)));
    }
    if let Some(tap) = &hooks.tap {
        let _ = match observers.len() {
            0 => Ok(()),
            1 => tap.shared().observer.set(observers.remove(0)),
            _ => tap.shared().observer.set(Arc::new(TapObservers(observers))),
        };
    }
    // On shutdown the dashboard's open streams end, so the server need not wait for them.
    let shutdown = async move {
        shutdown.await;
        if let Some(study) = study_handle {
            study.close();
        }
    };
    let served = serve::run_extended(listener, config, hooks, extensions, shutdown).await;
    if let Some(cluster) = cluster {
        tokio::task::spawn_blocking(move || cluster.finish()).await?;
    }
    if let Some(recorder) = recorder {
        let summary = tokio::task::spawn_blocking(move || recorder.finish()).await?;
        info!(frames = summary.frames_written, lost = summary.frames_lost, "recording complete");
    }
    served
}

/// The study's step starts and ends as markers on the LSL marker stream (docs/lsl.md).
struct StepMarkers(Arc<crate::lsl::outlets::Publisher>);

impl crate::study::StepObserver for StepMarkers {
    fn step_changed(&self, change: &crate::study::StepChange) {
        let step = &change.step;
        let at_ms = if change.event == "study_step_start" { step.started_ms } else { step.ended_ms };
        let fields = serde_json::json!({
            "step_index": step.step_index,
            "kind": step.kind,
            "condition": step.condition,
            "ref": step.reference,
            "order": change.order,
            "server_time_ms": at_ms,
        });
        self.0.study_step(change.event, &step.participant, fields);
    }
}

/// This machine's name (the container's, under Docker), for the instance's default name.
fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_owned())
        .ok()
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".into())
}
