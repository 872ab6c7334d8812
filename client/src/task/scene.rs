//! The scene format (`docs/tasks.md`): one JSON file per stage — ground, holes, water, stones,
//! sinking planks, foot buttons, wind and speed-limit zones, rolling obstacles, goals and the
//! spawn point — parsed, checked once ([`Scene::from_json`] names the file, the field and the
//! problem) and queried by the stage rules, the planner and the renderer ([`Scene::surface_at`]).
//! Also the task list (`tasks.json`): which stages make each task.

use std::fmt;

use glam::Vec2;
use serde::{Deserialize, Serialize};

use crate::terrain::Terrain;

/// The `format` every scene file states.
pub const SCENE_FORMAT: &str = "touchwalker-scene";
/// The scene format version this code reads.
pub const SCENE_VERSION: u32 = 1;
/// The `format` of the task list.
pub const TASKS_FORMAT: &str = "touchwalker-tasks";

/// Height of the water surface below the ground (m; what the legs reach down to in water).
pub const WATER_HEIGHT_M: f32 = -0.15;
/// Height of a hole's floor (m).
pub const HOLE_HEIGHT_M: f32 = -1.0;

/// A scene file that cannot be used: which file and what is wrong (the field and the problem).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("scene {file}: {message}")]
pub struct SceneError {
    /// The file (or name) the text came from.
    pub file: String,
    /// The field and what is wrong with it.
    pub message: String,
}

/// A ground area: a rectangle, a disc or a path (a polyline with a width).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Area {
    /// An axis-aligned rectangle.
    Rect {
        /// World `[x, z]` of its low corner (m).
        min_m: [f32; 2],
        /// World `[x, z]` of its high corner (m).
        max_m: [f32; 2],
    },
    /// A disc.
    Circle {
        /// World `[x, z]` of its centre (m).
        centre_m: [f32; 2],
        /// Radius (m).
        radius_m: f32,
    },
    /// A strip `width_m` wide along a polyline.
    Path {
        /// The polyline's points, world `[x, z]` (m), at least two.
        points_m: Vec<[f32; 2]>,
        /// Full width (m).
        width_m: f32,
    },
}

/// Distance from `p` to the segment `a`–`b`.
pub fn segment_distance(p: Vec2, a: Vec2, b: Vec2) -> f32 {
    let ab = b - a;
    let t = if ab.length_squared() > 0.0 { ((p - a).dot(ab) / ab.length_squared()).clamp(0.0, 1.0) } else { 0.0 };
    p.distance(a + ab * t)
}

impl Area {
    /// Whether a world `[x, z]` point lies inside, grown by `margin_m` (negative shrinks).
    pub fn contains(&self, p: Vec2, margin_m: f32) -> bool {
        self.signed_distance(p) <= margin_m
    }

    /// Distance from the area's edge: negative inside.
    pub fn signed_distance(&self, p: Vec2) -> f32 {
        match self {
            Self::Rect { min_m, max_m } => {
                let (lo, hi) = (Vec2::from(*min_m), Vec2::from(*max_m));
                let d = (lo - p).max(p - hi);
                if d.x <= 0.0 && d.y <= 0.0 { d.x.max(d.y) } else { d.max(Vec2::ZERO).length() }
            }
            Self::Circle { centre_m, radius_m } => p.distance(Vec2::from(*centre_m)) - radius_m,
            Self::Path { points_m, width_m } => {
                let nearest = points_m
                    .windows(2)
                    .map(|w| segment_distance(p, Vec2::from(w[0]), Vec2::from(w[1])))
                    .fold(f32::INFINITY, f32::min);
                nearest - width_m / 2.0
            }
        }
    }

