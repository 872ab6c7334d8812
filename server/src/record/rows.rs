//! What a recording holds, as plain rows both backends read and write: a server run, a model,
//! a session, a frame, an event; and the conversions between frames and the wire pose and
//! runtime step input they were made from.

use glam::Vec2;
use serde::Serialize;
use touchwalker_proto::{AvatarInfo, Input, Pose, SkeletonInfo};

use crate::runtime::StepInput;

/// One server process that recorded.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RunRow {
    /// Random id of the run.
    pub run_id: String,
    /// When it started (ms since the Unix epoch).
    pub started_ms: i64,
    /// The host it ran on.
    pub host: String,
    /// Its process id.
    pub pid: i64,
    /// `touchwalker-server` version.
    pub server_version: String,
    /// Pose smoothing weight of its engine (replay needs it).
    pub smoothing_beta: f32,
    /// Its settings as JSON (without the study token).
    pub config_json: String,
}

/// A motion source's description (for export and replay without the model file).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ModelRow {
    /// File name.
    pub name: String,
    /// Hash of its training manifest.
    pub hash: String,
    /// Frames per second.
    pub fps: f32,
    /// Most turn per step (rad).
    pub max_turn_rad: f32,
    /// The skeleton as in the server hello (JSON).
    pub skeleton_json: String,
}

impl ModelRow {
    /// The skeleton.
    pub fn skeleton(&self) -> Result<SkeletonInfo, serde_json::Error> {
        serde_json::from_str(&self.skeleton_json)
    }
}

/// A session as it starts.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SessionRow {
    /// Its id.
    pub session_id: String,
    /// The run that recorded it.
    pub run_id: String,
    /// Participant label.
    pub participant: Option<String>,
    /// Session label.
    pub session_label: Option<String>,
    /// Client name.
    pub client: String,
    /// Model file name.
    pub model_name: String,
    /// Model hash.
    pub model_hash: String,
    /// `realtime` or `lockstep` (`unknown` when its start was lost).
    pub mode: String,
    /// When it started (ms since the Unix epoch).
    pub started_ms: i64,
    /// The study condition: `touchwalker` or `joystick` (`touchwalker` for recordings from before
    /// conditions, and when its start was lost).
    pub condition: String,
}

/// A session as listed: its start, end and what the recording has of it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SessionSummary {
    /// The session's start.
    #[serde(flatten)]
    pub session: SessionRow,
    /// When it ended (`None` while running).
    pub ended_ms: Option<i64>,
    /// `bye`, `shutdown`, `resume grace expired`, `interrupted`, ...
    pub end_reason: Option<String>,
    /// Frames recorded.
    pub frames: i64,
    /// Frames that never reached the recording (queue full, failed writes).
    pub frames_lost: i64,
    /// Other events that never reached it.
    pub events_lost: i64,
    /// Client marks recorded.
    pub marks: i64,
    /// The last frame's server time.
    pub last_frame_ms: Option<i64>,
    /// The client's clock minus the server's (ms) by the session's most certain clock estimate;
    /// `None`: unknown (the client answered no clock probe).
    pub clock_offset_ms: Option<f64>,
    /// That estimate's uncertainty (ms: half its round trip).
    pub clock_uncertainty_ms: Option<f64>,
}

impl SessionSummary {
    /// Seconds from the start to the end (or the last frame, for a session still running).
    pub fn duration_secs(&self) -> f64 {
        let end = self.ended_ms.or(self.last_frame_ms).unwrap_or(self.session.started_ms);
        (end - self.session.started_ms).max(0) as f64 / 1000.0
    }
}

/// One recorded step.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FrameRow {
    /// The session.
    pub session_id: String,
    /// The pose's tick (steps taken).
    pub tick: i64,
    /// Server clock when the pose was made (ms since the Unix epoch).
    pub server_time_ms: i64,
    /// The applied input's sequence number (`None` when reused or before any).
    pub input_seq: Option<i64>,
    /// Whether a realtime tick reused the previous input (no new one had arrived).
    pub reused: bool,
    /// The applied input's `client_time_ms` (the client's send time).
    pub client_time_ms: Option<f64>,
    /// Input arrival to pose, µs (server-measured; `None` when reused).
    pub latency_us: Option<i64>,
    /// Step input: left foot `[x, z]` in the avatar frame (m), `None` in swing.
    pub left: Option<[f32; 2]>,
    /// Step input: right foot.
    pub right: Option<[f32; 2]>,
    /// Step input: turn this step (rad).
    pub turn_rad: Option<f32>,
    /// Step input: the step whose avatar frame the feet are in (`None`: the current one).
    pub frame_tick: Option<i64>,
    /// The movement stick of a joystick session's step (avatar frame: x = left, z = front).
    pub stick: Option<[f32; 2]>,
    /// Root world position (m).
    pub root_m: [f32; 3],
    /// Avatar frame origin `[x, z]` (m).
    pub avatar_m: [f32; 2],
    /// Avatar heading (rad).
    pub heading_rad: f32,
    /// Contacts `[left, right]`.
    pub contacts: [bool; 2],
    /// Foot heights `[left, right]` (m).
    pub foot_heights_m: [f32; 2],
    /// The session's dropped poses so far.
    pub dropped_poses: i64,
    /// Local rotations `[x, y, z, w]` per joint (the root's is its world rotation).
    pub rotations: Vec<[f32; 4]>,
    /// LSL's clock when the server stepped this pose (s; the timestamp of its LSL samples),
    /// `None` when the server published no LSL streams (docs/lsl.md).
    pub lsl_time_s: Option<f64>,
}

