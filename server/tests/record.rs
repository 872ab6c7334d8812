//! Study recording end to end, against the real `touchwalker-server serve` process with the
//! shipped model and clients over real sockets: a SIGTERM with live sessions loses no frame; a
//! SIGKILL loses at most the last second, leaves a recording that opens, and the next start marks
//! the cut sessions interrupted; a full disk degrades /healthz while sessions go on; exported BVH
//! parses back to the recorded poses, CSV and touch traces have a row per frame or input; replay
//! of a lockstep recording is bit for bit, across a dropped connection and its resume, both of
//! which are recorded as events. Every test runs on SQLite; the PostgreSQL twins run
//! where `TOUCHWALKER_TEST_POSTGRES` names a server (`scripts/with-postgres.sh` starts one).

// Helpers outside `#[test]` functions: a panic there is a test failure too.
#![allow(clippy::unwrap_used)]

mod ws;

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};
use touchwalker_proto::{
    Bye, ClientHello, ClientMessage, Encoding, Event, EventCode, Mark, Mode, PROTOCOL_VERSION, Pose, ServerMessage,
    WireFrame,
};
use touchwalker_server::record::rows::FrameRow;
use touchwalker_server::record::store::find_session;
use touchwalker_server::record::{Recorder, SessionFilter, Target, export, replay};
use touchwalker_server::runtime::synthetic::SyntheticWalk;
use touchwalker_server::runtime::{Engine, EngineOptions, Model};
use touchwalker_server::serve::{self, Config, Hooks};
use ws::walk_input;

/// Guards every wait so a broken server fails the test instead of hanging it.
const HANG_GUARD: Duration = Duration::from_secs(60);

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("touchwalker-record-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A fresh database on the test PostgreSQL server, if there is one.
fn postgres_target(name: &str) -> Option<String> {
    let Ok(base) = std::env::var("TOUCHWALKER_TEST_POSTGRES") else {
        eprintln!(
            "TOUCHWALKER_TEST_POSTGRES is not set: the PostgreSQL twin of `{name}` did not run (scripts/with-postgres.sh)"
        );
        return None;
    };
    let db = format!("tw_{name}_{}", std::process::id());
    let mut admin = postgres::Client::connect(&base, postgres::NoTls).unwrap();
    admin.batch_execute(&format!("DROP DATABASE IF EXISTS {db}")).unwrap();
    admin.batch_execute(&format!("CREATE DATABASE {db}")).unwrap();
    let (prefix, _) = base.rsplit_once('/').unwrap();
    Some(format!("{prefix}/{db}"))
}

/// `touchwalker-server serve` as a process, recording to `record`.
struct Server {
    child: Child,
    address: SocketAddr,
    log: Arc<Mutex<Vec<String>>>,
}

impl Server {
    fn start(record: &str) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_touchwalker-server"))
            .args(["serve", "--listen", "127.0.0.1:0", "--threads", "1", "--record", record])
            .current_dir(repo())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
        let mut seen = Vec::new();
        let address: SocketAddr = loop {
            let line = lines.next().unwrap_or_else(|| panic!("the server logs its address: {seen:#?}")).unwrap();
            if let Some(rest) = line.split("address=").nth(1) {
                break rest.split_whitespace().next().unwrap().parse().unwrap();
            }
            seen.push(line);
        };
        let log = Arc::new(Mutex::new(seen));
        let sink = Arc::clone(&log);
        std::thread::spawn(move || {
            for line in lines.map_while(Result::ok) {
                sink.lock().unwrap().push(line);
            }
        });
        Self { child, address, log }
    }

    fn signal(&self, name: &str) {
        let status = Command::new("kill").args([&format!("-{name}"), &self.child.id().to_string()]).status().unwrap();
        assert!(status.success());
    }

    /// Waits for the process; whether it exited successfully, and its log.
    fn wait(mut self) -> (bool, Vec<String>) {
        let status = self.child.wait().unwrap();
        std::thread::sleep(Duration::from_millis(100));
        (status.success(), self.log.lock().unwrap().clone())
    }
}

struct Ws {
    ws: WebSocketStream<MaybeTlsStream<TcpStream>>,
}

