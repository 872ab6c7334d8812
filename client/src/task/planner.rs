//! The bots' planner: a scene turned into a route (grid A* with clearance from holes, the ground's
//! edge and obstacle lanes; buttons then goals in order; a speed per waypoint from the zones) and,
//! across water, a chain of footholds (stones and planks, Dijkstra over steps a person can
//! take). Two drivers follow a plan from the poses: [`FingerDriver`] plants two fingers on the
//! touch region so that each foot lands on the ground where the plan wants it and stays there
//! (TouchWalker); [`StickDriver`] pushes the movement stick along the route (the joystick
//! baseline). Pure functions and plain state: tested natively, usable from wasm.

use std::cmp::Ordering;
use std::collections::{BinaryHeap, VecDeque};

use glam::Vec2;
use touchwalker_motion::AvatarFrame;
use touchwalker_motion::rotation::wrap_angle;
use touchwalker_proto::StickSpeeds;

use super::scene::{Area, Facing, Scene, Surface, segment_distance};
use crate::input::FeetInput;
use crate::stick::stick_for_velocity;
use crate::ui::{TouchFrame, TouchRegion, TouchWalkerUi};

/// Grid spacing of the route search (m).
pub const GRID_M: f32 = 0.1;
/// The least distance the route keeps from holes and the ground's edge (m).
pub const CLEARANCE_M: f32 = 0.4;
/// The longest step from foothold to foothold (m).
pub const MAX_STEP_M: f32 = 0.75;
/// The usual walking speed (m/s).
pub const WALK_M_PER_S: f32 = 1.1;

/// One point of a route.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Waypoint {
    /// World `[x, z]` (m).
    pub at_m: Vec2,
    /// The speed to walk towards it (m/s).
    pub speed_m_per_s: f32,
    /// Stand still this long on arriving (a button).
    pub hold_s: f32,
    /// How close counts as arrived (m).
    pub arrive_m: f32,
}

/// What the bots follow.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Plan {
    /// The route, in order.
    pub route: Vec<Waypoint>,
    /// Footholds across water, in order (each one foot's landing).
    pub footholds: Vec<Vec2>,
}

/// Why a scene could not be planned.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("no plan for scene {scene}: {why}")]
pub struct PlanError {
    /// The scene's name.
    pub scene: String,
    /// What is unreachable.
    pub why: String,
}

/// The grid the route search runs on: per cell, the distance to the nearest cell a foot must
/// not touch (holes, off the ground; water too unless it is crossed on footholds).
struct Grid {
    lo: Vec2,
    width: usize,
    depth: usize,
    clearance_m: Vec<f32>,
    lane_cost: Vec<f32>,
}

impl Grid {
    fn new(scene: &Scene) -> Self {
        let (lo, hi) = scene.bounds();
        let width = ((hi.x - lo.x) / GRID_M).ceil() as usize + 1;
        let depth = ((hi.y - lo.y) / GRID_M).ceil() as usize + 1;
        let mut blocked = vec![false; width * depth];
        let mut lane_cost = vec![0.0; width * depth];
        for iz in 0..depth {
            for ix in 0..width {
                let p = lo + Vec2::new(ix as f32, iz as f32) * GRID_M;
                blocked[iz * width + ix] = scene.surface_at(p) != Surface::Ground;
                for lane in &scene.obstacles {
                    let reach = lane.radius_m + super::stage::BODY_RADIUS_M + 0.1;
                    if segment_distance(p, Vec2::from(lane.from_m), Vec2::from(lane.to_m)) < reach {
                        lane_cost[iz * width + ix] += 4.0;
                    }
                }
            }
        }
        // Distance to the nearest blocked cell: two chamfer passes (3-4 weights, in cells).
        let mut d = blocked.iter().map(|&b| if b { 0.0 } else { f32::INFINITY }).collect::<Vec<f32>>();
        let at = |ix: usize, iz: usize| iz * width + ix;
        for iz in 0..depth {
            for ix in 0..width {
                let mut best = d[at(ix, iz)];
                if ix > 0 {
                    best = best.min(d[at(ix - 1, iz)] + 1.0);
                }
                if iz > 0 {
                    best = best.min(d[at(ix, iz - 1)] + 1.0);
                    if ix > 0 {
                        best = best.min(d[at(ix - 1, iz - 1)] + 1.414);
                    }
                    if ix + 1 < width {
                        best = best.min(d[at(ix + 1, iz - 1)] + 1.414);
                    }
                }
                d[at(ix, iz)] = best;
            }
        }
        for iz in (0..depth).rev() {
            for ix in (0..width).rev() {
                let mut best = d[at(ix, iz)];
                if ix + 1 < width {
                    best = best.min(d[at(ix + 1, iz)] + 1.0);
                }
                if iz + 1 < depth {
                    best = best.min(d[at(ix, iz + 1)] + 1.0);
                    if ix + 1 < width {
                        best = best.min(d[at(ix + 1, iz + 1)] + 1.414);
                    }
                    if ix > 0 {
                        best = best.min(d[at(ix - 1, iz + 1)] + 1.414);
                    }
                }
                d[at(ix, iz)] = best;
            }
        }
        let clearance_m = d.into_iter().map(|c| c * GRID_M).collect();
        Self { lo, width, depth, clearance_m, lane_cost }
    }

