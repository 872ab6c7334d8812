//! The messages: what a client sends ([`ClientMessage`]), what the server sends
//! ([`ServerMessage`]), and the stable codes of events ([`EventCode`]) and of closes ([`close`]).
//!
//! Every message is an object with a `type` field naming it. Positions are metres, angles
//! radians, Y up; avatar-local ground positions are `[x, z]` with x = the avatar's left and
//! z = its facing direction. Quaternions are `[x, y, z, w]`.

use std::fmt;

use serde::{Deserialize, Serialize};

/// Anything a client sends.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ClientMessage {
    /// The first message of every connection.
    Hello(ClientHello),
    /// One frame of finger input.
    Input(Input),
    /// A labelled mark the server keeps in the session's recording (task and stage markers,
    /// questionnaire answers); never answered unless refused.
    Mark(Mark),
    /// Moves the avatar where a scene asks (back to a spawn point after a fall, pushed back by
    /// wind or a bounce), keeping its motion state; never answered unless refused.
    Move(Move),
    /// The answer to a [`ClockProbe`], sent at once with the client's clock; never answered
    /// unless refused.
    ClockEcho(ClockEcho),
    /// The client ends its session for good (no resume).
    Bye(Bye),
}

/// Anything the server sends.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage {
    /// The answer to an accepted client hello (boxed: it is much larger than the others).
    Hello(Box<ServerHello>),
    /// The avatar's pose after one step.
    Pose(Pose),
    /// An error or notice; the session goes on unless a close follows.
    Event(Event),
    /// A probe of the client's clock: answer it at once with a [`ClockEcho`] (optional: a client
    /// that never does gets no clock offset recorded).
    ClockProbe(ClockProbe),
    /// The server ends the session (shutdown); a close follows.
    Bye(Bye),
}

/// How a session is stepped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Stepped by the server's fixed-rate clock with the latest input; one pose per tick.
    Realtime,
    /// Stepped once per input, as fast as the client sends; one pose per input.
    Lockstep,
}

/// The study condition a session runs in: which motion source moves its avatar and what its
/// inputs carry.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Condition {
    /// TouchWalker: finger-walking stance feet drive MotionNet.
    #[default]
    Touchwalker,
    /// The virtual-joystick baseline: a movement stick drives a clip-playing blend tree.
    Joystick,
}

impl Condition {
    /// The condition as on the wire (`"joystick"`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Touchwalker => "touchwalker",
            Self::Joystick => "joystick",
        }
    }
}

impl fmt::Display for Condition {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Condition {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "touchwalker" => Ok(Self::Touchwalker),
            "joystick" => Ok(Self::Joystick),
            other => Err(format!("unknown condition `{other}`; expected `touchwalker` or `joystick`")),
        }
    }
}

/// A secret string (study token, resume token). Its `Debug` never shows the value, so it cannot
/// leak into logs by accident.
#[derive(Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Secret(String);

impl Secret {
    /// Wraps a value.
    pub fn new(value: impl Into<String>) -> Self {
        Self(value.into())
    }

    /// The value, for comparing or sending.
    pub fn expose(&self) -> &str {
        &self.0
    }

    /// Compares with `other` in time independent of where they differ.
    pub fn matches(&self, other: &Secret) -> bool {
        let (a, b) = (self.0.as_bytes(), other.0.as_bytes());
        a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
    }
}

impl fmt::Debug for Secret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Secret(***)")
    }
}

/// What [`ClientHello::protocol`] reads as when the hello's value is not a version number (a
/// string, a fraction, a negative or too large number, `null`): no version is 0.
pub const NOT_A_VERSION: u32 = 0;

