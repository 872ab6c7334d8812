//! The thin TouchWalker client: TouchWalker-UI (touch region -> avatar-local stance feet, facing
//! joystick), the protocol client, terrain-aware leg IK and the finger-walking bot. It builds on
//! [`touchwalker_motion`] and [`touchwalker_proto`] and, but for [`native`], compiles to wasm.
//!
//! # Layout
//! - [`input`]: [`FeetInput`], one frame of finger input in the avatar's frame.
//! - [`ui`]: TouchWalker-UI: touch region <-> ground mapping, foot assignment, facing joystick.
//! - [`pose`]: the announced skeleton checked, wire poses decoded, FK and interpolation.
//! - [`terrain`]: heightfield terrain (flat, slopes, steps, pits, a demo course).
//! - [`gait`]: synthesized finger walking (walk, run, side, back, turn, mixed) as touch snapshots.
//! - [`legs`]: the pose fitted to the terrain: root offset from the contacting foot, two-joint leg IK.
//! - [`trace`]: recorded touch traces (JSON Lines, `docs/touch-trace.md`): parse, sample, write.
//! - [`protocol`]: the protocol client without I/O (hello, inputs, resume, latency).
//! - [`stick`]: the joystick condition's movement stick: deflection <-> asked velocity.
//! - [`timing`]: when a realtime client sends its inputs (an interval, random moments, just in time).
//! - [`task`]: the study tasks: scene files, stage rules and metrics, the bots' planner.
//! - [`native`] (not on wasm): the WebSocket transport, the bot and its report.

pub mod gait;
pub mod input;
pub mod legs;
#[cfg(not(target_arch = "wasm32"))]
pub mod native;
pub mod pose;
pub mod protocol;
pub mod stick;
pub mod task;
pub mod terrain;
pub mod timing;
pub mod trace;
pub mod ui;

pub use input::FeetInput;
pub use touchwalker_motion as motion;
pub use touchwalker_proto as proto;
