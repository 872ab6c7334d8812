//! The thin TouchWalker client: TouchWalker-UI (touch region -> avatar-local stance feet, facing
//! joystick), the protocol client, terrain-aware leg IK and the finger-walking bot. It builds on
//! [`touchwalker_motion`] and [`touchwalker_proto`] and, but for [`native`], compiles to wasm.
//!
//! # Layout
//! - [`input`]: [`FeetInput`], one frame of finger input in the avatar's frame.

pub mod input;

pub use input::FeetInput;
pub use touchwalker_motion as motion;
pub use touchwalker_proto as proto;
