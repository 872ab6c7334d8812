//! The study's tasks (`docs/tasks.md`): the scene files, the rules that judge each stage and the
//! planner the bots play with. Shared by the browser (wasm) and the native bot.
//!
//! # Layout
//! - [`scene`]: the scene format: parse, check (errors name the file and field), query.
//! - [`stage`]: one stage's rules and metrics: a state machine over observations of the avatar.
//! - [`feet`]: observations from poses: the feet after leg IK on the scene's heights.
//! - [`planner`]: a scene turned into a route and footholds, and the fingers or stick that follow it.

pub mod feet;
pub mod planner;
pub mod scene;
pub mod stage;

pub use scene::{Scene, SceneError, Surface, TaskList};
pub use stage::{Observation, StageMetrics, StagePhase, StageRunner, TaskAction};
