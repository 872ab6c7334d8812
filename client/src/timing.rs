//! When a realtime client sends its inputs ([`InputClock`]). A realtime session applies, at each
//! tick, the newest input that is due, so an input waits from its send to the next tick: a client
//! on a fixed interval of its own waits the same part of a tick every time (whatever phase it
//! started in), one that sends at random moments half a tick on average, and one that sends just
//! before the tick almost nothing. Every realtime pose says by when the next input must be
//! stamped (`next_input_by_ms`, on the client's own clock); [`SendAt::JustInTime`] sends each
//! input a lead before that deadline, and widens the lead when an input missed its tick.

use std::str::FromStr;

/// How a client spaces its inputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SendAt {
    /// Every period on the client's own clock, whatever the server's phase.
    Interval,
    /// Once per period at a uniformly random moment in it (a finger's events, unrelated to the
    /// server's ticks).
    Random,
    /// A lead before each deadline the poses name; on the client's own interval until one does.
    JustInTime,
}

impl FromStr for SendAt {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        match text {
            "interval" => Ok(Self::Interval),
            "random" => Ok(Self::Random),
            "just-in-time" => Ok(Self::JustInTime),
            other => Err(format!("unknown send timing {other:?}: interval, random or just-in-time")),
        }
    }
}

impl SendAt {
    /// The name [`FromStr`] takes.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Interval => "interval",
            Self::Random => "random",
            Self::JustInTime => "just-in-time",
        }
    }
}

/// The lead a just-in-time client starts with (ms before the deadline).
pub const START_LEAD_MS: f64 = 2.0;
/// The smallest lead it comes down to.
pub const MIN_LEAD_MS: f64 = 1.0;
/// The largest it widens to.
pub const MAX_LEAD_MS: f64 = 15.0;
/// Added to the lead after an input missed the tick it aimed at.
const LEAD_STEP_MS: f64 = 1.0;
/// Taken off the lead after an input made its tick: one miss in about fifty is the balance.
const LEAD_DECAY_MS: f64 = 0.02;
/// A send planned closer to now than this goes for the following tick instead (ms).
const NO_SOONER_MS: f64 = 0.5;

/// Plans a realtime client's sends on its own clock (ms, the clock its inputs are stamped with).
#[derive(Clone, Debug)]
pub struct InputClock {
    mode: SendAt,
    period_ms: f64,
    next_ms: f64,
    /// [`SendAt::Random`]: the start of the period the next send falls in.
    slot_ms: f64,
    rng: u64,
    lead_ms: f64,
    /// [`SendAt::JustInTime`]: the deadline the next send aims at.
    planned_deadline_ms: Option<f64>,
    /// The deadline the last input aimed at and its sequence number, until a pose shows whether
    /// it made its tick.
    aimed: Option<(f64, u64)>,
    /// The latest deadline an input went out for.
    covered_deadline_ms: f64,
    hits: u64,
    misses: u64,
}

impl InputClock {
    /// A clock whose first send is at `now_ms`; `seed` varies the random moments.
    pub fn new(mode: SendAt, period_ms: f64, now_ms: f64, seed: u64) -> Self {
        let mut clock = Self {
            mode,
            period_ms,
            next_ms: now_ms,
            slot_ms: now_ms,
            rng: seed ^ 0x9e37_79b9_7f4a_7c15,
            lead_ms: START_LEAD_MS,
            planned_deadline_ms: None,
            aimed: None,
            covered_deadline_ms: f64::NEG_INFINITY,
            hits: 0,
            misses: 0,
        };
        if mode == SendAt::Random {
            clock.next_ms = now_ms + clock.uniform() * period_ms;
        }
        clock
    }

    /// When the next input goes out.
    pub fn next_send_ms(&self) -> f64 {
        self.next_ms
    }

    /// The lead a just-in-time client keeps before the deadline now (ms).
    pub fn lead_ms(&self) -> f64 {
        self.lead_ms
    }

    /// Inputs that made the tick they aimed at, and those that missed it (just in time).
    pub fn hits_and_misses(&self) -> (u64, u64) {
        (self.hits, self.misses)
    }

    /// Input `seq` went out at `now_ms`: plans the next send.
    pub fn sent(&mut self, seq: u64, now_ms: f64) {
        match self.mode {
            SendAt::Interval => self.next_ms = self.after_interval(now_ms),
            SendAt::Random => {
                self.slot_ms += self.period_ms;
                while self.slot_ms + self.period_ms <= now_ms {
                    self.slot_ms += self.period_ms;
                }
                self.next_ms = self.slot_ms.max(now_ms) + self.uniform() * self.period_ms;
            }
            SendAt::JustInTime => match self.planned_deadline_ms.take() {
                Some(deadline) => {
                    self.aimed = Some((deadline, seq));
                    self.covered_deadline_ms = deadline;
                    // Until a pose names the next deadline, the one a period on.
                    self.next_ms = deadline + self.period_ms - self.lead_ms;
                    self.planned_deadline_ms = Some(deadline + self.period_ms);
                }
                None => self.next_ms = self.after_interval(now_ms),
            },
        }
    }

