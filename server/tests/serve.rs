//! The motion server against the shipped model, over real sockets on 127.0.0.1:0: walking in
//! both encodings and both modes, bad input, refusals, resume, heartbeats and idle timeout,
//! shutdown, lockstep determinism, the recorder tap, health and metrics, and the example
//! exchange of docs/protocol.md replayed verbatim; the web client served at `/`.

// Helpers outside `#[test]` functions: a panic there is a test failure too.
#![allow(clippy::unwrap_used)]

mod ws;

use std::sync::{Mutex, OnceLock};
use std::time::Duration;

use std::net::SocketAddr;

use tokio_tungstenite::tungstenite;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use touchwalker_proto::{
    Bye, ClientHello, ClientMessage, Encoding, EventCode, Input, Mode, Pose, Secret, ServerMessage, WireFrame, close,
};
use touchwalker_server::runtime::synthetic::SyntheticWalk;
use touchwalker_server::serve::{Config, Hooks, Tap, TapEvent};
use ws::{Client, TestServer, config, hello, repo, walk_input};

fn walk() -> SyntheticWalk {
    SyntheticWalk::default()
}

fn input(seq: u64, left: Option<[f32; 2]>, right: Option<[f32; 2]>) -> ClientMessage {
    ClientMessage::Input(Input { seq, client_time_ms: 0.0, left, right, turn_rad: None, frame_tick: None, stick: None })
}

/// Walks `ticks` steps from `start`, with sequence numbers from `first_seq`; returns the poses.
async fn walk_session(client: &mut Client, mode: Mode, start: &Pose, ticks: u64, first_seq: u64) -> Vec<Pose> {
    let walk = walk();
    let mut poses = Vec::new();
    match mode {
        Mode::Lockstep => {
            for i in 0..ticks {
                client.send(&walk_input(&walk, start.tick + i, first_seq + i)).await;
                let pose = client.recv_pose().await;
                assert_eq!(pose.tick, start.tick + i + 1, "one step per input");
                assert_eq!(pose.input_seq, Some(first_seq + i));
                poses.push(pose);
            }
        }
        Mode::Realtime => {
            let mut seq = first_seq;
            client.send(&walk_input(&walk, start.tick, seq)).await;
            loop {
                let pose = client.recv_pose().await;
                let tick = pose.tick;
                poses.push(pose);
                if tick >= start.tick + ticks {
                    break;
                }
                seq += 1;
                client.send(&walk_input(&walk, tick, seq)).await;
            }
        }
    }
    poses
}

/// Forward distance along the start heading, metres.
fn forward_m(start: &Pose, end: &Pose) -> f32 {
    let (o0, o1) = (start.avatar.origin_m, end.avatar.origin_m);
    let h = start.avatar.heading_rad;
    (o1[0] - o0[0]) * h.sin() + (o1[1] - o0[1]) * h.cos()
}

/// The walking thresholds of the issue: ≥ 1.5 m forward in 300 ticks with alternating contacts.
fn assert_walks(start: &Pose, poses: &[Pose]) {
    let end = poses.last().expect("poses");
    let forward = forward_m(start, end);
    assert!(forward >= 1.5, "moved {forward:.2} m forward in {} ticks", end.tick - start.tick);
    for side in 0..2 {
        let changes = poses.windows(2).filter(|w| w[0].contacts[side] != w[1].contacts[side]).count();
        assert!(changes >= 10, "foot {side} changed contact state only {changes} times");
    }
    // Single-support phases alternate between the feet: left, right, left, ...
    let mut phases: Vec<bool> = Vec::new();
    for p in poses.iter().filter(|p| p.contacts[0] != p.contacts[1]) {
        if phases.last() != Some(&p.contacts[1]) {
            phases.push(p.contacts[1]);
        }
    }
    assert!(phases.len() >= 8, "only {} alternating single-support phases", phases.len());
}

