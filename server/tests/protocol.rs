//! What a client written from docs/protocol.md alone ran into, each pinned by a test, on the
//! model-free scripted source (no ONNX Runtime, no model file): sequence numbers at the end of
//! their range, transport violations and their close codes, version values that are not numbers,
//! fields that must be present, DNS rebinding, connections that never speak, requests a reverse
//! proxy forwarded, back-pressure for slow readers in both modes, and the deadline a realtime
//! pose names for the next input.

#![allow(clippy::unwrap_used)]

mod ws;

use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio::io::AsyncReadExt;
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use touchwalker_proto::{ClientMessage, Encoding, EventCode, Input, Mode, ServerMessage, WireFrame, close};
use touchwalker_server::serve::{Config, Hooks};
use ws::{Client, TestServer, hello};

fn scripted() -> Config {
    Config { listen: "127.0.0.1:0".parse().unwrap(), ..Config::default() }
}

fn input(seq: u64) -> ClientMessage {
    ClientMessage::Input(Input {
        seq,
        client_time_ms: 0.0,
        left: Some([0.1, 0.2]),
        right: None,
        turn_rad: None,
        frame_tick: None,
        stick: None,
    })
}

/// The metric `name`'s value from `/metrics`.
async fn metric(server: &TestServer, name: &str) -> f64 {
    let (_, text) = server.get("/metrics").await;
    text.lines().find_map(|l| l.strip_prefix(name).and_then(|v| v.trim().parse().ok())).unwrap_or(f64::NAN)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_largest_seq_ends_the_sequence() {
    let server = TestServer::start_scripted(scripted(), Hooks::default()).await;
    let mut client = server.connect(Encoding::Json).await;
    client.hello(Mode::Lockstep).await;
    client.send(&input(u64::MAX)).await;
    assert_eq!(client.recv_pose().await.input_seq, Some(u64::MAX));
    for seq in [u64::MAX, 0, 1] {
        client.send(&input(seq)).await;
        let e = client.recv_event().await;
        assert_eq!((e.code, e.seq), (EventCode::OutOfOrder, Some(seq)), "{e:?}");
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn transport_violations_close_with_1009_and_1007() {
    let server = TestServer::start_scripted(scripted(), Hooks::default()).await;
    let limit = scripted().transport_message_limit();
    let mut client = server.connect(Encoding::Json).await;
    client.hello(Mode::Realtime).await;
    client.send_frame(WireFrame::Text(" ".repeat(limit + 1))).await;
    let closed = client.until_close().await;
    assert_eq!(closed.code, Some(close::TOO_BIG), "{closed:?}");
    assert!(closed.reason.contains("exceeds"), "{closed:?}");

    let mut client = server.connect(Encoding::Json).await;
    client.hello(Mode::Realtime).await;
    // A text frame whose payload is not UTF-8, written by hand (the client library refuses to).
    let mut frame = vec![0x81, 0x82, 1, 2, 3, 4];
    frame.extend([0xff ^ 1, 0xfe ^ 2]);
    let raw = client.ws.get_mut();
    let tokio_tungstenite::MaybeTlsStream::Plain(stream) = raw else { panic!("plain TCP") };
    tokio::io::AsyncWriteExt::write_all(stream, &frame).await.unwrap();
    let closed = client.until_close().await;
    assert_eq!(closed.code, Some(close::INVALID_DATA), "{closed:?}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_protocol_that_is_not_a_version_number_is_an_unsupported_version() {
    let server = TestServer::start_scripted(scripted(), Hooks::default()).await;
    for protocol in ["-1", "1180591620717411303424", "\"1\"", "1.5", "null", "2"] {
        let mut client = server.connect(Encoding::Json).await;
        let text = format!(r#"{{"type":"hello","protocol":{protocol},"client":"t","mode":"lockstep"}}"#);
        client.send_frame(WireFrame::Text(text)).await;
        let closed = client.until_close().await;
        assert_eq!(closed.code, Some(close::UNSUPPORTED_VERSION), "protocol {protocol}: {closed:?}");
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn inputs_must_carry_both_feet_and_numbers_must_fit() {
    let server = TestServer::start_scripted(scripted(), Hooks::default()).await;
    let mut client = server.connect(Encoding::Json).await;
    client.hello(Mode::Lockstep).await;
    for (text, code, named) in [
        (r#"{"type":"input","seq":1,"client_time_ms":0,"right":null}"#, EventCode::BadMessage, "left"),
        (r#"{"type":"input","seq":1,"client_time_ms":0,"left":null}"#, EventCode::BadMessage, "right"),
        (r#"{"type":"input","seq":1,"client_time_ms":0,"left":[1e999,0],"right":null}"#, EventCode::BadMessage, ""),
    ] {
        client.send_frame(WireFrame::Text(text.into())).await;
        let e = client.recv_event().await;
        assert_eq!(e.code, code, "{text}: {e:?}");
        assert!(e.message.contains(named), "{text}: {e:?}");
    }
    // The turn may be left out, and its first name still works.
    let text = r#"{"type":"input","seq":2,"client_time_ms":0,"left":null,"right":null,"facing_rad":0.05}"#;
    client.send_frame(WireFrame::Text(text.into())).await;
    assert_eq!(client.recv_pose().await.input_seq, Some(2));
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dns_rebinding_page_gets_no_session_without_a_token() {
    let server = TestServer::start_scripted(scripted(), Hooks::default()).await;
    let mut request = format!("ws://{}/ws", server.address).into_client_request().unwrap();
    request.headers_mut().insert("Host", "evil.example:8620".parse().unwrap());
    request.headers_mut().insert("Origin", "http://evil.example:8620".parse().unwrap());
    let err = tokio_tungstenite::connect_async(request).await.unwrap_err();
    assert!(err.to_string().contains("403"), "{err}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_connections_are_closed_and_pending_hellos_are_capped_per_address() {
    let config = Config {
        request_timeout_secs: 0.5,
        max_pending_per_address: 2,
        address_limits_on_loopback: true,
        ..scripted()
    };
    let server = TestServer::start_scripted(config, Hooks::default()).await;
    let mut raw = TcpStream::connect(server.address).await.unwrap();
    let started = Instant::now();
    let mut buf = [0u8; 16];
    let read = tokio::time::timeout(Duration::from_secs(5), raw.read(&mut buf)).await.expect("closed in time");
    assert!(matches!(read, Ok(0) | Err(_)), "a silent connection is closed: {read:?}");
    assert!(started.elapsed() < Duration::from_secs(3), "{:?}", started.elapsed());

    let quiet = [server.connect(Encoding::Json).await, server.connect(Encoding::Json).await];
    let Err(third) = Client::connect(server.address, Some(Encoding::Json), None).await else {
        panic!("a third pending connection from one address is refused")
    };
    assert!(third.to_string().contains("429"), "{third}");
    drop(quiet);
    // Once they are gone, the address may connect again and say hello.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut client = server.connect(Encoding::Json).await;
    client.hello(Mode::Lockstep).await;
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_an_unknown_proxy_forwarded_is_not_local() {
    let server = TestServer::start_scripted(scripted(), Hooks::default()).await;
    assert!(server.get("/metrics").await.0.contains("200"), "loopback, no admin token: the admin surface");
    let (head, body) = server.get_with_headers("/metrics", &[("X-Forwarded-For", "203.0.113.9")]).await;
    assert!(head.starts_with("HTTP/1.1 403"), "a proxy on this machine forwarded it: {head}\n{body}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn behind_a_trusted_proxy_the_forwarded_client_is_counted() {
    let config = Config { trusted_proxies: vec!["127.0.0.1".into()], max_pending_per_address: 2, ..scripted() };
    let server = TestServer::start_scripted(config, Hooks::default()).await;
    let from = |client: &'static str| [("X-Forwarded-For", client)];
    let connect = async |client: &'static str| {
        Client::connect_with_headers(server.address, Some(Encoding::Json), &from(client)).await
    };
    // Two tablets behind the proxy wait with their hellos; the same one's third is refused...
    let quiet = [connect("203.0.113.9").await.unwrap(), connect("203.0.113.9").await.unwrap()];
    let Err(third) = connect("203.0.113.9").await else { panic!("a third pending connection of one client") };
    assert!(third.to_string().contains("429"), "{third}");
    // ...another tablet behind the same proxy is not affected, and the proxy itself is not limited.
    let mut other = connect("203.0.113.10").await.unwrap();
    other.hello(Mode::Lockstep).await;
    let mut direct = server.connect(Encoding::Json).await;
    direct.hello(Mode::Lockstep).await;
    drop(quiet);
    let (head, _) = server.get_with_headers("/metrics", &from("203.0.113.9")).await;
    assert!(head.starts_with("HTTP/1.1 403"), "a remote client through the proxy is not local: {head}");
    let (head, _) = server.get_with_headers("/metrics", &from("127.0.0.1")).await;
    assert!(head.starts_with("HTTP/1.1 200"), "forwarded for this machine: {head}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_trusted_proxy_that_is_not_an_address_is_refused_by_name() {
    let config = Config { trusted_proxies: vec!["lab-proxy".into()], ..scripted() };
    let error = config.validate().unwrap_err().to_string();
    assert!(error.contains("trusted_proxies") && error.contains("lab-proxy"), "{error}");
}

/// A client whose socket buffers little (as a busy tablet's does once full).
async fn small_buffer_client(server: &TestServer) -> Client {
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.set_recv_buffer_size(4096).unwrap();
    let stream = socket.connect(server.address).await.unwrap();
    let mut request = format!("ws://{}/ws", server.address).into_client_request().unwrap();
    request.headers_mut().insert("Sec-WebSocket-Protocol", Encoding::Json.subprotocol().parse().unwrap());
    let (ws, _) =
        tokio_tungstenite::client_async(request, tokio_tungstenite::MaybeTlsStream::Plain(stream)).await.unwrap();
    Client { ws, encoding: Encoding::Json, pings: 0 }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_realtime_reader_gets_a_recent_pose_not_a_backlog() {
    let server = TestServer::start_scripted(scripted(), Hooks::default()).await;
    let mut client = small_buffer_client(&server).await;
    client.send(&ClientMessage::Hello(hello(Mode::Realtime))).await;
    let ServerMessage::Hello(_) = client.recv().await else { panic!("hello") };
    client.send(&input(1)).await;
    // Read nothing for 4 s (120 ticks), then read.
    tokio::time::sleep(Duration::from_secs(4)).await;
    let now_ms = || std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_millis() as u64;
    let mut stale = 0;
    loop {
        let pose = client.recv_pose().await;
        if now_ms().saturating_sub(pose.server_time_ms) < 100 {
            break;
        }
        stale += 1;
    }
    assert!(stale <= 60, "{stale} stale poses before a fresh one (120 ticks were skipped)");
    assert!(metric(&server, "touchwalker_dropped_poses_total").await > 50.0, "replaced poses are counted");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lockstep_client_that_reads_nothing_stops_being_read() {
    let config = scripted();
    let server = TestServer::start_scripted(config.clone(), Hooks::default()).await;
    let mut client = small_buffer_client(&server).await;
    client.hello(Mode::Lockstep).await;
    let (mut sink, _stream) = client.ws.split();
    let sent = tokio::spawn(async move {
        for seq in 0..5000 {
            let WireFrame::Text(text) = touchwalker_proto::encode(&input(seq), Encoding::Json).unwrap() else {
                unreachable!()
            };
            if sink.send(Message::Text(text.into())).await.is_err() {
                break;
            }
        }
    });
    tokio::time::sleep(Duration::from_secs(3)).await;
    let steps = metric(&server, "touchwalker_steps_total{mode=\"lockstep\"}").await;
    assert!(steps < 400.0, "{steps} lockstep steps for a client that read nothing (queue {})", config.outgoing_queue);
    assert!(steps >= config.outgoing_queue as f64, "{steps}");
    sent.abort();
    server.shutdown().await.unwrap();
}

/// Every realtime pose after the first input names the latest client time an input may carry to
/// make the next tick (on the client's own clock, here 5 s off the server's); an input sent a
/// few milliseconds before it is applied at that very tick, a few milliseconds after the send.
/// Lockstep poses carry no deadline.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn realtime_poses_name_the_next_inputs_deadline_and_an_input_sent_just_before_makes_that_tick() {
    let server = TestServer::start_scripted(scripted(), Hooks::default()).await;
    let mut client = server.connect(Encoding::MessagePack).await;
    let hello = client.hello(Mode::Realtime).await;
    let period_ms = 1e3 / f64::from(hello.tick_hz);
    let origin = Instant::now();
    let clock = move || 5000.0 + origin.elapsed().as_secs_f64() * 1e3;
    let stamped = |seq: u64, ms: f64| match input(seq) {
        ClientMessage::Input(i) => ClientMessage::Input(Input { client_time_ms: ms, ..i }),
        _ => unreachable!(),
    };
    client.send(&stamped(1, clock())).await;
    let mut pose = client.recv_pose().await;
    while pose.input_seq != Some(1) {
        pose = client.recv_pose().await;
    }
    const LEAD_MS: f64 = 4.0;
    let (mut on_time, mut latencies) = (0, Vec::new());
    for seq in 2..=13 {
        let deadline = pose.next_input_by_ms.expect("a realtime pose after an input names the deadline");
        assert!(deadline.is_finite() && (deadline - clock()).abs() < 3.0 * period_ms, "{deadline} at {}", clock());
        // The next deadline still ahead of the lead, and the tick it belongs to.
        let (mut target, mut tick) = (deadline, pose.tick + 1);
        while target - LEAD_MS < clock() {
            target += period_ms;
            tick += 1;
        }
        tokio::time::sleep(Duration::from_secs_f64((target - LEAD_MS - clock()).max(0.0) / 1e3)).await;
        let sent = clock();
        client.send(&stamped(seq, sent)).await;
        pose = client.recv_pose().await;
        while pose.input_seq != Some(seq) {
            pose = client.recv_pose().await;
        }
        latencies.push(clock() - sent);
        on_time += usize::from(pose.tick == tick);
    }
    latencies.sort_by(f64::total_cmp);
    let median = latencies[latencies.len() / 2];
    assert!(on_time >= 9, "{on_time} of 12 inputs sent {LEAD_MS} ms before the deadline made their tick");
    assert!(median < 12.0, "sent just in time, an input waits a few ms, not half a tick: {latencies:?}");
    let mut lockstep = server.connect(Encoding::Json).await;
    lockstep.hello(Mode::Lockstep).await;
    lockstep.send(&input(1)).await;
    assert_eq!(lockstep.recv_pose().await.next_input_by_ms, None, "no schedule in lockstep");
    server.shutdown().await.unwrap();
}
