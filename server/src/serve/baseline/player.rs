//! [`ClipSource`]: the virtual-joystick baseline as a [`MotionSource`] — what a game engine's
//! locomotion blend space does with a movement stick. It owns each joystick session's playback
//! state ([`ClipState`]) and turns a stick deflection and a facing turn into the next pose.
//!
//! Per step:
//! 1. The stick (avatar frame: x = left, z = front; length = deflection) asks for a velocity:
//!    half deflection is the walk clips' speed in that direction, full deflection forward is the
//!    dash's (the run's in between), full deflection sideways or backwards
//!    [`SIDE_TOP_RATE`] times the walk's. The played velocity follows it with time constant
//!    [`VELOCITY_TIME_CONSTANT_SECS`].
//! 2. The played velocity picks the clips: the two walk clips whose directions surround it
//!    (forward or backward, and left or right), weighted so that their blended travel points
//!    exactly along it; forward, the walk, run and dash clips are blended to the asked speed.
//!    Below half the walk speed the standing pose fades in.
//!    The pose's clip weights follow these with time constant [`WEIGHT_TIME_CONSTANT_SECS`]
//!    (the crossfade).
//! 3. All clips share one phase (left-foot strike at 0, right-foot strike at 0.5), advanced at
//!    the blend's cycle rate times a playback rate that follows the asked speed within
//!    [`RATE_RANGE`]; so blended clips put their feet down together, and starting, stopping and
//!    turning the stick are crossfades between phase-matched poses, never jumps.
//! 4. Root motion is the played velocity, modulated within the cycle by the blended clips' own
//!    pelvis speed (their path over the phase step against its mean); the facing turn (clamped
//!    like MotionNet's) turns the control frame and the body with it.
//!
//! The pose's `avatar` is the control frame the stick is read in: origin under the pelvis,
//! heading the one the facing stick steers. The body may face elsewhere: Bandai's `walk-left` and
//! `walk-right` clips walk facing the way they go (the data has no sideways steps), so moving
//! sideways turns the body toward the travel as the capture did. Contacts are labelled on the
//! result like MotionNet's (foot point low and slow).

use glam::{Quat, Vec2, Vec3};
use touchwalker_motion::contact::{ContactThresholds, foot_point};
use touchwalker_motion::profile::JointRoles;
use touchwalker_motion::rotation::wrap_angle;
use touchwalker_motion::skeleton::fk_rigid;
use touchwalker_motion::{AvatarFrame, Skeleton};
use touchwalker_proto::{Condition, ModelInfo, StickSpeeds};

use super::clips::{ClipKind, ClipSet, LoopClip};
use crate::runtime::{PoseFrame, Relocation, StepError, StepInput, StepTimings};
use crate::serve::adapter::{MAX_STICK_LENGTH, skeleton_info};
use crate::serve::source::Snapshot;
use crate::serve::{MotionSource, SourceInfo};

/// How fast the played velocity follows the asked one (s): 90 % of a change in about 2.3 of these.
pub const VELOCITY_TIME_CONSTANT_SECS: f32 = 0.12;
/// How fast the pose's clip weights follow the played velocity's (s): the crossfade.
pub const WEIGHT_TIME_CONSTANT_SECS: f32 = 0.15;
/// The playback rates a clip may be played at (slower or faster than captured).
pub const RATE_RANGE: (f32, f32) = (0.6, 1.3);
/// Full sideways or backwards deflection asks for this many times the walk clip's speed.
pub const SIDE_TOP_RATE: f32 = 1.25;
/// A played speed below this (m/s) is standing.
const STOPPED_M_PER_S: f32 = 0.02;

/// One clip decoded for playing.
#[derive(Clone, Debug)]
struct Cycle {
    frames: usize,
    right_strike: f32,
    path_m: Vec<Vec2>,
    heights_m: Vec<f32>,
    rotations: Vec<Vec<Quat>>,
    duration_secs: f32,
    /// Travel over one cycle (m).
    travel_m: f32,
}

impl Cycle {
    fn new(clip: &LoopClip, fps: f32) -> Self {
        Self {
            frames: clip.frames,
            right_strike: clip.right_strike_frame.clamp(0.5, clip.frames as f32 - 0.5),
            path_m: clip.path_m.iter().map(|p| Vec2::from_array(*p)).collect(),
            heights_m: clip.pelvis_height_m.clone(),
            rotations: clip
                .rotations
                .iter()
                .map(|f| f.iter().map(|q| Quat::from_array(*q).normalize()).collect())
                .collect(),
            duration_secs: clip.duration_secs(fps),
            travel_m: clip.path_m.last().map_or(0.0, |p| Vec2::from_array(*p).length()),
        }
    }

