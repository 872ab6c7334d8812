//! The TouchWalker motion server and its tools.
//!
//! # Layout
//! - [`eval`]: autoregressive evaluation with the paper's metrics, tables, JSON and plots.
//! - [`bench`]: the step benchmark (µs per session-frame).
//! - [`plot`]: small SVG plots.
//! - [`rollout`]: samples from a model's own rollout, for training against drift.
//! - [`dataset`]: `dataset build` — BVH clips to MotionNet training tensors plus a manifest.
//! - [`safetensors`]: a minimal writer for the safetensors tensor format.
//! - [`runtime`]: MotionNet over ort and the batched autoregressive step.
//! - [`record`]: study recording — the recorder thread, its SQLite and PostgreSQL stores, and
//!   the `recordings` (list, export, bench) and `replay` tools.
//! - [`serve`]: `serve` — the motion server: WebSocket sessions, the batched 30 Hz stepper,
//!   limits, resume, health and metrics.

pub mod bench;
pub mod dataset;
pub mod eval;
pub mod plot;
pub mod record;
pub mod rollout;
pub mod runtime;
pub mod safetensors;
pub mod serve;