fn int(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

impl FrameRow {
    /// The row for a tapped frame.
    pub fn new(
        session_id: &str,
        input: Option<&Input>,
        step: &StepInput,
        latency_us: Option<u64>,
        pose: &Pose,
    ) -> Self {
        Self {
            session_id: session_id.to_owned(),
            tick: int(pose.tick),
            server_time_ms: int(pose.server_time_ms),
            input_seq: input.map(|i| int(i.seq)),
            reused: input.is_none(),
            client_time_ms: input.map(|i| i.client_time_ms),
            latency_us: latency_us.map(int),
            left: step.feet[0].map(|p| p.to_array()),
            right: step.feet[1].map(|p| p.to_array()),
            turn_rad: step.turn_rad,
            frame_tick: step.frame_tick.map(int),
            stick: step.stick.map(|s| s.to_array()),
            root_m: pose.root_position_m,
            avatar_m: pose.avatar.origin_m,
            heading_rad: pose.avatar.heading_rad,
            contacts: pose.contacts,
            foot_heights_m: pose.foot_heights_m,
            dropped_poses: int(pose.dropped_poses),
            rotations: pose.local_rotations.clone(),
            lsl_time_s: None,
        }
    }

    /// The step input as the runtime applied it.
    pub fn step(&self) -> StepInput {
        StepInput {
            feet: [self.left.map(Vec2::from_array), self.right.map(Vec2::from_array)],
            turn_rad: self.turn_rad,
            frame_tick: self.frame_tick.and_then(|t| u64::try_from(t).ok()),
            stick: self.stick.map(Vec2::from_array),
            reused: self.reused,
        }
    }

    /// The pose as the client got it, except `input_seq` and `client_time_ms` of reused frames
    /// (the wire pose repeats the last fresh input's; use [`Self::poses`] for those).
    pub fn pose(&self) -> Pose {
        let u = |v: i64| u64::try_from(v).unwrap_or(0);
        Pose {
            tick: u(self.tick),
            input_seq: self.input_seq.map(u),
            client_time_ms: self.client_time_ms,
            server_time_ms: u(self.server_time_ms),
            root_position_m: self.root_m,
            root_rotation: self.rotations.first().copied().unwrap_or([0.0, 0.0, 0.0, 1.0]),
            local_rotations: self.rotations.clone(),
            avatar: AvatarInfo { origin_m: self.avatar_m, heading_rad: self.heading_rad },
            contacts: self.contacts,
            foot_heights_m: self.foot_heights_m,
            dropped_poses: u(self.dropped_poses),
            next_input_by_ms: None,
        }
    }

    /// The poses exactly as sent, in order: a reused frame carries the last applied input's
    /// sequence number and client time.
    pub fn poses(frames: &[FrameRow]) -> Vec<Pose> {
        let mut last: Option<(Option<i64>, Option<f64>)> = None;
        frames
            .iter()
            .map(|f| {
                let mut pose = f.pose();
                if f.reused {
                    if let Some((seq, t)) = last {
                        pose.input_seq = seq.and_then(|s| u64::try_from(s).ok());
                        pose.client_time_ms = t;
                    }
                } else {
                    last = Some((f.input_seq, f.client_time_ms));
                }
                pose
            })
            .collect()
    }

    /// Rotations as little-endian `f32` bytes (x, y, z, w per joint).
    pub fn rotation_bytes(&self) -> Vec<u8> {
        self.rotations.iter().flatten().flat_map(|v| v.to_le_bytes()).collect()
    }

    /// Rotations from [`Self::rotation_bytes`].
    pub fn rotations_from_bytes(bytes: &[u8]) -> Vec<[f32; 4]> {
        bytes
            .chunks_exact(16)
            .map(|q| {
                let f = |i: usize| f32::from_le_bytes([q[i], q[i + 1], q[i + 2], q[i + 3]]);
                [f(0), f(4), f(8), f(12)]
            })
            .collect()
    }
}

/// A notice or a client mark.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EventRow {
    /// The session.
    pub session_id: String,
    /// Server clock (ms since the Unix epoch).
    pub time_ms: i64,
    /// `mark`, an event code (`bad_input`, ...), `resumed`, `disconnected`.
    pub kind: String,
    /// The notice's message.
    pub message: Option<String>,
    /// The input it concerns.
    pub seq: Option<i64>,
    /// A mark's label.
    pub label: Option<String>,
    /// A mark's data (JSON text).
    pub data: Option<String>,
    /// A mark's client time.
    pub client_time_ms: Option<f64>,
}

