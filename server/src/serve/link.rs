//! What a session's connection, the registry and the stepper share: [`SessionLink`]. It outlives
//! connections (a resumed session's new connection picks up the same link). The connection writes
//! realtime inputs into it (a [`Playout`] buffer that evens out network jitter); the stepper
//! writes the newest pose and any step errors into its outbox. Both sides are bounded: at most
//! [`MAX_QUEUED`](super::playout::MAX_QUEUED) inputs, one pending pose, [`OUTBOX_EVENTS`] events.

use std::collections::VecDeque;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

use tokio::sync::Notify;
use touchwalker_proto::{Event, Input, Pose};

use super::playout::{Playout, monotonic_ms};
use crate::runtime::StepInput;

/// Step errors an outbox keeps before dropping the oldest.
pub(crate) const OUTBOX_EVENTS: usize = 16;

pub(crate) use crate::basics::lock;

/// A realtime input as a tick takes it.
#[derive(Clone, Debug)]
pub(crate) struct TakenInput {
    /// The runtime's form.
    pub step: StepInput,
    /// The wire form and when it arrived, when this is its first application (`None`: a reuse).
    pub fresh: Option<(Input, Instant)>,
    /// The latest client time an input may carry to be applied at the next tick (the pose's
    /// `next_input_by_ms`).
    pub next_input_by_ms: Option<f64>,
}

/// What the stepper has for a session's connection: the newest pose (a slow reader only ever gets
/// the newest; replaced ones are counted) and step errors.
#[derive(Debug, Default)]
pub(crate) struct Outbox {
    /// The newest unsent pose.
    pub pose: Option<Pose>,
    /// Unsent step-error events.
    pub events: VecDeque<Event>,
}

/// What a session's connection and the stepper share.
#[derive(Debug, Default)]
pub(crate) struct SessionLink {
    latest: Mutex<Playout<(StepInput, Input, Instant)>>,
    outbox: Mutex<Outbox>,
    /// Signalled whenever the outbox gains something.
    pub ready: Notify,
    /// Whether a connection is attached (realtime sessions are stepped only then).
    pub attached: AtomicBool,
    /// Poses replaced before they were sent.
    pub dropped_poses: AtomicU64,
    /// The last accepted input sequence number (`u64::MAX` for none).
    last_seq: AtomicU64,
    /// Whether the last accepted `seq` was `u64::MAX` itself (then nothing can follow it).
    seq_exhausted: AtomicBool,
    /// The tick of the session's newest pose.
    latest_tick: AtomicU64,
    /// SHA-256 of the current resume token, for the session-state store (`handoff`).
    resume_sha256: Mutex<String>,
    /// This server's right to step the session (ends only where a shared store holds it).
    pub lease: std::sync::Arc<super::handoff::Lease>,
}

impl SessionLink {
    pub fn new() -> Self {
        Self { last_seq: AtomicU64::new(u64::MAX), ..Self::default() }
    }

    /// Queues a realtime input for the tick its playout time falls in.
    pub fn set_latest(&self, step: StepInput, wire: Input) {
        let client_ms = wire.client_time_ms;
        lock(&self.latest).arrive(monotonic_ms(), client_ms, (step, wire, Instant::now()));
    }

    /// Forgets the pending inputs (on disconnect: a resumed avatar waits for new input).
    pub fn clear_latest(&self) {
        *lock(&self.latest) = Playout::default();
    }

    /// The input for this tick, if any: the newest due, marked fresh the first time it is taken;
    /// with the deadline for the tick due at `next_tick_ms` ([`monotonic_ms`]).
    pub fn take_latest(&self, next_tick_ms: f64) -> Option<TakenInput> {
        let mut playout = lock(&self.latest);
        let ((step, wire, received), fresh) = playout.take(monotonic_ms())?;
        let next_input_by_ms = playout.due_by(next_tick_ms);
        Some(TakenInput { step, fresh: fresh.then_some((wire, received)), next_input_by_ms })
    }

