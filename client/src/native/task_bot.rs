//! The task bot (`touchwalker-client bot --task t2 --condition touchwalker|joystick`): it loads
//! the task's scenes from the server (`/scenes/`), plans each one ([`crate::task::planner`]),
//! plays it in one lockstep session — fingers through TouchWalker-UI, or the movement stick —
//! with the same stage rules the browser runs, sends every mark and move they ask for, and
//! reports each stage's metrics. A seed varies the bot as people vary: its pace (±8 %), its
//! first step, and (TouchWalker) where exactly each finger lands (±3 cm) or (joystick) its aim
//! (±3°).

use std::time::Duration;

use anyhow::{Context as _, bail};
use glam::Vec2;
use serde::Serialize;
use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
use tokio::net::TcpStream;
use touchwalker_motion::AvatarFrame;
use touchwalker_proto::{Condition, Encoding, Mode};

use super::bot::machine;
use super::connection::Connection;
use super::server_metrics::metrics_address;
use crate::pose::AvatarSkeleton;
use crate::protocol::{ClientConfig, ProtocolClient, Received};
use crate::task::feet::SceneFeet;
use crate::task::planner::{FingerDriver, StickDriver, plan};
use crate::task::stage::{StageMetrics, StagePhase, StageRunner, TaskAction};
use crate::task::{Scene, TaskList};
use crate::ui::TouchRegion;

/// What to play.
#[derive(Clone, Debug)]
pub struct TaskBotOptions {
    /// The server's session URL (`ws://host:port/ws`); scenes come from the same host.
    pub url: String,
    /// The study token.
    pub token: Option<String>,
    /// A task id from `tasks.json` (`tutorial`, `t1`, `t2`) or one stage's scene name.
    pub task: String,
    /// The condition.
    pub condition: Condition,
    /// Varies pace, first step and precision (see the module documentation).
    pub seed: u64,
    /// The wire encoding.
    pub encoding: Encoding,
    /// Give up on a stage after this long (simulated seconds).
    pub max_stage_secs: f64,
    /// The participant label in the hello (`bot-seed-SEED` when `None`).
    pub participant: Option<String>,
}

/// One stage as the bot played it.
#[derive(Clone, Debug, Serialize)]
pub struct StageReport {
    /// The rules' metrics.
    #[serde(flatten)]
    pub metrics: StageMetrics,
    /// Whether the stage ended (every goal and button) before the bot gave up.
    pub completed: bool,
    /// Steps taken (poses).
    pub steps: u64,
    /// Footholds the plan had across water, and how many landings the fingers put on them.
    pub footholds_planned: usize,
    /// Landings on planned footholds (TouchWalker only).
    pub footholds_landed: usize,
    /// The avatar's origin every half second, world `[x, z]` (m), for plots.
    pub path_m: Vec<[f32; 2]>,
}

/// The whole run.
#[derive(Clone, Debug, Serialize)]
pub struct TaskReport {
    /// The task asked for.
    pub task: String,
    /// The condition.
    pub condition: &'static str,
    /// The seed.
    pub seed: u64,
    /// The server.
    pub url: String,
    /// The machine the bot ran on.
    pub machine: String,
    /// The session's id.
    pub session_id: String,
    /// Every stage in order.
    pub stages: Vec<StageReport>,
    /// Whether every stage was completed.
    pub completed: bool,
    /// Events the server sent (refusals of inputs, marks or moves).
    pub errors: Vec<String>,
}

/// A small deterministic generator (xorshift64*), uniform in [0, 1).
struct Jitter(u64);

impl Jitter {
    fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    fn next(&mut self) -> f32 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in `[-half, half]`.
    fn spread(&mut self, half: f32) -> f32 {
        (self.next() * 2.0 - 1.0) * half
    }
}

