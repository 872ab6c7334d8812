//! The two encodings and the one place messages become frames and back. A client picks the
//! encoding by the WebSocket subprotocol it offers: [`Encoding::Json`] sends every message as one
//! UTF-8 JSON text frame, [`Encoding::MessagePack`] as one binary frame holding a MessagePack map
//! with the same field names (structs as maps, never arrays).

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use rmp::encode::ValueWriteError;

use crate::messages::{ClientMessage, Pose, ServerMessage};

/// A message encoding.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Encoding {
    /// JSON in text frames: readable, for third-party clients and debugging.
    Json,
    /// MessagePack in binary frames: smaller and faster.
    MessagePack,
}

impl Encoding {
    /// Both encodings, in the server's order of preference when a client offers both.
    pub const ALL: [Encoding; 2] = [Encoding::MessagePack, Encoding::Json];

    /// The WebSocket subprotocol naming this encoding.
    pub fn subprotocol(self) -> &'static str {
        match self {
            Self::Json => "touchwalker.json",
            Self::MessagePack => "touchwalker.msgpack",
        }
    }

    /// The encoding a subprotocol names, if any.
    pub fn from_subprotocol(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|e| e.subprotocol() == name.trim())
    }
}

/// One WebSocket data frame's payload.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum WireFrame {
    /// A text frame.
    Text(String),
    /// A binary frame.
    Binary(Vec<u8>),
}

impl WireFrame {
    /// Payload size in bytes.
    pub fn len(&self) -> usize {
        match self {
            Self::Text(s) => s.len(),
            Self::Binary(b) => b.len(),
        }
    }

