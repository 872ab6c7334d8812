//! What a client may make the server keep (issue 29), on the model-free scripted source: mark
//! data with a MessagePack NaN or infinity is refused naming where it is (JSON, and so the
//! recording, has no such number), and `move by_m` shifts add up to at most the 10 km `to` has.

#![allow(clippy::unwrap_used)]

mod ws;

use touchwalker_proto::{AvatarInfo, ClientMessage, Encoding, EventCode, Input, Mode, Move, WireFrame};
use touchwalker_server::serve::{Config, Hooks};
use ws::TestServer;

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

/// `{"type": "mark", "label": "q1", "data": {"score": value}}` in MessagePack, written by hand.
fn mark_frame(value: f64) -> WireFrame {
    let mut bytes = vec![0x83];
    for text in ["type", "mark", "label", "q1", "data"] {
        bytes.push(0xa0 | text.len() as u8);
        bytes.extend(text.as_bytes());
    }
    bytes.extend([0x81, 0xa5]);
    bytes.extend(b"score");
    bytes.push(0xcb);
    bytes.extend(value.to_be_bytes());
    WireFrame::Binary(bytes)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_messagepack_nan_in_mark_data_is_refused_naming_the_field() {
    let server = TestServer::start_scripted(scripted(), Hooks::default()).await;
    let mut client = server.connect(Encoding::MessagePack).await;
    client.hello(Mode::Lockstep).await;
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        client.send_frame(mark_frame(bad)).await;
        let e = client.recv_event().await;
        assert_eq!(e.code, EventCode::BadMessage, "{bad}: {e:?}");
        assert!(e.message.contains("mark data.score") && e.message.contains("not a finite number"), "{e:?}");
    }
    // A finite one is taken (no event), and the session goes on.
    client.send_frame(mark_frame(0.5)).await;
    client.send(&input(1)).await;
    assert_eq!(client.recv_pose().await.input_seq, Some(1));
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn repeated_shifts_cannot_walk_the_avatar_past_the_world_limit() {
    let server = TestServer::start_scripted(scripted(), Hooks::default()).await;
    let mut client = server.connect(Encoding::Json).await;
    client.hello(Mode::Lockstep).await;
    let to = |x: f32| Move { to: Some(AvatarInfo { origin_m: [x, 0.0], heading_rad: 0.0 }), by_m: None, reason: None };
    let by = |dx: f32| Move { to: None, by_m: Some([dx, 0.0]), reason: None };
    client.send(&ClientMessage::Move(to(9_998.0))).await;
    client.send(&ClientMessage::Move(by(4.0))).await;
    let e = client.recv_event().await;
    assert_eq!(e.code, EventCode::BadMessage, "{e:?}");
    assert!(e.message.contains("10002 m") && e.message.contains("10000 m") && e.message.contains("not moved"), "{e:?}");
    client.send(&input(1)).await;
    let pose = client.recv_pose().await;
    assert!((pose.avatar.origin_m[0] - 9_998.0).abs() < 0.5, "the refused shift moved nothing: {:?}", pose.avatar);
    // Back towards the origin is fine.
    client.send(&ClientMessage::Move(by(-4.0))).await;
    client.send(&input(2)).await;
    let pose = client.recv_pose().await;
    assert!((pose.avatar.origin_m[0] - 9_994.0).abs() < 0.5, "{:?}", pose.avatar);
    server.shutdown().await.unwrap();
}
