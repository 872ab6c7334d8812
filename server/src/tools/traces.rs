//! `eval --traces`: does the avatar go where the fingers say? Replays touch traces
//! (`docs/touch-trace.md`) through TouchWalker-UI (the client core's mapping) and the server's own
//! runtime, lockstep at the model's rate, and measures the avatar against what the fingers imply
//! (no ground truth): direction error and speed ratio against the velocity the planted fingers
//! slide at, FCPE and foot sliding against the fingers' stance positions, creep while the fingers
//! rest and after they lift, and frames to follow a change of the asked velocity.
//!
//! A trace is cut into segments by what the fingers do: moving (a finger slides, or a short
//! flight between strides), resting (both down, still) and lifted (no finger for longer than a
//! running flight, [`LIFTED_STEPS`]); a moving stretch splits where the asked velocity changes.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use glam::{Vec2, Vec3};
use serde::Serialize;
use touchwalker_client::ui::TouchWalkerUi;
use touchwalker_motion::AvatarFrame;
use touchwalker_motion::contact::foot_point;
use touchwalker_motion::touch_trace::TouchTrace;

use super::plot::{Series, line_plot, xy_plot};
use crate::runtime::{Engine, MotionState, StepInput};

/// No finger down for this many steps (0.27 s at 30 fps; a running flight lasts about 0.1 s)
/// counts as a lifted hand.
pub const LIFTED_STEPS: usize = 8;
/// Below this asked speed (m/s) two planted fingers are resting.
const REST_SPEED_M_PER_S: f32 = 0.05;
/// Steps a moving segment needs before its steady part starts (1 s at 30 fps), and a resting or
/// lifted one before its creep is measured (0.5 s resting, 1 s lifted).
const SETTLE_MOVE_STEPS: usize = 30;
const SETTLE_REST_STEPS: usize = 15;
const SETTLE_LIFTED_STEPS: usize = 30;
/// A moving segment splits where the asked velocity leaves its mean by more than this
/// (m/s, or this share of the mean speed if larger) for [`CHANGE_STEPS`] steps.
const CHANGE_M_PER_S: f32 = 0.2;
const CHANGE_SHARE: f32 = 0.25;
const CHANGE_STEPS: usize = 5;
/// Moving segments shorter than this (steps) are transitions (see [`merge_transitions`]).
const MIN_SEGMENT_STEPS: usize = 10;
/// Centred window (steps) of the asked-velocity smoothing and of the avatar velocity used for
/// frames-to-follow (it takes the stride's sway out).
const SMOOTH_STEPS: usize = 9;
const FOLLOW_WINDOW_STEPS: usize = 11;

/// What the fingers do in a segment.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SegmentKind {
    /// A finger slides (with short flights between strides).
    Moving,
    /// Both fingers down and still.
    Resting,
    /// No finger down.
    Lifted,
}

/// One segment's figures. Velocities are in the avatar's own frame (x = left, z = front, m/s).
#[derive(Clone, Debug, Serialize)]
#[allow(missing_docs)] // fields named for what they hold go undocumented
pub struct SegmentResult {
    pub kind: SegmentKind,
    pub start_s: f32,
    pub end_s: f32,
    /// The velocity the planted fingers imply (zero resting or lifted).
    pub asked_m_per_s: [f32; 2],
    /// The avatar's mean velocity over the steady part (after settling).
    pub avatar_m_per_s: Option<[f32; 2]>,
    /// Moving: angle between the avatar's and the asked velocity (degrees).
    pub direction_error_deg: Option<f32>,
    /// Moving: avatar speed over asked speed.
    pub speed_ratio: Option<f32>,
    /// Resting or lifted: the avatar's net speed over the steady part (cm/s).
    pub creep_cm_per_s: Option<f32>,
    /// Frames from the segment's start until the avatar covers 90 % of the change from the
    /// previous segment's velocity; `None` if not reached in the segment (or no change).
    pub follow_frames: Option<usize>,
    /// True if there was a change to follow (so `follow_frames: None` means not reached).
    pub follow_asked: bool,
}

/// One trace's figures.
#[derive(Clone, Debug, Serialize)]
#[allow(missing_docs)] // fields named for what they hold go undocumented
pub struct TraceResult {
    pub name: String,
    pub frames: usize,
    pub refused_steps: usize,
    /// Generated foot point at t+1 vs the finger's stance position, in {t} (cm; mean per planted
    /// finger-frame).
    pub fcpe_cm: f32,
    /// Horizontal motion of the generated foot point while its finger stays planted (cm/frame).
    pub fs_cm: f32,
    /// The avatar's heading change over the trace (degrees; the traces ask for none).
    pub heading_drift_deg: f32,
    pub segments: Vec<SegmentResult>,
}