async fn walk_300(encoding: Encoding, mode: Mode) {
    let server = TestServer::start(config(), Hooks::default()).await;
    let mut client = server.connect(encoding).await;
    let hello = client.hello(mode).await;
    assert_eq!(hello.mode, mode);
    assert_eq!(hello.pose.tick, 0);
    assert_eq!(hello.skeleton.names.len(), hello.pose.local_rotations.len());
    let poses = walk_session(&mut client, mode, &hello.pose, 300, 0).await;
    assert!(poses.windows(2).all(|w| w[1].tick > w[0].tick), "ticks increase");
    assert!(poses.iter().all(|p| p.root_position_m.iter().all(|v| v.is_finite())));
    assert_walks(&hello.pose, &poses);
    client.send(&ClientMessage::Bye(Bye { reason: "done".into() })).await;
    assert_eq!(client.until_close().await.code, Some(close::NORMAL));
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_realtime_json_walk_moves_the_avatar_forward_with_alternating_contacts() {
    walk_300(Encoding::Json, Mode::Realtime).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_realtime_msgpack_walk_moves_the_avatar_forward_with_alternating_contacts() {
    walk_300(Encoding::MessagePack, Mode::Realtime).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lockstep_json_walk_moves_the_avatar_forward_with_alternating_contacts() {
    walk_300(Encoding::Json, Mode::Lockstep).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lockstep_msgpack_walk_moves_the_avatar_forward_with_alternating_contacts() {
    walk_300(Encoding::MessagePack, Mode::Lockstep).await;
}

/// Poses without the server's clock, for comparing runs.
fn timeless(poses: &[Pose]) -> Vec<Pose> {
    poses.iter().cloned().map(|p| Pose { server_time_ms: 0, ..p }).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lockstep_gives_the_same_poses_bit_for_bit_for_the_same_inputs() {
    let server = TestServer::start(config(), Hooks::default()).await;
    for encoding in Encoding::ALL {
        let mut runs = Vec::new();
        for _ in 0..2 {
            let mut client = server.connect(encoding).await;
            let hello = client.hello(Mode::Lockstep).await;
            runs.push(timeless(&walk_session(&mut client, Mode::Lockstep, &hello.pose, 90, 0).await));
        }
        assert_eq!(runs[0], runs[1], "{encoding:?}: two lockstep runs differ");
        let moved = forward_m(&runs[0][0], &runs[0][89]);
        assert!(moved.abs() > 1e-4, "the avatar moved ({moved} m), so equality is not trivial");
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_bad_input_gets_its_error_and_the_session_keeps_working() {
    let server = TestServer::start(Config { max_message_bytes: 1024, ..config() }, Hooks::default()).await;
    for encoding in Encoding::ALL {
        let mut client = server.connect(encoding).await;
        let hello = client.hello(Mode::Lockstep).await;
        assert_eq!(hello.limits.max_message_bytes, 1024);
        let mut seq = 10;
        let mut tick = 0;
        let step_ok = async |client: &mut Client, seq: u64, tick: &mut u64| {
            client.send(&input(seq, Some([0.1, 0.2]), Some([-0.1, -0.1]))).await;
            let pose = client.recv_pose().await;
            *tick += 1;
            assert_eq!((pose.tick, pose.input_seq), (*tick, Some(seq)), "the session keeps stepping");
        };
        step_ok(&mut client, seq, &mut tick).await;

        // Each case builds its bad frame from the next free sequence number.
        type Case = (fn(u64, Encoding) -> WireFrame, EventCode, &'static str);
        let mut cases: Vec<Case> = vec![
            (
                |s, e| frame(&input(s, Some([0.0, 2.5]), None), e),
                EventCode::BadInput,
                "left foot is 2.50 m from the avatar, the limit is 1.5 m",
            ),
            (|s, e| frame(&input(s, None, Some([0.3, -1.9])), e), EventCode::BadInput, "right foot"),
            (|s, e| frame(&input(s - 1, None, None), e), EventCode::OutOfOrder, "is not after the last accepted seq"),
            (|_, e| frame(&input(3, None, None), e), EventCode::OutOfOrder, "input seq 3 is not after"),
            (|_, e| frame(&ClientMessage::Hello(hello_msg()), e), EventCode::UnexpectedMessage, "already started"),
            (|_, e| oversized(e), EventCode::MessageTooLarge, "exceeds the limit of 1024 bytes"),
        ];
        match encoding {
            Encoding::Json => {
                cases.push((|_, _| WireFrame::Text("{\"type\":\"input\",".into()), EventCode::BadMessage, "JSON"));
                cases.push((
                    |_, _| {
                        WireFrame::Text(
                            r#"{"type":"input","client_time_ms":0,"left":null,"right":null,"turn_rad":null}"#.into(),
                        )
                    },
                    EventCode::BadMessage,
                    "missing field `seq`",
                ));
                cases.push((|_, _| WireFrame::Text(r#"{"type":"dance"}"#.into()), EventCode::BadMessage, "dance"));
                cases.push((|_, _| WireFrame::Binary(vec![0x80]), EventCode::BadMessage, "text frames"));
            }
            Encoding::MessagePack => {
                // Non-finite values only MessagePack can carry.
                cases.push((
                    |s, e| frame(&input(s, Some([f32::NAN, 0.1]), None), e),
                    EventCode::BadInput,
                    "left foot [NaN, 0.1] is not finite",
                ));
                cases.push((
                    |s, e| {
                        frame(
                            &ClientMessage::Input(Input {
                                seq: s,
                                client_time_ms: 0.0,
                                left: None,
                                right: None,
                                turn_rad: Some(f32::INFINITY),
                                frame_tick: None,
                                stick: None,
                            }),
                            e,
                        )
                    },
                    EventCode::BadInput,
                    "turn_rad is inf",
                ));
                cases.push((
                    |s, e| {
                        frame(
                            &ClientMessage::Input(Input {
                                seq: s,
                                client_time_ms: f64::NAN,
                                left: None,
                                right: None,
                                turn_rad: None,
                                frame_tick: None,
                                stick: None,
                            }),
                            e,
                        )
                    },
                    EventCode::BadInput,
                    "client_time_ms",
                ));
                cases.push((|_, _| WireFrame::Binary(vec![0xc1, 0x00, 0xff]), EventCode::BadMessage, "MessagePack"));
                cases.push((|_, _| WireFrame::Text("{}".into()), EventCode::BadMessage, "binary frames"));
            }
        }
        for (bad, code, needle) in cases {
            client.send_frame(bad(seq + 1, encoding)).await;
            let event = client.recv_event().await;
            assert_eq!(event.code, code, "{event:?}");
            assert!(event.message.contains(needle), "{code:?}: `{}` lacks `{needle}`", event.message);
            seq += 2;
            step_ok(&mut client, seq, &mut tick).await;
        }
    }
    let (_, metrics) = server.get("/metrics").await;
    assert!(metrics.contains("touchwalker_errors_total{code=\"bad_input\"} 7\n"), "{metrics}");
    assert!(metrics.contains("touchwalker_errors_total{code=\"message_too_large\"} 2\n"), "{metrics}");
    server.shutdown().await.unwrap();
}

fn hello_msg() -> ClientHello {
    hello(Mode::Lockstep)
}

fn frame(message: &ClientMessage, encoding: Encoding) -> WireFrame {
    touchwalker_proto::encode(message, encoding).unwrap()
}

/// A hello whose client name makes it larger than 1024 bytes.
fn oversized(encoding: Encoding) -> WireFrame {
    frame(&ClientMessage::Hello(ClientHello { client: "x".repeat(2000), ..hello_msg() }), encoding)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_sessions_bad_input_does_not_disturb_another() {
    let server = TestServer::start(config(), Hooks::default()).await;
    let walk = walk();
    // A reference session walks alone first.
    let mut reference = server.connect(Encoding::MessagePack).await;
    let start = reference.hello(Mode::Lockstep).await.pose;
    let alone = timeless(&walk_session(&mut reference, Mode::Lockstep, &start, 60, 0).await);
    // Then two sessions walk side by side; one also sends a bad input before every good one.
    let mut good = server.connect(Encoding::MessagePack).await;
    let mut noisy = server.connect(Encoding::Json).await;
    good.hello(Mode::Lockstep).await;
    noisy.hello(Mode::Lockstep).await;
    let (mut good_poses, mut noisy_poses) = (Vec::new(), Vec::new());
    for tick in 0..60 {
        noisy.send(&input(2 * tick, Some([0.0, 9.0]), None)).await;
        good.send(&walk_input(&walk, tick, tick)).await;
        assert_eq!(noisy.recv_event().await.code, EventCode::BadInput);
        noisy.send(&walk_input(&walk, tick, 2 * tick + 1)).await;
        good_poses.push(good.recv_pose().await);
        noisy_poses.push(noisy.recv_pose().await);
    }
    assert_eq!(timeless(&good_poses), alone, "the good session is undisturbed");
    let unlabelled = |poses: &[Pose]| -> Vec<Pose> {
        timeless(poses).into_iter().map(|p| Pose { input_seq: None, client_time_ms: None, ..p }).collect()
    };
    assert_eq!(
        unlabelled(&noisy_poses),
        unlabelled(&alone),
        "refused inputs left the noisy session's motion untouched"
    );

    // Realtime: garbage from one session does not stop another's tick stream.
    let mut steady = server.connect(Encoding::Json).await;
    let mut garbage = server.connect(Encoding::MessagePack).await;
    let steady_start = steady.hello(Mode::Realtime).await.pose;
    garbage.hello(Mode::Realtime).await;
    steady.send(&walk_input(&walk, 0, 0)).await;
    let mut last = steady_start.tick;
    for i in 0..30u64 {
        garbage.send_frame(WireFrame::Binary(vec![0xc1])).await;
        assert_eq!(garbage.recv_event().await.code, EventCode::BadMessage);
        let pose = steady.recv_pose().await;
        assert!(pose.tick > last, "realtime poses keep coming");
        last = pose.tick;
        steady.send(&walk_input(&walk, pose.tick, i + 1)).await;
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resumed_session_continues_from_its_state() {
    let server = TestServer::start(config(), Hooks::default()).await;
    // Uninterrupted reference.
    let mut reference = server.connect(Encoding::MessagePack).await;
    let start = reference.hello(Mode::Lockstep).await.pose;
    let straight = timeless(&walk_session(&mut reference, Mode::Lockstep, &start, 120, 0).await);

    let mut first = server.connect(Encoding::MessagePack).await;
    let hello = first.hello(Mode::Lockstep).await;
    let before = walk_session(&mut first, Mode::Lockstep, &hello.pose, 60, 0).await;
    drop(first); // the network goes away without a close

    let mut second = server.connect(Encoding::Json).await;
    let resumed = second
        .hello_with(ClientHello { resume_token: Some(hello.resume_token.clone()), ..hello_msg() })
        .await
        .expect("resumed");
    assert!(resumed.resumed);
    assert_eq!(resumed.session_id, hello.session_id);
    assert_eq!(resumed.last_input_seq, Some(59));
    assert_ne!(resumed.resume_token, hello.resume_token, "a fresh token each hello");
    let last = before.last().unwrap();
    assert_eq!(timeless(std::slice::from_ref(&resumed.pose)), timeless(std::slice::from_ref(last)));
    let after = walk_session(&mut second, Mode::Lockstep, &resumed.pose, 60, 60).await;
    let interrupted: Vec<Pose> = timeless(&before).into_iter().chain(timeless(&after)).collect();
    assert_eq!(interrupted, straight, "the resumed walk equals the uninterrupted one");

    // The old token no longer works; resuming with the new one takes the session over.
    let mut stale = server.connect(Encoding::Json).await;
    let refused = stale
        .hello_with(ClientHello { resume_token: Some(hello.resume_token.clone()), ..hello_msg() })
        .await
        .unwrap_err();
    assert_eq!(refused.code, Some(close::UNKNOWN_RESUME_TOKEN));
    assert!(matches!(&refused.messages[..], [ServerMessage::Event(e)] if e.code == EventCode::UnknownResumeToken));
    let mut third = server.connect(Encoding::Json).await;
    let again = third
        .hello_with(ClientHello { resume_token: Some(resumed.resume_token.clone()), ..hello_msg() })
        .await
        .expect("taken over");
    assert_eq!(again.pose.tick, 120);
    assert_eq!(second.until_close().await.code, Some(close::TAKEN_OVER));
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_sends_bye_to_every_client() {
    let (tap, frames) = Tap::channel(4096);
    let server = TestServer::start(config(), Hooks { tap: Some(tap) }).await;
    let mut realtime = server.connect(Encoding::Json).await;
    let mut lockstep = server.connect(Encoding::MessagePack).await;
    let rt = realtime.hello(Mode::Realtime).await;
    let ls = lockstep.hello(Mode::Lockstep).await;
    walk_session(&mut realtime, Mode::Realtime, &rt.pose, 5, 0).await;
    walk_session(&mut lockstep, Mode::Lockstep, &ls.pose, 5, 0).await;
    let stop = tokio::spawn(server.shutdown());
    for client in [&mut realtime, &mut lockstep] {
        let closed = client.until_close().await;
        assert_eq!(closed.code, Some(close::GOING_AWAY));
        let byes: Vec<_> = closed.messages.iter().filter(|m| matches!(m, ServerMessage::Bye(_))).collect();
        assert_eq!(byes.len(), 1, "{:?}", closed.messages);
        assert!(matches!(closed.messages.last(), Some(ServerMessage::Bye(b)) if b.reason.contains("shutting down")));
    }
    stop.await.unwrap().expect("run returns cleanly");
    let ended: Vec<TapEvent> = frames.try_iter().filter(|e| matches!(e, TapEvent::SessionEnded { .. })).collect();
    assert_eq!(ended.len(), 2, "{ended:?}");
    assert!(ended.iter().all(|e| matches!(e, TapEvent::SessionEnded { reason, .. } if reason == "shutdown")));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_tap_sees_every_session_start_frame_and_end() {
    let (tap, events) = Tap::channel(1024);
    let server = TestServer::start(config(), Hooks { tap: Some(tap) }).await;
    let mut client = server.connect(Encoding::MessagePack).await;
    let hello = client.hello(Mode::Lockstep).await;
    let poses = walk_session(&mut client, Mode::Lockstep, &hello.pose, 10, 0).await;
    client.send(&ClientMessage::Bye(Bye { reason: "done".into() })).await;
    client.until_close().await;
    server.shutdown().await.unwrap();
    let events: Vec<TapEvent> = events.try_iter().collect();
    assert_eq!(events.len(), 12, "{events:#?}");
    assert!(matches!(&events[0], TapEvent::SessionStarted { session_id, participant, mode: Mode::Lockstep, .. }
        if *session_id == hello.session_id && participant.as_deref() == Some("P01")));
    for (event, pose) in events[1..11].iter().zip(&poses) {
        let TapEvent::Frame { input: Some(input), pose: tapped, .. } = event else { panic!("{event:?}") };
        assert_eq!(tapped, pose, "the tap has exactly what the client got");
        assert_eq!(Some(input.seq), pose.input_seq);
    }
    assert!(matches!(&events[11], TapEvent::SessionEnded { reason, .. } if reason == "bye"));
}

/// Captures this test binary's logs, to prove what they never contain.
fn captured_logs() -> &'static Mutex<Vec<u8>> {
    static LOGS: OnceLock<&'static Mutex<Vec<u8>>> = OnceLock::new();
    LOGS.get_or_init(|| {
        let logs: &'static Mutex<Vec<u8>> = Box::leak(Box::new(Mutex::new(Vec::new())));
        struct Sink(&'static Mutex<Vec<u8>>);
        impl std::io::Write for Sink {
            fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
                self.0.lock().unwrap().extend_from_slice(buf);
                Ok(buf.len())
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let subscriber = tracing_subscriber::fmt()
            .with_max_level(tracing::Level::TRACE)
            .with_ansi(false)
            .with_writer(move || Sink(logs))
            .finish();
        let _ = tracing::subscriber::set_global_default(subscriber);
        logs
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refusals_have_clear_close_reasons_and_tokens_are_never_logged() {
    let logs = captured_logs();
    let token = "study-token-7f3a9c";
    let config = Config {
        study_token: Some(Secret::new(token)),
        max_sessions: 1,
        allowed_origins: vec!["http://tablet.lab:8080".into()],
        ..config()
    };
    let server = TestServer::start(config, Hooks::default()).await;
    let with_token = |t: Option<&str>| ClientHello { token: t.map(Secret::new), ..hello_msg() };

    let refusal = async |hello: ClientHello| {
        let mut client = server.connect(Encoding::Json).await;
        client.hello_with(hello).await.expect_err("refused")
    };
    let closed = refusal(with_token(None)).await;
    assert_eq!(closed.code, Some(close::BAD_TOKEN));
    assert!(closed.reason.contains("requires a study token"), "{closed:?}");
    let closed = refusal(with_token(Some("wrong-token-123"))).await;
    assert_eq!(closed.code, Some(close::BAD_TOKEN));
    assert!(closed.reason.contains("wrong"), "{closed:?}");
    let closed = refusal(ClientHello { protocol: 2, ..with_token(Some(token)) }).await;
    assert_eq!(closed.code, Some(close::UNSUPPORTED_VERSION));
    assert!(closed.reason.contains("version 1") && closed.reason.contains("asked for 2"), "{closed:?}");
    assert!(matches!(&closed.messages[..], [ServerMessage::Event(e)] if e.code == EventCode::UnsupportedVersion));
    let closed = refusal(ClientHello { resume_token: Some(Secret::new("nope")), ..with_token(Some(token)) }).await;
    assert_eq!(closed.code, Some(close::UNKNOWN_RESUME_TOKEN));

    // The first message must be a hello.
    let mut client = server.connect(Encoding::Json).await;
    client.send(&input(0, None, None)).await;
    let closed = client.until_close().await;
    assert_eq!(closed.code, Some(close::BAD_HELLO));
    assert!(closed.reason.contains("must be a hello"), "{closed:?}");

    // The right token gets in; a second session is beyond max_sessions = 1.
    let mut admitted = server.connect(Encoding::Json).await;
    let accepted = admitted.hello_with(with_token(Some(token))).await.expect("admitted");
    let closed = refusal(with_token(Some(token))).await;
    assert_eq!(closed.code, Some(close::SERVER_FULL));
    assert!(closed.reason.contains("maximum of 1 sessions"), "{closed:?}");

    // Origin and subprotocol are checked before the upgrade.
    let err = Client::connect(server.address, Some(Encoding::Json), Some("http://evil.example"))
        .await
        .err()
        .expect("refused");
    assert!(matches!(&err, tungstenite::Error::Http(r) if r.status() == 403), "{err}");
    assert!(Client::connect(server.address, Some(Encoding::Json), Some("http://tablet.lab:8080")).await.is_ok());
    let mut request = format!("ws://{}/ws", server.address).into_client_request().unwrap();
    request.headers_mut().insert("Sec-WebSocket-Protocol", "graphql-ws".parse().unwrap());
    let err = tokio_tungstenite::connect_async(request).await.map(|_| ()).expect_err("refused");
    assert!(matches!(&err, tungstenite::Error::Http(r) if r.status() == 400), "{err}");

    admitted.send(&ClientMessage::Bye(Bye { reason: "done\n2026-12-16T00:00:00Z  INFO FORGED-BYE".into() })).await;
    admitted.until_close().await;
    // Client text with line breaks cannot forge log lines.
    let mut forger = server.connect(Encoding::Json).await;
    let forged = ClientHello { client: "bot\nFORGED-CLIENT line".into(), ..with_token(Some(token)) };
    forger.hello_with(forged).await.expect("admitted");
    forger.send(&ClientMessage::Bye(Bye { reason: "x".into() })).await;
    forger.until_close().await;
    server.shutdown().await.unwrap();
    let text = String::from_utf8_lossy(&logs.lock().unwrap()).into_owned();
    assert!(text.contains("refused"), "the refusals were logged");
    for secret in [token, "wrong-token-123", accepted.resume_token.expose()] {
        assert!(!text.contains(secret), "a token appeared in the logs");
    }
    assert!(text.contains("FORGED-BYE") && text.contains("FORGED-CLIENT"), "the texts were logged");
    for line in text.lines() {
        let forged = line.starts_with("2026-12-16T00:00:00Z") || line.starts_with("FORGED");
        assert!(!forged, "a forged log line: {line}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stance_foot_jumping_across_the_avatar_is_a_new_step_not_a_failure() {
    let server = TestServer::start(config(), Hooks::default()).await;
    let mut client = server.connect(Encoding::Json).await;
    let hello = client.hello(Mode::Lockstep).await;
    walk_session(&mut client, Mode::Lockstep, &hello.pose, 20, 0).await;
    let mut seq = 20;
    for _ in 0..5 {
        for z in [1.5, -1.5] {
            client.send(&input(seq, Some([0.0, z]), Some([-0.1, 0.0]))).await;
            match client.recv().await {
                ServerMessage::Pose(pose) => assert_eq!(pose.input_seq, Some(seq)),
                other => panic!("a legal jump to z = {z} got {other:?}"),
            }
            seq += 1;
        }
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_client_gets_pings_then_an_idle_timeout_and_can_resume() {
    let config = Config { heartbeat_secs: 0.2, idle_timeout_secs: 0.8, ..config() };
    let server = TestServer::start(config, Hooks::default()).await;
    let mut client = server.connect(Encoding::Json).await;
    let hello = client.hello(Mode::Lockstep).await;
    walk_session(&mut client, Mode::Lockstep, &hello.pose, 3, 0).await;
    // Stop reading (so no pongs go back) for longer than the idle timeout.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let closed = client.until_close().await;
    assert!(client.pings >= 1, "the server sent heartbeat pings");
    assert_eq!(closed.code, Some(close::IDLE_TIMEOUT), "{closed:?}");
    assert!(matches!(closed.messages.last(), Some(ServerMessage::Event(e)) if e.code == EventCode::IdleTimeout));
    let mut again = server.connect(Encoding::Json).await;
    let resumed = again
        .hello_with(ClientHello { resume_token: Some(hello.resume_token), ..hello_msg() })
        .await
        .expect("resumable after an idle timeout");
    assert_eq!((resumed.pose.tick, resumed.last_input_seq), (3, Some(2)));
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_and_metrics_report_sessions_steps_and_batches() {
    let server = TestServer::start(config(), Hooks::default()).await;
    let (status, body) = server.get("/healthz").await;
    assert!(status.contains("200"), "{status}");
    let health: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(health["status"], "ok");
    assert_eq!(health["model"], "motionnet.onnx");

    let mut realtime = server.connect(Encoding::MessagePack).await;
    let mut lockstep = server.connect(Encoding::Json).await;
    let rt = realtime.hello(Mode::Realtime).await;
    let ls = lockstep.hello(Mode::Lockstep).await;
    walk_session(&mut realtime, Mode::Realtime, &rt.pose, 10, 0).await;
    walk_session(&mut lockstep, Mode::Lockstep, &ls.pose, 7, 0).await;
    lockstep.send(&input(100, Some([5.0, 0.0]), None)).await;
    lockstep.recv_event().await;

    let (status, text) = server.get("/metrics").await;
    assert!(status.contains("200"), "{status}");
    assert!(text.contains("touchwalker_sessions{state=\"connected\"} 2\n"), "{text}");
    assert!(text.contains("touchwalker_steps_total{mode=\"lockstep\"} 7\n"), "{text}");
    assert!(text.contains("touchwalker_errors_total{code=\"bad_input\"} 1\n"), "{text}");
    let value = |name: &str| -> f64 {
        text.lines()
            .find_map(|l| l.strip_prefix(name).and_then(|v| v.trim().parse().ok()))
            .unwrap_or_else(|| panic!("{name} missing in\n{text}"))
    };
    assert!(value("touchwalker_steps_total{mode=\"realtime\"}") >= 10.0);
    assert!(value("touchwalker_tick_duration_seconds_count") >= 10.0);
    assert!(value("touchwalker_batch_size_count") >= 17.0);
    assert!(value("touchwalker_inference_duration_seconds_count") >= 17.0);
    value("touchwalker_dropped_poses_total");
    assert_eq!(value("touchwalker_processors_kept_awake"), 0.0, "one session is below keep_awake_sessions");
    server.shutdown().await.unwrap();
}

/// From `keep_awake_sessions` sessions a tick the server holds the kernel's CPU latency request:
/// where this process may write the request file, the gauge says it is held; elsewhere the server
/// goes on without it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_busy_tick_keeps_the_processors_awake_where_the_kernel_allows() {
    let server = TestServer::start(Config { keep_awake_sessions: 1, ..config() }, Hooks::default()).await;
    let mut client = server.connect(Encoding::MessagePack).await;
    let welcome = client.hello(Mode::Realtime).await;
    let poses = walk_session(&mut client, Mode::Realtime, &welcome.pose, 5, 0).await;
    let (_, text) = server.get("/metrics").await;
    let writable = std::fs::File::options().write(true).open("/dev/cpu_dma_latency").is_ok();
    let driver = std::fs::read_to_string("/sys/devices/system/cpu/cpuidle/current_driver").unwrap_or_default();
    let allowed = writable && !matches!(driver.trim(), "" | "none");
    let expected = format!("touchwalker_processors_kept_awake {}\n", u8::from(allowed));
    assert!(text.contains(&expected), "request file writable: {writable}, idle driver {driver:?}\n{text}");
    let last = poses.last().unwrap();
    let more = walk_session(&mut client, Mode::Realtime, last, 5, 100).await;
    assert!(more.last().unwrap().tick >= last.tick + 5, "the session goes on either way");
    server.shutdown().await.unwrap();
}

/// The example exchange in docs/protocol.md, sent verbatim: every server message that comes
/// back has the documented type, fields and codes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_documented_example_exchange_works_verbatim() {
    let doc = std::fs::read_to_string(repo().join("docs/protocol.md")).unwrap();
    let block = doc
        .split("```exchange\n")
        .nth(1)
        .and_then(|rest| rest.split("```").next())
        .expect("docs/protocol.md has an ```exchange block");
    let config = Config { study_token: Some(Secret::new("lab-token-123")), ..config() };
    let server = TestServer::start(config, Hooks::default()).await;
    let mut client = server.connect(Encoding::Json).await;
    let mut checked = 0;
    for line in block.lines().map(str::trim).filter(|l| !l.is_empty()) {
        if let Some(sent) = line.strip_prefix("C: ") {
            client.send_frame(WireFrame::Text(sent.to_owned())).await;
        } else if let Some(expected) = line.strip_prefix("S: ") {
            let expected: serde_json::Value = serde_json::from_str(expected).expect("the example is JSON");
            let got = match client.next().await {
                Ok(m) => serde_json::to_value(&m).unwrap(),
                Err(closed) => serde_json::json!({ "close": closed.code, "reason": closed.reason }),
            };
            assert_same_shape(&expected, &got, "$");
            checked += 1;
        } else if let Some(code) = line.strip_prefix("close: ") {
            let closed = client.until_close().await;
            assert_eq!(closed.code.map(|c| c.to_string()).as_deref(), Some(code.split_whitespace().next().unwrap()));
        }
    }
    assert!(checked >= 5, "the exchange shows at least five server messages");
    server.shutdown().await.unwrap();
}

/// Same object keys and array lengths everywhere; equal `type`, `code`, `mode`, `resumed`,
/// `protocol`, `tick` and `input_seq`.
fn assert_same_shape(expected: &serde_json::Value, got: &serde_json::Value, at: &str) {
    use serde_json::Value;
    match (expected, got) {
        (Value::Object(e), Value::Object(g)) => {
            let (ek, gk): (Vec<_>, Vec<_>) = (e.keys().collect(), g.keys().collect());
            assert_eq!(ek, gk, "keys at {at}");
            for (k, v) in e {
                let path = format!("{at}.{k}");
                if ["type", "code", "mode", "resumed", "protocol", "tick", "input_seq"].contains(&k.as_str()) {
                    assert_eq!(v, &g[k], "{path}");
                }
                // The skeleton and rotation lists are abbreviated in the document.
                if !["names", "parents", "offsets_m", "local_rotations"].contains(&k.as_str()) {
                    assert_same_shape(v, &g[k], &path);
                }
            }
        }
        (Value::Array(e), Value::Array(g)) => {
            assert_eq!(e.len(), g.len(), "array length at {at}");
            for (i, (a, b)) in e.iter().zip(g).enumerate() {
                assert_same_shape(a, b, &format!("{at}[{i}]"));
            }
        }
        (Value::Null, Value::Null) | (Value::Bool(_), Value::Bool(_)) | (Value::String(_), Value::String(_)) => {}
        (Value::Number(_), Value::Number(_)) => {}
        (e, g) => panic!("at {at}: the document shows {e}, the server sent {g}"),
    }
}

/// docs/examples/walk_client.py — a client written from docs/protocol.md alone, in Python with only
/// its standard library — walks through a real server.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_written_from_the_document_alone_walks() {
    let server = TestServer::start(config(), Hooks::default()).await;
    let url = format!("ws://{}/ws", server.address);
    let script = repo().join("docs/examples/walk_client.py");
    let output = tokio::task::spawn_blocking(move || {
        std::process::Command::new("python3").arg(&script).args([url.as_str(), "--steps", "300"]).output()
    })
    .await
    .unwrap()
    .expect("python3 runs (it is a project requirement)");
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&output.stderr));
    let summary: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap_or_default()).unwrap();
    assert_eq!(summary["steps"], 300);
    assert_eq!(summary["last_tick"], 300);
    assert_eq!(summary["close"], close::NORMAL);
    let forward = summary["forward_m"].as_f64().unwrap();
    assert!(forward >= 1.5, "the Python client's avatar moved {forward:.2} m");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_connection_without_a_hello_is_closed_after_the_hello_timeout() {
    let server = TestServer::start(Config { hello_timeout_secs: 0.3, ..config() }, Hooks::default()).await;
    let mut client = server.connect(Encoding::MessagePack).await;
    let closed = client.until_close().await;
    assert_eq!(closed.code, Some(close::BAD_HELLO));
    assert!(closed.reason.contains("no hello within 0.3 s"), "{closed:?}");
    server.shutdown().await.unwrap();
}

/// `touchwalker-server serve` as a user runs it: from the repository root with no model
/// argument (the shipped one), stopped by SIGTERM after a bye to its client.
#[test]
fn the_serve_command_uses_the_shipped_model_and_stops_cleanly_on_sigterm() {
    use std::io::{BufRead, BufReader};
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_touchwalker-server"))
        .args(["serve", "--listen", "127.0.0.1:0", "--threads", "1"])
        .current_dir(repo())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let address: SocketAddr = loop {
        let line = lines.next().expect("the server logs its address").unwrap();
        if let Some(rest) = line.split("address=").nth(1) {
            break rest.split_whitespace().next().unwrap().parse().unwrap();
        }
    };
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let mut client = Client::connect(address, Some(Encoding::Json), None).await.unwrap();
        let hello = client.hello(Mode::Lockstep).await;
        assert_eq!(hello.model.name, "motionnet-int8.onnx");
        let status = std::process::Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
        assert!(status.success());
        let closed = client.until_close().await;
        assert_eq!(closed.code, Some(close::GOING_AWAY));
        assert!(matches!(closed.messages.last(), Some(ServerMessage::Bye(_))));
    });
    let rest: Vec<String> = lines.map_while(Result::ok).collect();
    assert!(child.wait().unwrap().success(), "{rest:?}");
    assert!(rest.iter().any(|l| l.contains("stopped")), "{rest:?}");
}

/// (`--no-record`: the repository's `recording.db` is the test above's, which runs beside it.)
#[test]
fn the_serve_command_refuses_bad_settings_naming_them() {
    let run = |args: &[&str], env: &[(&str, &str)]| {
        let output = std::process::Command::new(env!("CARGO_BIN_EXE_touchwalker-server"))
            .args(["serve", "--no-record"])
            .args(args)
            .envs(env.iter().copied())
            .current_dir(repo())
            .output()
            .unwrap();
        assert_eq!(output.status.code(), Some(1));
        String::from_utf8_lossy(&output.stderr).into_owned()
    };
    let stderr = run(&["--model", "/nonexistent/x.onnx", "--listen", "127.0.0.1:0"], &[]);
    assert!(stderr.contains("/nonexistent/x.onnx"), "{stderr}");
    let stderr = run(&["--listen", "127.0.0.1:0"], &[("TOUCHWALKER_MAX_SESSIONS", "lots")]);
    assert!(stderr.contains("TOUCHWALKER_MAX_SESSIONS") && stderr.contains("lots"), "{stderr}");
    let stderr = run(&["--listen", "0.0.0.0:0"], &[]);
    assert!(stderr.contains("without a study token"), "{stderr}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dropped_session_ends_when_its_resume_grace_expires() {
    let (tap, events) = Tap::channel(1024);
    let config = Config { resume_grace_secs: 0.3, ..config() };
    let server = TestServer::start(config, Hooks { tap: Some(tap) }).await;
    let mut client = server.connect(Encoding::Json).await;
    let hello = client.hello(Mode::Lockstep).await;
    walk_session(&mut client, Mode::Lockstep, &hello.pose, 2, 0).await;
    drop(client);
    // Longer than the grace period, then the token is worthless and the state is gone.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let mut late = server.connect(Encoding::Json).await;
    let refused =
        late.hello_with(ClientHello { resume_token: Some(hello.resume_token), ..hello_msg() }).await.unwrap_err();
    assert_eq!(refused.code, Some(close::UNKNOWN_RESUME_TOKEN));
    let (_, metrics) = server.get("/metrics").await;
    assert!(metrics.contains("touchwalker_sessions{state=\"detached\"} 0\n"), "{metrics}");
    server.shutdown().await.unwrap();
    let ended: Vec<TapEvent> = events.try_iter().filter(|e| matches!(e, TapEvent::SessionEnded { .. })).collect();
    assert!(
        matches!(&ended[..], [TapEvent::SessionEnded { reason, .. }] if reason == "resume grace expired"),
        "{ended:?}"
    );
}

/// The web client's files at `/` with their content types; nothing outside `web_dir`; and a
/// missing client named with the command that builds it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_web_client_is_served_at_the_root_and_nothing_outside_it() {
    let root = std::env::temp_dir().join(format!("touchwalker-web-test-{}", std::process::id()));
    let web = root.join("web");
    std::fs::create_dir_all(web.join("pkg")).unwrap();
    std::fs::write(web.join("index.html"), "<!doctype html><title>TouchWalker</title>").unwrap();
    std::fs::write(web.join("main.js"), "export {};").unwrap();
    std::fs::write(web.join("pkg/touchwalker_web_bg.wasm"), "\0asm\u{1}\0\0\0").unwrap();
    std::fs::write(root.join("secret.txt"), "not for the web").unwrap();
    let server = TestServer::start(Config { web_dir: web.clone(), ..config() }, Hooks::default()).await;

    let (head, body) = server.get_with_head("/").await;
    assert!(head.starts_with("HTTP/1.1 200") && head.contains("content-type: text/html"), "{head}");
    assert!(body.contains("<title>TouchWalker</title>"), "{body}");
    let (head, _) = server.get_with_head("/main.js").await;
    assert!(head.contains("content-type: text/javascript"), "{head}");
    let (head, body) = server.get_with_head("/pkg/touchwalker_web_bg.wasm").await;
    assert!(head.contains("content-type: application/wasm"), "{head}");
    assert!(body.starts_with("\0asm"), "{body:?}");
    for outside in
        ["/../secret.txt", "/pkg/../../secret.txt", "/%2e%2e/secret.txt", "/pkg/%2e%2e%2f%2e%2e%2fsecret.txt"]
    {
        let (status, body) = server.get(outside).await;
        assert!(status.contains("404") || status.contains("400"), "{outside}: {status}");
        assert!(!body.contains("not for the web"), "{outside} leaked the file");
    }
    let (status, _) = server.get("/no-such-file.js").await;
    assert!(status.contains("404"), "{status}");
    let (status, _) = server.get("/healthz").await;
    assert!(status.contains("200"), "the API routes still win: {status}");
    server.shutdown().await.unwrap();

    let missing = root.join("not-built");
    let server = TestServer::start(Config { web_dir: missing.clone(), ..config() }, Hooks::default()).await;
    let (status, body) = server.get("/").await;
    assert!(status.contains("404"), "{status}");
    assert!(body.contains(&missing.display().to_string()) && body.contains("bash scripts/setup.sh"), "{body}");
    server.shutdown().await.unwrap();
    let _ = std::fs::remove_dir_all(&root);
}
