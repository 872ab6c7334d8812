//! The finger-walking bot: `n` concurrent sessions, each feeding a synthesized gait (or a
//! recorded touch trace) through the real TouchWalker-UI mapping into the protocol client, the
//! way a room of tablets would. It measures input-to-pose latency, pose rate, missed, late and
//! dropped poses, and errors, per session and overall, plus the server's tick figures from
//! `/metrics`.
//!
//! In the joystick condition (`--condition joystick`) each session asks for a joystick session
//! and follows the same gait's path with the movement stick instead: the gait's body velocity,
//! turned into a deflection by the speeds the server hello announces ([`crate::stick`]), and the
//! gait's facing stick as it is. With `keep_tracks` every input and pose goes into the report
//! (world foot points by forward kinematics), for the comparison of the conditions
//! (`scripts/compare-conditions.py`).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use glam::Vec2;
use serde::Serialize;
use touchwalker_motion::avatar::AvatarFrame;
use touchwalker_motion::rotation::wrap_angle;
use touchwalker_proto::{AvatarInfo, Condition, Encoding, Mode, close};

use super::connection::{Connection, ConnectionError};
use super::server_metrics::{self, ServerFigures};
use crate::gait::{Gait, GaitSynth};
use crate::pose::{AvatarSkeleton, LocalPose};
use crate::protocol::{ClientConfig, Phase, ProtocolClient, Received};
use crate::stick::stick_for_velocity;
use crate::timing::{InputClock, SendAt};
use crate::trace::TouchTrace;
use crate::ui::{TouchFrame, TouchRegion, TouchWalkerUi};

/// What to run.
#[derive(Clone, Debug)]
pub struct BotOptions {
    /// The server's session URL (`ws://host:port/ws`).
    pub url: String,
    /// The study token.
    pub token: Option<String>,
    /// Where the touches come from.
    pub touches: TouchSource,
    /// Concurrent sessions.
    pub sessions: usize,
    /// How long each session walks.
    pub seconds: f64,
    /// Lockstep sessions (one pose per input) instead of realtime.
    pub lockstep: bool,
    /// Inputs per second.
    pub input_hz: f64,
    /// When a realtime session sends its inputs (lockstep ones on their interval).
    pub send_at: SendAt,
    /// The wire encoding.
    pub encoding: Encoding,
    /// Spread the sessions' connections over this long, as tablets joining a room.
    pub ramp_secs: f64,
    /// Keep every latency measurement in the report (for plots).
    pub keep_samples: bool,
    /// The study condition: TouchWalker (fingers through TouchWalker-UI) or the joystick
    /// baseline (the movement stick along the gait's path; gaits only, not traces).
    pub condition: Condition,
    /// Keep every input and pose of each session in the report ([`SessionTrack`]).
    pub keep_tracks: bool,
}

/// One input a session sent, as the comparison reads it.
#[derive(Clone, Debug, Default, Serialize)]
pub struct InputSample {
    /// Its sequence number.
    pub seq: u64,
    /// The gait clock when it was made (s).
    pub gait_secs: f64,
    /// The body velocity the gait asks for (avatar frame: x = left, z = front; m/s).
    pub asked_velocity_m_per_s: [f32; 2],
    /// TouchWalker: the stance feet it asked for, on the ground in world `[x, z]` (through the
    /// avatar frame of the latest pose when it was sent); `None` in swing.
    pub feet_world_m: [Option<[f32; 2]>; 2],
    /// Joystick: the stick deflection sent (x right, y front).
    pub stick: Option<[f32; 2]>,
    /// The facing turn sent (rad).
    pub turn_rad: Option<f32>,
}

/// One pose a session received, with its foot points in the world.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PoseSample {
    /// Its tick.
    pub tick: u64,
    /// The input it applied.
    pub input_seq: Option<u64>,
    /// Root world position (m).
    pub root_m: [f32; 3],
    /// The avatar frame's origin `[x, z]` (m) and heading (rad).
    pub avatar_origin_m: [f32; 2],
    /// The avatar frame's heading (rad).
    pub avatar_heading_rad: f32,
    /// Contacts `[left, right]`.
    pub contacts: [bool; 2],
    /// Foot points (ankle-toe midpoints) in the world `[left, right]` (m).
    pub foot_points_m: [[f32; 3]; 2],
}

