//! Handing sessions between servers: what this server saves of each live session
//! ([`SavedSession`] and the motion source's [`Snapshot`]), the [`SessionStore`] it saves to and
//! claims from, and the check that refuses a saved session another model made. A client whose
//! server died (or drained) reconnects with its resume token and another server continues from
//! the last save. The shared store itself (PostgreSQL) is `crate::cluster`'s; serve knows only
//! this trait.
//!
//! A handoff is fenced: a server steps a session it saves only while it holds its [`Lease`],
//! renewed by each save the store commits (for [`lease_ms`] from when the row was made, on its
//! own clock) and revoked the moment a save finds another server has claimed the session. The
//! claiming server waits until the old one says it stopped (its last tick) or its lease has run
//! out, and numbers its ticks after the most the old one can have stepped, so no tick is stepped
//! (or recorded) by two servers.

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use serde::Serialize;
use sha2::{Digest, Sha256};
use touchwalker_proto::{Condition, Mode, Secret};

use super::source::{Snapshot, SourceInfo};

/// The version of what [`SavedSession`] and its state bytes mean; a store's row of another
/// version is refused.
pub const STATE_FORMAT: i32 = 1;

/// A session's book-keeping beside its motion state: enough for another server to take it on.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SavedSession {
    /// The session's id (the recording's too).
    pub session_id: String,
    /// SHA-256 (hex) of the session's current resume token; the token itself is never stored.
    pub token_sha256: String,
    /// How it is stepped.
    pub mode: Mode,
    /// Its study condition.
    pub condition: Condition,
    /// The motion source that made the state (name and hash, as the hello shows them).
    pub model_name: String,
    /// See `model_name`.
    pub model_hash: String,
    /// The participant whose token opened it (then only that token resumes it).
    pub owner: Option<String>,
    /// The hello's labels (client name, participant, session label).
    pub client: String,
    /// See `client`.
    pub participant: Option<String>,
    /// See `client`.
    pub session_label: Option<String>,
    /// The last accepted input sequence number.
    pub last_seq: Option<u64>,
    /// The state's step count when saved.
    pub steps: u64,
}

/// How long a save lets its server step the session (ms): three saves' worth, at least 1 s.
pub fn lease_ms(state_save_ms: u64) -> u64 {
    state_save_ms.saturating_mul(3).max(1000)
}

/// Milliseconds on this process's monotonic clock (what leases are measured in).
pub fn monotonic_ms() -> u64 {
    static START: OnceLock<Instant> = OnceLock::new();
    u64::try_from(START.get_or_init(Instant::now).elapsed().as_millis()).unwrap_or(u64::MAX)
}

/// This server's right to step one session, shared by the stepper (which checks it before every
/// step) and the store (which renews and revokes it). Until its first save a session is nobody
/// else's to claim, so a new lease has no end.
#[derive(Debug)]
pub struct Lease {
    /// Until when ([`monotonic_ms`]) steps are allowed.
    until_ms: AtomicU64,
    revoked: AtomicBool,
    /// The newest tick stepped under it (what the server reports when it lets go).
    last_tick: AtomicU64,
}

impl Default for Lease {
    fn default() -> Self {
        Self { until_ms: AtomicU64::new(u64::MAX), revoked: AtomicBool::new(false), last_tick: AtomicU64::new(0) }
    }
}

impl Lease {
    /// Whether the session may be stepped at `now_ms` ([`monotonic_ms`]).
    pub fn allows(&self, now_ms: u64) -> bool {
        !self.revoked.load(Ordering::Acquire) && now_ms < self.until_ms.load(Ordering::Acquire)
    }

    /// The store committed a save made at `made_ms` asking for `lease_ms`: steps are allowed
    /// until then.
    pub fn renew(&self, made_ms: u64, lease_ms: u64) {
        self.until_ms.store(made_ms.saturating_add(lease_ms), Ordering::Release);
    }

    /// Another server holds the session now: no more steps here, ever.
    pub fn revoke(&self) {
        self.revoked.store(true, Ordering::Release);
    }

    /// Notes a tick stepped under the lease.
    pub fn stepped(&self, tick: u64) {
        self.last_tick.store(tick, Ordering::Relaxed);
    }

    /// The newest tick stepped under the lease.
    pub fn last_tick(&self) -> u64 {
        self.last_tick.load(Ordering::Relaxed)
    }
}

