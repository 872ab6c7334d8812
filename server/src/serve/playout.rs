//! The realtime input playout buffer: inputs that cross a jittery network arrive bunched and
//! gapped; this applies them at the cadence the client sampled them, a little later. Each input's
//! `client_time_ms` and arrival time give a clock offset; the smallest recent offset is the
//! network's fastest path, and the latest any of the last ~2 s of inputs arrived after it is the
//! jitter allowance. An input is due once `client_time_ms + fastest offset + allowance` has
//! passed. On a quiet link the allowance is the margin (a few ms) and inputs are due about when
//! they arrive.
//!
//! Without it, a tick that finds no fresh input reuses the last and the next tick skips one,
//! which under ±30 ms of jitter cost a finger walk a quarter of its distance.

use std::collections::VecDeque;
use std::sync::OnceLock;
use std::time::Instant;

/// The most a jitter allowance may add to an input's delay (ms). It covers a slow page's late
/// sends as well as the network's jitter: a page whose timer runs at 4–8 Hz sends the inputs it
/// missed up to 250 ms late (`client/web/www/main.js`), and they are still applied in turn.
pub const MAX_ALLOWANCE_MS: f64 = 250.0;
/// Inputs held at most; a longer queue drops its oldest.
pub const MAX_QUEUED: usize = 64;
/// Arrivals the allowance covers: the latest of the last this many (about 2 s at 30 Hz).
const LATENESS_WINDOW: usize = 64;
/// The most added to the latest lateness seen, so an input a little later still makes its tick
/// (ms). Below it the margin is the lateness itself: on a quiet link (loopback, a LAN: lateness
/// well under a millisecond) an input is due within a millisecond or two of its arrival, not 8 ms
/// later, which a client that sends just before the tick (a pose's `next_input_by_ms`) needs.
const MARGIN_MS: f64 = 8.0;
/// How fast the fastest-path offset may rise, so a client clock that runs slow is followed
/// (ms per input; 0.01 ms at 30 inputs/s is 300 ppm).
const OFFSET_DRIFT_MS: f64 = 0.01;

/// Milliseconds on the server's monotonic clock (its origin is the first call).
pub fn monotonic_ms() -> f64 {
    static ORIGIN: OnceLock<Instant> = OnceLock::new();
    ORIGIN.get_or_init(Instant::now).elapsed().as_secs_f64() * 1e3
}

/// Queued inputs of type `T` and the clock estimates.
#[derive(Debug)]
pub struct Playout<T> {
    queue: VecDeque<(f64, T)>,
    /// The input applied last (kept for ticks with nothing due).
    current: Option<T>,
    fastest_offset_ms: Option<f64>,
    /// How late (ms after the fastest path) each recent input arrived.
    lateness_ms: VecDeque<f64>,
    /// The latest of `lateness_ms` (worked out anew only when that one leaves the window).
    latest_ms: f64,
    allowance_ms: f64,
}

impl<T> Default for Playout<T> {
    fn default() -> Self {
        Self {
            queue: VecDeque::new(),
            current: None,
            fastest_offset_ms: None,
            lateness_ms: VecDeque::new(),
            latest_ms: 0.0,
            allowance_ms: 0.0,
        }
    }
}

impl<T: Clone> Playout<T> {
    /// An input sampled at `client_ms` on the client's clock arrived at `now_ms`.
    pub fn arrive(&mut self, now_ms: f64, client_ms: f64, input: T) {
        let offset = now_ms - client_ms;
        let fastest = match self.fastest_offset_ms {
            Some(f) => offset.min(f + OFFSET_DRIFT_MS),
            None => offset,
        };
        self.fastest_offset_ms = Some(fastest);
        let lateness = offset - fastest;
        let gone = if self.lateness_ms.len() == LATENESS_WINDOW { self.lateness_ms.pop_front() } else { None };
        self.lateness_ms.push_back(lateness);
        self.latest_ms = if lateness >= self.latest_ms {
            lateness
        } else if gone == Some(self.latest_ms) {
            self.lateness_ms.iter().copied().fold(0.0, f64::max)
        } else {
            self.latest_ms
        };
        let latest = self.latest_ms;
        self.allowance_ms = (latest + latest.min(MARGIN_MS)).min(MAX_ALLOWANCE_MS);
        if self.queue.len() == MAX_QUEUED {
            self.queue.pop_front();
        }
        self.queue.push_back((client_ms, input));
    }

    /// The input for a tick at `now_ms`: the newest that is due, fresh (`true`), or the last one
    /// applied again (`false`); `None` before any.
    pub fn take(&mut self, now_ms: f64) -> Option<(T, bool)> {
        let fastest = self.fastest_offset_ms.unwrap_or(0.0);
        let mut fresh = None;
        while let Some((client_ms, _)) = self.queue.front() {
            if client_ms + fastest + self.allowance_ms > now_ms {
                break;
            }
            fresh = self.queue.pop_front().map(|(_, input)| input);
        }
        match fresh {
            Some(input) => {
                self.current = Some(input.clone());
                Some((input, true))
            }
            None => self.current.clone().map(|input| (input, false)),
        }
    }