/// The issue's targets, checked over every trace's segments.
#[derive(Clone, Debug, Serialize)]
#[allow(missing_docs)] // fields named for what they hold go undocumented
pub struct Targets {
    /// Walking segments asked 0.55–1.55 m/s: worst direction error (deg), speed ratio range.
    pub walk_max_direction_error_deg: f32,
    pub walk_speed_ratio_range: [f32; 2],
    /// Running segments asked 2.0 m/s or more.
    pub run_max_direction_error_deg: f32,
    pub run_speed_ratio_range: [f32; 2],
    /// Worst creep resting, and after a lift (cm/s).
    pub rest_max_creep_cm_per_s: f32,
    pub lifted_max_creep_cm_per_s: f32,
    /// Direction ≤ 10°, speed within ±20 %, creep ≤ 2 cm/s.
    pub walk_met: bool,
    pub run_met: bool,
    pub creep_met: bool,
}

/// The whole trace evaluation.
#[derive(Clone, Debug, Serialize)]
#[allow(missing_docs)] // fields named for what they hold go undocumented
pub struct TraceReport {
    pub model: String,
    /// Runtime settings: smoothing and the correction switches.
    pub runtime: String,
    pub traces: Vec<TraceResult>,
    /// Pooled over all traces: mean direction error and speed ratio of the moving segments,
    /// FCPE, FS, and frames to follow (median, worst, not reached).
    pub overall_direction_error_deg: f32,
    pub overall_speed_ratio: f32,
    pub overall_fcpe_cm: f32,
    pub overall_fs_cm: f32,
    pub follow_frames_median: Option<usize>,
    pub follow_frames_max: Option<usize>,
    pub follow_not_reached: usize,
    pub follow_changes: usize,
    pub targets: Targets,
}

/// What one step of a trace did.
#[derive(Clone, Debug)]
struct StepRecord {
    /// The touch id and avatar-local position of each foot's finger.
    fingers: [Option<(u32, Vec2)>; 2],
    before: AvatarFrame,
    after: AvatarFrame,
    feet_before_m: [Vec3; 2],
    feet_after_m: [Vec3; 2],
    refused: bool,
}

impl StepRecord {
    /// The avatar's velocity over this step, in its frame {t} (m/s).
    fn avatar_velocity(&self, fps: f32) -> Vec2 {
        let d = self.after.origin_m - self.before.origin_m;
        let local = self.before.local_from_world_vector(Vec3::new(d.x, 0.0, d.y));
        Vec2::new(local.x, local.z) * fps
    }
}

/// The `.jsonl` traces under `inputs` (files or directories), sorted.
pub fn collect_traces(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for input in inputs {
        if input.is_dir() {
            let entries = std::fs::read_dir(input).with_context(|| format!("cannot read {}", input.display()))?;
            for entry in entries {
                let path = entry?.path();
                if path.extension().is_some_and(|e| e == "jsonl") {
                    files.push(path);
                }
            }
        } else if input.is_file() {
            files.push(input.clone());
        } else {
            bail!("{}: no such trace file or directory", input.display());
        }
    }
    files.sort();
    if files.is_empty() {
        bail!(
            "no .jsonl touch traces under {}",
            inputs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        );
    }
    Ok(files)
}

