//! BVH motion files: a reader for `.bvh` and `.bvh.gz` (any channel layout per joint, tabs, spaces
//! or CRLF) and a writer. Malformed input gives a [`BvhError`] naming the file, line and what was
//! expected; the reader never panics on bad input.
//!
//! Position channels, where a joint has them, replace its OFFSET for that frame (as in the
//! Bandai-Namco data, where every joint carries them).

use std::fmt::Write as _;
use std::io::Read as _;
use std::path::Path;

use glam::{EulerRot, Quat, Vec3};

use crate::skeleton::{Motion, MotionFrame, Skeleton};

/// A BVH file that could not be read, with where and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{source_name}{}: {message}", line.map(|l| format!(":{l}")).unwrap_or_default())]
pub struct BvhError {
    /// The file (or a label for in-memory text).
    pub source_name: String,
    /// 1-based line number, if the problem is on a line.
    pub line: Option<usize>,
    /// What was wrong and what was expected.
    pub message: String,
}

/// One BVH channel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Channel {
    /// Translation along X.
    Xposition,
    /// Translation along Y.
    Yposition,
    /// Translation along Z.
    Zposition,
    /// Rotation about X (degrees in the file).
    Xrotation,
    /// Rotation about Y.
    Yrotation,
    /// Rotation about Z.
    Zrotation,
}

impl Channel {
    fn parse(token: &str) -> Option<Self> {
        Some(match token.to_ascii_lowercase().as_str() {
            "xposition" => Self::Xposition,
            "yposition" => Self::Yposition,
            "zposition" => Self::Zposition,
            "xrotation" => Self::Xrotation,
            "yrotation" => Self::Yrotation,
            "zrotation" => Self::Zrotation,
            _ => return None,
        })
    }
}

/// A joint as written in the file (file units).
#[derive(Clone, Debug, PartialEq)]
pub struct BvhJoint {
    /// Joint name.
    pub name: String,
    /// Parent index, `None` for a root.
    pub parent: Option<usize>,
    /// OFFSET in file units.
    pub offset: Vec3,
    /// CHANNELS in file order.
    pub channels: Vec<Channel>,
    /// End Site offset, if any.
    pub end_site: Option<Vec3>,
}

/// A parsed BVH file in file units: hierarchy plus raw channel values per frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Bvh {
    /// Joints, parents before children.
    pub joints: Vec<BvhJoint>,
    /// Seconds per frame.
    pub frame_time_secs: f32,
    /// Per frame, every channel value in hierarchy order.
    pub frames: Vec<Vec<f32>>,
}

struct Tokens<'a> {
    source_name: &'a str,
    items: Vec<(usize, &'a str)>,
    next: usize,
    last_line: usize,
}

impl<'a> Tokens<'a> {
    fn error(&self, line: usize, message: impl Into<String>) -> BvhError {
        BvhError { source_name: self.source_name.to_owned(), line: Some(line), message: message.into() }
    }

    fn peek(&self) -> Option<(usize, &'a str)> {
        self.items.get(self.next).copied()
    }

    fn take(&mut self, expected: &str) -> Result<(usize, &'a str), BvhError> {
        match self.items.get(self.next).copied() {
            Some(item) => {
                self.next += 1;
                Ok(item)
            }
            None => Err(self.error(self.last_line, format!("file ends where {expected} was expected"))),
        }
    }

    fn expect(&mut self, keyword: &str) -> Result<usize, BvhError> {
        let (line, token) = self.take(&format!("`{keyword}`"))?;
        if token.eq_ignore_ascii_case(keyword) {
            Ok(line)
        } else {
            Err(self.error(line, format!("expected `{keyword}`, found `{token}`")))
        }
    }

    fn number(&mut self, what: &str) -> Result<f32, BvhError> {
        let (line, token) = self.take(what)?;
        parse_number(token).ok_or_else(|| self.error(line, format!("expected {what} (a number), found `{token}`")))
    }
}

fn parse_number(token: &str) -> Option<f32> {
    token.parse::<f32>().ok().filter(|v| v.is_finite())
}

