//! `recordings bench`: the recorder against a store at a given load. Synthetic sessions offer
//! frames through a real tap at 30 Hz (paced, as the stepper does) or as fast as the tap takes
//! them (flat out), and the table says what the store sustained, what was lost, how long the
//! recorder took to catch up, and how many bytes a session-minute takes.

use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;
use touchwalker_proto::{AvatarInfo, Input, Mode, Pose};

use super::recorder::Recorder;
use super::rows::RunRow;
use super::store::Target;
use crate::runtime::StepInput;
use crate::serve::TapEvent;
use crate::serve::metrics::Metrics;

/// What a run measured.
#[derive(Clone, Debug, Serialize)]
pub struct BenchRow {
    /// `sqlite` or `postgres`.
    pub backend: String,
    /// `paced` (30 Hz ticks) or `flat-out`.
    pub load: String,
    /// Sessions.
    pub sessions: usize,
    /// Seconds of offering.
    pub seconds: f64,
    /// Frames offered to the tap.
    pub offered: u64,
    /// Frames written.
    pub written: u64,
    /// Frames lost (queue full or failed writes).
    pub lost: u64,
    /// Failed transactions.
    pub write_errors: u64,
    /// Frames skipped as already recorded (their session and tick were in the store).
    pub duplicates: u64,
    /// Frames written per second of wall time, until the recorder had written everything.
    pub frames_per_sec: f64,
    /// How long the recorder needed after the last offer to write everything (s).
    pub drain_secs: f64,
    /// Bytes the store grew by.
    pub bytes: u64,
    /// Bytes per session-minute at 30 Hz.
    pub bytes_per_session_minute: f64,
}

/// The CPU and core count.
pub fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_owned())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_owned());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    format!("{cpu}, {cores} cores")
}

/// A plausible pose for frame `tick` of session `s` (21 joints).
fn pose(s: usize, tick: u64, joints: usize) -> Pose {
    let t = tick as f32 * 0.033 + s as f32;
    let q = |j: usize| {
        let a = (t + j as f32 * 0.1).sin() * 0.3;
        [a.sin() * 0.5, 0.0, 0.0, (1.0 - a.sin() * a.sin() * 0.25).sqrt()]
    };
    Pose {
        tick,
        input_seq: Some(tick),
        client_time_ms: Some(tick as f64 * 33.3),
        server_time_ms: crate::serve::tap::now_ms(),
        root_position_m: [t.sin(), 0.9, t * 0.04],
        root_rotation: q(0),
        local_rotations: (0..joints).map(q).collect(),
        avatar: AvatarInfo { origin_m: [t.sin(), t * 0.04], heading_rad: t.cos() * 0.1 },
        contacts: [tick % 30 < 15, tick % 30 >= 15],
        foot_heights_m: [0.05, 0.12],
        dropped_poses: 0,
        next_input_by_ms: None,
    }
}

/// Runs the recorder on `target` with `sessions` sessions for `seconds`.
pub fn run(target: &Target, sessions: usize, seconds: f64, paced: bool, queue: usize) -> anyhow::Result<BenchRow> {
    let mut store = target.open()?;
    let backend = store.backend().to_owned();
    let bytes_before = store.size_bytes()?;
    drop(store);
    // Session ids unique to this run, so a store reused from earlier runs holds none of them.
    let run_tag = crate::basics::random_hex(8);
    let run = RunRow {
        run_id: format!("bench-{run_tag}"),
        started_ms: super::now_ms(),
        host: super::host_name(),
        pid: i64::from(std::process::id()),
        server_version: env!("CARGO_PKG_VERSION").into(),
        smoothing_beta: 0.7,
        config_json: "{}".into(),
    };
    let recorder = Recorder::start(target.open()?, run, Duration::from_millis(200), queue)?;
    let tap = recorder.tap();
    let metrics = Arc::new(Metrics::default());
    let ids: Vec<String> = (0..sessions).map(|s| format!("bench{run_tag}{s:06x}")).collect();
    for id in &ids {
        tap.offer(
            TapEvent::SessionStarted {
                session_id: id.clone(),
                mode: Mode::Realtime,
                condition: touchwalker_proto::Condition::Touchwalker,
                client: "recordings bench".into(),
                participant: Some("bench".into()),
                session_label: None,
                model: "bench.onnx 0".into(),
            },
            &metrics,
        );
    }
    let period = Duration::from_secs_f64(1.0 / 30.0);
    let ticks = (seconds * 30.0).round() as u64;
    let started = Instant::now();
    let mut offered = 0u64;
    for tick in 1..=ticks {
        for (s, id) in ids.iter().enumerate() {
            let pose = pose(s, tick, 21);
            let input = Input {
                seq: tick,
                client_time_ms: tick as f64 * 33.3,
                left: Some([0.1, 0.3]),
                right: None,
                turn_rad: None,
                frame_tick: None,
                stick: None,
            };
            let step = StepInput { feet: [Some(glam::Vec2::new(0.1, 0.3)), None], ..StepInput::default() };
            tap.offer(
                TapEvent::Frame {
                    session_id: id.clone(),
                    input: Some(input),
                    step,
                    latency_us: Some(900),
                    pose,
                    lsl_time_s: None,
                },
                &metrics,
            );
            offered += 1;
        }
        if paced {
            let due = started + period.mul_f64(tick as f64);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
    }
    let offered_secs = started.elapsed().as_secs_f64();
    for id in &ids {
        tap.offer(TapEvent::SessionEnded { session_id: id.clone(), reason: "bench".into(), ended_ms: None }, &metrics);
    }
    let last_offer = Instant::now();
    drop(tap);
    let shared = recorder.shared();
    let summary = recorder.finish();
    if summary.write_errors > 0 {
        let why = shared.degraded().unwrap_or_default();
        anyhow::bail!(
            "the recorder's writes to {backend} failed {} times ({} of {offered} frames written): {why}",
            summary.write_errors,
            summary.frames_written
        );
    }
    let drain_secs = last_offer.elapsed().as_secs_f64();
    let total_secs = started.elapsed().as_secs_f64();
    // The tap's drops and the recorder's failed writes are both counted here.
    let lost = summary.frames_lost;
    let mut store = target.open()?;
    let bytes = store.size_bytes()?.saturating_sub(bytes_before);
    let session_minutes = sessions as f64 * (ticks as f64 / 30.0) / 60.0;
    Ok(BenchRow {
        backend,
        load: if paced { "paced".into() } else { "flat-out".into() },
        sessions,
        seconds: offered_secs,
        offered,
        written: summary.frames_written,
        lost,
        write_errors: summary.write_errors,
        duplicates: summary.frames_duplicate,
        frames_per_sec: summary.frames_written as f64 / total_secs,
        drain_secs,
        bytes,
        bytes_per_session_minute: if session_minutes > 0.0 { bytes as f64 / session_minutes } else { 0.0 },
    })
}

/// The rows as a table.
pub fn table(rows: &[BenchRow], machine: &str) -> String {
    let mut out = format!("recorder benchmark on {machine}\n");
    out.push_str(
        "backend   load      sessions  seconds   offered   written  lost   frames/s  drain s  bytes/session-min\n",
    );
    for r in rows {
        out.push_str(&format!(
            "{:<9} {:<9} {:>8} {:>8.1} {:>9} {:>9} {:>5} {:>10.0} {:>8.2} {:>18.0}\n",
            r.backend,
            r.load,
            r.sessions,
            r.seconds,
            r.offered,
            r.written,
            r.lost,
            r.frames_per_sec,
            r.drain_secs,
            r.bytes_per_session_minute,
        ));
    }
    out
}