/// Replays every trace (all at once, one batched step per frame) and measures them.
pub fn evaluate_traces(
    engine: &mut Engine,
    files: &[PathBuf],
    plots: Option<&Path>,
    runtime: &str,
) -> Result<TraceReport> {
    let mut traces = Vec::new();
    for path in files {
        let trace = TouchTrace::from_path(path).map_err(|e| anyhow::anyhow!("{e}"))?;
        if trace.frames.is_empty() {
            bail!("{}: the trace has no snapshots", path.display());
        }
        let name = path.file_stem().map_or_else(|| path.display().to_string(), |s| s.to_string_lossy().into_owned());
        traces.push((name, trace));
    }
    let fps = engine.model.fps;
    let roles = engine.model.roles;
    let steps: Vec<usize> = traces.iter().map(|(_, t)| (t.duration_secs() * f64::from(fps)).floor() as usize).collect();
    let mut uis: Vec<TouchWalkerUi> = traces.iter().map(|(_, t)| TouchWalkerUi::new(t.region())).collect();
    let mut states: Vec<MotionState> = traces.iter().map(|_| engine.new_state(AvatarFrame::IDENTITY)).collect();
    let mut records: Vec<Vec<StepRecord>> = traces.iter().map(|_| Vec::new()).collect();
    let feet_of = |state: &MotionState| {
        let p = &state.current().joint_positions_m;
        [0, 1].map(|s| foot_point(p[roles.feet[s]], p[roles.toes[s]]))
    };
    let longest = steps.iter().copied().max().unwrap_or(0);
    let progress = indicatif::ProgressBar::new(longest as u64);
    progress.set_message(format!("replaying {} traces", traces.len()));
    for n in 0..longest {
        progress.set_position(n as u64);
        let active: Vec<usize> = (0..traces.len()).filter(|&i| n < steps[i]).collect();
        let mut inputs = Vec::with_capacity(active.len());
        let mut fingers = Vec::with_capacity(active.len());
        for &i in &active {
            let trace = &traces[i].1;
            let start = trace.frames[0].time_secs;
            let frame = trace.sample(start + n as f64 / f64::from(fps)).cloned().unwrap_or_default();
            uis[i].apply_frame(&frame);
            let input = uis[i].input();
            inputs.push(StepInput { feet: input.feet, turn_rad: input.turn_rad, ..StepInput::default() });
            let touches = uis[i].foot_touches();
            fingers.push([0, 1].map(|s| touches[s].map(|t| t.id).zip(input.feet[s])));
        }
        let before: Vec<(AvatarFrame, [Vec3; 2])> =
            active.iter().map(|&i| (states[i].current().avatar, feet_of(&states[i]))).collect();
        let mut refs: Vec<&mut MotionState> =
            states.iter_mut().enumerate().filter(|(i, _)| n < steps[*i]).map(|(_, s)| s).collect();
        let (results, _) = engine.step(&mut refs, &inputs);
        drop(refs);
        for (k, &i) in active.iter().enumerate() {
            records[i].push(StepRecord {
                fingers: fingers[k],
                before: before[k].0,
                after: states[i].current().avatar,
                feet_before_m: before[k].1,
                feet_after_m: feet_of(&states[i]),
                refused: results[k].is_err(),
            });
        }
    }
    progress.finish_and_clear();
    let results: Vec<TraceResult> =
        traces.iter().zip(&records).map(|((name, _), steps)| measure_trace(name, steps, fps)).collect();
    if let Some(dir) = plots {
        write_plots(dir, &traces, &records, &results, fps)?;
    }
    Ok(report(engine.model.name.clone(), runtime.to_owned(), results))
}

/// The velocity the planted fingers imply at each step (avatar frame, m/s): minus the mean slide
/// of every finger that stayed down since the last step.
fn asked_velocities(steps: &[StepRecord], fps: f32) -> Vec<Option<Vec2>> {
    (0..steps.len())
        .map(|n| {
            let previous = n.checked_sub(1).map(|p| &steps[p])?;
            let slides: Vec<Vec2> = (0..2)
                .filter_map(|s| match (previous.fingers[s], steps[n].fingers[s]) {
                    (Some((a, p)), Some((b, q))) if a == b => Some(-(q - p) * fps),
                    _ => None,
                })
                .collect();
            (!slides.is_empty()).then(|| slides.iter().copied().sum::<Vec2>() / slides.len() as f32)
        })
        .collect()
}

/// Mean of the `Some` values in `values[from..to]`.
fn mean_some(values: &[Option<Vec2>]) -> Option<Vec2> {
    let some: Vec<Vec2> = values.iter().flatten().copied().collect();
    (!some.is_empty()).then(|| some.iter().copied().sum::<Vec2>() / some.len() as f32)
}