    /// The (fractional) frame at `phase` in [0, 1): strikes at 0 and 0.5 land on the clip's.
    fn frame_at(&self, phase: f32) -> f32 {
        let n = self.frames as f32;
        if phase < 0.5 {
            2.0 * phase * self.right_strike
        } else {
            self.right_strike + (2.0 * phase - 1.0) * (n - self.right_strike)
        }
    }

    /// The pelvis path at a fractional frame in [0, frames].
    fn path_at(&self, frame: f32) -> Vec2 {
        let i = (frame.floor() as usize).min(self.frames.saturating_sub(1));
        let t = frame - i as f32;
        self.path_m[i].lerp(self.path_m[i + 1], t)
    }

    /// Pelvis travel from phase `from` to `from + step` (step < 1), across the seam if need be.
    fn travel(&self, from: f32, step: f32) -> Vec2 {
        let to = from + step;
        let start = self.path_at(self.frame_at(from));
        if to < 1.0 {
            self.path_at(self.frame_at(to)) - start
        } else {
            self.path_m[self.frames] - start + self.path_at(self.frame_at(to - 1.0))
        }
    }

    /// Adds `weight` times this clip's pose at `phase` to the accumulators.
    fn accumulate(&self, phase: f32, weight: f32, rotations: &mut [Quat], height_m: &mut f32) {
        let frame = self.frame_at(phase);
        let i = (frame.floor() as usize) % self.frames;
        let j = (i + 1) % self.frames;
        let t = frame - frame.floor();
        *height_m += weight * (self.heights_m[i] + (self.heights_m[j] - self.heights_m[i]) * t);
        for (acc, (a, b)) in rotations.iter_mut().zip(self.rotations[i].iter().zip(&self.rotations[j])) {
            let b = if a.dot(*b) < 0.0 { -*b } else { *b };
            let q = (*a * (1.0 - t) + b * t).normalize();
            let q = if acc.dot(q) < 0.0 { -q } else { q };
            *acc += q * weight;
        }
    }
}

/// One joystick session's playback.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct ClipState {
    steps: u64,
    /// The path heading the facing stick steers (world yaw, rad).
    heading_rad: f32,
    /// The pelvis ground position (world x, z).
    origin_m: Vec2,
    /// The velocity being played (avatar frame, m/s).
    velocity_m_per_s: Vec2,
    /// The shared gait phase in [0, 1).
    phase: f32,
    /// The last stick applied (avatar frame).
    stick: Vec2,
    /// The pose's clip weights: the standing pose, then [`ClipKind::MOVING`]; they sum to 1.
    weights: [f32; 7],
    foot_points_m: [Vec3; 2],
    pose: PoseFrame,
}

impl ClipState {
    /// The velocity being played (avatar frame: x = left, z = front; m/s).
    pub fn velocity_m_per_s(&self) -> Vec2 {
        self.velocity_m_per_s
    }

    /// The gait phase in [0, 1) (left-foot strike at 0, right at 0.5).
    pub fn phase(&self) -> f32 {
        self.phase
    }
}

/// Which clips a velocity plays and how (see the module documentation).
#[derive(Clone, Debug, Default, PartialEq)]
struct Blend {
    /// Moving clips (index into the source's cycles) and their weights, summing to 1.
    weights: Vec<(usize, f32)>,
    /// The moving clips' share of the pose (the standing pose has the rest).
    moving: f32,
    /// Playback rate.
    rate: f32,
}

impl Blend {
    /// As pose weights: the standing pose, then [`ClipKind::MOVING`].
    fn pose_weights(&self) -> [f32; 7] {
        let mut weights = [0.0; 7];
        weights[0] = 1.0 - self.moving;
        for (i, w) in &self.weights {
            weights[1 + i] = w * self.moving;
        }
        weights
    }
}

/// The virtual-joystick baseline (see the module documentation).
#[derive(Clone, Debug)]
pub struct ClipSource {
    skeleton: Skeleton,
    roles: JointRoles,
    contact: ContactThresholds,
    fps: f32,
    max_turn_rad: f32,
    idle: Cycle,
    cycles: Vec<Cycle>,
    name: String,
    hash: String,
}

