//! The one place where the protocol's types meet the runtime's: a wire [`Input`] is validated
//! (once, against the configured limits) and becomes a [`StepInput`]; a [`PoseFrame`] becomes a
//! wire [`Pose`]; a [`StepError`] becomes an [`Event`]; the model's skeleton becomes the hello's
//! [`SkeletonInfo`]; text a client sent becomes safe to log. The stepper and the session only
//! schedule and route.

use glam::Vec2;
use touchwalker_motion::AvatarFrame;
use touchwalker_motion::Skeleton;
use touchwalker_motion::profile::JointRoles;
use touchwalker_proto::{AvatarInfo, Condition, Event, EventCode, Input, Move, Pose, SkeletonInfo};

use crate::basics::now_ms;
use crate::runtime::{PoseFrame, Relocation, StepError, StepInput};

/// An event with `code`, `message` and the input it concerns.
pub(crate) fn event(code: EventCode, message: impl Into<String>, seq: Option<u64>) -> Event {
    Event { code, message: message.into(), seq }
}

/// The longest movement stick accepted: the unit disk, and a little for rounding.
pub const MAX_STICK_LENGTH: f32 = 1.0 + 1e-3;

/// What an input is checked against: the session's condition (what the input must carry), its
/// last accepted `seq`, the tick of its newest pose, and the configured foot distance.
#[derive(Clone, Copy, Debug)]
pub(crate) struct InputCheck {
    pub condition: Condition,
    pub last_seq: Option<u64>,
    pub latest_tick: u64,
    pub max_foot_distance_m: f32,
}

/// Checks an input (see [`InputCheck`]) and turns it into the runtime's input. The error names
/// the field and what was wrong.
pub(crate) fn input_from_wire(input: &Input, check: InputCheck) -> Result<StepInput, Event> {
    let InputCheck { condition, last_seq, latest_tick, max_foot_distance_m } = check;
    let seq = Some(input.seq);
    if let Some(last) = last_seq
        && input.seq <= last
    {
        return Err(event(
            EventCode::OutOfOrder,
            format!("input seq {} is not after the last accepted seq {last}; it was not applied", input.seq),
            seq,
        ));
    }
    let bad = |message: String| {
        Err(event(EventCode::BadInput, format!("input {}: {message}; it was not applied", input.seq), seq))
    };
    if !input.client_time_ms.is_finite() {
        return bad(format!("client_time_ms is {}, not a finite number", input.client_time_ms));
    }
    let stick = match (condition, input.stick) {
        (Condition::Touchwalker, Some(_)) => {
            return bad("stick is for joystick sessions; a touchwalker session sends `left` and `right`".into());
        }
        (Condition::Touchwalker, None) => None,
        (Condition::Joystick, stick) => {
            if input.left.is_some() || input.right.is_some() {
                return bad("left and right must be null in a joystick session; it moves by `stick`".into());
            }
            let [x, y] = stick.unwrap_or([0.0, 0.0]);
            if !(x.is_finite() && y.is_finite()) {
                return bad(format!("stick [{x}, {y}] is not finite"));
            }
            let length = x.hypot(y);
            if length > MAX_STICK_LENGTH {
                return bad(format!("stick [{x}, {y}] is {length:.3} long, outside the unit disk"));
            }
            // The wire's stick axes (x right, y front) to the avatar frame (x left, z front).
            Some(Vec2::new(-x, y))
        }
    };
    let mut feet = [None; 2];
    for (i, (side, foot)) in [("left", input.left), ("right", input.right)].into_iter().enumerate() {
        if let Some([x, z]) = foot {
            if !(x.is_finite() && z.is_finite()) {
                return bad(format!("{side} foot [{x}, {z}] is not finite"));
            }
            let p = Vec2::new(x, z);
            if p.length() > max_foot_distance_m {
                return bad(format!(
                    "{side} foot is {:.2} m from the avatar, the limit is {max_foot_distance_m} m",
                    p.length()
                ));
            }
            feet[i] = Some(p);
        }
    }
    if let Some(turn) = input.turn_rad
        && !turn.is_finite()
    {
        return bad(format!("turn_rad is {turn}, not a finite number"));
    }
    if let Some(tick) = input.frame_tick
        && tick > latest_tick
    {
        return bad(format!("frame_tick {tick} is ahead of the session's newest pose (tick {latest_tick})"));
    }
    Ok(StepInput { feet, turn_rad: input.turn_rad, frame_tick: input.frame_tick, stick, reused: false })
}