/// One session to save: its book-keeping and its motion state (encoded by the store's thread).
pub struct SaveRow {
    /// Its book-keeping.
    pub session: SavedSession,
    /// Its motion state.
    pub state: Snapshot,
    /// The session's lease here, renewed when this save commits, revoked if another server
    /// claimed it meanwhile.
    pub lease: std::sync::Arc<Lease>,
    /// When the row was made ([`monotonic_ms`]): the renewed lease runs from then.
    pub made_ms: u64,
    /// How long the save lets this server go on stepping (ms); 0 for a session already let go
    /// (a drained session's last save: nobody steps it until it is claimed).
    pub lease_ms: u64,
}

/// What the server that held a claimed session did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Predecessor {
    /// Nobody was stepping it (a drained server's last save, or one whose lease had run out
    /// before it saved again).
    Released,
    /// It stepped the session until it saw the claim, and stopped after this tick.
    Stopped {
        /// Its last tick.
        last_tick: u64,
    },
    /// It did not answer before its lease ran out: it stepped at most this long (ms) past the
    /// saved state.
    LeaseRanOut {
        /// The lease its last save gave it (ms).
        lease_ms: u64,
    },
}

impl Predecessor {
    /// The step count a session saved at `saved_steps` continues from here, at `fps`, so that
    /// no tick repeats one the predecessor stepped.
    pub fn continue_from(self, saved_steps: u64, fps: f32) -> u64 {
        match self {
            Self::Released => saved_steps,
            Self::Stopped { last_tick } => saved_steps.max(last_tick + 1),
            // At most one tick a period until the lease ended, and one at its edge.
            Self::LeaseRanOut { lease_ms } => {
                saved_steps + (lease_ms as f64 / 1000.0 * f64::from(fps.max(1.0))).ceil() as u64 + 2
            }
        }
    }
}

/// A saved session this server has just taken over.
#[derive(Clone, Debug)]
pub struct ClaimedState {
    /// Its book-keeping (with the new token's hash).
    pub session: SavedSession,
    /// The motion source's encoded state.
    pub state: Vec<u8>,
    /// The server that saved it.
    pub from_instance: String,
    /// When it was saved (ms since the epoch).
    pub saved_ms: i64,
    /// The highest step the recording in the same store holds for it, if any: the restored
    /// session continues after it, so recorded ticks stay unique.
    pub recorded_steps: Option<u64>,
    /// What its previous server did (the claim waited for it to stop, or its lease to end).
    pub previous: Predecessor,
    /// When ([`monotonic_ms`]) the lease the claim gave this server began: taken before the
    /// store wrote it, so this server's lease ends no later than the store's.
    pub lease_from_ms: u64,
}

/// What a claim found.
#[derive(Debug)]
pub enum ClaimOutcome {
    /// Taken over: the store now names this server and the new token.
    Claimed(Box<ClaimedState>),
    /// Found, but this server cannot continue it (the message says why); left as it was.
    Incompatible(String),
    /// No saved session has this token (for this participant).
    Unknown,
}

/// The shared store of sessions' saved states and of the servers that hold them. The methods
/// that wait (`claim`, `rotate_token`, `save_now`, `overview`) are called from blocking
/// threads; the others only queue.
pub trait SessionStore: Send + Sync + 'static {
    /// Queues rows to write (never waits; what the queue cannot take is counted lost).
    fn save(&self, rows: Vec<SaveRow>);
    /// Writes rows now and waits until they are committed (a drained session's last state).
    fn save_now(&self, rows: Vec<SaveRow>) -> Result<(), String>;
    /// Takes over the session saved with `token_sha256` (for `participant`, if given), giving it
    /// `new_token_sha256` and this server a lease of `lease_ms`, if `check` accepts it. When
    /// another server still holds the session's lease, waits until that server stopped stepping
    /// it or its lease ran out.
    fn claim(
        &self,
        token_sha256: &str,
        new_token_sha256: &str,
        participant: Option<&str>,
        lease_ms: u64,
        check: &dyn Fn(&SavedSession, i32) -> Result<(), String>,
    ) -> Result<ClaimOutcome, String>;
    /// A session resumed here got a fresh resume token: store its hash now.
    fn rotate_token(&self, session_id: &str, token_sha256: &str) -> Result<(), String>;
    /// Queues the removal of an ended session's saved state.
    fn forget(&self, session_id: &str);
    /// This server's load, for its registration (sessions held, draining or not).
    fn report_load(&self, sessions: usize, draining: bool);
    /// Every registered server and every saved session, as JSON (the admin view).
    fn overview(&self) -> Result<serde_json::Value, String>;
    /// Sessions this server still holds that another server has claimed since (a client that
    /// reconnected elsewhere while this one had not noticed its drop); each is returned once.
    fn taken_elsewhere(&self) -> Vec<String>;
    /// Appends the store's counters to the Prometheus text of `/metrics`.
    fn render_metrics(&self, out: &mut String);
}

