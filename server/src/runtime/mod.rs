//! The MotionNet runtime every session runs through: the ONNX model over ort ([`model`]) and the
//! batched, autoregressive stepping of motion states ([`engine`]); a scripted walk for tests
//! and benchmarks ([`synthetic`]).

pub mod engine;
pub mod model;
pub mod synthetic;

pub use engine::{Engine, EngineOptions, MotionState, PoseFrame, Relocation, StepError, StepInput, StepTimings};
pub use model::{Model, ModelError, resolve_ort_library};