    fn cell(&self, p: Vec2) -> (usize, usize) {
        let c = ((p - self.lo) / GRID_M).round();
        (c.x.clamp(0.0, (self.width - 1) as f32) as usize, c.y.clamp(0.0, (self.depth - 1) as f32) as usize)
    }

    fn point(&self, ix: usize, iz: usize) -> Vec2 {
        self.lo + Vec2::new(ix as f32, iz as f32) * GRID_M
    }

    /// The cheapest path of cells from `from` to `to` keeping [`CLEARANCE_M`] (less near the
    /// ends, where the start or a goal may sit close to an edge), as world points.
    fn search(&self, from: Vec2, to: Vec2) -> Option<Vec<Vec2>> {
        #[derive(PartialEq)]
        struct Open(f32, usize);
        impl Eq for Open {}
        impl PartialOrd for Open {
            fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
                Some(self.cmp(other))
            }
        }
        impl Ord for Open {
            fn cmp(&self, other: &Self) -> Ordering {
                other.0.total_cmp(&self.0)
            }
        }
        let (start, goal) = (self.cell(from), self.cell(to));
        let index = |(ix, iz): (usize, usize)| iz * self.width + ix;
        let mut cost = vec![f32::INFINITY; self.width * self.depth];
        let mut came = vec![usize::MAX; self.width * self.depth];
        let mut open = BinaryHeap::new();
        cost[index(start)] = 0.0;
        open.push(Open(0.0, index(start)));
        let goal_index = index(goal);
        while let Some(Open(_, i)) = open.pop() {
            if i == goal_index {
                let mut path = vec![to];
                let mut at = came[i];
                while at != usize::MAX && at != index(start) {
                    path.push(self.point(at % self.width, at / self.width));
                    at = came[at];
                }
                path.push(from);
                path.reverse();
                return Some(path);
            }
            let (ix, iz) = (i % self.width, i / self.width);
            for (dx, dz) in [(-1i32, 0i32), (1, 0), (0, -1), (0, 1), (-1, -1), (1, -1), (-1, 1), (1, 1)] {
                let (nx, nz) = (ix as i32 + dx, iz as i32 + dz);
                if nx < 0 || nz < 0 || nx as usize >= self.width || nz as usize >= self.depth {
                    continue;
                }
                let n = nz as usize * self.width + nx as usize;
                let p = self.point(nx as usize, nz as usize);
                let near_end = p.distance(from).min(p.distance(to));
                let needed = CLEARANCE_M.min(0.15 + near_end * 0.5);
                let clearance = self.clearance_m[n];
                if clearance < needed {
                    continue;
                }
                let step = if dx != 0 && dz != 0 { 1.414 } else { 1.0 } * GRID_M;
                let centring = (1.0 - clearance).max(0.0) * 2.0 * GRID_M;
                let next = cost[i] + step + centring + self.lane_cost[n] * GRID_M;
                if next < cost[n] {
                    cost[n] = next;
                    came[n] = i;
                    open.push(Open(next + p.distance(to), n));
                }
            }
        }
        None
    }
}