/// One window of clock probes' estimate of a session's client clock (`clock_offsets`;
/// `docs/protocol.md`, clock probes).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ClockOffsetRow {
    /// The session.
    pub session_id: String,
    /// The server's clock halfway through the winning round trip (ms since the Unix epoch).
    pub server_time_ms: f64,
    /// The client's clock minus the server's (ms): `client_time_ms - offset_ms` is server time.
    pub offset_ms: f64,
    /// Half the winning round trip (ms): the offset is within this of the truth.
    pub uncertainty_ms: f64,
    /// Echoes the window had.
    pub probes: i64,
}

/// Losses to add to a session's counts.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LostRow {
    /// The session.
    pub session_id: String,
    /// Frames lost.
    pub frames: i64,
    /// Other events lost.
    pub events: i64,
}

/// A session's end.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EndRow {
    /// The session.
    pub session_id: String,
    /// When (ms since the Unix epoch).
    pub ended_ms: i64,
    /// Why.
    pub reason: String,
}

/// Everything one transaction writes.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    /// Models first seen.
    pub models: Vec<ModelRow>,
    /// Sessions started.
    pub sessions: Vec<SessionRow>,
    /// Frames.
    pub frames: Vec<FrameRow>,
    /// Notices and marks.
    pub events: Vec<EventRow>,
    /// Clock estimates.
    pub clocks: Vec<ClockOffsetRow>,
    /// Losses.
    pub lost: Vec<LostRow>,
    /// Sessions ended (after their frames).
    pub ended: Vec<EndRow>,
    /// The run is alive at this time (ms).
    pub heartbeat: Option<(String, i64)>,
}

impl Batch {
    /// Whether there is nothing to write.
    pub fn is_empty(&self) -> bool {
        self.models.is_empty()
            && self.sessions.is_empty()
            && self.frames.is_empty()
            && self.events.is_empty()
            && self.clocks.is_empty()
            && self.lost.is_empty()
            && self.ended.is_empty()
            && self.heartbeat.is_none()
    }
}

/// A study participant (`study_participants`; `docs/study.md`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ParticipantRow {
    /// The label, as in the sessions' `participant`.
    pub participant: String,
    /// The study file's id.
    pub study: String,
    /// The conditions in this participant's order, as a JSON array.
    pub order_json: String,
    /// When the participant was created (ms since the Unix epoch).
    pub created_ms: i64,
    /// The touch-region size chosen in the TouchWalker tutorial (0.5..1.5).
    pub region_scale: Option<f32>,
    /// The experimenter's notes.
    pub notes: Option<String>,
}

/// One questionnaire answer (`study_answers`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AnswerRow {
    /// The participant.
    pub participant: String,
    /// The form's id (`demographics`, `post_task`).
    pub form: String,
    /// The condition a post-task form is about; `None` for demographics.
    pub condition: Option<String>,
    /// The item's id.
    pub item: String,
    /// The item's section (post-task items), if any.
    pub section: Option<String>,
    /// The answer as text (numbers in decimal).
    pub value: String,
    /// When it was answered (ms since the Unix epoch).
    pub answered_ms: i64,
}

/// One step of a participant's study (`study_steps`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StepRow {
    /// The participant.
    pub participant: String,
    /// Its place in the participant's expanded step list.
    pub step_index: i64,
    /// `consent`, `form`, `tutorial`, `task`, `interview` or `thanks`.
    pub kind: String,
    /// The condition of a tutorial, task or post-task form step.
    pub condition: Option<String>,
    /// The form or task id.
    pub reference: Option<String>,
    /// When it started (ms since the Unix epoch).
    pub started_ms: Option<i64>,
    /// When it ended.
    pub ended_ms: Option<i64>,
}

/// A participant token, as the recording keeps it (`study_tokens`): only its SHA-256, so the
/// file opens no session; void once the study ended or the experimenter gave a new link.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TokenRow {
    /// The token's SHA-256, hex.
    pub token_sha256: String,
    /// The study file's id.
    pub study: String,
    /// Whose it is.
    pub participant: String,
    /// When it was issued (ms since the Unix epoch).
    pub issued_ms: i64,
    /// When it was made void.
    pub voided_ms: Option<i64>,
    /// Why, in the words the participant's page shows.
    pub void_reason: Option<String>,
}

/// The stage a participant reached in a tutorial or task step (`study_progress`), so a reload
/// or a restarted server continues there.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ProgressRow {
    /// The participant.
    pub participant: String,
    /// The step (the participant's current one when written).
    pub step_index: i64,
    /// The stage's place in the step's task (0 = its first).
    pub stage_index: i64,
    /// When it was written (ms since the Unix epoch).
    pub updated_ms: i64,
}
