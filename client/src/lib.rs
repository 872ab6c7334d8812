//! The thin TouchWalker client: TouchWalker-UI (touch region -> avatar-local stance feet, facing
//! joystick), the protocol client, terrain-aware leg IK and the finger-walking bot. It builds on
//! [`touchwalker_motion`] and [`touchwalker_proto`]; its parts land with the client-core issue.

pub use touchwalker_motion as motion;
pub use touchwalker_proto as proto;
