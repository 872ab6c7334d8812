//! A recorded session in the formats people open it with: BVH (the model's skeleton at its
//! frame rate, one BVH frame per recorded frame), CSV (one row per frame, columns documented in
//! `docs/recording.md`, read by pandas as is) and a JSON Lines touch trace
//! (`docs/touch-trace.md`) that `touchwalker-client trace` and the bot replay.

use std::fmt::Write as _;

use glam::{Quat, Vec3};
use touchwalker_motion::{Motion, Skeleton};
use touchwalker_proto::SkeletonInfo;

use super::rows::{FrameRow, ModelRow};

/// Centimetres: BVH's usual unit (the reader is told the same when reading back).
pub const BVH_UNIT_M: f32 = 0.01;

/// Export formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// Biovision hierarchy.
    Bvh,
    /// Comma-separated values.
    Csv,
    /// JSON Lines touch trace.
    Jsonl,
    /// XDF 1.0, the LSL streams as LabRecorder saves them (`super::xdf`).
    Xdf,
}

impl Format {
    /// The format a name names.
    pub fn parse(name: &str) -> Result<Self, String> {
        match name.to_ascii_lowercase().as_str() {
            "bvh" => Ok(Self::Bvh),
            "csv" => Ok(Self::Csv),
            "jsonl" => Ok(Self::Jsonl),
            "xdf" => Ok(Self::Xdf),
            other => Err(format!("--format must be bvh, csv, jsonl or xdf, not `{other}`")),
        }
    }

    /// The file extension.
    pub fn extension(self) -> &'static str {
        match self {
            Self::Bvh => "bvh",
            Self::Csv => "csv",
            Self::Jsonl => "jsonl",
            Self::Xdf => "xdf",
        }
    }
}

/// The model's skeleton as the motion crate's.
pub fn skeleton_of(info: &SkeletonInfo) -> Skeleton {
    Skeleton {
        names: info.names.clone(),
        parents: info.parents.iter().map(|&p| usize::try_from(p).ok()).collect(),
        offsets_m: info.offsets_m.iter().map(|o| Vec3::from_array(*o)).collect(),
        end_sites_m: vec![None; info.names.len()],
    }
}

/// The recorded frames as a motion clip: the root at the recorded root position, every other
/// joint at its rest offset, the recorded local rotations.
pub fn motion_of(model: &ModelRow, frames: &[FrameRow]) -> Result<Motion, String> {
    let info =
        model.skeleton().map_err(|e| format!("the recording's skeleton of {} is unreadable: {e}", model.name))?;
    let skeleton = skeleton_of(&info);
    let joints = skeleton.len();
    let mut poses = Vec::with_capacity(frames.len());
    for f in frames {
        if f.rotations.len() != joints {
            return Err(format!("frame {} has {} rotations, the skeleton {joints} joints", f.tick, f.rotations.len()));
        }
        let mut translations_m = skeleton.offsets_m.clone();
        for (j, parent) in skeleton.parents.iter().enumerate() {
            if parent.is_none() {
                translations_m[j] = Vec3::from_array(f.root_m);
            }
        }
        let rotations = f.rotations.iter().map(|q| Quat::from_array(*q)).collect();
        poses.push(touchwalker_motion::MotionFrame { translations_m, rotations });
    }
    Ok(Motion { skeleton, frame_time_secs: 1.0 / model.fps.max(1.0), frames: poses })
}

/// BVH text of the frames.
pub fn to_bvh(model: &ModelRow, frames: &[FrameRow]) -> Result<String, String> {
    Ok(touchwalker_motion::write_bvh(&motion_of(model, frames)?, BVH_UNIT_M))
}

/// The CSV columns before the per-joint rotations.
pub const CSV_COLUMNS: &[&str] = &[
    "tick",
    "time_s",
    "server_time_ms",
    "input_seq",
    "reused",
    "client_time_ms",
    "latency_ms",
    "left_x",
    "left_z",
    "right_x",
    "right_z",
    "turn_rad",
    "frame_tick",
    "root_x",
    "root_y",
    "root_z",
    "avatar_x",
    "avatar_z",
    "heading_rad",
    "contact_left",
    "contact_right",
    "foot_height_left",
    "foot_height_right",
    "dropped_poses",
    "stick_x",
    "stick_y",
];

