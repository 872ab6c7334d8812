//! Which sessions exist: ids, resume tokens, whether a connection holds each, and the grace
//! period of a dropped one; the session caps (in all, per address, per participant token), where
//! a detached session never blocks a new one: the oldest detached one the cap counts is evicted.
//! A session's motion state lives in the stepper; this is the book of who may reach it.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::Arc;
use std::sync::atomic::Ordering;

use tokio::sync::Notify;
use touchwalker_proto::{Condition, Mode, Secret};

use super::link::SessionLink;
use super::metrics::SessionCounts;

pub(crate) use crate::basics::random_hex;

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
    /// The address that opened it.
    ip: IpAddr,
    /// Since when no connection holds it (ms since the Unix epoch; `None` while one does).
    detached_ms: Option<u64>,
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
    /// As many sessions as allowed, all of them connected.
    Full(usize),
    /// As many sessions from this address as allowed, all connected.
    AddressFull { ip: IpAddr, limit: usize },
    /// As many sessions of this participant's token as allowed, all connected.
    TokenFull { participant: String, limit: usize },
    /// No session has this token.
    UnknownToken,
}

impl ClaimError {
    /// What the client is told.
    pub fn message(&self) -> String {
        match self {
            Self::Full(n) => format!("the server holds its maximum of {n} sessions, all connected; try again later"),
            Self::AddressFull { ip, limit } => format!(
                "{ip} holds its maximum of {limit} connected sessions (max_sessions_per_address); end one first"
            ),
            Self::TokenFull { participant, limit } => format!(
                "participant {participant}'s token holds its maximum of {limit} connected sessions \
                 (max_sessions_per_token); end one first"
            ),
            Self::UnknownToken => {
                "no session has this resume token (unknown, expired, or replaced by a newer one)".into()
            }
        }
    }
}

/// Who holds a session: the participant whose token opened it (`None` for the study token) and
/// the address it came from.
#[derive(Clone, Debug)]
pub(crate) struct OpenedBy {
    pub owner: Option<String>,
    pub ip: IpAddr,
}

/// How many sessions may be held at once: in all, per opening address, per participant token
/// (`usize::MAX`: no limit).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Caps {
    pub total: usize,
    pub per_address: usize,
    pub per_token: usize,
}

/// A session opened, and the detached sessions evicted to make room for it (the stepper must
/// end them).
#[derive(Debug)]
pub(crate) struct Opened {
    pub claimed: Claimed,
    pub evicted: Vec<Evicted>,
}

/// A detached session evicted, and when its connection went (ms since the Unix epoch).
#[derive(Debug, PartialEq, Eq)]
pub(crate) struct Evicted {
    pub id: String,
    pub detached_ms: u64,
}

/// All sessions.
#[derive(Default)]
pub(crate) struct Registry {
    sessions: HashMap<String, Record>,
}

