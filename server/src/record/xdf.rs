//! A recorded session as an XDF 1.0 file (the format LabRecorder writes; pyxdf and MNE read it):
//! the pose, input and marker streams of `docs/lsl.md` with their headers, samples, clock offsets
//! and footers, sample for sample what a LabRecorder beside the live server would have saved.
//! Timestamps are the frames' LSL clock readings; a session recorded without LSL gets the
//! server's wall clock (seconds since the Unix epoch) instead, and its headers say so. A session
//! whose client answered clock probes gets a fourth stream, the touches: each input at the time
//! the tablet sampled it, on the tablet's clock, with the recorded clock offsets that map it onto
//! the others' (as LabRecorder stores a remote device's stream; pyxdf applies them).

use std::fmt::Write as _;

use touchwalker_lsl::Element;

use super::rows::{ClockOffsetRow, EventRow, FrameRow, ModelRow, SessionRow, SessionSummary};
use crate::lsl::layout;

/// XDF's chunk tags.
const TAG_FILE_HEADER: u16 = 1;
const TAG_STREAM_HEADER: u16 = 2;
const TAG_SAMPLES: u16 = 3;
const TAG_CLOCK_OFFSET: u16 = 4;
const TAG_STREAM_FOOTER: u16 = 6;
/// A clock estimate goes into the touch stream's offsets when its uncertainty is at most twice the
/// best's, or this much more (ms).
const USABLE_MARGIN_MS: f64 = 5.0;
/// Samples per `Samples` chunk at most.
const SAMPLES_PER_CHUNK: usize = 1024;

/// XDF's variable-length count: one byte saying how many bytes follow, then the count.
fn write_varlen(out: &mut Vec<u8>, n: usize) {
    if let Ok(n) = u8::try_from(n) {
        out.extend([1, n]);
    } else if let Ok(n) = u32::try_from(n) {
        out.push(4);
        out.extend(n.to_le_bytes());
    } else {
        out.push(8);
        out.extend((n as u64).to_le_bytes());
    }
}

