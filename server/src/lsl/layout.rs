//! The LSL streams' channel layouts, written once: the live outlets ([`super::outlets`]) and the
//! XDF export (`crate::record::xdf`) both turn a pose and a step input into samples here, and
//! describe the channels (label, unit, type) and the skeleton in the stream's XML `<desc>`.

use touchwalker_lsl::Element;
use touchwalker_proto::{Pose, SkeletonInfo};

use crate::runtime::StepInput;

/// The pose stream's LSL content type.
pub const POSE_TYPE: &str = "MoCap";
/// The input stream's LSL content type.
pub const INPUT_TYPE: &str = "TouchWalkerInput";
/// The XDF export's touch stream's content type (the inputs on the tablet's clock).
pub const TOUCH_TYPE: &str = "TouchWalkerTouch";
/// The marker stream's LSL content type.
pub const MARKER_TYPE: &str = "Markers";

/// One channel: its label, unit and type, as LSL's XDF meta-data conventions name them.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Channel {
    /// Label (`root_x`, `Hips_qw`).
    pub label: String,
    /// Unit (`metres`, `radians`, `normalized`, `count`, `boolean`).
    pub unit: &'static str,
    /// What it measures (`PositionX`, `OrientationW`, ...).
    pub kind: &'static str,
}

fn channel(label: impl Into<String>, unit: &'static str, kind: &'static str) -> Channel {
    Channel { label: label.into(), unit, kind }
}

/// The pose stream's channels: the tick, the root's world position, the avatar frame's origin
/// and heading, contacts and foot heights, then every joint's local rotation as `x, y, z, w`
/// (the root's is its world rotation).
pub fn pose_channels(skeleton: &SkeletonInfo) -> Vec<Channel> {
    let mut channels = vec![
        channel("tick", "count", "Tick"),
        channel("root_x", "metres", "PositionX"),
        channel("root_y", "metres", "PositionY"),
        channel("root_z", "metres", "PositionZ"),
        channel("avatar_x", "metres", "PositionX"),
        channel("avatar_z", "metres", "PositionZ"),
        channel("heading", "radians", "Heading"),
        channel("contact_left", "boolean", "Contact"),
        channel("contact_right", "boolean", "Contact"),
        channel("foot_height_left", "metres", "PositionY"),
        channel("foot_height_right", "metres", "PositionY"),
    ];
    for name in &skeleton.names {
        for (axis, kind) in
            [("qx", "OrientationX"), ("qy", "OrientationY"), ("qz", "OrientationZ"), ("qw", "OrientationW")]
        {
            channels.push(channel(format!("{name}_{axis}"), "normalized", kind));
        }
    }
    channels
}

/// A pose as a sample of [`pose_channels`].
pub fn pose_sample(pose: &Pose) -> Vec<f32> {
    let flag = |b: bool| if b { 1.0 } else { 0.0 };
    let mut sample = vec![
        pose.tick as f32,
        pose.root_position_m[0],
        pose.root_position_m[1],
        pose.root_position_m[2],
        pose.avatar.origin_m[0],
        pose.avatar.origin_m[1],
        pose.avatar.heading_rad,
        flag(pose.contacts[0]),
        flag(pose.contacts[1]),
        pose.foot_heights_m[0],
        pose.foot_heights_m[1],
    ];
    sample.extend(pose.local_rotations.iter().flatten());
    sample
}

/// The input stream's channels: the applied input's sequence number (NaN when the tick reused
/// the last), whether it was fresh, the stance feet in the avatar frame (NaN in swing), the turn
/// and a joystick session's stick (NaN when none).
pub fn input_channels() -> Vec<Channel> {
    vec![
        channel("input_seq", "count", "Sequence"),
        channel("fresh", "boolean", "Fresh"),
        channel("left_x", "metres", "PositionX"),
        channel("left_z", "metres", "PositionZ"),
        channel("right_x", "metres", "PositionX"),
        channel("right_z", "metres", "PositionZ"),
        channel("turn", "radians", "Turn"),
        channel("stick_x", "normalized", "StickX"),
        channel("stick_z", "normalized", "StickZ"),
    ]
}

/// A step input as a sample of [`input_channels`]; `seq` is the fresh input's number, `None`
/// when the tick reused the last.
pub fn input_sample(seq: Option<u64>, step: &StepInput) -> Vec<f32> {
    let part = |v: Option<glam::Vec2>, i: usize| v.map_or(f32::NAN, |p| p.to_array()[i]);
    vec![
        seq.map_or(f32::NAN, |s| s as f32),
        if seq.is_some() { 1.0 } else { 0.0 },
        part(step.feet[0], 0),
        part(step.feet[0], 1),
        part(step.feet[1], 0),
        part(step.feet[1], 1),
        step.turn_rad.unwrap_or(f32::NAN),
        part(step.stick, 0),
        part(step.stick, 1),
    ]
}

/// `<channels>` with one `<channel>` (label, unit, type) each.
pub fn channels_element(channels: &[Channel]) -> Element {
    Element::node(
        "channels",
        channels
            .iter()
            .map(|c| {
                Element::node(
                    "channel",
                    vec![
                        Element::leaf("label", &c.label),
                        Element::leaf("unit", c.unit),
                        Element::leaf("type", c.kind),
                    ],
                )
            })
            .collect(),
    )
}

