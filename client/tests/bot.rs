//! The bot and the native protocol client against a real server (the release binary, the
//! shipped model): realtime tick delivery, every gait walking the model the way it should, both
//! encodings, resuming after a dropped connection, and the joystick condition's stick following
//! the gaits' paths.

mod common;

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use common::Server;
use glam::Vec2;
use touchwalker_client::FeetInput;
use touchwalker_client::native::Connection;
use touchwalker_client::proto::Mode;
use touchwalker_client::protocol::{ClientConfig, ProtocolClient, Received};

/// Runs `touchwalker-client bot` with `args` and returns its JSON report.
fn bot(server: &Server, name: &str, args: &[&str]) -> serde_json::Value {
    let json = std::env::temp_dir().join(format!("touchwalker-bot-{name}-{}.json", std::process::id()));
    let output = Command::new(env!("CARGO_BIN_EXE_touchwalker-client"))
        .args(["bot", "--url", &server.ws_url(), "--json"])
        .arg(&json)
        .args(args)
        .output()
        .expect("the bot runs");
    let stdout = String::from_utf8_lossy(&output.stdout);
    eprintln!("{stdout}{}", String::from_utf8_lossy(&output.stderr));
    assert!(output.status.success(), "the bot failed: {stdout}");
    let report = std::fs::read_to_string(&json).expect("the bot wrote its JSON report");
    let _ = std::fs::remove_file(PathBuf::from(&json));
    serde_json::from_str(&report).expect("the report is JSON")
}

fn number(report: &serde_json::Value, path: &[&str]) -> f64 {
    let value = path.iter().fold(report, |v, key| match key.parse::<usize>() {
        Ok(i) => &v[i],
        Err(_) => &v[key],
    });
    value.as_f64().unwrap_or_else(|| panic!("{path:?} is not a number in {report}"))
}

#[test]
fn a_realtime_bot_receives_at_least_99_percent_of_the_ticks_over_10_seconds() {
    let _turn = common::one_at_a_time();
    let server = Server::start(&[]);
    let report = bot(&server, "realtime", &["--gait", "walk", "--sessions", "2", "--seconds", "10"]);
    assert!(number(&report, &["pose_ratio"]) >= 0.99, "{report}");
    assert_eq!(number(&report, &["errors"]), 0.0, "{report}");
    assert!(number(&report, &["latency_ms", "count"]) > 250.0, "latency measured for most inputs: {report}");
    assert!(number(&report, &["latency_ms", "p50"]) < 100.0, "{report}");
    assert!(number(&report, &["server", "ticks"]) >= 290.0, "the server's /metrics figures are read: {report}");
    let forward = number(&report, &["per_session", "0", "displacement_m", "1"]);
    assert!(forward > 5.0, "10 s of walking moves the avatar forward: {forward} m");
}

/// A just-in-time bot sends each input a lead before the deadline its poses name, so most inputs
/// make the tick they aim at and wait a few milliseconds, not half a tick.
#[test]
fn a_just_in_time_bot_makes_the_next_tick_with_most_of_its_inputs() {
    let _turn = common::one_at_a_time();
    let server = Server::start(&[]);
    let report = bot(&server, "just-in-time", &["--gait", "walk", "--seconds", "4", "--send-at", "just-in-time"]);
    assert_eq!(report["send_at"], "just-in-time", "{report}");
    let (made, missed) = (number(&report, &["inputs_on_time"]), number(&report, &["inputs_missed_tick"]));
    assert!(made >= 60.0 && made >= 4.0 * missed, "{made} inputs made their tick, {missed} missed: {report}");
    assert!(number(&report, &["latency_ms", "p50"]) < 20.0, "{report}");
}

