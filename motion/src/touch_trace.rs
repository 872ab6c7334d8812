//! The touch-trace format: reading, checking, sampling and writing the JSON Lines files of
//! `docs/touch-trace.md` (one [`TouchFrame`] snapshot per line, after an optional header naming
//! the [`TouchRegion`]). The client's recorder and bot, the recording exporter and the offline
//! tools all read and write traces through it. No file I/O but [`TouchTrace::from_path`], which
//! is not built for wasm.

use std::fmt;

use glam::Vec2;
use serde::{Deserialize, Serialize};

use crate::touch::{TouchFrame, TouchRegion};

/// The format version this code reads and writes.
pub const TRACE_VERSION: u32 = 1;

/// The optional first line: the format version and the region the trace was recorded on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TraceHeader {
    /// Format version; must be [`TRACE_VERSION`].
    pub touch_trace: u32,
    /// On-screen side of the region (cm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub physical_side_cm: Option<f32>,
    /// Ground side the region stood for (m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground_side_m: Option<f32>,
}

impl TraceHeader {
    /// The header of a trace recorded on `region`.
    pub fn for_region(region: &TouchRegion) -> Self {
        Self {
            touch_trace: TRACE_VERSION,
            physical_side_cm: Some(region.physical_side_cm),
            ground_side_m: Some(region.ground_side_m),
        }
    }

    /// The region it names, the defaults filling what it leaves out.
    pub fn region(&self) -> TouchRegion {
        let default = TouchRegion::default();
        TouchRegion {
            ground_side_m: self.ground_side_m.unwrap_or(default.ground_side_m),
            physical_side_cm: self.physical_side_cm.unwrap_or(default.physical_side_cm),
        }
    }
}

/// One frame line as written in the file.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FrameLine {
    t: f64,
    touches: Vec<(u32, f32, f32)>,
    #[serde(default)]
    joystick: [f32; 2],
}

/// What was wrong with a trace: where (file, line) and what.
#[derive(Clone, Debug, PartialEq)]
pub struct TraceError {
    /// The file, when read from one.
    pub path: Option<String>,
    /// The 1-based line, when one line is at fault.
    pub line: Option<usize>,
    /// What was wrong.
    pub message: String,
}

impl fmt::Display for TraceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if let Some(path) = &self.path {
            write!(f, "{path}: ")?;
        }
        if let Some(line) = self.line {
            write!(f, "line {line}: ")?;
        }
        f.write_str(&self.message)
    }
}

impl std::error::Error for TraceError {}

/// A touch trace: snapshots in increasing time order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TouchTrace {
    /// The header line, if the trace has one.
    pub header: Option<TraceHeader>,
    /// The snapshots, times strictly increasing.
    pub frames: Vec<TouchFrame>,
}

impl TouchTrace {
    /// Parses a trace; the first error names its line. Blank lines are skipped.
    pub fn parse(text: &str) -> Result<Self, TraceError> {
        let mut trace = Self::default();
        let mut seen_content = false;
        for (index, raw) in text.lines().enumerate() {
            let line = index + 1;
            let bad = |message: String| TraceError { path: None, line: Some(line), message };
            let raw = raw.trim();
            if raw.is_empty() {
                continue;
            }
            let first = !seen_content;
            seen_content = true;
            let value: serde_json::Value = serde_json::from_str(raw).map_err(|e| bad(format!("not JSON: {e}")))?;
            if value.get("touch_trace").is_some() {
                if !first {
                    return Err(bad("a header (\"touch_trace\") may only be the first line".into()));
                }
                let header: TraceHeader = serde_json::from_value(value).map_err(|e| bad(format!("bad header: {e}")))?;
                check_header(&header).map_err(bad)?;
                trace.header = Some(header);
                continue;
            }
            let frame: FrameLine = serde_json::from_value(value).map_err(|e| bad(format!("bad frame: {e}")))?;
            let frame = check_frame(frame, trace.frames.last().map(|f| f.time_secs)).map_err(bad)?;
            trace.frames.push(frame);
        }
        Ok(trace)
    }