/// `<skeleton>` with one `<joint>` (name, parent index, rest offset in metres) each.
pub fn skeleton_element(skeleton: &SkeletonInfo) -> Element {
    let joints = skeleton
        .names
        .iter()
        .enumerate()
        .map(|(i, name)| {
            let offset = skeleton.offsets_m.get(i).copied().unwrap_or_default();
            Element::node(
                "joint",
                vec![
                    Element::leaf("name", name),
                    Element::leaf("parent", skeleton.parents.get(i).copied().unwrap_or(-1)),
                    Element::leaf("offset_m", format!("{} {} {}", offset[0], offset[1], offset[2])),
                ],
            )
        })
        .collect();
    Element::node("skeleton", joints)
}

/// `<acquisition>` naming the system, and `<session>` naming what the stream belongs to.
pub fn session_elements(session_id: &str, participant: Option<&str>, condition: &str) -> Vec<Element> {
    vec![
        Element::node(
            "acquisition",
            vec![Element::leaf("manufacturer", "TouchWalker"), Element::leaf("version", env!("CARGO_PKG_VERSION"))],
        ),
        Element::node(
            "session",
            vec![
                Element::leaf("session_id", session_id),
                Element::leaf("participant", participant.unwrap_or("")),
                Element::leaf("condition", condition),
            ],
        ),
    ]
}

/// The source id of a session's stream of `kind` (`pose`, `input`): the participant's, so an
/// inlet (LabRecorder) finds it again after a server restart or a resume; a session without a
/// participant label has its session id's.
pub fn source_id(participant: Option<&str>, session_id: &str, kind: &str) -> String {
    match participant {
        Some(p) if !p.is_empty() => format!("touchwalker/participant/{p}/{kind}"),
        _ => format!("touchwalker/session/{session_id}/{kind}"),
    }
}

/// The stream's name: `TouchWalker <kind> <participant or session id>`.
pub fn stream_name(participant: Option<&str>, session_id: &str, kind: &str) -> String {
    format!("TouchWalker {kind} {}", participant.filter(|p| !p.is_empty()).unwrap_or(session_id))
}

/// A marker: `{"event": ..., "session": ..., "participant": ..., ...fields}` as JSON text, the
/// one marker stream's sample for a session start or end, a resume or a client mark.
pub fn marker(event: &str, session_id: &str, participant: Option<&str>, fields: serde_json::Value) -> String {
    let mut value = serde_json::json!({ "event": event, "session": session_id, "participant": participant });
    if let (Some(map), serde_json::Value::Object(more)) = (value.as_object_mut(), fields) {
        map.extend(more);
    }
    value.to_string()
}

/// The notices that are markers too (the others, refused inputs and the like, are not).
pub fn notice_is_marker(kind: &str) -> bool {
    matches!(kind, "resumed" | "restored" | "disconnected" | "moved")
}

/// A client mark's data as JSON (`null` when none or not JSON).
pub fn mark_data(data: Option<&str>) -> serde_json::Value {
    data.and_then(|d| serde_json::from_str(d).ok()).unwrap_or(serde_json::Value::Null)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn skeleton() -> SkeletonInfo {
        SkeletonInfo {
            names: vec!["Hips".into(), "Spine".into()],
            parents: vec![-1, 0],
            offsets_m: vec![[0.0; 3], [0.0, 0.1, 0.0]],
            hips: [0, 0],
            feet: [1, 1],
            toes: [1, 1],
        }
    }

    #[test]
    fn a_pose_sample_has_one_value_per_channel_in_channel_order() {
        let pose = Pose {
            tick: 7,
            input_seq: None,
            client_time_ms: None,
            server_time_ms: 0,
            root_position_m: [1.0, 0.9, -2.0],
            root_rotation: [0.0, 0.0, 0.0, 1.0],
            local_rotations: vec![[0.0, 0.0, 0.0, 1.0], [0.1, 0.2, 0.3, 0.9]],
            avatar: touchwalker_proto::AvatarInfo { origin_m: [1.0, -2.0], heading_rad: 0.5 },
            contacts: [true, false],
            foot_heights_m: [0.0, 0.2],
            dropped_poses: 0,
            next_input_by_ms: None,
        };
        let channels = pose_channels(&skeleton());
        let sample = pose_sample(&pose);
        assert_eq!(channels.len(), sample.len());
        let at = |label: &str| sample[channels.iter().position(|c| c.label == label).unwrap()];
        assert_eq!((at("tick"), at("root_z"), at("contact_left"), at("contact_right")), (7.0, -2.0, 1.0, 0.0));
        assert_eq!((at("Spine_qx"), at("Spine_qw")), (0.1, 0.9));
    }

    #[test]
    fn an_input_sample_marks_swing_feet_and_reused_inputs_as_nan() {
        let step = StepInput { feet: [Some(glam::Vec2::new(0.1, 0.2)), None], ..StepInput::default() };
        let fresh = input_sample(Some(12), &step);
        assert_eq!(fresh.len(), input_channels().len());
        assert_eq!(&fresh[..4], &[12.0, 1.0, 0.1, 0.2]);
        assert!(fresh[4].is_nan() && fresh[6].is_nan());
        let reused = input_sample(None, &step);
        assert!(reused[0].is_nan());
        assert_eq!(reused[1], 0.0);
    }

    #[test]
    fn source_ids_are_the_participants_so_a_restart_keeps_them() {
        assert_eq!(source_id(Some("P07"), "abc", "pose"), "touchwalker/participant/P07/pose");
        assert_eq!(source_id(None, "abc", "input"), "touchwalker/session/abc/input");
    }
}
