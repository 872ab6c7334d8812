//! The baseline's clip file (`models/joystick-clips.json.gz`): one looped gait cycle per clip kind
//! (walk forward, backward, left, right; run; dash) and a standing pose, posed on MotionNet's
//! skeleton, typed and versioned; and `baseline build`, which cuts those cycles out of the
//! Bandai-Namco motion capture.
//!
//! A cycle runs from one left-foot strike to the next, with the right-foot strike between
//! (`right_strike_frame`): the player keeps one phase for every clip, so blended clips put their
//! feet down together. Each frame stores the pelvis path on the ground in the cycle's own
//! straightened frame (x = the avatar's left, z = its front; the clip's slight curve is taken out
//! and the whole cycle, body and path, is turned so that its mean travel lies exactly along its
//! kind's direction), the pelvis height, the root's
//! rotation relative to that frame and every other joint's local rotation. The seam between the
//! last frame and the first is spread over the cycle, so the loop does not jump.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use glam::{Quat, Vec2};
use serde::{Deserialize, Serialize};
use touchwalker_motion::clip::{Clip, content_of};
use touchwalker_motion::contact::ContactThresholds;
use touchwalker_motion::contract::{ModelSidecar, SkeletonRecord};
use touchwalker_motion::profile::SkeletonProfile;
use touchwalker_motion::rotation::wrap_angle;

use crate::tools::clips::{collect_bvh_files, file_name, load_motion};

/// The `format` of a clip file.
pub const CLIPS_FORMAT: &str = "touchwalker-joystick-clips";
/// The `format_version` this build reads and writes.
pub const CLIPS_FORMAT_VERSION: u32 = 1;
/// Where `serve` looks for the clips unless told otherwise.
pub const DEFAULT_CLIPS: &str = "models/joystick-clips.json.gz";

/// What a clip is for in the blend tree.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ClipKind {
    /// Standing still (one frame).
    Idle,
    /// Walking forward.
    Walk,
    /// Walking backwards.
    WalkBack,
    /// Side-stepping to the avatar's left.
    WalkLeft,
    /// Side-stepping to the avatar's right.
    WalkRight,
    /// Running forward.
    Run,
    /// Sprinting forward.
    Dash,
}

impl ClipKind {
    /// The moving kinds, in the order a clip file lists them.
    pub const MOVING: [ClipKind; 6] =
        [ClipKind::Walk, ClipKind::WalkBack, ClipKind::WalkLeft, ClipKind::WalkRight, ClipKind::Run, ClipKind::Dash];

    /// The kind a Bandai-Namco content label (`walk-back`) names.
    pub fn from_content(content: &str) -> Option<Self> {
        match content {
            "walk" => Some(Self::Walk),
            "walk-back" => Some(Self::WalkBack),
            "walk-left" => Some(Self::WalkLeft),
            "walk-right" => Some(Self::WalkRight),
            "run" => Some(Self::Run),
            "dash" => Some(Self::Dash),
            _ => None,
        }
    }

    /// The direction it travels in the avatar frame (x = left, z = front); zero for idle.
    pub fn direction(self) -> Vec2 {
        match self {
            Self::Idle => Vec2::ZERO,
            Self::Walk | Self::Run | Self::Dash => Vec2::Y,
            Self::WalkBack => Vec2::NEG_Y,
            Self::WalkLeft => Vec2::X,
            Self::WalkRight => Vec2::NEG_X,
        }
    }
}

/// One looped clip (see the module documentation); every per-frame list has `frames` entries
/// except `path_m`, which has one more (its last is the travel over the whole cycle).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopClip {
    /// What it is for.
    pub kind: ClipKind,
    /// The motion-capture file it was cut from.
    pub source: String,
    /// The source frame the cycle starts at (a left-foot strike).
    pub first_source_frame: usize,
    /// Frames in the cycle.
    pub frames: usize,
    /// Where in the cycle the right foot strikes (frames from the start; the left strikes at 0).
    pub right_strike_frame: f32,
    /// Pelvis ground position per frame, straightened cycle frame (m; x = left, z = front).
    pub path_m: Vec<[f32; 2]>,
    /// Pelvis height above the ground per frame (m).
    pub pelvis_height_m: Vec<f32>,
    /// Per frame, one rotation `[x, y, z, w]` per joint: the root's relative to the cycle frame,
    /// the others local.
    pub rotations: Vec<Vec<[f32; 4]>>,
}

