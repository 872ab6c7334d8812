//! The MotionNet feature layout — the one source of truth for what x_t and y_t hold. The dataset
//! builder and the runtime both fill vectors with the functions here; the Python trainer only
//! reads the layout from the dataset manifest.
//!
//! Everything is expressed in the avatar frame {t} (see [`crate::avatar`]), k = 5:
//!
//! x_t = [f_{t-4..t+1}, d_{t+1}, r_{t-5..t}, c_{t-5..t}]
//! - `f`: per frame (oldest first) and foot (left, right): stance position (x, z), its velocity
//!   (x, z) by finite difference, contact (1). A swing foot is all zeros; the velocity is zero
//!   unless the foot was in contact on the frame before too.
//! - `d`: the desired facing of {t+1}: (sin Δ, cos Δ) of the heading change Δ.
//! - `r`: per frame, the avatar frame's origin (x, z) and facing (sin Δ, cos Δ) relative to {t}.
//! - `c`: per frame, all joint positions (x, y, z), then all joint rotations in 6D (the root's
//!   relative to {t}, the others local to their parent).
//!
//! y_t = [r_{t+1}, o_{t+1}, h_{t+1}, v_{t+1}]
//! - `r`: the next avatar frame's origin (x, z) and facing (sin Δ, cos Δ) in {t};
//! - `o`: the next joint rotations in 6D (as in `c`); `h`: the next root height (m);
//! - `v`: the next joint velocities (m/s, in {t}).

use glam::{Quat, Vec2, Vec3};
use serde::{Deserialize, Serialize};

use crate::avatar::AvatarFrame;
use crate::profile::JointRoles;
use crate::rotation::{quat_from_6d, quat_to_6d};
use crate::skeleton::{Skeleton, fk_rigid};

/// History length minus one: the paper's k.
pub const K: usize = 5;
/// Frames of history kept: k + 1.
pub const HISTORY: usize = K + 1;
/// Values per foot per frame in `f`.
pub const FOOT_VALUES: usize = 5;
/// Layout version; part of the layout hash.
pub const LAYOUT_VERSION: u32 = 1;

/// One frame of motion in world space: what the history holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameState {
    /// `world_from_avatar` of this frame.
    pub avatar: AvatarFrame,
    /// World joint positions (metres).
    pub joint_positions_m: Vec<Vec3>,
    /// Joint rotations: the root's in world space, the others local.
    pub joint_rotations: Vec<Quat>,
    /// Stance position of each foot `[left, right]` on the ground (world x, z); `None` in swing.
    pub feet: [Option<Vec2>; 2],
}

impl FrameState {
    /// This frame with world space replaced by `frame`'s local space (so `frame` becomes the
    /// world origin facing +Z).
    pub fn relative_to(&self, frame: &AvatarFrame) -> FrameState {
        let (origin_m, heading) = frame.relative(&self.avatar);
        let turn = frame.rotation().inverse();
        let mut joint_rotations = self.joint_rotations.clone();
        joint_rotations[0] = turn * joint_rotations[0];
        FrameState {
            avatar: AvatarFrame { origin_m, heading_rad: heading },
            joint_positions_m: self.joint_positions_m.iter().map(|p| frame.local_from_world_point(*p)).collect(),
            joint_rotations,
            feet: self.feet.map(|f| f.map(|p| frame.local_from_world_ground(p))),
        }
    }

    /// This frame (given in `frame`'s local space) in world space: the inverse of [`Self::relative_to`].
    pub fn placed_in(&self, frame: &AvatarFrame) -> FrameState {
        let (origin_m, heading_rad) =
            (frame.world_from_local_ground(self.avatar.origin_m), frame.heading_rad + self.avatar.heading_rad);
        let mut joint_rotations = self.joint_rotations.clone();
        joint_rotations[0] = frame.rotation() * joint_rotations[0];
        FrameState {
            avatar: AvatarFrame { origin_m, heading_rad: crate::rotation::wrap_angle(heading_rad) },
            joint_positions_m: self.joint_positions_m.iter().map(|p| frame.world_from_local_point(*p)).collect(),
            joint_rotations,
            feet: self.feet.map(|f| f.map(|p| frame.world_from_local_ground(p))),
        }
    }
}