/// Reads any value as a protocol version: a whole number in `u32`'s range as itself, anything
/// else as [`NOT_A_VERSION`], so that a wrong version is refused as one, not as a bad hello.
fn version_number<'de, D: serde::Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
    struct Version;
    impl<'de> serde::de::Visitor<'de> for Version {
        type Value = u32;
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("a protocol version")
        }
        fn visit_u64<E>(self, v: u64) -> Result<u32, E> {
            Ok(u32::try_from(v).unwrap_or(NOT_A_VERSION))
        }
        fn visit_i64<E>(self, v: i64) -> Result<u32, E> {
            Ok(u32::try_from(v).unwrap_or(NOT_A_VERSION))
        }
        fn visit_u128<E>(self, _: u128) -> Result<u32, E> {
            Ok(NOT_A_VERSION)
        }
        fn visit_i128<E>(self, _: i128) -> Result<u32, E> {
            Ok(NOT_A_VERSION)
        }
        fn visit_f64<E>(self, _: f64) -> Result<u32, E> {
            Ok(NOT_A_VERSION)
        }
        fn visit_str<E>(self, _: &str) -> Result<u32, E> {
            Ok(NOT_A_VERSION)
        }
        fn visit_bytes<E>(self, _: &[u8]) -> Result<u32, E> {
            Ok(NOT_A_VERSION)
        }
        fn visit_bool<E>(self, _: bool) -> Result<u32, E> {
            Ok(NOT_A_VERSION)
        }
        fn visit_unit<E>(self) -> Result<u32, E> {
            Ok(NOT_A_VERSION)
        }
        fn visit_none<E>(self) -> Result<u32, E> {
            Ok(NOT_A_VERSION)
        }
        fn visit_some<D: serde::Deserializer<'de>>(self, d: D) -> Result<u32, D::Error> {
            d.deserialize_any(self)
        }
        fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<u32, A::Error> {
            while seq.next_element::<serde::de::IgnoredAny>()?.is_some() {}
            Ok(NOT_A_VERSION)
        }
        fn visit_map<A: serde::de::MapAccess<'de>>(self, mut map: A) -> Result<u32, A::Error> {
            while map.next_entry::<serde::de::IgnoredAny, serde::de::IgnoredAny>()?.is_some() {}
            Ok(NOT_A_VERSION)
        }
    }
    d.deserialize_any(Version)
}

/// The client's first message.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClientHello {
    /// Must equal [`crate::PROTOCOL_VERSION`]; a value that is not a version number reads as
    /// [`NOT_A_VERSION`].
    #[serde(deserialize_with = "version_number")]
    pub protocol: u32,
    /// The study token, when the server requires one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token: Option<Secret>,
    /// What the client is, for logs (e.g. `"touchwalker-web 0.1"`).
    pub client: String,
    /// The participant label of the study, recorded with the session.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub participant: Option<String>,
    /// A free label for the session (condition, trial), recorded with it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub session_label: Option<String>,
    /// How the session is stepped.
    pub mode: Mode,
    /// A resume token from an earlier server hello: continue that session instead of starting one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resume_token: Option<Secret>,
    /// The study condition of a new session; absent: [`Condition::Touchwalker`]. A resuming hello's
    /// is ignored (the session keeps its own).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub condition: Option<Condition>,
    /// Asks the server to probe the client's clock ([`ClockProbe`], answered by [`ClockEcho`]), so
    /// the recording maps `client_time_ms` onto the server's clock. Absent: false, no probes.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub clock_probes: bool,
}

/// The server's answer to an accepted hello.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ServerHello {
    /// The server's protocol version.
    pub protocol: u32,
    /// The session's id (the same after a resume).
    pub session_id: String,
    /// Send this in a later hello's `resume_token` to continue the session after a disconnect.
    /// A new one is issued with every hello; the old one stops working.
    pub resume_token: Secret,
    /// Whether this continues an earlier connection's session.
    pub resumed: bool,
    /// The session's mode (after a resume: the original session's).
    pub mode: Mode,
    /// The session's study condition (after a resume: the original session's). Absent from
    /// servers before conditions existed, which read as [`Condition::Touchwalker`].
    #[serde(default)]
    pub condition: Condition,
    /// Steps per second of realtime sessions (the model's frame rate).
    pub tick_hz: f32,
    /// The motion source.
    pub model: ModelInfo,
    /// The skeleton every pose refers to.
    pub skeleton: SkeletonInfo,
    /// The limits this server enforces.
    pub limits: Limits,
    /// The last input sequence number the session accepted (`null` for a new session); later
    /// inputs must have larger ones.
    pub last_input_seq: Option<u64>,
    /// The pose the session shows now.
    pub pose: Pose,
    /// Joystick sessions: the speeds the movement stick asks for, so a client can aim for a
    /// speed. Absent in TouchWalker sessions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stick_speeds_m_per_s: Option<StickSpeeds>,
}