impl LoopClip {
    /// The cycle's length (s) at `fps`.
    pub fn duration_secs(&self, fps: f32) -> f32 {
        self.frames as f32 / fps
    }

    /// Mean pelvis speed over the cycle (m/s) at `fps`.
    pub fn speed_m_per_s(&self, fps: f32) -> f32 {
        let travel = self.path_m.last().map_or(Vec2::ZERO, |p| Vec2::from_array(*p));
        travel.length() / self.duration_secs(fps).max(f32::EPSILON)
    }
}

/// A clip file: the clips, the skeleton they are posed on and where they come from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClipSet {
    /// [`CLIPS_FORMAT`].
    pub format: String,
    /// [`CLIPS_FORMAT_VERSION`].
    pub format_version: u32,
    /// Who made the motion capture, as attribution must read.
    pub attribution: String,
    /// Its licence.
    pub licence: String,
    /// The command that built the file.
    pub built_by: String,
    /// Frames per second.
    pub fps: f32,
    /// The skeleton (MotionNet's: the same client renders both conditions).
    pub skeleton: SkeletonRecord,
    /// How contacts are labelled (MotionNet's thresholds).
    pub contact: ContactThresholds,
    /// The standing pose.
    pub idle: LoopClip,
    /// One clip per moving kind, in [`ClipKind::MOVING`] order.
    pub clips: Vec<LoopClip>,
}

impl ClipSet {
    /// Reads a `.json.gz` (or plain `.json`) clip file, refusing another format, version or a
    /// clip set missing a kind; errors name the file.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read the joystick clips {}", path.display()))?;
        let text = if bytes.starts_with(&[0x1f, 0x8b]) {
            let mut text = String::new();
            flate2::read::GzDecoder::new(bytes.as_slice())
                .read_to_string(&mut text)
                .with_context(|| format!("cannot decompress {}", path.display()))?;
            text
        } else {
            String::from_utf8(bytes).with_context(|| format!("{} is not UTF-8", path.display()))?
        };
        Self::from_json(&text).with_context(|| format!("{} is not a valid clip file", path.display()))
    }

    /// Parses and checks a clip file's JSON.
    pub fn from_json(text: &str) -> Result<Self> {
        let head: serde_json::Value = serde_json::from_str(text)?;
        let format = head.get("format").and_then(|f| f.as_str()).unwrap_or("(none)");
        let version = head.get("format_version").and_then(serde_json::Value::as_u64).unwrap_or(0);
        if format != CLIPS_FORMAT || version != u64::from(CLIPS_FORMAT_VERSION) {
            bail!(
                "it is `{format}` v{version}, this server reads `{CLIPS_FORMAT}` v{CLIPS_FORMAT_VERSION}; rebuild it with `touchwalker-server baseline build`"
            );
        }
        let set: Self = serde_json::from_value(head)?;
        set.check()?;
        Ok(set)
    }

    fn check(&self) -> Result<()> {
        let joints = self.skeleton.names.len();
        for clip in std::iter::once(&self.idle).chain(&self.clips) {
            let n = clip.frames;
            if n == 0
                || clip.path_m.len() != n + 1
                || clip.pelvis_height_m.len() != n
                || clip.rotations.len() != n
                || clip.rotations.iter().any(|r| r.len() != joints)
            {
                bail!("clip {:?} from {} has inconsistent frame lists", clip.kind, clip.source);
            }
        }
        for kind in ClipKind::MOVING {
            if !self.clips.iter().any(|c| c.kind == kind) {
                bail!("it has no {kind:?} clip");
            }
        }
        if self.fps.is_nan() || self.fps <= 0.0 {
            bail!("fps is {}", self.fps);
        }
        Ok(())
    }

    /// The clip of `kind`.
    pub fn clip(&self, kind: ClipKind) -> &LoopClip {
        if kind == ClipKind::Idle {
            return &self.idle;
        }
        self.clips.iter().find(|c| c.kind == kind).unwrap_or(&self.idle)
    }

    /// Writes the file gzip-compressed.
    pub fn save(&self, path: &Path) -> Result<()> {
        let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
        let mut gz = flate2::write::GzEncoder::new(file, flate2::Compression::best());
        gz.write_all(serde_json::to_string(self)?.as_bytes())?;
        gz.write_all(b"\n")?;
        gz.finish()?;
        Ok(())
    }
}