/// A session's inputs and poses.
#[derive(Clone, Debug, Default, Serialize)]
pub struct SessionTrack {
    /// Every input sent, in order.
    pub inputs: Vec<InputSample>,
    /// Every pose received, in order.
    pub poses: Vec<PoseSample>,
}

/// Where a session's touches come from.
#[derive(Clone, Debug)]
pub enum TouchSource {
    /// A synthesized gait.
    Gait(Gait),
    /// A recorded trace, replayed from its start (and held at its last frame after its end).
    Trace(Arc<TouchTrace>),
}

/// A latency distribution (ms).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Percentiles {
    /// Number of measurements.
    pub count: usize,
    /// Median.
    pub p50: f64,
    /// 95th percentile.
    pub p95: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

impl Percentiles {
    /// Nearest-rank percentiles of `values` (sorted here).
    pub fn of(values: &mut [f64]) -> Self {
        if values.is_empty() {
            return Self::default();
        }
        values.sort_by(f64::total_cmp);
        let rank = |q: f64| values[((q * values.len() as f64).ceil() as usize).clamp(1, values.len()) - 1];
        Self { count: values.len(), p50: rank(0.5), p95: rank(0.95), p99: rank(0.99), max: values[values.len() - 1] }
    }
}

/// One session's figures.
#[derive(Clone, Debug, Default, Serialize)]
pub struct SessionReport {
    /// The bot's index of the session.
    pub index: usize,
    /// The server's session id.
    pub session_id: String,
    /// Inputs sent.
    pub inputs: u64,
    /// Poses received.
    pub poses: u64,
    /// Poses expected: realtime `seconds x tick_hz`, lockstep one per input.
    pub expected_poses: u64,
    /// Input-to-pose latency (ms): from an input's send to the first pose applying it.
    pub latency_ms: Percentiles,
    /// Poses per second received.
    pub pose_rate_hz: f64,
    /// Server ticks this session saw no pose for (gaps in the tick numbers).
    pub missed_ticks: u64,
    /// Poses whose input arrived more than two tick periods before them.
    pub late_poses: u64,
    /// Poses the server replaced before this client read them.
    pub dropped_poses: u64,
    /// Reconnections (with resume) after a dropped connection.
    pub reconnects: u64,
    /// Just in time: inputs that made the tick they aimed at, and inputs that missed it.
    pub inputs_on_time: u64,
    /// See `inputs_on_time`.
    pub inputs_missed_tick: u64,
    /// Just in time: the lead before the deadline at the end (ms).
    pub lead_ms: f64,
    /// Each reconnection: when the connection went and how the session came back.
    pub resumes: Vec<ResumeReport>,
    /// Where the avatar ended up in its starting frame `[left, front]` (m).
    pub displacement_m: [f32; 2],
    /// How far it turned (rad, positive = left).
    pub turned_rad: f32,
    /// Errors: events from the server and transport failures.
    pub errors: u64,
    /// The first few error messages.
    pub error_messages: Vec<String>,
    /// The ticks of the poses received, as inclusive runs `[first, last]` (what a recording of
    /// the session must hold; `scripts/soak.py` checks it).
    pub tick_ranges: Vec<[u64; 2]>,
    /// The wrapping sum of the received poses' `root_position_m[0]` bit patterns (f32), to check
    /// the recorded frames are the ones sent.
    pub root_x_bits_sum: u64,
    /// Every input and pose, when asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub track: Option<SessionTrack>,
}

/// One reconnection of a session.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ResumeReport {
    /// Why the connection went (the transport's error or the server's close).
    pub cause: String,
    /// The WebSocket close code, if the server sent one (4011: it drained and saved the session).
    pub close_code: Option<u16>,
    /// The tick of the last pose before the loss.
    pub last_tick: Option<u64>,
    /// Whether the server resumed the session (`false`: a new one).
    pub resumed: bool,
    /// The tick of the pose the resumed hello carried.
    pub resumed_tick: u64,
    /// From the last pose before the loss to the resumed hello (ms).
    pub gap_ms: f64,
    /// From noticing the loss to the resumed hello (ms).
    pub reconnect_ms: f64,
}