/// The speeds (m/s) a joystick session's movement stick asks for at half and full deflection
/// `[half, full]`, pushed straight along each axis; in between the speed grows linearly with the
/// deflection from 0 at the centre to `half` at 0.5 and `full` at 1.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct StickSpeeds {
    /// Pushed forward.
    pub forward: [f32; 2],
    /// Pulled back.
    pub backward: [f32; 2],
    /// Pushed to the avatar's left.
    pub left: [f32; 2],
    /// Pushed to the avatar's right.
    pub right: [f32; 2],
}

/// What moves the avatar.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    /// Model name (file name).
    pub name: String,
    /// The hash of the data manifest the model was trained from.
    pub hash: String,
}

/// The skeleton: joint `i` has parent `parents[i]` (`-1` for the root) and sits at `offsets_m[i]`
/// from it at rest, in the parent's frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SkeletonInfo {
    /// Joint names.
    pub names: Vec<String>,
    /// Parent index per joint, `-1` for the root.
    pub parents: Vec<i32>,
    /// Rest offsets from the parent (m).
    pub offsets_m: Vec<[f32; 3]>,
    /// Hip joints `[left, right]`.
    pub hips: [u32; 2],
    /// Ankle joints `[left, right]`.
    pub feet: [u32; 2],
    /// Toe joints `[left, right]`.
    pub toes: [u32; 2],
}

/// Limits the server enforces, stated in its hello.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    /// Largest accepted message (bytes of one WebSocket message).
    pub max_message_bytes: u32,
    /// Largest accepted distance of a foot from the avatar (m).
    pub max_foot_distance_m: f32,
    /// The most the heading turns per step (rad); larger facing targets are clamped.
    pub max_turn_rad_per_tick: f32,
    /// Seconds between the server's WebSocket pings.
    pub heartbeat_secs: f32,
    /// A connection silent this long (no message, no pong) is closed.
    pub idle_timeout_secs: f32,
    /// How long a dropped session can be resumed.
    pub resume_grace_secs: f32,
}

/// One frame of finger input.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Input {
    /// Sequence number; strictly increasing within a session (gaps are fine).
    pub seq: u64,
    /// The client's clock when the input was sampled (ms, any origin); echoed in poses.
    pub client_time_ms: f64,
    /// The left foot's avatar-local ground position `[x, z]` (m), `null` while it swings. Must be
    /// present.
    #[serde(deserialize_with = "present_or_null")]
    pub left: Option<[f32; 2]>,
    /// The right foot's, likewise.
    #[serde(deserialize_with = "present_or_null")]
    pub right: Option<[f32; 2]>,
    /// Turn of the facing target this step (rad, positive = left; clamped to
    /// `max_turn_rad_per_tick`); absent, `null` or 0 holds it. The session keeps the target
    /// heading. `facing_rad`, its name in protocol 1's first documents, is accepted too.
    #[serde(default, alias = "facing_rad")]
    pub turn_rad: Option<f32>,
    /// The `tick` of the pose whose avatar frame `left` and `right` are in. The server carries
    /// them through the ground into the frame it steps in, so feet placed in the world land where
    /// the client meant however late the input arrives. Absent or `null`: the frame of the tick
    /// that applies the input (a finger sliding under the body, as in TouchWalker-UI).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_tick: Option<u64>,
    /// The movement stick of a [`Condition::Joystick`] session: its deflection `[x, y]` in the
    /// unit disk, x toward the avatar's right and y toward its front (a stick's own axes, as the
    /// facing stick's). Absent or `null`: centred (released). A joystick session's `left` and
    /// `right` must be `null`; a TouchWalker session's `stick` must be absent or `null`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stick: Option<[f32; 2]>,
}

