//! The virtual-joystick condition through a real server (the shipped model and the shipped clips
//! beside it, on 127.0.0.1:0): the hello chooses the condition, a stick walks the avatar forward,
//! faster at full deflection, sideways and backwards with alternating contacts; releasing it
//! stops within a second; abrupt stick changes never jump more per frame than the clips do; bad
//! sticks are refused naming the field; a realtime session walks; the tap records the
//! condition and the stick; a resumed joystick session keeps its condition; and `baseline
//! build` rebuilds the shipped clip file from the data.

#![allow(clippy::unwrap_used)]

mod ws;

use glam::{Quat, Vec2, Vec3};
use touchwalker_motion::AvatarFrame;
use touchwalker_proto::{
    ClientHello, ClientMessage, Condition, Encoding, EventCode, Input, Mode, Pose, ServerHello, ServerMessage,
};
use touchwalker_server::serve::baseline::ClipSet;
use touchwalker_server::serve::baseline::clips::{BuildOptions, build};
use touchwalker_server::serve::{Hooks, Tap, TapEvent};
use ws::{Client, TestServer, config, hello, repo};

fn joystick_hello(mode: Mode) -> ClientHello {
    ClientHello { condition: Some(Condition::Joystick), ..hello(mode) }
}

fn stick_input(seq: u64, stick: [f32; 2], turn_rad: Option<f32>) -> ClientMessage {
    ClientMessage::Input(Input {
        seq,
        client_time_ms: seq as f64,
        left: None,
        right: None,
        turn_rad,
        frame_tick: None,
        stick: Some(stick),
    })
}

/// A lockstep joystick session: one pose per stick, in order.
struct Session {
    client: Client,
    hello: ServerHello,
    seq: u64,
    poses: Vec<Pose>,
}

impl Session {
    async fn open(server: &TestServer) -> Self {
        let mut client = server.connect(Encoding::MessagePack).await;
        let hello = client.hello_with(joystick_hello(Mode::Lockstep)).await.expect("a joystick hello is accepted");
        let poses = vec![hello.pose.clone()];
        Self { client, hello, seq: 0, poses }
    }

    /// Holds `stick` (and turns by `turn_rad` per step) for `steps` steps.
    async fn hold(&mut self, stick: [f32; 2], turn_rad: Option<f32>, steps: usize) {
        for _ in 0..steps {
            self.client.send(&stick_input(self.seq, stick, turn_rad)).await;
            self.seq += 1;
            let pose = self.client.recv_pose().await;
            self.poses.push(pose);
        }
    }

    fn last(&self) -> &Pose {
        self.poses.last().unwrap()
    }
}

fn frame(pose: &Pose) -> AvatarFrame {
    AvatarFrame { origin_m: Vec2::from(pose.avatar.origin_m), heading_rad: pose.avatar.heading_rad }
}

/// Where `to` is in `from`'s avatar frame (x = left, z = front).
fn moved(from: &Pose, to: &Pose) -> Vec2 {
    frame(from).local_from_world_ground(Vec2::from(to.avatar.origin_m))
}

/// How often each foot's contact flag switches over `poses`.
fn contact_switches(poses: &[Pose]) -> [usize; 2] {
    [0, 1].map(|s| poses.windows(2).filter(|w| w[0].contacts[s] != w[1].contacts[s]).count())
}

fn root(pose: &Pose) -> Vec3 {
    Vec3::from(pose.root_position_m)
}

