//! What the server tests share: a server on 127.0.0.1:0 (the shipped model, or the model-free
//! scripted source), a WebSocket test client that speaks the protocol in either encoding, hellos,
//! and the synthetic walk's inputs.

#![allow(dead_code, clippy::unwrap_used)]

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::{self, Message};
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};
use touchwalker_proto::{
    ClientHello, ClientMessage, Encoding, Event, Input, Mode, PROTOCOL_VERSION, Pose, ServerHello, ServerMessage,
    WireFrame,
};
use touchwalker_server::runtime::synthetic::SyntheticWalk;
use touchwalker_server::serve::{self, Config, Hooks, ScriptedSource};

/// Guards every wait on the network so a broken server fails the test instead of hanging it.
pub const HANG_GUARD: Duration = Duration::from_secs(60);

pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

pub fn config() -> Config {
    Config {
        listen: "127.0.0.1:0".parse().unwrap(),
        model: repo().join("models/motionnet.onnx"),
        threads: 1,
        ..Config::default()
    }
}

pub struct TestServer {
    pub address: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    handle: JoinHandle<anyhow::Result<()>>,
}

impl TestServer {
    /// The server with the model `config` names.
    pub async fn start(config: Config, hooks: Hooks) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let address = listener.local_addr().unwrap();
        let (stop, stopped) = oneshot::channel::<()>();
        let handle = tokio::spawn(serve::run(listener, config, hooks, async {
            let _ = stopped.await;
        }));
        Self { address, stop: Some(stop), handle }
    }

    /// The server with the scripted source (no model, no ONNX Runtime).
    pub async fn start_scripted(config: Config, hooks: Hooks) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let address = listener.local_addr().unwrap();
        let (stop, stopped) = oneshot::channel::<()>();
        let handle = tokio::spawn(serve::run_with_source(listener, config, ScriptedSource::default(), hooks, async {
            let _ = stopped.await;
        }));
        Self { address, stop: Some(stop), handle }
    }

    /// Triggers shutdown and waits for `run` to return.
    pub async fn shutdown(mut self) -> anyhow::Result<()> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        tokio::time::timeout(HANG_GUARD, &mut self.handle).await.expect("the server stops").unwrap()
    }

    pub async fn connect(&self, encoding: Encoding) -> Client {
        Client::connect(self.address, Some(encoding), None).await.expect("connects")
    }

    /// A raw HTTP GET: status line and body.
    pub async fn get(&self, path: &str) -> (String, String) {
        let (head, body) = self.get_with_head(path).await;
        (head.lines().next().unwrap_or_default().to_owned(), body)
    }

    /// A raw HTTP GET: the whole head (status line and headers) and the body.
    pub async fn get_with_head(&self, path: &str) -> (String, String) {
        self.get_with_headers(path, &[]).await
    }

    /// A raw HTTP GET with more request headers: the whole head and the body.
    pub async fn get_with_headers(&self, path: &str, headers: &[(&str, &str)]) -> (String, String) {
        let mut stream = TcpStream::connect(self.address).await.unwrap();
        let extra: String = headers.iter().map(|(name, value)| format!("{name}: {value}\r\n")).collect();
        let request = format!("GET {path} HTTP/1.1\r\nHost: {}\r\n{extra}Connection: close\r\n\r\n", self.address);
        stream.write_all(request.as_bytes()).await.unwrap();
        let mut response = String::new();
        tokio::time::timeout(HANG_GUARD, stream.read_to_string(&mut response)).await.unwrap().unwrap();
        let (head, body) = response.split_once("\r\n\r\n").unwrap_or((&response, ""));
        (head.to_owned(), body.to_owned())
    }
}

pub struct Client {
    pub ws: WebSocketStream<MaybeTlsStream<TcpStream>>,
    pub encoding: Encoding,
    pub pings: usize,
}

/// How a connection ended: the messages before the close, then the close code and reason.
#[derive(Debug)]
pub struct Closed {
    pub messages: Vec<ServerMessage>,
    pub code: Option<u16>,
    pub reason: String,
}

impl Client {
    pub async fn connect(
        address: SocketAddr,
        encoding: Option<Encoding>,
        origin: Option<&str>,
    ) -> Result<Client, tungstenite::Error> {
        let origin: Vec<_> = origin.map(|o| ("Origin", o)).into_iter().collect();
        Self::connect_with_headers(address, encoding, &origin).await
    }