/// What `baseline build` is asked for.
#[derive(Clone, Debug)]
pub struct BuildOptions {
    /// One BVH file per moving kind (or directories holding exactly those).
    pub inputs: Vec<PathBuf>,
    /// The file whose stillest frame with both feet down is the standing pose (`None`: the walk
    /// clip's).
    pub idle: Option<PathBuf>,
    /// The skeleton profile of the files.
    pub profile: String,
    /// The model sidecar whose skeleton and contact thresholds the clips use.
    pub sidecar: PathBuf,
    /// The command line, recorded in the file.
    pub built_by: String,
}

/// Rounds to 1e-4 (a tenth of a millimetre, or of a milliradian): keeps the file small.
fn round4(v: f32) -> f32 {
    (v * 1e4).round() / 1e4
}

/// A rotation as stored: sign-normalised (w >= 0) and rounded.
fn stored(q: Quat) -> [f32; 4] {
    let q = if q.w < 0.0 { -q } else { q };
    q.to_array().map(round4)
}

/// The angle between two rotations (rad).
fn angle_between(a: Quat, b: Quat) -> f32 {
    2.0 * a.dot(b).abs().min(1.0).acos()
}

/// Frames where a foot's contact begins (its label turns on).
fn strikes(clip: &Clip, side: usize) -> Vec<usize> {
    (1..clip.frames.len())
        .filter(|&t| clip.frames[t].feet[side].is_some() && clip.frames[t - 1].feet[side].is_none())
        .collect()
}

/// How much two frames of a clip differ as poses: joint rotation angles (root relative to its
/// avatar frame) plus the pelvis height difference in decimetres.
fn pose_distance(clip: &Clip, a: usize, b: usize) -> f32 {
    let (fa, fb) = (&clip.frames[a], &clip.frames[b]);
    let root_a = fa.avatar.rotation().inverse() * fa.joint_rotations[0];
    let root_b = fb.avatar.rotation().inverse() * fb.joint_rotations[0];
    let joints: f32 =
        (1..fa.joint_rotations.len()).map(|j| angle_between(fa.joint_rotations[j], fb.joint_rotations[j])).sum();
    joints + angle_between(root_a, root_b) + 10.0 * (fa.joint_positions_m[0].y - fb.joint_positions_m[0].y).abs()
}

/// The best gait cycle of a clip: from a left strike to the next, with a right strike between, at
/// steady speed (at least 85 % of the fastest cycle's), the one whose ends match best.
fn best_cycle(clip: &Clip) -> Result<(usize, usize, usize)> {
    let left = strikes(clip, 0);
    let right = strikes(clip, 1);
    let mut candidates = Vec::new();
    for pair in left.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        let Some(&r) = right.iter().find(|&&r| r > a && r < b) else {
            continue;
        };
        if !(12..=60).contains(&(b - a)) {
            continue;
        }
        let travel = clip.frames[b].avatar.origin_m - clip.frames[a].avatar.origin_m;
        let speed = travel.length() * clip.fps / (b - a) as f32;
        candidates.push((a, b, r, speed));
    }
    let fastest = candidates.iter().map(|c| c.3).fold(0.0, f32::max);
    candidates
        .iter()
        .filter(|c| c.3 >= 0.85 * fastest)
        .min_by(|x, y| pose_distance(clip, x.0, x.1).total_cmp(&pose_distance(clip, y.0, y.1)))
        .map(|&(a, b, r, _)| (a, b, r))
        .with_context(|| {
            format!(
                "{}: no gait cycle (left strike, right strike, left strike, 12-60 frames) found; left strikes at {left:?}, right at {right:?}",
                clip.name
            )
        })
}