impl Registry {
    /// A new session from `ip`, if the caps leave room once the oldest detached sessions they
    /// count are evicted. `owner`: the participant whose token opens it (`None` for the study
    /// token).
    pub fn open(
        &mut self,
        mode: Mode,
        condition: Condition,
        caps: Caps,
        owner: Option<String>,
        ip: IpAddr,
    ) -> Result<Opened, ClaimError> {
        let mut evicted = Vec::new();
        let same_address = |r: &Record| r.ip == ip;
        self.make_room(caps.per_address, same_address, &mut evicted)
            .map_err(|()| ClaimError::AddressFull { ip, limit: caps.per_address })?;
        if let Some(participant) = &owner {
            let same_token = |r: &Record| r.owner.as_ref() == Some(participant);
            self.make_room(caps.per_token, same_token, &mut evicted)
                .map_err(|()| ClaimError::TokenFull { participant: participant.clone(), limit: caps.per_token })?;
        }
        self.make_room(caps.total, |_| true, &mut evicted).map_err(|()| ClaimError::Full(caps.total))?;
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
                ip,
                detached_ms: None,
            },
        );
        let claimed = Claimed { id, resume_token, mode, condition, link, resumed: false, epoch: 0, taken_over };
        Ok(Opened { claimed, evicted })
    }

    /// Evicts the oldest detached sessions `counted` counts until fewer than `limit` are held
    /// (their ids go to `evicted`); `Err` when the rest are all connected.
    fn make_room(
        &mut self,
        limit: usize,
        counted: impl Fn(&Record) -> bool,
        evicted: &mut Vec<Evicted>,
    ) -> Result<(), ()> {
        while self.sessions.values().filter(|r| counted(r)).count() >= limit {
            let oldest = self
                .sessions
                .iter()
                .filter(|(_, r)| counted(r))
                .filter_map(|(id, r)| r.detached_ms.map(|since| (since, id.clone())))
                .min();
            let Some((detached_ms, id)) = oldest else { return Err(()) };
            self.sessions.remove(&id);
            evicted.push(Evicted { id, detached_ms });
        }
        Ok(())
    }

    /// Room for one more session among `total`, evicting the oldest detached one if need be (a
    /// session another server saved, resumed here); the evicted ids.
    pub fn room_for_one(&mut self, total: usize) -> Result<Vec<Evicted>, ClaimError> {
        let mut evicted = Vec::new();
        self.make_room(total, |_| true, &mut evicted).map_err(|()| ClaimError::Full(total))?;
        Ok(evicted)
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
        record.detached_ms = None;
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
        OpenedBy { owner, ip }: OpenedBy,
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
            ip,
            detached_ms: None,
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

    /// Marks a session's connection (attach `epoch`) gone; when (ms since the Unix epoch) if it
    /// was still the current one (then a grace timer for `epoch` must follow).
    pub fn detach(&mut self, id: &str, epoch: u64) -> Option<u64> {
        let record = self.sessions.get_mut(id).filter(|r| r.epoch == epoch)?;
        let now_ms = super::tap::now_ms();
        record.attached = false;
        record.detached_ms = Some(now_ms);
        record.link.attached.store(false, Ordering::Relaxed);
        record.link.clear_latest();
        Some(now_ms)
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

    const ANY: Caps = Caps { total: 4, per_address: usize::MAX, per_token: usize::MAX };
    const HERE: IpAddr = IpAddr::V4(std::net::Ipv4Addr::new(10, 0, 0, 7));

    fn open(registry: &mut Registry, caps: Caps, owner: Option<&str>, ip: IpAddr) -> Result<Opened, ClaimError> {
        registry.open(Mode::Realtime, Condition::Touchwalker, caps, owner.map(str::to_owned), ip)
    }

    #[test]
    fn a_session_resumes_once_with_a_fresh_token_and_expires_only_if_still_detached() {
        let mut registry = Registry::default();
        let first = registry.open(Mode::Lockstep, Condition::Touchwalker, ANY, None, HERE).unwrap().claimed;
        assert_eq!(first.resume_token.expose().len(), 32);
        assert!(registry.detach(&first.id, first.epoch).is_some());
        let again = registry.resume(&first.resume_token, None).unwrap();
        assert_eq!(again.id, first.id);
        assert_ne!(again.resume_token, first.resume_token);
        assert!(!registry.expire(&first.id, first.epoch), "a resumed session is not expired by the old timer");
        // Resuming a session that still looks connected takes it over from the old connection,
        // whose late detach then changes nothing.
        let third = registry.resume(&again.resume_token, None).unwrap();
        assert!(registry.detach(&first.id, again.epoch).is_none());
        assert_eq!(registry.counts().connected, 1);
        assert!(registry.detach(&first.id, third.epoch).is_some());
        assert_eq!(registry.resume(&first.resume_token, None).unwrap_err(), ClaimError::UnknownToken);
        assert!(registry.expire(&first.id, third.epoch));
        assert_eq!(registry.counts(), SessionCounts::default());
    }

    #[test]
    fn a_full_server_evicts_its_oldest_detached_session_and_refuses_only_when_all_are_connected() {
        let mut registry = Registry::default();
        let caps = Caps { total: 2, ..ANY };
        let a = open(&mut registry, caps, None, HERE).unwrap().claimed;
        let b = open(&mut registry, caps, None, HERE).unwrap().claimed;
        assert_eq!(open(&mut registry, caps, None, HERE).unwrap_err(), ClaimError::Full(2), "both connected");
        registry.detach(&b.id, b.epoch);
        std::thread::sleep(std::time::Duration::from_millis(3));
        registry.detach(&a.id, a.epoch);
        let c = open(&mut registry, caps, None, HERE).unwrap();
        assert_eq!(c.evicted.iter().map(|e| &e.id).collect::<Vec<_>>(), [&b.id], "the one detached longest goes");
        assert_eq!(registry.resume(&b.resume_token, None).unwrap_err(), ClaimError::UnknownToken);
        assert!(!registry.expire(&b.id, b.epoch), "its grace timer finds nothing");
        assert!(registry.resume(&a.resume_token, None).is_ok(), "the other is still resumable");
    }

    #[test]
    fn the_caps_per_address_and_per_token_hold_each_on_its_own() {
        let mut registry = Registry::default();
        let caps = Caps { total: 10, per_address: 2, per_token: 1 };
        let other: IpAddr = [10, 0, 0, 8].into();
        open(&mut registry, caps, None, HERE).unwrap();
        let second = open(&mut registry, caps, None, HERE).unwrap().claimed;
        let refused = open(&mut registry, caps, None, HERE).unwrap_err();
        assert_eq!(refused, ClaimError::AddressFull { ip: HERE, limit: 2 });
        assert!(refused.message().contains("10.0.0.7") && refused.message().contains("max_sessions_per_address"));
        assert!(open(&mut registry, caps, None, other).is_ok(), "another address is not affected");
        registry.detach(&second.id, second.epoch);
        let ids = |opened: Opened| opened.evicted.into_iter().map(|e| e.id).collect::<Vec<_>>();
        assert_eq!(ids(open(&mut registry, caps, None, HERE).unwrap()), [second.id], "its own detached one goes");
        let p01 = open(&mut registry, caps, Some("P01"), other).unwrap().claimed;
        let refused = open(&mut registry, caps, Some("P01"), [10, 0, 0, 9].into()).unwrap_err();
        assert!(
            refused.message().contains("P01") && refused.message().contains("max_sessions_per_token"),
            "{refused:?}"
        );
        registry.detach(&p01.id, p01.epoch);
        assert_eq!(ids(open(&mut registry, caps, Some("P01"), [10, 0, 0, 9].into()).unwrap()), [p01.id]);
    }

    #[test]
    fn a_participant_resumes_only_its_own_sessions() {
        let mut registry = Registry::default();
        let theirs = open(&mut registry, ANY, Some("P01"), HERE).unwrap().claimed;
        let shared = open(&mut registry, ANY, None, HERE).unwrap().claimed;
        assert_eq!(registry.resume(&theirs.resume_token, Some("P02")).unwrap_err(), ClaimError::UnknownToken);
        assert_eq!(registry.resume(&shared.resume_token, Some("P01")).unwrap_err(), ClaimError::UnknownToken);
        let again = registry.resume(&theirs.resume_token, Some("P01")).unwrap();
        assert!(again.resumed);
        assert!(registry.resume(&again.resume_token, None).is_ok(), "the study token resumes any session");
    }
}
