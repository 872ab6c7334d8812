//! TouchWalker's wire protocol between tablets and the motion server: versioned messages and
//! their two encodings, no I/O. `docs/protocol.md` is the prose description of the same thing.
//!
//! # Layout
//! - [`messages`]: every message a client or the server sends, plus the stable event and close
//!   codes.
//! - [`codec`]: the encodings (JSON text frames, MessagePack binary frames), chosen by WebSocket
//!   subprotocol, and turning messages into frames and back.
//! - [`stage_end`]: the `task:stage_end` mark's data (a study stage's metrics), typed for the
//!   client, the server and the Python analysis.
//! - `finite`: a mark's data read with every number finite (MessagePack's NaN refused, not nulled).

pub mod codec;
mod finite;
pub mod messages;
pub mod stage_end;

pub use codec::{CodecError, Encoding, WireFrame, decode, encode, encode_server_message};
pub use messages::*;
pub use stage_end::{STAGE_END_LABEL, StageEnd, StageMetrics};

/// The protocol version a client states in its hello; the server refuses any other.
pub const PROTOCOL_VERSION: u32 = 1;
