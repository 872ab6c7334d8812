//! The rules of one stage, as a state machine over observations of the avatar (its frame and its
//! feet on the scene): falls and resets, water contacts (once per touch), sinking planks, foot
//! buttons (held for the scene's time), wind and speed-limit zones, rolling obstacles that bounce
//! the avatar, goals in order, completion time. It owns every metric of the stage and says what
//! the client must send: labelled marks for the recording and `move`s for the server. No I/O and
//! no clock of its own, so the browser (wasm), the bot and the tests run the same rules.

use glam::Vec2;
use serde::Serialize;
use touchwalker_motion::AvatarFrame;
pub use touchwalker_proto::StageMetrics;
use touchwalker_proto::{AvatarInfo, Mark, Move, STAGE_END_LABEL, StageEnd};

use super::scene::{Scene, Surface};

/// How long after a reset falls are not judged (s): the move needs a step to arrive.
pub const RESET_GRACE_S: f64 = 1.0;
/// Radius of the avatar's body against rolling obstacles (m).
pub const BODY_RADIUS_M: f32 = 0.25;
/// Time after a collision in which the same lane cannot hit again (s).
pub const HIT_COOLDOWN_S: f64 = 1.0;
/// How often the wind's push is sent (s).
pub const WIND_PUSH_PERIOD_S: f64 = 0.2;
/// Time constant of the walking-speed estimate (s).
pub const SPEED_TIME_CONSTANT_S: f64 = 0.3;

/// One foot as the rules see it: where its foot point is on the ground (after leg IK on the
/// scene) and whether it touches down.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FootSample {
    /// World `[x, z]` (m).
    pub ground_m: Vec2,
    /// In contact with the ground.
    pub contact: bool,
}

/// What the rules observe once per pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    /// The client's clock (s, any origin, never going back).
    pub time_s: f64,
    /// The avatar frame.
    pub avatar: AvatarFrame,
    /// `[left, right]`.
    pub feet: [FootSample; 2],
}

/// What the client must send for the stage.
#[derive(Clone, Debug, PartialEq)]
pub enum TaskAction {
    /// A labelled mark for the recording.
    Mark(Mark),
    /// A move of the avatar.
    Move(Move),
}

/// Where the stage is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StagePhase {
    /// Not started.
    Waiting,
    /// Running.
    Running,
    /// Finished.
    Complete,
}

/// The live state the renderer shows beside the metrics.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct StageView {
    /// The next goal's index (`None` when all are reached).
    pub next_goal: Option<usize>,
    /// Per button: held seconds (0 when not stood on) and whether pressed.
    pub buttons: Vec<(f32, bool)>,
    /// Per plank: how far it has sunk (m).
    pub plank_sink_m: Vec<f32>,
    /// Every rolling ball's centre, world `[x, z]`.
    pub balls_m: Vec<[f32; 2]>,
    /// Seconds since the start.
    pub elapsed_s: f64,
    /// The walking speed estimate (m/s, without the scene's pushes).
    pub speed_m_per_s: f32,
    /// Whether the avatar is in a zone's violation now (wind too slow or limit exceeded).
    pub violating: bool,
}

/// The rules of one stage (see the module documentation).
#[derive(Clone, Debug)]
pub struct StageRunner {
    scene: Scene,
    phase: StagePhase,
    metrics: StageMetrics,
    started_s: f64,
    last: Option<Observation>,
    grace_until_s: f64,
    next_goal: usize,
    button_held_s: Vec<f32>,
    button_pressed: Vec<bool>,
    plank_sink_m: Vec<f32>,
    in_water: [bool; 2],
    wind_pending_m: Vec2,
    wind_sent_s: f64,
    lane_hit_s: Vec<f64>,
    /// Shift already asked of the server and not yet seen in a pose (m).
    shift_pending_m: Vec2,
    skip_speed: bool,
    speed_m_per_s: f32,
    violation: Option<(String, f64)>,
    /// Since when the stage's clock stands still (the study paused), if it does.
    paused_since_s: Option<f64>,
}

