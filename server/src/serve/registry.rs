//! Which sessions exist: ids, resume tokens, whether a connection holds each, and the grace
//! period of a dropped one. A session's motion state lives in the stepper; this is the book of
//! who may reach it.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::Ordering;

use tokio::sync::Notify;
use touchwalker_proto::{Condition, Mode, Secret};

use super::link::SessionLink;
use super::metrics::SessionCounts;

/// `bytes` random bytes from the operating system, as lowercase hex.
pub(crate) fn random_hex(bytes: usize) -> String {
    let mut buf = vec![0u8; bytes];
    // The OS random source failing is not recoverable in any meaningful way for a server that
    // hands out bearer tokens; refuse to continue rather than issue guessable ones.
    if let Err(e) = getrandom::fill(&mut buf) {
        panic!("the operating system's random source failed: {e}");
    }
    buf.iter().map(|b| format!("{b:02x}")).collect()
}

struct Record {
    mode: Mode,
    condition: Condition,
    link: Arc<SessionLink>,
    resume_token: Secret,
    attached: bool,
    /// Increments at every attach, so a grace timer or an old connection knows whether it is
    /// still current.
    epoch: u64,
    /// Tells the attached connection that another one resumed the session.
    taken_over: Arc<Notify>,
    /// The participant whose token opened it; then only that participant's token resumes it.
    owner: Option<String>,
}

/// A session a connection now holds.
#[derive(Clone, Debug)]
pub(crate) struct Claimed {
    pub id: String,
    pub resume_token: Secret,
    pub mode: Mode,
    /// The session's study condition (chosen when it was opened).
    pub condition: Condition,
    pub link: Arc<SessionLink>,
    pub resumed: bool,
    /// The attach this claim is.
    pub epoch: u64,
    /// Signalled when a later connection resumes the session (this one must end).
    pub taken_over: Arc<Notify>,
}

/// Why a claim was refused.
#[derive(Debug, PartialEq, Eq)]
pub(crate) enum ClaimError {
    /// As many sessions as allowed.
    Full(usize),
    /// No session has this token.
    UnknownToken,
}

/// All sessions.
#[derive(Default)]
pub(crate) struct Registry {
    sessions: HashMap<String, Record>,
}

impl Registry {
    /// A new session, if there is room.
    /// `owner`: the participant whose token opens it (`None` for the study token).
    pub fn open(
        &mut self,
        mode: Mode,
        condition: Condition,
        max_sessions: usize,
        owner: Option<String>,
    ) -> Result<Claimed, ClaimError> {
        if self.sessions.len() >= max_sessions {
            return Err(ClaimError::Full(max_sessions));
        }
        let mut id = random_hex(8);
        while self.sessions.contains_key(&id) {
            id = random_hex(8);
        }
        let resume_token = Secret::new(random_hex(16));
        let link = Arc::new(SessionLink::new());
        link.attached.store(true, Ordering::Relaxed);
        link.set_resume_token(&resume_token);
        let taken_over = Arc::new(Notify::new());
        self.sessions.insert(
            id.clone(),
            Record {
                mode,
                condition,
                link: Arc::clone(&link),
                resume_token: resume_token.clone(),
                attached: true,
                epoch: 0,
                taken_over: Arc::clone(&taken_over),
                owner,
            },
        );
        Ok(Claimed { id, resume_token, mode, condition, link, resumed: false, epoch: 0, taken_over })
    }

    /// The session `token` names, attached to a new connection with a fresh token. A session
    /// whose old connection still looks alive (a client often notices a dead network before the
    /// server does) is taken over: the old connection is told to end. With `participant` (a
    /// participant token's), only that participant's sessions are found.
    pub fn resume(&mut self, token: &Secret, participant: Option<&str>) -> Result<Claimed, ClaimError> {
        // Compare against every record (constant time per comparison, no early exit).
        let mut found = None;
        for (id, record) in &self.sessions {
            if record.resume_token.matches(token) {
                found = Some(id.clone());
            }
        }
        let id = found.ok_or(ClaimError::UnknownToken)?;
        let record = self.sessions.get_mut(&id).ok_or(ClaimError::UnknownToken)?;
        if participant.is_some_and(|p| record.owner.as_deref() != Some(p)) {
            return Err(ClaimError::UnknownToken);
        }
        if record.attached {
            record.taken_over.notify_one();
        }
        record.attached = true;
        record.epoch += 1;
        record.taken_over = Arc::new(Notify::new());
        record.resume_token = Secret::new(random_hex(16));
        record.link.set_resume_token(&record.resume_token);
        record.link.clear_latest();
        record.link.attached.store(true, Ordering::Relaxed);
        Ok(Claimed {
            id,
            resume_token: record.resume_token.clone(),
            mode: record.mode,
            condition: record.condition,
            link: Arc::clone(&record.link),
            resumed: true,
            epoch: record.epoch,
            taken_over: Arc::clone(&record.taken_over),
        })
    }