/// A field that must be present but may be `null` (serde's `Option` alone makes it optional).
fn present_or_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<[f32; 2]>, D::Error> {
    Option::<[f32; 2]>::deserialize(d)
}

/// A client's labelled mark for the recording.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Mark {
    /// What it marks: 1 to [`MARK_LABEL_MAX`] characters from `A-Z a-z 0-9 _ - . : /`
    /// (e.g. `"task:start"`, `"stage/2"`, `"sus.q3"`).
    pub label: String,
    /// Any JSON value (a number, a string, an object of answers), at most [`MARK_DATA_MAX`]
    /// bytes as JSON, every number finite (a MessagePack NaN or infinity is refused); optional.
    #[serde(default, skip_serializing_if = "Option::is_none", deserialize_with = "crate::finite::optional_data")]
    pub data: Option<serde_json::Value>,
    /// The client's clock when it was made (ms, the same clock as inputs' `client_time_ms`);
    /// optional, must be finite.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub client_time_ms: Option<f64>,
}

/// Longest mark label (characters).
pub const MARK_LABEL_MAX: usize = 64;
/// Largest mark data (bytes of its JSON text).
pub const MARK_DATA_MAX: usize = 4096;

impl Mark {
    /// Checks the label, data and time; the error names the field and what is wrong with it.
    pub fn validate(&self) -> Result<(), String> {
        let label = &self.label;
        if label.is_empty() || label.chars().count() > MARK_LABEL_MAX {
            return Err(format!(
                "mark label must have 1 to {MARK_LABEL_MAX} characters, it has {}",
                label.chars().count()
            ));
        }
        if let Some(bad) = label.chars().find(|c| !(c.is_ascii_alphanumeric() || "_-.:/".contains(*c))) {
            return Err(format!("mark label {label:?} has the character {bad:?}; use A-Z a-z 0-9 _ - . : /"));
        }
        if let Some(data) = &self.data {
            let size = serde_json::to_string(data).map(|t| t.len()).unwrap_or(usize::MAX);
            if size > MARK_DATA_MAX {
                return Err(format!("mark data is {size} bytes as JSON, the limit is {MARK_DATA_MAX}"));
            }
        }
        if let Some(t) = self.client_time_ms
            && !t.is_finite()
        {
            return Err(format!("mark client_time_ms is {t}, not a finite number"));
        }
        Ok(())
    }
}

/// A client's request to move its avatar in the world: exactly one of `to` (put the avatar
/// frame there) and `by_m` (shift it). The whole motion state moves rigidly, so the gait goes on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Move {
    /// Where the avatar frame goes: world origin `[x, z]` and heading.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub to: Option<AvatarInfo>,
    /// How far to shift it: world `[dx, dz]` (m), at most [`MOVE_BY_MAX_M`] long.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub by_m: Option<[f32; 2]>,
    /// Why, for the recording (`"fall"`, `"wind"`, `"bounce"`); a mark label's characters.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

/// Longest shift of one `move` (m).
pub const MOVE_BY_MAX_M: f32 = 5.0;
/// Farthest a `move` may put the avatar from the world origin (m).
pub const MOVE_TO_MAX_M: f32 = 10_000.0;

impl Move {
    /// Checks the fields; the error names the field and what is wrong with it.
    pub fn validate(&self) -> Result<(), String> {
        match (&self.to, self.by_m) {
            (Some(_), Some(_)) => return Err("move has both `to` and `by_m`; send one".into()),
            (None, None) => return Err("move needs `to` or `by_m`".into()),
            (Some(to), None) => {
                let [x, z] = to.origin_m;
                if !(x.is_finite() && z.is_finite() && to.heading_rad.is_finite()) {
                    return Err(format!(
                        "move to.origin_m [{x}, {z}] and heading_rad {} must be finite",
                        to.heading_rad
                    ));
                }
                let far = x.hypot(z);
                if far > MOVE_TO_MAX_M {
                    return Err(format!(
                        "move to.origin_m is {far:.0} m from the origin, the limit is {MOVE_TO_MAX_M} m"
                    ));
                }
            }
            (None, Some([dx, dz])) => {
                if !(dx.is_finite() && dz.is_finite()) {
                    return Err(format!("move by_m [{dx}, {dz}] is not finite"));
                }
                let length = dx.hypot(dz);
                if length > MOVE_BY_MAX_M {
                    return Err(format!("move by_m is {length:.2} m long, the limit is {MOVE_BY_MAX_M} m"));
                }
            }
        }
        if let Some(reason) = &self.reason {
            let as_label = Mark { label: reason.clone(), data: None, client_time_ms: None };
            as_label.validate().map_err(|e| format!("move reason: {e}"))?;
        }
        Ok(())
    }
}