/// A named run of values in a feature vector.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Segment {
    /// Short name (`f`, `d`, `r`, `c`, `o`, `h`, `v`).
    pub name: String,
    /// First index.
    pub offset: usize,
    /// Number of values.
    pub size: usize,
    /// What the values are.
    pub description: String,
    /// Equal blocks the segment is made of, one per frame, oldest first (k+1 for the history
    /// segments, 1 for the others).
    pub frames: usize,
    /// What one frame's block holds, offsets from the block's start.
    pub parts: Vec<Part>,
}

/// A named run of values inside one frame's block of a [`Segment`] (or inside a larger part).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Part {
    /// Short name (`left`, `position`, `rotations`, ...).
    pub name: String,
    /// First index, from the start of the enclosing block.
    pub offset: usize,
    /// Number of values (per-joint parts: joints x values per joint).
    pub size: usize,
    /// Finer parts, offsets from this part's start.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub parts: Vec<Part>,
}

/// The layout of x_t and y_t for one skeleton.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureLayout {
    /// Layout version.
    pub version: u32,
    /// The paper's k.
    pub k: usize,
    /// Joint names in feature order.
    pub joints: Vec<String>,
    /// Segments of x_t.
    pub input: Vec<Segment>,
    /// Segments of y_t.
    pub output: Vec<Segment>,
}

/// Parts laid end to end from offset 0.
fn parts(list: &[(&str, usize, Vec<Part>)]) -> Vec<Part> {
    let mut offset = 0;
    list.iter()
        .map(|(name, size, inner)| {
            let p = Part { name: (*name).into(), offset, size: *size, parts: inner.clone() };
            offset += size;
            p
        })
        .collect()
}

/// Segments laid end to end: (name, frames, description, one frame's parts); each size is
/// `frames` times the parts' total.
fn segments(list: Vec<(&str, usize, &str, Vec<Part>)>) -> Vec<Segment> {
    let mut offset = 0;
    list.into_iter()
        .map(|(name, frames, description, parts)| {
            let size = frames * parts.iter().map(|p| p.size).sum::<usize>();
            let s = Segment { name: name.into(), offset, size, description: description.into(), frames, parts };
            offset += size;
            s
        })
        .collect()
}

impl FeatureLayout {
    /// The layout for a skeleton with these joint names.
    pub fn new(joints: &[String]) -> Self {
        let j = joints.len();
        let foot = parts(&[("position", 2, vec![]), ("velocity", 2, vec![]), ("contact", 1, vec![])]);
        let frame = || parts(&[("origin", 2, vec![]), ("facing", 2, vec![])]);
        let input = segments(vec![
            (
                "f",
                HISTORY,
                "frames t-4..t+1 x feet (L,R) x [px, pz, vx, vz, contact]",
                parts(&[("left", FOOT_VALUES, foot.clone()), ("right", FOOT_VALUES, foot)]),
            ),
            ("d", 1, "desired facing of {t+1}: [sin, cos] of the heading change", parts(&[("facing", 2, vec![])])),
            ("r", HISTORY, "frames t-5..t x [px, pz, sin, cos] of the avatar frame", frame()),
            (
                "c",
                HISTORY,
                "frames t-5..t x (joints x [x, y, z], then joints x 6D rotation)",
                parts(&[("positions", j * 3, vec![]), ("rotations", j * 6, vec![])]),
            ),
        ]);
        let output = segments(vec![
            ("r", 1, "{t+1} in {t}: [px, pz, sin, cos]", frame()),
            ("o", 1, "joints x 6D rotation at t+1", parts(&[("rotations", j * 6, vec![])])),
            ("h", 1, "root height at t+1 (m)", parts(&[("height", 1, vec![])])),
            ("v", 1, "joints x velocity at t+1 (m/s)", parts(&[("velocities", j * 3, vec![])])),
        ]);
        Self { version: LAYOUT_VERSION, k: K, joints: joints.to_vec(), input, output }
    }

    /// Number of joints.
    pub fn joint_count(&self) -> usize {
        self.joints.len()
    }

    /// Length of x_t.
    pub fn input_size(&self) -> usize {
        self.input.iter().map(|s| s.size).sum()
    }

    /// Length of y_t.
    pub fn output_size(&self) -> usize {
        self.output.iter().map(|s| s.size).sum()
    }