fn write_chunk(out: &mut Vec<u8>, tag: u16, content: &[u8]) {
    write_varlen(out, content.len() + 2);
    out.extend(tag.to_le_bytes());
    out.extend(content);
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

fn write_element(out: &mut String, element: &Element, depth: usize) {
    let indent = "\t".repeat(depth);
    match &element.value {
        Some(value) => {
            let _ = writeln!(out, "{indent}<{0}>{1}</{0}>", element.name, escape(value));
        }
        None => {
            let _ = writeln!(out, "{indent}<{}>", element.name);
            for child in &element.children {
                write_element(out, child, depth + 1);
            }
            let _ = writeln!(out, "{indent}</{}>", element.name);
        }
    }
}

fn xml(children: &[Element]) -> Vec<u8> {
    let mut out = String::from("<?xml version=\"1.0\"?>\n<info>\n");
    for child in children {
        write_element(&mut out, child, 1);
    }
    out.push_str("</info>\n");
    out.into_bytes()
}

/// One stream's samples.
enum Values {
    Float(Vec<Vec<f32>>),
    Text(Vec<String>),
}

struct Stream {
    id: u32,
    header: Vec<Element>,
    timestamps: Vec<f64>,
    values: Values,
    /// Clock offsets `(collection time, offset)` (s) that map the stream's clock onto the
    /// recording's; empty: the same clock (offset 0 at the first and the last sample).
    offsets: Vec<(f64, f64)>,
}

impl Stream {
    fn write(&self, out: &mut Vec<u8>) {
        let mut header = self.id.to_le_bytes().to_vec();
        header.extend(xml(&self.header));
        write_chunk(out, TAG_STREAM_HEADER, &header);
        let count = self.timestamps.len();
        for start in (0..count).step_by(SAMPLES_PER_CHUNK) {
            let end = (start + SAMPLES_PER_CHUNK).min(count);
            let mut content = self.id.to_le_bytes().to_vec();
            write_varlen(&mut content, end - start);
            for i in start..end {
                content.push(8);
                content.extend(self.timestamps[i].to_le_bytes());
                match &self.values {
                    Values::Float(rows) => rows[i].iter().for_each(|v| content.extend(v.to_le_bytes())),
                    Values::Text(texts) => {
                        write_varlen(&mut content, texts[i].len());
                        content.extend(texts[i].as_bytes());
                    }
                }
            }
            write_chunk(out, TAG_SAMPLES, &content);
        }
        // A stream on the recording's clock: every offset is zero, stated at the first and the
        // last sample as LabRecorder states its measurements.
        let first = self.timestamps.first().copied().unwrap_or(0.0);
        let last = self.timestamps.last().copied().unwrap_or(0.0);
        let measured = if self.offsets.is_empty() { vec![(first, 0.0), (last, 0.0)] } else { self.offsets.clone() };
        for (at, value) in &measured {
            let mut content = self.id.to_le_bytes().to_vec();
            content.extend(at.to_le_bytes());
            content.extend(value.to_le_bytes());
            write_chunk(out, TAG_CLOCK_OFFSET, &content);
        }
        let offsets = measured
            .iter()
            .map(|(t, v)| Element::node("offset", vec![Element::leaf("time", t), Element::leaf("value", v)]))
            .collect();
        let footer = [
            Element::leaf("first_timestamp", first),
            Element::leaf("last_timestamp", last),
            Element::leaf("sample_count", count),
            Element::node("clock_offsets", offsets),
        ];
        let mut content = self.id.to_le_bytes().to_vec();
        content.extend(xml(&footer));
        write_chunk(out, TAG_STREAM_FOOTER, &content);
    }
}

/// The offset from the server's wall clock to LSL's in this session (s): the median over its
/// frames of LSL reading minus server time; `None` when no frame has an LSL reading.
pub fn lsl_from_server_s(frames: &[FrameRow]) -> Option<f64> {
    let mut offsets: Vec<f64> =
        frames.iter().filter_map(|f| f.lsl_time_s.map(|t| t - f.server_time_ms as f64 / 1e3)).collect();
    if offsets.is_empty() {
        return None;
    }
    offsets.sort_by(f64::total_cmp);
    Some(offsets[offsets.len() / 2])
}

/// A stream header of session `s`'s stream `stream` (`pose`, `input`, ...): its name and source
/// id as the live outlets have them.
#[allow(clippy::too_many_arguments)]
fn header(
    s: &SessionRow,
    stream: &str,
    kind: &str,
    channels: usize,
    rate_hz: f64,
    format: &str,
    created_at: f64,
    clock: &str,
    desc: Vec<Element>,
) -> Vec<Element> {
    let participant = s.participant.as_deref();
    vec![
        Element::leaf("name", layout::stream_name(participant, &s.session_id, stream)),
        Element::leaf("type", kind),
        Element::leaf("channel_count", channels),
        Element::leaf("nominal_srate", rate_hz),
        Element::leaf("channel_format", format),
        Element::leaf("source_id", layout::source_id(participant, &s.session_id, stream)),
        Element::leaf("version", "1.1"),
        Element::leaf("created_at", created_at),
        Element::leaf("clock", clock),
        Element::node("desc", desc),
    ]
}

/// The session's markers from its recorded events, in order, with their times on the
/// recording's clock (server ms) — the start, marks, resumes and the end.
fn markers(session: &SessionSummary, events: &[EventRow]) -> Vec<(i64, String)> {
    let s = &session.session;
    let participant = s.participant.as_deref();
    let id = s.session_id.as_str();
    let start = serde_json::json!({
        "session_label": s.session_label, "condition": s.condition, "client": s.client, "mode": s.mode,
    });
    let mut out = vec![(s.started_ms, layout::marker("session_start", id, participant, start))];
    for e in events {
        if e.kind == "mark" {
            let fields = serde_json::json!({
                "label": e.label,
                "data": layout::mark_data(e.data.as_deref()),
                "server_time_ms": e.time_ms,
                "client_time_ms": e.client_time_ms,
            });
            out.push((e.time_ms, layout::marker("mark", id, participant, fields)));
        } else if layout::notice_is_marker(&e.kind) {
            let fields = serde_json::json!({ "detail": e.message });
            out.push((e.time_ms, layout::marker(&e.kind, id, participant, fields)));
        }
    }
    if let (Some(ended), Some(reason)) = (session.ended_ms, &session.end_reason) {
        out.push((ended, layout::marker("session_end", id, participant, serde_json::json!({ "reason": reason }))));
    }
    out
}

/// The session as XDF bytes; `clocks` are its client clock estimates (none: no touch stream).
pub fn to_xdf(
    model: &ModelRow,
    session: &SessionSummary,
    frames: &[FrameRow],
    events: &[EventRow],
    clocks: &[ClockOffsetRow],
) -> Result<Vec<u8>, String> {
    let skeleton = model.skeleton().map_err(|e| format!("the model's skeleton: {e}"))?;
    let s = &session.session;
    let participant = s.participant.as_deref();
    let offset = lsl_from_server_s(frames);
    let clock = if offset.is_some() { "lsl" } else { "server wall clock (recorded without LSL)" };
    let offset = offset.unwrap_or(0.0);
    let on_clock = |ms: i64| ms as f64 / 1e3 + offset;
    let timestamps: Vec<f64> =
        frames.iter().map(|f| f.lsl_time_s.unwrap_or_else(|| on_clock(f.server_time_ms))).collect();
    let created_at = on_clock(s.started_ms);
    let session_desc = layout::session_elements(&s.session_id, participant, &s.condition);
    let rate = f64::from(model.fps);

    let pose_channels = layout::pose_channels(&skeleton);
    let mut pose_desc = vec![layout::channels_element(&pose_channels), layout::skeleton_element(&skeleton)];
    pose_desc.extend(session_desc.iter().cloned());
    let pose = Stream {
        id: 1,
        header: header(
            s,
            "pose",
            layout::POSE_TYPE,
            pose_channels.len(),
            rate,
            "float32",
            created_at,
            clock,
            pose_desc,
        ),
        timestamps: timestamps.clone(),
        values: Values::Float(frames.iter().map(|f| layout::pose_sample(&f.pose())).collect()),
        offsets: Vec::new(),
    };
    let input_channels = layout::input_channels();
    let mut input_desc = vec![layout::channels_element(&input_channels)];
    input_desc.extend(session_desc);
    let seq = |f: &FrameRow| f.input_seq.and_then(|s| u64::try_from(s).ok()).filter(|_| !f.reused);
    let input = Stream {
        id: 2,
        header: header(
            s,
            "input",
            layout::INPUT_TYPE,
            input_channels.len(),
            rate,
            "float32",
            created_at,
            clock,
            input_desc,
        ),
        timestamps,
        values: Values::Float(frames.iter().map(|f| layout::input_sample(seq(f), &f.step())).collect()),
        offsets: Vec::new(),
    };
    let marks = markers(session, events);
    let marker_channel = [layout::Channel { label: "event".into(), unit: "json", kind: "Marker" }];
    let marker_stream = Stream {
        id: 3,
        header: header(
            s,
            "markers",
            layout::MARKER_TYPE,
            1,
            0.0,
            "string",
            created_at,
            clock,
            vec![layout::channels_element(&marker_channel)],
        ),
        timestamps: marks.iter().map(|(ms, _)| on_clock(*ms)).collect(),
        values: Values::Text(marks.into_iter().map(|(_, text)| text).collect()),
        offsets: Vec::new(),
    };
    let touches = touch_stream(session, frames, clocks, offset, clock);

    let mut out = b"XDF:".to_vec();
    write_chunk(&mut out, TAG_FILE_HEADER, &xml(&[Element::leaf("version", "1.0")]));
    for stream in [Some(&pose), Some(&input), Some(&marker_stream), touches.as_ref()].into_iter().flatten() {
        stream.write(&mut out);
    }
    Ok(out)
}

/// The touches: every fresh input at its `client_time_ms` (s, the tablet's clock), with one
/// clock offset per recorded estimate onto the recording's clock (`lsl_from_server_s` from the
/// server's wall clock to it), leaving out estimates much less certain than the best (a window
/// whose every echo came late would pull pyxdf's fit off); `None` without estimates (the tablet's
/// clock is unknown).
fn touch_stream(
    session: &SessionSummary,
    frames: &[FrameRow],
    clocks: &[ClockOffsetRow],
    lsl_from_server_s: f64,
    clock: &str,
) -> Option<Stream> {
    let best = clocks.iter().min_by(|a, b| a.uncertainty_ms.total_cmp(&b.uncertainty_ms))?;
    let s = &session.session;
    let participant = s.participant.as_deref();
    let fresh: Vec<&FrameRow> = frames.iter().filter(|f| !f.reused && f.client_time_ms.is_some()).collect();
    let seq = |f: &FrameRow| f.input_seq.and_then(|s| u64::try_from(s).ok());
    let timestamps: Vec<f64> = fresh.iter().filter_map(|f| f.client_time_ms).map(|ms| ms / 1e3).collect();
    let usable = (2.0 * best.uncertainty_ms).max(best.uncertainty_ms + USABLE_MARGIN_MS);
    let offsets = clocks
        .iter()
        .filter(|c| c.uncertainty_ms <= usable)
        .map(|c| ((c.server_time_ms + c.offset_ms) / 1e3, lsl_from_server_s - c.offset_ms / 1e3))
        .collect();
    let channels = layout::input_channels();
    let mut desc = vec![layout::channels_element(&channels)];
    desc.extend(layout::session_elements(&s.session_id, participant, &s.condition));
    desc.push(Element::node(
        "clock_offset",
        vec![
            Element::leaf("method", "min-round-trip clock probes (docs/protocol.md)"),
            Element::leaf("offset_ms", best.offset_ms),
            Element::leaf("uncertainty_ms", best.uncertainty_ms),
            Element::leaf("estimates", clocks.len()),
        ],
    ));
    Some(Stream {
        id: 4,
        header: header(
            s,
            "touches",
            layout::TOUCH_TYPE,
            channels.len(),
            0.0,
            "float32",
            timestamps.first().copied().unwrap_or(0.0),
            &format!("tablet (client_time_ms / 1000); its clock offsets map it onto {clock}"),
            desc,
        ),
        timestamps,
        values: Values::Float(fresh.iter().map(|f| layout::input_sample(seq(f), &f.step())).collect()),
        offsets,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_use_the_shortest_length_xdf_allows() {
        let mut out = Vec::new();
        write_varlen(&mut out, 200);
        write_varlen(&mut out, 70_000);
        assert_eq!(out, [1, 200, 4, 0x70, 0x11, 0x01, 0x00]);
    }

    #[test]
    fn text_in_headers_is_escaped() {
        let text = String::from_utf8(xml(&[Element::leaf("name", "a<b & \"c\"")])).unwrap();
        assert!(text.contains("<name>a&lt;b &amp; &quot;c&quot;</name>"), "{text}");
    }
}
