//! `bench`: steps n sessions through the real runtime and model and reports microseconds per
//! session-frame (median and p99 over ticks), split into features / inference / decode, the
//! process's CPU time per session-frame (every inference thread's), beside a batch-1 loop over
//! the same sessions.

use std::time::{Duration, Instant};

use serde::Serialize;
use touchwalker_motion::AvatarFrame;

use crate::runtime::synthetic::SyntheticWalk;
use crate::runtime::{Engine, MotionState, StepTimings};

/// One row of the benchmark.
#[derive(Clone, Debug, Serialize)]
pub struct BenchRow {
    /// Sessions stepped per tick.
    pub sessions: usize,
    /// Ticks measured.
    pub ticks: usize,
    /// Whole step, µs per session-frame: median over ticks.
    pub total_us_median: f64,
    /// Whole step, µs per session-frame: 99th percentile over ticks.
    pub total_us_p99: f64,
    /// Building features, µs per session-frame (median).
    pub features_us_median: f64,
    /// The ort call, µs per session-frame (median).
    pub inference_us_median: f64,
    /// Decoding, FK, smoothing, µs per session-frame (median).
    pub decode_us_median: f64,
    /// The process's CPU time (all threads), µs per session-frame, over the measured ticks;
    /// `None` where `/proc` is not there to read.
    pub cpu_us: Option<f64>,
    /// The same sessions stepped one call each, µs per session-frame (median over ticks).
    pub batch1_us_median: Option<f64>,
}

fn percentile(values: &mut [f64], q: f64) -> f64 {
    values.sort_by(f64::total_cmp);
    values[((values.len() - 1) as f64 * q).round() as usize]
}

fn per_session_us(d: Duration, n: usize) -> f64 {
    d.as_secs_f64() * 1e6 / n as f64
}

/// Runs `frames` ticks of `sessions` walking sessions (after a short warm-up).
pub fn bench(engine: &mut Engine, sessions: usize, frames: usize, batch1: bool) -> BenchRow {
    let walk = SyntheticWalk { fps: engine.model.fps, ..SyntheticWalk::default() };
    let mut states: Vec<MotionState> = (0..sessions)
        .map(|i| engine.new_state(AvatarFrame { origin_m: glam::Vec2::new(i as f32 * 3.0, 0.0), heading_rad: 0.0 }))
        .collect();
    let warmup = 5.min(frames);
    let mut totals = Vec::with_capacity(frames);
    let mut parts: Vec<StepTimings> = Vec::with_capacity(frames);
    let mut cpu_from = None;
    for tick in 0..warmup + frames {
        if tick == warmup {
            cpu_from = process_cpu_secs();
        }
        let inputs: Vec<_> = (0..sessions).map(|i| walk.input(tick as u64 + i as u64 * 7)).collect();
        let mut refs: Vec<&mut MotionState> = states.iter_mut().collect();
        let started = Instant::now();
        let (_, timings) = engine.step(&mut refs, &inputs);
        let total = started.elapsed();
        if tick >= warmup {
            totals.push(per_session_us(total, sessions));
            parts.push(timings);
        }
    }
    let cpu_us =
        cpu_from.zip(process_cpu_secs()).map(|(from, to)| (to - from) * 1e6 / (frames.max(1) * sessions.max(1)) as f64);
    let median = |f: &dyn Fn(&StepTimings) -> Duration| {
        let mut v: Vec<f64> = parts.iter().map(|t| per_session_us(f(t), sessions)).collect();
        percentile(&mut v, 0.5)
    };
    let batch1_us_median = batch1.then(|| {
        let ticks = frames.clamp(1, 20);
        let mut per_tick = Vec::with_capacity(ticks);
        for tick in 0..ticks {
            let started = Instant::now();
            for (i, state) in states.iter_mut().enumerate() {
                let input = walk.input(tick as u64 + i as u64 * 7);
                let _ = engine.step(&mut [state], &[input]);
            }
            per_tick.push(per_session_us(started.elapsed(), sessions));
        }
        percentile(&mut per_tick, 0.5)
    });
    BenchRow {
        sessions,
        ticks: frames,
        total_us_median: percentile(&mut totals.clone(), 0.5),
        total_us_p99: percentile(&mut totals, 0.99),
        features_us_median: median(&|t| t.features),
        inference_us_median: median(&|t| t.inference),
        decode_us_median: median(&|t| t.decode),
        cpu_us,
        batch1_us_median,
    }
}

/// The table people read.
pub fn table(rows: &[BenchRow], machine: &str) -> String {
    let mut out = format!("MotionNet step benchmark on {machine}\n");
    out += &format!(
        "{:>8} {:>6} {:>11} {:>9} {:>10} {:>11} {:>9} {:>8} {:>12}\n",
        "sessions", "ticks", "median µs", "p99 µs", "features", "inference", "decode", "CPU µs", "batch-1 µs"
    );
    for r in rows {
        out += &format!(
            "{:>8} {:>6} {:>11.1} {:>9.1} {:>10.1} {:>11.1} {:>9.1} {:>8} {:>12}\n",
            r.sessions,
            r.ticks,
            r.total_us_median,
            r.total_us_p99,
            r.features_us_median,
            r.inference_us_median,
            r.decode_us_median,
            r.cpu_us.map(|v| format!("{v:.1}")).unwrap_or_else(|| "-".into()),
            r.batch1_us_median.map(|v| format!("{v:.1}")).unwrap_or_else(|| "-".into())
        );
    }
    out += "(µs per session-frame; features/inference/decode are medians of each part; CPU: the whole process's\n";
    out += " CPU time over the batched ticks, every inference thread included)\n";
    out
}

/// This process's user + system CPU seconds so far, every thread's (dead ones included).
fn process_cpu_secs() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name (which may hold spaces) in parentheses.
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let ticks = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / CLOCK_TICKS_PER_SEC)
}

/// Linux's `USER_HZ` (what `/proc` counts CPU time in) on every platform it runs on.
const CLOCK_TICKS_PER_SEC: f64 = 100.0;

/// A one-line description of this machine (CPU model, cores).
pub fn machine_description() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_owned())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_owned());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    format!("{cpu}, {cores} cores")
}
