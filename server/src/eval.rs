//! `eval`: runs a model autoregressively on held-out clips through the server's own runtime and
//! reports the paper's metrics per clip, per content and overall (table, JSON, SVG plots).
//!
//! Each clip seeds the history with its first k+1 frames; every later frame is generated from the
//! model's own output, driven only by the clip's stance-foot positions (avatar-local in the clip's
//! frame {t}, as TouchWalker-UI would send them) and its heading changes.
//! With `teacher_forced`, every step starts from the clip's own history instead: the one-step
//! error, which shows how much of the autoregressive error is drift.
//! - FCPE: cm between a generated foot point and the input stance position, per foot per contact frame.
//! - FCTE: % of foot-frames whose generated contact state differs from the clip's.
//! - MPJPE: cm per joint, each pose in its own root (avatar) frame.
//! - FS: cm per frame that a generated foot moves horizontally while the clip's foot is planted.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use glam::Vec2;
use serde::Serialize;
use touchwalker_motion::clip::{Clip, content_of};
use touchwalker_motion::contact::foot_point;
use touchwalker_motion::features::{FrameState, K};
use touchwalker_motion::rotation::wrap_angle;
use touchwalker_motion::{SkeletonProfile, read_bvh_file};

use crate::dataset::collect_bvh_files;
use crate::plot::{Series, timeline, xy_plot};
use crate::runtime::{Engine, MotionState, StepInput};

/// The paper's full-model figures (FCPE cm, FCTE %, MPJPE cm, FS cm/frame).
pub const PAPER_FULL_MODEL: Metrics = Metrics {
    fcpe_cm: 7.04,
    fcte_pct: 24.42,
    mpjpe_cm: 17.47,
    fs_cm: 1.68,
    airborne_generated_pct: f32::NAN,
    airborne_input_pct: f32::NAN,
};

/// The four metrics.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Metrics {
    /// Foot contact position error (cm).
    pub fcpe_cm: f32,
    /// Foot contact timing error (%).
    pub fcte_pct: f32,
    /// Mean per-joint position error in the root frame (cm).
    pub mpjpe_cm: f32,
    /// Foot skating (cm per frame).
    pub fs_cm: f32,
    /// Frames with neither generated foot in contact (%): the airborne phases of running.
    pub airborne_generated_pct: f32,
    /// Frames with neither input foot in contact (%).
    pub airborne_input_pct: f32,
}

/// Sums behind the metrics, so groups add up frame-weighted.
#[derive(Clone, Copy, Debug, Default)]
struct Sums {
    contact_error_cm: f64,
    contact_frames: usize,
    timing_mismatches: usize,
    foot_frames: usize,
    joint_error_cm: f64,
    pose_frames: usize,
    skate_cm: f64,
    planted_frames: usize,
    airborne_generated: usize,
    airborne_input: usize,
}

impl Sums {
    fn add(&mut self, o: &Sums) {
        self.contact_error_cm += o.contact_error_cm;
        self.contact_frames += o.contact_frames;
        self.timing_mismatches += o.timing_mismatches;
        self.foot_frames += o.foot_frames;
        self.joint_error_cm += o.joint_error_cm;
        self.pose_frames += o.pose_frames;
        self.skate_cm += o.skate_cm;
        self.planted_frames += o.planted_frames;
        self.airborne_generated += o.airborne_generated;
        self.airborne_input += o.airborne_input;
    }

    fn metrics(&self) -> Metrics {
        let ratio = |a: f64, n: usize| if n == 0 { 0.0 } else { (a / n as f64) as f32 };
        Metrics {
            fcpe_cm: ratio(self.contact_error_cm, self.contact_frames),
            fcte_pct: 100.0 * ratio(self.timing_mismatches as f64, self.foot_frames),
            mpjpe_cm: ratio(self.joint_error_cm, self.pose_frames),
            fs_cm: ratio(self.skate_cm, self.planted_frames),
            airborne_generated_pct: 100.0 * ratio(self.airborne_generated as f64, self.pose_frames),
            airborne_input_pct: 100.0 * ratio(self.airborne_input as f64, self.pose_frames),
        }
    }
}

