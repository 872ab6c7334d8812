//! Clock probes of one connection (`docs/protocol.md`, "Clock probes"): when each probe was sent,
//! the client's echoes matched against them, and the estimate of the client's clock offset they
//! give. The send task sends the probes ([`ClockProbes::next_probe`]); the receive loop takes each
//! echo as it is read ([`ClockProbes::echo`]). Of a window of probes the one with the shortest
//! round trip wins: the client read its clock somewhere in that round trip, so its offset is
//! known to within half of it ([`ClockEstimate`]).

use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use touchwalker_proto::{ClockEcho, ClockProbe};

use crate::basics::{lock, wall_ms};

/// Probes sent at a connection's start, [`BURST_SPACING`] apart: the first window.
pub const BURST_PROBES: u32 = 10;
/// Between the probes of the start burst (a page is often busy for a while after its hello: the
/// burst is spread over a second).
pub const BURST_SPACING: Duration = Duration::from_millis(100);
/// Between the probes after the burst.
pub const PROBE_EVERY: Duration = Duration::from_millis(500);
/// Probes per window after the burst (one estimate recorded per window: 5 s).
pub const WINDOW_PROBES: u32 = 10;
/// Probes remembered while unanswered; an echo of an older one is refused.
const OUTSTANDING: usize = 16;

/// One window's best estimate of a client's clock against the server's.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClockEstimate {
    /// The server's clock (ms since the Unix epoch) halfway through the winning round trip.
    pub server_time_ms: f64,
    /// The client's clock minus the server's (ms): `client_time_ms - offset_ms` is server time.
    pub offset_ms: f64,
    /// Half the winning round trip (ms): the offset is within this of the truth.
    pub uncertainty_ms: f64,
    /// Echoes the window had.
    pub probes: u32,
}

#[derive(Debug, Default)]
struct State {
    /// Probes sent so far.
    sent: u64,
    /// Unanswered probes: number, server wall clock and monotonic clock at sending.
    outstanding: VecDeque<(u64, f64, Instant)>,
    /// The best of the current window, and its echoes.
    best: Option<ClockEstimate>,
    answered: u32,
}

/// One connection's probes and echoes.
#[derive(Debug, Default)]
pub struct ClockProbes {
    state: Mutex<State>,
}

impl ClockProbes {
    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        lock(&self.state)
    }

    /// How long after the previous probe the next one is due (the first: at once).
    pub fn next_delay(&self) -> Duration {
        match self.lock().sent {
            0 => Duration::ZERO,
            n if n < u64::from(BURST_PROBES) => BURST_SPACING,
            _ => PROBE_EVERY,
        }
    }

    /// The next probe, stamped now; the caller sends it at once.
    pub fn next_probe(&self) -> ClockProbe {
        let mut state = self.lock();
        state.sent += 1;
        let (probe, server_time_ms) = (state.sent, wall_ms());
        if state.outstanding.len() == OUTSTANDING {
            state.outstanding.pop_front();
        }
        state.outstanding.push_back((probe, server_time_ms, Instant::now()));
        ClockProbe { probe, server_time_ms }
    }

    /// Takes an echo read now: `Ok(Some(estimate))` when it completes a window, `Err` naming what
    /// is wrong (a bad time, a probe never sent, already answered or too old).
    pub fn echo(&self, echo: &ClockEcho) -> Result<Option<ClockEstimate>, String> {
        self.echo_at(echo, Instant::now())
    }

    fn echo_at(&self, echo: &ClockEcho, now: Instant) -> Result<Option<ClockEstimate>, String> {
        echo.validate()?;
        let mut state = self.lock();
        let Some(at) = state.outstanding.iter().position(|(n, _, _)| *n == echo.probe) else {
            let why = if echo.probe == 0 || echo.probe > state.sent {
                "which this connection never sent"
            } else {
                "which was answered already or is too old"
            };
            return Err(format!("clock_echo for probe {}, {why}; it was ignored", echo.probe));
        };
        let (_, sent_ms, sent_at) = state.outstanding.remove(at).unwrap_or((0, 0.0, now));
        let round_trip_ms = now.saturating_duration_since(sent_at).as_secs_f64() * 1e3;
        let server_time_ms = sent_ms + round_trip_ms / 2.0;
        state.answered += 1;
        let estimate = ClockEstimate {
            server_time_ms,
            offset_ms: echo.client_time_ms - server_time_ms,
            uncertainty_ms: round_trip_ms / 2.0,
            probes: state.answered,
        };
        let answered = state.answered;
        match &mut state.best {
            Some(best) if best.uncertainty_ms <= estimate.uncertainty_ms => best.probes = answered,
            best => *best = Some(estimate),
        }
        let window = if state.sent <= u64::from(BURST_PROBES) { BURST_PROBES } else { WINDOW_PROBES };
        Ok(if state.answered >= window { self::take(&mut state) } else { None })
    }

    /// The current window's estimate, if it had any echo (at the connection's end).
    pub fn finish(&self) -> Option<ClockEstimate> {
        take(&mut self.lock())
    }
}

