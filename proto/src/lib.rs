//! TouchWalker's wire protocol between tablets and the motion server: versioned messages and
//! their encodings, no I/O. The message set lands with the server (see the open protocol issue);
//! so far this crate fixes the version number every message will carry.

/// The protocol version a client states in its hello; the server refuses any other.
pub const PROTOCOL_VERSION: u32 = 1;