/// The server's probe of the client's clock (`docs/protocol.md`, "Clock probes"): the server
/// keeps when it sent it; the client's [`ClockEcho`] says what its clock read when it arrived.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClockProbe {
    /// The probe's number within the connection (echo it back).
    pub probe: u64,
    /// The server's clock as it sent the probe (ms since the Unix epoch, fractional), for a
    /// client that wants its own estimate; the server uses the time it kept.
    pub server_time_ms: f64,
}

/// The client's answer to a [`ClockProbe`], sent as soon as the probe is read.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClockEcho {
    /// The probe answered.
    pub probe: u64,
    /// The client's clock when the probe arrived: the clock its inputs' `client_time_ms` use (ms,
    /// any origin); finite, at most [`CLOCK_ECHO_MAX_MS`] from zero.
    pub client_time_ms: f64,
}

/// The largest `client_time_ms` magnitude an echo may carry (ms: about 3,000 years).
pub const CLOCK_ECHO_MAX_MS: f64 = 1e14;

impl ClockEcho {
    /// Checks the time; the error names the field and what is wrong with it.
    pub fn validate(&self) -> Result<(), String> {
        let t = self.client_time_ms;
        if !t.is_finite() {
            return Err(format!("clock_echo client_time_ms is {t}, not a finite number"));
        }
        if t.abs() > CLOCK_ECHO_MAX_MS {
            return Err(format!(
                "clock_echo client_time_ms is {t}, beyond the {CLOCK_ECHO_MAX_MS:e} ms a clock may read"
            ));
        }
        Ok(())
    }
}

/// The avatar's pose after a step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Steps taken by the session so far.
    pub tick: u64,
    /// Sequence number of the input this step applied (`null` before any).
    pub input_seq: Option<u64>,
    /// That input's `client_time_ms`.
    pub client_time_ms: Option<f64>,
    /// The server's clock when the pose was made (ms since the Unix epoch).
    pub server_time_ms: u64,
    /// Root (pelvis) world position (m).
    pub root_position_m: [f32; 3],
    /// Root world rotation `[x, y, z, w]`.
    pub root_rotation: [f32; 4],
    /// Every joint's rotation relative to its parent `[x, y, z, w]`; the root's is its world
    /// rotation.
    pub local_rotations: Vec<[f32; 4]>,
    /// The avatar frame the next input is expressed in.
    pub avatar: AvatarInfo,
    /// Predicted ground contact `[left, right]`.
    pub contacts: [bool; 2],
    /// Foot heights above the ground `[left, right]` (m).
    pub foot_heights_m: [f32; 2],
    /// Poses of this session not sent because the client read too slowly (cumulative).
    pub dropped_poses: u64,
    /// Realtime, once an input has arrived: the latest `client_time_ms` an input may carry and
    /// still be applied at the next tick, on the client's own clock (the tick's due time less
    /// the session's fastest path from the client's clock and its jitter allowance). A client
    /// that sends just before it waits least; absent in lockstep and before any input.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub next_input_by_ms: Option<f64>,
}

/// The avatar frame: origin on the ground and heading (0 faces world +Z, positive turns left).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AvatarInfo {
    /// World `[x, z]` of the origin (m).
    pub origin_m: [f32; 2],
    /// Heading (rad).
    pub heading_rad: f32,
}

/// An error or notice with a stable code.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Event {
    /// What happened.
    pub code: EventCode,
    /// Human-readable detail naming what was wrong.
    pub message: String,
    /// The input it concerns, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seq: Option<u64>,
}