/// Lockstep runs of each gait, with what each must do to the avatar (in its starting frame:
/// x = left, z = front).
#[test]
fn every_gait_moves_the_model_the_way_it_should() {
    let _turn = common::one_at_a_time();
    let server = Server::start(&["--max-sessions", "16"]);
    let run = |gait: &str, encoding: &str| {
        let report = bot(
            &server,
            gait,
            &["--gait", gait, "--lockstep", "--seconds", "3", "--input-hz", "100", "--encoding", encoding],
        );
        assert_eq!(number(&report, &["errors"]), 0.0, "{gait}: {report}");
        assert!(number(&report, &["pose_ratio"]) >= 0.99, "{gait}: every lockstep input gets its pose: {report}");
        let session = &report["per_session"][0];
        let moved = Vec2::new(
            number(session, &["displacement_m", "0"]) as f32,
            number(session, &["displacement_m", "1"]) as f32,
        );
        (moved, number(session, &["turned_rad"]) as f32)
    };
    let (walk, _) = run("walk", "msgpack");
    assert!(walk.y > 2.0 && walk.x.abs() < 0.5 * walk.y, "walk goes forward: {walk}");
    let (run_, _) = run("run", "json");
    assert!(run_.y > walk.y, "run goes forward faster than walk: {run_} vs {walk}");
    let (back, _) = run("back", "msgpack");
    assert!(back.y < -1.0 && back.x.abs() < back.y.abs(), "back goes backwards: {back}");
    let (side, _) = run("side", "msgpack");
    assert!(side.x.abs() > 1.0 && side.y.abs() < side.x.abs(), "side steps go sideways: {side}");
    let (_, turned) = run("turn", "msgpack");
    assert!(turned.abs() > 1.0, "turning with the joystick turns the avatar: {turned} rad");
}

/// The joystick condition follows each gait's path at its speed: the gaits ask for 1.2 m/s
/// forward, 3 m/s running, 0.6 m/s backwards and 0.4 m/s to the left.
#[test]
fn the_joystick_bot_follows_every_gaits_path_with_the_stick() {
    let _turn = common::one_at_a_time();
    let server = Server::start(&["--max-sessions", "16"]);
    let run = |gait: &str| {
        let args = ["--condition", "joystick", "--gait", gait, "--lockstep", "--seconds", "4", "--tracks"];
        let report = bot(&server, &format!("joystick-{gait}"), &args);
        assert_eq!(report["condition"], "joystick", "{report}");
        assert_eq!(number(&report, &["errors"]), 0.0, "{gait}: {report}");
        let session = &report["per_session"][0];
        let track = &session["track"];
        let (poses, inputs) =
            (track["poses"].as_array().map_or(0, Vec::len), track["inputs"].as_array().map_or(0, Vec::len));
        // One pose per lockstep input; the last input's may still be in flight at the deadline.
        assert!(inputs > 100 && (poses == inputs || poses + 1 == inputs), "{poses} poses for {inputs} inputs");
        assert!(track["inputs"][10]["stick"].is_array(), "inputs carry the stick: {}", track["inputs"][10]);
        let moved = Vec2::new(
            number(session, &["displacement_m", "0"]) as f32,
            number(session, &["displacement_m", "1"]) as f32,
        );
        (moved, number(session, &["turned_rad"]) as f32)
    };
    let (walk, _) = run("walk");
    assert!((walk.y - 1.2 * 4.0).abs() < 0.8 && walk.x.abs() < 0.1, "walk: {walk}");
    let (run_, _) = run("run");
    assert!(run_.y > 1.8 * walk.y, "run: {run_} vs walk {walk}");
    let (back, _) = run("back");
    assert!((back.y + 0.6 * 4.0).abs() < 0.5 && back.x.abs() < 0.1, "back: {back}");
    let (side, _) = run("side");
    assert!((side.x - 0.4 * 4.0).abs() < 0.4 && side.y.abs() < 0.1, "side steps left: {side}");
    let (_, turned) = run("turn");
    assert!(turned.abs() > 1.0, "the facing stick turns it: {turned} rad");
}

#[test]
fn a_dropped_connection_resumes_the_session_where_it_was() {
    let _turn = common::one_at_a_time();
    let server = Server::start(&[]);
    let runtime = tokio::runtime::Runtime::new().expect("a tokio runtime");
    runtime.block_on(resume(&server));
}

