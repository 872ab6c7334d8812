//! Study recording: every session on disk (`docs/recording.md`). The recorder consumes the
//! serve tap on its own thread and writes it, batch by batch, through one storage trait to
//! SQLite (the default, `recording.db`) or PostgreSQL; the tools list, export and replay what
//! it wrote.
//!
//! # Layout
//! - [`schema`]: the versioned schema (migrations) and the SQL both backends run.
//! - [`rows`]: what a recording holds as plain rows, and frames ↔ poses and step inputs.
//! - [`store`]: the [`Store`] trait, [`Target`] (file or URL), migrating.
//! - [`sqlite`], [`postgres`]: the two backends.
//! - [`recorder`]: the thread that drains the tap in batched transactions and counts losses.
//! - [`csv`]: CSV tables, each column defined once (name and field), quoted where needed.
//! - [`export`]: BVH, CSV and JSON Lines touch traces of a session; [`xdf`]: XDF (`docs/lsl.md`).
//! - [`replay`]: re-running recorded step inputs through a model and comparing poses.
//! - [`recorder_bench`]: the recorder benchmark (`recordings bench`).
//! - [`cli`]: the `recordings` and `replay` command lines.

pub mod cli;
pub mod csv;
pub mod export;
pub mod postgres;
pub mod recorder;
pub mod recorder_bench;
pub mod replay;
pub mod rows;
pub mod schema;
pub mod sqlite;
pub mod store;
pub mod xdf;

use std::time::Duration;

pub use recorder::{Recorder, RecorderSummary};
pub use store::{SessionFilter, Store, StoreError, Target};

use crate::serve::Config;
use rows::RunRow;

/// The clock recordings use: ms since the Unix epoch, as the stores' BIGINT columns hold it.
pub fn now_ms() -> i64 {
    i64::try_from(crate::basics::now_ms()).unwrap_or(i64::MAX)
}

/// This machine's name.
pub fn host_name() -> String {
    std::fs::read_to_string("/etc/hostname")
        .ok()
        .map(|s| s.trim().to_owned())
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "unknown".into())
}

/// Where `config` records, `None` for `off` (or empty).
pub fn target_of(config: &Config) -> Option<Target> {
    let value = config.record.trim();
    (!(value.is_empty() || value.eq_ignore_ascii_case("off"))).then(|| Target::parse(value))
}

/// The run row for a server with `config`.
pub fn run_row(config: &Config) -> RunRow {
    let settings = serde_json::json!({
        "model": config.model.display().to_string(),
        "smoothing_beta": config.smoothing_beta,
        "threads": config.threads,
        "max_foot_distance_m": config.max_foot_distance_m,
        "max_sessions": config.max_sessions,
        "record_batch_ms": config.record_batch_ms,
        "record_queue": config.record_queue,
    });
    RunRow {
        run_id: crate::basics::random_hex(8),
        started_ms: now_ms(),
        host: host_name(),
        pid: i64::from(std::process::id()),
        server_version: env!("CARGO_PKG_VERSION").into(),
        smoothing_beta: config.smoothing_beta,
        config_json: settings.to_string(),
    }
}

/// Opens `config`'s recording and starts the recorder (`None` when recording is off). A
/// recording that cannot be opened is an error naming it: the server does not start without
/// the recording it was asked for.
pub fn start(config: &Config) -> anyhow::Result<Option<Recorder>> {
    let Some(target) = target_of(config) else {
        return Ok(None);
    };
    let store = target
        .open()
        .map_err(|e| anyhow::anyhow!("cannot open the recording {}: {e} (or serve --no-record)", target.describe()))?;
    let recorder =
        Recorder::start(store, run_row(config), Duration::from_millis(config.record_batch_ms), config.record_queue)?;
    tracing::info!(recording = target.describe().as_str(), "recording every session");
    Ok(Some(recorder))
}