    /// Takes what is waiting to be sent.
    pub fn take_outbox(&self) -> Outbox {
        std::mem::take(&mut *lock(&self.outbox))
    }

    /// The last accepted input sequence number.
    pub fn last_seq(&self) -> Option<u64> {
        let v = self.last_seq.load(Ordering::Relaxed);
        (v != u64::MAX || self.seq_exhausted.load(Ordering::Relaxed)).then_some(v)
    }

    /// Records an accepted input sequence number.
    pub fn set_last_seq(&self, seq: u64) {
        self.last_seq.store(seq, Ordering::Relaxed);
        if seq == u64::MAX {
            self.seq_exhausted.store(true, Ordering::Relaxed);
        }
    }

    /// SHA-256 of the session's current resume token.
    pub fn resume_sha256(&self) -> String {
        lock(&self.resume_sha256).clone()
    }

    /// Notes the session's new resume token (its hash is what the state store keeps).
    pub fn set_resume_token(&self, token: &touchwalker_proto::Secret) {
        *lock(&self.resume_sha256) = super::handoff::token_sha256(token);
    }

    /// The tick of the session's newest pose.
    pub fn latest_tick(&self) -> u64 {
        self.latest_tick.load(Ordering::Relaxed)
    }

    /// Records the tick of the session's newest pose.
    pub fn set_latest_tick(&self, tick: u64) {
        self.latest_tick.store(tick, Ordering::Relaxed);
    }

    /// Offers the newest pose; whether it replaced one that was never sent.
    pub fn put_pose(&self, pose: Pose) -> bool {
        self.set_latest_tick(pose.tick);
        let replaced = lock(&self.outbox).pose.replace(pose).is_some();
        self.ready.notify_one();
        replaced
    }

    /// Queues a step-error event (the oldest goes when full).
    pub fn put_event(&self, event: Event) {
        let mut outbox = lock(&self.outbox);
        if outbox.events.len() >= OUTBOX_EVENTS {
            outbox.events.pop_front();
        }
        outbox.events.push_back(event);
        drop(outbox);
        self.ready.notify_one();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use touchwalker_proto::{AvatarInfo, EventCode};

    fn pose(tick: u64) -> Pose {
        Pose {
            tick,
            input_seq: None,
            client_time_ms: None,
            server_time_ms: 0,
            root_position_m: [0.0; 3],
            root_rotation: [0.0, 0.0, 0.0, 1.0],
            local_rotations: Vec::new(),
            avatar: AvatarInfo { origin_m: [0.0; 2], heading_rad: 0.0 },
            contacts: [false; 2],
            foot_heights_m: [0.0; 2],
            dropped_poses: 0,
            next_input_by_ms: None,
        }
    }

    #[test]
    fn a_slow_reader_gets_only_the_newest_pose_and_replacements_are_reported() {
        let link = SessionLink::new();
        assert!(!link.put_pose(pose(1)));
        assert!(link.put_pose(pose(2)), "pose 1 was never sent: replaced");
        for i in 0..20 {
            link.put_event(Event { code: EventCode::StepFailed, message: "x".into(), seq: Some(i) });
        }
        let outbox = link.take_outbox();
        assert_eq!(outbox.pose.map(|p| p.tick), Some(2));
        assert_eq!(outbox.events.len(), OUTBOX_EVENTS, "events are bounded");
        assert_eq!(outbox.events.back().and_then(|e| e.seq), Some(19), "the newest are kept");
        assert!(!link.put_pose(pose(3)), "after a send nothing is replaced");
    }

    #[test]
    fn the_largest_seq_is_remembered_as_accepted() {
        let link = SessionLink::new();
        assert_eq!(link.last_seq(), None);
        link.set_last_seq(u64::MAX);
        assert_eq!(link.last_seq(), Some(u64::MAX), "u64::MAX is a seq, not 'none'");
    }
}