    /// World bounds `(min, max)`.
    pub fn bounds(&self) -> (Vec2, Vec2) {
        match self {
            Self::Rect { min_m, max_m } => (Vec2::from(*min_m), Vec2::from(*max_m)),
            Self::Circle { centre_m, radius_m } => {
                (Vec2::from(*centre_m) - Vec2::splat(*radius_m), Vec2::from(*centre_m) + Vec2::splat(*radius_m))
            }
            Self::Path { points_m, width_m } => {
                let h = Vec2::splat(width_m / 2.0);
                let (lo, hi) = points_m.iter().fold((Vec2::INFINITY, Vec2::NEG_INFINITY), |(lo, hi), p| {
                    (lo.min(Vec2::from(*p)), hi.max(Vec2::from(*p)))
                });
                (lo - h, hi + h)
            }
        }
    }

    fn check(&self, field: &str) -> Result<(), String> {
        let finite = |v: &[f32; 2]| v[0].is_finite() && v[1].is_finite();
        match self {
            Self::Rect { min_m, max_m } => {
                if !(finite(min_m) && finite(max_m)) {
                    return Err(format!("{field}.rect corners must be finite"));
                }
                if min_m[0] >= max_m[0] || min_m[1] >= max_m[1] {
                    return Err(format!("{field}.rect min_m {min_m:?} must be below max_m {max_m:?} on both axes"));
                }
            }
            Self::Circle { centre_m, radius_m } => {
                if !finite(centre_m) {
                    return Err(format!("{field}.circle.centre_m must be finite"));
                }
                positive(*radius_m, &format!("{field}.circle.radius_m"))?;
            }
            Self::Path { points_m, width_m } => {
                if points_m.len() < 2 {
                    return Err(format!(
                        "{field}.path.points_m has {} point(s), a path needs at least 2",
                        points_m.len()
                    ));
                }
                if let Some(i) = points_m.iter().position(|p| !finite(p)) {
                    return Err(format!("{field}.path.points_m[{i}] must be finite"));
                }
                positive(*width_m, &format!("{field}.path.width_m"))?;
            }
        }
        Ok(())
    }
}

fn positive(value: f32, field: &str) -> Result<(), String> {
    if value.is_finite() && value > 0.0 { Ok(()) } else { Err(format!("{field} is {value}; it must be above 0")) }
}

fn not_negative(value: f32, field: &str) -> Result<(), String> {
    if value.is_finite() && value >= 0.0 { Ok(()) } else { Err(format!("{field} is {value}; it must be 0 or more")) }
}

fn finite2(value: [f32; 2], field: &str) -> Result<(), String> {
    if value[0].is_finite() && value[1].is_finite() { Ok(()) } else { Err(format!("{field} {value:?} must be finite")) }
}

/// Where and which way the avatar starts the stage (and returns to after a fall).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spawn {
    /// World `[x, z]` (m).
    pub origin_m: [f32; 2],
    /// Heading (rad; 0 faces world +z, positive turns left).
    #[serde(default)]
    pub heading_rad: f32,
}

/// A round stepping stone standing out of the water.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stone {
    /// World `[x, z]` of its centre (m).
    pub centre_m: [f32; 2],
    /// Radius of its top (m).
    pub radius_m: f32,
}

/// A wooden plank over the water that sinks while stood on and rises again when left.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plank {
    /// World `[x, z]` of its low corner (m).
    pub min_m: [f32; 2],
    /// World `[x, z]` of its high corner (m).
    pub max_m: [f32; 2],
    /// How fast it sinks while a foot stands on it (m/s).
    pub sink_m_per_s: f32,
    /// How fast it comes back up when no foot is on it (m/s).
    pub rise_m_per_s: f32,
    /// How far it can sink before its top is under water (m): a foot on it then touches the water.
    pub freeboard_m: f32,
}

impl Plank {
    /// The plank's area.
    pub fn area(&self) -> Area {
        Area::Rect { min_m: self.min_m, max_m: self.max_m }
    }
}

/// A foot button: pressed by one foot standing on it for [`Scene::button_hold_s`] without a break.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Button {
    /// World `[x, z]` of its centre (m).
    pub centre_m: [f32; 2],
    /// Radius (m).
    pub radius_m: f32,
}