/// Reads a `.bvh` or gzip-compressed `.bvh.gz` file.
pub fn read_bvh_file(path: &Path) -> Result<Bvh, BvhError> {
    let source_name = path.display().to_string();
    let io_error =
        |e: std::io::Error| BvhError { source_name: source_name.clone(), line: None, message: e.to_string() };
    let bytes = std::fs::read(path).map_err(io_error)?;
    let text = if bytes.starts_with(&[0x1f, 0x8b]) {
        let mut text = String::new();
        flate2::read::GzDecoder::new(bytes.as_slice()).read_to_string(&mut text).map_err(|e| BvhError {
            source_name: source_name.clone(),
            line: None,
            message: format!("cannot decompress: {e}"),
        })?;
        text
    } else {
        String::from_utf8(bytes).map_err(|_| BvhError {
            source_name: source_name.clone(),
            line: None,
            message: "not UTF-8 text".into(),
        })?
    };
    read_bvh_str(&text, &source_name)
}

/// Parses BVH text; `source_name` labels errors.
pub fn read_bvh_str(text: &str, source_name: &str) -> Result<Bvh, BvhError> {
    let lines: Vec<&str> = text.lines().collect();
    let motion_line = lines.iter().position(|l| l.trim().eq_ignore_ascii_case("MOTION"));
    let hierarchy_end = motion_line.unwrap_or(lines.len());
    let items = lines[..hierarchy_end]
        .iter()
        .enumerate()
        .flat_map(|(i, l)| l.split_whitespace().map(move |t| (i + 1, t)))
        .collect();
    let mut tokens = Tokens { source_name, items, next: 0, last_line: hierarchy_end + 1 };
    tokens.expect("HIERARCHY")?;
    let mut joints = Vec::new();
    let (line, root) = tokens.take("`ROOT`")?;
    if !root.eq_ignore_ascii_case("ROOT") {
        return Err(tokens.error(line, format!("expected `ROOT`, found `{root}`")));
    }
    parse_joint(&mut tokens, None, &mut joints)?;
    if let Some((line, token)) = tokens.peek() {
        let message = if token == "}" {
            "unbalanced braces: `}` with no open joint".to_owned()
        } else {
            format!("expected `MOTION` after the hierarchy, found `{token}`")
        };
        return Err(tokens.error(line, message));
    }
    let Some(motion_line) = motion_line else {
        return Err(tokens.error(lines.len().max(1), "missing `MOTION` section"));
    };
    let channel_count: usize = joints.iter().map(|j| j.channels.len()).sum();
    let err = |line: usize, message: String| BvhError { source_name: source_name.into(), line: Some(line), message };

    let mut rest = lines.iter().enumerate().skip(motion_line + 1).filter(|(_, l)| !l.trim().is_empty());
    let (frames_line, frames_text) =
        rest.next().ok_or_else(|| err(motion_line + 1, "missing `Frames:` line".into()))?;
    let frame_count = frames_text
        .trim()
        .strip_prefix("Frames:")
        .ok_or_else(|| err(frames_line + 1, format!("expected `Frames: <count>`, found `{}`", frames_text.trim())))?
        .trim()
        .parse::<usize>()
        .map_err(|_| err(frames_line + 1, "expected a whole number of frames after `Frames:`".into()))?;
    if frame_count == 0 {
        return Err(err(frames_line + 1, "the file has zero frames".into()));
    }
    let (time_line, time_text) =
        rest.next().ok_or_else(|| err(frames_line + 1, "missing `Frame Time:` line".into()))?;
    let frame_time_secs = time_text
        .trim()
        .strip_prefix("Frame Time:")
        .and_then(|t| parse_number(t.trim()))
        .filter(|t| *t > 0.0)
        .ok_or_else(|| err(time_line + 1, format!("expected `Frame Time: <seconds>`, found `{}`", time_text.trim())))?;

    // The count is the file's claim: reserve no more than it has lines (a huge count is refused
    // below as truncated, not allocated).
    let mut frames = Vec::with_capacity(frame_count.min(lines.len()));
    for (index, text) in rest {
        if frames.len() == frame_count {
            return Err(err(index + 1, format!("more frame lines than `Frames: {frame_count}` announces")));
        }
        let mut values = Vec::with_capacity(channel_count);
        for token in text.split_whitespace() {
            let value =
                parse_number(token).ok_or_else(|| err(index + 1, format!("expected a number, found `{token}`")))?;
            values.push(value);
        }
        if values.len() != channel_count {
            return Err(err(
                index + 1,
                format!("expected {channel_count} values on this frame line, found {}", values.len()),
            ));
        }
        frames.push(values);
    }
    if frames.len() < frame_count {
        return Err(err(
            lines.len(),
            format!("truncated motion section: `Frames: {frame_count}` but only {} frame lines", frames.len()),
        ));
    }
    Ok(Bvh { joints, frame_time_secs, frames })
}

