//! The parts of the client that need an operating system (not built for wasm): the WebSocket
//! transport and the finger-walking bot.
//!
//! - [`connection`]: one WebSocket carrying a [`crate::protocol::ProtocolClient`]'s frames.
//! - [`bot`]: `n` concurrent scripted sessions and their latency report.
//! - [`server_metrics`]: the server's tick figures from `GET /metrics`.

pub mod bot;
pub mod connection;
pub mod server_metrics;

pub use connection::{Connection, ConnectionError};