/// A wind zone: pushes the avatar while it is inside; crossing it slower than
/// `min_speed_m_per_s` counts as a speed violation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Wind {
    /// Where it blows.
    pub area: Area,
    /// The push, world `[x, z]` (m/s).
    pub push_m_per_s: [f32; 2],
    /// The walking speed it must be crossed above (m/s); 0: no speed rule.
    #[serde(default)]
    pub min_speed_m_per_s: f32,
}

/// A speed-limit zone: walking faster than `max_speed_m_per_s` inside is a speed violation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpeedLimit {
    /// Where it holds.
    pub area: Area,
    /// The limit (m/s).
    pub max_speed_m_per_s: f32,
}

/// A lane of rolling obstacles: balls start at `from_m` every `interval_s` (the first at
/// `offset_s`), roll to `to_m` at `speed_m_per_s` and vanish; one that hits the avatar bounces it
/// `bounce_m` along its roll.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Obstacle {
    /// World `[x, z]` where balls appear (m).
    pub from_m: [f32; 2],
    /// World `[x, z]` where they vanish (m).
    pub to_m: [f32; 2],
    /// Ball radius (m).
    pub radius_m: f32,
    /// Rolling speed (m/s).
    pub speed_m_per_s: f32,
    /// Time between balls (s).
    pub interval_s: f32,
    /// When the first ball appears (s after the stage starts).
    #[serde(default)]
    pub offset_s: f32,
    /// How far a hit pushes the avatar along the roll (m).
    pub bounce_m: f32,
}

impl Obstacle {
    /// Centres of the balls rolling at `time_s` after the stage started.
    pub fn balls_at(&self, time_s: f32) -> Vec<Vec2> {
        let (from, to) = (Vec2::from(self.from_m), Vec2::from(self.to_m));
        let length = from.distance(to);
        let roll_s = length / self.speed_m_per_s;
        let t = time_s - self.offset_s;
        if t < 0.0 {
            return Vec::new();
        }
        let newest = (t / self.interval_s).floor() as i64;
        let mut balls = Vec::new();
        let mut k = newest;
        while k >= 0 {
            let age = t - k as f32 * self.interval_s;
            if age > roll_s {
                break;
            }
            balls.push(from + (to - from) * (age / roll_s));
            k -= 1;
        }
        balls
    }

    /// The unit direction the balls roll (world x, z).
    pub fn direction(&self) -> Vec2 {
        (Vec2::from(self.to_m) - Vec2::from(self.from_m)).normalize_or_zero()
    }
}

/// A goal sphere, reached when the avatar's origin is within `radius_m`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Goal {
    /// World `[x, z]` of its centre (m).
    pub centre_m: [f32; 2],
    /// Radius (m).
    pub radius_m: f32,
    /// Whether an arrow under the avatar points to it while it is off screen.
    #[serde(default = "yes")]
    pub arrow: bool,
}

fn yes() -> bool {
    true
}

/// Whether the participant may turn the avatar in a stage.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Facing {
    /// The facing joystick works.
    #[default]
    Free,
    /// The facing is held (the tutorial's direction stage): walk in any direction, never turn.
    Fixed,
}

/// One stage's scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Must be [`SCENE_FORMAT`].
    pub format: String,
    /// Must be [`SCENE_VERSION`].
    pub version: u32,
    /// Short name (the file's stem): `s1`, `t2`, `tutorial-1`.
    pub name: String,
    /// What the participant sees as the stage's title.
    pub title: String,
    /// The instruction shown during the stage.
    pub instruction: String,
    /// Where the avatar starts and returns to after a fall.
    pub spawn: Spawn,
    /// Whether the avatar may turn.
    #[serde(default)]
    pub facing: Facing,
    /// The time the stage should take at most (s; shown as a countdown; 0: none). Going over is
    /// recorded, the stage goes on.
    #[serde(default)]
    pub time_limit_s: f32,
    /// Walkable ground: the union of these areas. Anywhere else (but water) is a hole.
    pub ground: Vec<Area>,
    /// Holes cut out of the ground: a foot touching down in one is a fall.
    #[serde(default)]
    pub holes: Vec<Area>,
    /// Water: not a fall, but a foot touching it counts (once per touch).
    #[serde(default)]
    pub water: Vec<Area>,
    /// Stepping stones (dry footholds in the water).
    #[serde(default)]
    pub stones: Vec<Stone>,
    /// Sinking planks (footholds in the water while they are above it).
    #[serde(default)]
    pub planks: Vec<Plank>,
    /// Foot buttons; all must be pressed to finish the stage.
    #[serde(default)]
    pub buttons: Vec<Button>,
    /// How long a foot must stand on a button without a break to press it (s).
    #[serde(default = "one_second")]
    pub button_hold_s: f32,
    /// Wind zones.
    #[serde(default)]
    pub wind: Vec<Wind>,
    /// Speed-limit zones.
    #[serde(default)]
    pub speed_limits: Vec<SpeedLimit>,
    /// Rolling obstacle lanes.
    #[serde(default)]
    pub obstacles: Vec<Obstacle>,
    /// Goals, reached in order; the stage ends at the last (with every button pressed).
    pub goals: Vec<Goal>,
}