/// Checks a `move` and turns it into the runtime's relocation; the error (`bad_message`) names the
/// field and what was wrong.
pub(crate) fn relocation_from_wire(wire: &Move) -> Result<Relocation, Event> {
    wire.validate().map_err(|e| event(EventCode::BadMessage, format!("{e}; the avatar was not moved"), None))?;
    Ok(match (wire.to, wire.by_m) {
        (Some(to), _) => Relocation::To(AvatarFrame { origin_m: Vec2::from(to.origin_m), heading_rad: to.heading_rad }),
        (None, by) => Relocation::By(Vec2::from(by.unwrap_or([0.0, 0.0]))),
    })
}

/// The wire form of a pose: `last_applied` is the sequence number and client time of the input
/// the session last applied.
pub(crate) fn wire_pose(frame: &PoseFrame, last_applied: Option<(u64, f64)>, dropped_poses: u64) -> Pose {
    Pose {
        tick: frame.frame,
        input_seq: last_applied.map(|(seq, _)| seq),
        client_time_ms: last_applied.map(|(_, t)| t),
        server_time_ms: now_ms(),
        root_position_m: frame.root_position_m.to_array(),
        root_rotation: frame.root_rotation.to_array(),
        local_rotations: frame.local_rotations.iter().map(|q| q.to_array()).collect(),
        avatar: AvatarInfo { origin_m: frame.avatar.origin_m.to_array(), heading_rad: frame.avatar.heading_rad },
        contacts: frame.contacts,
        foot_heights_m: frame.foot_heights_m,
        dropped_poses,
        next_input_by_ms: None,
    }
}

/// Most characters of one client-sent text that reach the logs.
const LOGGED_CHARS: usize = 200;

/// Client-sent text as it may appear in a log line: control characters, newlines and quotes
/// escaped (a client cannot forge lines), cut to [`LOGGED_CHARS`].
pub(crate) fn loggable(text: &str) -> String {
    let mut shown: String = text.chars().take(LOGGED_CHARS).flat_map(char::escape_debug).collect();
    if text.chars().nth(LOGGED_CHARS).is_some() {
        shown.push('…');
    }
    shown
}

/// The event a refused step becomes.
pub(crate) fn step_error_event(error: &StepError, seq: Option<u64>) -> Event {
    event(EventCode::StepFailed, format!("the step was not taken (the avatar keeps its last pose): {error}"), seq)
}