    /// Reads and parses a trace file.
    #[cfg(not(target_arch = "wasm32"))]
    pub fn from_path(path: &std::path::Path) -> Result<Self, TraceError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| TraceError {
            path: Some(shown.clone()),
            line: None,
            message: e.to_string(),
        })?;
        Self::parse(&text).map_err(|e| TraceError { path: Some(shown), ..e })
    }

    /// The region the trace names (the default if it has no header).
    pub fn region(&self) -> TouchRegion {
        self.header.map_or_else(TouchRegion::default, |h| h.region())
    }

    /// Time from the first snapshot to the last (s).
    pub fn duration_secs(&self) -> f64 {
        match (self.frames.first(), self.frames.last()) {
            (Some(first), Some(last)) => last.time_secs - first.time_secs,
            _ => 0.0,
        }
    }

    /// The latest snapshot at or before `time_secs`; `None` before the first.
    pub fn sample(&self, time_secs: f64) -> Option<&TouchFrame> {
        let after = self.frames.partition_point(|f| f.time_secs <= time_secs);
        after.checked_sub(1).map(|i| &self.frames[i])
    }

    /// The trace as JSON Lines text (header first if it has one; every line ends in `\n`).
    pub fn to_jsonl(&self) -> String {
        let mut out = String::new();
        if let Some(header) = &self.header {
            out.push_str(&serde_json::to_string(header).unwrap_or_default());
            out.push('\n');
        }
        for frame in &self.frames {
            out.push_str(&frame_line(frame));
            out.push('\n');
        }
        out
    }
}

/// One snapshot as a trace line (without the newline); the time to the microsecond.
pub fn frame_line(frame: &TouchFrame) -> String {
    let line = FrameLine {
        t: (frame.time_secs * 1e6).round() / 1e6,
        touches: frame.touches.iter().map(|&(id, p)| (id, p.x, p.y)).collect(),
        joystick: frame.joystick.to_array(),
    };
    serde_json::to_string(&line).unwrap_or_default()
}

fn check_header(header: &TraceHeader) -> Result<(), String> {
    if header.touch_trace != TRACE_VERSION {
        return Err(format!("format version {} is not {TRACE_VERSION}, the version read here", header.touch_trace));
    }
    for (name, value) in [("physical_side_cm", header.physical_side_cm), ("ground_side_m", header.ground_side_m)] {
        if let Some(v) = value
            && !(v.is_finite() && v > 0.0)
        {
            return Err(format!("{name} is {v}; it must be a positive number"));
        }
    }
    Ok(())
}

