//! The TouchWalker motion server and its tools.
//!
//! # Layout
//! - [`runtime`]: MotionNet over ort and the batched autoregressive step.
//! - [`record`]: study recording — the recorder thread, its SQLite and PostgreSQL stores, and
//!   the `recordings` (list, export, bench) and `replay` tools.
//! - [`baseline`]: the virtual-joystick comparison condition: its clip file (`baseline build`)
//!   and the clip-playing blend space that steps joystick sessions.
//! - [`serve`]: `serve` — the motion server: WebSocket sessions, the batched 30 Hz stepper,
//!   limits, resume, health and metrics.
//! - [`tools`]: the offline tools on top of the runtime, bottom-up: `clips` (BVH files, clip
//!   names, loading, a clip frame's UI input), `drive` (the runtime stepped over clips), `eval`
//!   (the paper's metrics; the figures themselves are [`touchwalker_motion::quality`]),
//!   `rollout` (samples from a model's own rollout), `dataset` (`dataset build` in stages, the
//!   manifest typed by [`touchwalker_motion::contract`]), `bench`, and `plot` / `safetensors`
//!   (writers).

pub mod baseline;
pub mod record;
pub mod runtime;
pub mod serve;
pub mod tools;