/// Cuts the cycle `[a, b)` out of a clip (see the module documentation).
fn loop_clip(clip: &Clip, kind: ClipKind, source: String, (a, b, r): (usize, usize, usize)) -> LoopClip {
    let n = b - a;
    let start_heading = clip.frames[a].avatar.heading_rad;
    let turn = wrap_angle(clip.frames[b].avatar.heading_rad - start_heading);
    let heading = |i: usize| start_heading + turn * i as f32 / n as f32;
    // Pelvis path in the turning cycle frame, integrated step by step.
    let mut path = vec![Vec2::ZERO];
    for i in 0..n {
        let world = clip.frames[a + i + 1].avatar.origin_m - clip.frames[a + i].avatar.origin_m;
        let local = Quat::from_rotation_y(-heading(i)) * glam::Vec3::new(world.x, 0.0, world.y);
        path.push(path[i] + Vec2::new(local.x, local.z));
    }
    // Straighten: the mean travel along the kind's direction.
    let travel = path[n];
    let turn_path = kind.direction().to_angle() - travel.to_angle();
    let path: Vec<Vec2> = path.iter().map(|p| Vec2::from_angle(turn_path).rotate(*p)).collect();
    // The body turns with its path (a yaw by -angle turns the ground plane's (x, z) by +angle),
    // so stance feet stay planted.
    let rotations_at = |t: usize, h: f32| -> Vec<Quat> {
        let mut q = clip.frames[t].joint_rotations.clone();
        q[0] = Quat::from_rotation_y(-turn_path - h) * q[0];
        q
    };
    let first = rotations_at(a, heading(0));
    let last = rotations_at(b, heading(n));
    let seam: Vec<Quat> = first
        .iter()
        .zip(&last)
        .map(|(f, l)| {
            let l = if f.dot(*l) < 0.0 { -*l } else { *l };
            (*f * l.inverse()).normalize()
        })
        .collect();
    let height_seam = clip.frames[a].joint_positions_m[0].y - clip.frames[b].joint_positions_m[0].y;
    let mut rotations = Vec::with_capacity(n);
    let mut heights = Vec::with_capacity(n);
    for i in 0..n {
        let w = i as f32 / n as f32;
        let q = rotations_at(a + i, heading(i));
        rotations.push(q.iter().zip(&seam).map(|(q, s)| stored(Quat::IDENTITY.slerp(*s, w) * *q)).collect());
        heights.push(round4(clip.frames[a + i].joint_positions_m[0].y + height_seam * w));
    }
    LoopClip {
        kind,
        source,
        first_source_frame: a,
        frames: n,
        right_strike_frame: (r - a) as f32,
        path_m: path.iter().map(|p| [round4(p.x), round4(p.y)]).collect(),
        pelvis_height_m: heights,
        rotations,
    }
}

/// The standing pose: the walk clip's stillest frame with both feet down.
fn idle_clip(clip: &Clip, source: String) -> Result<LoopClip> {
    let still = (1..clip.frames.len())
        .filter(|&t| clip.frames[t].feet.iter().all(Option::is_some))
        .min_by(|&x, &y| {
            let speed = |t: usize| (clip.frames[t].avatar.origin_m - clip.frames[t - 1].avatar.origin_m).length();
            speed(x).total_cmp(&speed(y))
        })
        .with_context(|| format!("{}: no frame with both feet down", clip.name))?;
    let f = &clip.frames[still];
    let mut q = f.joint_rotations.clone();
    q[0] = f.avatar.rotation().inverse() * q[0];
    Ok(LoopClip {
        kind: ClipKind::Idle,
        source,
        first_source_frame: still,
        frames: 1,
        right_strike_frame: 0.5,
        path_m: vec![[0.0, 0.0]; 2],
        pelvis_height_m: vec![round4(f.joint_positions_m[0].y)],
        rotations: vec![q.into_iter().map(stored).collect()],
    })
}

