//! The offline tools behind the `dataset`, `eval` and `bench` subcommands, layered bottom-up
//! (a module uses only those above it in this list; a test checks it):
//!
//! - [`safetensors`]: a minimal writer for the safetensors tensor format.
//! - [`plot`]: small SVG plots.
//! - [`clips`]: finding BVH files, clip names, loading them, and the input TouchWalker-UI would
//!   send for a clip's frame.
//! - [`drive`]: the clip-rollout driver: the runtime stepped over many clips at once.
//! - [`eval`]: autoregressive evaluation with the paper's metrics, tables, JSON, plots, `--record`.
//! - [`traces`]: `eval --traces`: touch traces through TouchWalker-UI and the runtime; does the
//!   avatar go where the fingers say, and stand when they stop.
//! - [`rollout`]: samples from a model's own rollout, for training against drift.
//! - [`dataset`]: `dataset build` — BVH clips to training tensors plus the typed manifest.
//! - [`bench`](mod@bench): the step benchmark (µs per session-frame).

pub mod bench;
pub mod clips;
pub mod dataset;
pub mod drive;
pub mod eval;
pub mod plot;
pub mod rollout;
pub mod safetensors;
pub mod traces;

#[cfg(test)]
mod tests {
    /// The layer order of the list above: a module may use only modules before it.
    const LAYERS: [&str; 9] =
        ["safetensors", "plot", "clips", "drive", "eval", "traces", "rollout", "dataset", "bench"];

    /// The tool modules `source` refers to (`super::x`, `crate::tools::x`, `tools::x`).
    fn uses(source: &str) -> Vec<&'static str> {
        LAYERS
            .into_iter()
            .filter(|m| {
                [format!("super::{m}"), format!("tools::{m}")].iter().any(|pattern| {
                    source.match_indices(pattern.as_str()).any(|(at, _)| {
                        let next = source[at + pattern.len()..].chars().next();
                        !next.is_some_and(|c| c.is_alphanumeric() || c == '_')
                    })
                })
            })
            .collect()
    }

    #[test]
    fn each_tool_uses_only_the_layers_below_it_never_serve_and_the_runtime_never_a_tool() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/tools");
        for (rank, module) in LAYERS.iter().enumerate() {
            let source = std::fs::read_to_string(dir.join(format!("{module}.rs"))).expect("a tool module");
            let code = source.split("#[cfg(test)]").next().unwrap_or("");
            for used in uses(code) {
                let used_rank = LAYERS.iter().position(|m| *m == used).expect("a layer");
                assert!(used_rank < rank, "tools::{module} uses tools::{used}, which is not below it");
            }
            assert!(!code.contains("crate::serve"), "tools::{module} uses the server (crate::serve)");
        }
        // The runtime under the tools knows nothing of them.
        let runtime = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/runtime");
        for entry in std::fs::read_dir(runtime).expect("the runtime folder") {
            let path = entry.expect("a runtime file").path();
            let source = std::fs::read_to_string(&path).expect("a runtime module");
            assert!(!source.contains("crate::tools"), "{} uses the tools", path.display());
        }
        // The layer check sees real references.
        assert_eq!(uses("use super::clips::clip_input;\nuse crate::tools::drive::History;"), ["clips", "drive"]);
        assert!(uses("use super::clips_extra;").is_empty());
    }
}