/// Every `spacing_m` along a polyline, its end included.
fn resample(path: &[Vec2], spacing_m: f32) -> Vec<Vec2> {
    let mut out = Vec::new();
    let mut carried = 0.0;
    for w in path.windows(2) {
        let (a, b) = (w[0], w[1]);
        let length = a.distance(b);
        let mut t = spacing_m - carried;
        while t < length {
            out.push(a + (b - a) * (t / length));
            t += spacing_m;
        }
        carried = (carried + length) % spacing_m;
    }
    out.extend(path.last());
    out
}

/// The speed to walk at `p`: fast through wind that asks for speed, slow in speed-limit zones.
fn speed_at(scene: &Scene, p: Vec2) -> f32 {
    let mut speed = WALK_M_PER_S;
    for wind in &scene.wind {
        if wind.area.contains(p, 0.6) {
            let push = Vec2::from(wind.push_m_per_s).length();
            speed = speed.max((wind.min_speed_m_per_s * 1.5).max(push + 1.2)).min(3.0);
        }
    }
    for zone in &scene.speed_limits {
        if zone.area.contains(p, 0.8) {
            speed = speed.min(zone.max_speed_m_per_s * 0.6);
        }
    }
    speed
}

/// Where a ground path meets a foothold chain: the chain from the dry point nearest `from` to the
/// one nearest `to`, over stones and planks, each step at most [`MAX_STEP_M`].
fn foothold_chain(scene: &Scene, from: Vec2, to: Vec2) -> Option<(Vec<Vec2>, Vec2, Vec2)> {
    let mut nodes: Vec<Vec2> = scene.stones.iter().map(|s| Vec2::from(s.centre_m)).collect();
    for plank in &scene.planks {
        let (lo, hi) = (Vec2::from(plank.min_m), Vec2::from(plank.max_m));
        let long_z = hi.y - lo.y >= hi.x - lo.x;
        let mid = (lo + hi) / 2.0;
        let length = if long_z { hi.y - lo.y } else { hi.x - lo.x };
        let count = (length / 0.5).ceil().max(1.0) as usize;
        for k in 0..count {
            let t = (k as f32 + 0.5) / count as f32 - 0.5;
            nodes.push(mid + if long_z { Vec2::Y } else { Vec2::X } * t * length);
        }
    }
    if nodes.is_empty() {
        return None;
    }
    // Bank points: ground next to the water on a 0.2 m grid.
    let (lo, hi) = scene.bounds();
    let mut banks = Vec::new();
    let mut p = lo;
    while p.y <= hi.y {
        p.x = lo.x;
        while p.x <= hi.x {
            let dry = scene.surface_at(p) == Surface::Ground;
            let by_water = scene.water.iter().any(|w| w.contains(p, 0.45));
            let clear = [Vec2::X, Vec2::NEG_X, Vec2::Y, Vec2::NEG_Y]
                .iter()
                .all(|d| scene.surface_at(p + *d * 0.3) != Surface::Hole);
            if dry && by_water && clear {
                banks.push(p);
            }
            p.x += 0.2;
        }
        p.y += 0.2;
    }
    let (start, end) = (
        banks.iter().copied().min_by(|a, b| a.distance(from).total_cmp(&b.distance(from)))?,
        banks.iter().copied().min_by(|a, b| a.distance(to).total_cmp(&b.distance(to)))?,
    );
    // Dijkstra over start, the footholds and end; a step costs its length plus 0.2 m.
    let all: Vec<Vec2> = std::iter::once(start).chain(nodes.iter().copied()).chain(std::iter::once(end)).collect();
    let last = all.len() - 1;
    let mut cost = vec![f32::INFINITY; all.len()];
    let mut came = vec![usize::MAX; all.len()];
    let mut done = vec![false; all.len()];
    cost[0] = 0.0;
    while let Some(i) = (0..all.len()).filter(|&i| !done[i]).min_by(|&a, &b| cost[a].total_cmp(&cost[b])) {
        if !cost[i].is_finite() || i == last {
            break;
        }
        done[i] = true;
        for j in 0..all.len() {
            let d = all[i].distance(all[j]);
            if j != i && !done[j] && d <= MAX_STEP_M && cost[i] + d + 0.2 < cost[j] {
                cost[j] = cost[i] + d + 0.2;
                came[j] = i;
            }
        }
    }
    if !cost[last].is_finite() {
        return None;
    }
    let mut chain = Vec::new();
    let mut at = came[last];
    while at != 0 && at != usize::MAX {
        chain.push(all[at]);
        at = came[at];
    }
    chain.reverse();
    Some((chain, start, end))
}

