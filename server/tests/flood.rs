//! No session can cost another its recording (flood): against the real `touchwalker-server serve`
//! process with the shipped model and a SQLite recording, one client floods valid 4 KB marks as
//! fast as its socket takes them and another floods refused messages (deep nesting, broken
//! JSON), while a canary session walks throughout. The canary loses no recorded frame, the
//! server's memory stays within 150 MB of where it started, the flooders' rows stay within their
//! budgets (marks a second; refusals one row per kind a second), and the mark flooder is told
//! which budget it ran into. `TOUCHWALKER_SERVER` runs another build of the server (an older
//! one, to see the test fail there).

#![allow(clippy::unwrap_used)]

mod walker;
mod ws;

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio::sync::watch;
use tokio_tungstenite::tungstenite::Message;
use touchwalker_proto::{ClientMessage, Encoding, Mark, Mode, ServerMessage, WireFrame};
use ws::{Client, repo};

/// How long the floods go on.
const FLOOD: Duration = Duration::from_secs(6);
/// The server's defaults for a session's marks (docs/serve.toml): count and bytes a second.
const MARKS_PER_SEC: f64 = 50.0;
const MARK_BYTES_PER_SEC: f64 = 65_536.0;
/// What one flood mark costs of the byte budget (its label and its data's JSON).
const MARK_BYTES: f64 = 5.0 + touchwalker_proto::MARK_DATA_MAX as f64;

/// The server as a process, recording to a SQLite file.
struct Server {
    child: Child,
    address: SocketAddr,
}

impl Server {
    fn start(record: &std::path::Path) -> Self {
        let binary =
            std::env::var("TOUCHWALKER_SERVER").unwrap_or_else(|_| env!("CARGO_BIN_EXE_touchwalker-server").into());
        let mut child = Command::new(binary)
            .args(["serve", "--listen", "127.0.0.1:0", "--threads", "1", "--record"])
            .arg(record)
            .current_dir(repo())
            .env("NO_COLOR", "1")
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
        let address: SocketAddr = loop {
            let line = lines.next().expect("the server logs its address").unwrap();
            if let Some(rest) = line.split("address=").nth(1) {
                break rest.split_whitespace().next().unwrap().parse().unwrap();
            }
        };
        std::thread::spawn(move || {
            for line in lines.map_while(Result::ok) {
                if line.contains("WARN") {
                    eprintln!("server: {line}");
                }
            }
        });
        Self { child, address }
    }

    fn rss_kb(&self) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap_or_default();
        status
            .lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or(0)
    }

    /// SIGTERM (every queued row is written) and wait.
    fn stop(mut self) {
        let status = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status().unwrap();
        assert!(status.success());
        assert!(self.child.wait().unwrap().success(), "the server stops cleanly");
    }
}

fn text(message: &ClientMessage) -> Message {
    let WireFrame::Text(t) = touchwalker_proto::encode(message, Encoding::Json).unwrap() else { unreachable!() };
    Message::Text(t.into())
}

/// Sends `make(i)` as fast as the socket takes them until `stop`, reading (and keeping) what
/// the server says meanwhile; returns how many were sent and the events' codes and messages.
async fn flood(client: Client, stop: Arc<AtomicBool>, make: impl Fn(u64) -> Message) -> (u64, Vec<(String, String)>) {
    let (mut sink, mut stream) = client.ws.split();
    let reader = tokio::spawn(async move {
        let mut events = Vec::new();
        while let Some(Ok(message)) = stream.next().await {
            if let Message::Text(t) = message
                && let Ok(ServerMessage::Event(e)) =
                    touchwalker_proto::decode::<ServerMessage>(&WireFrame::Text(t.as_str().to_owned()), Encoding::Json)
            {
                events.push((e.code.as_str().to_owned(), e.message));
            }
        }
        events
    });
    let mut sent = 0;
    while !stop.load(Ordering::Relaxed) {
        if sink.send(make(sent)).await.is_err() {
            break;
        }
        sent += 1;
    }
    let _ = sink.close().await;
    let events = tokio::time::timeout(Duration::from_secs(10), reader).await.map(|r| r.unwrap()).unwrap_or_default();
    (sent, events)
}