/// `GET path` from the server at `authority`; the body of a 200 answer.
async fn http_get(authority: &str, path: &str) -> anyhow::Result<String> {
    let fetch = async {
        let mut stream = TcpStream::connect(authority).await?;
        let request = format!("GET {path} HTTP/1.1\r\nHost: {authority}\r\nConnection: close\r\n\r\n");
        stream.write_all(request.as_bytes()).await?;
        let mut text = String::new();
        stream.read_to_string(&mut text).await?;
        Ok::<_, std::io::Error>(text)
    };
    let text = tokio::time::timeout(Duration::from_secs(10), fetch)
        .await
        .with_context(|| format!("GET http://{authority}{path} timed out"))?
        .with_context(|| format!("GET http://{authority}{path}"))?;
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    if !head.starts_with("HTTP/1.1 200") {
        bail!("GET http://{authority}{path}: {} {}", head.lines().next().unwrap_or("no answer"), body.trim());
    }
    Ok(body.to_owned())
}

/// Loads the stages of `task` from the server's `/scenes/`.
pub async fn load_scenes(url: &str, task: &str) -> anyhow::Result<Vec<Scene>> {
    let authority = metrics_address(url).with_context(|| format!("no host in {url}"))?;
    let list = TaskList::from_json("/scenes/tasks.json", &http_get(&authority, "/scenes/tasks.json").await?)?;
    let stages = list.stages_of(task);
    if stages.is_empty() {
        let tasks: Vec<&str> = list.tasks.iter().map(|t| t.id.as_str()).collect();
        bail!("unknown task {task:?}: the server's tasks are {} (or name one of their stages)", tasks.join(", "));
    }
    let mut scenes = Vec::new();
    for stage in stages {
        let path = format!("/scenes/{stage}.json");
        scenes.push(Scene::from_json(&path, &http_get(&authority, &path).await?)?);
    }
    Ok(scenes)
}