fn parse_joint(tokens: &mut Tokens, parent: Option<usize>, joints: &mut Vec<BvhJoint>) -> Result<(), BvhError> {
    let (_, name) = tokens.take("a joint name")?;
    let index = joints.len();
    joints.push(BvhJoint { name: name.to_owned(), parent, offset: Vec3::ZERO, channels: Vec::new(), end_site: None });
    tokens.expect("{")?;
    loop {
        let Some((line, token)) = tokens.peek() else {
            let message = format!("unbalanced braces: the hierarchy ends before joint `{name}` is closed with `}}`");
            return Err(tokens.error(tokens.last_line, message));
        };
        tokens.next += 1;
        match token.to_ascii_uppercase().as_str() {
            "OFFSET" => {
                joints[index].offset = Vec3::new(
                    tokens.number("the OFFSET x value")?,
                    tokens.number("the OFFSET y value")?,
                    tokens.number("the OFFSET z value")?,
                );
            }
            "CHANNELS" => {
                let (count_line, count) = tokens.take("a channel count")?;
                let count: usize = count
                    .parse()
                    .map_err(|_| tokens.error(count_line, format!("expected a channel count, found `{count}`")))?;
                for _ in 0..count {
                    let (l, c) = tokens.take("a channel name")?;
                    let channel = Channel::parse(c).ok_or_else(|| {
                        tokens.error(l, format!("expected a channel name like `Xrotation`, found `{c}`"))
                    })?;
                    joints[index].channels.push(channel);
                }
            }
            "JOINT" => parse_joint(tokens, Some(index), joints)?,
            "END" => {
                tokens.expect("Site")?;
                tokens.expect("{")?;
                tokens.expect("OFFSET")?;
                joints[index].end_site = Some(Vec3::new(
                    tokens.number("the End Site x value")?,
                    tokens.number("the End Site y value")?,
                    tokens.number("the End Site z value")?,
                ));
                tokens.expect("}")?;
            }
            "}" => return Ok(()),
            "MOTION" => return Err(tokens.error(line, "unbalanced braces: `MOTION` before every joint was closed")),
            _ => {
                return Err(tokens.error(
                    line,
                    format!("unknown keyword `{token}` (expected OFFSET, CHANNELS, JOINT, End Site or `}}`)"),
                ));
            }
        }
    }
}

impl Bvh {
    /// Converts to a [`Motion`] in metres, `unit_m` being metres per file unit.
    pub fn to_motion(&self, unit_m: f32) -> Motion {
        let skeleton = Skeleton {
            names: self.joints.iter().map(|j| j.name.clone()).collect(),
            parents: self.joints.iter().map(|j| j.parent).collect(),
            offsets_m: self.joints.iter().map(|j| j.offset * unit_m).collect(),
            end_sites_m: self.joints.iter().map(|j| j.end_site.map(|e| e * unit_m)).collect(),
        };
        let frames = self
            .frames
            .iter()
            .map(|values| {
                let mut translations_m = Vec::with_capacity(self.joints.len());
                let mut rotations = Vec::with_capacity(self.joints.len());
                let mut cursor = 0;
                for joint in &self.joints {
                    let mut t = joint.offset;
                    let mut q = Quat::IDENTITY;
                    for channel in &joint.channels {
                        let v = values[cursor];
                        cursor += 1;
                        match channel {
                            Channel::Xposition => t.x = v,
                            Channel::Yposition => t.y = v,
                            Channel::Zposition => t.z = v,
                            Channel::Xrotation => q *= Quat::from_rotation_x(v.to_radians()),
                            Channel::Yrotation => q *= Quat::from_rotation_y(v.to_radians()),
                            Channel::Zrotation => q *= Quat::from_rotation_z(v.to_radians()),
                        }
                    }
                    translations_m.push(t * unit_m);
                    rotations.push(q.normalize());
                }
                MotionFrame { translations_m, rotations }
            })
            .collect();
        Motion { skeleton, frame_time_secs: self.frame_time_secs, frames }
    }
}