#[test]
fn a_mark_and_refusal_flood_costs_a_walking_canary_nothing_and_memory_stays_bounded() {
    let dir = std::env::temp_dir().join(format!("touchwalker-isolation-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let record: PathBuf = dir.join("recording.db");
    let server = Server::start(&record);
    let address = server.address;
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let baseline_kb = server.rss_kb();
    let peak_kb = Arc::new(AtomicU64::new(baseline_kb));
    let (canary, marks, refusals, flood_secs) = runtime.block_on(async {
        let mut canary = Client::connect(address, Some(Encoding::MessagePack), None).await.unwrap();
        let canary_id = canary.hello(Mode::Realtime).await.session_id;
        let (stop_walk, walking) = watch::channel(false);
        let canary = tokio::spawn(walker::walk(canary, 0, walking));
        tokio::time::sleep(Duration::from_secs(1)).await;

        let stop = Arc::new(AtomicBool::new(false));
        let mut marker = Client::connect(address, Some(Encoding::Json), None).await.unwrap();
        let marker_id = marker.hello(Mode::Realtime).await.session_id;
        let payload = serde_json::Value::String("m".repeat(touchwalker_proto::MARK_DATA_MAX - 2));
        let marks = tokio::spawn(flood(marker, Arc::clone(&stop), move |i| {
            text(&ClientMessage::Mark(Mark {
                label: "flood".into(),
                data: Some(payload.clone()),
                client_time_ms: Some(i as f64),
            }))
        }));
        let mut refused = Client::connect(address, Some(Encoding::Json), None).await.unwrap();
        let refused_id = refused.hello(Mode::Realtime).await.session_id;
        let nesting = "[".repeat(10_000);
        let refusals = tokio::spawn(flood(refused, Arc::clone(&stop), move |i| {
            Message::Text(if i % 2 == 0 { nesting.clone().into() } else { "{not json".into() })
        }));

        let started = Instant::now();
        while started.elapsed() < FLOOD {
            tokio::time::sleep(Duration::from_millis(50)).await;
            peak_kb.fetch_max(server.rss_kb(), Ordering::Relaxed);
        }
        stop.store(true, Ordering::Relaxed);
        let flood_secs = started.elapsed().as_secs_f64();
        let marks = marks.await.unwrap();
        let refusals = refusals.await.unwrap();
        // The canary walks a second past the floods (the recorder catches up meanwhile).
        for _ in 0..20 {
            tokio::time::sleep(Duration::from_millis(50)).await;
            peak_kb.fetch_max(server.rss_kb(), Ordering::Relaxed);
        }
        stop_walk.send(true).unwrap();
        let canary = canary.await.unwrap();
        ((canary_id, canary), (marker_id, marks), (refused_id, refusals), flood_secs)
    });
    let peak_kb = peak_kb.load(Ordering::Relaxed);
    server.stop();

    let (canary_id, walked) = canary;
    let (marker_id, (marks_sent, mark_events)) = marks;
    let (refused_id, (refusals_sent, _)) = refusals;
    let db = rusqlite::Connection::open(&record).unwrap();
    let count = |sql: &str, id: &str| -> i64 { db.query_row(sql, [id], |r| r.get(0)).unwrap() };
    let recorded: std::collections::HashSet<u64> = db
        .prepare("SELECT tick FROM frames WHERE session_id = ?1")
        .unwrap()
        .query_map([&canary_id], |r| r.get::<_, i64>(0))
        .unwrap()
        .map(|t| t.unwrap() as u64)
        .collect();
    let lost = count("SELECT frames_lost FROM sessions WHERE session_id = ?1", &canary_id);
    let missing: Vec<u64> = walked.poses.iter().map(|(t, _)| *t).filter(|t| !recorded.contains(t)).collect();
    let marks_recorded = count("SELECT COUNT(*) FROM events WHERE session_id = ?1 AND kind = 'mark'", &marker_id);
    let refusal_rows = count("SELECT COUNT(*) FROM events WHERE session_id = ?1 AND kind = 'bad_message'", &refused_id);
    let grown_mb = peak_kb.saturating_sub(baseline_kb) as f64 / 1024.0;
    println!(
        "flood for {flood_secs:.1} s: {marks_sent} marks of 4 KB ({:.0}/s) and {refusals_sent} refused messages \
         ({:.0}/s) sent; {marks_recorded} marks and {refusal_rows} bad_message rows recorded; the canary got {} \
         poses, {} not recorded, {lost} counted lost; server RSS {:.0} MB at the start, peak +{grown_mb:.0} MB",
        marks_sent as f64 / flood_secs,
        refusals_sent as f64 / flood_secs,
        walked.poses.len(),
        missing.len(),
        baseline_kb as f64 / 1024.0,
    );
    assert!(marks_sent as f64 > 20.0 * MARKS_PER_SEC * flood_secs, "the mark flood was a flood: {marks_sent}");
    // The byte budget binds for 4 KB marks: a second's worth at once, then the rate.
    let rate = MARKS_PER_SEC.min(MARK_BYTES_PER_SEC / MARK_BYTES);
    assert!(refusals_sent > 5_000, "the refusal flood was a flood: {refusals_sent}");
    assert!(walked.poses.len() > 150, "the canary walked throughout: {} poses", walked.poses.len());
    assert!(missing.is_empty() && lost == 0, "the canary lost {} recorded frames ({lost} counted)", missing.len());
    assert!(grown_mb < 150.0, "the server grew {grown_mb:.0} MB under the flood");
    // Within the budget (the mark flooder's session lives a little past the flood), and all of it.
    let allowed = rate * (flood_secs + 3.0) + rate;
    assert!((marks_recorded as f64) < allowed, "{marks_recorded} marks recorded, the budget allows {allowed:.0}");
    assert!(marks_recorded as f64 > rate * (flood_secs - 1.0), "marks within the budget are kept: {marks_recorded}");
    assert!((refusal_rows as f64) <= flood_secs + 3.0, "{refusal_rows} bad_message rows: one a second at most");
    let told: Vec<&(String, String)> = mark_events.iter().filter(|(code, _)| code == "rate_limited").collect();
    assert!(
        !told.is_empty() && told.len() as f64 <= flood_secs + 3.0,
        "the mark flooder is told once a second: {} rate_limited events",
        told.len()
    );
    assert!(told[0].1.contains("max_marks_per_sec"), "the event names the budget: {}", told[0].1);
    let _ = std::fs::remove_dir_all(&dir);
}