/// One clip's result.
#[derive(Clone, Debug, Serialize)]
pub struct ClipResult {
    /// Clip name.
    pub name: String,
    /// Content group (walk, run, turns, side steps, backwards, dash).
    pub content: String,
    /// Generated frames.
    pub frames: usize,
    /// Steps whose output the runtime refused.
    pub refused_steps: usize,
    /// Metrics.
    #[serde(flatten)]
    pub metrics: Metrics,
}

/// The whole evaluation.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    /// Model file.
    pub model: String,
    /// Smoothing weight used.
    pub smoothing_beta: f32,
    /// True if every step started from the clip's own history (one-step error, not autoregressive).
    pub teacher_forced: bool,
    /// Frame-weighted over all clips.
    pub overall: Metrics,
    /// Per content group.
    pub per_content: BTreeMap<String, Metrics>,
    /// Per clip.
    pub clips: Vec<ClipResult>,
    /// The paper's full-model figures, for comparison.
    pub paper_full_model: Metrics,
}

/// The paper's content groups for a Bandai content label.
pub fn content_group(content: &str) -> &'static str {
    match content {
        "walk" => "walk",
        "run" => "run",
        "walk-turn-left" | "walk-turn-right" => "turns",
        "walk-left" | "walk-right" => "side steps",
        "walk-back" => "backwards",
        "dash" => "dash",
        _ => "other",
    }
}

/// What TouchWalker-UI would send at frame t of a clip: the stance feet of t+1 in the clip's own
/// avatar frame {t}, and its heading change from t to t+1.
pub fn clip_input(clip: &Clip, t: usize) -> StepInput {
    let (now, next) = (&clip.frames[t], &clip.frames[t + 1]);
    StepInput {
        feet: next.feet.map(|f| f.map(|p| now.avatar.local_from_world_ground(p))),
        turn_rad: Some(wrap_angle(next.avatar.heading_rad - now.avatar.heading_rad)),
        frame_tick: None,
    }
}

struct ClipRun {
    clip: Clip,
    state: MotionState,
    sums: Sums,
    refused: usize,
    generated: Vec<FrameState>,
    generated_contacts: Vec<[bool; 2]>,
}

