//! The native transport: one WebSocket to the server (tokio-tungstenite), carrying the frames a
//! [`ProtocolClient`] makes and reads. It owns the socket; sessions see only frames and
//! [`Received`] values. `ws://` only (a lab network; put TLS in a proxy in front).

use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};
use touchwalker_proto::WireFrame;

use crate::protocol::{ProtocolClient, ProtocolError, Received};

/// Why a connection could not be made or went away.
#[derive(Debug, thiserror::Error)]
pub enum ConnectionError {
    /// The URL is not a `ws://` URL.
    #[error("bad server URL `{url}`: {why}")]
    BadUrl {
        /// The URL.
        url: String,
        /// What is wrong with it.
        why: String,
    },
    /// The WebSocket could not be opened or broke.
    #[error("WebSocket to {url}: {source}")]
    Socket {
        /// The URL.
        url: String,
        /// The transport error.
        source: Box<tokio_tungstenite::tungstenite::Error>,
    },
    /// The server closed the connection.
    #[error("the server closed the connection (code {code:?}): {reason}")]
    Closed {
        /// The WebSocket close code, if one came.
        code: Option<u16>,
        /// The close reason (the server puts the refusal's message there).
        reason: String,
    },
    /// The server's answer to the hello was not a hello.
    #[error("the server did not accept the hello: {0}")]
    Refused(String),
    /// A frame the client could not use.
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    /// No hello came in time.
    #[error("no answer to the hello within {0:?}")]
    HelloTimeout(Duration),
}

/// How long [`Connection::open`] waits for the server's hello.
const HELLO_TIMEOUT: Duration = Duration::from_secs(10);
/// The WebSocket read buffer (a larger frame still arrives whole).
const READ_BUFFER_BYTES: usize = 4 * 1024;

/// An open WebSocket in a session.
pub struct Connection {
    url: String,
    ws: WebSocketStream<MaybeTlsStream<TcpStream>>,
}

impl Connection {
    /// Connects to `url` (e.g. `ws://127.0.0.1:8620/ws`) with the client's encoding, sends its
    /// hello (resuming its session if it has one) and waits for the server's; `Ok(resumed)`.
    pub async fn open(
        url: &str,
        client: &mut ProtocolClient,
        now_ms: impl Fn() -> f64,
    ) -> Result<(Self, bool), ConnectionError> {
        if !url.starts_with("ws://") {
            return Err(ConnectionError::BadUrl { url: url.into(), why: "it must start with ws://".into() });
        }
        let mut request =
            url.into_client_request().map_err(|e| ConnectionError::BadUrl { url: url.into(), why: e.to_string() })?;
        let subprotocol = client.config().encoding.subprotocol();
        request.headers_mut().insert("Sec-WebSocket-Protocol", http_value(subprotocol));
        // A small read buffer: tungstenite zeroes all of it (128 KiB by default) on every read.
        let config = WebSocketConfig::default().read_buffer_size(READ_BUFFER_BYTES);
        let (ws, _) = tokio_tungstenite::connect_async_with_config(request, Some(config), true)
            .await
            .map_err(|e| ConnectionError::Socket { url: url.into(), source: Box::new(e) })?;
        let mut connection = Self { url: url.into(), ws };
        connection.send(client.hello_frame().map_err(ProtocolError::from)?).await?;
        let answer = tokio::time::timeout(HELLO_TIMEOUT, async {
            loop {
                let frame = connection.next_frame().await?;
                match client.receive(frame, now_ms())? {
                    Received::Hello { resumed } => return Ok(resumed),
                    Received::Event(event) if event.code.close_code().is_some() => {
                        // A refusal: the close that follows carries the same message.
                        return Err(ConnectionError::Refused(format!("{}: {}", event.code.as_str(), event.message)));
                    }
                    Received::Bye(reason) => return Err(ConnectionError::Refused(format!("bye: {reason}"))),
                    Received::Event(_) | Received::Pose { .. } | Received::ClockProbe { .. } | Received::AfterBye => {}
                }
            }
        })
        .await;
        match answer {
            Ok(Ok(resumed)) => Ok((connection, resumed)),
            Ok(Err(error)) => {
                client.disconnected();
                Err(error)
            }
            Err(_) => {
                client.disconnected();
                Err(ConnectionError::HelloTimeout(HELLO_TIMEOUT))
            }
        }
    }

    /// Sends one frame.
    pub async fn send(&mut self, frame: WireFrame) -> Result<(), ConnectionError> {
        let message = match frame {
            WireFrame::Text(text) => Message::Text(text.into()),
            WireFrame::Binary(bytes) => Message::Binary(bytes.into()),
        };
        self.ws.send(message).await.map_err(|e| self.socket_error(e))
    }

    /// The next data frame (pings are answered by the transport and skipped).
    pub async fn next_frame(&mut self) -> Result<WireFrame, ConnectionError> {
        loop {
            match self.ws.next().await {
                Some(Ok(Message::Text(text))) => return Ok(WireFrame::Text(text.as_str().to_owned())),
                Some(Ok(Message::Binary(bytes))) => return Ok(WireFrame::Binary(bytes.to_vec())),
                Some(Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_))) => continue,
                Some(Ok(Message::Close(frame))) => {
                    return Err(ConnectionError::Closed {
                        code: frame.as_ref().map(|f| u16::from(f.code)),
                        reason: frame.map(|f| f.reason.as_str().to_owned()).unwrap_or_default(),
                    });
                }
                Some(Err(e)) => return Err(self.socket_error(e)),
                None => return Err(ConnectionError::Closed { code: None, reason: "the stream ended".into() }),
            }
        }
    }

    /// Closes the WebSocket politely (after a bye).
    pub async fn close(mut self) {
        let _ = self.ws.close(None).await;
    }

    fn socket_error(&self, error: tokio_tungstenite::tungstenite::Error) -> ConnectionError {
        ConnectionError::Socket { url: self.url.clone(), source: Box::new(error) }
    }
}

fn http_value(text: &'static str) -> tokio_tungstenite::tungstenite::http::HeaderValue {
    tokio_tungstenite::tungstenite::http::HeaderValue::from_static(text)
}