impl Ws {
    async fn connect(address: SocketAddr) -> Self {
        let (ws, _) = tokio_tungstenite::connect_async(format!("ws://{address}/ws")).await.unwrap();
        Self { ws }
    }

    async fn send(&mut self, message: &ClientMessage) -> bool {
        let WireFrame::Text(text) = touchwalker_proto::encode(message, Encoding::Json).unwrap() else {
            unreachable!("JSON is text")
        };
        self.ws.send(Message::Text(text.into())).await.is_ok()
    }

    /// The next message; `None` once the connection is closed or broken.
    async fn next(&mut self) -> Option<ServerMessage> {
        loop {
            match tokio::time::timeout(HANG_GUARD, self.ws.next()).await.expect("the server answers") {
                Some(Ok(Message::Text(t))) => {
                    return Some(
                        touchwalker_proto::decode(&WireFrame::Text(t.as_str().into()), Encoding::Json).unwrap(),
                    );
                }
                Some(Ok(Message::Close(_))) | Some(Err(_)) | None => return None,
                Some(Ok(_)) => {}
            }
        }
    }

    async fn hello(&mut self, mode: Mode, participant: &str) -> String {
        let hello = ClientHello {
            protocol: PROTOCOL_VERSION,
            token: None,
            client: "record-test".into(),
            participant: Some(participant.into()),
            session_label: Some(format!("{mode:?}")),
            mode,
            resume_token: None,
            condition: None,
            clock_probes: false,
        };
        self.send(&ClientMessage::Hello(hello)).await;
        match self.next().await {
            Some(ServerMessage::Hello(h)) => h.session_id,
            other => panic!("expected a hello, got {other:?}"),
        }
    }
}

/// What one client saw.
#[derive(Debug, Default)]
struct Walked {
    session_id: String,
    mode: Option<Mode>,
    poses: Vec<Pose>,
    events: Vec<Event>,
    marks: usize,
}

