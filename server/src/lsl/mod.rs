//! Lab Streaming Layer (`docs/lsl.md`): every live session as LSL streams on LSL's clock beside
//! the lab's other devices, through liblsl loaded at run time ([`touchwalker_lsl`]).
//!
//! # Layout
//! - [`layout`]: the streams' channels, samples and XML descriptions (the XDF export's too).
//! - [`outlets`]: the tap observer that publishes sessions' poses, inputs and the markers.
//! - this file: finding and loading liblsl once per process with the discovery configured.

pub mod layout;
pub mod outlets;

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use touchwalker_lsl::{Discovery, Library};

use crate::serve::Config;

/// The library's name in `.lsl/lib/`.
pub const LIBRARY_NAME: &str = "liblsl.so";

/// Where liblsl is looked for: `lsl_lib` (or `TOUCHWALKER_LSL_LIB`), else `.lsl/lib/liblsl.so`
/// in the working directory or above the executable (where the set-up puts it).
pub fn library_candidates(explicit: Option<&Path>) -> Vec<PathBuf> {
    if let Some(path) = explicit {
        return vec![path.to_path_buf()];
    }
    let mut roots: Vec<PathBuf> = std::env::current_dir().into_iter().collect();
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).map(Path::to_path_buf));
    }
    let mut candidates: Vec<PathBuf> = Vec::new();
    for root in roots {
        let candidate = root.join(".lsl/lib").join(LIBRARY_NAME);
        if !candidates.contains(&candidate) {
            candidates.push(candidate);
        }
    }
    candidates
}

/// The discovery configuration: `lsl_config`, else the file `LSLAPICFG` names (liblsl's own
/// variable), else this machine only.
pub fn discovery(config: &Config) -> Discovery {
    if let Some(path) = &config.lsl_config {
        return Discovery::File(path.clone());
    }
    match std::env::var_os("LSLAPICFG") {
        Some(path) if !path.is_empty() => Discovery::File(PathBuf::from(path)),
        _ => Discovery::MachineOnly,
    }
}

/// The process's one liblsl (it reads its configuration once), or why it could not load.
static LIBRARY: OnceLock<Result<Arc<Library>, String>> = OnceLock::new();

/// Loads liblsl for `config` (once per process; later calls get the first one, or its error).
pub fn load(config: &Config) -> anyhow::Result<Arc<Library>> {
    let loaded = LIBRARY.get_or_init(|| {
        let candidates = library_candidates(config.lsl_lib.as_deref());
        let Some(path) = candidates.iter().find(|p| p.is_file()) else {
            let looked = candidates.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ");
            return Err(format!(
                "lsl is on but liblsl was not found (looked in {looked}): run scripts/setup.sh, which copies it \
                 from the pylsl wheel to .lsl/lib/, or set lsl_lib / TOUCHWALKER_LSL_LIB"
            ));
        };
        Library::load(path, discovery(config)).map(Arc::new).map_err(|e| e.to_string())
    });
    loaded.clone().map_err(|message| anyhow::anyhow!(message))
}

/// The name the marker stream's source id carries: `instance`, else the host name.
pub fn instance_name(config: &Config) -> String {
    if !config.instance.is_empty() {
        return config.instance.clone();
    }
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_owned())
        .ok()
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".into())
}

/// With `lsl` on: liblsl loaded and the publisher with its marker stream open, for the tap whose
/// ends share `shared`; a missing library is an error saying where it was looked for.
pub fn start(config: &Config, shared: Arc<crate::serve::tap::TapShared>) -> anyhow::Result<outlets::Publisher> {
    let library = load(config)?;
    let instance = instance_name(config);
    let publisher = outlets::Publisher::start(Arc::clone(&library), shared, &instance)?;
    tracing::info!(
        liblsl = library.version().as_str(),
        discovery = ?library.discovery(),
        markers = outlets::markers_source_id(&instance).as_str(),
        "publishing every session as LSL streams"
    );
    Ok(publisher)
}