fn mark(label: &str, data: serde_json::Value, time_s: f64) -> TaskAction {
    TaskAction::Mark(Mark { label: label.into(), data: Some(data), client_time_ms: Some(time_s * 1e3) })
}

impl StageRunner {
    /// A runner for `scene`, waiting for [`Self::start`].
    pub fn new(scene: Scene) -> Self {
        let (buttons, planks, lanes) = (scene.buttons.len(), scene.planks.len(), scene.obstacles.len());
        let metrics = StageMetrics { stage: scene.name.clone(), ..StageMetrics::default() };
        Self {
            scene,
            phase: StagePhase::Waiting,
            metrics,
            started_s: 0.0,
            last: None,
            grace_until_s: 0.0,
            next_goal: 0,
            button_held_s: vec![0.0; buttons],
            button_pressed: vec![false; buttons],
            plank_sink_m: vec![0.0; planks],
            in_water: [false; 2],
            wind_pending_m: Vec2::ZERO,
            wind_sent_s: 0.0,
            lane_hit_s: vec![f64::NEG_INFINITY; lanes],
            shift_pending_m: Vec2::ZERO,
            skip_speed: true,
            speed_m_per_s: 0.0,
            violation: None,
            paused_since_s: None,
        }
    }

    /// The scene.
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// Where the stage is.
    pub fn phase(&self) -> StagePhase {
        self.phase
    }

    /// The metrics so far.
    pub fn metrics(&self) -> &StageMetrics {
        &self.metrics
    }

    /// The live state for the screen.
    pub fn view(&self) -> StageView {
        let elapsed_s = if self.phase == StagePhase::Waiting {
            0.0
        } else if let Some(since) = self.paused_since_s {
            since - self.started_s
        } else {
            self.metrics.completion_time_s.unwrap_or_else(|| self.last.map_or(0.0, |o| o.time_s - self.started_s))
        };
        StageView {
            next_goal: (self.next_goal < self.scene.goals.len()).then_some(self.next_goal),
            buttons: self.button_held_s.iter().copied().zip(self.button_pressed.iter().copied()).collect(),
            plank_sink_m: self.plank_sink_m.clone(),
            balls_m: self
                .scene
                .obstacles
                .iter()
                .flat_map(|o| o.balls_at(elapsed_s as f32))
                .map(|b| b.to_array())
                .collect(),
            elapsed_s,
            speed_m_per_s: self.speed_m_per_s,
            violating: self.violation.is_some(),
        }
    }

    fn spawn_move(&self, reason: &str) -> TaskAction {
        let s = self.scene.spawn;
        TaskAction::Move(Move {
            to: Some(AvatarInfo { origin_m: s.origin_m, heading_rad: s.heading_rad }),
            by_m: None,
            reason: Some(reason.into()),
        })
    }

    /// Starts the stage at `time_s`: a start mark and the move to the spawn point.
    pub fn start(&mut self, time_s: f64) -> Vec<TaskAction> {
        self.phase = StagePhase::Running;
        self.paused_since_s = None;
        self.started_s = time_s;
        self.grace_until_s = time_s + RESET_GRACE_S;
        self.skip_speed = true;
        self.wind_sent_s = time_s;
        let data = serde_json::json!({ "stage": self.scene.name, "title": self.scene.title });
        vec![mark("task:stage_start", data, time_s), self.spawn_move("start")]
    }

    /// Stops the stage's clock at `time_s` (the study paused): observations are not judged and
    /// the elapsed time stands until [`Self::resume`].
    pub fn pause(&mut self, time_s: f64) {
        if self.phase == StagePhase::Running && self.paused_since_s.is_none() {
            self.paused_since_s = Some(time_s);
        }
    }

