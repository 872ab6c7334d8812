//! The parts of the client that need an operating system (not built for wasm): the WebSocket
//! transport and the finger-walking bot.
//!
//! - [`connection`]: one WebSocket carrying a [`crate::protocol::ProtocolClient`]'s frames.
//! - [`bot`]: `n` concurrent scripted sessions and their latency report.
//! - [`floor`]: this machine's floor for one WebSocket frame in and one out per session.
//! - [`server_metrics`]: the server's tick figures from `GET /metrics`.
//! - [`task_bot`]: the bot that plays the study's tasks and reports their metrics.

pub mod bot;
pub mod connection;
pub mod floor;
pub mod server_metrics;
pub mod task_bot;

pub use connection::{Connection, ConnectionError};
