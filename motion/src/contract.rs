//! The files that cross the Rust/Python boundary, typed and versioned: the dataset manifest
//! (`manifest.json`, written by `dataset build`, read by the trainer) and the model sidecar
//! (`<model>.json`, written by the trainer and by `eval --record`, read by the runtime). The
//! trainer writes the same shapes (`models/training/touchwalker_train/contract.py`).
//!
//! Each file opens with a format name and version; [`DatasetManifest::from_json`] and
//! [`ModelSidecar::from_json`] refuse any other with a [`ContractError`] that says what differs.

use std::collections::BTreeMap;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::contact::ContactThresholds;
use crate::features::{FeatureLayout, FrameState};
use crate::mirror::MirrorMap;
use crate::profile::{JointRoles, SkeletonProfile};
use crate::quality::ClipMetrics;
use crate::skeleton::Skeleton;

/// The dataset manifest's format name.
pub const DATASET_FORMAT: &str = "touchwalker-dataset";
/// The dataset manifest's format version: 2 added the layout's per-frame parts.
pub const DATASET_FORMAT_VERSION: u32 = 2;
/// The model sidecar's format name.
pub const SIDECAR_FORMAT: &str = "touchwalker-model";
/// The model sidecar's format version: 1 is the first versioned sidecar.
pub const SIDECAR_FORMAT_VERSION: u32 = 1;

/// A manifest or sidecar that is not the format this build reads.
#[allow(missing_docs)] // variant fields named for what they hold
#[derive(Debug, thiserror::Error)]
pub enum ContractError {
    /// Not JSON at all.
    #[error("not JSON: {0}")]
    NotJson(serde_json::Error),
    /// Another format name (or none).
    #[error("format is {found}, expected `{expected}`")]
    WrongFormat {
        /// What the file says, quoted, or "missing".
        found: String,
        expected: &'static str,
    },
    /// The right format in another version.
    #[error("`{format}` version {found}, this build reads version {expected}{hint}")]
    WrongVersion { format: &'static str, found: u64, expected: u32, hint: &'static str },
    /// The right format and version, but a field is missing or of the wrong kind.
    #[error("not a valid `{format}` v{version}: {source}")]
    Invalid { format: &'static str, version: u32, source: serde_json::Error },
}

/// Parses `text` as `format` v`version`: the tag first, so a wrong file gets a clear error.
fn parse_versioned<T: DeserializeOwned>(
    text: &str,
    format: &'static str,
    version: u32,
    hint: &'static str,
) -> Result<T, ContractError> {
    let value: serde_json::Value = serde_json::from_str(text).map_err(ContractError::NotJson)?;
    let found = match value.get("format") {
        Some(serde_json::Value::String(name)) => name.clone(),
        Some(other) => other.to_string(),
        None => "missing".to_owned(),
    };
    if found != format {
        let found = if value.get("format").is_some() { format!("`{found}`") } else { found };
        return Err(ContractError::WrongFormat { found, expected: format });
    }
    let found = value.get("format_version").and_then(serde_json::Value::as_u64).unwrap_or(0);
    if found != u64::from(version) {
        return Err(ContractError::WrongVersion { format, found, expected: version, hint });
    }
    serde_json::from_value(value).map_err(|source| ContractError::Invalid { format, version, source })
}

/// The reference skeleton as files carry it (parents as indices, -1 for the root).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkeletonRecord {
    /// Joint names in feature order.
    pub names: Vec<String>,
    /// Parent index per joint, -1 for the root.
    pub parents: Vec<i64>,
    /// Rest offset of each joint from its parent (metres).
    pub offsets_m: Vec<[f32; 3]>,
    /// Pelvis, hips, feet and toes.
    pub roles: JointRoles,
}

impl SkeletonRecord {
    /// The record of `skeleton` with its roles.
    pub fn new(skeleton: &Skeleton, roles: JointRoles) -> Self {
        Self {
            names: skeleton.names.clone(),
            parents: skeleton.parents.iter().map(|p| p.map_or(-1, |p| p as i64)).collect(),
            offsets_m: skeleton.offsets_m.iter().map(|o| o.to_array()).collect(),
            roles,
        }
    }

    /// The skeleton it describes (no end sites).
    pub fn skeleton(&self) -> Skeleton {
        Skeleton {
            parents: self.parents.iter().map(|&p| usize::try_from(p).ok()).collect(),
            offsets_m: self.offsets_m.iter().map(|o| glam::Vec3::from_array(*o)).collect(),
            end_sites_m: vec![None; self.names.len()],
            names: self.names.clone(),
        }
    }
}

/// Whether mirrored copies were added, and how joints mirror.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MirrorRecord {
    /// True if every clip has a mirrored copy.
    pub enabled: bool,
    /// How each joint mirrors.
    pub map: MirrorMap,
}