/// Evaluates `engine` on the BVH files (filtered to `only`, if given).
pub fn evaluate(
    engine: &mut Engine,
    inputs: &[PathBuf],
    profile: &str,
    only: Option<&[String]>,
    plots: Option<&Path>,
    teacher_forced: bool,
) -> Result<EvalReport> {
    let profile = SkeletonProfile::resolve(profile)?;
    let mut files = collect_bvh_files(inputs)?;
    if let Some(only) = only {
        files.retain(|f| f.file_name().and_then(|n| n.to_str()).is_some_and(|n| only.iter().any(|o| o == n)));
        if files.is_empty() {
            bail!("none of the given files is in the model's validation split");
        }
    }
    let roles = engine.model.roles;
    let mut runs = Vec::new();
    for path in &files {
        let bvh = read_bvh_file(path)?;
        let motion = profile.motion_from_bvh(&bvh)?;
        if motion.skeleton.names != engine.model.skeleton.names {
            bail!("{}: its joints differ from the model's skeleton", path.display());
        }
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("clip")
            .trim_end_matches(".gz")
            .trim_end_matches(".bvh")
            .to_owned();
        let clip = Clip::from_motion(&name, &motion, &engine.model.skeleton, roles, engine.model.contact);
        if clip.frames.len() < K + 2 {
            continue;
        }
        let state = engine.state_from_history(&clip.frames[..=K]);
        runs.push(ClipRun {
            clip,
            state,
            sums: Sums::default(),
            refused: 0,
            generated: Vec::new(),
            generated_contacts: Vec::new(),
        });
    }
    let longest = runs.iter().map(|r| r.clip.frames.len()).max().unwrap_or(0);
    let progress = indicatif::ProgressBar::new(longest as u64);
    progress.set_message(format!("generating {} clips", runs.len()));
    for t in K..longest.saturating_sub(1) {
        progress.set_position(t as u64);
        let active: Vec<usize> = (0..runs.len()).filter(|&i| t + 1 < runs[i].clip.frames.len()).collect();
        let inputs: Vec<StepInput> = active.iter().map(|&i| clip_input(&runs[i].clip, t)).collect();
        if teacher_forced {
            for &i in &active {
                runs[i].state = engine.state_from_history(&runs[i].clip.frames[t - K..=t]);
            }
        }
        let before: Vec<FrameState> = active.iter().map(|&i| runs[i].state.current().clone()).collect();
        let mut states: Vec<&mut MotionState> =
            runs.iter_mut().filter(|r| t + 1 < r.clip.frames.len()).map(|r| &mut r.state).collect();
        let (results, _) = engine.step(&mut states, &inputs);
        drop(states);
        for ((&i, result), (input, previous)) in active.iter().zip(results).zip(inputs.iter().zip(&before)) {
            let run = &mut runs[i];
            let pose = match result {
                Ok(p) => p,
                Err(_) => {
                    run.refused += 1;
                    engine.pose(&run.state)
                }
            };
            let generated = run.state.current().clone();
            let truth = &run.clip.frames[t + 1];
            let truth_now = &run.clip.frames[t];
            let points = |f: &FrameState| {
                [0, 1].map(|s| foot_point(f.joint_positions_m[roles.feet[s]], f.joint_positions_m[roles.toes[s]]))
            };
            let (gen_feet, gen_prev_feet) = (points(&generated), points(previous));
            for s in 0..2 {
                if let Some(target) = input.feet[s] {
                    let local = previous.avatar.local_from_world_point(gen_feet[s]);
                    run.sums.contact_error_cm += f64::from((Vec2::new(local.x, local.z) - target).length() * 100.0);
                    run.sums.contact_frames += 1;
                }
                run.sums.timing_mismatches += usize::from(pose.contacts[s] != truth.feet[s].is_some());
                run.sums.foot_frames += 1;
                if truth.feet[s].is_some() && truth_now.feet[s].is_some() {
                    let step = gen_feet[s] - gen_prev_feet[s];
                    run.sums.skate_cm += f64::from(Vec2::new(step.x, step.z).length() * 100.0);
                    run.sums.planted_frames += 1;
                }
            }
            let error: f32 = generated
                .joint_positions_m
                .iter()
                .zip(&truth.joint_positions_m)
                .map(|(g, r)| {
                    (generated.avatar.local_from_world_point(*g) - truth.avatar.local_from_world_point(*r)).length()
                })
                .sum::<f32>()
                / generated.joint_positions_m.len() as f32;
            run.sums.airborne_generated += usize::from(!pose.contacts[0] && !pose.contacts[1]);
            run.sums.airborne_input += usize::from(input.feet.iter().all(Option::is_none));
            run.sums.joint_error_cm += f64::from(error * 100.0);
            run.sums.pose_frames += 1;
            run.generated.push(generated);
            run.generated_contacts.push(pose.contacts);
        }
    }
    progress.finish_and_clear();

    let mut per_content_sums: BTreeMap<String, Sums> = BTreeMap::new();
    let mut overall = Sums::default();
    let mut clips = Vec::new();
    for run in &runs {
        let group = content_group(content_of(&run.clip.name)).to_owned();
        per_content_sums.entry(group.clone()).or_default().add(&run.sums);
        overall.add(&run.sums);
        clips.push(ClipResult {
            name: run.clip.name.clone(),
            content: group,
            frames: run.generated.len(),
            refused_steps: run.refused,
            metrics: run.sums.metrics(),
        });
        if let Some(dir) = plots {
            write_plots(dir, run, roles)?;
        }
    }
    Ok(EvalReport {
        model: engine.model.name.clone(),
        smoothing_beta: engine.options.smoothing_beta,
        teacher_forced,
        overall: overall.metrics(),
        per_content: per_content_sums.into_iter().map(|(k, v)| (k, v.metrics())).collect(),
        clips,
        paper_full_model: PAPER_FULL_MODEL,
    })
}