    /// The segment called `name` of x_t (`input`) or y_t.
    pub fn segment(&self, input: bool, name: &str) -> &Segment {
        let list = if input { &self.input } else { &self.output };
        list.iter().find(|s| s.name == name).unwrap_or_else(|| panic!("no segment `{name}` in the layout"))
    }

    /// A stable hash of everything that fixes the meaning of each value (FNV-1a, hex). The parts
    /// follow from the version, k and the joints, so they are not hashed again.
    pub fn hash(&self) -> String {
        let mut text = format!("touchwalker-features v{} k={} joints={};", self.version, self.k, self.joints.join(","));
        for s in self.input.iter().chain(&self.output) {
            text += &format!("{}@{}+{}:{};", s.name, s.offset, s.size, s.description);
        }
        text +=
            "avatar: x=right hip->left hip, z=x cross y=facing; 6d=matrix columns 0,1; root rotation relative to {t}";
        let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
        for byte in text.bytes() {
            hash ^= u64::from(byte);
            hash = hash.wrapping_mul(0x0100_0000_01b3);
        }
        format!("{hash:016x}")
    }

    /// A human-readable table of the layout.
    pub fn describe(&self) -> String {
        let mut out = format!(
            "MotionNet feature layout v{} (k = {}, {} joints, hash {})\n",
            self.version,
            self.k,
            self.joint_count(),
            self.hash()
        );
        for (title, list, size) in [("x_t", &self.input, self.input_size()), ("y_t", &self.output, self.output_size())]
        {
            out += &format!("{title}: {size} values\n");
            for s in list {
                out += &format!("  {:<2} offset {:>5} size {:>5}  {}\n", s.name, s.offset, s.size, s.description);
            }
        }
        out
    }
}

fn push_ground(out: &mut Vec<f32>, v: Vec2) {
    out.extend_from_slice(&[v.x, v.y]);
}

fn foot_values(frame: &AvatarFrame, now: Option<Vec2>, before: Option<Vec2>, fps: f32, out: &mut Vec<f32>) {
    match now {
        Some(p) => {
            let local = frame.local_from_world_ground(p);
            push_ground(out, local);
            let velocity = before.map(|b| (local - frame.local_from_world_ground(b)) * fps).unwrap_or(Vec2::ZERO);
            push_ground(out, velocity);
            out.push(1.0);
        }
        None => out.extend_from_slice(&[0.0; FOOT_VALUES]),
    }
}

fn root_rotation_in(frame: &AvatarFrame, world_rotation: Quat) -> Quat {
    frame.rotation().inverse() * world_rotation
}

/// Fills x_t from the history (oldest first, `history[K]` is frame t), the stance feet of t+1
/// (world ground positions) and the desired heading change from t to t+1.
pub fn build_input(history: &[FrameState], next_feet: [Option<Vec2>; 2], turn_rad: f32, fps: f32, out: &mut Vec<f32>) {
    assert_eq!(history.len(), HISTORY, "history must hold k + 1 frames");
    let frame = history[K].avatar;
    for i in 0..HISTORY {
        let (now, before) = if i == K { (next_feet, history[K].feet) } else { (history[i + 1].feet, history[i].feet) };
        for side in 0..2 {
            foot_values(&frame, now[side], before[side], fps, out);
        }
    }
    out.extend_from_slice(&[turn_rad.sin(), turn_rad.cos()]);
    for past in history {
        let (origin, turn) = frame.relative(&past.avatar);
        out.extend_from_slice(&[origin.x, origin.y, turn.sin(), turn.cos()]);
    }
    for past in history {
        for p in &past.joint_positions_m {
            out.extend_from_slice(&frame.local_from_world_point(*p).to_array());
        }
        for (j, q) in past.joint_rotations.iter().enumerate() {
            let q = if j == 0 { root_rotation_in(&frame, *q) } else { *q };
            out.extend_from_slice(&quat_to_6d(q));
        }
    }
}

/// Fills y_t: frame t+1 (`next`) seen from frame t (`current`). The root is joint 0.
pub fn build_target(current: &FrameState, next: &FrameState, fps: f32, out: &mut Vec<f32>) {
    let frame = current.avatar;
    let (origin, turn) = frame.relative(&next.avatar);
    out.extend_from_slice(&[origin.x, origin.y, turn.sin(), turn.cos()]);
    for (j, q) in next.joint_rotations.iter().enumerate() {
        let q = if j == 0 { root_rotation_in(&frame, *q) } else { *q };
        out.extend_from_slice(&quat_to_6d(q));
    }
    out.push(next.joint_positions_m[0].y);
    for (a, b) in current.joint_positions_m.iter().zip(&next.joint_positions_m) {
        out.extend_from_slice(&frame.local_from_world_vector((*b - *a) * fps).to_array());
    }
}