fn one_second() -> f32 {
    1.0
}

/// What is under a ground point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Surface {
    /// Walkable ground.
    Ground,
    /// A hole (or nothing): a fall.
    Hole,
    /// Water.
    Water,
    /// Stepping stone `i`.
    Stone(usize),
    /// Plank `i`.
    Plank(usize),
}

/// How far a foot point may be outside a stone or plank and still stand on it (m): a foot is
/// longer than its midpoint.
pub const FOOTHOLD_TOLERANCE_M: f32 = 0.06;

impl Scene {
    /// Parses and checks a scene; `file` names it in errors.
    pub fn from_json(file: &str, text: &str) -> Result<Self, SceneError> {
        let error = |message: String| SceneError { file: file.to_owned(), message };
        let de = &mut serde_json::Deserializer::from_str(text);
        let scene: Scene = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            if path == "." || path.is_empty() { error(inner.to_string()) } else { error(format!("{path}: {inner}")) }
        })?;
        scene.check().map_err(error)?;
        Ok(scene)
    }

    /// The scene as JSON text.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    fn check(&self) -> Result<(), String> {
        if self.format != SCENE_FORMAT {
            return Err(format!("format is {:?}; a scene file says {SCENE_FORMAT:?}", self.format));
        }
        if self.version != SCENE_VERSION {
            return Err(format!("version is {}; this client reads scene version {SCENE_VERSION}", self.version));
        }
        let name_ok = !self.name.is_empty()
            && self.name.len() <= 40
            && self.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if !name_ok {
            return Err(format!("name {:?} must be 1 to 40 characters from A-Z a-z 0-9 - _", self.name));
        }
        finite2(self.spawn.origin_m, "spawn.origin_m")?;
        if !self.spawn.heading_rad.is_finite() {
            return Err("spawn.heading_rad must be finite".into());
        }
        not_negative(self.time_limit_s, "time_limit_s")?;
        positive(self.button_hold_s, "button_hold_s")?;
        if self.ground.is_empty() {
            return Err("ground is empty; a scene needs at least one ground area".into());
        }
        for (list, name) in [(&self.ground, "ground"), (&self.holes, "holes"), (&self.water, "water")] {
            for (i, area) in list.iter().enumerate() {
                area.check(&format!("{name}[{i}]"))?;
            }
        }
        for (i, s) in self.stones.iter().enumerate() {
            finite2(s.centre_m, &format!("stones[{i}].centre_m"))?;
            positive(s.radius_m, &format!("stones[{i}].radius_m"))?;
        }
        for (i, p) in self.planks.iter().enumerate() {
            p.area().check(&format!("planks[{i}]"))?;
            not_negative(p.sink_m_per_s, &format!("planks[{i}].sink_m_per_s"))?;
            not_negative(p.rise_m_per_s, &format!("planks[{i}].rise_m_per_s"))?;
            positive(p.freeboard_m, &format!("planks[{i}].freeboard_m"))?;
        }
        for (i, b) in self.buttons.iter().enumerate() {
            finite2(b.centre_m, &format!("buttons[{i}].centre_m"))?;
            positive(b.radius_m, &format!("buttons[{i}].radius_m"))?;
        }
        for (i, w) in self.wind.iter().enumerate() {
            w.area.check(&format!("wind[{i}].area"))?;
            finite2(w.push_m_per_s, &format!("wind[{i}].push_m_per_s"))?;
            not_negative(w.min_speed_m_per_s, &format!("wind[{i}].min_speed_m_per_s"))?;
        }
        for (i, z) in self.speed_limits.iter().enumerate() {
            z.area.check(&format!("speed_limits[{i}].area"))?;
            positive(z.max_speed_m_per_s, &format!("speed_limits[{i}].max_speed_m_per_s"))?;
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            let field = |f: &str| format!("obstacles[{i}].{f}");
            finite2(o.from_m, &field("from_m"))?;
            finite2(o.to_m, &field("to_m"))?;
            if Vec2::from(o.from_m).distance(Vec2::from(o.to_m)) < 0.1 {
                return Err(format!("{} and to_m are less than 0.1 m apart", field("from_m")));
            }
            positive(o.radius_m, &field("radius_m"))?;
            positive(o.speed_m_per_s, &field("speed_m_per_s"))?;
            positive(o.interval_s, &field("interval_s"))?;
            not_negative(o.offset_s, &field("offset_s"))?;
            not_negative(o.bounce_m, &field("bounce_m"))?;
            if o.bounce_m > touchwalker_proto::MOVE_BY_MAX_M {
                return Err(format!(
                    "{} is {} m; a move is at most {} m",
                    field("bounce_m"),
                    o.bounce_m,
                    touchwalker_proto::MOVE_BY_MAX_M
                ));
            }
        }
        if self.goals.is_empty() && self.buttons.is_empty() {
            return Err("goals is empty and there are no buttons; a stage needs something to finish it".into());
        }
        for (i, g) in self.goals.iter().enumerate() {
            finite2(g.centre_m, &format!("goals[{i}].centre_m"))?;
            positive(g.radius_m, &format!("goals[{i}].radius_m"))?;
        }
        if self.surface_at(Vec2::from(self.spawn.origin_m)) != Surface::Ground {
            return Err(format!(
                "spawn.origin_m {:?} is not on walkable ground (it is {:?})",
                self.spawn.origin_m,
                self.surface_at(Vec2::from(self.spawn.origin_m))
            ));
        }
        Ok(())
    }

    /// What is under world point `p`: a stone or plank first, then holes, ground, water.
    pub fn surface_at(&self, p: Vec2) -> Surface {
        if let Some(i) =
            self.stones.iter().position(|s| p.distance(Vec2::from(s.centre_m)) <= s.radius_m + FOOTHOLD_TOLERANCE_M)
        {
            return Surface::Stone(i);
        }
        if let Some(i) = self.planks.iter().position(|pl| pl.area().contains(p, FOOTHOLD_TOLERANCE_M)) {
            return Surface::Plank(i);
        }
        if self.holes.iter().any(|h| h.contains(p, 0.0)) {
            return Surface::Hole;
        }
        if self.ground.iter().any(|g| g.contains(p, 0.0)) {
            return Surface::Ground;
        }
        if self.water.iter().any(|w| w.contains(p, 0.0)) {
            return Surface::Water;
        }
        Surface::Hole
    }

    /// The world bounds of everything in the scene, `(min, max)`, with a margin.
    pub fn bounds(&self) -> (Vec2, Vec2) {
        let mut lo = Vec2::from(self.spawn.origin_m);
        let mut hi = lo;
        let mut grow = |(a, b): (Vec2, Vec2)| {
            lo = lo.min(a);
            hi = hi.max(b);
        };
        for area in self.ground.iter().chain(&self.water) {
            grow(area.bounds());
        }
        for g in &self.goals {
            grow(Area::Circle { centre_m: g.centre_m, radius_m: g.radius_m }.bounds());
        }
        (lo - Vec2::splat(1.0), hi + Vec2::splat(1.0))
    }

    /// The scene's heights for the legs: ground and footholds at 0, water at
    /// [`WATER_HEIGHT_M`], holes at [`HOLE_HEIGHT_M`] (planks as if they did not sink).
    pub fn terrain(&self, cell_m: f32) -> Terrain {
        let (lo, hi) = self.bounds();
        Terrain::from_fn(lo, hi, cell_m, |p| match self.surface_at(p) {
            Surface::Ground | Surface::Stone(_) | Surface::Plank(_) => 0.0,
            Surface::Water => WATER_HEIGHT_M,
            Surface::Hole => HOLE_HEIGHT_M,
        })
    }
}