    /// Runs the clock again at `time_s`: every time the rules keep moves on by the pause, so the
    /// pause counts toward neither the elapsed time nor a button's hold or a plank's sinking.
    pub fn resume(&mut self, time_s: f64) {
        let Some(since) = self.paused_since_s.take() else {
            return;
        };
        let paused = (time_s - since).max(0.0);
        self.started_s += paused;
        self.grace_until_s += paused;
        self.wind_sent_s += paused;
        self.lane_hit_s.iter_mut().for_each(|t| *t += paused);
        if let Some((_, since)) = self.violation.as_mut() {
            *since += paused;
        }
        if let Some(last) = self.last.as_mut() {
            last.time_s += paused;
        }
    }

    /// Whether the clock stands (see [`Self::pause`]).
    pub fn paused(&self) -> bool {
        self.paused_since_s.is_some()
    }

    /// Ends a running stage at `time_s` without its goals (`reason`: `time_limit`, or the
    /// participant moving on): the end mark carries the metrics so far and the reason; the
    /// completion time stays empty.
    pub fn stop(&mut self, time_s: f64, reason: &str) -> Vec<TaskAction> {
        if self.phase != StagePhase::Running {
            return Vec::new();
        }
        self.resume(time_s);
        let elapsed = time_s - self.started_s;
        let limit = f64::from(self.scene.time_limit_s);
        let mut actions = Vec::new();
        if limit > 0.0 && elapsed > limit && !self.metrics.over_time {
            self.metrics.over_time = true;
            let data = serde_json::json!({ "stage": self.scene.name, "t": elapsed, "limit_s": limit });
            actions.push(mark("task:over_time", data, time_s));
        }
        if let Some((zone, since)) = self.violation.take() {
            let data = serde_json::json!({ "stage": self.scene.name, "zone": zone, "duration_s": time_s - since });
            actions.push(mark("task:speed_violation", data, time_s));
        }
        self.phase = StagePhase::Complete;
        let end = StageEnd { metrics: self.metrics.clone(), ended: Some(reason.to_owned()), t: Some(elapsed) };
        actions.push(mark(STAGE_END_LABEL, end.to_data(), time_s));
        actions
    }