impl ClipSource {
    /// A source playing `set`, turning at most `max_turn_rad` per step (MotionNet's, so both
    /// conditions turn alike); `name` is the clip file's name for the hello.
    pub fn new(set: &ClipSet, name: &str, max_turn_rad: f32) -> Self {
        let skeleton = set.skeleton.skeleton();
        let hash = format!(
            "{}-v{} {}",
            set.format,
            set.format_version,
            set.clips.iter().map(|c| c.source.as_str()).collect::<Vec<_>>().join(",")
        );
        Self {
            skeleton,
            roles: set.skeleton.roles,
            contact: set.contact,
            fps: set.fps,
            max_turn_rad,
            idle: Cycle::new(&set.idle, set.fps),
            cycles: ClipKind::MOVING.iter().map(|k| Cycle::new(set.clip(*k), set.fps)).collect(),
            name: name.to_owned(),
            hash,
        }
    }

    /// The skeleton its poses use.
    pub fn skeleton(&self) -> &Skeleton {
        &self.skeleton
    }

    fn index(kind: ClipKind) -> usize {
        ClipKind::MOVING.iter().position(|k| *k == kind).unwrap_or(0)
    }

    fn cycle(&self, kind: ClipKind) -> &Cycle {
        &self.cycles[Self::index(kind)]
    }

    /// The mean speed of a clip (m/s).
    pub fn clip_speed_m_per_s(&self, kind: ClipKind) -> f32 {
        let c = self.cycle(kind);
        c.travel_m / c.duration_secs
    }

    /// What the stick asks for along each axis at half and full deflection (for the hello).
    pub fn stick_speeds(&self) -> StickSpeeds {
        let speeds = |axis: Vec2| [0.5, 1.0].map(|d| self.asked_velocity(axis * d).length());
        StickSpeeds {
            forward: speeds(Vec2::Y),
            backward: speeds(Vec2::NEG_Y),
            left: speeds(Vec2::X),
            right: speeds(Vec2::NEG_X),
        }
    }

    /// The velocity a stick asks for (avatar frame, m/s; see the module documentation).
    pub fn asked_velocity(&self, stick: Vec2) -> Vec2 {
        let deflection = stick.length().min(1.0);
        if deflection < 1e-4 {
            return Vec2::ZERO;
        }
        let dir = stick / stick.length();
        let walk = self.natural_speed(dir, 0.0);
        let top = if dir.y > 0.0 {
            // Forward: the dash at full deflection, blended with the sideways walk's top.
            let forward = self.natural_speed(dir, 2.0);
            let (c, s) = (dir.y.abs(), dir.x.abs());
            forward * c * c + walk * SIDE_TOP_RATE * s * s
        } else {
            walk * SIDE_TOP_RATE
        };
        let speed =
            if deflection <= 0.5 { walk * deflection / 0.5 } else { walk + (top - walk) * (deflection - 0.5) / 0.5 };
        dir * speed
    }

    /// The moving clips' weights for a unit direction at forward gait `gait` (0 walk, 1 run,
    /// 2 dash), and the blend's cycle length (s) and travel per cycle (m).
    fn directional(&self, dir: Vec2, gait: f32) -> (Vec<(usize, f32)>, f32, f32) {
        let (c, s) = (dir.y.abs(), dir.x.abs());
        let mut front: Vec<(usize, f32)> = if dir.y >= 0.0 {
            let g = gait.clamp(0.0, 2.0);
            if g <= 1.0 {
                vec![(Self::index(ClipKind::Walk), 1.0 - g), (Self::index(ClipKind::Run), g)]
            } else {
                vec![(Self::index(ClipKind::Run), 2.0 - g), (Self::index(ClipKind::Dash), g - 1.0)]
            }
        } else {
            vec![(Self::index(ClipKind::WalkBack), 1.0)]
        };
        let side = Self::index(if dir.x >= 0.0 { ClipKind::WalkLeft } else { ClipKind::WalkRight });
        let front_travel: f32 = front.iter().map(|(i, w)| w * self.cycles[*i].travel_m).sum();
        let side_travel = self.cycles[side].travel_m;
        // Weights whose blended travel (orthogonal axes) points along `dir`.
        let (a, b) = (c / front_travel.max(1e-3), s / side_travel.max(1e-3));
        let (wa, wb) = (a / (a + b), b / (a + b));
        for (_, w) in &mut front {
            *w *= wa;
        }
        front.push((side, wb));
        front.retain(|(_, w)| *w > 1e-6);
        let duration: f32 = front.iter().map(|(i, w)| w * self.cycles[*i].duration_secs).sum();
        (front, duration, 1.0 / (a + b))
    }