fn opt<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map(|v| v.to_string()).unwrap_or_default()
}

/// CSV text: a header, then one row per frame; empty fields are missing values; then per joint
/// `<joint>_qx, _qy, _qz, _qw` (local rotation).
pub fn to_csv(joint_names: &[String], frames: &[FrameRow]) -> String {
    let mut out = CSV_COLUMNS.join(",");
    for name in joint_names {
        let name: String = name.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' { c } else { '_' }).collect();
        let _ = write!(out, ",{name}_qx,{name}_qy,{name}_qz,{name}_qw");
    }
    out.push('\n');
    let start = frames.first().map_or(0, |f| f.server_time_ms);
    for f in frames {
        let part = |v: Option<[f32; 2]>, i: usize| opt(v.map(|p| p[i]));
        let fields = [
            f.tick.to_string(),
            format!("{:.3}", (f.server_time_ms - start) as f64 / 1000.0),
            f.server_time_ms.to_string(),
            opt(f.input_seq),
            u8::from(f.reused).to_string(),
            opt(f.client_time_ms),
            opt(f.latency_us.map(|us| us as f64 / 1000.0)),
            part(f.left, 0),
            part(f.left, 1),
            part(f.right, 0),
            part(f.right, 1),
            opt(f.turn_rad),
            opt(f.frame_tick),
            f.root_m[0].to_string(),
            f.root_m[1].to_string(),
            f.root_m[2].to_string(),
            f.avatar_m[0].to_string(),
            f.avatar_m[1].to_string(),
            f.heading_rad.to_string(),
            u8::from(f.contacts[0]).to_string(),
            u8::from(f.contacts[1]).to_string(),
            f.foot_heights_m[0].to_string(),
            f.foot_heights_m[1].to_string(),
            f.dropped_poses.to_string(),
            part(f.stick, 0),
            part(f.stick, 1),
        ];
        out.push_str(&fields.join(","));
        for q in &f.rotations {
            let _ = write!(out, ",{},{},{},{}", q[0], q[1], q[2], q[3]);
        }
        out.push('\n');
    }
    out
}

/// The facing-joystick deflection that asks for `turn_rad` when full deflection asks for
/// `max_turn_rad`: the web client's response curve (`FacingJoystick` in `client/src/ui.rs`: dead
/// zone 0.15 of the radius, then `u × (0.5 + 0.5 u)` of the full turn) inverted, straight
/// sideways; `[0, 0]` for none. The unit test checks it against the client's curve.
fn joystick_for(turn_rad: Option<f32>, max_turn_rad: f32) -> [f32; 2] {
    const DEAD_ZONE: f32 = 0.15;
    const LINEAR_SHARE: f32 = 0.5;
    match turn_rad {
        Some(t) if t.is_finite() && t != 0.0 && max_turn_rad > 0.0 => {
            let share = (t.abs() / max_turn_rad).min(1.0);
            let l = LINEAR_SHARE;
            let u = (-l + (l * l + 4.0 * (1.0 - l) * share).sqrt()) / (2.0 * (1.0 - l));
            [-t.signum() * (DEAD_ZONE + u * (1.0 - DEAD_ZONE)).min(1.0), 0.0]
        }
        _ => [0.0, 0.0],
    }
}