/// Walks until the connection ends (or `steps` lockstep steps, then bye); lockstep at about
/// 100 Hz, realtime sending inputs at 60 Hz. Sends a bad mark first and a good one every 30 steps.
async fn walk(address: SocketAddr, mode: Mode, participant: String, steps: Option<u64>) -> Walked {
    let mut ws = Ws::connect(address).await;
    let mut walked = Walked { session_id: ws.hello(mode, &participant).await, mode: Some(mode), ..Walked::default() };
    let bad = Mark { label: "bad\"label".into(), data: None, client_time_ms: Some(0.0) };
    ws.send(&ClientMessage::Mark(bad)).await;
    let synthetic = SyntheticWalk::default();
    let mut seq = 0u64;
    let mark = |ws_seq: u64, walked: &mut Walked| {
        ws_seq.is_multiple_of(30).then(|| {
            walked.marks += 1;
            ClientMessage::Mark(Mark {
                label: "task:step".into(),
                data: Some(serde_json::json!({ "seq": ws_seq, "answer": "a \"quoted\" ✓" })),
                client_time_ms: Some(ws_seq as f64),
            })
        })
    };
    match mode {
        Mode::Lockstep => loop {
            if steps.is_some_and(|n| seq >= n) {
                ws.send(&ClientMessage::Bye(Bye { reason: "done".into() })).await;
                while ws.next().await.is_some() {}
                break;
            }
            if let Some(m) = mark(seq, &mut walked) {
                ws.send(&m).await;
            }
            if !ws.send(&walk_input(&synthetic, seq, seq)).await {
                break;
            }
            seq += 1;
            let mut got_pose = false;
            while !got_pose {
                match ws.next().await {
                    Some(ServerMessage::Pose(p)) => {
                        walked.poses.push(p);
                        got_pose = true;
                    }
                    Some(ServerMessage::Event(e)) => walked.events.push(e),
                    Some(_) => {}
                    None => return walked,
                }
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        },
        Mode::Realtime => {
            let mut tick = tokio::time::interval(Duration::from_millis(16));
            loop {
                tokio::select! {
                    _ = tick.tick() => {
                        if let Some(m) = mark(seq, &mut walked) {
                            ws.send(&m).await;
                        }
                        let at = walked.poses.last().map_or(0, |p| p.tick);
                        if !ws.send(&walk_input(&synthetic, at, seq)).await {
                            break;
                        }
                        seq += 1;
                    }
                    message = ws.next() => match message {
                        Some(ServerMessage::Pose(p)) => walked.poses.push(p),
                        Some(ServerMessage::Event(e)) => walked.events.push(e),
                        Some(_) => {}
                        None => break,
                    }
                }
            }
        }
    }
    walked
}

/// Starts walkers: `lockstep` lockstep and `realtime` realtime sessions.
fn walkers(address: SocketAddr, lockstep: usize, realtime: usize) -> Vec<tokio::task::JoinHandle<Walked>> {
    let modes = std::iter::repeat_n(Mode::Lockstep, lockstep).chain(std::iter::repeat_n(Mode::Realtime, realtime));
    modes.enumerate().map(|(i, mode)| tokio::spawn(walk(address, mode, format!("P{i:02}"), None))).collect()
}

async fn joined(handles: Vec<tokio::task::JoinHandle<Walked>>) -> Vec<Walked> {
    let mut out = Vec::new();
    for h in handles {
        out.push(tokio::time::timeout(HANG_GUARD, h).await.unwrap().unwrap());
    }
    out
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap()
}

fn sigterm_with_live_sessions_loses_no_frame(record: &str) {
    let server = Server::start(record);
    let runtime = runtime();
    let walked = runtime.block_on(async {
        let handles = walkers(server.address, 3, 2);
        tokio::time::sleep(Duration::from_millis(2500)).await;
        server.signal("TERM");
        joined(handles).await
    });
    let (ok, log) = server.wait();
    assert!(ok, "the server exits cleanly: {log:#?}");
    let mut store = Target::parse(record).open().unwrap();
    let mut total = 0;
    for w in &walked {
        assert!(w.poses.len() > 10, "{} walked: {} poses", w.session_id, w.poses.len());
        let bad = w.events.iter().find(|e| e.code == EventCode::BadMessage).expect("the bad mark is refused");
        assert!(bad.message.contains("label") && bad.message.contains("'\"'"), "{}", bad.message);
        let summary = find_session(store.as_mut(), &w.session_id).unwrap();
        assert_eq!(summary.end_reason.as_deref(), Some("shutdown"));
        assert_eq!((summary.frames_lost, summary.events_lost), (0, 0), "nothing lost");
        let recorded = FrameRow::poses(&store.frames(&w.session_id).unwrap());
        if w.mode == Some(Mode::Lockstep) {
            assert_eq!(recorded, w.poses, "the file holds exactly the poses the client received");
        } else {
            // A realtime session is stepped until the stepper stops; the client got the newest.
            for pose in &w.poses {
                // The deadline for the next input is the connection's schedule, not recorded.
                let pose = &Pose { next_input_by_ms: None, ..pose.clone() };
                assert_eq!(recorded.get(pose.tick as usize - 1), Some(pose), "tick {} recorded as received", pose.tick);
            }
            assert!(recorded.windows(2).all(|p| p[1].tick == p[0].tick + 1), "no gaps");
        }
        total += recorded.len();
        let events = store.events(&w.session_id).unwrap();
        let marks: Vec<_> = events.iter().filter(|e| e.kind == "mark").collect();
        assert_eq!(marks.len(), w.marks, "every mark is recorded");
        let data: serde_json::Value = serde_json::from_str(marks[0].data.as_deref().unwrap()).unwrap();
        assert_eq!(data["answer"], "a \"quoted\" ✓");
        assert!(events.iter().any(|e| e.kind == "bad_message" && e.message.as_deref().unwrap_or("").contains("label")));
    }
    eprintln!("{} sessions, {total} frames recorded, none lost", walked.len());
}

#[test]
fn sigterm_with_live_sessions_loses_no_frame_sqlite() {
    let dir = temp_dir("sigterm");
    sigterm_with_live_sessions_loses_no_frame(dir.join("recording.db").to_str().unwrap());
}

#[test]
fn sigterm_with_live_sessions_loses_no_frame_postgres() {
    if let Some(url) = postgres_target("sigterm") {
        sigterm_with_live_sessions_loses_no_frame(&url);
    }
}

fn now_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_millis() as u64
}