    /// A pose arrived at `now_ms`, applying input `input_seq`, naming the deadline
    /// `next_input_by_ms` for the next tick.
    pub fn pose(&mut self, input_seq: Option<u64>, next_input_by_ms: Option<f64>, now_ms: f64) {
        let (SendAt::JustInTime, Some(deadline)) = (self.mode, next_input_by_ms) else { return };
        if !deadline.is_finite() {
            return;
        }
        // This pose is the aimed tick's (or a later one's) once its own deadline, a period
        // before the next, is not before the aimed one.
        if let Some((aimed, seq)) = self.aimed
            && deadline - self.period_ms >= aimed - 0.5 * self.period_ms
        {
            if input_seq.is_some_and(|applied| applied >= seq) {
                self.hits += 1;
                self.lead_ms = (self.lead_ms - LEAD_DECAY_MS).max(MIN_LEAD_MS);
            } else {
                self.misses += 1;
                self.lead_ms = (self.lead_ms + LEAD_STEP_MS).min(MAX_LEAD_MS);
            }
            self.aimed = None;
        }
        let mut target = deadline;
        while target - self.lead_ms < now_ms + NO_SOONER_MS || target <= self.covered_deadline_ms + 0.5 * self.period_ms
        {
            target += self.period_ms;
        }
        self.planned_deadline_ms = Some(target);
        self.next_ms = target - self.lead_ms;
    }

    fn after_interval(&self, now_ms: f64) -> f64 {
        let mut next = self.next_ms + self.period_ms;
        while next <= now_ms {
            next += self.period_ms;
        }
        next
    }

    /// A uniform number in [0, 1) (splitmix64).
    fn uniform(&mut self) -> f64 {
        self.rng = self.rng.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.rng;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PERIOD: f64 = 1000.0 / 30.0;

    #[test]
    fn an_interval_client_sends_every_period_and_skips_the_ones_it_slept_through() {
        let mut clock = InputClock::new(SendAt::Interval, PERIOD, 100.0, 1);
        assert_eq!(clock.next_send_ms(), 100.0);
        clock.sent(1, 100.0);
        assert!((clock.next_send_ms() - (100.0 + PERIOD)).abs() < 1e-9);
        clock.sent(2, 100.0 + 3.5 * PERIOD);
        assert!((clock.next_send_ms() - (100.0 + 4.0 * PERIOD)).abs() < 1e-9);
    }

    #[test]
    fn a_random_client_sends_once_a_period_at_moments_spread_over_it() {
        let mut clock = InputClock::new(SendAt::Random, PERIOD, 0.0, 7);
        let mut phases = Vec::new();
        for seq in 0..3000u64 {
            let at = clock.next_send_ms();
            let slot = (at / PERIOD).floor();
            assert_eq!(slot as u64, seq, "one send in each period");
            phases.push(at / PERIOD - slot);
            clock.sent(seq, at);
        }
        phases.sort_by(f64::total_cmp);
        for (q, expected) in [(0.1, 0.1), (0.5, 0.5), (0.9, 0.9)] {
            let got = phases[(q * phases.len() as f64) as usize];
            assert!((got - expected).abs() < 0.03, "quantile {q}: {got}");
        }
    }

    #[test]
    fn a_just_in_time_client_sends_a_lead_before_each_deadline_and_widens_the_lead_after_a_miss() {
        let mut clock = InputClock::new(SendAt::JustInTime, PERIOD, 0.0, 1);
        // No deadline yet: its own interval.
        clock.sent(1, 0.0);
        assert!((clock.next_send_ms() - PERIOD).abs() < 1e-9);
        // A pose at 5 ms says inputs stamped by 30 ms make the next tick.
        clock.pose(Some(1), Some(30.0), 5.0);
        assert!((clock.next_send_ms() - (30.0 - START_LEAD_MS)).abs() < 1e-9);
        clock.sent(2, 28.0);
        // A second pose before that tick names the same deadline: no second send for it.
        clock.pose(Some(1), Some(30.0), 29.0);
        assert!((clock.next_send_ms() - (30.0 + PERIOD - START_LEAD_MS)).abs() < 1e-9);
        // The aimed tick's pose applied input 2: a hit, the lead shrinks a little.
        clock.pose(Some(2), Some(30.0 + PERIOD), 32.0);
        assert_eq!(clock.hits_and_misses(), (1, 0));
        assert!(clock.lead_ms() < START_LEAD_MS);
        let lead = clock.lead_ms();
        assert!((clock.next_send_ms() - (30.0 + PERIOD - lead)).abs() < 1e-9);
        clock.sent(3, 30.0 + PERIOD - lead);
        // The next pose still applies input 2: a miss, the lead grows by a step.
        clock.pose(Some(2), Some(30.0 + 2.0 * PERIOD), 33.0 + PERIOD);
        assert_eq!(clock.hits_and_misses(), (1, 1));
        assert!((clock.lead_ms() - (lead + LEAD_STEP_MS)).abs() < 1e-9);
        // A deadline already past (a pose that came late): the next one ahead.
        clock.pose(Some(3), Some(40.0), 100.0);
        assert!(clock.next_send_ms() > 100.0 && clock.next_send_ms() < 100.0 + PERIOD + 0.5 + 1e-9);
    }
}