/// The whole run's figures.
#[derive(Clone, Debug, Serialize)]
pub struct BotReport {
    /// The server URL.
    pub url: String,
    /// What walked (`walk`, `trace:<file>`, ...).
    pub touches: String,
    /// `realtime` or `lockstep`.
    pub mode: &'static str,
    /// `touchwalker` or `joystick`.
    pub condition: &'static str,
    /// When inputs were sent: `interval`, `random` or `just-in-time`.
    pub send_at: &'static str,
    /// Sessions asked for.
    pub sessions: usize,
    /// Seconds each walked.
    pub seconds: f64,
    /// The machine the bot ran on.
    pub machine: String,
    /// All sessions' latencies together (ms).
    pub latency_ms: Percentiles,
    /// Poses received over poses expected, all sessions.
    pub pose_ratio: f64,
    /// Mean poses per second per session.
    pub pose_rate_hz: f64,
    /// Totals over sessions.
    pub missed_ticks: u64,
    /// Totals over sessions.
    pub late_poses: u64,
    /// Totals over sessions.
    pub dropped_poses: u64,
    /// Totals over sessions.
    pub reconnects: u64,
    /// Totals over sessions (just in time).
    pub inputs_on_time: u64,
    /// Totals over sessions (just in time).
    pub inputs_missed_tick: u64,
    /// Totals over sessions.
    pub errors: u64,
    /// The server's own figures over the run, when `/metrics` answered.
    pub server: Option<ServerFigures>,
    /// Per session.
    pub per_session: Vec<SessionReport>,
    /// Every latency measurement (ms), when asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub latency_samples_ms: Option<Vec<f64>>,
}

/// Live counters for the progress line.
#[derive(Default)]
struct Progress {
    connected: AtomicUsize,
    poses: AtomicU64,
    errors: AtomicU64,
}

/// Runs the bot; `on_progress` gets a one-line status about once a second.
pub async fn run(options: BotOptions, on_progress: impl Fn(&str)) -> BotReport {
    let options = Arc::new(options);
    let progress = Arc::new(Progress::default());
    let before = server_metrics::scrape_for(&options.url).await;
    let origin = Instant::now();
    let tasks: Vec<_> = (0..options.sessions)
        .map(|index| {
            let (options, progress) = (Arc::clone(&options), Arc::clone(&progress));
            tokio::spawn(async move { run_session(index, &options, &progress, origin).await })
        })
        .collect();
    let total_secs = options.seconds + options.ramp_secs;
    let watch = async {
        loop {
            tokio::time::sleep(Duration::from_secs(1)).await;
            let elapsed = origin.elapsed().as_secs_f64();
            on_progress(&format!(
                "{elapsed:5.1}/{total_secs:.0} s  sessions {}/{}  poses {}  errors {}",
                progress.connected.load(Ordering::Relaxed),
                options.sessions,
                progress.poses.load(Ordering::Relaxed),
                progress.errors.load(Ordering::Relaxed),
            ));
        }
    };
    let joined = tokio::select! {
        joined = futures_util::future::join_all(tasks) => joined,
        () = watch => unreachable!("the progress loop never ends"),
    };
    let runs: Vec<SessionRun> = joined
        .into_iter()
        .enumerate()
        .map(|(index, result)| {
            result.unwrap_or_else(|e| {
                let mut run = SessionRun::new(index);
                run.error(format!("session task failed: {e}"));
                run
            })
        })
        .collect();
    let after = server_metrics::scrape_for(&options.url).await;
    summarize(&options, runs, before.zip(after).map(|(b, a)| ServerFigures::between(&b, &a)))
}

