//! The `move` message through a real server (the shipped model and clips, on 127.0.0.1:0): a
//! scene puts an avatar back at a spawn point or pushes it, in both conditions, and its motion
//! goes on exactly as it would have — a twin session with the same inputs and no move shows the
//! same poses, up to the rigid move. Bad moves are refused naming the field, and the tap records
//! every move.

#![allow(clippy::unwrap_used)]

mod ws;

use glam::{Quat, Vec2, Vec3};
use touchwalker_motion::AvatarFrame;
use touchwalker_proto::{
    AvatarInfo, ClientHello, ClientMessage, Condition, Encoding, EventCode, Input, Mode, Move, Pose,
};
use touchwalker_server::runtime::synthetic::SyntheticWalk;
use touchwalker_server::serve::{Hooks, Tap, TapEvent};
use ws::{Client, TestServer, config, hello, walk_input};

fn frame(pose: &Pose) -> AvatarFrame {
    AvatarFrame { origin_m: Vec2::from(pose.avatar.origin_m), heading_rad: pose.avatar.heading_rad }
}

/// A pose in its own avatar frame: root position and every rotation, so two poses compare
/// wherever they stand.
fn local(pose: &Pose) -> (Vec3, Vec<Quat>) {
    let avatar = frame(pose);
    let root = avatar.local_from_world_point(Vec3::from(pose.root_position_m));
    let mut rotations: Vec<Quat> = pose.local_rotations.iter().map(|q| Quat::from_array(*q)).collect();
    rotations[0] = avatar.rotation().inverse() * rotations[0];
    (root, rotations)
}

fn assert_same_motion(moved: &Pose, twin: &Pose, what: &str) {
    let ((root_a, rot_a), (root_b, rot_b)) = (local(moved), local(twin));
    assert!(root_a.distance(root_b) < 2e-3, "{what}: root {root_a} vs {root_b} at tick {}", moved.tick);
    for (j, (a, b)) in rot_a.iter().zip(&rot_b).enumerate() {
        assert!(a.dot(*b).abs() > 0.9999, "{what}: joint {j} {a} vs {b} at tick {}", moved.tick);
    }
    assert_eq!(moved.contacts, twin.contacts, "{what}: contacts at tick {}", moved.tick);
}

fn input(condition: Condition, walk: &SyntheticWalk, tick: u64) -> ClientMessage {
    match condition {
        Condition::Touchwalker => walk_input(walk, tick, tick),
        Condition::Joystick => ClientMessage::Input(Input {
            seq: tick,
            client_time_ms: tick as f64,
            left: None,
            right: None,
            turn_rad: Some(if tick > 40 { 0.03 } else { 0.0 }),
            frame_tick: None,
            stick: Some([0.1, 0.6]),
        }),
    }
}

async fn open(server: &TestServer, condition: Condition) -> (Client, Pose) {
    let mut client = server.connect(Encoding::Json).await;
    let hello = ClientHello { condition: Some(condition), ..hello(Mode::Lockstep) };
    let pose = client.hello_with(hello).await.unwrap().pose;
    (client, pose)
}

async fn step(client: &mut Client, condition: Condition, walk: &SyntheticWalk, tick: u64) -> Pose {
    client.send(&input(condition, walk, tick)).await;
    client.recv_pose().await
}