    /// Judges one observation; what to send. Nothing happens before [`Self::start`], while
    /// paused, or after the end.
    pub fn observe(&mut self, obs: &Observation) -> Vec<TaskAction> {
        let mut actions = Vec::new();
        if self.paused_since_s.is_some() {
            return actions;
        }
        if self.phase != StagePhase::Running {
            self.last = Some(*obs);
            return actions;
        }
        let dt = self.last.map_or(0.0, |l| (obs.time_s - l.time_s).max(0.0));
        let elapsed = obs.time_s - self.started_s;
        let stage_name = self.scene.name.clone();
        let data = move |extra: serde_json::Value| {
            let mut value = serde_json::json!({ "stage": stage_name, "t": (elapsed * 1e3).round() / 1e3 });
            if let (Some(map), serde_json::Value::Object(more)) = (value.as_object_mut(), extra) {
                map.extend(more);
            }
            value
        };
        self.update_speed(obs, dt);
        let surfaces = obs.feet.map(|f| self.scene.surface_at(f.ground_m));

        // Planks sink while stood on.
        for (i, plank) in self.scene.planks.iter().enumerate() {
            let stood = (0..2).any(|s| obs.feet[s].contact && surfaces[s] == Surface::Plank(i));
            let rate = if stood { plank.sink_m_per_s } else { -plank.rise_m_per_s };
            self.plank_sink_m[i] = (self.plank_sink_m[i] + rate * dt as f32).clamp(0.0, plank.freeboard_m + 0.05);
        }

        // Falls: a foot touching down in a hole sends the avatar back to the spawn point.
        let fell =
            obs.time_s >= self.grace_until_s && (0..2).any(|s| obs.feet[s].contact && surfaces[s] == Surface::Hole);
        if fell {
            self.metrics.falls += 1;
            actions.push(mark("task:fall", data(serde_json::json!({ "falls": self.metrics.falls })), obs.time_s));
            actions.push(self.spawn_move("fall"));
            self.grace_until_s = obs.time_s + RESET_GRACE_S;
            self.skip_speed = true;
            self.wind_pending_m = Vec2::ZERO;
            self.in_water = [false; 2];
            self.button_held_s.iter_mut().for_each(|h| *h = 0.0);
            self.last = Some(*obs);
            return actions;
        }

        // Water: counted once per touch of each foot.
        for (s, (foot, surface)) in obs.feet.iter().zip(surfaces).enumerate() {
            let wet = foot.contact
                && match surface {
                    Surface::Water => true,
                    Surface::Plank(i) => self.plank_sink_m[i] >= self.scene.planks[i].freeboard_m,
                    _ => false,
                };
            if wet && !self.in_water[s] {
                self.metrics.water_contacts += 1;
                let side = if s == 0 { "left" } else { "right" };
                let extra = serde_json::json!({ "foot": side, "water_contacts": self.metrics.water_contacts });
                actions.push(mark("task:water", data(extra), obs.time_s));
            }
            self.in_water[s] = wet;
        }

        // Buttons: one foot on it without a break for the hold time.
        for (i, button) in self.scene.buttons.iter().enumerate() {
            let centre = Vec2::from(button.centre_m);
            let on = (0..2).any(|s| obs.feet[s].contact && obs.feet[s].ground_m.distance(centre) <= button.radius_m);
            if !on {
                self.button_held_s[i] = 0.0;
                continue;
            }
            self.button_held_s[i] += dt as f32;
            if !self.button_pressed[i] && self.button_held_s[i] >= self.scene.button_hold_s {
                self.button_pressed[i] = true;
                self.metrics.button_presses += 1;
                let extra = serde_json::json!({ "button": i, "button_presses": self.metrics.button_presses });
                actions.push(mark("task:button", data(extra), obs.time_s));
            }
        }

        // Zones: wind pushes, and both kinds judge the walking speed.
        let here = obs.avatar.origin_m;
        let mut violating = None;
        for (i, wind) in self.scene.wind.iter().enumerate() {
            if wind.area.contains(here, 0.0) {
                self.wind_pending_m += Vec2::from(wind.push_m_per_s) * dt as f32;
                if wind.min_speed_m_per_s > 0.0 && self.speed_m_per_s < wind.min_speed_m_per_s {
                    self.metrics.wind_violation_s += dt;
                    violating = Some(format!("wind/{i}"));
                }
            }
        }
        for (i, zone) in self.scene.speed_limits.iter().enumerate() {
            if zone.area.contains(here, 0.0) && self.speed_m_per_s > zone.max_speed_m_per_s {
                self.metrics.limit_violation_s += dt;
                violating = Some(format!("limit/{i}"));
            }
        }
        match (&self.violation, &violating) {
            (Some((zone, since)), now) if now.as_ref() != Some(zone) => {
                let extra = serde_json::json!({ "zone": zone, "duration_s": obs.time_s - since });
                actions.push(mark("task:speed_violation", data(extra), obs.time_s));
                self.violation = now.clone().map(|z| (z, obs.time_s));
            }
            (None, Some(zone)) => self.violation = Some((zone.clone(), obs.time_s)),
            _ => {}
        }
        if obs.time_s - self.wind_sent_s >= WIND_PUSH_PERIOD_S {
            if self.wind_pending_m.length() > 1e-3 {
                let by = self.wind_pending_m.clamp_length_max(touchwalker_proto::MOVE_BY_MAX_M);
                actions.push(TaskAction::Move(Move {
                    to: None,
                    by_m: Some(by.to_array()),
                    reason: Some("wind".into()),
                }));
                self.shift_pending_m += by;
                self.wind_pending_m = Vec2::ZERO;
            }
            self.wind_sent_s = obs.time_s;
        }

        // Rolling obstacles bounce the avatar along their roll.
        for (i, lane) in self.scene.obstacles.iter().enumerate() {
            if obs.time_s - self.lane_hit_s[i] < HIT_COOLDOWN_S {
                continue;
            }
            let hit = lane.balls_at(elapsed as f32).iter().any(|b| b.distance(here) < lane.radius_m + BODY_RADIUS_M);
            if hit {
                self.lane_hit_s[i] = obs.time_s;
                self.metrics.collisions += 1;
                let by = lane.direction() * lane.bounce_m;
                let extra = serde_json::json!({ "lane": i, "collisions": self.metrics.collisions });
                actions.push(mark("task:collision", data(extra), obs.time_s));
                actions.push(TaskAction::Move(Move {
                    to: None,
                    by_m: Some(by.to_array()),
                    reason: Some("bounce".into()),
                }));
                self.shift_pending_m += by;
            }
        }

        // Goals, in order; the end.
        if let Some(goal) = self.scene.goals.get(self.next_goal)
            && here.distance(Vec2::from(goal.centre_m)) <= goal.radius_m
        {
            let extra = serde_json::json!({ "goal": self.next_goal });
            actions.push(mark("task:goal", data(extra), obs.time_s));
            self.next_goal += 1;
            self.metrics.goals_reached = self.next_goal;
        }
        let limit = f64::from(self.scene.time_limit_s);
        if limit > 0.0 && elapsed > limit && !self.metrics.over_time {
            self.metrics.over_time = true;
            actions.push(mark("task:over_time", data(serde_json::json!({ "limit_s": limit })), obs.time_s));
        }
        if self.next_goal == self.scene.goals.len() && self.button_pressed.iter().all(|&p| p) {
            if let Some((zone, since)) = self.violation.take() {
                let extra = serde_json::json!({ "zone": zone, "duration_s": obs.time_s - since });
                actions.push(mark("task:speed_violation", data(extra), obs.time_s));
            }
            self.phase = StagePhase::Complete;
            self.metrics.completion_time_s = Some(elapsed);
            let end = StageEnd { metrics: self.metrics.clone(), ..StageEnd::default() };
            actions.push(mark(STAGE_END_LABEL, end.to_data(), obs.time_s));
        }
        self.last = Some(*obs);
        actions
    }