fn sigkill_loses_at_most_a_second_and_the_next_start_marks_interrupted(record: &str) {
    let server = Server::start(record);
    let runtime = runtime();
    let (walked, killed_ms) = runtime.block_on(async {
        let handles = walkers(server.address, 2, 2);
        tokio::time::sleep(Duration::from_millis(2500)).await;
        let killed_ms = now_ms();
        server.signal("KILL");
        (joined(handles).await, killed_ms)
    });
    let (ok, _) = server.wait();
    assert!(!ok, "killed");
    if let Target::Sqlite(path) = Target::parse(record) {
        let connection = rusqlite::Connection::open(&path).unwrap();
        let check: String = connection.query_row("PRAGMA integrity_check", [], |r| r.get(0)).unwrap();
        assert_eq!(check, "ok", "the file is intact");
    }
    let mut store = Target::parse(record).open().expect("the recording opens");
    for w in &walked {
        let summary = find_session(store.as_mut(), &w.session_id).unwrap();
        assert_eq!(summary.end_reason, None, "cut, not ended (yet)");
        let recorded = FrameRow::poses(&store.frames(&w.session_id).unwrap());
        let older: Vec<&Pose> = w.poses.iter().filter(|p| p.server_time_ms + 1000 < killed_ms).collect();
        assert!(!older.is_empty());
        for pose in &older {
            assert_eq!(
                recorded.get(pose.tick as usize - 1),
                Some(&Pose { next_input_by_ms: None, ..(*pose).clone() }),
                "tick {} (older than 1 s) survived",
                pose.tick
            );
        }
        let lost = w.poses.len().saturating_sub(recorded.len());
        eprintln!(
            "{:?} session {}: received {}, recorded {}, lost {lost}",
            w.mode,
            w.session_id,
            w.poses.len(),
            recorded.len()
        );
    }
    drop(store);
    // The next start marks the cut sessions interrupted: the killed run's process is gone.
    let again = Server::start(record);
    // Serving (so its signal handler is in place) before the TERM.
    let (status, _) = runtime.block_on(get(again.address, "/healthz"));
    assert!(status.contains("200"), "{status}");
    again.signal("TERM");
    let (ok, log) = again.wait();
    assert!(ok, "{log:#?}");
    assert!(log.iter().any(|l| l.contains("interrupted")), "the start says so: {log:#?}");
    let output = Command::new(env!("CARGO_BIN_EXE_touchwalker-server"))
        .args(["recordings", "list", "--db", record, "--json"])
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let listed: Vec<serde_json::Value> = serde_json::from_slice(&output.stdout).unwrap();
    for w in &walked {
        let row = listed.iter().find(|r| r["session_id"] == w.session_id.as_str()).unwrap();
        assert_eq!(row["end_reason"], "interrupted", "{row}");
        assert!(row["frames"].as_i64().unwrap() > 0);
    }
}

#[test]
fn sigkill_loses_at_most_a_second_and_the_next_start_marks_interrupted_sqlite() {
    let dir = temp_dir("sigkill");
    sigkill_loses_at_most_a_second_and_the_next_start_marks_interrupted(dir.join("recording.db").to_str().unwrap());
}

#[test]
fn sigkill_loses_at_most_a_second_and_the_next_start_marks_interrupted_postgres() {
    if let Some(url) = postgres_target("sigkill") {
        sigkill_loses_at_most_a_second_and_the_next_start_marks_interrupted(&url);
    }
}

fn config() -> Config {
    Config {
        listen: "127.0.0.1:0".parse().unwrap(),
        model: repo().join("models/motionnet.onnx"),
        threads: 1,
        ..Config::default()
    }
}