/// `baseline build`: one cycle per kind from the given files, posed on the sidecar's skeleton.
pub fn build(options: &BuildOptions) -> Result<ClipSet> {
    let text = std::fs::read_to_string(&options.sidecar)
        .with_context(|| format!("cannot read the model sidecar {}", options.sidecar.display()))?;
    let sidecar = ModelSidecar::from_json(&text).with_context(|| format!("{}", options.sidecar.display()))?;
    let record = sidecar.manifest.skeleton.clone();
    let skeleton = record.skeleton();
    let thresholds = sidecar.manifest.contact.thresholds;
    let profile = SkeletonProfile::resolve(&options.profile)?;
    let files = collect_bvh_files(&options.inputs)?;
    let mut clips: Vec<(LoopClip, Clip)> = Vec::new();
    for path in &files {
        let name = file_name(path);
        let Some(kind) = ClipKind::from_content(content_of(&name)) else {
            bail!(
                "{name}: its content `{}` is not a kind the baseline plays (walk, walk-back, walk-left, walk-right, run, dash)",
                content_of(&name)
            );
        };
        if let Some((other, _)) = clips.iter().find(|(c, _)| c.kind == kind) {
            bail!("{name} and {} are both {kind:?} clips; give one file per kind", other.source);
        }
        let motion = load_motion(path, &profile).map_err(anyhow::Error::msg)?;
        if motion.skeleton.names != skeleton.names {
            bail!("{name}: its joints differ from the model's skeleton ({})", skeleton.names.join(", "));
        }
        let clip = Clip::from_motion(&name, &motion, &skeleton, record.roles, thresholds);
        // A sprinting foot never gets as slow as the contact threshold at 30 fps: find its
        // strikes with looser speed limits.
        let mut cycle = best_cycle(&clip);
        for looser in [2.0, 4.0, 8.0] {
            if cycle.is_ok() {
                break;
            }
            let loose = ContactThresholds { speed_m_per_s: thresholds.speed_m_per_s * looser, ..thresholds };
            cycle = best_cycle(&Clip::from_motion(&name, &motion, &skeleton, record.roles, loose)).or(cycle);
        }
        let cycle = cycle?;
        clips.push((loop_clip(&clip, kind, name, cycle), clip));
    }
    for kind in ClipKind::MOVING {
        if !clips.iter().any(|(c, _)| c.kind == kind) {
            bail!("no {kind:?} clip among the inputs; give one BVH file per kind");
        }
    }
    let (_, walk) = clips.iter().find(|(c, _)| c.kind == ClipKind::Walk).context("a walk clip")?;
    let fps = walk.fps;
    let idle = match &options.idle {
        None => idle_clip(walk, walk.name.clone())?,
        Some(path) => {
            let name = file_name(path);
            let motion = load_motion(path, &profile).map_err(anyhow::Error::msg)?;
            if motion.skeleton.names != skeleton.names {
                bail!("{name}: its joints differ from the model's skeleton ({})", skeleton.names.join(", "));
            }
            idle_clip(&Clip::from_motion(&name, &motion, &skeleton, record.roles, thresholds), name.clone())?
        }
    };
    clips.sort_by_key(|(c, _)| ClipKind::MOVING.iter().position(|k| *k == c.kind));
    Ok(ClipSet {
        format: CLIPS_FORMAT.into(),
        format_version: CLIPS_FORMAT_VERSION,
        attribution: if profile.attribution.is_empty() {
            "Bandai-Namco-Research-Motiondataset, Bandai Namco Research Inc. (2022)".into()
        } else {
            profile.attribution.clone()
        },
        licence: if profile.licence.is_empty() { "CC BY-NC 4.0".into() } else { profile.licence.clone() },
        built_by: options.built_by.clone(),
        fps,
        skeleton: record,
        contact: thresholds,
        idle,
        clips: clips.into_iter().map(|(c, _)| c).collect(),
    })
}

/// One line per clip for people: kind, source, frames, speed.
pub fn describe(set: &ClipSet) -> String {
    let mut text = String::new();
    for clip in std::iter::once(&set.idle).chain(&set.clips) {
        text += &format!(
            "{:<11} {:<40} frames {:>3} (from {:>3})  {:.2} m/s\n",
            format!("{:?}", clip.kind),
            clip.source,
            clip.frames,
            clip.first_source_frame,
            clip.speed_m_per_s(set.fps)
        );
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn another_format_or_version_is_refused_saying_which() {
        let err = ClipSet::from_json(r#"{"format":"touchwalker-joystick-clips","format_version":2}"#).unwrap_err();
        let text = err.to_string();
        assert!(text.contains("v2") && text.contains("v1") && text.contains("baseline build"), "{text}");
        let err = ClipSet::from_json(r#"{"format":"touchwalker-model"}"#).unwrap_err().to_string();
        assert!(err.contains("touchwalker-model"), "{err}");
    }

    #[test]
    fn kinds_come_from_bandai_content_names() {
        assert_eq!(ClipKind::from_content("walk-left"), Some(ClipKind::WalkLeft));
        assert_eq!(ClipKind::from_content("walk-turn-left"), None);
        assert_eq!(ClipKind::WalkLeft.direction(), Vec2::X, "the avatar's left is +x");
    }
}