/// Plans a scene: buttons (nearest first), then goals in order; across water on footholds.
pub fn plan(scene: &Scene) -> Result<Plan, PlanError> {
    let fail = |why: String| PlanError { scene: scene.name.clone(), why };
    let grid = Grid::new(scene);
    let mut targets: Vec<(Vec2, f32, f32)> = Vec::new();
    let mut here = Vec2::from(scene.spawn.origin_m);
    let mut buttons: Vec<Vec2> = scene.buttons.iter().map(|b| Vec2::from(b.centre_m)).collect();
    while !buttons.is_empty() {
        let (i, _) = buttons
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.distance(here).total_cmp(&b.1.distance(here)))
            .ok_or_else(|| fail("no button".into()))?;
        let b = buttons.remove(i);
        targets.push((b, scene.button_hold_s + 2.5, 0.08));
        here = b;
    }
    for g in &scene.goals {
        targets.push((Vec2::from(g.centre_m), 0.0, (g.radius_m * 0.4).max(0.15)));
    }
    let mut plan = Plan::default();
    let mut here = Vec2::from(scene.spawn.origin_m);
    for (target, hold_s, arrive_m) in targets {
        let mut legs: Vec<(Vec<Vec2>, bool)> = Vec::new();
        match grid.search(here, target) {
            Some(path) => legs.push((path, false)),
            None => {
                let (chain, start, end) =
                    foothold_chain(scene, here, target).ok_or_else(|| fail(format!("{target} cannot be reached")))?;
                let to_bank = grid.search(here, start).ok_or_else(|| fail(format!("the bank at {start}")))?;
                let from_bank = grid.search(end, target).ok_or_else(|| fail(format!("{target} from the bank")))?;
                legs.push((to_bank, false));
                let mut over = vec![start];
                over.extend(&chain);
                over.push(end);
                legs.push((over, true));
                legs.push((from_bank, false));
                plan.footholds.extend(chain);
            }
        }
        let last_leg = legs.len() - 1;
        for (k, (path, crossing)) in legs.into_iter().enumerate() {
            let points = if crossing { path } else { resample(&path, 0.4) };
            let count = points.len();
            for (i, p) in points.into_iter().enumerate() {
                let end = k == last_leg && i + 1 == count;
                let speed = if crossing { 0.9 } else { speed_at(scene, p) };
                plan.route.push(Waypoint {
                    at_m: p,
                    speed_m_per_s: speed,
                    hold_s: if end { hold_s } else { 0.0 },
                    arrive_m: if end { arrive_m } else { 0.6 },
                });
            }
        }
        here = target;
    }
    Ok(plan)
}

/// Follows a route: which waypoint is next, and standing still at holds.
#[derive(Clone, Debug)]
struct RouteFollower {
    route: Vec<Waypoint>,
    next: usize,
    holding_since_s: Option<f64>,
}

/// What the follower wants now.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Want {
    /// Walk this way (world, unit) at this speed.
    Walk(Vec2, f32),
    /// Stand still (on a button, with a foot on this point; or at the end).
    Stand(Option<Vec2>),
}

impl RouteFollower {
    /// Ends a hold now (the button it waits on was pressed).
    fn release(&mut self) {
        if self.holding_since_s.take().is_some() {
            self.next += 1;
        }
    }

    fn want(&mut self, at: Vec2, time_s: f64) -> Want {
        while let Some(w) = self.route.get(self.next) {
            if at.distance(w.at_m) > w.arrive_m {
                break;
            }
            if w.hold_s > 0.0 {
                let since = *self.holding_since_s.get_or_insert(time_s);
                if time_s - since < f64::from(w.hold_s) {
                    return Want::Stand(Some(w.at_m));
                }
                self.holding_since_s = None;
            }
            self.next += 1;
        }
        let Some(w) = self.route.get(self.next) else {
            return Want::Stand(None);
        };
        let to = w.at_m - at;
        // Slow down into a hold so as to stop on it.
        let speed = if w.hold_s > 0.0 { w.speed_m_per_s.min(0.4 + to.length()) } else { w.speed_m_per_s };
        Want::Walk(to.normalize_or_zero(), speed)
    }
}