fn check_frame(line: FrameLine, previous_secs: Option<f64>) -> Result<TouchFrame, String> {
    if !line.t.is_finite() {
        return Err(format!("time {} is not a finite number", line.t));
    }
    if let Some(previous) = previous_secs
        && line.t <= previous
    {
        return Err(format!("time {} s is not after the previous frame's {previous} s", line.t));
    }
    let mut touches = Vec::with_capacity(line.touches.len());
    for (n, &(id, u, v)) in line.touches.iter().enumerate() {
        if !(u.is_finite() && v.is_finite()) {
            return Err(format!("touch {n} (id {id}) has a non-finite coordinate ({u}, {v})"));
        }
        if !((0.0..=1.0).contains(&u) && (0.0..=1.0).contains(&v)) {
            return Err(format!("touch {n} (id {id}) at ({u}, {v}) is outside the region's [0, 1] range"));
        }
        if touches.iter().any(|&(other, _)| other == id) {
            return Err(format!("touch id {id} appears twice"));
        }
        touches.push((id, Vec2::new(u, v)));
    }
    let joystick = Vec2::from(line.joystick);
    if !joystick.is_finite() {
        return Err(format!("joystick {joystick} is not finite"));
    }
    if joystick.length() > 1.0 + 1e-4 {
        return Err(format!("joystick {joystick} is outside the unit disc"));
    }
    Ok(TouchFrame { time_secs: line.t, touches, joystick })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_documented_example_parses() {
        let text = r#"{"touch_trace": 1, "physical_side_cm": 4.25, "ground_side_m": 2.0}
{"t": 0.0, "touches": [[1, 0.45, 0.67]], "joystick": [0.0, 0.0]}

{"t": 0.033, "touches": [[1, 0.45, 0.65], [2, 0.55, 0.37]]}
{"t": 0.067, "touches": [], "joystick": [-0.5, 0.5]}
"#;
        let trace = TouchTrace::parse(text).unwrap();
        assert_eq!(trace.region(), TouchRegion::default());
        assert_eq!(trace.frames.len(), 3);
        assert_eq!(trace.frames[1].touches[1], (2, Vec2::new(0.55, 0.37)));
        assert_eq!(trace.frames[1].joystick, Vec2::ZERO, "joystick defaults to centred");
        assert!((trace.duration_secs() - 0.067).abs() < 1e-12);
    }

    #[test]
    fn sampling_returns_the_latest_snapshot_at_or_before_the_time() {
        let frame = |t: f64| TouchFrame { time_secs: t, ..TouchFrame::default() };
        let trace = TouchTrace { header: None, frames: vec![frame(0.1), frame(0.2), frame(0.4)] };
        assert_eq!(trace.sample(0.05), None);
        assert_eq!(trace.sample(0.1).map(|f| f.time_secs), Some(0.1));
        assert_eq!(trace.sample(0.39).map(|f| f.time_secs), Some(0.2));
        assert_eq!(trace.sample(9.0).map(|f| f.time_secs), Some(0.4));
    }

    fn error_of(text: &str) -> TraceError {
        TouchTrace::parse(text).unwrap_err()
    }

    #[test]
    fn each_malformed_line_is_named() {
        let ok = r#"{"t": 0.0, "touches": []}"#;
        let cases = [
            (format!("{ok}\n{{\"t\": 0.1, \"touches\": [}}"), 2, "not JSON"),
            (format!("{ok}\n{{\"t\": 0.0, \"touches\": []}}"), 2, "is not after the previous frame's 0 s"),
            (format!("{ok}\n\n{{\"t\": 0.1, \"touches\": [[1, 0.5, NaN]]}}"), 3, "not JSON"),
            (format!("{ok}\n{{\"t\": 0.1, \"touches\": [[1, 1.2, 0.5]]}}"), 2, "outside the region's [0, 1] range"),
            (format!("{ok}\n{{\"t\": 0.1, \"touches\": [[1, 0.5, 1e40]]}}"), 2, "non-finite coordinate"),
            (format!("{ok}\n{{\"t\": 0.1, \"touches\": [[1, 0.5, 0.5], [1, 0.6, 0.5]]}}"), 2, "id 1 appears twice"),
            (format!("{ok}\n{{\"t\": 0.1, \"touches\": [], \"joystick\": [0.9, 0.9]}}"), 2, "outside the unit disc"),
            (format!("{ok}\n{{\"t\": 0.1, \"touch\": []}}"), 2, "bad frame: unknown field `touch`"),
            (format!("{ok}\n{{\"t\": 0.1, \"touches\": [[-1, 0.5, 0.5]]}}"), 2, "bad frame"),
            (format!("{ok}\n{{\"touch_trace\": 1}}"), 2, "may only be the first line"),
            ("{\"touch_trace\": 2}".to_string(), 1, "format version 2"),
            ("{\"touch_trace\": 1, \"ground_side_m\": -2.0}".to_string(), 1, "ground_side_m is -2"),
        ];
        for (text, line, wanted) in cases {
            let error = error_of(&text);
            assert_eq!(error.line, Some(line), "{text:?} gave {error}");
            let message = error.to_string();
            assert!(message.starts_with(&format!("line {line}: ")) && message.contains(wanted), "{message}");
        }
    }

    #[cfg(not(target_arch = "wasm32"))]
    #[test]
    fn a_missing_file_names_its_path() {
        let error = TouchTrace::from_path(std::path::Path::new("/nonexistent/trace.jsonl")).unwrap_err();
        assert!(error.to_string().starts_with("/nonexistent/trace.jsonl: "), "{error}");
    }
}