/// Walks two lockstep sessions side by side; one is sent back to a spawn point at tick 30 and
/// pushed by wind at tick 60. Both must move alike afterwards, and the moved one must be where
/// the moves put it.
async fn a_move_keeps_the_motion(condition: Condition) {
    let (tap, events) = Tap::channel(8192);
    let server = TestServer::start(config(), Hooks { tap: Some(tap) }).await;
    let walk = SyntheticWalk::default();
    let (mut moved, _) = open(&server, condition).await;
    let (mut twin, _) = open(&server, condition).await;
    let spawn = AvatarInfo { origin_m: [4.0, -3.0], heading_rad: 1.2 };
    let push = [0.0, -0.3];
    let mut offset_since_spawn = None;
    for tick in 0..90u64 {
        if tick == 30 {
            moved.send(&ClientMessage::Move(Move { to: Some(spawn), by_m: None, reason: Some("fall".into()) })).await;
        }
        if tick == 60 {
            moved.send(&ClientMessage::Move(Move { to: None, by_m: Some(push), reason: Some("wind".into()) })).await;
        }
        let (a, b) = (step(&mut moved, condition, &walk, tick).await, step(&mut twin, condition, &walk, tick).await);
        if tick >= 30 {
            assert_same_motion(&a, &b, condition.as_str());
        }
        if tick == 30 {
            // One step after the teleport: one step away from the spawn point, facing its way.
            let from_spawn = Vec2::from(a.avatar.origin_m) - Vec2::from(spawn.origin_m);
            assert!(from_spawn.length() < 0.2, "{condition}: {from_spawn} from the spawn point after one step");
            assert!((a.avatar.heading_rad - spawn.heading_rad).abs() < 0.2, "{condition}: {}", a.avatar.heading_rad);
        }
        if tick == 59 {
            offset_since_spawn = Some(Vec2::from(a.avatar.origin_m));
        }
        if tick == 60 {
            let before = offset_since_spawn.unwrap();
            let stepped = Vec2::from(a.avatar.origin_m) - before - Vec2::from(push);
            assert!(stepped.length() < 0.2, "{condition}: the push moved it by {push:?} plus one step ({stepped})");
        }
    }
    server.shutdown().await.unwrap();
    let moves: Vec<String> = events
        .try_iter()
        .filter_map(|e| match e {
            TapEvent::Notice { kind, message, .. } if kind == "moved" => Some(message),
            _ => None,
        })
        .collect();
    assert_eq!(moves.len(), 2, "the tap records both moves: {moves:?}");
    assert!(moves[0].contains("\"fall\"") && moves[1].contains("\"wind\""), "{moves:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_touchwalker_avatar_moved_to_a_spawn_point_and_pushed_walks_on_unchanged() {
    a_move_keeps_the_motion(Condition::Touchwalker).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_joystick_avatar_moved_to_a_spawn_point_and_pushed_walks_on_unchanged() {
    a_move_keeps_the_motion(Condition::Joystick).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_moves_are_refused_naming_the_field_and_the_session_goes_on() {
    let server = TestServer::start(config(), Hooks::default()).await;
    let (mut client, start) = open(&server, Condition::Touchwalker).await;
    for (text, says) in [
        (r#"{"type":"move","by_m":[7.0,0.0]}"#, "by_m is 7.00 m long"),
        (r#"{"type":"move"}"#, "needs `to` or `by_m`"),
        (r#"{"type":"move","by_m":[0,0],"to":{"origin_m":[0,0],"heading_rad":0}}"#, "both"),
        (r#"{"type":"move","by_m":[0.1,0],"reason":"a fall"}"#, "move reason"),
    ] {
        client.send_frame(touchwalker_proto::WireFrame::Text(text.into())).await;
        let event = client.recv_event().await;
        assert_eq!(event.code, EventCode::BadMessage, "{text}");
        assert!(event.message.contains(says) && event.message.contains("not moved"), "{text}: {}", event.message);
    }
    let walk = SyntheticWalk::default();
    let pose = step(&mut client, Condition::Touchwalker, &walk, 0).await;
    assert_eq!(pose.tick, 1, "the session goes on");
    assert!(Vec2::from(pose.avatar.origin_m).distance(Vec2::from(start.avatar.origin_m)) < 0.2, "nothing moved it");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scene_files_are_served_from_disk_so_an_edit_applies_at_once() {
    let dir = std::env::temp_dir().join(format!("touchwalker-scenes-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let shipped = ws::repo().join("scenes/s1.json");
    std::fs::copy(&shipped, dir.join("s1.json")).unwrap();
    let config = touchwalker_server::serve::Config { scenes_dir: dir.clone(), ..config() };
    let server = TestServer::start(config, Hooks::default()).await;
    let (head, list) = server.get_with_head("/scenes/").await;
    assert!(head.contains("200") && list.contains("\"s1.json\""), "{head}\n{list}");
    let (_, body) = server.get("/scenes/s1.json").await;
    assert_eq!(body, std::fs::read_to_string(&shipped).unwrap());
    std::fs::write(dir.join("s1.json"), body.replace("Stage 1", "Edited stage")).unwrap();
    let (_, edited) = server.get("/scenes/s1.json").await;
    assert!(edited.contains("Edited stage"), "the edit is served without a restart");
    let (head, _) = server.get_with_head("/scenes/../Cargo.toml").await;
    assert!(head.contains("404") || head.contains("400"), "{head}");
    server.shutdown().await.unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