/// The facing turn toward `dir` this step (rad), at most `max_turn_rad`; none when the scene
/// holds the facing or there is nowhere to go.
fn turn_toward(avatar: &AvatarFrame, dir: Vec2, facing: Facing, max_turn_rad: f32) -> Option<f32> {
    if facing == Facing::Fixed || dir == Vec2::ZERO {
        return None;
    }
    let heading = dir.x.atan2(dir.y);
    Some(wrap_angle(heading - avatar.heading_rad).clamp(-max_turn_rad, max_turn_rad))
}

/// One planted finger: where it landed in the avatar frame and how fast it slides back.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Planted {
    id: u32,
    landed_local_m: Vec2,
    slide_m_per_s: Vec2,
    landed_s: f64,
    lift_at_s: f64,
}

impl Planted {
    fn local_at(&self, time_s: f64) -> Vec2 {
        self.landed_local_m - self.slide_m_per_s * (time_s - self.landed_s).max(0.0) as f32
    }
}

/// The TouchWalker bot's fingers (see the module documentation): alternate steps at a cadence
/// set by the wanted speed, as [`crate::gait`]'s walk and run do; each finger lands where the
/// body will be at mid-stance (or on the next foothold across water) and slides back under the
/// body at the wanted speed while it is down, the way a person's finger strokes the pad.
#[derive(Clone, Debug)]
pub struct FingerDriver {
    /// The touch region the fingers touch.
    pub region: TouchRegion,
    ui: TouchWalkerUi,
    follower: RouteFollower,
    footholds: VecDeque<Vec2>,
    fingers: [Option<Planted>; 2],
    next_land_s: [f64; 2],
    next_id: u32,
    facing: Facing,
    max_turn_rad: f32,
    /// How many landings went on planned footholds.
    pub landings_on_footholds: usize,
}

impl FingerDriver {
    /// Fingers for `plan` on `region`, turning at most `max_turn_rad` per step.
    pub fn new(plan: &Plan, facing: Facing, region: TouchRegion, max_turn_rad: f32) -> Self {
        // A finger puts the foot on a button, so the body need only come near it.
        let mut route = plan.route.clone();
        for w in route.iter_mut().filter(|w| w.hold_s > 0.0) {
            w.arrive_m = w.arrive_m.max(0.18);
        }
        Self {
            region,
            ui: TouchWalkerUi::new(region),
            follower: RouteFollower { route, next: 0, holding_since_s: None },
            footholds: plan.footholds.iter().copied().collect(),
            fingers: [None; 2],
            next_land_s: [0.0, 0.5],
            next_id: 1,
            facing,
            max_turn_rad,
            landings_on_footholds: 0,
        }
    }

    /// Whether the route is done.
    pub fn finished(&self) -> bool {
        self.follower.next >= self.follower.route.len()
    }

    /// The button being stood on was pressed: walk on.
    pub fn release_hold(&mut self) {
        self.follower.release();
    }

    /// The avatar was put back at a spawn point: lift both fingers and start the route over.
    pub fn reset(&mut self, time_s: f64) {
        self.fingers = [None; 2];
        self.next_land_s = [time_s + 0.3, time_s + 0.8];
        self.follower.next = 0;
        self.follower.holding_since_s = None;
    }

    fn land(&mut self, finger: usize, landed_local_m: Vec2, slide_m_per_s: Vec2, time_s: f64, lift_at_s: f64) {
        self.next_id += 1;
        self.fingers[finger] =
            Some(Planted { id: self.next_id, landed_local_m, slide_m_per_s, landed_s: time_s, lift_at_s });
    }

    /// The fingers down at `time_s` (after [`Self::input`] for that time): `(id, region
    /// position)`, what a scripted participant puts on a real screen.
    pub fn touches(&self, time_s: f64) -> Vec<(u32, Vec2)> {
        self.fingers
            .iter()
            .flatten()
            .map(|p| {
                let local = p.local_at(time_s).clamp_length_max(0.95);
                (p.id, self.region.region_from_avatar(local).clamp(Vec2::ZERO, Vec2::ONE))
            })
            .collect()
    }

