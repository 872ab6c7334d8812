//! The parts of the client that need an operating system (not built for wasm): the WebSocket
//! transport and the finger-walking bot.
//!
//! - [`connection`]: one WebSocket carrying a [`crate::protocol::ProtocolClient`]'s frames.
//! - [`server_metrics`]: the server's tick figures from `GET /metrics`.

pub mod connection;
pub mod server_metrics;

pub use connection::{Connection, ConnectionError};
