//! The tap on the frame path: every session start, applied input with the pose it produced, and
//! session end, as [`TapEvent`]s on a bounded channel. The SQLite recorder will consume it on its
//! own thread; the stepper never waits for it (a full queue drops the event and counts it in
//! `touchwalker_tap_dropped_total`).

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};

use touchwalker_proto::{Condition, Input, Mode, Pose};

use super::metrics::Metrics;

/// Something the recorder may want to keep.
#[derive(Clone, Debug, PartialEq)]
pub enum TapEvent {
    /// A session began.
    SessionStarted {
        /// Its id.
        session_id: String,
        /// How it is stepped.
        mode: Mode,
        /// Its study condition (what moves it; a joystick session's inputs carry `stick`).
        condition: Condition,
        /// The client's name.
        client: String,
        /// Participant label from the hello.
        participant: Option<String>,
        /// Session label from the hello.
        session_label: Option<String>,
        /// The motion source's name and hash.
        model: String,
    },
    /// One step: the input applied (`None` when a realtime tick had no new input and reused
    /// the last) and the pose that came out.
    Frame {
        /// The session.
        session_id: String,
        /// The input that produced this pose.
        input: Option<Input>,
        /// The pose.
        pose: Pose,
    },
    /// A session ended (its state is gone).
    SessionEnded {
        /// The session.
        session_id: String,
        /// Why (`"bye"`, `"resume grace expired"`, `"shutdown"`).
        reason: String,
    },
}

/// The sending end the stepper holds.
#[derive(Clone)]
pub struct Tap {
    sender: SyncSender<TapEvent>,
}

impl Tap {
    /// A tap and its receiving end with room for `capacity` events.
    pub fn channel(capacity: usize) -> (Self, Receiver<TapEvent>) {
        let (sender, receiver) = sync_channel(capacity);
        (Self { sender }, receiver)
    }

    /// Offers an event without waiting; counts it as dropped when the queue is full. A gone
    /// receiver is not an error (the recorder may have stopped).
    pub(crate) fn offer(&self, event: TapEvent, metrics: &Arc<Metrics>) {
        if let Err(TrySendError::Full(_)) = self.sender.try_send(event) {
            metrics.tap_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}