fn write_plots(dir: &Path, run: &ClipRun, roles: touchwalker_motion::profile::JointRoles) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let frames = &run.clip.frames;
    let mut series = Vec::new();
    for (s, side, colour, input_colour) in [
        (0, ("generated left foot", "input left contacts"), "#1f77b4", "#9ecae1"),
        (1, ("generated right foot", "input right contacts"), "#d62728", "#fcae91"),
    ] {
        let path = run
            .generated
            .iter()
            .map(|f| {
                let p = foot_point(f.joint_positions_m[roles.feet[s]], f.joint_positions_m[roles.toes[s]]);
                (p.x, -p.z)
            })
            .collect();
        // Where the input asked the generated avatar to put the foot, in world space.
        let asked = (K..frames.len() - 1)
            .zip(std::iter::once(&frames[K]).chain(run.generated.iter()))
            .filter_map(|(t, gen_now)| {
                let target = frames[t + 1].feet[s]?;
                let local = frames[t].avatar.local_from_world_ground(target);
                let w = gen_now.avatar.world_from_local_ground(local);
                Some((w.x, -w.y))
            })
            .collect();
        series.push(Series { label: side.0, colour, points: path, dots: false });
        series.push(Series { label: side.1, colour: input_colour, points: asked, dots: true });
    }
    let name = &run.clip.name;
    std::fs::write(
        dir.join(format!("{name}.feet.svg")),
        xy_plot(
            &format!("{name}: generated feet vs input contacts (top-down)"),
            "world x (m)",
            "world -z (m), seen from above",
            &series,
        ),
    )?;
    let truth = |s: usize| frames[K + 1..].iter().map(|f| f.feet[s].is_some()).collect::<Vec<_>>();
    let generated = |s: usize| run.generated_contacts.iter().map(|c| c[s]).collect::<Vec<_>>();
    let rows = [
        ("input left", "#9ecae1", truth(0)),
        ("generated left", "#1f77b4", generated(0)),
        ("input right", "#fcae91", truth(1)),
        ("generated right", "#d62728", generated(1)),
    ];
    std::fs::write(dir.join(format!("{name}.contacts.svg")), timeline(&format!("{name}: contact timeline"), &rows))?;
    Ok(())
}

impl EvalReport {
    /// The table people read.
    pub fn table(&self) -> String {
        let mut out = format!(
            "{:<14} {:>6} {:>7} {:>9} {:>8} {:>9} {:>10} {:>13}\n",
            "content", "clips", "frames", "FCPE cm", "FCTE %", "MPJPE cm", "FS cm/fr", "air % gen/in"
        );
        let row = |label: &str, clips: usize, frames: usize, m: &Metrics| {
            let air = if m.airborne_input_pct.is_nan() {
                "-".to_owned()
            } else {
                format!("{:.0}/{:.0}", m.airborne_generated_pct, m.airborne_input_pct)
            };
            format!(
                "{label:<14} {clips:>6} {frames:>7} {:>9.2} {:>8.2} {:>9.2} {:>10.2} {air:>13}\n",
                m.fcpe_cm, m.fcte_pct, m.mpjpe_cm, m.fs_cm
            )
        };
        for (content, m) in &self.per_content {
            let members: Vec<&ClipResult> = self.clips.iter().filter(|c| &c.content == content).collect();
            out += &row(content, members.len(), members.iter().map(|c| c.frames).sum(), m);
        }
        out += &row("overall", self.clips.len(), self.clips.iter().map(|c| c.frames).sum(), &self.overall);
        out += &row("paper (full)", 0, 0, &self.paper_full_model);
        let refused: usize = self.clips.iter().map(|c| c.refused_steps).sum();
        if refused > 0 {
            out += &format!("{refused} steps had their model output refused (state kept)\n");
        }
        out
    }
}