    /// The input for the pose showing `avatar` at `time_s`.
    pub fn input(&mut self, avatar: &AvatarFrame, time_s: f64) -> FeetInput {
        let want = self.follower.want(avatar.origin_m, time_s);
        match want {
            Want::Stand(_) => {
                // Both fingers rest still beside the centre line, as a person's do to stand (on
                // a button the body is within reach of it, so one foot is on it).
                for finger in 0..2 {
                    let side = if finger == 0 { 1.0 } else { -1.0 };
                    let still = Vec2::new(0.1 * side, 0.0);
                    let settled = self.fingers[finger].is_some_and(|p| p.lift_at_s.is_infinite());
                    if !settled {
                        self.land(finger, still, Vec2::ZERO, time_s, f64::INFINITY);
                    }
                }
                self.next_land_s = [time_s + 0.1, time_s + 0.6];
            }
            Want::Walk(dir, speed) => {
                // Coming out of a stand: the fingers lift in turn.
                if self.fingers.iter().flatten().any(|p| p.lift_at_s.is_infinite()) {
                    for (k, p) in self.fingers.iter_mut().flatten().enumerate() {
                        p.lift_at_s = time_s + 0.25 * k as f64;
                    }
                }
                let running = speed > 1.6;
                let (cadence, stance_fraction) = if running {
                    (2.8 * (speed / 3.0).max(0.7), 0.35)
                } else {
                    (2.0 * (speed / 1.2).clamp(0.55, 1.3), 17.0 / 30.0)
                };
                let cycle_s = 2.0 / f64::from(cadence);
                let stance_s = cycle_s * stance_fraction;
                // The way to go in the avatar's frame.
                let travel = avatar.local_from_world_ground(avatar.origin_m + dir);
                let sideways = travel.x.abs() > 0.7;
                let half_spacing = if sideways { 0.18 } else { 0.1 };
                for finger in 0..2 {
                    if let Some(p) = self.fingers[finger]
                        && time_s >= p.lift_at_s
                    {
                        self.fingers[finger] = None;
                    }
                    if self.fingers[finger].is_none() && time_s >= self.next_land_s[finger] {
                        let side = if finger == 0 { 1.0 } else { -1.0 };
                        let slide = travel * speed;
                        let natural = slide * stance_s as f32 * 0.5 + Vec2::new(half_spacing * side, 0.0);
                        let natural_world = avatar.world_from_local_ground(natural);
                        // Footholds the body has passed are gone; once on the chain, every
                        // landing takes the next one.
                        while self.footholds.front().is_some_and(|h| avatar.local_from_world_ground(*h).y < -0.15) {
                            self.footholds.pop_front();
                        }
                        let crossing = self.landings_on_footholds > 0;
                        let landing = match self.footholds.front() {
                            Some(&hold)
                                if hold.distance(natural_world) < 0.45
                                    || (crossing && hold.distance(avatar.origin_m) < 0.9) =>
                            {
                                self.footholds.pop_front();
                                self.landings_on_footholds += 1;
                                avatar.local_from_world_ground(hold)
                            }
                            _ => natural,
                        };
                        self.land(finger, landing, slide, time_s, time_s + stance_s);
                        self.next_land_s[finger] = time_s + cycle_s;
                        // Keep the two fingers half a cycle apart.
                        let other = 1 - finger;
                        self.next_land_s[other] = self.next_land_s[other].max(time_s + cycle_s / 2.0);
                    }
                }
            }
        }
        let touches = self.touches(time_s);
        self.ui.apply_frame(&TouchFrame { time_secs: time_s, touches, joystick: Vec2::ZERO });
        let mut input = self.ui.input();
        let dir = match want {
            Want::Walk(dir, _) => dir,
            Want::Stand(_) => Vec2::ZERO,
        };
        input.turn_rad = turn_toward(avatar, dir, self.facing, self.max_turn_rad);
        input
    }
}

/// The joystick bot's stick: along the route at each waypoint's speed, facing the way it goes.
#[derive(Clone, Debug)]
pub struct StickDriver {
    follower: RouteFollower,
    speeds: StickSpeeds,
    facing: Facing,
    max_turn_rad: f32,
}

