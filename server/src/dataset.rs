//! `dataset build`: turns BVH clips into MotionNet training tensors (`dataset.safetensors`: `x`,
//! `y`, `clip`, `frame`) and `manifest.json` (layout, skeleton, contact thresholds, clips, sources).
//! Features come from [`touchwalker_motion::features`]; the same input gives byte-identical output.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use serde_json::json;
use touchwalker_motion::clip::{Clip, content_of};
use touchwalker_motion::contact::ContactThresholds;
use touchwalker_motion::features::{self, FeatureLayout, K};
use touchwalker_motion::mirror::{MirrorMap, mirror_motion};
use touchwalker_motion::profile::{JointRoles, SkeletonProfile};
use touchwalker_motion::rotation::wrap_angle;
use touchwalker_motion::{Motion, Skeleton, read_bvh_file};

use crate::safetensors::{self, TensorData, TensorValues};

/// What to build.
#[derive(Clone, Debug)]
pub struct BuildOptions {
    /// BVH files or directories holding them.
    pub inputs: Vec<PathBuf>,
    /// Profile name or file.
    pub profile: String,
    /// Output directory.
    pub out_dir: PathBuf,
    /// Add a left/right mirrored copy of every clip.
    pub mirror: bool,
    /// Show a progress bar.
    pub progress: bool,
}

/// One clip's entry in the manifest.
#[derive(Clone, Debug, Serialize)]
pub struct ClipEntry {
    /// File stem.
    pub name: String,
    /// Content label (walk, run, ...).
    pub content: String,
    /// Source file name.
    pub file: String,
    /// True for the mirrored copy.
    pub mirrored: bool,
    /// Frames in the clip.
    pub frames: usize,
    /// Index of the clip's first sample in the tensors.
    pub first_sample: usize,
    /// Samples (frames k..T-2).
    pub samples: usize,
    /// Contact ratio `[left, right]`.
    pub contact_ratio: [f32; 2],
}

/// What a build produced.
#[derive(Clone, Debug)]
pub struct BuildSummary {
    /// Clips built (mirrored copies included).
    pub clips: Vec<ClipEntry>,
    /// Files skipped and why.
    pub skipped: Vec<(String, String)>,
    /// Training samples.
    pub samples: usize,
    /// Frames over all built clips.
    pub frames: usize,
    /// Frames per second.
    pub fps: f32,
    /// Contact ratio per foot over all frames.
    pub contact_ratio: [f32; 2],
}

impl BuildSummary {
    /// A few lines for people: clips, minutes, per-content counts, contact ratios, skips.
    pub fn describe(&self) -> String {
        let minutes = self.frames as f32 / self.fps / 60.0;
        let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
        for c in &self.clips {
            *counts.entry(c.content.as_str()).or_default() += 1;
        }
        let per_content: Vec<String> = counts.iter().map(|(k, v)| format!("{k} {v}")).collect();
        let mut out = format!(
            "{} clips, {} frames ({minutes:.1} min at {} fps), {} samples\ncontent: {}\ncontact ratio: left {:.1}%, right {:.1}%\n",
            self.clips.len(),
            self.frames,
            self.fps,
            self.samples,
            per_content.join(", "),
            100.0 * self.contact_ratio[0],
            100.0 * self.contact_ratio[1],
        );
        out += &format!("skipped {} files\n", self.skipped.len());
        for (file, reason) in &self.skipped {
            // BVH errors already start with the file name.
            if reason.starts_with(file.as_str()) {
                out += &format!("  skipped {reason}\n");
            } else {
                out += &format!("  skipped {file}: {reason}\n");
            }
        }
        out
    }
}

/// Expands files and directories into a sorted list of `.bvh` / `.bvh.gz` files.
pub fn collect_bvh_files(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for input in inputs {
        if input.is_dir() {
            for entry in std::fs::read_dir(input).with_context(|| format!("cannot list {}", input.display()))? {
                let path = entry?.path();
                let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
                if name.ends_with(".bvh") || name.ends_with(".bvh.gz") {
                    files.push(path);
                }
            }
        } else if input.is_file() {
            files.push(input.clone());
        } else {
            bail!("{}: no such file or directory", input.display());
        }
    }
    files.sort();
    files.dedup();
    if files.is_empty() {
        bail!("no .bvh or .bvh.gz files in {:?}", inputs);
    }
    Ok(files)
}

fn file_stem(path: &Path) -> String {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("clip");
    name.trim_end_matches(".gz").trim_end_matches(".bvh").to_owned()
}

