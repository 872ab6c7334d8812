//! The server's counters and histograms, and their Prometheus text rendering for `GET /metrics`.
//! Everything is lock-free atomics except the per-code error map (a short mutex).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use touchwalker_proto::EventCode;

/// A fixed-bucket histogram (Prometheus semantics: cumulative `le` buckets, a sum and a count).
#[derive(Debug)]
pub struct Histogram {
    bounds: &'static [f64],
    counts: Vec<AtomicU64>,
    sum_nanos: AtomicU64,
    count: AtomicU64,
}

/// Buckets for durations (seconds): 50 µs .. 1 s, fine around the 33.3 ms realtime period so a
/// load test can tell whether p99 ticks fit in it.
const SECONDS_BUCKETS: &[f64] = &[
    0.000_05, 0.000_1, 0.000_25, 0.000_5, 0.001, 0.002_5, 0.005, 0.007_5, 0.01, 0.015, 0.02, 0.025, 0.03, 0.033_3,
    0.05, 0.1, 0.25, 1.0,
];
/// Buckets for batch sizes.
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0];

impl Histogram {
    fn new(bounds: &'static [f64]) -> Self {
        Self {
            bounds,
            counts: bounds.iter().map(|_| AtomicU64::new(0)).collect(),
            sum_nanos: AtomicU64::new(0),
            count: AtomicU64::new(0),
        }
    }

    /// Records a value (seconds for duration histograms; sizes for the batch histogram are
    /// stored in the same units, "nanos" then meaning 1e-9 of a batch row).
    fn observe(&self, value: f64) {
        if let Some(i) = self.bounds.iter().position(|&b| value <= b) {
            self.counts[i].fetch_add(1, Ordering::Relaxed);
        }
        self.sum_nanos.fetch_add((value * 1e9) as u64, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
    }

    /// Records a duration.
    pub fn observe_duration(&self, d: Duration) {
        self.observe(d.as_secs_f64());
    }

    /// Number of observations.
    pub fn count(&self) -> u64 {
        self.count.load(Ordering::Relaxed)
    }

    fn render(&self, out: &mut String, name: &str, help: &str) {
        let _ = writeln!(out, "# HELP {name} {help}");
        let _ = writeln!(out, "# TYPE {name} histogram");
        let mut cumulative = 0;
        for (bound, count) in self.bounds.iter().zip(&self.counts) {
            cumulative += count.load(Ordering::Relaxed);
            let _ = writeln!(out, "{name}_bucket{{le=\"{bound}\"}} {cumulative}");
        }
        let count = self.count();
        let _ = writeln!(out, "{name}_bucket{{le=\"+Inf\"}} {count}");
        let sum = self.sum_nanos.load(Ordering::Relaxed) as f64 / 1e9;
        let _ = writeln!(out, "{name}_sum {sum}");
        let _ = writeln!(out, "{name}_count {count}");
    }
}

/// Session counts at the time of a scrape.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SessionCounts {
    /// Sessions with a live connection.
    pub connected: usize,
    /// Sessions held for resuming after their connection dropped.
    pub detached: usize,
}

/// All of the server's metrics.
#[derive(Debug)]
pub struct Metrics {
    /// Duration of each realtime tick (features, inference, decode, fan-out).
    pub tick_seconds: Histogram,
    /// Sessions stepped per inference call.
    pub batch_size: Histogram,
    /// Time inside the model per inference call.
    pub inference_seconds: Histogram,
    /// Realtime steps (session-frames).
    pub realtime_steps: AtomicU64,
    /// Lockstep steps.
    pub lockstep_steps: AtomicU64,
    /// Realtime ticks that started late by a whole period or more (ticks skipped).
    pub ticks_skipped: AtomicU64,
    /// Poses overwritten before a slow client read them.
    pub dropped_poses: AtomicU64,
    /// Frames the recorder tap could not take (its queue was full).
    pub tap_dropped: AtomicU64,
    /// Connections refused before the upgrade (origin, subprotocol, connection cap).
    pub upgrades_refused: AtomicU64,
    /// 1 while the processors are kept awake under load ([`awake`](super::awake)), else 0.
    pub kept_awake: AtomicU64,
    errors: Mutex<BTreeMap<&'static str, u64>>,
}

impl Default for Metrics {
    fn default() -> Self {
        Self {
            tick_seconds: Histogram::new(SECONDS_BUCKETS),
            batch_size: Histogram::new(BATCH_BUCKETS),
            inference_seconds: Histogram::new(SECONDS_BUCKETS),
            realtime_steps: AtomicU64::new(0),
            lockstep_steps: AtomicU64::new(0),
            ticks_skipped: AtomicU64::new(0),
            dropped_poses: AtomicU64::new(0),
            tap_dropped: AtomicU64::new(0),
            upgrades_refused: AtomicU64::new(0),
            kept_awake: AtomicU64::new(0),
            errors: Mutex::new(BTreeMap::new()),
        }
    }
}