/// A touch trace of the session's fresh inputs: one snapshot per input at `t = (tick - 1) /
/// fps` (the step that first applied it), each stance foot a touch in region coordinates (a
/// foot that stays down keeps its touch id; a new landing gets a new one), the turn as a
/// joystick deflection. The region's ground side covers the farthest foot.
pub fn to_touch_trace(frames: &[FrameRow], fps: f32, max_turn_rad: f32) -> String {
    let fresh: Vec<&FrameRow> = frames.iter().filter(|f| !f.reused).collect();
    let reach = fresh
        .iter()
        .flat_map(|f| [f.left, f.right])
        .flatten()
        .flat_map(|p| [p[0].abs(), p[1].abs()])
        .fold(0.0f32, f32::max);
    let side_m = (2.0f32).max((reach * 2.0 * 10.0 * 1.05).ceil() / 10.0);
    let mut out = format!("{{\"touch_trace\": 1, \"physical_side_cm\": 4.25, \"ground_side_m\": {side_m}}}\n");
    let mut ids: [Option<u32>; 2] = [None; 2];
    let mut next_id = 1u32;
    let mut last_t = f64::NEG_INFINITY;
    for f in fresh {
        let mut t = (f.tick - 1).max(0) as f64 / f64::from(fps.max(1.0));
        if t <= last_t {
            t = last_t + 1e-6;
        }
        last_t = t;
        let mut touches = Vec::new();
        for (side, foot) in [f.left, f.right].into_iter().enumerate() {
            match foot {
                Some([x, z]) => {
                    let id = *ids[side].get_or_insert_with(|| {
                        next_id += 1;
                        next_id - 1
                    });
                    let u = (0.5 - x / side_m).clamp(0.0, 1.0);
                    let v = (0.5 + z / side_m).clamp(0.0, 1.0);
                    touches.push(format!("[{id}, {u}, {v}]"));
                }
                None => ids[side] = None,
            }
        }
        let [jx, jy] = joystick_for(f.turn_rad, max_turn_rad);
        let _ = writeln!(out, "{{\"t\": {t:.6}, \"touches\": [{}], \"joystick\": [{jx}, {jy}]}}", touches.join(", "));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(tick: i64, left: Option<[f32; 2]>, reused: bool) -> FrameRow {
        FrameRow {
            session_id: "s".into(),
            tick,
            server_time_ms: 1000 + tick * 33,
            input_seq: (!reused).then_some(tick),
            reused,
            client_time_ms: (!reused).then_some(tick as f64),
            latency_us: Some(1500),
            left,
            right: Some([-0.1, -0.2]),
            turn_rad: Some(0.045),
            frame_tick: None,
            root_m: [0.0, 0.9, 0.1 * tick as f32],
            avatar_m: [0.0, 0.1],
            heading_rad: 0.0,
            contacts: [true, false],
            foot_heights_m: [0.01, 0.2],
            dropped_poses: 0,
            rotations: vec![[0.0, 0.0, 0.0, 1.0]; 2],
            lsl_time_s: None,
            stick: None,
        }
    }

    #[test]
    fn csv_has_one_row_per_frame_and_blank_missing_values() {
        let text =
            to_csv(&["Hips".into(), "Left Leg".into()], &[frame(1, Some([0.1, 0.3]), false), frame(2, None, true)]);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3);
        assert!(lines[0].ends_with("Left_Leg_qw"), "{}", lines[0]);
        let columns = lines[0].split(',').count();
        assert!(lines.iter().all(|l| l.split(',').count() == columns));
        assert!(lines[2].starts_with("2,0.033,1066,,1,,1.5,,,-0.1,-0.2"), "{}", lines[2]);
    }

    #[test]
    fn touch_traces_keep_a_foot_s_id_while_it_stays_down_and_parse_back() {
        let frames = [
            frame(1, Some([0.1, 0.3]), false),
            frame(2, Some([0.1, 0.2]), false),
            frame(3, None, false),
            frame(4, Some([0.1, 0.3]), false),
        ];
        let text = to_touch_trace(&frames, 30.0, 0.09);
        let trace = touchwalker_client_trace_parse(&text);
        assert_eq!(trace, 5, "{text}");
        assert!(text.contains("[1, 0.45, 0.65]"), "{text}");
        assert!(text.lines().nth(4).is_some_and(|l| l.contains("[3, ")), "a new landing gets a new id: {text}");
        let [x, y] = joystick_for(Some(0.045), 0.09);
        assert!(x < -0.5 && x > -1.0 && y == 0.0, "half a turn left is pushed left: {x}, {y}");
        let stick = touchwalker_client::ui::FacingJoystick { max_turn_rad: 0.09, ..Default::default() };
        let back = stick.turn_rad(glam::Vec2::new(x, y)).unwrap();
        assert!((back - 0.045).abs() < 1e-5, "the client reads it back: {back}");
    }

    /// Lines that parse as JSON with the trace's fields.
    fn touchwalker_client_trace_parse(text: &str) -> usize {
        text.lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap_or_else(|e| panic!("{l}: {e}")))
            .filter(|v| v.get("touch_trace").is_some() || v.get("touches").is_some())
            .count()
    }
}