/// The hello's description of a skeleton.
pub fn skeleton_info(skeleton: &Skeleton, roles: JointRoles) -> SkeletonInfo {
    let index = |i: usize| u32::try_from(i).unwrap_or(u32::MAX);
    SkeletonInfo {
        names: skeleton.names.clone(),
        parents: skeleton.parents.iter().map(|p| p.and_then(|p| i32::try_from(p).ok()).unwrap_or(-1)).collect(),
        offsets_m: skeleton.offsets_m.iter().map(|o| o.to_array()).collect(),
        hips: roles.hips.map(index),
        feet: roles.feet.map(index),
        toes: roles.toes.map(index),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input(seq: u64, left: Option<[f32; 2]>) -> Input {
        Input { seq, client_time_ms: 0.0, left, right: None, turn_rad: None, frame_tick: None, stick: None }
    }

    fn after(last_seq: Option<u64>) -> InputCheck {
        InputCheck { condition: Condition::Touchwalker, last_seq, latest_tick: 10, max_foot_distance_m: 1.5 }
    }

    #[test]
    fn a_joystick_input_carries_a_stick_in_the_unit_disk_and_no_feet() {
        let joystick = InputCheck { condition: Condition::Joystick, ..after(Some(2)) };
        let stick = |s: [f32; 2]| Input { stick: Some(s), ..input(3, None) };
        let ok = input_from_wire(&stick([0.6, 0.8]), joystick).unwrap();
        assert_eq!(ok.stick, Some(Vec2::new(-0.6, 0.8)), "stick right is the avatar's -x");
        assert_eq!(input_from_wire(&input(3, None), joystick).unwrap().stick, Some(Vec2::ZERO), "absent: centred");
        for (bad, says) in [([0.9, 0.9], "outside the unit disk"), ([f32::NAN, 0.0], "not finite")] {
            let e = input_from_wire(&stick(bad), joystick).unwrap_err();
            assert_eq!(e.code, EventCode::BadInput);
            assert!(e.message.contains("stick") && e.message.contains(says), "{}", e.message);
        }
        let e = input_from_wire(&input(3, Some([0.1, 0.2])), joystick).unwrap_err();
        assert!(e.message.contains("left and right must be null"), "{}", e.message);
        let e = input_from_wire(&stick([0.0, 0.5]), after(Some(2))).unwrap_err();
        assert!(e.message.contains("stick is for joystick sessions"), "{}", e.message);
    }

    #[test]
    fn inputs_are_refused_naming_the_field() {
        let e = input_from_wire(&input(3, Some([f32::NAN, 0.0])), after(Some(2))).unwrap_err();
        assert_eq!(e.code, EventCode::BadInput);
        assert!(e.message.contains("left foot") && e.message.contains("not finite"), "{}", e.message);
        let e = input_from_wire(&input(3, Some([0.0, 2.0])), after(Some(2))).unwrap_err();
        assert!(e.message.contains("2.00 m") && e.message.contains("1.5 m"), "{}", e.message);
        let e = input_from_wire(&input(2, None), after(Some(2))).unwrap_err();
        assert_eq!((e.code, e.seq), (EventCode::OutOfOrder, Some(2)));
        let ok = input_from_wire(&input(3, Some([0.1, 0.2])), after(Some(2))).unwrap();
        assert_eq!(ok.feet, [Some(Vec2::new(0.1, 0.2)), None]);
        assert!(input_from_wire(&input(0, None), after(None)).is_ok(), "any first seq is fine");
        let e = input_from_wire(&input(0, None), after(Some(u64::MAX))).unwrap_err();
        assert_eq!(e.code, EventCode::OutOfOrder, "nothing follows the largest seq");
        let ahead = Input { frame_tick: Some(11), ..input(3, None) };
        let e = input_from_wire(&ahead, after(Some(2))).unwrap_err();
        assert!(e.message.contains("frame_tick 11") && e.message.contains("tick 10"), "{}", e.message);
        let known = Input { frame_tick: Some(4), ..input(3, None) };
        assert_eq!(input_from_wire(&known, after(Some(2))).unwrap().frame_tick, Some(4));
    }

    #[test]
    fn moves_become_relocations_or_name_the_bad_field() {
        let by = Move { to: None, by_m: Some([0.0, -0.4]), reason: Some("wind".into()) };
        assert_eq!(relocation_from_wire(&by).unwrap(), Relocation::By(Vec2::new(0.0, -0.4)));
        let to = Move { to: Some(AvatarInfo { origin_m: [1.0, 2.0], heading_rad: 0.3 }), by_m: None, reason: None };
        let frame = AvatarFrame { origin_m: Vec2::new(1.0, 2.0), heading_rad: 0.3 };
        assert_eq!(relocation_from_wire(&to).unwrap(), Relocation::To(frame));
        let e = relocation_from_wire(&Move { by_m: Some([9.0, 0.0]), ..by }).unwrap_err();
        assert_eq!(e.code, EventCode::BadMessage);
        assert!(e.message.contains("by_m") && e.message.contains("not moved"), "{}", e.message);
    }

    #[test]
    fn client_text_cannot_forge_log_lines() {
        let shown = loggable("bye\n2026-12-16T00:00:00Z  INFO forged\u{1b}[31m");
        assert!(!shown.contains('\n') && !shown.contains('\u{1b}'), "{shown}");
        assert!(shown.contains("\\n"), "{shown}");
        assert_eq!(loggable(&"x".repeat(500)).chars().count(), LOGGED_CHARS + 1);
    }
}