impl Metrics {
    /// Counts an event sent to a client.
    pub fn count_event(&self, code: EventCode) {
        let mut errors = self.errors.lock().unwrap_or_else(|e| e.into_inner());
        *errors.entry(code.as_str()).or_insert(0) += 1;
    }

    /// Records one inference call of `rows` sessions.
    pub fn observe_batch(&self, rows: usize, inference: Duration) {
        self.batch_size.observe(rows as f64);
        self.inference_seconds.observe_duration(inference);
    }

    /// Prometheus text exposition format (version 0.0.4).
    pub fn render(&self, sessions: SessionCounts) -> String {
        let mut out = String::new();
        let gauge = |out: &mut String, name: &str, help: &str, kind: &str, rows: &[(String, u64)]| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} {kind}");
            for (labels, value) in rows {
                let _ = writeln!(out, "{name}{labels} {value}");
            }
        };
        let load = |a: &AtomicU64| a.load(Ordering::Relaxed);
        gauge(
            &mut out,
            "touchwalker_sessions",
            "Sessions held, by connection state.",
            "gauge",
            &[
                ("{state=\"connected\"}".into(), sessions.connected as u64),
                ("{state=\"detached\"}".into(), sessions.detached as u64),
            ],
        );
        gauge(
            &mut out,
            "touchwalker_steps_total",
            "Session-frames stepped, by mode.",
            "counter",
            &[
                ("{mode=\"realtime\"}".into(), load(&self.realtime_steps)),
                ("{mode=\"lockstep\"}".into(), load(&self.lockstep_steps)),
            ],
        );
        self.tick_seconds.render(&mut out, "touchwalker_tick_duration_seconds", "Duration of a realtime tick.");
        self.batch_size.render(&mut out, "touchwalker_batch_size", "Sessions per inference call.");
        self.inference_seconds.render(
            &mut out,
            "touchwalker_inference_duration_seconds",
            "Time in the model per inference call.",
        );
        for (name, help, value) in [
            ("touchwalker_ticks_skipped_total", "Realtime ticks skipped because a tick ran late.", &self.ticks_skipped),
            ("touchwalker_dropped_poses_total", "Poses replaced before a slow client read them.", &self.dropped_poses),
            ("touchwalker_tap_dropped_total", "Frames the recorder tap could not take.", &self.tap_dropped),
            (
                "touchwalker_upgrades_refused_total",
                "WebSocket upgrades refused (origin, subprotocol, capacity).",
                &self.upgrades_refused,
            ),
        ] {
            gauge(&mut out, name, help, "counter", &[(String::new(), load(value))]);
        }
        gauge(
            &mut out,
            "touchwalker_processors_kept_awake",
            "Whether the server keeps the processors from deep sleep now (keep_awake_sessions): 1 or 0.",
            "gauge",
            &[(String::new(), load(&self.kept_awake))],
        );
        let errors: Vec<(String, u64)> = self
            .errors
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .map(|(code, n)| (format!("{{code=\"{code}\"}}"), *n))
            .collect();
        gauge(
            &mut out,
            "touchwalker_errors_total",
            "Error and refusal events sent to clients, by code.",
            "counter",
            &errors,
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histograms_are_cumulative_and_errors_are_labelled_by_code() {
        let m = Metrics::default();
        m.tick_seconds.observe_duration(Duration::from_micros(300));
        m.tick_seconds.observe_duration(Duration::from_secs(5));
        m.count_event(EventCode::BadInput);
        m.count_event(EventCode::BadInput);
        let text = m.render(SessionCounts { connected: 2, detached: 1 });
        assert!(text.contains("touchwalker_tick_duration_seconds_bucket{le=\"0.0005\"} 1\n"), "{text}");
        assert!(text.contains("touchwalker_tick_duration_seconds_bucket{le=\"1\"} 1\n"), "{text}");
        assert!(text.contains("touchwalker_tick_duration_seconds_bucket{le=\"+Inf\"} 2\n"), "{text}");
        assert!(text.contains("touchwalker_tick_duration_seconds_count 2\n"));
        assert!(text.contains("touchwalker_errors_total{code=\"bad_input\"} 2\n"), "{text}");
        assert!(text.contains("touchwalker_sessions{state=\"detached\"} 1\n"));
    }
}
