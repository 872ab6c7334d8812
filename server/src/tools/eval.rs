//! `eval`: runs a model autoregressively on held-out clips through the server's own runtime and
//! reports the paper's metrics ([`touchwalker_motion::quality`]) per clip, per content and
//! overall (table, JSON, SVG plots), and records them in the model's sidecar.
//!
//! Each clip seeds the history with its first k+1 frames; every later frame is generated from the
//! model's own output, driven only by the clip's stance-foot positions (avatar-local in the clip's
//! frame {t}, as TouchWalker-UI would send them) and its heading changes ([`super::drive`]).
//! With `teacher_forced`, every step starts from the clip's own history instead: the one-step
//! error, which shows how much of the autoregressive error is drift.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::Serialize;
use touchwalker_motion::SkeletonProfile;
use touchwalker_motion::clip::{Clip, content_of};
use touchwalker_motion::contact::foot_point;
use touchwalker_motion::contract::{ModelSidecar, RecordedEval};
use touchwalker_motion::features::{FrameState, K};
use touchwalker_motion::quality::{ClipMetrics, PAPER_FULL_MODEL, QualityStep, QualitySums, content_group};

use super::clips::{collect_bvh_files, file_name, file_stem, load_motion};
use super::drive::{DrivenStep, History, drive_clips};
use super::plot::{Series, timeline, xy_plot};
use crate::runtime::Engine;

/// One clip's result.
#[derive(Clone, Debug, Serialize)]
#[allow(missing_docs)] // fields named for what they hold go undocumented
pub struct ClipResult {
    pub name: String,
    /// Content group (walk, run, turns, side steps, backwards, dash).
    pub content: String,
    /// Generated frames.
    pub frames: usize,
    /// Steps whose output the runtime refused.
    pub refused_steps: usize,
    /// The clip's figures.
    #[serde(flatten)]
    pub metrics: ClipMetrics,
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
    pub overall: ClipMetrics,
    /// Per content group.
    pub per_content: BTreeMap<String, ClipMetrics>,
    /// Per clip.
    pub clips: Vec<ClipResult>,
    /// The paper's full-model figures, for comparison.
    pub paper_full_model: ClipMetrics,
}

/// What one clip's generation produced.
#[derive(Default)]
struct ClipRun {
    sums: QualitySums,
    refused: usize,
    generated: Vec<FrameState>,
    generated_contacts: Vec<[bool; 2]>,
}

/// The files to evaluate: all under `inputs`, or only those named in `only`.
fn select_files(inputs: &[PathBuf], only: Option<&[String]>) -> Result<Vec<PathBuf>> {
    let mut files = collect_bvh_files(inputs)?;
    if let Some(only) = only {
        files.retain(|f| only.contains(&file_name(f)));
        if files.is_empty() {
            bail!("none of the given files is in the model's validation split");
        }
    }
    Ok(files)
}

/// The files as clips on the model's skeleton (clips too short to step are left out).
fn load_clips(engine: &Engine, files: &[PathBuf], profile: &SkeletonProfile) -> Result<Vec<Clip>> {
    let model = &engine.model;
    let mut clips = Vec::new();
    for path in files {
        let motion = load_motion(path, profile).map_err(anyhow::Error::msg)?;
        if motion.skeleton.names != model.skeleton.names {
            bail!("{}: its joints differ from the model's skeleton", path.display());
        }
        let clip = Clip::from_motion(&file_stem(path), &motion, &model.skeleton, model.roles, model.contact);
        if clip.frames.len() >= K + 2 {
            clips.push(clip);
        }
    }
    Ok(clips)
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
    let files = select_files(inputs, only)?;
    let clips = load_clips(engine, &files, &profile)?;
    let roles = engine.model.roles;
    let mut runs: Vec<ClipRun> = clips.iter().map(|_| ClipRun::default()).collect();
    let refs: Vec<&Clip> = clips.iter().collect();
    let progress = indicatif::ProgressBar::new(0);
    progress.set_message(format!("generating {} clips", clips.len()));
    let history = if teacher_forced { History::Clip } else { History::Generated };
    drive_clips(engine, &refs, history, &progress, |step: DrivenStep| {
        let (clip, run) = (&clips[step.clip], &mut runs[step.clip]);
        run.refused += usize::from(step.refused);
        run.sums.add_step(
            &QualityStep {
                asked_feet: step.input.feet,
                generated_before: step.before,
                generated: step.after,
                generated_contacts: step.pose.contacts,
                truth_before: &clip.frames[step.t],
                truth: &clip.frames[step.t + 1],
            },
            roles,
        );
        run.generated.push(step.after.clone());
        run.generated_contacts.push(step.pose.contacts);
    });
    progress.finish_and_clear();
    if let Some(dir) = plots {
        for (clip, run) in clips.iter().zip(&runs) {
            write_plots(dir, clip, run, roles)?;
        }
    }
    Ok(report(engine, &clips, &runs, teacher_forced))
}

/// Gathers the runs into per-clip, per-content and overall figures.
fn report(engine: &Engine, clips: &[Clip], runs: &[ClipRun], teacher_forced: bool) -> EvalReport {
    let mut per_content_sums: BTreeMap<String, QualitySums> = BTreeMap::new();
    let mut overall = QualitySums::default();
    let mut results = Vec::new();
    for (clip, run) in clips.iter().zip(runs) {
        let group = content_group(content_of(&clip.name)).to_owned();
        per_content_sums.entry(group.clone()).or_default().add(&run.sums);
        overall.add(&run.sums);
        results.push(ClipResult {
            name: clip.name.clone(),
            content: group,
            frames: run.generated.len(),
            refused_steps: run.refused,
            metrics: run.sums.metrics(),
        });
    }
    EvalReport {
        model: engine.model.name.clone(),
        smoothing_beta: engine.options.smoothing_beta,
        teacher_forced,
        overall: overall.metrics(),
        per_content: per_content_sums.into_iter().map(|(k, v)| (k, v.metrics())).collect(),
        clips: results,
        paper_full_model: PAPER_FULL_MODEL,
    }
}

/// Records `report` in the sidecar at `path` (`metrics.autoregressive`, or
/// `metrics.teacher_forced_runtime` for a teacher-forced run); `split` is how its clips were chosen.
pub fn record(path: &Path, report: &EvalReport, split: &str) -> Result<()> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut sidecar = ModelSidecar::from_json(&text).with_context(|| format!("sidecar {}", path.display()))?;
    let recorded = RecordedEval {
        split: split.to_owned(),
        clips: report.clips.len(),
        smoothing_beta: report.smoothing_beta,
        overall: report.overall,
        per_content: report.per_content.clone(),
    };
    if report.teacher_forced {
        sidecar.metrics.teacher_forced_runtime = Some(recorded);
    } else {
        sidecar.metrics.autoregressive = Some(recorded);
    }
    std::fs::write(path, sidecar.to_json()?).with_context(|| format!("cannot write {}", path.display()))
}

/// Writes a clip's top-down feet plot and contact timeline into `dir`.
fn write_plots(dir: &Path, clip: &Clip, run: &ClipRun, roles: touchwalker_motion::profile::JointRoles) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let frames = &clip.frames;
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
    let name = &clip.name;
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
        let row = |label: &str, clips: usize, frames: usize, m: &ClipMetrics| {
            let air = match (m.airborne_generated_pct, m.airborne_input_pct) {
                (Some(generated), Some(input)) => format!("{generated:.0}/{input:.0}"),
                _ => "-".to_owned(),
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
