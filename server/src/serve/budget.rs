//! What one session's client may make the server store and log: its marks (and scene moves)
//! within a count and a byte budget a second ([`MarkBudget`], two token buckets holding one
//! second's worth), and its refusals written as one row per kind a second however many there
//! were ([`RefusalLog`]). Both live in the session's receive loop; nothing here is shared.

use std::time::{Duration, Instant};

use touchwalker_proto::{Event, EventCode};
use tracing::warn;

use super::adapter::event;
use super::tap::TapEvent;

/// The window refusals of one kind are gathered in, and the least time between two
/// `rate_limited` events to the client.
pub(crate) const WINDOW: Duration = Duration::from_secs(1);
/// A session over its budget is logged at most this often.
const WARN_EVERY: Duration = Duration::from_secs(5);

/// A session's mark budget: count and bytes a second.
pub(crate) struct MarkBudget {
    per_sec: f64,
    bytes_per_sec: f64,
    count: f64,
    bytes: f64,
    at: Instant,
    /// Refused since the client was last told.
    untold: u64,
    told: Option<Instant>,
    total_refused: u64,
    warned: Option<Instant>,
}

impl MarkBudget {
    /// A full budget of `per_sec` marks and `bytes_per_sec` bytes a second.
    pub fn new(per_sec: u32, bytes_per_sec: usize, now: Instant) -> Self {
        let (per_sec, bytes_per_sec) = (f64::from(per_sec), bytes_per_sec as f64);
        Self {
            per_sec,
            bytes_per_sec,
            count: per_sec,
            bytes: bytes_per_sec,
            at: now,
            untold: 0,
            told: None,
            total_refused: 0,
            warned: None,
        }
    }

    /// Spends one mark of `size` bytes; `Err` when the budget has no room for it, carrying the
    /// `rate_limited` event to send the client (at most one a [`WINDOW`]; `None` meanwhile).
    pub fn spend(&mut self, size: usize, now: Instant) -> Result<(), Option<Event>> {
        let elapsed = now.saturating_duration_since(self.at).as_secs_f64();
        self.at = now;
        self.count = (self.count + elapsed * self.per_sec).min(self.per_sec);
        self.bytes = (self.bytes + elapsed * self.bytes_per_sec).min(self.bytes_per_sec);
        let size = size as f64;
        if self.count >= 1.0 && self.bytes >= size {
            self.count -= 1.0;
            self.bytes -= size;
            return Ok(());
        }
        self.untold += 1;
        self.total_refused += 1;
        if self.warned.is_none_or(|t| now.saturating_duration_since(t) >= WARN_EVERY) {
            self.warned = Some(now);
            warn!(refused = self.total_refused, "a session sends more marks than its budget; they are not recorded");
        }
        if self.told.is_some_and(|t| now.saturating_duration_since(t) < WINDOW) {
            return Err(None);
        }
        self.told = Some(now);
        let message = format!(
            "this session sent more than {} marks or {} bytes of marks a second (the server's max_marks_per_sec and \
             max_mark_bytes_per_sec); {} marks were not recorded since the last such event",
            self.per_sec, self.bytes_per_sec, self.untold
        );
        self.untold = 0;
        Err(Some(event(EventCode::RateLimited, message, None)))
    }
}

/// Refusals of one kind gathered in the current window: the first, and how many followed.
struct Gathered {
    first: TapEvent,
    kind: EventCode,
    more: u64,
}

/// A session's refusals on their way to the recording: one row per kind a [`WINDOW`], the first
/// refusal's, saying how many more of the kind came in that window.
#[derive(Default)]
pub(crate) struct RefusalLog {
    since: Option<Instant>,
    gathered: Vec<Gathered>,
}

impl RefusalLog {
    /// Notes a refusal of `kind` (`notice` makes its row, only called for the first of its kind
    /// in a window); a window that has passed is written through `record` first.
    pub fn note(
        &mut self,
        kind: EventCode,
        now: Instant,
        notice: impl FnOnce() -> TapEvent,
        record: impl FnMut(TapEvent),
    ) {
        self.flush_due(now, record);
        self.since.get_or_insert(now);
        match self.gathered.iter_mut().find(|g| g.kind == kind) {
            Some(g) => g.more += 1,
            None => self.gathered.push(Gathered { first: notice(), kind, more: 0 }),
        }
    }

    /// Writes the gathered rows if their window has passed.
    pub fn flush_due(&mut self, now: Instant, record: impl FnMut(TapEvent)) {
        if self.since.is_some_and(|t| now.saturating_duration_since(t) >= WINDOW) {
            self.flush(record);
        }
    }

    /// Writes the gathered rows now (the session ends).
    pub fn flush(&mut self, mut record: impl FnMut(TapEvent)) {
        self.since = None;
        for Gathered { mut first, kind, more } in self.gathered.drain(..) {
            if more > 0
                && let TapEvent::Notice { message, .. } = &mut first
            {
                let secs = WINDOW.as_secs_f32();
                message.push_str(&format!(" (and {more} more `{}` within {secs} s)", kind.as_str()));
            }
            record(first);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_budget_takes_a_seconds_worth_then_refuses_telling_the_client_once_a_second() {
        let start = Instant::now();
        let mut budget = MarkBudget::new(10, 64 * 1024, start);
        for _ in 0..10 {
            assert!(budget.spend(100, start).is_ok());
        }
        let told = budget.spend(100, start).unwrap_err().expect("the first refusal is told");
        assert_eq!(told.code, EventCode::RateLimited);
        assert!(told.message.contains("max_marks_per_sec") && told.message.contains("10 marks"), "{}", told.message);
        assert!(budget.spend(100, start).unwrap_err().is_none(), "told once a second");
        // A tenth of a second later one more mark fits.
        let later = start + Duration::from_millis(100);
        assert!(budget.spend(100, later).is_ok());
        // Bytes count too: a second's bytes in one go, then nothing until they refill.
        let mut bytes = MarkBudget::new(1000, 8192, start);
        assert!(bytes.spend(4096, start).is_ok() && bytes.spend(4096, start).is_ok());
        assert!(bytes.spend(4096, start).is_err());
        assert!(bytes.spend(4096, start + Duration::from_millis(500)).is_ok());
        assert_eq!(budget.total_refused + bytes.total_refused, 3);
    }

    #[test]
    fn refusals_of_a_kind_become_one_row_a_second_with_their_count() {
        let start = Instant::now();
        let mut log = RefusalLog::default();
        let mut rows = Vec::new();
        let notice =
            |code: EventCode| move || TapEvent::notice("s", &event(code, format!("bad {}", code.as_str()), None));
        for i in 0..1000 {
            let now = start + Duration::from_micros(i * 500);
            log.note(EventCode::BadMessage, now, notice(EventCode::BadMessage), |r| rows.push(r));
        }
        log.note(EventCode::BadInput, start, notice(EventCode::BadInput), |r| rows.push(r));
        assert!(rows.is_empty(), "nothing is written within the window");
        log.note(EventCode::BadMessage, start + WINDOW, notice(EventCode::BadMessage), |r| rows.push(r));
        log.flush(|r| rows.push(r));
        let messages: Vec<String> = rows
            .iter()
            .map(|r| match r {
                TapEvent::Notice { kind, message, .. } => format!("{kind}: {message}"),
                other => panic!("{other:?}"),
            })
            .collect();
        assert_eq!(
            messages,
            [
                "bad_message: bad bad_message (and 999 more `bad_message` within 1 s)",
                "bad_input: bad bad_input",
                "bad_message: bad bad_message",
            ]
        );
    }
}
