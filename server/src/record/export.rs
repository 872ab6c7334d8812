//! A recorded session in the formats people open it with: BVH (the model's skeleton at its
//! frame rate, one BVH frame per recorded frame), CSV (one row per frame, columns documented in
//! `docs/recording.md`, read by pandas as is) and a JSON Lines touch trace
//! (`docs/touch-trace.md`) that `touchwalker-client trace` and the bot replay.

use std::fmt::Write as _;

use glam::{Quat, Vec2, Vec3};
use touchwalker_motion::touch::{FacingJoystick, TouchFrame, TouchRegion};
use touchwalker_motion::touch_trace::{TouchTrace, TraceHeader};
use touchwalker_motion::{Motion, Skeleton};
use touchwalker_proto::SkeletonInfo;

use super::csv::{self, Column};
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

fn opt<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map(|v| v.to_string()).unwrap_or_default()
}

fn part(v: Option<[f32; 2]>, i: usize) -> String {
    opt(v.map(|p| p[i]))
}

/// The CSV columns before the per-joint rotations, given the first frame's server time (ms, where
/// `time_s` counts from). `docs/recording.md` lists them; a test keeps the two the same.
pub const CSV_COLUMNS: &[Column<FrameRow, i64>] = &[
    Column { name: "tick", field: |f, _| f.tick.to_string() },
    Column { name: "time_s", field: |f, start_ms| format!("{:.3}", (f.server_time_ms - start_ms) as f64 / 1000.0) },
    Column { name: "server_time_ms", field: |f, _| f.server_time_ms.to_string() },
    Column { name: "input_seq", field: |f, _| opt(f.input_seq) },
    Column { name: "reused", field: |f, _| u8::from(f.reused).to_string() },
    Column { name: "client_time_ms", field: |f, _| opt(f.client_time_ms) },
    Column { name: "latency_ms", field: |f, _| opt(f.latency_us.map(|us| us as f64 / 1000.0)) },
    Column { name: "left_x", field: |f, _| part(f.left, 0) },
    Column { name: "left_z", field: |f, _| part(f.left, 1) },
    Column { name: "right_x", field: |f, _| part(f.right, 0) },
    Column { name: "right_z", field: |f, _| part(f.right, 1) },
    Column { name: "turn_rad", field: |f, _| opt(f.turn_rad) },
    Column { name: "frame_tick", field: |f, _| opt(f.frame_tick) },
    Column { name: "root_x", field: |f, _| f.root_m[0].to_string() },
    Column { name: "root_y", field: |f, _| f.root_m[1].to_string() },
    Column { name: "root_z", field: |f, _| f.root_m[2].to_string() },
    Column { name: "avatar_x", field: |f, _| f.avatar_m[0].to_string() },
    Column { name: "avatar_z", field: |f, _| f.avatar_m[1].to_string() },
    Column { name: "heading_rad", field: |f, _| f.heading_rad.to_string() },
    Column { name: "contact_left", field: |f, _| u8::from(f.contacts[0]).to_string() },
    Column { name: "contact_right", field: |f, _| u8::from(f.contacts[1]).to_string() },
    Column { name: "foot_height_left", field: |f, _| f.foot_heights_m[0].to_string() },
    Column { name: "foot_height_right", field: |f, _| f.foot_heights_m[1].to_string() },
    Column { name: "dropped_poses", field: |f, _| f.dropped_poses.to_string() },
    Column { name: "stick_x", field: |f, _| part(f.stick, 0) },
    Column { name: "stick_y", field: |f, _| part(f.stick, 1) },
];

/// CSV text: a header, then one row per frame; empty fields are missing values; then per joint
/// `<joint>_qx, _qy, _qz, _qw` (local rotation).
pub fn to_csv(joint_names: &[String], frames: &[FrameRow]) -> String {
    let mut out = csv::header(CSV_COLUMNS);
    for name in joint_names {
        let name: String = name.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' { c } else { '_' }).collect();
        let _ = write!(out, ",{name}_qx,{name}_qy,{name}_qz,{name}_qw");
    }
    out.push('\n');
    let start_ms = frames.first().map_or(0, |f| f.server_time_ms);
    for frame in frames {
        out += &csv::row(CSV_COLUMNS, frame, &start_ms);
        for q in &frame.rotations {
            let _ = write!(out, ",{},{},{},{}", q[0], q[1], q[2], q[3]);
        }
        out.push('\n');
    }
    out
}