/// Writes `motion` as BVH text in file units of `unit_m` metres. Every joint gets `Zrotation
/// Xrotation Yrotation`; the root, and any joint whose translation leaves its offset, also gets
/// position channels.
pub fn write_bvh(motion: &Motion, unit_m: f32) -> String {
    let skeleton = &motion.skeleton;
    let scale = 1.0 / unit_m;
    let has_position: Vec<bool> = (0..skeleton.len())
        .map(|j| {
            skeleton.parents[j].is_none()
                || motion
                    .frames
                    .iter()
                    .any(|f| (f.translations_m[j] - skeleton.offsets_m[j]).abs().max_element() > 1e-6)
        })
        .collect();
    let mut out = String::from("HIERARCHY\n");
    fn write_joint(out: &mut String, motion: &Motion, has_position: &[bool], scale: f32, joint: usize, depth: usize) {
        let s = &motion.skeleton;
        let pad = "  ".repeat(depth);
        let keyword = if s.parents[joint].is_none() { "ROOT" } else { "JOINT" };
        let o = s.offsets_m[joint] * scale;
        let _ = writeln!(out, "{pad}{keyword} {}\n{pad}{{\n{pad}  OFFSET {} {} {}", s.names[joint], o.x, o.y, o.z);
        let channels = if has_position[joint] {
            "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
        } else {
            "CHANNELS 3 Zrotation Xrotation Yrotation"
        };
        let _ = writeln!(out, "{pad}  {channels}");
        for child in s.children(joint) {
            write_joint(out, motion, has_position, scale, child, depth + 1);
        }
        if let Some(end) = s.end_sites_m[joint] {
            let e = end * scale;
            let _ = writeln!(out, "{pad}  End Site\n{pad}  {{\n{pad}    OFFSET {} {} {}\n{pad}  }}", e.x, e.y, e.z);
        }
        let _ = writeln!(out, "{pad}}}");
    }
    for root in (0..skeleton.len()).filter(|&j| skeleton.parents[j].is_none()) {
        write_joint(&mut out, motion, &has_position, scale, root, 0);
    }
    let _ = writeln!(out, "MOTION\nFrames: {}\nFrame Time: {}", motion.frames.len(), motion.frame_time_secs);
    let order = hierarchy_order(skeleton);
    for frame in &motion.frames {
        let mut line = String::new();
        for &j in &order {
            if has_position[j] {
                let t = frame.translations_m[j] * scale;
                let _ = write!(line, "{} {} {} ", t.x, t.y, t.z);
            }
            let (z, x, y) = frame.rotations[j].to_euler(EulerRot::ZXY);
            let _ = write!(line, "{} {} {} ", z.to_degrees(), x.to_degrees(), y.to_degrees());
        }
        out.push_str(line.trim_end());
        out.push('\n');
    }
    out
}