/// The k+1 frames a new session starts from, in the avatar frame of the last.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Seed {
    /// The clip they come from.
    pub clip: String,
    /// Oldest first.
    pub frames: Vec<FrameState>,
}

/// The model whose rollout added samples to a dataset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutSource {
    /// The ONNX model's path as given.
    pub model: String,
    /// The `manifest_sha256` that model's sidecar records.
    pub trained_on_manifest: String,
}

/// How contacts were labelled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContactRecord {
    /// Height and speed limits.
    pub thresholds: ContactThresholds,
    /// Which point of the foot they apply to, in words.
    pub foot_point: String,
}

/// Per-frame heading changes in the data (radians).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TurnRange {
    /// 99th percentile: the runtime's turning limit.
    pub p99: f32,
    /// 99.9th percentile.
    pub p999: f32,
    /// Largest.
    pub max: f32,
}

/// The tensor file and its shapes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TensorsRecord {
    /// The safetensors file beside the manifest.
    pub file: String,
    /// `[samples, x_t size]`.
    pub x: [usize; 2],
    /// `[samples, y_t size]`.
    pub y: [usize; 2],
    /// What the `clip` tensor holds, in words.
    pub clip: String,
    /// What the `frame` tensor holds, in words.
    pub frame: String,
}

/// One clip's entry in the manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClipEntry {
    /// The file stem.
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
    /// Share of frames in contact `[left, right]`.
    pub contact_ratio: [f32; 2],
    /// True for samples from a model's rollout of the clip.
    pub rollout: bool,
}

/// A source file left out, and why.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Skipped {
    /// The path as given.
    pub file: String,
    /// Why it could not join.
    pub reason: String,
}

/// Where the motion came from and on what terms.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sources {
    /// As attribution must read.
    pub attribution: String,
    /// The data's licence.
    pub licence: String,
    /// Every input file name, read or skipped.
    pub files: Vec<String>,
}

/// Totals over the built clips.
#[allow(missing_docs)] // fields named for what they hold go undocumented
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSummary {
    /// Clips built, mirrored and rollout copies included.
    pub clips: usize,
    /// Frames over the motion clips.
    pub frames: usize,
    pub minutes: f32,
    pub samples: usize,
    /// Share of frames in contact per foot.
    pub contact_ratio: [f32; 2],
}

/// `manifest.json`: what `dataset build` wrote and how, everything the trainer needs besides
/// the tensors. (No `deny_unknown_fields`: serde does not support it beside `flatten`.)
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetManifest {
    /// The fields a model trained on this data carries in its sidecar (format and layout first).
    #[serde(flatten)]
    pub carried: ModelManifest,
    /// The skeleton profile the files were read with.
    pub profile: SkeletonProfile,
    /// The model whose rollout added samples, if any.
    pub rollout: Option<RolloutSource>,
    /// The tensor file and its shapes.
    pub tensors: TensorsRecord,
    /// Every clip, in sample order.
    pub clips: Vec<ClipEntry>,
    /// Files left out.
    pub skipped: Vec<Skipped>,
    /// Attribution, licence and input files.
    pub sources: Sources,
    /// Totals over the built clips.
    pub summary: DatasetSummary,
}

impl DatasetManifest {
    /// Parses a manifest, refusing another format or version.
    pub fn from_json(text: &str) -> Result<Self, ContractError> {
        parse_versioned(text, DATASET_FORMAT, DATASET_FORMAT_VERSION, ": rebuild it with `dataset build`")
    }
}

/// The part of the dataset manifest a model carries in its sidecar: what the runtime needs to
/// build its features and start sessions.
#[allow(missing_docs)] // fields named for what they hold go undocumented
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelManifest {
    /// [`DATASET_FORMAT`].
    pub format: String,
    /// [`DATASET_FORMAT_VERSION`].
    pub format_version: u32,
    pub layout: FeatureLayout,
    pub layout_hash: String,
    pub fps: f32,
    /// The paper's k.
    pub k: usize,
    /// The reference skeleton (the one the model poses).
    pub skeleton: SkeletonRecord,
    pub contact: ContactRecord,
    pub turn_rad_per_frame: TurnRange,
    pub mirror: MirrorRecord,
    pub seed: Seed,
}

/// The optimiser a model was trained with.
#[allow(missing_docs)] // fields named for what they hold go undocumented
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Optimiser {
    pub name: String,
    /// Peak learning rate.
    pub lr: f64,
    /// Cosine decay floor.
    pub lr_min: Option<f64>,
    pub schedule: String,
    pub weight_decay: f64,
}