/// Cuts a trace into segments: (kind, first step, end step exclusive).
fn segments(steps: &[StepRecord], asked: &[Option<Vec2>]) -> Vec<(SegmentKind, usize, usize)> {
    let n = steps.len();
    let none_down: Vec<bool> = steps.iter().map(|s| s.fingers.iter().all(Option::is_none)).collect();
    let mut kinds = vec![SegmentKind::Moving; n];
    let mut i = 0;
    while i < n {
        if none_down[i] {
            let run_end = (i..n).find(|&j| !none_down[j]).unwrap_or(n);
            if run_end - i >= LIFTED_STEPS {
                kinds[i..run_end].fill(SegmentKind::Lifted);
            }
            i = run_end;
        } else {
            i += 1;
        }
    }
    let half = SMOOTH_STEPS / 2;
    let smoothed: Vec<Option<Vec2>> =
        (0..n).map(|i| mean_some(&asked[i.saturating_sub(half)..(i + half + 1).min(n)])).collect();
    for i in 0..n {
        let both = steps[i].fingers.iter().all(Option::is_some);
        if kinds[i] == SegmentKind::Moving && both && smoothed[i].is_none_or(|v| v.length() < REST_SPEED_M_PER_S) {
            kinds[i] = SegmentKind::Resting;
        }
    }
    // A resting blip shorter than a change is part of the walk around it.
    let mut i = 0;
    while i < n {
        let run_end = (i..n).find(|&j| kinds[j] != kinds[i]).unwrap_or(n);
        if kinds[i] == SegmentKind::Resting && run_end - i < CHANGE_STEPS {
            kinds[i..run_end].fill(SegmentKind::Moving);
        }
        i = run_end;
    }
    let mut out: Vec<(SegmentKind, usize, usize)> = Vec::new();
    let mut i = 0;
    while i < n {
        let run_end = (i..n).find(|&j| kinds[j] != kinds[i]).unwrap_or(n);
        if kinds[i] != SegmentKind::Moving {
            out.push((kinds[i], i, run_end));
            i = run_end;
            continue;
        }
        // Split a moving run where the asked velocity changes.
        let mut start = i;
        let (mut sum, mut count) = (Vec2::ZERO, 0usize);
        let mut deviating = 0usize;
        let mut j = i;
        while j < run_end {
            if let Some(v) = asked[j] {
                let mean = if count > 0 { sum / count as f32 } else { v };
                let limit = CHANGE_M_PER_S.max(CHANGE_SHARE * mean.length());
                if count >= CHANGE_STEPS && (v - mean).length() > limit {
                    deviating += 1;
                    if deviating == CHANGE_STEPS {
                        let cut = j + 1 - CHANGE_STEPS;
                        out.push((SegmentKind::Moving, start, cut));
                        start = cut;
                        (sum, count, deviating) = (Vec2::ZERO, 0, 0);
                        j = cut;
                        continue;
                    }
                } else {
                    deviating = 0;
                    sum += v;
                    count += 1;
                }
            }
            j += 1;
        }
        out.push((SegmentKind::Moving, start, run_end));
        i = run_end;
    }
    merge_transitions(out)
}

/// A moving segment shorter than [`MIN_SEGMENT_STEPS`] is the smoothing's view of a change, not
/// a velocity of its own: it joins the moving segment after it (or else the one before).
fn merge_transitions(cut: Vec<(SegmentKind, usize, usize)>) -> Vec<(SegmentKind, usize, usize)> {
    let mut out: Vec<(SegmentKind, usize, usize)> = Vec::new();
    let mut pending: Option<usize> = None;
    for (k, (kind, start, end)) in cut.iter().copied().enumerate() {
        let start = pending.take().unwrap_or(start);
        let short = kind == SegmentKind::Moving && end - start < MIN_SEGMENT_STEPS;
        let next_moving = cut.get(k + 1).is_some_and(|c| c.0 == SegmentKind::Moving);
        if short && next_moving {
            pending = Some(start);
        } else if short && out.last().is_some_and(|l| l.0 == SegmentKind::Moving) {
            if let Some(last) = out.last_mut() {
                last.2 = end;
            }
        } else {
            out.push((kind, start, end));
        }
    }
    out
}

fn angle_deg(a: Vec2, b: Vec2) -> f32 {
    let cos = a.dot(b) / (a.length() * b.length()).max(1e-9);
    cos.clamp(-1.0, 1.0).acos().to_degrees()
}