    /// The blend's mean speed at rate 1 (m/s).
    fn natural_speed(&self, dir: Vec2, gait: f32) -> f32 {
        let (_, duration, travel) = self.directional(dir, gait);
        travel / duration.max(1e-3)
    }

    /// The clips, rate and scale that play `velocity`.
    fn blend(&self, velocity: Vec2) -> Blend {
        let speed = velocity.length();
        if speed < STOPPED_M_PER_S {
            return Blend::default();
        }
        let dir = velocity / speed;
        let mut gait = 0.0;
        if dir.y > 0.0 && self.natural_speed(dir, 0.0) < speed {
            let (mut lo, mut hi) = (0.0f32, 2.0f32);
            for _ in 0..20 {
                let mid = 0.5 * (lo + hi);
                if self.natural_speed(dir, mid) < speed {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            gait = 0.5 * (lo + hi);
        }
        let (weights, duration, travel) = self.directional(dir, gait);
        let natural = travel / duration.max(1e-3);
        let rate = (speed / natural).clamp(RATE_RANGE.0, RATE_RANGE.1);
        let walk = self.natural_speed(dir, 0.0);
        let x = (speed / (0.5 * walk)).clamp(0.0, 1.0);
        Blend { weights, moving: x * x * (3.0 - 2.0 * x), rate }
    }

    /// The pose of a state's blend at its phase, placed at its origin and heading.
    fn compose(&self, state: &ClipState, stepped: u64) -> (PoseFrame, [Vec3; 2]) {
        let joints = self.skeleton.len();
        let mut rotations = self.idle.rotations[0].clone();
        let mut height_m = 0.0;
        let mut accumulated = vec![Quat::from_xyzw(0.0, 0.0, 0.0, 0.0); joints];
        // Sign reference: the standing pose.
        for (acc, q) in accumulated.iter_mut().zip(&rotations) {
            *acc = *q * 1e-9;
        }
        self.idle.accumulate(0.0, state.weights[0], &mut accumulated, &mut height_m);
        for (cycle, w) in self.cycles.iter().zip(&state.weights[1..]) {
            if *w > 0.0 {
                cycle.accumulate(state.phase, *w, &mut accumulated, &mut height_m);
            }
        }
        for (q, acc) in rotations.iter_mut().zip(&accumulated) {
            *q = acc.normalize();
        }
        rotations[0] = Quat::from_rotation_y(state.heading_rad) * rotations[0];
        let root = Vec3::new(state.origin_m.x, height_m, state.origin_m.y);
        let global = fk_rigid(&self.skeleton, root, &rotations);
        let r = self.roles;
        let p = &global.positions_m;
        let points = [0, 1].map(|s| foot_point(p[r.feet[s]], p[r.toes[s]]));
        let contacts = [0, 1].map(|s| {
            points[s].y < self.contact.height_m
                && (points[s] - state.foot_points_m[s]).length() * self.fps < self.contact.speed_m_per_s
        });
        let avatar = AvatarFrame { origin_m: state.origin_m, heading_rad: state.heading_rad };
        let pose = PoseFrame {
            frame: stepped,
            root_position_m: root,
            root_rotation: rotations[0],
            local_rotations: rotations,
            joint_positions_m: global.positions_m,
            avatar,
            contacts,
            foot_heights_m: points.map(|p| p.y),
        };
        (pose, points)
    }

    /// Steps one state (see the module documentation).
    fn step_one(&self, state: &mut ClipState, input: &StepInput) -> Result<PoseFrame, StepError> {
        input.validate()?;
        let stick = input.stick.unwrap_or(Vec2::ZERO);
        if !stick.is_finite() || stick.length() > MAX_STICK_LENGTH {
            return Err(StepError::BadInput(format!("stick {stick} is not in the unit disk")));
        }
        let dt = 1.0 / self.fps;
        let asked = self.asked_velocity(stick);
        let follow = 1.0 - (-dt / VELOCITY_TIME_CONSTANT_SECS).exp();
        let mut velocity = state.velocity_m_per_s + (asked - state.velocity_m_per_s) * follow;
        if asked == Vec2::ZERO && velocity.length() < STOPPED_M_PER_S {
            velocity = Vec2::ZERO;
        }
        let blend = self.blend(velocity);
        let target = blend.pose_weights();
        let crossfade = 1.0 - (-dt / WEIGHT_TIME_CONSTANT_SECS).exp();
        let mut weights = [0.0; 7];
        for (w, (now, to)) in weights.iter_mut().zip(state.weights.iter().zip(&target)) {
            let next = now + (to - now) * crossfade;
            *w = if next < 1e-4 { 0.0 } else { next };
        }
        let total: f32 = weights.iter().sum();
        weights.iter_mut().for_each(|w| *w /= total.max(1e-6));
        let moving = 1.0 - weights[0];
        let turn = input.turn_rad.unwrap_or(0.0).clamp(-self.max_turn_rad, self.max_turn_rad);
        let mut next = state.clone();
        let mut modulation = 1.0;
        if moving < 1e-4 {
            next.phase = 0.0;
        } else {
            let share = |i: usize| weights[1 + i] / moving;
            let duration: f32 = self.cycles.iter().enumerate().map(|(i, c)| share(i) * c.duration_secs).sum();
            let rate = if blend.weights.is_empty() { RATE_RANGE.0 } else { blend.rate };
            let step = (rate * dt / duration.max(dt)).min(0.5);
            let (mut here, mut mean) = (Vec2::ZERO, Vec2::ZERO);
            for (i, cycle) in self.cycles.iter().enumerate() {
                here += cycle.travel(state.phase, step) * share(i);
                mean += cycle.path_m[cycle.frames] * step * share(i);
            }
            if mean.length() > 1e-4 {
                modulation = (here.length() / mean.length()).clamp(0.5, 1.5);
            }
            next.phase = (state.phase + step).fract();
        }
        let local = velocity * dt * modulation;
        // Half the turn before the move, half after: the path bends smoothly.
        let mid_heading = state.heading_rad + 0.5 * turn;
        let world = Quat::from_rotation_y(mid_heading) * Vec3::new(local.x, 0.0, local.y);
        next.origin_m = state.origin_m + Vec2::new(world.x, world.z);
        next.weights = weights;
        next.heading_rad = wrap_angle(state.heading_rad + turn);
        next.velocity_m_per_s = velocity;
        next.stick = stick;
        next.steps = state.steps + 1;
        let (pose, points) = self.compose(&next, next.steps);
        next.foot_points_m = points;
        next.pose = pose.clone();
        *state = next;
        Ok(pose)
    }
}

impl MotionSource for ClipSource {
    type State = ClipState;

    fn info(&self) -> SourceInfo {
        SourceInfo {
            model: ModelInfo { name: self.name.clone(), hash: self.hash.clone() },
            skeleton: skeleton_info(&self.skeleton, self.roles),
            fps: self.fps,
            max_turn_rad: self.max_turn_rad,
            stick_speeds: Some(self.stick_speeds()),
        }
    }

    fn offers(&self) -> Vec<(Condition, SourceInfo)> {
        vec![(Condition::Joystick, self.info())]
    }

    fn new_state(&self, start: AvatarFrame, _condition: Condition) -> ClipState {
        let mut state = ClipState {
            steps: 0,
            heading_rad: start.heading_rad,
            origin_m: start.origin_m,
            velocity_m_per_s: Vec2::ZERO,
            phase: 0.0,
            stick: Vec2::ZERO,
            weights: [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            foot_points_m: [Vec3::ZERO; 2],
            pose: PoseFrame {
                frame: 0,
                root_position_m: Vec3::ZERO,
                root_rotation: Quat::IDENTITY,
                local_rotations: Vec::new(),
                joint_positions_m: Vec::new(),
                avatar: start,
                contacts: [true; 2],
                foot_heights_m: [0.0; 2],
            },
        };
        let (mut pose, points) = self.compose(&state, 0);
        pose.contacts = points.map(|p| p.y < self.contact.height_m);
        state.foot_points_m = points;
        state.pose = pose;
        state
    }

    fn pose(&self, state: &ClipState) -> PoseFrame {
        state.pose.clone()
    }

    fn steps(&self, state: &ClipState) -> u64 {
        state.steps
    }

    fn snapshot(&self, state: &ClipState) -> Option<Snapshot> {
        Some(Snapshot::of(state.clone()))
    }

    fn restore(&self, _condition: Condition, bytes: &[u8], steps: u64) -> Result<ClipState, String> {
        let mut state: ClipState = Snapshot::decode(bytes)?;
        if state.pose.local_rotations.len() != self.skeleton.len() {
            return Err(format!(
                "the saved joystick state poses {} joints, this server's clips {}",
                state.pose.local_rotations.len(),
                self.skeleton.len()
            ));
        }
        state.steps = steps;
        state.pose.frame = steps;
        Ok(state)
    }

    fn relocate(&self, state: &mut ClipState, relocation: Relocation) {
        let current = AvatarFrame { origin_m: state.origin_m, heading_rad: state.heading_rad };
        let target = relocation.target(current);
        let point = relocation.point_mover(current);
        state.foot_points_m = state.foot_points_m.map(&point);
        state.pose.relocate(relocation);
        state.origin_m = target.origin_m;
        state.heading_rad = target.heading_rad;
    }

    fn step(
        &mut self,
        states: &mut [&mut ClipState],
        inputs: &[StepInput],
    ) -> (Vec<Result<PoseFrame, StepError>>, StepTimings) {
        let started = std::time::Instant::now();
        let results = states.iter_mut().zip(inputs).map(|(state, input)| self.step_one(state, input)).collect();
        (results, StepTimings { decode: started.elapsed(), ..StepTimings::default() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn source() -> ClipSource {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/joystick-clips.json.gz");
        let set = ClipSet::load(&path).expect("the shipped joystick clips load");
        ClipSource::new(&set, "joystick-clips.json.gz", 0.0888)
    }

    /// Steps a fresh state with `stick` (avatar frame) for `steps` frames; the poses.
    fn run(source: &mut ClipSource, state: &mut ClipState, stick: Vec2, turn: f32, steps: usize) -> Vec<PoseFrame> {
        (0..steps)
            .map(|_| {
                let input = StepInput { stick: Some(stick), turn_rad: Some(turn), ..StepInput::default() };
                let (mut results, _) = source.step(&mut [state], &[input]);
                results.pop().unwrap().unwrap()
            })
            .collect()
    }

    #[test]
    fn the_stick_asks_for_walk_speed_at_half_deflection_and_more_at_full() {
        let s = source();
        let walk = s.clip_speed_m_per_s(ClipKind::Walk);
        assert!((s.asked_velocity(Vec2::new(0.0, 0.5)).y - walk).abs() < 0.05 * walk);
        let full = s.asked_velocity(Vec2::new(0.0, 1.0)).y;
        assert!(full > 2.0 * walk, "full forward {full} vs walk {walk}");
        let left = s.asked_velocity(Vec2::new(1.0, 0.0));
        assert!(left.x > 0.0 && left.y.abs() < 1e-4, "{left}");
        assert!(s.asked_velocity(Vec2::new(0.0, -0.5)).y < 0.0);
        assert_eq!(s.asked_velocity(Vec2::ZERO), Vec2::ZERO);
    }

    #[test]
    fn the_facing_turn_is_clamped_like_motionnets_and_a_stick_outside_the_disk_is_refused() {
        let mut s = source();
        let mut state = s.new_state(AvatarFrame::IDENTITY, Condition::Joystick);
        let poses = run(&mut s, &mut state, Vec2::ZERO, 1.0, 10);
        let heading = poses.last().unwrap().avatar.heading_rad;
        assert!((heading - 10.0 * 0.0888).abs() < 1e-4, "ten clamped turns: {heading}");
        let outside = StepInput { stick: Some(Vec2::new(1.0, 1.0)), ..StepInput::default() };
        let (results, _) = s.step(&mut [&mut state], &[outside]);
        assert!(matches!(&results[0], Err(StepError::BadInput(m)) if m.contains("unit disk")), "{results:?}");
        assert_eq!(s.steps(&state), 10, "a refused step leaves the state as it was");
    }

    #[test]
    fn walking_forward_moves_forward_with_alternating_contacts_and_release_stops() {
        let mut s = source();
        let mut state = s.new_state(AvatarFrame::IDENTITY, Condition::Joystick);
        let poses = run(&mut s, &mut state, Vec2::new(0.0, 0.5), 0.0, 300);
        let end = poses.last().unwrap().avatar;
        assert!(end.origin_m.y > 1.5 * 10.0 * 0.5, "{:?}", end);
        assert!(end.origin_m.x.abs() < 0.3, "straight: {:?}", end);
        let switches = poses.windows(2).filter(|w| w[0].contacts != w[1].contacts).count();
        assert!(switches > 20, "contacts alternate: {switches}");
        let stop = run(&mut s, &mut state, Vec2::ZERO, 0.0, 30);
        let last = stop[stop.len() - 1].root_position_m;
        let before = stop[stop.len() - 2].root_position_m;
        assert!((last - before).length() < 1e-4, "stopped within 1 s: {:?}", last - before);
    }
}