/// Stable event codes. The first group leaves the session running; the refusals are followed by
/// a close with the matching [`close`] code.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventCode {
    /// A message could not be decoded (syntax, missing field, wrong frame type).
    BadMessage,
    /// An input had a non-finite value or a foot too far away; it was not applied.
    BadInput,
    /// An input's sequence number was not larger than the previous one; it was not applied.
    OutOfOrder,
    /// A message was larger than `max_message_bytes`; it was not read.
    MessageTooLarge,
    /// A message that makes no sense now (e.g. a second hello).
    UnexpectedMessage,
    /// The motion source refused this step (its state is unchanged).
    StepFailed,
    /// The session sent more marks (or moves) a second than the server records; the message
    /// names the budget and how many were not recorded. Sent at most once a second.
    RateLimited,
    /// Refusal: the first message was not a valid hello, or none came in time.
    BadHello,
    /// Refusal: the hello's protocol version is not this server's.
    UnsupportedVersion,
    /// Refusal: the study token is missing or wrong.
    BadToken,
    /// Refusal: the server has as many sessions as it allows.
    ServerFull,
    /// Refusal: the resume token is unknown, expired or in use.
    UnknownResumeToken,
    /// The connection was silent longer than the idle timeout.
    IdleTimeout,
    /// A code this version does not know.
    #[serde(other)]
    Unknown,
}

impl EventCode {
    /// The code as on the wire (`"bad_input"`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::BadMessage => "bad_message",
            Self::BadInput => "bad_input",
            Self::OutOfOrder => "out_of_order",
            Self::MessageTooLarge => "message_too_large",
            Self::UnexpectedMessage => "unexpected_message",
            Self::StepFailed => "step_failed",
            Self::RateLimited => "rate_limited",
            Self::BadHello => "bad_hello",
            Self::UnsupportedVersion => "unsupported_version",
            Self::BadToken => "bad_token",
            Self::ServerFull => "server_full",
            Self::UnknownResumeToken => "unknown_resume_token",
            Self::IdleTimeout => "idle_timeout",
            Self::Unknown => "unknown",
        }
    }

    /// The WebSocket close code that follows this event, for refusals.
    pub fn close_code(self) -> Option<u16> {
        match self {
            Self::BadHello => Some(close::BAD_HELLO),
            Self::UnsupportedVersion => Some(close::UNSUPPORTED_VERSION),
            Self::BadToken => Some(close::BAD_TOKEN),
            Self::ServerFull => Some(close::SERVER_FULL),
            Self::UnknownResumeToken => Some(close::UNKNOWN_RESUME_TOKEN),
            Self::IdleTimeout => Some(close::IDLE_TIMEOUT),
            _ => None,
        }
    }
}

/// Why a session ended.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bye {
    /// Human-readable reason.
    pub reason: String,
}

/// WebSocket close codes the server uses. The close reason carries the event's message.
pub mod close {
    /// After a client's bye.
    pub const NORMAL: u16 = 1000;
    /// The server shuts down (after its bye).
    pub const GOING_AWAY: u16 = 1001;
    /// A text frame was not valid UTF-8.
    pub const INVALID_DATA: u16 = 1007;
    /// A message exceeded the transport limit (far beyond `max_message_bytes`).
    pub const TOO_BIG: u16 = 1009;
    /// The first message was not a hello, or none came in time.
    pub const BAD_HELLO: u16 = 4000;
    /// Wrong protocol version.
    pub const UNSUPPORTED_VERSION: u16 = 4001;
    /// Missing or wrong study token.
    pub const BAD_TOKEN: u16 = 4003;
    /// Unknown, expired or busy resume token.
    pub const UNKNOWN_RESUME_TOKEN: u16 = 4004;
    /// Silent longer than the idle timeout.
    pub const IDLE_TIMEOUT: u16 = 4008;
    /// Another connection resumed this session (with its resume token).
    pub const TAKEN_OVER: u16 = 4010;
    /// The server drains (a rolling upgrade): the session was saved for another server; connect
    /// again (through the proxy) with the resume token to go on there.
    pub const MOVED: u16 = 4011;
    /// Too many sessions.
    pub const SERVER_FULL: u16 = 4029;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn secrets_never_show_in_debug_output() {
        let hello = ClientHello {
            protocol: 1,
            token: Some(Secret::new("hunter2")),
            client: "test".into(),
            participant: None,
            session_label: None,
            mode: Mode::Lockstep,
            resume_token: Some(Secret::new("resume-me")),
            condition: None,
            clock_probes: false,
        };
        let shown = format!("{hello:?}");
        assert!(!shown.contains("hunter2") && !shown.contains("resume-me"), "{shown}");
        assert!(Secret::new("abc").matches(&Secret::new("abc")));
        assert!(!Secret::new("abc").matches(&Secret::new("abd")));
        assert!(!Secret::new("abc").matches(&Secret::new("abcd")));
    }