/// Depth-first order in which the writer emits joints (and so their channel values).
fn hierarchy_order(skeleton: &Skeleton) -> Vec<usize> {
    fn visit(s: &Skeleton, j: usize, order: &mut Vec<usize>) {
        order.push(j);
        for c in s.children(j) {
            visit(s, c, order);
        }
    }
    let mut order = Vec::with_capacity(skeleton.len());
    for root in (0..skeleton.len()).filter(|&j| skeleton.parents[j].is_none()) {
        visit(skeleton, root, &mut order);
    }
    order
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::skeleton::fk;

    const SMALL: &str = "HIERARCHY\r\nROOT Hips\r\n{\r\n\tOFFSET 0 90 0\r\n\tCHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation\r\n\tJOINT Leg\r\n\t{\r\n\t\tOFFSET 0 -40 0\r\n\t\tCHANNELS 3 Xrotation Yrotation Zrotation\r\n\t\tEnd Site\r\n\t\t{\r\n\t\t\tOFFSET 0 -40 0\r\n\t\t}\r\n\t}\r\n}\r\nMOTION\r\nFrames: 2\r\nFrame Time: 0.0333333\r\n1 90 2 0 0 0 \t 10 0 0\r\n1 91 3 5 10 15 20 25 30\r\n";

    fn error_of(text: &str) -> BvhError {
        read_bvh_str(text, "bad.bvh").expect_err("should be refused")
    }

    #[test]
    fn reads_tabs_spaces_and_crlf() {
        let bvh = read_bvh_str(SMALL, "small.bvh").unwrap();
        assert_eq!(bvh.joints.len(), 2);
        assert_eq!(bvh.joints[1].channels, vec![Channel::Xrotation, Channel::Yrotation, Channel::Zrotation]);
        let motion = bvh.to_motion(0.01);
        assert!((motion.frames[0].translations_m[0] - Vec3::new(0.01, 0.9, 0.02)).length() < 1e-6);
        // Leg rotation order X then Y then Z as written.
        let q = motion.frames[1].rotations[1];
        let expected = Quat::from_rotation_x(20f32.to_radians())
            * Quat::from_rotation_y(25f32.to_radians())
            * Quat::from_rotation_z(30f32.to_radians());
        assert!(q.dot(expected).abs() > 1.0 - 1e-6);
    }

    #[test]
    fn malformed_files_name_the_line_and_the_problem() {
        let cases: Vec<(String, usize, &str)> = vec![
            (SMALL.replace("1 91 3 5 10 15 20 25 30\r\n", ""), 0, "truncated motion section"),
            (SMALL.replace("1 91 3 5 10 15 20 25 30", "1 91 3 5 10 15 20 25"), 20, "expected 9 values"),
            (SMALL.replace("1 91 3 5 10 15 20 25 30", "1 91 3 5 ten 15 20 25 30"), 20, "found `ten`"),
            (SMALL.replace("\tJOINT Leg", "\tBONE Leg"), 6, "unknown keyword `BONE`"),
            (SMALL.replace("Frames: 2\r\n", ""), 17, "expected `Frames: <count>`"),
            (SMALL.replace("Frames: 2", "Frames: 0"), 17, "zero frames"),
            (SMALL.replacen("\t}\r\n}\r\n", "\t}\r\n", 1), 15, "unbalanced braces"),
            (SMALL.replace("}\r\nMOTION", "}\r\n}\r\nMOTION"), 16, "unbalanced braces"),
            (SMALL.replace("OFFSET 0 90 0", "OFFSET 0 abc 0"), 4, "OFFSET y value"),
            // Found by fuzzing (fuzz/regressions/bvh): a count beyond memory was reserved up front.
            (SMALL.replace("Frames: 2", "Frames: 1287669459731058232"), 0, "truncated motion section"),
        ];
        for (text, line, needle) in cases {
            let e = error_of(&text);
            assert!(e.to_string().contains(needle), "`{e}` should mention `{needle}`");
            assert!(e.to_string().starts_with("bad.bvh:"), "`{e}` should name the file");
            if line > 0 {
                assert_eq!(e.line, Some(line), "`{e}`");
            } else {
                assert!(e.line.is_some());
            }
        }
    }

    fn data_dir() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/bandai-namco-locomotion")
    }

    #[test]
    fn real_clip_round_trips_within_a_tenth_of_a_millimetre() {
        for name in ["dataset-1_walk_normal_001.bvh.gz", "dataset-2_run_active_001.bvh.gz"] {
            let motion = read_bvh_file(&data_dir().join(name)).unwrap().to_motion(0.01);
            let text = write_bvh(&motion, 0.01);
            let again = read_bvh_str(&text, "written.bvh").unwrap().to_motion(0.01);
            assert_eq!(again.frames.len(), motion.frames.len());
            let mut worst = 0.0f32;
            for (a, b) in motion.frames.iter().zip(&again.frames) {
                let ga = fk(&motion.skeleton.parents, &a.translations_m, &a.rotations);
                let gb = fk(&again.skeleton.parents, &b.translations_m, &b.rotations);
                for (pa, pb) in ga.positions_m.iter().zip(&gb.positions_m) {
                    worst = worst.max((*pa - *pb).length());
                }
            }
            assert!(worst < 1e-4, "{name}: worst joint error {worst} m");
        }
    }
}