/// One task: a title and its stages (scene names) in order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskInfo {
    /// Short id (`tutorial`, `t1`, `t2`).
    pub id: String,
    /// What the picker shows.
    pub title: String,
    /// Its scenes, in order.
    pub stages: Vec<String>,
    /// Whether the touch-region size step comes first (the tutorial, TouchWalker condition).
    #[serde(default)]
    pub region_size_step: bool,
}

/// The task list (`tasks.json` in the scenes folder).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskList {
    /// Must be [`TASKS_FORMAT`].
    pub format: String,
    /// Must be [`SCENE_VERSION`].
    pub version: u32,
    /// The tasks, in the study's order.
    pub tasks: Vec<TaskInfo>,
}

impl TaskList {
    /// Parses and checks a task list; `file` names it in errors.
    pub fn from_json(file: &str, text: &str) -> Result<Self, SceneError> {
        let error = |message: String| SceneError { file: file.to_owned(), message };
        let de = &mut serde_json::Deserializer::from_str(text);
        let list: TaskList =
            serde_path_to_error::deserialize(de).map_err(|e| error(format!("{}: {}", e.path(), e.inner())))?;
        if list.format != TASKS_FORMAT || list.version != SCENE_VERSION {
            return Err(error(format!(
                "format {:?} version {}; a task list says {TASKS_FORMAT:?} version {SCENE_VERSION}",
                list.format, list.version
            )));
        }
        for (i, t) in list.tasks.iter().enumerate() {
            if t.stages.is_empty() {
                return Err(error(format!("tasks[{i}].stages is empty")));
            }
        }
        Ok(list)
    }