/// The hex SHA-256 of a token (a resume token; a study's participant token).
pub fn token_sha256(token: &Secret) -> String {
    Sha256::digest(token.expose().as_bytes()).iter().map(|b| format!("{b:02x}")).collect()
}

/// Whether this server, offering `offers`, can continue a session saved in `format`: the same
/// state format, and the condition offered by the very model (name and hash) that saved it.
pub fn check_compatible(saved: &SavedSession, format: i32, offers: &[(Condition, SourceInfo)]) -> Result<(), String> {
    if format != STATE_FORMAT {
        return Err(format!(
            "the session was saved in state format {format}, this server reads format {STATE_FORMAT}; resume it on a server of its own version"
        ));
    }
    let Some((_, info)) = offers.iter().find(|(c, _)| *c == saved.condition) else {
        return Err(format!("the session runs the `{}` condition, which this server does not offer", saved.condition));
    };
    if info.model.name != saved.model_name || info.model.hash != saved.model_hash {
        return Err(format!(
            "the session was saved by model {} (hash {}), this server runs {} (hash {}): its motion state cannot continue on another model",
            saved.model_name, saved.model_hash, info.model.name, info.model.hash
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serve::MotionSource;
    use crate::serve::scripted::ScriptedSource;

    fn saved(model_hash: &str) -> SavedSession {
        SavedSession {
            session_id: "a".into(),
            token_sha256: token_sha256(&Secret::new("t")),
            mode: Mode::Realtime,
            condition: Condition::Touchwalker,
            model_name: "scripted".into(),
            model_hash: model_hash.into(),
            owner: None,
            client: "test".into(),
            participant: None,
            session_label: None,
            last_seq: Some(3),
            steps: 10,
        }
    }

    #[test]
    fn a_session_saved_by_another_model_or_format_is_refused_with_what_differs() {
        let offers = ScriptedSource::default().offers();
        assert!(check_compatible(&saved("scripted-v1"), STATE_FORMAT, &offers).is_ok());
        let other = check_compatible(&saved("scripted-v0"), STATE_FORMAT, &offers).unwrap_err();
        assert!(other.contains("scripted-v0") && other.contains("scripted-v1"), "{other}");
        let format = check_compatible(&saved("scripted-v1"), STATE_FORMAT + 1, &offers).unwrap_err();
        assert!(format.contains("format 2"), "{format}");
        let joystick = SavedSession { condition: Condition::Joystick, ..saved("scripted-v1") };
        assert!(check_compatible(&joystick, STATE_FORMAT, &offers).unwrap_err().contains("joystick"));
    }

    #[test]
    fn a_lease_allows_steps_until_it_ends_or_is_revoked_and_a_successor_numbers_after_it() {
        let lease = Lease::default();
        assert!(lease.allows(u64::MAX - 1), "a session never saved is nobody else's");
        lease.renew(1_000, 1_500);
        assert!(lease.allows(2_499) && !lease.allows(2_500));
        lease.revoke();
        lease.renew(5_000, 1_500);
        assert!(!lease.allows(5_001), "a revoked lease stays revoked");
        assert_eq!(Predecessor::Released.continue_from(40, 30.0), 40);
        assert_eq!(Predecessor::Stopped { last_tick: 57 }.continue_from(40, 30.0), 58);
        assert_eq!(Predecessor::LeaseRanOut { lease_ms: 1_500 }.continue_from(40, 30.0), 40 + 45 + 2);
    }

    #[test]
    fn tokens_are_stored_as_their_sha256() {
        let hash = token_sha256(&Secret::new("abc"));
        assert_eq!(hash, "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    }

    #[test]
    fn a_scripted_state_survives_its_snapshot_and_takes_the_given_step_count() {
        let source = ScriptedSource::default();
        let state = source.new_state(touchwalker_motion::AvatarFrame::IDENTITY, Condition::Touchwalker);
        let bytes = source.snapshot(&state).unwrap().encode().unwrap();
        let restored = source.restore(Condition::Touchwalker, &bytes, 42).unwrap();
        assert_eq!(source.steps(&restored), 42);
        assert_eq!(source.pose(&restored).avatar, source.pose(&state).avatar);
        let err = source.restore(Condition::Touchwalker, &bytes[..bytes.len() / 2], 0).unwrap_err();
        assert!(err.contains("does not decode"), "{err}");
    }
}