/// Loads files with the profile, two threads at a time, keeping the input order.
pub fn load_motions(files: &[PathBuf], profile: &SkeletonProfile, progress: &ProgressBar) -> Vec<Result<Motion, String>> {
    let workers = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1).min(files.len()).max(1);
    let mut results: Vec<Option<Result<Motion, String>>> = (0..files.len()).map(|_| None).collect();
    std::thread::scope(|scope| {
        let chunks: Vec<_> = results.chunks_mut(files.len().div_ceil(workers)).enumerate().collect();
        let chunk_len = files.len().div_ceil(workers);
        for (chunk_index, chunk) in chunks {
            scope.spawn(move || {
                for (i, slot) in chunk.iter_mut().enumerate() {
                    let path = &files[chunk_index * chunk_len + i];
                    let loaded = read_bvh_file(path)
                        .map_err(|e| e.to_string())
                        .and_then(|bvh| profile.motion_from_bvh(&bvh).map_err(|e| e.to_string()));
                    *slot = Some(loaded);
                    progress.inc(1);
                }
            });
        }
    });
    results.into_iter().map(|r| r.unwrap_or_else(|| Err("not loaded".into()))).collect()
}

/// Checks a clip against the reference skeleton; `Err` says why it cannot join the dataset.
fn check_clip(motion: &Motion, reference: &Skeleton, fps: f32) -> Result<(), String> {
    if motion.skeleton.names != reference.names || motion.skeleton.parents != reference.parents {
        return Err("joint hierarchy differs from the dataset's reference skeleton".into());
    }
    let clip_fps = 1.0 / motion.frame_time_secs;
    if (clip_fps - fps).abs() > 0.01 * fps {
        return Err(format!("{clip_fps:.2} fps, the dataset is {fps:.2} fps"));
    }
    if motion.frames.len() < K + 2 {
        return Err(format!("only {} frames, at least {} needed", motion.frames.len(), K + 2));
    }
    Ok(())
}

/// Appends a clip's samples (t = k .. T-2) to `x` and `y`, and its per-frame turns to `turns`.
pub fn append_samples(clip: &Clip, x: &mut Vec<f32>, y: &mut Vec<f32>, turns: &mut Vec<f32>) -> usize {
    let frames = &clip.frames;
    for t in K..frames.len() - 1 {
        let turn = wrap_angle(frames[t + 1].avatar.heading_rad - frames[t].avatar.heading_rad);
        turns.push(turn.abs());
        features::build_input(&frames[t - K..=t], frames[t + 1].feet, turn, clip.fps, x);
        features::build_target(&frames[t], &frames[t + 1], clip.fps, y);
    }
    frames.len() - 1 - K
}

/// The content label of a clip's mirror image: left and right swap.
pub fn mirrored_content(content: &str) -> String {
    content.replace("left", "\u{0}").replace("right", "left").replace('\u{0}', "right")
}

/// The first k+1 frames of a clip in the avatar frame of frame k: how a new session starts.
fn seed_history(clip: &Clip) -> serde_json::Value {
    let frame = clip.frames[K].avatar;
    let frames: Vec<_> = clip.frames[..=K].iter().map(|f| f.relative_to(&frame)).collect();
    json!({ "clip": clip.name, "frames": frames })
}

fn skeleton_json(skeleton: &Skeleton, roles: JointRoles) -> serde_json::Value {
    json!({
        "names": skeleton.names,
        "parents": skeleton.parents.iter().map(|p| p.map_or(-1, |p| p as i64)).collect::<Vec<_>>(),
        "offsets_m": skeleton.offsets_m.iter().map(|o| o.to_array()).collect::<Vec<_>>(),
        "roles": roles,
    })
}

fn percentile(sorted: &[f32], q: f32) -> f32 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f32 * q).round() as usize]
}