impl StickDriver {
    /// A stick for `plan` with the session's announced speeds.
    pub fn new(plan: &Plan, facing: Facing, speeds: StickSpeeds, max_turn_rad: f32) -> Self {
        Self {
            follower: RouteFollower { route: plan.route.clone(), next: 0, holding_since_s: None },
            speeds,
            facing,
            max_turn_rad,
        }
    }

    /// Whether the route is done.
    pub fn finished(&self) -> bool {
        self.follower.next >= self.follower.route.len()
    }

    /// The button being stood on was pressed: walk on.
    pub fn release_hold(&mut self) {
        self.follower.release();
    }

    /// The avatar was put back at a spawn point: start the route over.
    pub fn reset(&mut self) {
        self.follower.next = 0;
        self.follower.holding_since_s = None;
    }

    /// The stick deflection (x right, y front) and facing turn for the pose showing `avatar`.
    pub fn input(&mut self, avatar: &AvatarFrame, time_s: f64) -> (Vec2, Option<f32>) {
        match self.follower.want(avatar.origin_m, time_s) {
            Want::Stand(_) => (Vec2::ZERO, None),
            Want::Walk(dir, speed) => {
                let local = avatar.local_from_world_ground(avatar.origin_m + dir * speed);
                (stick_for_velocity(local, &self.speeds), turn_toward(avatar, dir, self.facing, self.max_turn_rad))
            }
        }
    }
}

/// The area a route keeps to (for tests and drawing): ground minus holes.
pub fn walkable(scene: &Scene, p: Vec2) -> bool {
    scene.surface_at(p) == Surface::Ground && !scene.holes.iter().any(|h: &Area| h.contains(p, 0.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped(name: &str) -> Scene {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../scenes/{name}.json"));
        let text = std::fs::read_to_string(&path).expect("a shipped scene");
        Scene::from_json(&format!("{name}.json"), &text).expect("it parses")
    }

    #[test]
    fn routes_keep_clear_of_holes_and_reach_every_target() {
        for name in ["s1", "s3", "s4", "s5", "tutorial-1"] {
            let scene = shipped(name);
            let plan = plan(&scene).unwrap_or_else(|e| panic!("{e}"));
            for w in plan.route.windows(2) {
                for k in 0..=10 {
                    let p = w[0].at_m.lerp(w[1].at_m, k as f32 / 10.0);
                    assert!(walkable(&scene, p), "{name}: the route crosses {:?} at {p}", scene.surface_at(p));
                }
            }
            let end = plan.route.last().map(|w| w.at_m).expect("a route");
            if let Some(goal) = scene.goals.last() {
                assert!(end.distance(Vec2::from(goal.centre_m)) < 0.01, "{name}: the route ends at the last goal");
            }
            let holds = plan.route.iter().filter(|w| w.hold_s > 0.0).count();
            assert_eq!(holds, scene.buttons.len(), "{name}: one stop per button");
        }
    }

    #[test]
    fn the_river_is_crossed_on_a_chain_of_footholds_one_step_apart() {
        let scene = shipped("t2");
        let plan = plan(&scene).unwrap_or_else(|e| panic!("{e}"));
        assert!(plan.footholds.len() >= 12, "{} footholds across 10 m of water", plan.footholds.len());
        for w in plan.footholds.windows(2) {
            assert!(w[0].distance(w[1]) <= MAX_STEP_M + 1e-4, "{} to {}", w[0], w[1]);
        }
        for f in &plan.footholds {
            assert!(matches!(scene.surface_at(*f), Surface::Stone(_) | Surface::Plank(_)), "{f} is a foothold");
        }
    }

    #[test]
    fn zones_set_the_speed_along_the_route() {
        let scene = shipped("s2");
        let plan = plan(&scene).unwrap_or_else(|e| panic!("{e}"));
        let speed_at_z = |z: f32| {
            plan.route
                .iter()
                .min_by(|a, b| (a.at_m.y - z).abs().total_cmp(&(b.at_m.y - z).abs()))
                .map(|w| w.speed_m_per_s)
        };
        assert!(speed_at_z(9.0) >= Some(2.0), "fast through the wind: {:?}", speed_at_z(9.0));
        assert!(speed_at_z(22.0) <= Some(0.6), "slow in the limit zone: {:?}", speed_at_z(22.0));
        assert_eq!(speed_at_z(30.0), Some(WALK_M_PER_S));
    }
}