/// A touch trace of the session's fresh inputs: one snapshot per input at `t = (tick - 1) /
/// fps` (the step that first applied it), each stance foot a touch in region coordinates (a
/// foot that stays down keeps its touch id; a new landing gets a new one), the turn as the
/// facing joystick's deflection for it. The region is the default one on screen, its ground side
/// widened to cover the farthest foot.
pub fn to_touch_trace(frames: &[FrameRow], fps: f32, max_turn_rad: f32) -> String {
    let fresh: Vec<&FrameRow> = frames.iter().filter(|f| !f.reused).collect();
    let reach = fresh
        .iter()
        .flat_map(|f| [f.left, f.right])
        .flatten()
        .flat_map(|p| [p[0].abs(), p[1].abs()])
        .fold(0.0f32, f32::max);
    let region = TouchRegion {
        ground_side_m: TouchRegion::DEFAULT_GROUND_SIDE_M.max((reach * 2.0 * 10.0 * 1.05).ceil() / 10.0),
        ..TouchRegion::default()
    };
    let joystick = FacingJoystick { max_turn_rad, ..FacingJoystick::default() };
    let mut ids: [Option<u32>; 2] = [None; 2];
    let mut next_id = 1u32;
    let mut last_t = f64::NEG_INFINITY;
    let mut trace = TouchTrace { header: Some(TraceHeader::for_region(&region)), frames: Vec::new() };
    for f in fresh {
        let mut time_secs = (f.tick - 1).max(0) as f64 / f64::from(fps.max(1.0));
        if time_secs <= last_t {
            time_secs = last_t + 1e-6;
        }
        last_t = time_secs;
        let mut touches = Vec::new();
        for (side, foot) in [f.left, f.right].into_iter().enumerate() {
            match foot {
                Some(avatar_m) => {
                    let id = *ids[side].get_or_insert_with(|| {
                        next_id += 1;
                        next_id - 1
                    });
                    let region_pos = region.region_from_avatar(Vec2::from_array(avatar_m));
                    touches.push((id, region_pos.clamp(Vec2::ZERO, Vec2::ONE)));
                }
                None => ids[side] = None,
            }
        }
        trace.frames.push(TouchFrame { time_secs, touches, joystick: joystick.deflection_for_turn(f.turn_rad) });
    }
    trace.to_jsonl()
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
    fn the_documented_csv_columns_are_the_exported_ones() {
        let doc = include_str!("../../../docs/recording.md");
        let table = doc.split("**CSV** (`--format csv`)").nth(1).expect("recording.md's CSV section");
        let mut documented = Vec::new();
        for line in table.lines().skip_while(|l| !l.starts_with("| `")).take_while(|l| l.starts_with('|')) {
            let names = line.split('|').nth(1).unwrap_or_default();
            documented.extend(names.split(',').map(|n| n.trim().trim_matches('`').to_owned()));
        }
        assert_eq!(documented.pop().as_deref(), Some("_qw"), "the joints' columns come last");
        documented.truncate(documented.len() - 3);
        let exported: Vec<&str> = CSV_COLUMNS.iter().map(|c| c.name).collect();
        assert_eq!(documented, exported, "docs/recording.md's CSV table must list CSV_COLUMNS in order");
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
        let trace = TouchTrace::parse(&text).unwrap_or_else(|e| panic!("{e}: {text}"));
        assert_eq!(trace.frames.len(), 4, "{text}");
        let ids = |i: usize| trace.frames[i].touches.iter().map(|t| t.0).collect::<Vec<_>>();
        assert_eq!((ids(0), ids(1), ids(2), ids(3)), (vec![1, 2], vec![1, 2], vec![2], vec![3, 2]), "{text}");
        let left = trace.frames[0].touches[0].1;
        assert!((left - Vec2::new(0.45, 0.65)).length() < 1e-6, "{text}");
        // The trace's own region reads the touch back as the recorded foot.
        let back = trace.region().avatar_from_region(left);
        assert!((back - Vec2::new(0.1, 0.3)).length() < 1e-6, "{back}");
        let stick = FacingJoystick { max_turn_rad: 0.09, ..Default::default() };
        let deflection = trace.frames[0].joystick;
        assert!(deflection.x < -0.5 && deflection.x > -1.0 && deflection.y == 0.0, "half a turn left: {deflection}");
        let turn = stick.turn_rad(deflection).unwrap();
        assert!((turn - 0.045).abs() < 1e-5, "the client reads the turn back: {turn}");
    }
}