/// One trace's figures from its steps.
fn measure_trace(name: &str, steps: &[StepRecord], fps: f32) -> TraceResult {
    let asked = asked_velocities(steps, fps);
    let avatar: Vec<Vec2> = steps.iter().map(|s| s.avatar_velocity(fps)).collect();
    let n = steps.len();
    let mut results: Vec<SegmentResult> = Vec::new();
    let mut previous_asked: Option<Vec2> = None;
    for (kind, start, end) in segments(steps, &asked) {
        let asked_v = match kind {
            SegmentKind::Moving => mean_some(&asked[start..end]).unwrap_or(Vec2::ZERO),
            _ => Vec2::ZERO,
        };
        let settle = match kind {
            SegmentKind::Moving => SETTLE_MOVE_STEPS,
            SegmentKind::Resting => SETTLE_REST_STEPS,
            SegmentKind::Lifted => SETTLE_LIFTED_STEPS,
        };
        let steady = (start + settle < end)
            .then(|| avatar[start + settle..end].iter().copied().sum::<Vec2>() / (end - start - settle) as f32);
        let steady = steady.filter(|_| end - start - settle >= 10);
        let moving = kind == SegmentKind::Moving && asked_v.length() > 0.1;
        let (direction_error_deg, speed_ratio, creep) = match (steady, moving) {
            (Some(v), true) => (Some(angle_deg(v, asked_v)), Some(v.length() / asked_v.length()), None),
            (Some(v), false) if kind != SegmentKind::Moving => (None, None, Some(v.length() * 100.0)),
            _ => (None, None, None),
        };
        let (mut follow_frames, mut follow_asked) = (None, false);
        if let Some(a) = previous_asked {
            let change = asked_v - a;
            if change.length() >= 0.2 {
                follow_asked = true;
                let half = FOLLOW_WINDOW_STEPS / 2;
                follow_frames = (start..end).find(|&f| {
                    let window = &avatar[f.saturating_sub(half)..(f + half + 1).min(n)];
                    let mean = window.iter().copied().sum::<Vec2>() / window.len() as f32;
                    (mean - a).dot(change) >= 0.9 * change.length_squared()
                });
                follow_frames = follow_frames.map(|f| f - start);
            }
        }
        previous_asked = Some(asked_v);
        results.push(SegmentResult {
            kind,
            start_s: start as f32 / fps,
            end_s: end as f32 / fps,
            asked_m_per_s: asked_v.to_array(),
            avatar_m_per_s: steady.map(|v| v.to_array()),
            direction_error_deg,
            speed_ratio,
            creep_cm_per_s: creep,
            follow_frames,
            follow_asked,
        });
    }
    let (mut fcpe_sum, mut fcpe_count, mut fs_sum, mut fs_count) = (0.0f32, 0usize, 0.0f32, 0usize);
    for (i, step) in steps.iter().enumerate() {
        for s in 0..2 {
            let Some((id, p)) = step.fingers[s] else { continue };
            let generated = step.before.local_from_world_point(step.feet_after_m[s]);
            fcpe_sum += Vec2::new(generated.x, generated.z).distance(p) * 100.0;
            fcpe_count += 1;
            if i > 0 && steps[i - 1].fingers[s].is_some_and(|(before, _)| before == id) {
                let d = step.feet_after_m[s] - step.feet_before_m[s];
                fs_sum += Vec2::new(d.x, d.z).length() * 100.0;
                fs_count += 1;
            }
        }
    }
    let heading_drift_deg = match (steps.first(), steps.last()) {
        (Some(a), Some(b)) => {
            touchwalker_motion::rotation::wrap_angle(b.after.heading_rad - a.before.heading_rad).to_degrees()
        }
        _ => 0.0,
    };
    TraceResult {
        name: name.to_owned(),
        frames: n,
        refused_steps: steps.iter().filter(|s| s.refused).count(),
        fcpe_cm: fcpe_sum / fcpe_count.max(1) as f32,
        fs_cm: fs_sum / fs_count.max(1) as f32,
        heading_drift_deg,
        segments: results,
    }
}

/// Pools the traces and checks the targets.
fn report(model: String, runtime: String, traces: Vec<TraceResult>) -> TraceReport {
    let segments: Vec<&SegmentResult> = traces.iter().flat_map(|t| &t.segments).collect();
    let moving: Vec<&SegmentResult> = segments.iter().copied().filter(|s| s.speed_ratio.is_some()).collect();
    let mean =
        |values: &[f32]| if values.is_empty() { f32::NAN } else { values.iter().sum::<f32>() / values.len() as f32 };
    let speed = |s: &SegmentResult| Vec2::from(s.asked_m_per_s).length();
    let range = |pick: &dyn Fn(&SegmentResult) -> bool| {
        let chosen: Vec<&SegmentResult> = moving.iter().copied().filter(|s| pick(s)).collect();
        let dir = chosen.iter().filter_map(|s| s.direction_error_deg).fold(f32::NAN, f32::max);
        let ratios: Vec<f32> = chosen.iter().filter_map(|s| s.speed_ratio).collect();
        let lo = ratios.iter().copied().fold(f32::NAN, f32::min);
        let hi = ratios.iter().copied().fold(f32::NAN, f32::max);
        (dir, [lo, hi])
    };
    let (walk_dir, walk_ratio) = range(&|s| (0.55..=1.55).contains(&speed(s)));
    let (run_dir, run_ratio) = range(&|s| speed(s) >= 2.0);
    let creep = |kind: SegmentKind| {
        segments.iter().filter(|s| s.kind == kind).filter_map(|s| s.creep_cm_per_s).fold(f32::NAN, f32::max)
    };
    let (rest_creep, lifted_creep) = (creep(SegmentKind::Resting), creep(SegmentKind::Lifted));
    let within = |dir: f32, ratio: [f32; 2]| dir <= 10.0 && ratio[0] >= 0.8 && ratio[1] <= 1.2;
    let mut follow: Vec<usize> = segments.iter().filter_map(|s| s.follow_frames).collect();
    follow.sort_unstable();
    let weighted = |pick: fn(&TraceResult) -> f32| {
        let frames: usize = traces.iter().map(|t| t.frames).sum();
        traces.iter().map(|t| pick(t) * t.frames as f32).sum::<f32>() / frames.max(1) as f32
    };
    TraceReport {
        model,
        runtime,
        overall_direction_error_deg: mean(&moving.iter().filter_map(|s| s.direction_error_deg).collect::<Vec<_>>()),
        overall_speed_ratio: mean(&moving.iter().filter_map(|s| s.speed_ratio).collect::<Vec<_>>()),
        overall_fcpe_cm: weighted(|t| t.fcpe_cm),
        overall_fs_cm: weighted(|t| t.fs_cm),
        follow_frames_median: follow.get(follow.len() / 2).copied(),
        follow_frames_max: follow.last().copied(),
        follow_not_reached: segments.iter().filter(|s| s.follow_asked && s.follow_frames.is_none()).count(),
        follow_changes: segments.iter().filter(|s| s.follow_asked).count(),
        targets: Targets {
            walk_max_direction_error_deg: walk_dir,
            walk_speed_ratio_range: walk_ratio,
            run_max_direction_error_deg: run_dir,
            run_speed_ratio_range: run_ratio,
            rest_max_creep_cm_per_s: rest_creep,
            lifted_max_creep_cm_per_s: lifted_creep,
            walk_met: within(walk_dir, walk_ratio),
            run_met: within(run_dir, run_ratio),
            creep_met: rest_creep <= 2.0 && lifted_creep <= 2.0,
        },
        traces,
    }
}

