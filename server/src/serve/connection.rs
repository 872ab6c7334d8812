//! The one type that owns a WebSocket and its codec: [`Connection`] turns frames into
//! [`ClientMessage`]s and [`ServerMessage`]s into frames, enforces the message size limit and
//! reports heartbeats. Session logic sees only `proto` types and [`Received`].

use axum::extract::ws::{CloseFrame, Message, WebSocket};
use futures_util::stream::{SplitSink, SplitStream};
use futures_util::{SinkExt, StreamExt};
use touchwalker_proto::{ClientMessage, Encoding, Event, EventCode, ServerMessage, WireFrame, close};

/// What reading the socket produced.
#[derive(Debug)]
pub(crate) enum Received {
    /// A decoded message.
    Message(ClientMessage),
    /// A frame that is not a message we can take (too large, undecodable); the connection
    /// stays open.
    Refused(Event),
    /// A ping or pong: the peer is alive.
    Heartbeat,
    /// A frame the transport cannot take (beyond the hard size limit, or a text frame that is not
    /// UTF-8): the connection must close with `code`.
    Violation {
        /// The WebSocket close code (1009, 1007).
        code: u16,
        /// What was wrong.
        reason: String,
    },
    /// The connection ended (close frame, error or EOF), with a description for logs.
    Closed(String),
}

/// A WebSocket with its encoding and limits.
pub(crate) struct Connection {
    socket: WebSocket,
    encoding: Encoding,
    max_message_bytes: usize,
}

impl Connection {
    /// Wraps an upgraded socket.
    pub fn new(socket: WebSocket, encoding: Encoding, max_message_bytes: usize) -> Self {
        Self { socket, encoding, max_message_bytes }
    }

    /// Separate reading and writing halves (for a receive loop and a send task).
    pub fn split(self) -> (Reader, Writer) {
        let (sink, stream) = self.socket.split();
        (
            Reader { stream, encoding: self.encoding, max_message_bytes: self.max_message_bytes },
            Writer { sink, encoding: self.encoding },
        )
    }
}

/// The reading half.
pub(crate) struct Reader {
    stream: SplitStream<WebSocket>,
    encoding: Encoding,
    max_message_bytes: usize,
}

impl Reader {
    /// The next thing the peer sent.
    pub async fn next(&mut self) -> Received {
        let frame = match self.stream.next().await {
            None => return Received::Closed("connection ended".into()),
            Some(Err(e)) => return violation(e),
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => return Received::Heartbeat,
            Some(Ok(Message::Close(frame))) => {
                return Received::Closed(match frame {
                    Some(f) => format!("client closed ({}: {})", f.code, f.reason.as_str()),
                    None => "client closed".into(),
                });
            }
            Some(Ok(Message::Text(text))) => WireFrame::Text(text.as_str().to_owned()),
            Some(Ok(Message::Binary(bytes))) => WireFrame::Binary(bytes.to_vec()),
        };
        if frame.len() > self.max_message_bytes {
            return Received::Refused(Event {
                code: EventCode::MessageTooLarge,
                message: format!(
                    "a message of {} bytes exceeds the limit of {} bytes; it was not read",
                    frame.len(),
                    self.max_message_bytes
                ),
                seq: None,
            });
        }
        match touchwalker_proto::decode::<ClientMessage>(&frame, self.encoding) {
            Ok(message) => Received::Message(message),
            Err(e) => Received::Refused(Event { code: EventCode::BadMessage, message: e.to_string(), seq: None }),
        }
    }
}

/// A read error as a [`Received`]: a violation the peer is told about, or the end.
fn violation(error: axum::Error) -> Received {
    use tokio_tungstenite::tungstenite::Error as WsError;
    use tokio_tungstenite::tungstenite::error::CapacityError;
    let shown = error.to_string();
    match error.into_inner().downcast::<WsError>().map(|e| *e) {
        Ok(WsError::Capacity(CapacityError::MessageTooLong { size, max_size })) => Received::Violation {
            code: close::TOO_BIG,
            reason: format!("a message of {size} bytes exceeds the transport limit of {max_size} bytes"),
        },
        Ok(WsError::Capacity(e)) => Received::Violation { code: close::TOO_BIG, reason: e.to_string() },
        Ok(WsError::Utf8(_)) => {
            Received::Violation { code: close::INVALID_DATA, reason: "a text frame was not valid UTF-8".into() }
        }
        _ => Received::Closed(format!("connection error: {shown}")),
    }
}

impl Reader {
    /// After our close frame: reads until the peer's close (the closing handshake) or until
    /// `limit`, so the peer gets to read everything we sent before the socket goes.
    pub async fn finish(&mut self, limit: std::time::Duration) {
        let _ = tokio::time::timeout(limit, async { while !matches!(self.next().await, Received::Closed(_)) {} }).await;
    }
}

/// The writing half.
pub(crate) struct Writer {
    sink: SplitSink<WebSocket, Message>,
    encoding: Encoding,
}

/// The socket is gone.
#[derive(Debug, thiserror::Error)]
#[error("cannot write to the connection: {0}")]
pub(crate) struct WriteError(String);

/// Cuts a close reason to the 123 bytes a close frame can carry.
fn close_reason(reason: &str) -> String {
    let mut end = reason.len().min(123);
    while !reason.is_char_boundary(end) {
        end -= 1;
    }
    reason[..end].to_owned()
}

impl Writer {
    /// Sends one message.
    pub async fn send(&mut self, message: &ServerMessage) -> Result<(), WriteError> {
        let frame = touchwalker_proto::encode_server_message(message, self.encoding)
            .map_err(|e| WriteError(format!("cannot encode a message: {e}")))?;
        let message = match frame {
            WireFrame::Text(text) => Message::Text(text.into()),
            WireFrame::Binary(bytes) => Message::Binary(bytes.into()),
        };
        self.sink.send(message).await.map_err(|e| WriteError(e.to_string()))
    }

    /// Sends a heartbeat ping.
    pub async fn ping(&mut self) -> Result<(), WriteError> {
        self.sink.send(Message::Ping(Vec::new().into())).await.map_err(|e| WriteError(e.to_string()))
    }

    /// Sends a close frame with `code` and `reason` (cut to fit).
    pub async fn close(&mut self, code: u16, reason: &str) -> Result<(), WriteError> {
        let frame = CloseFrame { code, reason: close_reason(reason).into() };
        self.sink.send(Message::Close(Some(frame))).await.map_err(|e| WriteError(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn close_reasons_are_cut_at_a_character_boundary() {
        let long = "é".repeat(100);
        let cut = close_reason(&long);
        assert!(cut.len() <= 123 && cut.chars().all(|c| c == 'é'));
        assert_eq!(close_reason("short"), "short");
    }
}