async fn resume(server: &Server) {
    let origin = Instant::now();
    let now_ms = move || origin.elapsed().as_secs_f64() * 1e3;
    let mut config = ClientConfig::new("resume-test");
    config.mode = Mode::Lockstep;
    let mut client = ProtocolClient::new(config);
    let (mut connection, resumed) = Connection::open(&server.ws_url(), &mut client, now_ms).await.expect("connects");
    assert!(!resumed);
    let session_id = client.server().map(|s| s.session_id.clone());
    let step = |i: u32| FeetInput { feet: [Some(Vec2::new(0.1, 0.3 - 0.04 * (i % 15) as f32)), None], turn_rad: None };
    let mut ticks = Vec::new();
    for i in 0..10 {
        connection.send(client.input_frame(&step(i), now_ms()).expect("input")).await.expect("sends");
        let received = loop {
            // The server's clock probes come whenever they are due: each is echoed at once.
            match client.receive(connection.next_frame().await.expect("a frame"), now_ms()).expect("decodes") {
                Received::ClockProbe { reply } => connection.send(reply).await.expect("echoes"),
                received => break received,
            }
        };
        assert!(matches!(received, Received::Pose { .. }), "expected a pose, got {received:?}");
        ticks.push(client.pose().map(|p| p.tick));
    }
    // Drop the socket without a close, as a tablet walking out of Wi-Fi range would.
    drop(connection);
    client.disconnected();
    let (mut connection, resumed) = Connection::open(&server.ws_url(), &mut client, now_ms).await.expect("reconnects");
    assert!(resumed, "the second hello resumes");
    assert_eq!(client.server().map(|s| s.session_id.clone()), session_id, "the same session");
    assert_eq!(client.server().and_then(|s| s.last_input_seq), Some(10));
    connection.send(client.input_frame(&step(10), now_ms()).expect("input")).await.expect("sends");
    let pose = loop {
        if let Received::Pose { .. } =
            client.receive(connection.next_frame().await.expect("a frame"), now_ms()).expect("decodes")
        {
            break client.pose().cloned().expect("a pose");
        }
    };
    assert_eq!((pose.tick, pose.input_seq), (11, Some(11)), "the session continues from tick {:?}", ticks.last());
}

#[test]
fn a_written_trace_replays_through_the_bot() {
    let _turn = common::one_at_a_time();
    let trace = std::env::temp_dir().join(format!("touchwalker-trace-walk-{}.jsonl", std::process::id()));
    let written = Command::new(env!("CARGO_BIN_EXE_touchwalker-client"))
        .args(["trace", "--gait", "walk", "--seconds", "5", "--out"])
        .arg(&trace)
        .output()
        .expect("the trace command runs");
    assert!(written.status.success(), "{}", String::from_utf8_lossy(&written.stderr));
    let server = Server::start(&[]);
    let trace_arg = trace.to_string_lossy().into_owned();
    let report = bot(&server, "trace", &["--trace", &trace_arg, "--lockstep", "--seconds", "2", "--input-hz", "100"]);
    let _ = std::fs::remove_file(&trace);
    assert_eq!(number(&report, &["errors"]), 0.0, "{report}");
    let forward = number(&report, &["per_session", "0", "displacement_m", "1"]);
    assert!(forward > 2.0, "the replayed walk moves the avatar forward: {forward} m");
    assert!(report["touches"].as_str().is_some_and(|t| t.starts_with("trace")), "{report}");
}

/// A realtime tick with no new input reuses the latest with its feet kept on the ground; before
/// that, side steps sent at 10 Hz turned into forward walking (0.2 m left, 2.9 m forward in 5 s).
#[test]
fn side_steps_stay_sideways_when_inputs_come_slower_than_the_ticks() {
    let _turn = common::one_at_a_time();
    let server = Server::start(&[]);
    let report = bot(&server, "slow-side", &["--gait", "side", "--input-hz", "10", "--seconds", "5"]);
    assert_eq!(number(&report, &["errors"]), 0.0, "{report}");
    let session = &report["per_session"][0];
    let (left, forward) = (number(session, &["displacement_m", "0"]), number(session, &["displacement_m", "1"]));
    assert!(left > 1.0 && left > forward.abs(), "side steps at 10 Hz: {left:.2} m left, {forward:.2} m forward");
}