fn show(value: Option<f32>, decimals: usize) -> String {
    value.map_or_else(|| "-".to_owned(), |v| format!("{v:.decimals$}"))
}

impl TraceReport {
    /// The table people read: one row per trace, then the pooled figures and the targets.
    pub fn table(&self) -> String {
        let mut out = format!(
            "{:<22} {:>6} {:>7} {:>9} {:>7} {:>7} {:>8} {:>8} {:>8} {:>9}\n",
            "trace",
            "frames",
            "asked",
            "dir err°",
            "speed",
            "FCPE cm",
            "FS cm/f",
            "rest cm/s",
            "lift cm/s",
            "follow fr"
        );
        for t in &self.traces {
            let moving: Vec<&SegmentResult> = t.segments.iter().filter(|s| s.speed_ratio.is_some()).collect();
            let avg = |pick: fn(&SegmentResult) -> Option<f32>| {
                let v: Vec<f32> = moving.iter().filter_map(|s| pick(s)).collect();
                (!v.is_empty()).then(|| v.iter().sum::<f32>() / v.len() as f32)
            };
            let asked = moving
                .iter()
                .map(|s| Vec2::from(s.asked_m_per_s).length())
                .fold(None, |m: Option<f32>, v| Some(m.map_or(v, |m| m.max(v))));
            let worst = |kind: SegmentKind| {
                t.segments
                    .iter()
                    .filter(|s| s.kind == kind)
                    .filter_map(|s| s.creep_cm_per_s)
                    .fold(None, |m: Option<f32>, v| Some(m.map_or(v, |m| m.max(v))))
            };
            let follow: Vec<String> = t
                .segments
                .iter()
                .filter(|s| s.follow_asked)
                .map(|s| s.follow_frames.map_or_else(|| "–".to_owned(), |f| f.to_string()))
                .collect();
            out += &format!(
                "{:<22} {:>6} {:>7} {:>9} {:>7} {:>7.2} {:>8.2} {:>8} {:>8} {:>9}\n",
                t.name,
                t.frames,
                show(asked, 2),
                show(avg(|s| s.direction_error_deg), 1),
                show(avg(|s| s.speed_ratio), 2),
                t.fcpe_cm,
                t.fs_cm,
                show(worst(SegmentKind::Resting), 1),
                show(worst(SegmentKind::Lifted), 1),
                if follow.is_empty() { "-".to_owned() } else { follow.join(",") },
            );
        }
        out += &format!(
            "overall: direction error {:.1}° (mean of moving segments), speed ratio {:.2}, FCPE {:.2} cm, FS {:.2} cm/frame, follow median {} max {} frames ({} of {} changes not reached)\n",
            self.overall_direction_error_deg,
            self.overall_speed_ratio,
            self.overall_fcpe_cm,
            self.overall_fs_cm,
            self.follow_frames_median.map_or("-".into(), |f| f.to_string()),
            self.follow_frames_max.map_or("-".into(), |f| f.to_string()),
            self.follow_not_reached,
            self.follow_changes,
        );
        let t = &self.targets;
        let met = |ok: bool| if ok { "met" } else { "NOT met" };
        out += &format!(
            "targets: walk 0.6-1.5 m/s: worst direction {:.1}°, speed ratio {:.2}-{:.2} ({}); run >= 2 m/s: worst direction {:.1}°, speed ratio {:.2}-{:.2} ({}); creep resting {:.1} cm/s, after a lift {:.1} cm/s ({})\n",
            t.walk_max_direction_error_deg,
            t.walk_speed_ratio_range[0],
            t.walk_speed_ratio_range[1],
            met(t.walk_met),
            t.run_max_direction_error_deg,
            t.run_speed_ratio_range[0],
            t.run_speed_ratio_range[1],
            met(t.run_met),
            t.rest_max_creep_cm_per_s,
            t.lifted_max_creep_cm_per_s,
            met(t.creep_met),
        );
        out
    }
}