    /// Whether the payload is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Why a frame is not a message (or a message not a frame).
#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    /// A binary frame in a JSON session or a text frame in a MessagePack one.
    #[error("{encoding} sessions send {expected} frames, this was a {got} frame")]
    WrongFrameType {
        /// The session's encoding.
        encoding: &'static str,
        /// The frame type it uses.
        expected: &'static str,
        /// The frame type received.
        got: &'static str,
    },
    /// The JSON did not parse into a message.
    #[error("not a valid message (JSON): {0}")]
    Json(#[from] serde_json::Error),
    /// The MessagePack did not decode into a message.
    #[error("not a valid message (MessagePack): {0}")]
    MessagePackDecode(#[from] rmp_serde::decode::Error),
    /// A message could not be encoded.
    #[error("cannot encode as MessagePack: {0}")]
    MessagePackEncode(#[from] rmp_serde::encode::Error),
}

/// The buffer an encoding starts with: a pose (the message sent most) fits without regrowing.
const ENCODE_CAPACITY: usize = 1024;

/// Encodes a message as the frame `encoding` uses.
pub fn encode<T: Serialize>(message: &T, encoding: Encoding) -> Result<WireFrame, CodecError> {
    Ok(match encoding {
        Encoding::Json => WireFrame::Text(serde_json::to_string(message)?),
        Encoding::MessagePack => {
            let mut bytes = Vec::with_capacity(ENCODE_CAPACITY);
            message.serialize(&mut rmp_serde::Serializer::new(&mut bytes).with_struct_map())?;
            WireFrame::Binary(bytes)
        }
    })
}

/// Encodes a server message as the frame `encoding` uses; a pose in MessagePack (the message the
/// server sends most: one per session per tick) is written field by field ([`write_pose`]).
pub fn encode_server_message(message: &ServerMessage, encoding: Encoding) -> Result<WireFrame, CodecError> {
    match (message, encoding) {
        (ServerMessage::Pose(pose), Encoding::MessagePack) => {
            let mut bytes = Vec::with_capacity(ENCODE_CAPACITY);
            write_pose(pose, &mut bytes).map_err(rmp_serde::encode::Error::InvalidValueWrite)?;
            Ok(WireFrame::Binary(bytes))
        }
        _ => encode(message, encoding),
    }
}

/// `ServerMessage::Pose(pose)` as MessagePack: the bytes [`encode`] makes of it (a map with the
/// `type` tag first, then the fields in declaration order, each value in its shortest form; a
/// test holds them equal), written directly instead of through serde, at a fraction of the cost.
fn write_pose(pose: &Pose, out: &mut Vec<u8>) -> Result<(), ValueWriteError> {
    use rmp::encode::{
        write_array_len, write_bool, write_f32, write_f64, write_map_len, write_nil, write_str, write_uint,
    };

    fn floats(out: &mut Vec<u8>, values: &[f32]) -> Result<(), ValueWriteError> {
        write_array_len(out, len(values.len()))?;
        values.iter().try_for_each(|v| write_f32(out, *v))
    }
    fn len(n: usize) -> u32 {
        u32::try_from(n).unwrap_or(u32::MAX)
    }
    // Every field by name: a field added to `Pose` does not compile here until it is written.
    let Pose {
        tick,
        input_seq,
        client_time_ms,
        server_time_ms,
        root_position_m,
        root_rotation,
        local_rotations,
        avatar,
        contacts,
        foot_heights_m,
        dropped_poses,
        next_input_by_ms,
    } = pose;
    let nil = |out: &mut Vec<u8>| write_nil(out).map_err(ValueWriteError::InvalidMarkerWrite);
    write_map_len(out, if next_input_by_ms.is_some() { 13 } else { 12 })?;
    write_str(out, "type")?;
    write_str(out, "pose")?;
    write_str(out, "tick")?;
    write_uint(out, *tick)?;
    write_str(out, "input_seq")?;
    match input_seq {
        Some(seq) => write_uint(out, *seq).map(drop)?,
        None => nil(out)?,
    }
    write_str(out, "client_time_ms")?;
    match client_time_ms {
        Some(ms) => write_f64(out, *ms)?,
        None => nil(out)?,
    }
    write_str(out, "server_time_ms")?;
    write_uint(out, *server_time_ms)?;
    write_str(out, "root_position_m")?;
    floats(out, root_position_m)?;
    write_str(out, "root_rotation")?;
    floats(out, root_rotation)?;
    write_str(out, "local_rotations")?;
    write_array_len(out, len(local_rotations.len()))?;
    for rotation in local_rotations {
        floats(out, rotation)?;
    }
    write_str(out, "avatar")?;
    write_map_len(out, 2)?;
    write_str(out, "origin_m")?;
    floats(out, &avatar.origin_m)?;
    write_str(out, "heading_rad")?;
    write_f32(out, avatar.heading_rad)?;
    write_str(out, "contacts")?;
    write_array_len(out, len(contacts.len()))?;
    for contact in contacts {
        write_bool(out, *contact).map_err(ValueWriteError::InvalidMarkerWrite)?;
    }
    write_str(out, "foot_heights_m")?;
    floats(out, foot_heights_m)?;
    write_str(out, "dropped_poses")?;
    write_uint(out, *dropped_poses)?;
    if let Some(ms) = next_input_by_ms {
        write_str(out, "next_input_by_ms")?;
        write_f64(out, *ms)?;
    }
    Ok(())
}

/// Decodes a frame of a session using `encoding`.
pub fn decode<T: Tagged>(frame: &WireFrame, encoding: Encoding) -> Result<T, CodecError> {
    let body = match (encoding, frame) {
        (Encoding::Json, WireFrame::Text(text)) => Body::Json(text),
        (Encoding::MessagePack, WireFrame::Binary(bytes)) => Body::MessagePack(bytes),
        (Encoding::Json, WireFrame::Binary(_)) => {
            return Err(CodecError::WrongFrameType { encoding: "JSON", expected: "text", got: "binary" });
        }
        (Encoding::MessagePack, WireFrame::Text(_)) => {
            return Err(CodecError::WrongFrameType { encoding: "MessagePack", expected: "binary", got: "text" });
        }
    };
    let tag: Tag = body.parse()?;
    T::from_tagged(&tag.kind, &body)
}

/// The `type` field alone (the others are skipped, not buffered).
#[derive(Deserialize)]
struct Tag {
    #[serde(rename = "type")]
    kind: String,
}

/// A frame's payload in its encoding.
pub enum Body<'a> {
    /// A JSON text.
    Json(&'a str),
    /// A MessagePack map.
    MessagePack(&'a [u8]),
}

impl Body<'_> {
    /// The whole body as `T` (fields it does not have, `type` among them, are skipped).
    pub fn parse<T: DeserializeOwned>(&self) -> Result<T, CodecError> {
        Ok(match self {
            Self::Json(text) => serde_json::from_str(text)?,
            Self::MessagePack(bytes) => rmp_serde::from_slice(bytes)?,
        })
    }

    /// The error for a `type` that names no message.
    fn unknown(&self, tag: &str, expected: &'static [&'static str]) -> CodecError {
        use serde::de::Error;
        match self {
            Self::Json(_) => CodecError::Json(serde_json::Error::unknown_variant(tag, expected)),
            Self::MessagePack(_) => {
                CodecError::MessagePackDecode(rmp_serde::decode::Error::unknown_variant(tag, expected))
            }
        }
    }
}

/// A message family tagged by its `type` field, decoded tag first and then straight into the
/// variant's struct (serde's derive for tagged enums buffers the whole message first, which
/// costs a pose's 84 rotation numbers an allocation each).
pub trait Tagged: Sized {
    /// The message named `tag`, from `body`.
    fn from_tagged(tag: &str, body: &Body<'_>) -> Result<Self, CodecError>;
}

impl Tagged for ClientMessage {
    fn from_tagged(tag: &str, body: &Body<'_>) -> Result<Self, CodecError> {
        Ok(match tag {
            "hello" => Self::Hello(body.parse()?),
            "input" => Self::Input(body.parse()?),
            "mark" => Self::Mark(body.parse()?),
            "move" => Self::Move(body.parse()?),
            "clock_echo" => Self::ClockEcho(body.parse()?),
            "bye" => Self::Bye(body.parse()?),
            _ => return Err(body.unknown(tag, &["hello", "input", "mark", "move", "clock_echo", "bye"])),
        })
    }
}

impl Tagged for ServerMessage {
    fn from_tagged(tag: &str, body: &Body<'_>) -> Result<Self, CodecError> {
        Ok(match tag {
            "hello" => Self::Hello(Box::new(body.parse()?)),
            "pose" => Self::Pose(body.parse()?),
            "event" => Self::Event(body.parse()?),
            "clock_probe" => Self::ClockProbe(body.parse()?),
            "bye" => Self::Bye(body.parse()?),
            _ => return Err(body.unknown(tag, &["hello", "pose", "event", "clock_probe", "bye"])),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::*;

    fn pose() -> Pose {
        Pose {
            tick: 7,
            input_seq: Some(12),
            client_time_ms: Some(1234.5),
            server_time_ms: 1_700_000_000_000,
            root_position_m: [0.1, 0.93, 0.25],
            root_rotation: [0.0, 0.0, 0.0, 1.0],
            local_rotations: vec![[0.0, 0.0, 0.0, 1.0], [0.1, -0.2, 0.3, 0.927_361_8]],
            avatar: AvatarInfo { origin_m: [0.1, 0.25], heading_rad: 0.0 },
            contacts: [true, false],
            foot_heights_m: [0.02, 0.11],
            dropped_poses: 0,
            next_input_by_ms: Some(1251.25),
        }
    }

    fn input() -> ClientMessage {
        ClientMessage::Input(Input {
            seq: 3,
            client_time_ms: 16.7,
            left: Some([0.1, 0.3]),
            right: None,
            turn_rad: Some(-0.25),
            frame_tick: None,
            stick: None,
        })
    }

    #[test]
    fn every_message_round_trips_in_both_encodings() {
        let client = [
            ClientMessage::Hello(ClientHello {
                protocol: crate::PROTOCOL_VERSION,
                token: Some(Secret::new("t")),
                client: "test".into(),
                participant: Some("P01".into()),
                session_label: None,
                mode: Mode::Realtime,
                resume_token: None,
                condition: None,
                clock_probes: true,
            }),
            input(),
            ClientMessage::Mark(Mark {
                label: "questionnaire:sus".into(),
                data: Some(serde_json::json!({"q1": 4, "q2": [1, 2.5, null], "note": "ok \"quoted\""})),
                client_time_ms: Some(1520.25),
            }),
            ClientMessage::Mark(Mark { label: "task:start".into(), data: None, client_time_ms: None }),
            ClientMessage::ClockEcho(ClockEcho { probe: 3, client_time_ms: 81_234.567 }),
            ClientMessage::Bye(Bye { reason: "done".into() }),
        ];
        let server = [
            ServerMessage::Pose(pose()),
            ServerMessage::Event(Event {
                code: EventCode::OutOfOrder,
                message: "input 3 is not after 5".into(),
                seq: Some(3),
            }),
            ServerMessage::ClockProbe(ClockProbe { probe: 3, server_time_ms: 1_797_000_000_123.25 }),
            ServerMessage::Bye(Bye { reason: "shutting down".into() }),
        ];
        for encoding in Encoding::ALL {
            for m in &client {
                let frame = encode(m, encoding).unwrap();
                assert_eq!(&decode::<ClientMessage>(&frame, encoding).unwrap(), m);
            }
            for m in &server {
                let frame = encode(m, encoding).unwrap();
                assert_eq!(&decode::<ServerMessage>(&frame, encoding).unwrap(), m);
            }
        }
    }

    #[test]
    fn a_pose_written_field_by_field_is_the_bytes_serde_makes() {
        let mut poses = vec![pose()];
        let mut other = pose();
        other.input_seq = None;
        other.client_time_ms = None;
        other.local_rotations = vec![[0.5, -0.5, 0.5, -0.5]; 21];
        other.contacts = [false, true];
        other.next_input_by_ms = None;
        poses.push(other);
        for (i, number) in
            [0, 1, 127, 128, 255, 256, 65_535, 65_536, u64::from(u32::MAX), u64::MAX].into_iter().enumerate()
        {
            let mut p = pose();
            p.tick = number;
            p.input_seq = Some(number);
            p.server_time_ms = number;
            p.dropped_poses = number;
            p.client_time_ms = Some(-0.0);
            p.root_position_m = [f32::MAX, f32::MIN_POSITIVE, -1e-30];
            p.avatar.heading_rad = f32::NAN;
            p.local_rotations = vec![[i as f32, 0.25, -2.0, 1e9]; [0, 1, 15, 16, 70][i % 5]];
            poses.push(p);
        }
        for p in poses {
            let message = ServerMessage::Pose(p);
            let WireFrame::Binary(fast) = encode_server_message(&message, Encoding::MessagePack).unwrap() else {
                panic!("MessagePack is binary")
            };
            assert_eq!(fast, rmp_serde::to_vec_named(&message).unwrap());
            assert_eq!(
                encode_server_message(&message, Encoding::Json).unwrap(),
                encode(&message, Encoding::Json).unwrap()
            );
        }
    }

    #[test]
    fn the_next_input_deadline_is_optional_both_ways() {
        // A pose from a server that does not send it decodes with none.
        let older = r#"{"type":"pose","tick":2,"input_seq":1,"client_time_ms":33.3,"server_time_ms":5,"root_position_m":[0,0.9,0],"root_rotation":[0,0,0,1],"local_rotations":[],"avatar":{"origin_m":[0,0],"heading_rad":0},"contacts":[true,true],"foot_heights_m":[0,0],"dropped_poses":0}"#;
        let ServerMessage::Pose(p) = decode::<ServerMessage>(&WireFrame::Text(older.into()), Encoding::Json).unwrap()
        else {
            panic!("a pose")
        };
        assert_eq!((p.tick, p.next_input_by_ms), (2, None));
        // Without a deadline the field is left out; with one it is a number under its name.
        let WireFrame::Text(text) = encode(&ServerMessage::Pose(p), Encoding::Json).unwrap() else { panic!("text") };
        assert!(!text.contains("next_input_by_ms"), "{text}");
        let WireFrame::Binary(bytes) =
            encode_server_message(&ServerMessage::Pose(pose()), Encoding::MessagePack).unwrap()
        else {
            panic!("binary")
        };
        let generic: serde_json::Value = rmp_serde::from_slice(&bytes).unwrap();
        assert_eq!(generic["next_input_by_ms"], 1251.25);
    }

    #[test]
    fn json_is_tagged_objects_with_the_documented_field_names() {
        let WireFrame::Text(text) = encode(&input(), Encoding::Json).unwrap() else { panic!("JSON is text") };
        assert_eq!(
            text,
            r#"{"type":"input","seq":3,"client_time_ms":16.7,"left":[0.1,0.3],"right":null,"turn_rad":-0.25}"#
        );
        // MessagePack carries the same names (a map), so other languages can decode it generically.
        let WireFrame::Binary(bytes) = encode(&input(), Encoding::MessagePack).unwrap() else {
            panic!("MessagePack is binary")
        };
        let generic: serde_json::Value = rmp_serde::from_slice(&bytes).unwrap();
        assert_eq!(generic["type"], "input");
        assert_eq!(generic["left"][1].as_f64().map(|v| v as f32), Some(0.3));
    }

    #[test]
    fn tag_first_decoding_equals_serdes_own_for_every_message_and_names_an_unknown_type() {
        let server = [
            ServerMessage::Pose(pose()),
            ServerMessage::Event(Event { code: EventCode::BadMessage, message: "x".into(), seq: Some(3) }),
            ServerMessage::Bye(Bye { reason: "shutdown".into() }),
        ];
        let client = [
            ClientMessage::Bye(Bye { reason: "done".into() }),
            ClientMessage::Mark(Mark { label: "task:start".into(), data: None, client_time_ms: Some(5.0) }),
        ];
        for encoding in Encoding::ALL {
            for message in &server {
                let frame = encode(message, encoding).unwrap();
                assert_eq!(&decode::<ServerMessage>(&frame, encoding).unwrap(), message);
                let derived: ServerMessage = match &frame {
                    WireFrame::Text(t) => serde_json::from_str(t).unwrap(),
                    WireFrame::Binary(b) => rmp_serde::from_slice(b).unwrap(),
                };
                assert_eq!(&derived, message);
            }
            for message in &client {
                let frame = encode(message, encoding).unwrap();
                assert_eq!(&decode::<ClientMessage>(&frame, encoding).unwrap(), message);
            }
        }
        let err = decode::<ClientMessage>(&WireFrame::Text(r#"{"type":"jump","seq":1}"#.into()), Encoding::Json);
        let err = err.unwrap_err().to_string();
        assert!(err.contains("unknown variant `jump`") && err.contains("`input`"), "{err}");
        let err = decode::<ClientMessage>(&WireFrame::Text(r#"{"seq":1}"#.into()), Encoding::Json).unwrap_err();
        assert!(err.to_string().contains("missing field `type`"), "{err}");
        let bytes = rmp_serde::to_vec_named(&serde_json::json!({"type": "warp"})).unwrap();
        let err = decode::<ServerMessage>(&WireFrame::Binary(bytes), Encoding::MessagePack).unwrap_err();
        assert!(err.to_string().contains("unknown variant `warp`"), "{err}");
    }

    #[test]
    fn wrong_frame_types_and_missing_fields_are_named() {
        let err = decode::<ClientMessage>(&WireFrame::Binary(vec![1, 2]), Encoding::Json).unwrap_err();
        assert!(err.to_string().contains("text frames"), "{err}");
        let err = decode::<ClientMessage>(
            &WireFrame::Text(r#"{"type":"input","client_time_ms":0,"left":null,"right":null,"turn_rad":null}"#.into()),
            Encoding::Json,
        )
        .unwrap_err();
        assert!(err.to_string().contains("seq"), "{err}");
        assert_eq!(Encoding::from_subprotocol("touchwalker.msgpack"), Some(Encoding::MessagePack));
    }

    #[test]
    fn the_condition_and_the_stick_are_optional_and_named_when_wrong() {
        let text = |t: &str| decode::<ClientMessage>(&WireFrame::Text(t.into()), Encoding::Json);
        let Ok(ClientMessage::Hello(hello)) = text(r#"{"type":"hello","protocol":1,"client":"x","mode":"lockstep"}"#)
        else {
            panic!("an old hello still parses")
        };
        assert_eq!(hello.condition, None);
        let Ok(ClientMessage::Hello(hello)) =
            text(r#"{"type":"hello","protocol":1,"client":"x","mode":"lockstep","condition":"joystick"}"#)
        else {
            panic!("a joystick hello parses")
        };
        assert_eq!(hello.condition, Some(Condition::Joystick));
        let err = text(r#"{"type":"hello","protocol":1,"client":"x","mode":"lockstep","condition":"vr"}"#)
            .unwrap_err()
            .to_string();
        assert!(err.contains("vr") && err.contains("joystick"), "{err}");
        let Ok(ClientMessage::Input(input)) =
            text(r#"{"type":"input","seq":1,"client_time_ms":0,"left":null,"right":null,"stick":[0.0,0.5]}"#)
        else {
            panic!("a stick input parses")
        };
        assert_eq!(input.stick, Some([0.0, 0.5]));
        let encoded = encode(&ClientMessage::Input(input.clone()), Encoding::MessagePack).unwrap();
        assert_eq!(decode::<ClientMessage>(&encoded, Encoding::MessagePack).unwrap(), ClientMessage::Input(input));
        assert_eq!("joystick".parse::<Condition>(), Ok(Condition::Joystick));
        assert!("x".parse::<Condition>().unwrap_err().contains("`x`"));
    }

    #[test]
    fn feet_must_be_present_and_the_turn_may_be_omitted_or_use_its_old_name() {
        let text = |t: &str| decode::<ClientMessage>(&WireFrame::Text(t.into()), Encoding::Json);
        for missing in [
            r#"{"type":"input","seq":1,"client_time_ms":0,"right":null}"#,
            r#"{"type":"input","seq":1,"client_time_ms":0,"left":null}"#,
        ] {
            let err = text(missing).unwrap_err().to_string();
            assert!(err.contains("missing field"), "{missing}: {err}");
        }
        let Ok(ClientMessage::Input(input)) =
            text(r#"{"type":"input","seq":1,"client_time_ms":0,"left":null,"right":[0.1,0.2]}"#)
        else {
            panic!("the turn may be omitted")
        };
        assert_eq!((input.turn_rad, input.frame_tick), (None, None));
        let Ok(ClientMessage::Input(input)) = text(
            r#"{"type":"input","seq":1,"client_time_ms":0,"left":null,"right":null,"facing_rad":0.5,"frame_tick":7}"#,
        ) else {
            panic!("facing_rad is the turn's old name")
        };
        assert_eq!((input.turn_rad, input.frame_tick), (Some(0.5), Some(7)));
        // MessagePack likewise requires the feet.
        let map = serde_json::json!({"type": "input", "seq": 1, "client_time_ms": 0.0, "left": null});
        let bytes = rmp_serde::to_vec_named(&map).unwrap();
        assert!(decode::<ClientMessage>(&WireFrame::Binary(bytes), Encoding::MessagePack).is_err());
        assert_eq!(Encoding::from_subprotocol("chat"), None);
    }
}
