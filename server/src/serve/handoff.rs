//! Handing sessions between servers: what this server saves of each live session
//! ([`SavedSession`] and the motion source's [`Snapshot`]), the [`SessionStore`] it saves to and
//! claims from, and the check that refuses a saved session another model made. A client whose
//! server died (or drained) reconnects with its resume token and another server continues from
//! the last save. The shared store itself (PostgreSQL) is `crate::cluster`'s; serve knows only
//! this trait.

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

/// One session to save: its book-keeping and its motion state (encoded by the store's thread).
pub struct SaveRow {
    /// Its book-keeping.
    pub session: SavedSession,
    /// Its motion state.
    pub state: Snapshot,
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
    /// `new_token_sha256`, if `check` accepts it.
    fn claim(
        &self,
        token_sha256: &str,
        new_token_sha256: &str,
        participant: Option<&str>,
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
