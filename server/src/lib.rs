//! The TouchWalker motion server and its tools.
//!
//! # Layout
//! - [`basics`]: the wall clock, random ids and tokens, and poisoned-lock recovery, for every layer.
//! - [`runtime`]: MotionNet over ort and the batched autoregressive step.
//! - [`lsl`]: Lab Streaming Layer — every live session as LSL streams (pose, input, markers)
//!   on LSL's clock, through liblsl loaded at run time; the streams' layouts.
//! - [`record`]: study recording — the recorder thread, its SQLite and PostgreSQL stores, and
//!   the `recordings` (list, export, bench) and `replay` tools.
//! - [`serve`]: `serve` — the motion server: WebSocket sessions, the batched 30 Hz stepper,
//!   limits, resume, health and metrics, and the study conditions' motion sources (MotionNet and
//!   the virtual-joystick `baseline`).
//! - [`cluster`]: scale-out — the PostgreSQL store instances behind one proxy share for live
//!   sessions' motion states and their own registrations (serve's `SessionStore`).
//! - [`study`]: a study run on the server (`serve --study`): the study file, participants and
//!   their tokens, steps and answers (written through the recording's store), the
//!   experimenter's dashboard API and the live view of every session.
//! - [`serve_command`]: the whole service the `serve` command runs: the server with its recorder,
//!   cluster store and study.
//! - [`tools`]: the offline tools on top of the runtime, bottom-up: `clips` (BVH files, clip
//!   names, loading, a clip frame's UI input), `drive` (the runtime stepped over clips), `eval`
//!   (the paper's metrics; the figures themselves are [`touchwalker_motion::quality`]),
//!   `rollout` (samples from a model's own rollout), `dataset` (`dataset build` in stages, the
//!   manifest typed by [`touchwalker_motion::contract`]), `bench`, and `plot` / `safetensors`
//!   (writers).

pub mod basics;
pub mod cluster;
pub mod lsl;
pub mod record;
pub mod runtime;
pub mod serve;
pub mod serve_command;
pub mod study;
pub mod tools;

#[cfg(test)]
mod layers {
    //! The top-level modules form layers, bottom-up: `basics`, `runtime`, `tools`, `serve`, `lsl`, `record`,
    //! `cluster`, `study`, `serve_command`; a module uses only those below it.

    use std::path::Path;

    const LAYERS: &[&str] =
        &["basics", "runtime", "tools", "serve", "lsl", "record", "cluster", "study", "serve_command"];

    fn sources(dir: &Path, out: &mut Vec<(String, String)>) {
        for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let path = entry.path();
            if path.is_dir() {
                sources(&path, out);
            } else if path.extension().is_some_and(|e| e == "rs") {
                out.push((path.display().to_string(), std::fs::read_to_string(&path).unwrap_or_default()));
            }
        }
    }

    #[test]
    fn no_top_level_module_uses_one_above_it() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
        for (level, layer) in LAYERS.iter().enumerate() {
            let mut files = Vec::new();
            let dir = root.join(layer);
            if dir.is_dir() {
                sources(&dir, &mut files);
            } else {
                let file = root.join(format!("{layer}.rs"));
                files.push((file.display().to_string(), std::fs::read_to_string(&file).unwrap_or_default()));
            }
            for (path, text) in files {
                // Code only: not comments, not inside string literals.
                let code = text.lines().map(str::trim).filter(|l| !l.starts_with("//"));
                for line in code {
                    for above in &LAYERS[level + 1..] {
                        let needle = format!("crate::{above}");
                        let Some(at) = line.find(&needle) else { continue };
                        let in_string = line[..at].matches('"').count() % 2 == 1;
                        assert!(in_string, "{path} ({layer}) uses `{needle}`, a layer above it: {line}");
                    }
                }
            }
        }
    }
}