fn take(state: &mut State) -> Option<ClockEstimate> {
    state.answered = 0;
    state.best.take()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shortest_round_trip_of_a_window_gives_the_offset_within_half_of_it() {
        let probes = ClockProbes::default();
        let start = Instant::now();
        let sent: Vec<ClockProbe> = (0..BURST_PROBES).map(|_| probes.next_probe()).collect();
        // A client clock 5000 ms ahead; the echoes come back after 2k + 1 ms, read halfway.
        let mut last = None;
        for (k, probe) in sent.iter().enumerate() {
            let round_trip = 2.0 * k as f64 + 1.0;
            let client_time_ms = probe.server_time_ms + 5000.0 + round_trip / 2.0;
            let at = start + Duration::from_secs_f64(round_trip / 1e3);
            last = probes.echo_at(&ClockEcho { probe: probe.probe, client_time_ms }, at).unwrap();
            assert_eq!(last.is_some(), k + 1 == BURST_PROBES as usize, "the burst is one window");
        }
        let best = last.unwrap();
        assert!((best.offset_ms - 5000.0).abs() <= best.uncertainty_ms + 0.1, "{best:?}");
        assert!(best.uncertainty_ms < 1.0, "the fastest round trip wins: {best:?}");
        assert_eq!(best.probes, BURST_PROBES);
        assert_eq!(probes.finish(), None, "nothing left over");
    }

    #[test]
    fn echoes_of_probes_never_sent_or_answered_twice_and_bad_times_are_refused() {
        let probes = ClockProbes::default();
        let err = probes.echo(&ClockEcho { probe: 1, client_time_ms: 1.0 }).unwrap_err();
        assert!(err.contains("probe 1, which this connection never sent"), "{err}");
        let probe = probes.next_probe();
        let nan = probes.echo(&ClockEcho { probe: probe.probe, client_time_ms: f64::NAN }).unwrap_err();
        assert!(nan.contains("client_time_ms is NaN"), "{nan}");
        assert!(probes.echo(&ClockEcho { probe: probe.probe, client_time_ms: 7.0 }).unwrap().is_none());
        let twice = probes.echo(&ClockEcho { probe: probe.probe, client_time_ms: 8.0 }).unwrap_err();
        assert!(twice.contains("answered already"), "{twice}");
        let finished = probes.finish().unwrap();
        assert_eq!((finished.probes, finished.offset_ms.round()), (1, (7.0 - finished.server_time_ms).round()));
    }

    #[test]
    fn probes_come_in_a_burst_then_every_few_seconds() {
        let probes = ClockProbes::default();
        let delays: Vec<Duration> = (0..BURST_PROBES + 2)
            .map(|_| {
                let delay = probes.next_delay();
                probes.next_probe();
                delay
            })
            .collect();
        assert_eq!(delays[0], Duration::ZERO);
        assert!(delays[1..BURST_PROBES as usize].iter().all(|d| *d == BURST_SPACING));
        assert_eq!(delays[BURST_PROBES as usize], PROBE_EVERY);
    }
}