fn summarize(options: &BotOptions, runs: Vec<SessionRun>, server: Option<ServerFigures>) -> BotReport {
    let mut all_latencies: Vec<f64> = runs.iter().flat_map(|r| r.latencies_ms.iter().copied()).collect();
    let per_session: Vec<SessionReport> = runs.into_iter().map(SessionRun::finish).collect();
    let sum = |f: fn(&SessionReport) -> u64| per_session.iter().map(f).sum::<u64>();
    let expected = sum(|s| s.expected_poses).max(1);
    BotReport {
        url: options.url.clone(),
        touches: match &options.touches {
            TouchSource::Gait(g) => g.to_string(),
            TouchSource::Trace(t) => format!("trace ({} frames, {:.1} s)", t.frames.len(), t.duration_secs()),
        },
        mode: if options.lockstep { "lockstep" } else { "realtime" },
        condition: options.condition.as_str(),
        send_at: if options.lockstep { "lockstep" } else { options.send_at.as_str() },
        sessions: options.sessions,
        seconds: options.seconds,
        machine: machine(),
        latency_ms: Percentiles::of(&mut all_latencies),
        latency_samples_ms: options.keep_samples.then(|| all_latencies.clone()),
        pose_ratio: sum(|s| s.poses) as f64 / expected as f64,
        pose_rate_hz: per_session.iter().map(|s| s.pose_rate_hz).sum::<f64>() / per_session.len().max(1) as f64,
        missed_ticks: sum(|s| s.missed_ticks),
        late_poses: sum(|s| s.late_poses),
        dropped_poses: sum(|s| s.dropped_poses),
        reconnects: sum(|s| s.reconnects),
        inputs_on_time: sum(|s| s.inputs_on_time),
        inputs_missed_tick: sum(|s| s.inputs_missed_tick),
        errors: sum(|s| s.errors),
        server,
        per_session,
    }
}

/// How many error messages a session report keeps.
const KEPT_ERRORS: usize = 5;
/// Attempts to reconnect after a dropped connection before the session gives up.
const RECONNECT_ATTEMPTS: u32 = 8;

/// One session's figures while it runs.
struct SessionRun {
    report: SessionReport,
    latencies_ms: Vec<f64>,
    last_tick: Option<u64>,
    last_heading_rad: Option<f32>,
    started: Option<Instant>,
    last_pose_at: Option<Instant>,
}

impl SessionRun {
    fn new(index: usize) -> Self {
        Self {
            report: SessionReport { index, ..SessionReport::default() },
            latencies_ms: Vec::new(),
            last_tick: None,
            last_heading_rad: None,
            started: None,
            last_pose_at: None,
        }
    }

    fn error(&mut self, message: String) {
        self.report.errors += 1;
        if self.report.error_messages.len() < KEPT_ERRORS {
            self.report.error_messages.push(message);
        }
    }

    fn pose(&mut self, tick: u64, dropped_poses: u64, latency_ms: Option<f64>, period_ms: f64) {
        self.report.poses += 1;
        self.last_pose_at = Some(Instant::now());
        if let Some(last) = self.last_tick {
            self.report.missed_ticks += tick.saturating_sub(last + 1);
        }
        self.last_tick = Some(tick);
        self.report.dropped_poses = dropped_poses;
        if let Some(latency) = latency_ms {
            self.latencies_ms.push(latency);
            if latency > 2.0 * period_ms {
                self.report.late_poses += 1;
            }
        }
    }

    /// Notes a received pose's tick and root for the recording check.
    fn received(&mut self, tick: u64, root_x: f32) {
        match self.report.tick_ranges.last_mut() {
            Some(run) if run[1] + 1 == tick => run[1] = tick,
            _ => self.report.tick_ranges.push([tick, tick]),
        }
        self.report.root_x_bits_sum = self.report.root_x_bits_sum.wrapping_add(u64::from(root_x.to_bits()));
    }

    fn moved(&mut self, start: &AvatarInfo, now: &AvatarInfo) {
        let frame = |a: &AvatarInfo| AvatarFrame { origin_m: Vec2::from(a.origin_m), heading_rad: a.heading_rad };
        let (offset, _) = frame(start).relative(&frame(now));
        self.report.displacement_m = offset.to_array();
        // Summed per pose, so whole turns are counted.
        let last = self.last_heading_rad.unwrap_or(start.heading_rad);
        self.report.turned_rad += wrap_angle(now.heading_rad - last);
        self.last_heading_rad = Some(now.heading_rad);
    }

    fn finish(mut self) -> SessionReport {
        let elapsed = self.started.map_or(0.0, |s| s.elapsed().as_secs_f64());
        self.report.pose_rate_hz = if elapsed > 0.0 { self.report.poses as f64 / elapsed } else { 0.0 };
        self.report.latency_ms = Percentiles::of(&mut self.latencies_ms);
        self.report
    }
}

/// The touch snapshots of one session.
enum Touches {
    Gait(GaitSynth),
    Trace(Arc<TouchTrace>),
}