/// Per trace a top-down path (avatar vs where the asked velocity leads) and a speed timeline; for
/// the set, the asked vs achieved velocity of every moving segment in the avatar's frame.
fn write_plots(
    dir: &Path,
    traces: &[(String, TouchTrace)],
    records: &[Vec<StepRecord>],
    results: &[TraceResult],
    fps: f32,
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for ((name, _), steps) in traces.iter().zip(records) {
        let asked = asked_velocities(steps, fps);
        // The asked path: the asked velocity (held through flights) turned by the avatar's heading.
        let mut held = Vec2::ZERO;
        let mut at = steps.first().map_or(Vec2::ZERO, |s| s.before.origin_m);
        let mut asked_path = vec![(at.x, at.y)];
        let mut lifted_run = 0usize;
        for (step, v) in steps.iter().zip(&asked) {
            lifted_run = if step.fingers.iter().all(Option::is_none) { lifted_run + 1 } else { 0 };
            let both_still =
                step.fingers.iter().all(Option::is_some) && v.is_some_and(|v| v.length() < REST_SPEED_M_PER_S);
            if let Some(v) = v {
                held = *v;
            }
            if lifted_run >= LIFTED_STEPS || both_still {
                held = Vec2::ZERO;
            }
            let w = step.before.world_from_local_ground(held / fps) - step.before.origin_m;
            at += w;
            asked_path.push((at.x, at.y));
        }
        let avatar_path: Vec<(f32, f32)> = steps.iter().map(|s| (s.after.origin_m.x, s.after.origin_m.y)).collect();
        // Seen from above with the start facing up: world x to the left is the plot's -x.
        let flip = |p: &[(f32, f32)]| p.iter().map(|&(x, z)| (-x, z)).collect::<Vec<_>>();
        let series = [
            Series { label: "asked (fingers)", colour: "#999999", points: flip(&asked_path), dots: false },
            Series { label: "avatar", colour: "#d62728", points: flip(&avatar_path), dots: false },
        ];
        std::fs::write(
            dir.join(format!("{name}.path.svg")),
            xy_plot(&format!("{name}: path, top-down"), "right (m)", "forward (m)", &series),
        )?;
        let half = FOLLOW_WINDOW_STEPS / 2;
        let n = steps.len();
        let avatar_speed: Vec<(f32, f32)> = (0..n)
            .map(|i| {
                let window = &steps[i.saturating_sub(half)..(i + half + 1).min(n)];
                let v = window.iter().map(|s| s.avatar_velocity(fps)).sum::<Vec2>() / window.len() as f32;
                (i as f32 / fps, v.length())
            })
            .collect();
        let asked_speed: Vec<(f32, f32)> =
            asked.iter().enumerate().filter_map(|(i, v)| v.map(|v| (i as f32 / fps, v.length()))).collect();
        let series = [
            Series { label: "asked (planted fingers)", colour: "#999999", points: asked_speed, dots: true },
            Series { label: "avatar (11-frame mean)", colour: "#d62728", points: avatar_speed, dots: false },
        ];
        std::fs::write(
            dir.join(format!("{name}.speed.svg")),
            line_plot(&format!("{name}: speed"), "time (s)", "speed (m/s)", &series),
        )?;
    }
    let (mut asked, mut achieved) = (Vec::new(), Vec::new());
    for segment in results.iter().flat_map(|t| &t.segments) {
        if let (Some(v), true) = (segment.avatar_m_per_s, segment.speed_ratio.is_some()) {
            // Avatar frame seen from above, facing up: its left (+x) is the plot's -x.
            asked.push((-segment.asked_m_per_s[0], segment.asked_m_per_s[1]));
            achieved.push((-v[0], v[1]));
        }
    }
    let series = [
        Series { label: "asked", colour: "#999999", points: asked, dots: true },
        Series { label: "avatar", colour: "#d62728", points: achieved, dots: true },
    ];
    std::fs::write(
        dir.join("velocities.svg"),
        xy_plot(
            "asked vs avatar velocity per moving segment (avatar frame, facing up)",
            "right (m/s)",
            "forward (m/s)",
            &series,
        ),
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(fingers: [Option<(u32, Vec2)>; 2], origin_z: f32) -> StepRecord {
        let frame = |z: f32| AvatarFrame { origin_m: Vec2::new(0.0, z), heading_rad: 0.0 };
        StepRecord {
            fingers,
            before: frame(origin_z),
            after: frame(origin_z + 0.03),
            feet_before_m: [Vec3::ZERO; 2],
            feet_after_m: [Vec3::ZERO; 2],
            refused: false,
        }
    }

    #[test]
    fn planted_fingers_imply_the_velocity_they_slide_against() {
        // One finger slides backwards 3 cm a frame at 30 fps: the body is asked 0.9 m/s forward.
        let steps: Vec<StepRecord> =
            (0..4).map(|i| step([Some((1, Vec2::new(0.1, 0.3 - 0.03 * i as f32))), None], 0.0)).collect();
        let asked = asked_velocities(&steps, 30.0);
        assert_eq!(asked[0], None, "no slide before the second frame");
        assert!(asked[3].is_some_and(|v| (v - Vec2::new(0.0, 0.9)).length() < 1e-4), "{asked:?}");
        // A new touch id is a new landing, not a slide.
        let relanded = [steps[0].clone(), step([Some((2, Vec2::new(0.1, 0.0))), None], 0.0)];
        assert_eq!(asked_velocities(&relanded, 30.0)[1], None);
    }

    #[test]
    fn segments_split_at_rest_lift_and_a_change_of_velocity() {
        let mut steps = Vec::new();
        let mut z = 0.3;
        for _ in 0..40 {
            steps.push(step([Some((1, Vec2::new(0.1, z))), None], 0.0));
            z -= 0.03; // 0.9 m/s forward
        }
        for i in 0..40 {
            steps.push(step([Some((2, Vec2::new(0.1 - 0.03 * i as f32, 0.0))), None], 0.0)); // the finger slides right: 0.9 m/s left
        }
        for _ in 0..20 {
            steps.push(step([Some((3, Vec2::new(0.1, 0.0))), Some((4, Vec2::new(-0.1, 0.0)))], 0.0));
        }
        for _ in 0..20 {
            steps.push(step([None, None], 0.0));
        }
        let asked = asked_velocities(&steps, 30.0);
        let cut = segments(&steps, &asked);
        let kinds: Vec<SegmentKind> = cut.iter().map(|c| c.0).collect();
        assert_eq!(
            kinds,
            [SegmentKind::Moving, SegmentKind::Moving, SegmentKind::Resting, SegmentKind::Lifted],
            "{cut:?}"
        );
        assert!((38..=44).contains(&cut[1].1), "the change is found near step 40: {cut:?}");
        assert_eq!(cut[3], (SegmentKind::Lifted, 100, 120));
    }

    #[test]
    fn a_body_moving_as_asked_has_no_error_and_one_that_creeps_is_measured() {
        // Asked 0.9 m/s forward; the body moves 3 cm a frame forward: ratio 1, direction 0.
        let steps: Vec<StepRecord> =
            (0..60).map(|i| step([Some((1, Vec2::new(0.1, 0.3 - 0.03 * i as f32))), None], 0.03 * i as f32)).collect();
        let result = measure_trace("t", &steps, 30.0);
        let s = &result.segments[0];
        assert!(s.direction_error_deg.is_some_and(|d| d < 0.5), "{s:?}");
        assert!(s.speed_ratio.is_some_and(|r| (r - 1.0).abs() < 0.01), "{s:?}");
        // Both fingers still while the body goes on at 0.9 m/s: creep 90 cm/s.
        let resting: Vec<StepRecord> = (0..40)
            .map(|i| step([Some((1, Vec2::new(0.1, 0.0))), Some((2, Vec2::new(-0.1, 0.0)))], 0.03 * i as f32))
            .collect();
        let result = measure_trace("r", &resting, 30.0);
        assert_eq!(result.segments[0].kind, SegmentKind::Resting);
        assert!(result.segments[0].creep_cm_per_s.is_some_and(|c| (c - 90.0).abs() < 1.0), "{result:?}");
    }
}