    /// The walking speed: the avatar's displacement less the pushes the scene asked for, smoothed.
    fn update_speed(&mut self, obs: &Observation, dt: f64) {
        let Some(last) = self.last else {
            return;
        };
        if self.skip_speed || dt <= 0.0 {
            self.skip_speed = false;
            self.shift_pending_m = Vec2::ZERO;
            return;
        }
        let walked = obs.avatar.origin_m - last.avatar.origin_m - self.shift_pending_m;
        self.shift_pending_m = Vec2::ZERO;
        let speed = walked.length() / dt as f32;
        let follow = 1.0 - (-dt / SPEED_TIME_CONSTANT_S).exp() as f32;
        self.speed_m_per_s += (speed - self.speed_m_per_s) * follow;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(extra: &str) -> Scene {
        let text = format!(
            r#"{{"format": "touchwalker-scene", "version": 1, "name": "rules", "title": "Rules",
                "instruction": "-", "spawn": {{"origin_m": [0, 0]}},
                "ground": [{{"rect": {{"min_m": [-3, -1], "max_m": [3, 30]}}}}],
                "goals": [{{"centre_m": [0, 25], "radius_m": 0.5}}] {extra} }}"#
        );
        Scene::from_json("rules.json", &text).expect("the test scene parses")
    }

    /// Observes the avatar standing at `at` with both feet down there, `steps` times 1/30 s apart.
    /// Pushes the runner asks for move the avatar (and its feet), as the server would.
    struct Walker {
        runner: StageRunner,
        time_s: f64,
        actions: Vec<TaskAction>,
        pushed_m: Vec2,
    }

    impl Walker {
        fn new(scene: Scene) -> Self {
            let mut runner = StageRunner::new(scene);
            let actions = runner.start(0.0);
            Self { runner, time_s: 0.0, actions, pushed_m: Vec2::ZERO }
        }

        fn at(&mut self, origin: Vec2, feet: [(Vec2, bool); 2], steps: usize) {
            for _ in 0..steps {
                self.time_s += 1.0 / 30.0;
                let shift = self.pushed_m;
                let feet = feet.map(|(ground_m, contact)| FootSample { ground_m: ground_m + shift, contact });
                let obs = Observation {
                    time_s: self.time_s,
                    avatar: AvatarFrame { origin_m: origin + shift, heading_rad: 0.0 },
                    feet,
                };
                let actions = self.runner.observe(&obs);
                for action in &actions {
                    if let TaskAction::Move(Move { by_m: Some(by), .. }) = action {
                        self.pushed_m += Vec2::from(*by);
                    }
                }
                self.actions.extend(actions);
            }
        }

        fn stand(&mut self, at: Vec2, steps: usize) {
            self.at(at, [(at + Vec2::X * 0.1, true), (at - Vec2::X * 0.1, true)], steps);
        }

        fn labels(&self) -> Vec<&str> {
            self.actions
                .iter()
                .filter_map(|a| match a {
                    TaskAction::Mark(m) => Some(m.label.as_str()),
                    TaskAction::Move(_) => None,
                })
                .collect()
        }

        fn moves(&self) -> Vec<&Move> {
            self.actions
                .iter()
                .filter_map(|a| match a {
                    TaskAction::Move(m) => Some(m),
                    TaskAction::Mark(_) => None,
                })
                .collect()
        }
    }

    #[test]
    fn a_foot_down_in_a_hole_is_a_fall_that_resets_to_the_spawn_point() {
        let mut w = Walker::new(scene(r#", "holes": [{"circle": {"centre_m": [0, 5], "radius_m": 0.6}}]"#));
        assert_eq!(w.moves().len(), 1, "the start moves the avatar to its spawn point");
        w.stand(Vec2::new(0.0, 3.0), 40);
        assert_eq!(w.runner.metrics().falls, 0);
        // A swinging foot over the hole is no fall; touching down is.
        w.at(Vec2::new(0.0, 4.6), [(Vec2::new(0.0, 5.0), false), (Vec2::new(0.0, 4.3), true)], 5);
        assert_eq!(w.runner.metrics().falls, 0, "a foot in the air over a hole does not fall");
        w.at(Vec2::new(0.0, 4.6), [(Vec2::new(0.0, 5.0), true), (Vec2::new(0.0, 4.3), true)], 5);
        assert_eq!(w.runner.metrics().falls, 1, "one fall, then the grace period");
        let reset = w.moves()[1];
        assert_eq!((reset.to.map(|t| t.origin_m), reset.reason.as_deref()), (Some([0.0, 0.0]), Some("fall")));
        assert!(w.labels().contains(&"task:fall"));
        w.at(Vec2::new(0.0, 4.6), [(Vec2::new(0.0, 5.0), true), (Vec2::new(0.0, 4.3), true)], 40);
        assert_eq!(w.runner.metrics().falls, 2, "still in the hole after the grace period: a second fall");
    }

    #[test]
    fn a_pause_stops_the_clock_and_a_button_hold() {
        let mut w = Walker::new(scene(r#", "buttons": [{"centre_m": [1, 2], "radius_m": 0.3}]"#));
        let button = Vec2::new(1.0, 2.0);
        let on = [(button, true), (button - Vec2::X * 0.5, true)];
        w.at(button, on, 15);
        let before = w.runner.view().elapsed_s;
        w.runner.pause(w.time_s);
        w.at(button, on, 90);
        assert!(w.runner.paused());
        assert!((w.runner.view().elapsed_s - before).abs() < 1e-9, "the clock stands while paused");
        assert_eq!(w.runner.metrics().button_presses, 0, "3 s paused on the button press nothing");
        w.runner.resume(w.time_s);
        w.at(button, on, 1);
        assert!((w.runner.view().elapsed_s - before - 1.0 / 30.0).abs() < 1e-6, "{}", w.runner.view().elapsed_s);
        assert_eq!(w.runner.metrics().button_presses, 0, "the first step after the pause is one step of hold");
        w.at(button, on, 20);
        assert_eq!(w.runner.metrics().button_presses, 1, "0.5 s before and 0.7 s after the pause press it");
    }

    #[test]
    fn a_stage_stopped_at_its_time_limit_ends_with_the_reason_and_no_completion_time() {
        let mut w = Walker::new(scene(r#", "time_limit_s": 2"#));
        w.stand(Vec2::new(0.0, 3.0), 75);
        assert!(w.runner.metrics().over_time);
        let end = w.runner.stop(w.time_s, "time_limit");
        assert_eq!(w.runner.phase(), StagePhase::Complete);
        let TaskAction::Mark(mark) = end.last().expect("an end mark") else { panic!("{end:?}") };
        assert_eq!(mark.label, "task:stage_end");
        let data = mark.data.as_ref().expect("the metrics");
        assert_eq!((data["ended"].as_str(), data["completion_time_s"].is_null()), (Some("time_limit"), true));
        assert!(w.runner.stop(w.time_s, "time_limit").is_empty(), "an ended stage ends once");
    }

    #[test]
    fn a_button_needs_one_second_of_unbroken_contact() {
        let mut w = Walker::new(scene(r#", "buttons": [{"centre_m": [1, 2], "radius_m": 0.3}]"#));
        let button = Vec2::new(1.0, 2.0);
        let on = |contact| [(button, contact), (button - Vec2::X * 0.5, true)];
        w.at(button, on(true), 25);
        w.at(button, on(false), 2);
        w.at(button, on(true), 25);
        assert_eq!(w.runner.metrics().button_presses, 0, "two 0.83 s touches with a break do not press it");
        w.at(button, on(true), 6);
        assert_eq!(w.runner.metrics().button_presses, 1, "31 frames (1.03 s) unbroken press it");
        w.at(button, on(true), 60);
        assert_eq!(w.runner.metrics().button_presses, 1, "a pressed button stays pressed, counted once");
        assert!(w.runner.view().buttons[0].1);
    }

    #[test]
    fn water_contacts_count_once_per_touch() {
        let mut w = Walker::new(scene(r#", "water": [{"rect": {"min_m": [-3, 30], "max_m": [3, 40]}}]"#));
        let water = Vec2::new(0.0, 32.0);
        let dry = Vec2::new(0.0, 29.0);
        w.at(dry, [(water, true), (dry, true)], 20);
        assert_eq!(w.runner.metrics().water_contacts, 1, "a long touch is one contact");
        w.at(dry, [(water, false), (dry, true)], 3);
        w.at(dry, [(water, true), (dry, true)], 3);
        assert_eq!(w.runner.metrics().water_contacts, 2, "lifted and put down again: a second contact");
        w.at(dry, [(water, true), (water, true)], 3);
        assert_eq!(w.runner.metrics().water_contacts, 3, "the other foot's touch counts on its own");
        assert_eq!(w.labels().iter().filter(|l| **l == "task:water").count(), 3);
    }

    #[test]
    fn a_plank_sinks_while_stood_on_until_it_is_under_water() {
        let extra = r#", "water": [{"rect": {"min_m": [-3, 30], "max_m": [3, 40]}}],
            "planks": [{"min_m": [-0.5, 31], "max_m": [0.5, 33], "sink_m_per_s": 0.05, "rise_m_per_s": 0.1, "freeboard_m": 0.1}]"#;
        let mut w = Walker::new(scene(extra));
        let plank = Vec2::new(0.0, 32.0);
        w.at(plank, [(plank, true), (plank, false)], 30);
        let sunk = w.runner.view().plank_sink_m[0];
        assert!((sunk - 0.05).abs() < 0.005, "1 s on it sinks it 5 cm: {sunk}");
        assert_eq!(w.runner.metrics().water_contacts, 0, "not yet under water");
        w.at(plank, [(plank, true), (plank, false)], 40);
        assert_eq!(w.runner.metrics().water_contacts, 1, "after 2 s its top is under water: a water contact");
        w.at(plank, [(plank, false), (plank, false)], 30);
        assert!(w.runner.view().plank_sink_m[0] < 0.05, "left alone it rises again");
    }

    #[test]
    fn wind_pushes_back_and_judges_the_speed_and_limits_judge_it_too() {
        let extra = r#", "wind": [{"area": {"rect": {"min_m": [-3, 2], "max_m": [3, 6]}}, "push_m_per_s": [0, -1], "min_speed_m_per_s": 1.5}],
            "speed_limits": [{"area": {"rect": {"min_m": [-3, 10], "max_m": [3, 14]}}, "max_speed_m_per_s": 0.8}]"#;
        let mut w = Walker::new(scene(extra));
        // Standing in the wind: pushed back and too slow.
        w.stand(Vec2::new(0.0, 3.0), 30);
        let pushed: f32 = w.moves().iter().filter_map(|m| m.by_m).map(|b| b[1]).sum();
        assert!((-1.0..-0.75).contains(&pushed), "1 s in a 1 m/s wind pushes about 1 m back: {pushed}");
        assert!((w.runner.metrics().wind_violation_s - 1.0).abs() < 0.1, "{:?}", w.runner.metrics());
        // Walking 2 m/s through the limit zone.
        w.pushed_m = Vec2::ZERO;
        let mut z = 10.0;
        for _ in 0..40 {
            z += 2.0 / 30.0;
            w.stand(Vec2::new(0.0, z), 1);
        }
        let limit = w.runner.metrics().limit_violation_s;
        assert!(limit > 0.8, "2 m/s in a 0.8 m/s zone is a violation: {limit}");
        assert!(w.labels().contains(&"task:speed_violation"));
    }

    #[test]
    fn a_rolling_ball_bounces_the_avatar_and_counts_a_collision() {
        let extra = r#", "obstacles": [{"from_m": [0, 12], "to_m": [0, 0], "radius_m": 0.4, "speed_m_per_s": 4, "interval_s": 10, "bounce_m": 1.5}]"#;
        let mut w = Walker::new(scene(extra));
        w.stand(Vec2::new(0.0, 4.0), 70);
        assert_eq!(w.runner.metrics().collisions, 1, "{:?}", w.runner.metrics());
        let bounce = w.moves().iter().find(|m| m.reason.as_deref() == Some("bounce")).and_then(|m| m.by_m);
        assert_eq!(bounce, Some([0.0, -1.5]), "bounced down the slope");
    }

    #[test]
    fn reaching_the_goals_in_order_completes_the_stage_with_its_time() {
        let mut w = Walker::new(scene(""));
        w.stand(Vec2::new(0.0, 10.0), 30);
        assert_eq!(w.runner.phase(), StagePhase::Running);
        w.stand(Vec2::new(0.0, 25.2), 1);
        assert_eq!(w.runner.phase(), StagePhase::Complete);
        let time = w.runner.metrics().completion_time_s.expect("a time");
        assert!((time - 31.0 / 30.0).abs() < 1e-6, "{time}");
        assert_eq!(w.labels().last(), Some(&"task:stage_end"));
        w.stand(Vec2::new(0.0, 3.0), 10);
        assert_eq!(w.runner.metrics().completion_time_s, Some(time), "nothing changes after the end");
    }
}