impl Touches {
    fn frame(&self, time_secs: f64) -> TouchFrame {
        match self {
            Self::Gait(synth) => synth.frame_at(time_secs),
            // Replayed from its first snapshot; no touches before it.
            Self::Trace(trace) => {
                let start = trace.frames.first().map_or(0.0, |f| f.time_secs);
                trace.sample(start + time_secs).cloned().unwrap_or_default()
            }
        }
    }
}

async fn run_session(index: usize, options: &BotOptions, progress: &Progress, origin: Instant) -> SessionRun {
    let mut run = SessionRun::new(index);
    let now_ms = move || origin.elapsed().as_secs_f64() * 1e3;
    if options.sessions > 1 && options.ramp_secs > 0.0 {
        let delay = options.ramp_secs * index as f64 / (options.sessions - 1) as f64;
        tokio::time::sleep(Duration::from_secs_f64(delay)).await;
    }
    let mut client = ProtocolClient::new(ClientConfig {
        encoding: options.encoding,
        token: options.token.clone(),
        client: format!("touchwalker-bot {}", env!("CARGO_PKG_VERSION")),
        participant: Some(format!("bot-{index}")),
        session_label: None,
        mode: if options.lockstep { Mode::Lockstep } else { Mode::Realtime },
        condition: options.condition,
        clock_probes: true,
    });
    let mut connection = match Connection::open(&options.url, &mut client, now_ms).await {
        Ok((connection, _)) => connection,
        Err(e) => {
            run.error(e.to_string());
            progress.errors.fetch_add(1, Ordering::Relaxed);
            return run;
        }
    };
    progress.connected.fetch_add(1, Ordering::Relaxed);
    let Some(server) = client.server() else {
        run.error("connected without a server hello".into());
        return run;
    };
    run.report.session_id = server.session_id.clone();
    let start_avatar = server.pose.avatar;
    let stick_speeds = server.stick_speeds_m_per_s;
    let skeleton = if options.keep_tracks {
        match AvatarSkeleton::from_info(&server.skeleton) {
            Ok(skeleton) => Some(skeleton),
            Err(e) => {
                run.error(e.to_string());
                return run;
            }
        }
    } else {
        None
    };
    let mut track = options.keep_tracks.then(SessionTrack::default);
    let tick_hz = f64::from(server.tick_hz);
    let period_ms = 1e3 / tick_hz;
    let (touches, region) = match &options.touches {
        TouchSource::Gait(gait) => {
            (Touches::Gait(GaitSynth::new(*gait, TouchRegion::default())), TouchRegion::default())
        }
        TouchSource::Trace(trace) => (Touches::Trace(Arc::clone(trace)), trace.region()),
    };
    if options.condition == Condition::Joystick && !matches!(touches, Touches::Gait(_)) {
        run.error("the joystick condition follows gaits, not touch traces".into());
        return run;
    }
    let mut ui = TouchWalkerUi::new(region);
    let started = Instant::now();
    run.started = Some(started);
    let deadline = tokio::time::Instant::from_std(started + Duration::from_secs_f64(options.seconds));
    let send_at = if options.lockstep { SendAt::Interval } else { options.send_at };
    let mut clock = InputClock::new(send_at, 1e3 / options.input_hz, now_ms(), index as u64);
    let at_ms = |ms: f64| tokio::time::Instant::from_std(origin + Duration::from_secs_f64(ms.max(0.0) / 1e3));
    let mut next_input = std::pin::pin!(tokio::time::sleep_until(at_ms(clock.next_send_ms())));
    let mut awaiting_pose = false;
    // One timer for the whole run (not one registered anew per message).
    let mut ends = std::pin::pin!(tokio::time::sleep_until(deadline));
    loop {
        tokio::select! {
            () = &mut ends => break,
            () = &mut next_input, if !(options.lockstep && awaiting_pose) => {
                // Lockstep steps the model once per input, so its gait clock is the step count.
                let gait_secs = if options.lockstep {
                    run.report.inputs as f64 * period_ms / 1e3
                } else {
                    started.elapsed().as_secs_f64()
                };
                let frame = touches.frame(gait_secs);
                ui.apply_frame(&frame);
                let asked = match &touches {
                    Touches::Gait(synth) => synth.intent_at(gait_secs).0,
                    Touches::Trace(_) => Vec2::ZERO,
                };
                let feet = ui.input();
                let stick = match (options.condition, &stick_speeds) {
                    (Condition::Joystick, Some(speeds)) => Some(stick_for_velocity(asked, speeds)),
                    (Condition::Joystick, None) => Some(Vec2::ZERO),
                    (Condition::Touchwalker, _) => None,
                };
                let stamp = now_ms();
                let sent = match stick {
                    Some(stick) => client.stick_frame(stick, ui.joystick.turn_rad(frame.joystick), stamp),
                    None => client.input_frame(&feet, stamp),
                };
                if let (Some(track), Some(pose), true) = (track.as_mut(), client.pose(), sent.is_ok()) {
                    let avatar = AvatarFrame { origin_m: Vec2::from(pose.avatar.origin_m), heading_rad: pose.avatar.heading_rad };
                    track.inputs.push(InputSample {
                        seq: client.next_seq() - 1,
                        gait_secs,
                        asked_velocity_m_per_s: asked.to_array(),
                        feet_world_m: if stick.is_some() {
                            [None, None]
                        } else {
                            feet.feet.map(|f| f.map(|p| avatar.world_from_local_ground(p).to_array()))
                        },
                        stick: stick.map(|s| s.to_array()),
                        turn_rad: if stick.is_some() { ui.joystick.turn_rad(frame.joystick) } else { feet.turn_rad },
                    });
                }
                clock.sent(client.next_seq() - 1, stamp);
                next_input.as_mut().reset(at_ms(clock.next_send_ms()));
                match sent {
                    Ok(frame) => match connection.send(frame).await {
                        Ok(()) => {
                            run.report.inputs += 1;
                            awaiting_pose = true;
                        }
                        Err(e) => {
                            run.error(e.to_string());
                            progress.errors.fetch_add(1, Ordering::Relaxed);
                        }
                    },
                    Err(e) => run.error(e.to_string()),
                }
            }
            frame = connection.next_frame() => {
                let received = match frame {
                    Ok(frame) => client.receive(frame, now_ms()).map_err(ConnectionError::from),
                    Err(e) => Err(e),
                };
                match received {
                    Ok(Received::Pose { latency_ms }) => {
                        if let (Some(track), Some(skeleton), Some(pose)) = (track.as_mut(), &skeleton, client.pose()) {
                            match LocalPose::from_wire(pose, skeleton) {
                                Ok(local) => {
                                    let world = skeleton.world_pose(&local);
                                    let point = |s: usize| {
                                        let leg = skeleton.legs[s];
                                        ((world.positions_m[leg.ankle] + world.positions_m[leg.toe]) * 0.5).to_array()
                                    };
                                    track.poses.push(PoseSample {
                                        tick: pose.tick,
                                        input_seq: pose.input_seq,
                                        root_m: pose.root_position_m,
                                        avatar_origin_m: pose.avatar.origin_m,
                                        avatar_heading_rad: pose.avatar.heading_rad,
                                        contacts: pose.contacts,
                                        foot_points_m: [point(0), point(1)],
                                    });
                                }
                                Err(e) => run.error(e.to_string()),
                            }
                        }
                        if let Some(pose) = client.pose() {
                            let planned = clock.next_send_ms();
                            clock.pose(pose.input_seq, pose.next_input_by_ms, now_ms());
                            if clock.next_send_ms() != planned {
                                next_input.as_mut().reset(at_ms(clock.next_send_ms()));
                            }
                            let (tick, dropped, avatar) = (pose.tick, pose.dropped_poses, pose.avatar);
                            run.received(tick, pose.root_position_m[0]);
                            run.pose(tick, dropped, latency_ms, period_ms);
                            run.moved(&start_avatar, &avatar);
                        }
                        awaiting_pose = false;
                        progress.poses.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(Received::Event(event)) => {
                        run.error(format!("{}: {}", event.code.as_str(), event.message));
                        progress.errors.fetch_add(1, Ordering::Relaxed);
                    }
                    Ok(Received::Bye(reason)) => {
                        run.error(format!("the server ended the session: {reason}"));
                        break;
                    }
                    Ok(Received::ClockProbe { reply }) => {
                        if let Err(e) = connection.send(reply).await {
                            run.error(e.to_string());
                        }
                    }
                    Ok(Received::Hello { .. } | Received::AfterBye) => {}
                    Err(e) => {
                        let close_code = match &e {
                            ConnectionError::Closed { code, .. } => *code,
                            _ => None,
                        };
                        // A drained server's move is no error: the session goes on elsewhere.
                        if close_code != Some(close::MOVED) {
                            run.error(e.to_string());
                            progress.errors.fetch_add(1, Ordering::Relaxed);
                        }
                        let noticed = Instant::now();
                        let last_tick = run.last_tick;
                        client.disconnected();
                        match reconnect(options, &mut client, now_ms).await {
                            Some((again, resumed)) => {
                                connection = again;
                                run.report.reconnects += 1;
                                awaiting_pose = false;
                                let since = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
                                run.report.resumes.push(ResumeReport {
                                    cause: e.to_string(),
                                    close_code,
                                    last_tick,
                                    resumed,
                                    resumed_tick: client.pose().map_or(0, |p| p.tick),
                                    gap_ms: since(run.last_pose_at.unwrap_or(noticed)),
                                    reconnect_ms: since(noticed),
                                });
                                // The resumed session's ticks go on from its hello's pose.
                                run.last_tick = client.pose().map(|p| p.tick);
                            }
                            None => break,
                        }
                    }
                }
            }
        }
    }
    (run.report.inputs_on_time, run.report.inputs_missed_tick) = clock.hits_and_misses();
    run.report.lead_ms = clock.lead_ms();
    run.report.expected_poses =
        if options.lockstep { run.report.inputs } else { (options.seconds * tick_hz).round() as u64 };
    if client.phase() == Phase::Ready {
        if let Ok(bye) = client.bye_frame("bot finished") {
            let _ = connection.send(bye).await;
        }
        connection.close().await;
    }
    progress.connected.fetch_sub(1, Ordering::Relaxed);
    run.report.track = track;
    run
}

/// Reconnects with resume, a few times with growing pauses (the first at once: behind a proxy
/// another server may take the session); with whether it resumed; `None` when the session is over.
async fn reconnect(
    options: &BotOptions,
    client: &mut ProtocolClient,
    now_ms: impl Fn() -> f64 + Copy,
) -> Option<(Connection, bool)> {
    for attempt in 0..RECONNECT_ATTEMPTS {
        if client.phase() == Phase::Ended {
            return None;
        }
        if attempt > 0 {
            tokio::time::sleep(Duration::from_millis(50 << attempt)).await;
        }
        if let Ok(opened) = Connection::open(&options.url, client, now_ms).await {
            return Some(opened);
        }
    }
    None
}

/// The CPU model and core count, for reports.
pub fn machine() -> String {
    let cores = std::thread::available_parallelism().map_or(0, usize::from);
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| {
            info.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, m)| m.trim().to_owned())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_owned());
    format!("{model}, {cores} cores")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank() {
        let mut values: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        let p = Percentiles::of(&mut values);
        assert_eq!((p.count, p.p50, p.p95, p.p99, p.max), (100, 50.0, 95.0, 99.0, 100.0));
        assert_eq!(Percentiles::of(&mut []), Percentiles::default());
    }

    #[test]
    fn missed_ticks_and_late_poses_are_counted() {
        let mut run = SessionRun::new(0);
        run.pose(1, 0, Some(10.0), 33.3);
        run.pose(2, 0, None, 33.3);
        run.pose(5, 1, Some(80.0), 33.3);
        let report = run.finish();
        assert_eq!((report.poses, report.missed_ticks, report.late_poses, report.dropped_poses), (3, 2, 1, 1));
        assert_eq!(report.latency_ms.count, 2);
    }

    #[test]
    fn received_ticks_are_kept_as_runs() {
        let mut run = SessionRun::new(0);
        for tick in [4, 5, 6, 9, 10, 12] {
            run.received(tick, 1.0);
        }
        let report = run.finish();
        assert_eq!(report.tick_ranges, vec![[4, 6], [9, 10], [12, 12]]);
        assert_eq!(report.root_x_bits_sum, 6 * u64::from(1.0f32.to_bits()));
    }
}