/// An in-process server recording through `recorder`; walks one lockstep session of `steps`
/// and one realtime session until it has `steps` poses; returns their ids.
fn record_two_sessions(recorder: &Recorder, steps: u64) -> (String, String) {
    runtime().block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let address = listener.local_addr().unwrap();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve::run(listener, config(), Hooks { tap: Some(recorder.tap()) }, async {
            let _ = stopped.await;
        }));
        let lockstep = walk(address, Mode::Lockstep, "P01".into(), Some(steps)).await;
        assert_eq!(lockstep.poses.len() as u64, steps);
        let realtime = tokio::spawn(walk(address, Mode::Realtime, "P02".into(), None));
        tokio::time::sleep(Duration::from_secs_f64(steps as f64 / 30.0 + 0.5)).await;
        let _ = stop.send(());
        server.await.unwrap().unwrap();
        (lockstep.session_id, realtime.await.unwrap().session_id)
    })
}

fn recorder_for(target: &Target) -> Recorder {
    let config = config();
    Recorder::start(
        target.open().unwrap(),
        touchwalker_server::record::run_row(&config),
        Duration::from_millis(50),
        4096,
    )
    .unwrap()
}

fn exports_parse_back_and_lockstep_replay_is_bit_for_bit(record: &str) {
    let target = Target::parse(record);
    let recorder = recorder_for(&target);
    let (lockstep, realtime) = record_two_sessions(&recorder, 90);
    let summary = recorder.finish();
    assert_eq!(summary.frames_lost, 0);
    let mut store = target.open().unwrap();
    let session = find_session(store.as_mut(), &lockstep).unwrap();
    let model = store.model(&session.session.model_name, &session.session.model_hash).unwrap().unwrap();
    let frames = store.frames(&lockstep).unwrap();
    assert_eq!(frames.len(), 90);

    // BVH: frame count, frame time, root and rotations back within float rounding.
    let bvh = export::to_bvh(&model, &frames).unwrap();
    let parsed = touchwalker_motion::read_bvh_str(&bvh, "export.bvh").unwrap().to_motion(export::BVH_UNIT_M);
    assert_eq!(parsed.frames.len(), frames.len());
    assert!((parsed.frame_time_secs - 1.0 / model.fps).abs() < 1e-6);
    assert_eq!(parsed.skeleton.names, model.skeleton().unwrap().names);
    for (back, f) in parsed.frames.iter().zip(&frames) {
        let root = glam::Vec3::from_array(f.root_m);
        assert!(
            (back.translations_m[0] - root).length() < 1e-5,
            "tick {} root {} vs {root}",
            f.tick,
            back.translations_m[0]
        );
        for (q, r) in back.rotations.iter().zip(&f.rotations) {
            let angle = q.angle_between(glam::Quat::from_array(*r).normalize());
            assert!(angle < 1e-3, "tick {} rotation off by {angle} rad", f.tick);
        }
    }

    // CSV: a header and a row per frame, the same number of fields in each.
    let csv = export::to_csv(&model.skeleton().unwrap().names, &frames);
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), frames.len() + 1);
    let width = lines[0].split(',').count();
    assert_eq!(width, export::CSV_COLUMNS.len() + 4 * model.skeleton().unwrap().names.len());
    assert!(lines.iter().all(|l| l.split(',').count() == width));

    // Touch trace: the trace reader takes it, one snapshot per fresh input.
    let trace = export::to_touch_trace(&frames, model.fps, model.max_turn_rad);
    let parsed = touchwalker_motion::touch_trace::TouchTrace::parse(&trace).unwrap();
    assert_eq!(parsed.frames.len(), frames.iter().filter(|f| !f.reused).count());

    // Replay: the lockstep session bit for bit; the realtime one replays every frame.
    let realtime_frames = store.frames(&realtime).unwrap();
    assert!(realtime_frames.iter().any(|f| f.reused) || realtime_frames.len() > 10);
    drop(store);
    let mut engine =
        Engine::new(Model::load(&repo().join("models/motionnet.onnx"), None, 1).unwrap(), EngineOptions::default());
    let report = replay::replay(&mut engine, &frames);
    assert!(report.bit_identical, "{}", report.describe());
    assert_eq!((report.replayed, report.max_root_m), (90, 0.0));
    let report = replay::replay(&mut engine, &realtime_frames);
    assert_eq!(report.replayed, realtime_frames.len(), "{}", report.describe());
    eprintln!("realtime replay: {}", report.describe());

    // The command line says the same.
    let output = Command::new(env!("CARGO_BIN_EXE_touchwalker-server"))
        .args(["replay", "--db", record, "--session", &lockstep, "--json"])
        .current_dir(repo())
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(report["bit_identical"], true);
    let out = temp_dir(&format!("export-{}", target.describe().len()));
    let output = Command::new(env!("CARGO_BIN_EXE_touchwalker-server"))
        .args(["recordings", "export", "--db", record, "--all", "--format", "bvh", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert!(out.join(format!("{lockstep}.bvh")).is_file() && out.join(format!("{realtime}.bvh")).is_file());
}

#[test]
fn exports_parse_back_and_lockstep_replay_is_bit_for_bit_sqlite() {
    let dir = temp_dir("export");
    exports_parse_back_and_lockstep_replay_is_bit_for_bit(dir.join("recording.db").to_str().unwrap());
}

#[test]
fn exports_parse_back_and_lockstep_replay_is_bit_for_bit_postgres() {
    if let Some(url) = postgres_target("export") {
        exports_parse_back_and_lockstep_replay_is_bit_for_bit(&url);
    }
}

/// A raw HTTP GET: status line and body.
async fn get(address: SocketAddr, path: &str) -> (String, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut stream = TcpStream::connect(address).await.unwrap();
    let request = format!("GET {path} HTTP/1.1\r\nHost: {address}\r\nConnection: close\r\n\r\n");
    stream.write_all(request.as_bytes()).await.unwrap();
    let mut response = String::new();
    tokio::time::timeout(HANG_GUARD, stream.read_to_string(&mut response)).await.unwrap().unwrap();
    let (head, body) = response.split_once("\r\n\r\n").unwrap_or((&response, ""));
    (head.lines().next().unwrap_or_default().to_owned(), body.to_owned())
}

#[test]
fn a_full_disk_degrades_health_and_counts_the_losses_while_sessions_go_on() {
    let dir = temp_dir("full");
    let path = dir.join("recording.db");
    let mut store = touchwalker_server::record::sqlite::SqliteStore::open(&path).unwrap();
    store.limit_pages(40).unwrap();
    let recorder = Recorder::start(
        Box::new(store),
        touchwalker_server::record::run_row(&config()),
        Duration::from_millis(50),
        4096,
    )
    .unwrap();
    let (session, health, metrics) = runtime().block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let address = listener.local_addr().unwrap();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve::run(listener, config(), Hooks { tap: Some(recorder.tap()) }, async {
            let _ = stopped.await;
        }));
        // Health and metrics as soon as the recording is degraded, watched while the session
        // walks: a later, smaller batch may fit the full file again and recover it.
        let watcher = tokio::spawn(async move {
            let deadline = std::time::Instant::now() + Duration::from_secs(60);
            let (mut health, mut metrics) = (None, None);
            while (health.is_none() || metrics.is_none()) && std::time::Instant::now() < deadline {
                let now = get(address, "/healthz").await;
                if now.1.contains("\"degraded\"") {
                    health.get_or_insert(now);
                }
                let now = get(address, "/metrics").await.1;
                if now.contains("touchwalker_recorder_healthy 0\n") {
                    metrics.get_or_insert(now);
                }
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
            (health.expect("the health check said degraded"), metrics.expect("the metrics said unhealthy"))
        });
        let walked = walk(address, Mode::Lockstep, "P01".into(), Some(400)).await;
        assert_eq!(walked.poses.len(), 400, "every input got its pose though the disk is full");
        let (health, metrics) = watcher.await.unwrap();
        let _ = stop.send(());
        server.await.unwrap().unwrap();
        (walked.session_id, health, metrics)
    });
    assert!(health.0.contains("200"), "still serving: {health:?}");
    let body: serde_json::Value = serde_json::from_str(&health.1).unwrap();
    assert_eq!(body["status"], "degraded", "{body}");
    assert!(body["recording"].as_str().unwrap().contains("full"), "{body}");
    assert!(!metrics.contains("touchwalker_recorder_write_errors_total 0\n"), "{metrics}");
    let summary = recorder.finish();
    assert!(summary.write_errors > 0 && summary.frames_lost > 0, "{summary:?}");
    // What made it to the file plus what was counted lost is everything.
    let mut store = Target::Sqlite(path).open().unwrap();
    let listed = store.sessions(&SessionFilter::default()).unwrap();
    if let Some(s) = listed.iter().find(|s| s.session.session_id == session) {
        assert!(s.frames + s.frames_lost <= 400);
    }
    assert_eq!(summary.frames_written + summary.frames_lost, 400, "{summary:?}");
}

