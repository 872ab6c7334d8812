//! A participant's avatar does not depend on who else is connected: realtime sessions walking
//! differently, stepped together in the server's batches with the served int8 model and
//! recorded, each replay alone (`touchwalker-server replay`, a batch of one) to the poses the
//! server recorded for them.

// Helpers outside `#[test]` functions: a panic there is a test failure too.
#![allow(clippy::unwrap_used)]

mod ws;

use std::collections::HashSet;
use std::process::Command;
use std::time::Duration;

use touchwalker_proto::{Bye, ClientMessage, Encoding, Mode, ServerMessage};
use touchwalker_server::record::{self, Recorder, Target};
use touchwalker_server::runtime::synthetic::SyntheticWalk;
use touchwalker_server::serve::{Config, Hooks};
use ws::{TestServer, repo, walk_input};

/// Poses each session walks.
const POSES: usize = 90;
/// What replay may differ by: float rounding, far below anything a participant could see.
const ROTATION_RAD: f64 = 1e-4;
const ROOT_M: f64 = 1e-5;

/// One realtime session: sends the next input as each pose arrives (as the bot does), then bye.
async fn walk(server: &TestServer, walk: SyntheticWalk, phase: u64) -> String {
    let mut client = server.connect(Encoding::Json).await;
    let session_id = client.hello(Mode::Realtime).await.session_id;
    let mut seq = 0;
    client.send(&walk_input(&walk, phase, seq)).await;
    let mut poses = 0;
    while poses < POSES {
        if let ServerMessage::Pose(pose) = client.recv().await {
            poses += 1;
            seq += 1;
            client.send(&walk_input(&walk, phase + pose.tick, seq)).await;
        }
    }
    client.send(&ClientMessage::Bye(Bye { reason: "done".into() })).await;
    let _ = client.until_close().await;
    session_id
}

#[test]
fn realtime_sessions_stepped_in_one_batch_replay_alone_to_their_recorded_poses() {
    let dir = std::env::temp_dir().join(format!("touchwalker-batch-isolation-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let db = dir.join("recording.db");
    let config = Config { model: repo().join("models/motionnet-int8.onnx"), ..ws::config() };
    assert!(config.model.ends_with(Config::default().model), "the model `serve` runs by default");
    let target = Target::parse(db.to_str().unwrap());
    let recorder =
        Recorder::start(target.open().unwrap(), record::run_row(&config), Duration::from_millis(50), 4096).unwrap();
    let tap = recorder.tap();
    // Four sessions that ask for different things: two walking at different phases, one turning,
    // one slower with a wider stance.
    let gaits = [
        (SyntheticWalk::default(), 0),
        (SyntheticWalk::default(), 11),
        (SyntheticWalk { turn_rad: 0.05, ..SyntheticWalk::default() }, 5),
        (SyntheticWalk { speed_m_per_s: 0.6, half_width_m: 0.16, ..SyntheticWalk::default() }, 3),
    ];
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let sessions = runtime.block_on(async {
        let server = TestServer::start(config, Hooks { tap: Some(tap) }).await;
        let walked = futures_util::future::join_all(gaits.iter().map(|(gait, phase)| walk(&server, *gait, *phase)));
        let sessions = tokio::time::timeout(ws::HANG_GUARD, walked).await.expect("the sessions walk");
        server.shutdown().await.unwrap();
        sessions
    });
    let summary = recorder.finish();
    assert_eq!(summary.frames_lost, 0);

    // They were stepped together: every session has ticks that each of the others shares.
    let mut store = target.open().unwrap();
    let times: Vec<HashSet<i64>> =
        sessions.iter().map(|id| store.frames(id).unwrap().iter().map(|f| f.server_time_ms).collect()).collect();
    drop(store);
    let shared = times.iter().skip(1).fold(times[0].clone(), |all, t| all.intersection(t).copied().collect());
    assert!(shared.len() >= POSES / 2, "the four sessions shared only {} ticks", shared.len());

    for session in &sessions {
        let output = Command::new(env!("CARGO_BIN_EXE_touchwalker-server"))
            .args(["replay", "--db", db.to_str().unwrap(), "--session", session, "--json"])
            .current_dir(repo())
            .output()
            .unwrap();
        assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
        let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
        let number = |key: &str| report[key].as_f64().unwrap_or_else(|| panic!("{key} in {report}"));
        let (replayed, frames) = (number("replayed"), number("frames"));
        let (rotation, root) = (number("max_rotation_rad"), number("max_root_m"));
        eprintln!(
            "session {session}: {replayed} of {frames} frames replayed, {} bit for bit; rotation {rotation:e} rad, root {root:e} m",
            number("identical")
        );
        assert!(replayed >= POSES as f64 && replayed == frames, "{report}");
        assert!(
            rotation <= ROTATION_RAD && root <= ROOT_M && number("contact_mismatches") == 0.0,
            "session {session} replayed alone is {rotation} rad and {root} m off the poses it was served \
             beside the others"
        );
    }
}