    /// The stages a bot or picker runs for `name`: a task's stages, or one stage by its name.
    pub fn stages_of(&self, name: &str) -> Vec<String> {
        match self.tasks.iter().find(|t| t.id == name) {
            Some(task) => task.stages.clone(),
            None if self.tasks.iter().any(|t| t.stages.iter().any(|s| s == name)) => vec![name.to_owned()],
            None => Vec::new(),
        }
    }
}

impl fmt::Display for Surface {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Ground => f.write_str("ground"),
            Self::Hole => f.write_str("hole"),
            Self::Water => f.write_str("water"),
            Self::Stone(i) => write!(f, "stone {i}"),
            Self::Plank(i) => write!(f, "plank {i}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"{
        "format": "touchwalker-scene", "version": 1, "name": "mini", "title": "Mini",
        "instruction": "Walk to the goal.", "spawn": {"origin_m": [0, 0]},
        "ground": [{"rect": {"min_m": [-2, -1], "max_m": [2, 10]}}],
        "holes": [{"circle": {"centre_m": [0, 4], "radius_m": 0.5}}],
        "goals": [{"centre_m": [0, 8], "radius_m": 0.5}]
    }"#;

    fn broken(from: &str, to: &str) -> String {
        let text = MINIMAL.replace(from, to);
        assert_ne!(text, MINIMAL, "the replacement {from:?} applies");
        Scene::from_json("mini.json", &text).unwrap_err().to_string()
    }

    #[test]
    fn a_scene_parses_and_answers_what_is_under_a_point() {
        let scene = Scene::from_json("mini.json", MINIMAL).expect("parses");
        assert_eq!(scene.surface_at(Vec2::new(0.0, 1.0)), Surface::Ground);
        assert_eq!(scene.surface_at(Vec2::new(0.1, 4.2)), Surface::Hole);
        assert_eq!(scene.surface_at(Vec2::new(3.0, 1.0)), Surface::Hole, "off the ground is a hole");
        assert!(scene.goals[0].arrow, "arrows are on by default");
        assert_eq!(scene.button_hold_s, 1.0);
        let terrain = scene.terrain(0.1);
        assert_eq!(terrain.height_at(Vec2::new(0.0, 4.0)), HOLE_HEIGHT_M);
        assert_eq!(terrain.height_at(Vec2::new(0.0, 1.0)), 0.0);
    }

    #[test]
    fn every_malformed_scene_names_the_file_the_field_and_the_problem() {
        for (from, to, says) in [
            (r#""radius_m": 0.5}}]"#, r#""radius_m": -1}}]"#, "holes[0].circle.radius_m is -1"),
            (
                r#""goals": [{"centre_m": [0, 8], "radius_m": 0.5}]"#,
                r#""goals": [{"centre_m": [0, 8]}]"#,
                "goals[0]: missing field `radius_m`",
            ),
            (r#""rect""#, r#""square""#, "ground[0]: unknown variant `square`"),
            (r#""title""#, r#""titel""#, "unknown field `titel`"),
            (r#""version": 1"#, r#""version": 2"#, "version is 2"),
            (
                r#""spawn": {"origin_m": [0, 0]}"#,
                r#""spawn": {"origin_m": [0, 4]}"#,
                "spawn.origin_m [0.0, 4.0] is not on walkable ground",
            ),
            (r#""max_m": [2, 10]"#, r#""max_m": [-3, 10]"#, "ground[0].rect min_m"),
            (r#"[0, 8]"#, r#"[0, "far"]"#, "goals[0].centre_m[1]: invalid type"),
        ] {
            let error = broken(from, to);
            assert!(error.starts_with("scene mini.json: "), "{error}");
            assert!(error.contains(says), "{to}: {error}");
        }
        let error = Scene::from_json("x.json", "{ not json").unwrap_err().to_string();
        assert!(error.contains("x.json") && error.contains("line 1"), "{error}");
    }

    #[test]
    fn every_shipped_scene_and_the_task_list_load() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes");
        let read = |name: &str| std::fs::read_to_string(dir.join(name)).expect("a shipped file");
        let tasks = TaskList::from_json("tasks.json", &read("tasks.json")).expect("the task list loads");
        let ids: Vec<&str> = tasks.tasks.iter().map(|t| t.id.as_str()).collect();
        assert_eq!(ids, ["tutorial", "t1", "t2"]);
        assert_eq!(tasks.stages_of("t1"), ["s1", "s2", "s3", "s4", "s5"]);
        assert_eq!(tasks.stages_of("s3"), ["s3"]);
        assert!(tasks.stages_of("nope").is_empty());
        for stage in tasks.tasks.iter().flat_map(|t| &t.stages) {
            let file = format!("{stage}.json");
            let scene = Scene::from_json(&file, &read(&file)).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(&scene.name, stage, "{file} names itself");
            for (i, goal) in scene.goals.iter().enumerate() {
                let under = scene.surface_at(Vec2::from(goal.centre_m));
                assert_eq!(under, Surface::Ground, "{file}: goal {i} stands on ground");
            }
        }
    }

    #[test]
    fn balls_roll_down_their_lane_one_per_interval() {
        let lane = Obstacle {
            from_m: [0.0, 10.0],
            to_m: [0.0, 0.0],
            radius_m: 0.4,
            speed_m_per_s: 2.0,
            interval_s: 2.0,
            offset_s: 1.0,
            bounce_m: 1.0,
        };
        assert!(lane.balls_at(0.5).is_empty(), "none before the offset");
        assert_eq!(lane.balls_at(2.0), vec![Vec2::new(0.0, 8.0)]);
        assert_eq!(lane.balls_at(5.0).len(), 3, "three balls are on a 5 s lane with one every 2 s");
        assert_eq!(lane.direction(), Vec2::new(0.0, -1.0));
    }
}