/// Plays `options.task` and reports it.
pub async fn run(options: &TaskBotOptions) -> anyhow::Result<TaskReport> {
    let scenes = load_scenes(&options.url, &options.task).await?;
    let mut client = ProtocolClient::new(ClientConfig {
        encoding: options.encoding,
        token: options.token.clone(),
        client: format!("touchwalker-task-bot {}", env!("CARGO_PKG_VERSION")),
        participant: Some(options.participant.clone().unwrap_or_else(|| format!("bot-seed-{}", options.seed))),
        session_label: Some(format!("{}:{}", options.task, options.condition)),
        mode: Mode::Lockstep,
        condition: options.condition,
        // Its inputs carry the task's simulated time, which no probe could relate to a real clock.
        clock_probes: false,
    });
    // Lockstep: the clock is the step count.
    let mut steps_total: u64 = 0;
    let (mut connection, _) = Connection::open(&options.url, &mut client, || 0.0).await?;
    let server = client.server().context("connected without a server hello")?.clone();
    let skeleton = AvatarSkeleton::from_info(&server.skeleton)?;
    let dt = 1.0 / f64::from(server.tick_hz.max(1.0));
    let max_turn = server.limits.max_turn_rad_per_tick;
    let mut report = TaskReport {
        task: options.task.clone(),
        condition: options.condition.as_str(),
        seed: options.seed,
        url: options.url.clone(),
        machine: machine(),
        session_id: server.session_id.clone(),
        stages: Vec::new(),
        completed: false,
        errors: Vec::new(),
    };
    let mut jitter = Jitter::new(options.seed);
    for scene in scenes {
        let mut planned = plan(&scene)?;
        let pace = 1.0 + jitter.spread(0.08);
        planned.route.iter_mut().for_each(|w| w.speed_m_per_s *= pace);
        let footholds_planned = planned.footholds.len();
        if options.condition == Condition::Touchwalker {
            for f in &mut planned.footholds {
                *f += Vec2::new(jitter.spread(0.03), jitter.spread(0.03));
            }
        }
        let aim_rad = jitter.spread(3f32.to_radians());
        let mut fingers = FingerDriver::new(&planned, scene.facing, TouchRegion::default(), max_turn);
        let mut stick = server.stick_speeds_m_per_s.map(|s| StickDriver::new(&planned, scene.facing, s, max_turn));
        let mut feet = SceneFeet::new(skeleton.clone(), &scene);
        let mut runner = StageRunner::new(scene);
        let start_s = steps_total as f64 * dt;
        let mut pending = runner.start(start_s);
        fingers.reset(start_s + f64::from(jitter.next()) * 0.4);
        let mut steps = 0u64;
        let mut path_m = Vec::new();
        loop {
            let t = steps_total as f64 * dt;
            let mut avatar = client.pose().map_or(AvatarFrame::IDENTITY, |p| AvatarFrame {
                origin_m: Vec2::from(p.avatar.origin_m),
                heading_rad: p.avatar.heading_rad,
            });
            if let Some(pose) = client.pose().cloned()
                && !pending.iter().any(|a| matches!(a, TaskAction::Move(m) if m.to.is_some()))
            {
                let observation = feet.observe(&pose, t)?;
                pending.extend(runner.observe(&observation));
            }
            for action in pending.drain(..) {
                match action {
                    TaskAction::Mark(mark) => {
                        // A bot, like a person, walks on once the button lights up.
                        if mark.label == "task:button" {
                            fingers.release_hold();
                            if let Some(s) = stick.as_mut() {
                                s.release_hold();
                            }
                        }
                        connection.send(client.mark_frame(&mark)?).await?;
                    }
                    TaskAction::Move(wire) => {
                        connection.send(client.move_frame(&wire)?).await?;
                        if let Some(to) = wire.to {
                            avatar = AvatarFrame { origin_m: Vec2::from(to.origin_m), heading_rad: to.heading_rad };
                            feet.reset();
                            if wire.reason.as_deref() == Some("fall") {
                                fingers.reset(t);
                                if let Some(s) = stick.as_mut() {
                                    s.reset();
                                }
                            }
                        }
                        if let Some(by) = wire.by_m {
                            avatar.origin_m += Vec2::from(by);
                        }
                    }
                }
            }
            if runner.phase() == StagePhase::Complete || t - start_s > options.max_stage_secs {
                break;
            }
            let frame = match (options.condition, stick.as_mut()) {
                (Condition::Joystick, Some(driver)) => {
                    let (deflection, turn) = driver.input(&avatar, t);
                    let aimed = Vec2::from_angle(aim_rad).rotate(deflection).clamp_length_max(1.0);
                    client.stick_frame(aimed, turn, t * 1e3)?
                }
                (Condition::Joystick, None) => bail!("the server's joystick hello announced no stick speeds"),
                (Condition::Touchwalker, _) => client.input_frame(&fingers.input(&avatar, t), t * 1e3)?,
            };
            connection.send(frame).await?;
            loop {
                match client.receive(connection.next_frame().await?, t * 1e3)? {
                    Received::Pose { .. } => break,
                    Received::Event(e) => report.errors.push(format!("{}: {}", e.code.as_str(), e.message)),
                    Received::Bye(reason) => bail!("the server ended the session: {reason}"),
                    Received::Hello { .. } | Received::ClockProbe { .. } | Received::AfterBye => {}
                }
            }
            if steps.is_multiple_of(15) {
                path_m.push(avatar.origin_m.to_array());
            }
            steps += 1;
            steps_total += 1;
        }
        let completed = runner.phase() == StagePhase::Complete;
        report.stages.push(StageReport {
            metrics: runner.metrics().clone(),
            completed,
            steps,
            footholds_planned,
            path_m,
            footholds_landed: if options.condition == Condition::Touchwalker {
                fingers.landings_on_footholds
            } else {
                0
            },
        });
    }
    if let Ok(bye) = client.bye_frame("task done") {
        let _ = connection.send(bye).await;
    }
    connection.close().await;
    report.completed = report.stages.iter().all(|s| s.completed);
    Ok(report)
}