fn angle(a: [f32; 4], b: [f32; 4]) -> f32 {
    2.0 * Quat::from_array(a).dot(Quat::from_array(b)).abs().min(1.0).acos()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stick_pushed_forward_walks_forward_and_faster_at_full_deflection() {
    let server = TestServer::start(config(), Hooks::default()).await;
    let mut plain = server.connect(Encoding::Json).await;
    let touchwalker = plain.hello(Mode::Lockstep).await;
    assert_eq!(touchwalker.condition, Condition::Touchwalker, "a hello without a condition gets TouchWalker");
    let mut half = Session::open(&server).await;
    assert_eq!(half.hello.condition, Condition::Joystick);
    assert_eq!(half.hello.skeleton, touchwalker.skeleton, "both conditions pose the same skeleton");
    assert_eq!(half.hello.limits, touchwalker.limits);
    half.hold([0.0, 0.5], None, 300).await;
    let walked = moved(&half.poses[0], half.last());
    assert!(walked.y >= 1.5, "half deflection for 10 s walks {walked} (x left, z front)");
    assert!(walked.x.abs() < 0.1 * walked.y, "and straight: {walked}");
    let switches = contact_switches(&half.poses[30..]);
    assert!(switches.iter().all(|&n| n >= 10), "each foot lands and lifts again and again: {switches:?}");
    let both_up_or_down = half.poses[30..].iter().filter(|p| p.contacts[0] && p.contacts[1]).count();
    assert!(both_up_or_down < 270, "the feet alternate rather than stand together");
    let mut full = Session::open(&server).await;
    full.hold([0.0, 1.0], None, 300).await;
    let ran = moved(&full.poses[0], full.last());
    assert!(ran.y > 1.5 * walked.y, "full deflection {ran} is faster than half {walked}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn left_side_steps_back_walks_backwards_and_release_stops_within_a_second() {
    let server = TestServer::start(config(), Hooks::default()).await;
    let mut side = Session::open(&server).await;
    // The stick's x points to the avatar's right: left is -x.
    side.hold([-0.5, 0.0], None, 150).await;
    let stepped = moved(&side.poses[0], side.last());
    assert!(stepped.x > 1.0 && stepped.y.abs() < 0.2 * stepped.x, "pushed left side-steps left: {stepped}");
    let heading = side.last().avatar.heading_rad - side.poses[0].avatar.heading_rad;
    assert!(heading.abs() < 1e-4, "the control frame does not turn without a turn: {heading} rad");
    assert!(contact_switches(&side.poses[30..]).iter().all(|&n| n >= 4));

    let mut back = Session::open(&server).await;
    back.hold([0.0, -0.5], None, 150).await;
    let backed = moved(&back.poses[0], back.last());
    assert!(backed.y < -1.0 && backed.x.abs() < 0.2 * -backed.y, "pulled back walks backwards: {backed}");
    assert!(contact_switches(&back.poses[30..]).iter().all(|&n| n >= 4));

    let released_at = back.poses.len();
    back.hold([0.0, 0.0], None, 45).await;
    let after_a_second = &back.poses[released_at + 29..];
    for pair in after_a_second.windows(2) {
        let step = (root(&pair[1]) - root(&pair[0])).length();
        assert!(step < 1e-4, "still 1 s after the release: {step} m per frame at tick {}", pair[1].tick);
    }
    let slid = moved(&back.poses[released_at - 1], after_a_second.last().unwrap());
    assert!(slid.length() < 0.5, "it stops within half a metre: {slid}");
    server.shutdown().await.unwrap();
}

/// The largest per-frame change the clips themselves hold: pelvis travel (m) and any joint's
/// local rotation (rad), over consecutive frames and the loop seam.
fn clip_steps() -> (f32, f32) {
    let set = ClipSet::load(&repo().join("models/joystick-clips.json.gz")).unwrap();
    let (mut travel, mut turn) = (0.0f32, 0.0f32);
    for clip in &set.clips {
        for i in 0..clip.frames {
            let j = (i + 1) % clip.frames;
            let path = Vec2::from(clip.path_m[i + 1]) - Vec2::from(clip.path_m[i]);
            let rise = clip.pelvis_height_m[j] - clip.pelvis_height_m[i];
            travel = travel.max(path.extend(rise).length());
            for (a, b) in clip.rotations[i].iter().zip(&clip.rotations[j]).skip(1) {
                turn = turn.max(angle(*a, *b));
            }
        }
    }
    (travel, turn)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn abrupt_stick_changes_and_turns_never_jump_more_than_the_clips_do() {
    let server = TestServer::start(config(), Hooks::default()).await;
    let mut session = Session::open(&server).await;
    let turn = session.hello.limits.max_turn_rad_per_tick;
    for (stick, turn_rad) in [
        ([0.0, 0.5], None),
        ([-1.0, 0.0], None),
        ([0.0, 1.0], Some(turn)),
        ([0.0, -0.7], None),
        ([0.7, 0.7], Some(-turn)),
        ([0.0, 0.0], None),
        ([0.0, 1.0], None),
        ([0.0, -1.0], None),
        ([0.0, 0.0], None),
    ] {
        session.hold(stick, turn_rad, 40).await;
    }
    let (clip_travel, clip_turn) = clip_steps();
    // Clips play at most 1.3 times as fast as captured (`player::RATE_RANGE`).
    let rate = touchwalker_server::serve::baseline::player::RATE_RANGE.1;
    let (mut travel, mut joint) = (0.0f32, 0.0f32);
    for pair in session.poses.windows(2) {
        travel = travel.max((root(&pair[1]) - root(&pair[0])).length());
        for (a, b) in pair[0].local_rotations.iter().zip(&pair[1].local_rotations).skip(1) {
            joint = joint.max(angle(*a, *b));
        }
    }
    assert!(travel <= rate * clip_travel, "root: {travel} m per frame, the clips {clip_travel} m");
    assert!(joint <= rate * clip_turn, "joints: {joint} rad per frame, the clips {clip_turn} rad");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_sticks_and_the_other_conditions_inputs_are_refused_naming_the_field() {
    let server = TestServer::start(config(), Hooks::default()).await;
    let mut session = Session::open(&server).await;
    for (message, says) in [
        (stick_input(0, [0.9, 0.9], None), "outside the unit disk"),
        (stick_input(1, [f32::INFINITY, 0.0], None), "not finite"),
        (
            ClientMessage::Input(Input { left: Some([0.1, 0.2]), ..input_of(stick_input(2, [0.0, 0.5], None)) }),
            "left and right must be null",
        ),
    ] {
        session.client.send(&message).await;
        let event = session.client.recv_event().await;
        assert_eq!(event.code, EventCode::BadInput, "{event:?}");
        assert!(event.message.contains(says), "{}", event.message);
    }
    session.seq = 3;
    session.hold([0.0, 0.5], None, 1).await;
    assert_eq!(session.last().tick, 1, "refused inputs did not step; the next one did");

    let mut plain = server.connect(Encoding::Json).await;
    plain.hello(Mode::Lockstep).await;
    plain.send(&stick_input(0, [0.0, 0.5], None)).await;
    let event = plain.recv_event().await;
    assert!(event.code == EventCode::BadInput && event.message.contains("stick"), "{event:?}");

    let mut unknown = server.connect(Encoding::Json).await;
    unknown
        .send_frame(touchwalker_proto::WireFrame::Text(
            r#"{"type":"hello","protocol":1,"client":"x","mode":"lockstep","condition":"vr"}"#.into(),
        ))
        .await;
    let closed = unknown.until_close().await;
    assert_eq!(closed.code, Some(touchwalker_proto::close::BAD_HELLO));
    assert!(closed.reason.contains("vr"), "{}", closed.reason);
    server.shutdown().await.unwrap();
}

fn input_of(message: ClientMessage) -> Input {
    match message {
        ClientMessage::Input(input) => input,
        other => panic!("{other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_realtime_joystick_session_walks_and_the_tap_records_condition_and_stick() {
    let (tap, events) = Tap::channel(4096);
    let server = TestServer::start(config(), Hooks { tap: Some(tap) }).await;
    let mut joystick = server.connect(Encoding::MessagePack).await;
    let start = joystick.hello_with(joystick_hello(Mode::Realtime)).await.unwrap();
    let mut seq = 0;
    let mut last = start.pose.clone();
    while last.tick < 60 {
        joystick.send(&stick_input(seq, [0.0, 0.5], None)).await;
        seq += 1;
        if let ServerMessage::Pose(pose) = joystick.recv().await {
            last = pose;
        }
    }
    assert!(moved(&start.pose, &last).y > 0.5, "a realtime joystick session walks: {}", moved(&start.pose, &last));
    joystick.send(&ClientMessage::Bye(touchwalker_proto::Bye { reason: "done".into() })).await;
    joystick.until_close().await;
    server.shutdown().await.unwrap();
    let events: Vec<TapEvent> = events.try_iter().collect();
    assert!(
        matches!(&events[0], TapEvent::SessionStarted { condition: Condition::Joystick, model, .. }
            if model.starts_with("joystick-clips.json.gz")),
        "the tap records the condition and its motion source: {:?}",
        events[0]
    );
    let sticks = events
        .iter()
        .filter(|e| matches!(e, TapEvent::Frame { input: Some(Input { stick: Some([x, y]), .. }), .. } if *x == 0.0 && *y == 0.5))
        .count();
    assert!(sticks > 0, "the frames keep the wire input with its stick");
}

#[test]
fn the_documented_build_command_rebuilds_the_shipped_clips_exactly() {
    let data = repo().join("../shared/data/bandai-namco-locomotion");
    let shipped = ClipSet::load(&repo().join("models/joystick-clips.json.gz")).unwrap();
    let kinds = ["walk", "walk-back", "walk-left", "walk-right", "run", "dash"];
    let options = BuildOptions {
        inputs: kinds.iter().map(|k| data.join(format!("dataset-1_{k}_active_001.bvh.gz"))).collect(),
        idle: Some(data.join("dataset-2_walk_normal_001.bvh.gz")),
        profile: "bandai".into(),
        sidecar: repo().join("models/motionnet.json"),
        built_by: shipped.built_by.clone(),
    };
    let built = build(&options).unwrap();
    assert_eq!(built, shipped, "models/README.md's command makes models/joystick-clips.json.gz");
    assert!(shipped.licence.contains("CC BY-NC 4.0") && shipped.attribution.contains("Bandai Namco"));
    let without_dash = BuildOptions { inputs: options.inputs[..5].to_vec(), ..options };
    let err = build(&without_dash).unwrap_err().to_string();
    assert!(err.contains("Dash"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resumed_joystick_session_keeps_its_condition_and_continues_bit_for_bit() {
    let server = TestServer::start(config(), Hooks::default()).await;
    let mut reference = Session::open(&server).await;
    reference.hold([0.3, 0.6], Some(0.02), 60).await;
    let mut first = Session::open(&server).await;
    first.hold([0.3, 0.6], Some(0.02), 30).await;
    let (token, tick) = (first.hello.resume_token.clone(), first.last().tick);
    drop(first.client); // the network goes away without a close
    let mut client = server.connect(Encoding::Json).await;
    // A resuming hello need not repeat the condition: the session keeps its own.
    let resumed = client.hello_with(ClientHello { resume_token: Some(token), ..hello(Mode::Lockstep) }).await.unwrap();
    assert!(resumed.resumed);
    assert_eq!(resumed.condition, Condition::Joystick);
    assert_eq!(resumed.pose.tick, tick);
    let mut second = Session { client, hello: resumed, seq: 30, poses: Vec::new() };
    second.hold([0.3, 0.6], Some(0.02), 30).await;
    let timeless = |p: &Pose| Pose { server_time_ms: 0, client_time_ms: None, ..p.clone() };
    assert_eq!(timeless(second.last()), timeless(reference.last()), "the resumed walk equals the uninterrupted one");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorded_joystick_session_keeps_its_condition_and_sticks_and_replays_bit_for_bit() {
    use touchwalker_server::record::{Target, replay, store};
    use touchwalker_server::serve::baseline::ClipSource;

    let path = std::env::temp_dir().join(format!("touchwalker-joystick-record-{}.db", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let config = touchwalker_server::serve::Config { record: path.display().to_string(), ..config() };
    let recorder = touchwalker_server::record::start(&config).unwrap().expect("recording is on");
    let server = TestServer::start(config, Hooks { tap: Some(recorder.tap()) }).await;
    let mut session = Session::open(&server).await;
    let sticks = [[0.0, 0.5], [-0.7, 0.2], [0.0, -0.6], [0.0, 0.0]];
    for stick in sticks {
        session.hold(stick, Some(0.03), 20).await;
    }
    let id = session.hello.session_id.clone();
    session.client.send(&ClientMessage::Bye(touchwalker_proto::Bye { reason: "done".into() })).await;
    session.client.until_close().await;
    server.shutdown().await.unwrap();
    tokio::task::spawn_blocking(move || recorder.finish()).await.unwrap();

    let mut store = Target::Sqlite(path.clone()).open().unwrap();
    let summary = store::find_session(store.as_mut(), &id).unwrap();
    assert_eq!(summary.session.condition, "joystick");
    assert!(summary.session.model_name.starts_with("joystick-clips"), "{:?}", summary.session);
    let model = store.model(&summary.session.model_name, &summary.session.model_hash).unwrap();
    let model = model.expect("the recording describes the clips' skeleton, so the session exports");
    let frames = store.frames(&id).unwrap();
    let bvh = touchwalker_server::record::export::to_bvh(&model, &frames).expect("a joystick session exports as BVH");
    assert!(bvh.starts_with("HIERARCHY") && bvh.contains("Frames: 80"), "{}", &bvh[..bvh.len().min(200)]);
    assert_eq!(frames.len(), 80);
    assert_eq!(frames[25].stick, Some([0.7, 0.2]), "the stick as the source applied it (avatar frame: x left)");
    let set = ClipSet::load(&repo().join("models/joystick-clips.json.gz")).unwrap();
    let mut clips = ClipSource::new(&set, "joystick-clips.json.gz", session.hello.limits.max_turn_rad_per_tick);
    let report = replay::replay_with(&mut clips, Condition::Joystick, &frames);
    assert!(report.bit_identical, "{}", report.describe());
    let _ = std::fs::remove_file(&path);
}