/// Sends a hello (resuming with `resume_token` if given); the server's hello.
async fn hello_raw(ws: &mut Ws, resume_token: Option<touchwalker_proto::Secret>) -> touchwalker_proto::ServerHello {
    let hello = ClientHello {
        protocol: PROTOCOL_VERSION,
        token: None,
        client: "record-test".into(),
        participant: Some("P09".into()),
        session_label: None,
        mode: Mode::Lockstep,
        resume_token,
        condition: None,
        clock_probes: false,
    };
    ws.send(&ClientMessage::Hello(hello)).await;
    match ws.next().await {
        Some(ServerMessage::Hello(h)) => *h,
        other => panic!("expected a hello, got {other:?}"),
    }
}

fn drops_and_resumes_are_recorded_and_replay_spans_the_resume(record: &str) {
    let target = Target::parse(record);
    let recorder = recorder_for(&target);
    let session_id = runtime().block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let address = listener.local_addr().unwrap();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve::run(listener, config(), Hooks { tap: Some(recorder.tap()) }, async {
            let _ = stopped.await;
        }));
        let synthetic = SyntheticWalk::default();
        let mut ws = Ws::connect(address).await;
        let first = hello_raw(&mut ws, None).await;
        for seq in 0..5 {
            ws.send(&walk_input(&synthetic, seq, seq)).await;
            assert!(matches!(ws.next().await, Some(ServerMessage::Pose(_))));
        }
        drop(ws); // the network drops: no bye
        tokio::time::sleep(Duration::from_millis(300)).await;
        let mut ws = Ws::connect(address).await;
        let resumed = hello_raw(&mut ws, Some(first.resume_token.clone())).await;
        assert!(resumed.resumed && resumed.session_id == first.session_id);
        for seq in 5..10 {
            ws.send(&walk_input(&synthetic, seq, seq)).await;
            assert!(matches!(ws.next().await, Some(ServerMessage::Pose(_))));
        }
        ws.send(&ClientMessage::Bye(Bye { reason: "done".into() })).await;
        while ws.next().await.is_some() {}
        let _ = stop.send(());
        server.await.unwrap().unwrap();
        first.session_id
    });
    recorder.finish();
    let mut store = target.open().unwrap();
    let kinds: Vec<String> = store.events(&session_id).unwrap().into_iter().map(|e| e.kind).collect();
    assert_eq!(kinds, ["disconnected", "resumed"], "the drop and the resume, in order");
    let summary = find_session(store.as_mut(), &session_id).unwrap();
    assert_eq!((summary.frames, summary.end_reason.as_deref()), (10, Some("bye")));
    let frames = store.frames(&session_id).unwrap();
    drop(store);
    let mut engine =
        Engine::new(Model::load(&repo().join("models/motionnet.onnx"), None, 1).unwrap(), EngineOptions::default());
    let report = replay::replay(&mut engine, &frames);
    assert!(report.bit_identical, "the resumed session replays in one go: {}", report.describe());
}

#[test]
fn drops_and_resumes_are_recorded_and_replay_spans_the_resume_sqlite() {
    let dir = temp_dir("resume");
    drops_and_resumes_are_recorded_and_replay_spans_the_resume(dir.join("recording.db").to_str().unwrap());
}

#[test]
fn drops_and_resumes_are_recorded_and_replay_spans_the_resume_postgres() {
    if let Some(url) = postgres_target("resume") {
        drops_and_resumes_are_recorded_and_replay_spans_the_resume(&url);
    }
}