/// y_t decoded: the network's prediction for frame t+1, in {t}.
#[derive(Clone, Debug, PartialEq)]
pub struct Prediction {
    /// Next avatar origin (x, z) in {t}.
    pub origin_m: Vec2,
    /// Next heading relative to {t}.
    pub turn_rad: f32,
    /// Joint rotations: the root's relative to {t}, the others local.
    pub rotations: Vec<Quat>,
    /// Root height (m).
    pub root_height_m: f32,
    /// Joint velocities in {t} (m/s).
    pub velocities: Vec<Vec3>,
}

/// Plausibility bounds on one frame's prediction; anything outside is refused.
pub const MAX_STEP_M: f32 = 1.0;
/// Highest plausible root height (m).
pub const MAX_ROOT_HEIGHT_M: f32 = 3.0;
/// Fastest plausible joint (m/s); faster predicted velocities are clamped to it.
pub const MAX_JOINT_SPEED_M_PER_S: f32 = 40.0;

/// Decodes y_t; an error names the first non-finite or implausible part.
pub fn decode_output(layout: &FeatureLayout, y: &[f32]) -> Result<Prediction, String> {
    if y.len() != layout.output_size() {
        return Err(format!("output has {} values, the layout {}", y.len(), layout.output_size()));
    }
    if let Some(i) = y.iter().position(|v| !v.is_finite()) {
        return Err(format!("output value {i} is not finite"));
    }
    let j = layout.joint_count();
    let r = &y[..4];
    let origin_m = Vec2::new(r[0], r[1]);
    if origin_m.length() > MAX_STEP_M {
        return Err(format!("root step of {:.2} m in one frame", origin_m.length()));
    }
    let o = &y[4..4 + 6 * j];
    let rotations = (0..j)
        .map(|i| {
            quat_from_6d(&o[6 * i..6 * i + 6])
                .ok_or_else(|| format!("rotation of joint `{}` is degenerate", layout.joints[i]))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let root_height_m = y[4 + 6 * j];
    if !(-MAX_ROOT_HEIGHT_M..=MAX_ROOT_HEIGHT_M).contains(&root_height_m) {
        return Err(format!("root height {root_height_m:.2} m"));
    }
    let v = &y[5 + 6 * j..];
    // The predicted velocities do not pose the body, so a wild one is clamped, not refused.
    let velocities: Vec<Vec3> =
        v.chunks_exact(3).map(|c| Vec3::new(c[0], c[1], c[2]).clamp_length_max(MAX_JOINT_SPEED_M_PER_S)).collect();
    Ok(Prediction { origin_m, turn_rad: r[2].atan2(r[3]), rotations, root_height_m, velocities })
}

/// The world-space frame a prediction describes: the root placed at the predicted origin and
/// height, the body posed by FK, the new avatar frame taken from the posed hips.
pub fn frame_from_prediction(
    current: &AvatarFrame,
    prediction: &Prediction,
    skeleton: &Skeleton,
    roles: JointRoles,
    feet: [Option<Vec2>; 2],
) -> FrameState {
    let mut rotations = prediction.rotations.clone();
    rotations[0] = current.rotation() * rotations[0];
    let root = current.world_from_local_point(Vec3::new(
        prediction.origin_m.x,
        prediction.root_height_m,
        prediction.origin_m.y,
    ));
    let global = fk_rigid(skeleton, root, &rotations);
    let p = &global.positions_m;
    FrameState {
        avatar: AvatarFrame::from_hips(p[roles.pelvis], p[roles.hips[0]], p[roles.hips[1]]),
        joint_positions_m: global.positions_m,
        joint_rotations: rotations,
        feet,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clip::Clip;
    use crate::profile::SkeletonProfile;
    use std::path::Path;

    fn clip() -> (Clip, Skeleton, JointRoles) {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../shared/data/bandai-namco-locomotion/dataset-1_walk_normal_001.bvh.gz");
        let profile = SkeletonProfile::resolve("bandai").unwrap();
        let motion = profile.motion_from_bvh(&crate::bvh::read_bvh_file(&path).unwrap()).unwrap();
        let roles = profile.roles(&motion.skeleton).unwrap();
        (Clip::from_motion("walk", &motion, &motion.skeleton, roles, Default::default()), motion.skeleton, roles)
    }

    #[test]
    fn relative_to_and_placed_in_are_inverse() {
        let (clip, _, _) = clip();
        let (a, frame) = (&clip.frames[40], clip.frames[37].avatar);
        let back = a.relative_to(&frame).placed_in(&frame);
        for (p, q) in a.joint_positions_m.iter().zip(&back.joint_positions_m) {
            assert!((*p - *q).length() < 1e-4);
        }
        assert!(a.joint_rotations[0].dot(back.joint_rotations[0]).abs() > 1.0 - 1e-6);
        let local = a.relative_to(&a.avatar);
        assert!(local.avatar.origin_m.length() < 1e-4 && local.avatar.heading_rad.abs() < 1e-5);
    }

    #[test]
    fn layout_sizes_and_hash() {
        let names: Vec<String> = (0..21).map(|i| format!("j{i}")).collect();
        let layout = FeatureLayout::new(&names);
        assert_eq!(layout.input_size(), 60 + 2 + 24 + 6 * 21 * 9);
        assert_eq!(layout.output_size(), 4 + 126 + 1 + 63);
        assert_eq!(layout.segment(true, "c").offset, 86);
        let mut other = names.clone();
        other[3] = "renamed".into();
        assert_ne!(layout.hash(), FeatureLayout::new(&other).hash());
        assert!(layout.describe().contains("offset    86"));
        let c = layout.segment(true, "c");
        assert_eq!((c.frames, c.parts[1].offset, c.parts[1].size), (HISTORY, 21 * 3, 21 * 6));
        let f = layout.segment(true, "f");
        assert_eq!(
            (f.parts[1].offset, f.parts[1].parts[2].name.as_str(), f.parts[1].parts[2].offset),
            (5, "contact", 4)
        );
    }

    #[test]
    fn target_decodes_back_to_the_next_frame() {
        let (clip, skeleton, roles) = clip();
        let layout = FeatureLayout::new(&skeleton.names);
        for t in [10, 50, 120] {
            let (current, next) = (&clip.frames[t], &clip.frames[t + 1]);
            let mut y = Vec::new();
            build_target(current, next, clip.fps, &mut y);
            assert_eq!(y.len(), layout.output_size());
            let prediction = decode_output(&layout, &y).unwrap();
            let rebuilt = frame_from_prediction(&current.avatar, &prediction, &skeleton, roles, next.feet);
            for (a, b) in rebuilt.joint_positions_m.iter().zip(&next.joint_positions_m) {
                assert!((*a - *b).length() < 1e-4, "{a} vs {b}");
            }
            assert!((rebuilt.avatar.heading_rad - next.avatar.heading_rad).abs() < 1e-4);
        }
    }

    #[test]
    fn input_puts_frame_t_at_the_origin_and_zeroes_swing_feet() {
        let (clip, skeleton, _) = clip();
        let layout = FeatureLayout::new(&skeleton.names);
        let t = 60;
        let mut x = Vec::new();
        build_input(&clip.frames[t - K..=t], clip.frames[t + 1].feet, 0.1, clip.fps, &mut x);
        assert_eq!(x.len(), layout.input_size());
        let r = layout.segment(true, "r");
        assert_eq!(&x[r.offset + 4 * K..r.offset + 4 * K + 4], &[0.0, 0.0, 0.0, 1.0]);
        let d = layout.segment(true, "d");
        assert!((x[d.offset] - 0.1f32.sin()).abs() < 1e-7);
        let f = &x[..HISTORY * 2 * FOOT_VALUES];
        for foot in f.chunks_exact(FOOT_VALUES) {
            if foot[4] == 0.0 {
                assert_eq!(foot, &[0.0; FOOT_VALUES]);
            } else {
                assert!(foot[2].hypot(foot[3]) < 0.24 * 1.01 + 0.5, "a stance foot barely moves: {foot:?}");
            }
        }
        assert!(decode_output(&layout, &vec![f32::NAN; layout.output_size()]).unwrap_err().contains("not finite"));
    }
}