    /// Connects sending these request headers too.
    pub async fn connect_with_headers(
        address: SocketAddr,
        encoding: Option<Encoding>,
        headers: &[(&str, &str)],
    ) -> Result<Client, tungstenite::Error> {
        let mut request = format!("ws://{address}/ws").into_client_request().unwrap();
        if let Some(e) = encoding {
            request.headers_mut().insert("Sec-WebSocket-Protocol", e.subprotocol().parse().unwrap());
        }
        for (name, value) in headers {
            let name = tungstenite::http::HeaderName::from_bytes(name.as_bytes()).unwrap();
            request.headers_mut().insert(name, value.parse().unwrap());
        }
        let (ws, _) = tokio_tungstenite::connect_async(request).await?;
        Ok(Client { ws, encoding: encoding.unwrap_or(Encoding::Json), pings: 0 })
    }

    pub async fn send(&mut self, message: &ClientMessage) {
        let frame = touchwalker_proto::encode(message, self.encoding).unwrap();
        self.send_frame(frame).await;
    }

    pub async fn send_frame(&mut self, frame: WireFrame) {
        let message = match frame {
            WireFrame::Text(t) => Message::Text(t.into()),
            WireFrame::Binary(b) => Message::Binary(b.into()),
        };
        self.ws.send(message).await.expect("sends");
    }

    /// The next message, or how the connection closed.
    pub async fn next(&mut self) -> Result<ServerMessage, Closed> {
        loop {
            let item = tokio::time::timeout(HANG_GUARD, self.ws.next()).await.expect("the server answers");
            let frame = match item {
                Some(Ok(Message::Text(t))) => WireFrame::Text(t.as_str().to_owned()),
                Some(Ok(Message::Binary(b))) => WireFrame::Binary(b.to_vec()),
                Some(Ok(Message::Ping(_))) => {
                    self.pings += 1;
                    continue;
                }
                Some(Ok(Message::Pong(_) | Message::Frame(_))) => continue,
                Some(Ok(Message::Close(frame))) => {
                    return Err(Closed {
                        messages: Vec::new(),
                        code: frame.as_ref().map(|f| u16::from(f.code)),
                        reason: frame.map(|f| f.reason.as_str().to_owned()).unwrap_or_default(),
                    });
                }
                Some(Err(e)) => {
                    return Err(Closed { messages: Vec::new(), code: None, reason: e.to_string() });
                }
                None => {
                    return Err(Closed { messages: Vec::new(), code: None, reason: "ended".into() });
                }
            };
            return Ok(touchwalker_proto::decode(&frame, self.encoding).expect("the server sends valid messages"));
        }
    }

    pub async fn recv(&mut self) -> ServerMessage {
        match self.next().await {
            Ok(m) => m,
            Err(closed) => panic!("the connection closed: {closed:?}"),
        }
    }

    /// Reads until the close, keeping the messages before it.
    pub async fn until_close(&mut self) -> Closed {
        let mut messages = Vec::new();
        loop {
            match self.next().await {
                Ok(m) => messages.push(m),
                Err(mut closed) => {
                    closed.messages = messages;
                    return closed;
                }
            }
        }
    }

    pub async fn recv_pose(&mut self) -> Pose {
        match self.recv().await {
            ServerMessage::Pose(p) => p,
            other => panic!("expected a pose, got {other:?}"),
        }
    }

    pub async fn recv_event(&mut self) -> Event {
        loop {
            match self.recv().await {
                ServerMessage::Event(e) => return e,
                // Realtime sessions may have a pose in flight.
                ServerMessage::Pose(_) => continue,
                other => panic!("expected an event, got {other:?}"),
            }
        }
    }

    pub async fn hello_with(&mut self, hello: ClientHello) -> Result<ServerHello, Closed> {
        self.send(&ClientMessage::Hello(hello)).await;
        match self.next().await {
            Ok(ServerMessage::Hello(h)) => Ok(*h),
            Ok(other) => {
                let mut closed = self.until_close().await;
                closed.messages.insert(0, other);
                Err(closed)
            }
            Err(closed) => Err(closed),
        }
    }

    pub async fn hello(&mut self, mode: Mode) -> ServerHello {
        self.hello_with(hello(mode)).await.expect("the hello is accepted")
    }
}

pub fn hello(mode: Mode) -> ClientHello {
    ClientHello {
        protocol: PROTOCOL_VERSION,
        token: None,
        client: "serve-test".into(),
        participant: Some("P01".into()),
        session_label: Some("walk".into()),
        mode,
        resume_token: None,
        condition: None,
        clock_probes: false,
    }
}

/// The synthetic walk's input for `tick` with sequence number `seq`.
pub fn walk_input(walk: &SyntheticWalk, tick: u64, seq: u64) -> ClientMessage {
    let step = walk.input(tick);
    let at = |i: usize| step.feet[i].map(|p| [p.x, p.y]);
    ClientMessage::Input(Input {
        seq,
        client_time_ms: seq as f64 * 1000.0 / 30.0,
        left: at(0),
        right: at(1),
        turn_rad: step.turn_rad,
        frame_tick: None,
        stick: None,
    })
}