    /// A session saved by another server and claimed from the shared store, attached to this
    /// connection with `resume_token` (already stored as its hash). `None` if the id is taken here.
    pub fn adopt(
        &mut self,
        id: &str,
        mode: Mode,
        condition: Condition,
        owner: Option<String>,
        resume_token: Secret,
        link: Arc<SessionLink>,
    ) -> Option<Claimed> {
        if self.sessions.contains_key(id) {
            return None;
        }
        link.attached.store(true, Ordering::Relaxed);
        link.set_resume_token(&resume_token);
        let taken_over = Arc::new(Notify::new());
        let record = Record {
            mode,
            condition,
            link: Arc::clone(&link),
            resume_token: resume_token.clone(),
            attached: true,
            epoch: 0,
            taken_over: Arc::clone(&taken_over),
            owner,
        };
        self.sessions.insert(id.to_owned(), record);
        Some(Claimed { id: id.to_owned(), resume_token, mode, condition, link, resumed: true, epoch: 0, taken_over })
    }

    /// Forgets a session another server took over, ending its connection here if it has one;
    /// whether it was here.
    pub fn take_away(&mut self, id: &str) -> bool {
        let Some(record) = self.sessions.remove(id) else { return false };
        if record.attached {
            record.taken_over.notify_one();
        }
        record.link.attached.store(false, Ordering::Relaxed);
        true
    }

    /// Sessions no connection holds, with their attach epochs (a draining server moves them).
    pub fn detached(&self) -> Vec<(String, u64)> {
        self.sessions.iter().filter(|(_, r)| !r.attached).map(|(id, r)| (id.clone(), r.epoch)).collect()
    }

    /// Sessions held, connected or not.
    pub fn len(&self) -> usize {
        self.sessions.len()
    }

    /// Marks a session's connection (attach `epoch`) gone; whether it was still the current one
    /// (then a grace timer for `epoch` must follow).
    pub fn detach(&mut self, id: &str, epoch: u64) -> bool {
        let Some(record) = self.sessions.get_mut(id).filter(|r| r.epoch == epoch) else {
            return false;
        };
        record.attached = false;
        record.link.attached.store(false, Ordering::Relaxed);
        record.link.clear_latest();
        true
    }

    /// Forgets a session if it is still detached since `epoch`; whether it did.
    pub fn expire(&mut self, id: &str, epoch: u64) -> bool {
        let stale = self.sessions.get(id).is_some_and(|r| !r.attached && r.epoch == epoch);
        if stale {
            self.sessions.remove(id);
        }
        stale
    }

    /// Forgets a session if attach `epoch` is still the current one; whether it did.
    pub fn remove(&mut self, id: &str, epoch: u64) -> bool {
        let current = self.sessions.get(id).is_some_and(|r| r.epoch == epoch);
        if current {
            self.sessions.remove(id);
        }
        current
    }

    /// Connected and detached sessions.
    pub fn counts(&self) -> SessionCounts {
        let connected = self.sessions.values().filter(|r| r.attached).count();
        SessionCounts { connected, detached: self.sessions.len() - connected }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_session_resumes_once_with_a_fresh_token_and_expires_only_if_still_detached() {
        let mut registry = Registry::default();
        let first = registry.open(Mode::Lockstep, Condition::Touchwalker, 2, None).unwrap();
        assert_eq!(first.resume_token.expose().len(), 32);
        assert!(registry.detach(&first.id, first.epoch));
        let again = registry.resume(&first.resume_token, None).unwrap();
        assert_eq!(again.id, first.id);
        assert_ne!(again.resume_token, first.resume_token);
        assert!(!registry.expire(&first.id, first.epoch), "a resumed session is not expired by the old timer");
        // Resuming a session that still looks connected takes it over from the old connection,
        // whose late detach then changes nothing.
        let third = registry.resume(&again.resume_token, None).unwrap();
        assert!(!registry.detach(&first.id, again.epoch));
        assert_eq!(registry.counts().connected, 1);
        assert!(registry.detach(&first.id, third.epoch));
        assert_eq!(registry.resume(&first.resume_token, None).unwrap_err(), ClaimError::UnknownToken);
        assert!(registry.expire(&first.id, third.epoch));
        assert_eq!(registry.counts(), SessionCounts::default());
    }

    #[test]
    fn the_session_limit_counts_detached_sessions() {
        let mut registry = Registry::default();
        let a = registry.open(Mode::Realtime, Condition::Joystick, 1, None).unwrap();
        registry.detach(&a.id, a.epoch);
        assert_eq!(registry.open(Mode::Realtime, Condition::Joystick, 1, None).unwrap_err(), ClaimError::Full(1));
    }

    #[test]
    fn a_participant_resumes_only_its_own_sessions() {
        let mut registry = Registry::default();
        let theirs = registry.open(Mode::Realtime, Condition::Touchwalker, 4, Some("P01".into())).unwrap();
        let shared = registry.open(Mode::Realtime, Condition::Touchwalker, 4, None).unwrap();
        assert_eq!(registry.resume(&theirs.resume_token, Some("P02")).unwrap_err(), ClaimError::UnknownToken);
        assert_eq!(registry.resume(&shared.resume_token, Some("P01")).unwrap_err(), ClaimError::UnknownToken);
        let again = registry.resume(&theirs.resume_token, Some("P01")).unwrap();
        assert!(again.resumed);
        assert!(registry.resume(&again.resume_token, None).is_ok(), "the study token resumes any session");
    }
}
