//! Clips from motion-capture files, the bottom layer of the tools: finding BVH files, naming
//! clips by their file stems, loading them with a skeleton profile, and the input TouchWalker-UI
//! would send for a clip's frame.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use indicatif::ProgressBar;
use touchwalker_motion::clip::Clip;
use touchwalker_motion::profile::SkeletonProfile;
use touchwalker_motion::rotation::wrap_angle;
use touchwalker_motion::{Motion, read_bvh_file};

use crate::runtime::StepInput;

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

/// A file's name without its directory (empty if it has none).
pub fn file_name(path: &Path) -> String {
    path.file_name().and_then(|n| n.to_str()).unwrap_or("").to_owned()
}

/// A clip's name: its file name without `.bvh` / `.bvh.gz`.
pub fn file_stem(path: &Path) -> String {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("clip");
    name.trim_end_matches(".gz").trim_end_matches(".bvh").to_owned()
}

/// Reads one file and converts it with the profile; the error names the file.
pub fn load_motion(path: &Path, profile: &SkeletonProfile) -> Result<Motion, String> {
    read_bvh_file(path)
        .map_err(|e| e.to_string())
        .and_then(|bvh| profile.motion_from_bvh(&bvh).map_err(|e| e.to_string()))
}

/// Loads files with the profile, two threads at a time, keeping the input order.
pub fn load_motions(
    files: &[PathBuf],
    profile: &SkeletonProfile,
    progress: &ProgressBar,
) -> Vec<Result<Motion, String>> {
    let workers = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1).min(files.len()).max(1);
    let mut results: Vec<Option<Result<Motion, String>>> = (0..files.len()).map(|_| None).collect();
    std::thread::scope(|scope| {
        let chunks: Vec<_> = results.chunks_mut(files.len().div_ceil(workers)).enumerate().collect();
        let chunk_len = files.len().div_ceil(workers);
        for (chunk_index, chunk) in chunks {
            scope.spawn(move || {
                for (i, slot) in chunk.iter_mut().enumerate() {
                    *slot = Some(load_motion(&files[chunk_index * chunk_len + i], profile));
                    progress.inc(1);
                }
            });
        }
    });
    results.into_iter().map(|r| r.unwrap_or_else(|| Err("not loaded".into()))).collect()
}

/// What TouchWalker-UI would send at frame t of a clip: the stance feet of t+1 in the clip's own
/// avatar frame {t}, and its heading change from t to t+1.
pub fn clip_input(clip: &Clip, t: usize) -> StepInput {
    let (now, next) = (&clip.frames[t], &clip.frames[t + 1]);
    StepInput {
        feet: next.feet.map(|f| f.map(|p| now.avatar.local_from_world_ground(p))),
        turn_rad: Some(wrap_angle(next.avatar.heading_rad - now.avatar.heading_rad)),
        ..StepInput::default()
    }
}