/// How a model was trained (written by the trainer).
#[allow(missing_docs)] // fields named for what they hold go undocumented
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingRecord {
    /// The network's configuration, as the trainer names it.
    pub config: serde_json::Map<String, serde_json::Value>,
    pub steps: u64,
    pub batch: u64,
    pub optimiser: Optimiser,
    /// Weight per loss (0 drops it).
    pub loss_weights: BTreeMap<String, f64>,
    /// Std of the Gaussian noise on normalised r and c.
    pub input_noise: f64,
    pub seed: i64,
    /// The checkpoint fine-tuning started from.
    pub initialised_from: Option<String>,
    /// The dataset's rollout source, if it had one.
    pub rollout: Option<RolloutSource>,
    pub train_samples: u64,
    pub validation_samples: u64,
    pub duration_secs: f64,
    /// CPU, threads and torch version.
    pub machine: String,
    /// Largest difference between PyTorch and ONNX Runtime outputs.
    pub onnx_parity_max_abs: f64,
}

/// The data a model learnt from and its terms.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataRecord {
    /// As attribution must read.
    pub attribution: String,
    /// The data's licence.
    pub licence: String,
    /// The licence in a sentence, for model cards.
    pub notice: String,
    /// Source files in the dataset.
    pub source_files: usize,
    /// Source files held out from training.
    pub validation_files: Vec<String>,
}

/// One `eval` run recorded with `--record`.
#[allow(missing_docs)] // fields named for what they hold go undocumented
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordedEval {
    /// `validation` or `all`.
    pub split: String,
    pub clips: usize,
    pub smoothing_beta: f32,
    /// Frame-weighted over all clips.
    pub overall: ClipMetrics,
    /// Per content group.
    pub per_content: BTreeMap<String, ClipMetrics>,
}

/// A model's recorded figures.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelMetrics {
    /// The trainer's losses on the validation rows, teacher forced.
    pub validation_teacher_forced: BTreeMap<String, f64>,
    /// `eval --record`: autoregressive, through the runtime.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub autoregressive: Option<RecordedEval>,
    /// `eval --record --teacher-forced`: one-step, through the runtime.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher_forced_runtime: Option<RecordedEval>,
}

/// `<model>.json` beside `<model>.onnx`: the manifest it was trained from, its training run,
/// its data terms and its figures.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSidecar {
    /// [`SIDECAR_FORMAT`].
    pub format: String,
    /// [`SIDECAR_FORMAT_VERSION`].
    pub format_version: u32,
    /// The network family (`touchwalker-motionnet`).
    pub model: String,
    /// The layout hash (also in `manifest`).
    pub layout_hash: String,
    /// SHA-256 of the dataset manifest's bytes.
    pub manifest_sha256: String,
    /// The dataset manifest's fields the runtime needs.
    pub manifest: ModelManifest,
    /// How it was trained.
    pub training: TrainingRecord,
    /// What it learnt from.
    pub data: DataRecord,
    /// Its figures.
    pub metrics: ModelMetrics,
    /// Present when the graph is a quantized copy of a float model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quantization: Option<QuantizationRecord>,
}

/// How a quantized graph was made from its float original (`touchwalker_train.quantize`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QuantizationRecord {
    /// What was quantized, and how.
    pub method: String,
    /// SHA-256 of the float ONNX file it was made from.
    pub from_onnx_sha256: String,
    /// Matrix products replaced.
    pub matmuls: usize,
    /// Largest difference from the float graph's outputs on the check rows.
    pub max_abs_vs_float: f64,
    /// Mean absolute difference on the same rows.
    pub mean_abs_vs_float: f64,
}

impl ModelSidecar {
    /// Parses a sidecar, refusing another format or version.
    pub fn from_json(text: &str) -> Result<Self, ContractError> {
        parse_versioned(
            text,
            SIDECAR_FORMAT,
            SIDECAR_FORMAT_VERSION,
            ": re-export the model (python -m touchwalker_train.export) or migrate its sidecar",
        )
    }

    /// The sidecar as the trainer writes it: pretty JSON and a final newline.
    pub fn to_json(&self) -> Result<String, serde_json::Error> {
        Ok(serde_json::to_string_pretty(self)? + "\n")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn another_format_or_version_is_refused_saying_what_differs() {
        let err = ModelSidecar::from_json(r#"{"model": "touchwalker-motionnet"}"#).unwrap_err().to_string();
        assert_eq!(err, "format is missing, expected `touchwalker-model`");
        let err = DatasetManifest::from_json(r#"{"format": "touchwalker-dataset", "format_version": 1}"#)
            .unwrap_err()
            .to_string();
        assert!(err.contains("`touchwalker-dataset` version 1, this build reads version 2"), "{err}");
        let err =
            ModelSidecar::from_json(r#"{"format": "touchwalker-model", "format_version": 1}"#).unwrap_err().to_string();
        assert!(err.starts_with("not a valid `touchwalker-model` v1: missing field"), "{err}");
    }
}