    /// The latest `client_time_ms` an input may carry to be due at a tick at `tick_ms` (on the
    /// client's clock: the fastest path, with the rise the next input may bring it, and the
    /// allowance taken off); `None` before any input.
    pub fn due_by(&self, tick_ms: f64) -> Option<f64> {
        self.fastest_offset_ms.map(|fastest| tick_ms - (fastest + OFFSET_DRIFT_MS) - self.allowance_ms)
    }

    /// The jitter allowance now (ms).
    #[cfg(test)]
    pub fn allowance_ms(&self) -> f64 {
        self.allowance_ms
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn on_a_steady_link_every_input_is_due_on_arrival() {
        let mut playout = Playout::default();
        for i in 0..30 {
            let sampled = f64::from(i) * 33.3;
            playout.arrive(sampled + 40.0, sampled, i);
            assert_eq!(playout.take(sampled + 40.0), Some((i, true)));
        }
        assert!(playout.allowance_ms() < 1e-9);
    }

    #[test]
    fn jittered_inputs_come_out_one_per_tick_in_order() {
        // Inputs every 33.3 ms, arriving 40 ms later give or take 30 ms (fixed pseudo-random),
        // bunched by TCP: never before the one ahead of them.
        let mut playout = Playout::default();
        let mut arrivals = Vec::new();
        let mut last = 0.0f64;
        for i in 0..300u32 {
            let sampled = f64::from(i) * 33.3;
            let jitter = f64::from((i * 7919) % 61) - 30.0;
            last = last.max(sampled + 40.0 + jitter);
            arrivals.push((last, sampled, i));
        }
        let (mut next, mut applied, mut fresh_ticks) = (0, Vec::new(), 0);
        for tick in 0..320u32 {
            let now = f64::from(tick) * 33.3 + 16.0;
            while next < arrivals.len() && arrivals[next].0 <= now {
                let (at, sampled, i) = arrivals[next];
                playout.arrive(at, sampled, i);
                next += 1;
            }
            if let Some((i, fresh)) = playout.take(now) {
                applied.push(i);
                fresh_ticks += u32::from(fresh);
            }
        }
        // After the allowance has grown (the first second), every tick applies the next input.
        let settled = &applied[60..280];
        let steps: Vec<u32> = settled.windows(2).map(|w| w[1] - w[0]).collect();
        assert!(steps.iter().all(|&d| d == 1), "{steps:?}");
        assert!(fresh_ticks >= 290, "{fresh_ticks}");
        assert!(playout.allowance_ms() < MAX_ALLOWANCE_MS);
    }

    #[test]
    fn the_allowance_shrinks_once_a_late_arrival_leaves_the_window() {
        let mut playout = Playout::default();
        playout.arrive(40.0, 0.0, 0);
        playout.arrive(33.3 + 40.0 + 50.0, 33.3, 1);
        assert!((playout.allowance_ms() - (50.0 + MARGIN_MS)).abs() < 0.1);
        for i in 2..(2 + LATENESS_WINDOW as u32) {
            let sampled = f64::from(i) * 33.3;
            playout.arrive(sampled + 40.0 + f64::from(i % 3), sampled, i);
            // Input 1 (50 ms late) is in the window until input 65 pushes it out.
            let expected = if i <= LATENESS_WINDOW as u32 { 50.0 + MARGIN_MS } else { 2.0 + 2.0 };
            assert!((playout.allowance_ms() - expected).abs() < 0.1, "input {i}: {}", playout.allowance_ms());
        }
    }

    #[test]
    fn on_a_quiet_link_the_allowance_is_twice_the_lateness_and_an_input_stamped_by_the_deadline_makes_the_tick() {
        let mut playout = Playout::default();
        assert_eq!(playout.due_by(100.0), None, "no deadline before any input");
        // Arrivals 5 ms after the stamp (the client's clock runs 5 ms behind), up to 0.4 ms late.
        for i in 0..40u32 {
            let sampled = f64::from(i) * 33.3;
            playout.arrive(sampled + 5.0 + f64::from(i % 5) * 0.1, sampled, i);
        }
        // Twice the latest lateness (0.4 ms, less the fastest path's drift of 0.01 ms an input).
        let allowance = playout.allowance_ms();
        assert!((0.7..=0.8).contains(&allowance), "{allowance}");
        let tick_ms = 40.0 * 33.3 + 20.0;
        let deadline = playout.due_by(tick_ms).unwrap();
        assert!((deadline - (tick_ms - 5.0 - allowance)).abs() < 0.1, "{deadline}");
        // Stamped at the deadline, arriving as late as any before: applied at that tick.
        playout.arrive(deadline + 5.4, deadline, 40);
        assert_eq!(playout.take(tick_ms), Some((40, true)));
        // Stamped just after it: not yet.
        playout.arrive(deadline + 33.3 + 0.5 + 5.0, deadline + 33.3 + 0.5, 41);
        assert_eq!(playout.take(tick_ms + 33.3), Some((40, false)));
    }

    #[test]
    fn a_client_clock_that_never_moves_gets_its_newest_input_once_the_allowance_is_spent() {
        let mut playout = Playout::default();
        for i in 0..20 {
            let now = f64::from(i) * 33.0;
            playout.arrive(now, 0.0, i);
            let taken = playout.take(now);
            if now > MAX_ALLOWANCE_MS {
                assert_eq!(taken, Some((i, true)), "at {now} ms");
            }
        }
    }
}