    #[test]
    fn marks_name_the_bad_field() {
        let mark = |label: &str| Mark { label: label.into(), data: None, client_time_ms: Some(1.0) };
        assert!(mark("task:start").validate().is_ok());
        assert!(mark("").validate().unwrap_err().contains("1 to 64"));
        let err = mark("a\"b\n").validate().unwrap_err();
        assert!(err.contains("label") && err.contains("'\"'"), "{err}");
        let big = Mark { data: Some(serde_json::Value::String("x".repeat(5000))), ..mark("q") };
        assert!(big.validate().unwrap_err().contains("data"));
        let nan = Mark { client_time_ms: Some(f64::NAN), ..mark("q") };
        assert!(nan.validate().unwrap_err().contains("client_time_ms"));
    }

    #[test]
    fn moves_name_the_bad_field() {
        let by = |by_m: [f32; 2]| Move { to: None, by_m: Some(by_m), reason: Some("wind".into()) };
        assert!(by([0.0, -0.5]).validate().is_ok());
        assert!(by([6.0, 0.0]).validate().unwrap_err().contains("by_m is 6.00 m long"));
        assert!(by([f32::NAN, 0.0]).validate().unwrap_err().contains("not finite"));
        let to = AvatarInfo { origin_m: [1.0, 2.0], heading_rad: 0.5 };
        let both = Move { to: Some(to), ..by([0.0, 0.0]) };
        assert!(both.validate().unwrap_err().contains("both"));
        assert!(Move { to: None, by_m: None, reason: None }.validate().unwrap_err().contains("needs"));
        let far = Move { to: Some(AvatarInfo { origin_m: [2e4, 0.0], heading_rad: 0.0 }), by_m: None, reason: None };
        assert!(far.validate().unwrap_err().contains("to.origin_m"));
        let bad_reason = Move { reason: Some("a fall".into()), ..by([0.0, 0.1]) };
        assert!(bad_reason.validate().unwrap_err().contains("move reason"));
    }

    #[test]
    fn clock_echoes_name_a_bad_time() {
        let echo = |t: f64| ClockEcho { probe: 1, client_time_ms: t };
        assert!(echo(-12.5).validate().is_ok() && echo(1.7e12).validate().is_ok());
        assert!(echo(f64::NAN).validate().unwrap_err().contains("client_time_ms is NaN"));
        assert!(echo(f64::INFINITY).validate().unwrap_err().contains("not a finite number"));
        assert!(echo(-2e14).validate().unwrap_err().contains("beyond"));
    }

    #[test]
    fn refusals_have_close_codes_and_notices_do_not() {
        assert_eq!(EventCode::BadToken.close_code(), Some(close::BAD_TOKEN));
        assert_eq!(EventCode::BadInput.close_code(), None);
        let json = serde_json::to_string(&EventCode::MessageTooLarge).unwrap_or_default();
        assert_eq!(json, format!("\"{}\"", EventCode::MessageTooLarge.as_str()));
        let unknown: EventCode = serde_json::from_str("\"a_future_code\"").unwrap_or(EventCode::BadInput);
        assert_eq!(unknown, EventCode::Unknown);
    }
}