/// Runs the whole build and writes the outputs.
pub fn build(options: &BuildOptions) -> Result<BuildSummary> {
    let profile = SkeletonProfile::resolve(&options.profile)?;
    let files = collect_bvh_files(&options.inputs)?;
    let progress = if options.progress { ProgressBar::new(files.len() as u64) } else { ProgressBar::hidden() };
    progress.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} files ({eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    progress.set_message("reading clips");
    let motions = load_motions(&files, &profile, &progress);
    progress.finish_and_clear();

    let mut skipped = Vec::new();
    let mut reference: Option<(Skeleton, f32, MirrorMap, JointRoles)> = None;
    let mut clips = Vec::new();
    let (mut x, mut y, mut clip_index, mut frame_index, mut turns) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut contact_frames = [0usize; 2];
    let (mut seed, mut seed_is_walk) = (None, false);
    let mut total_frames = 0usize;
    let thresholds = ContactThresholds::default();
    let building = if options.progress { ProgressBar::new(files.len() as u64) } else { ProgressBar::hidden() };
    building.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} clips ({eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    building.set_message("building features");
    for (path, motion) in files.iter().zip(motions) {
        building.inc(1);
        let file = path.file_name().and_then(|n| n.to_str()).unwrap_or("").to_owned();
        let motion = match motion {
            Ok(m) => m,
            Err(reason) => {
                skipped.push((path.display().to_string(), reason));
                continue;
            }
        };
        if reference.is_none() {
            let roles = profile.roles(&motion.skeleton)?;
            let partners = profile.mirror_partners(&motion.skeleton)?;
            let map = MirrorMap::fit(&motion, partners).map_err(anyhow::Error::msg)?;
            reference = Some((motion.skeleton.clone(), 1.0 / motion.frame_time_secs, map, roles));
        }
        let Some((skeleton, fps, map, roles)) = &reference else { unreachable!() };
        if let Err(reason) = check_clip(&motion, skeleton, *fps) {
            skipped.push((path.display().to_string(), reason));
            continue;
        }
        let mut variants = vec![(false, motion)];
        if options.mirror {
            let mirrored = mirror_motion(&variants[0].1, map);
            variants.push((true, mirrored));
        }
        for (mirrored, motion) in variants {
            let name = file_stem(path);
            let clip = Clip::from_motion(&name, &motion, skeleton, *roles, thresholds);
            let first_sample = clip_index.len();
            let samples = append_samples(&clip, &mut x, &mut y, &mut turns);
            let is_walk = content_of(&name) == "walk" && !mirrored;
            if seed.is_none() || (is_walk && !seed_is_walk) {
                seed = Some(seed_history(&clip));
                seed_is_walk = is_walk;
            }
            let id = clips.len() as i32;
            clip_index.extend(std::iter::repeat_n(id, samples));
            frame_index.extend((K..clip.frames.len() - 1).map(|t| t as i32));
            for side in 0..2 {
                contact_frames[side] += clip.frames.iter().filter(|f| f.feet[side].is_some()).count();
            }
            total_frames += clip.frames.len();
            let content = content_of(&name);
            clips.push(ClipEntry {
                content: if mirrored { mirrored_content(content) } else { content.to_owned() },
                name,
                file: file.clone(),
                mirrored,
                frames: clip.frames.len(),
                first_sample,
                samples,
                contact_ratio: clip.contact_ratio(),
            });
        }
    }
    building.finish_and_clear();
    let Some((skeleton, fps, map, roles)) = reference else {
        bail!("no clip could be read ({} files skipped; first: {:?})", skipped.len(), skipped.first());
    };
    let layout = FeatureLayout::new(&skeleton.names);
    let samples = clip_index.len();
    let seed = seed.ok_or_else(|| anyhow::anyhow!("no clip long enough to seed a session"))?;
    turns.sort_by(f32::total_cmp);

    std::fs::create_dir_all(&options.out_dir).with_context(|| format!("cannot create {}", options.out_dir.display()))?;
    let tensor_path = options.out_dir.join("dataset.safetensors");
    let mut writer = std::io::BufWriter::new(
        std::fs::File::create(&tensor_path).with_context(|| format!("cannot create {}", tensor_path.display()))?,
    );
    safetensors::write(
        &mut writer,
        &[
            TensorData { name: "x", dtype: "F32", shape: vec![samples, layout.input_size()], values: TensorValues::F32(&x) },
            TensorData { name: "y", dtype: "F32", shape: vec![samples, layout.output_size()], values: TensorValues::F32(&y) },
            TensorData { name: "clip", dtype: "I32", shape: vec![samples], values: TensorValues::I32(&clip_index) },
            TensorData { name: "frame", dtype: "I32", shape: vec![samples], values: TensorValues::I32(&frame_index) },
        ],
    )
    .with_context(|| format!("cannot write {}", tensor_path.display()))?;
    std::io::Write::flush(&mut writer)?;

    let summary = BuildSummary {
        clips,
        skipped,
        samples,
        frames: total_frames,
        fps,
        contact_ratio: contact_frames.map(|c| c as f32 / total_frames.max(1) as f32),
    };
    let manifest = json!({
        "format": "touchwalker-dataset",
        "format_version": 1,
        "layout": layout,
        "layout_hash": layout.hash(),
        "fps": fps,
        "k": K,
        "profile": profile,
        "skeleton": skeleton_json(&skeleton, roles),
        "mirror": { "enabled": options.mirror, "map": map },
        "seed": seed,
        "contact": { "thresholds": thresholds, "foot_point": "midpoint of the ankle and toe joints" },
        "turn_rad_per_frame": { "p99": percentile(&turns, 0.99), "p999": percentile(&turns, 0.999), "max": percentile(&turns, 1.0) },
        "tensors": {
            "file": "dataset.safetensors",
            "x": [samples, layout.input_size()],
            "y": [samples, layout.output_size()],
            "clip": "index into `clips` per sample",
            "frame": "frame t of each sample within its clip",
        },
        "clips": summary.clips,
        "skipped": summary.skipped.iter().map(|(f, r)| json!({"file": f, "reason": r})).collect::<Vec<_>>(),
        "sources": {
            "attribution": profile.attribution,
            "licence": profile.licence,
            "files": files.iter().map(|f| f.file_name().and_then(|n| n.to_str()).unwrap_or("").to_owned()).collect::<Vec<_>>(),
        },
        "summary": {
            "clips": summary.clips.len(),
            "frames": summary.frames,
            "minutes": summary.frames as f32 / fps / 60.0,
            "samples": samples,
            "contact_ratio": summary.contact_ratio,
        },
    });
    let manifest_path = options.out_dir.join("manifest.json");
    std::fs::write(&manifest_path, serde_json::to_string_pretty(&manifest)? + "\n")
        .with_context(|| format!("cannot write {}", manifest_path.display()))?;
    Ok(summary)
}
