//! The TouchWalker browser client's logic, compiled to WebAssembly: [`WebClient`] holds one
//! tablet's TouchWalker-UI (or, in the joystick condition, the movement stick beside the same
//! facing stick), protocol client, pose playback, terrain and leg IK, and hands the JS layer
//! (`client/web/www/`) only bytes, numbers, typed arrays and JSON strings. The JS layer owns the
//! WebSocket, the touch events and three.js.
//!
//! # Layout
//! - [`bot`]: the browser tests' scripted participant (the bots' planner on the loaded stage).
//! - [`display`]: display-rate playback of the 30 Hz poses.
//! - [`mesh`]: the terrain as a small mesh for drawing.
//! - [`pacing`]: where each finger is between its touch events (inputs at a steady rate).
//! - [`task`]: a study task's scene and stage rules in the page.

pub mod bot;
pub mod display;
pub mod mesh;
pub mod pacing;
pub mod task;

use glam::{Quat, Vec2, Vec3};
use touchwalker_client::FeetInput;
use touchwalker_client::legs::LegAdjuster;
use touchwalker_client::motion::avatar::AvatarFrame;
use touchwalker_client::pose::{AvatarSkeleton, LocalPose};
use touchwalker_client::proto::{Condition, Encoding, Pose, WireFrame};
use touchwalker_client::protocol::{ClientConfig, Phase, ProtocolClient, Received};
use touchwalker_client::terrain::Terrain;
use touchwalker_client::timing::{InputClock, SendAt};
use touchwalker_client::ui::{FacingJoystick, TouchRegion, TouchWalkerUi};
use wasm_bindgen::prelude::wasm_bindgen;

use display::{DisplayTrack, Shown};
use mesh::TerrainMesh;
use pacing::FingerTracks;

/// One tablet's client: touches in, frames out, frames in, joints out.
#[wasm_bindgen]
pub struct WebClient {
    protocol: ProtocolClient,
    ui: TouchWalkerUi,
    skeleton: Option<AvatarSkeleton>,
    track: DisplayTrack,
    terrain: Terrain,
    mesh: TerrainMesh,
    legs: LegAdjuster,
    /// The world joints drawn this display frame, and when it was drawn.
    joints_m: Vec<Vec3>,
    /// Their world rotations.
    joint_rotations: Vec<Quat>,
    drawn_ms: Option<f64>,
    avatar: AvatarFrame,
    /// Whether a finger or the joystick has been used: until then no input is sent and the
    /// avatar waits, as the server's session does.
    touched: bool,
    /// The last input sent.
    sent: Option<FeetInput>,
    /// The joystick condition's movement stick (unit disk, x right, y up); zero when released.
    move_stick: Vec2,
    /// The last stick sent (joystick condition).
    sent_stick: Option<Vec2>,
    /// Each finger's recent samples, for its position at an input's time.
    tracks: FingerTracks,
    /// The study stage loaded, if any.
    stage: Option<task::WebStage>,
    /// The scripted participant on that stage (browser tests), if one was begun.
    bot: Option<bot::StageBot>,
    /// The echo of the clock probe just read, to send at once.
    clock_reply: Option<Vec<u8>>,
    /// When the page's just-in-time input goes: a lead before the deadline the newest pose names.
    input_clock: InputClock,
}

/// `None` for an empty setting.
fn setting(value: String) -> Option<String> {
    if value.trim().is_empty() { None } else { Some(value) }
}

fn binary(frame: WireFrame) -> Vec<u8> {
    match frame {
        WireFrame::Binary(bytes) => bytes,
        WireFrame::Text(text) => text.into_bytes(),
    }
}

#[wasm_bindgen]
impl WebClient {
    /// A client that has not connected; empty strings mean "not set". `region_scale` is the
    /// on-screen region size as a multiple of the paper's 4.25 cm; `condition` is `touchwalker` or
    /// `joystick` (anything else reads as `touchwalker`).
    #[wasm_bindgen(constructor)]
    pub fn new(
        client_name: String,
        token: String,
        participant: String,
        session_label: String,
        region_scale: f32,
        condition: String,
    ) -> WebClient {
        let config = ClientConfig {
            encoding: Encoding::MessagePack,
            token: setting(token),
            participant: setting(participant),
            session_label: setting(session_label),
            condition: condition.parse().unwrap_or(Condition::Touchwalker),
            ..ClientConfig::new(client_name)
        };
        let terrain = Terrain::demo();
        WebClient {
            protocol: ProtocolClient::new(config),
            ui: TouchWalkerUi::new(TouchRegion::scaled(region_scale)),
            skeleton: None,
            track: DisplayTrack::default(),
            mesh: TerrainMesh::new(&terrain),
            terrain,
            legs: LegAdjuster::default(),
            joints_m: Vec::new(),
            joint_rotations: Vec::new(),
            drawn_ms: None,
            avatar: AvatarFrame::IDENTITY,
            touched: false,
            sent: None,
            move_stick: Vec2::ZERO,
            sent_stick: None,
            tracks: FingerTracks::default(),
            stage: None,
            bot: None,
            clock_reply: None,
            input_clock: InputClock::new(SendAt::JustInTime, 1e3 / 30.0, 0.0, 0),
        }
    }

    /// `touchwalker` or `joystick`: the condition this client asks for.
    pub fn condition(&self) -> String {
        self.protocol.config().condition.as_str().into()
    }

    /// The terrain mesh's grid lines along x (m); see [`mesh::TerrainMesh`].
    pub fn terrain_xs(&self) -> Vec<f32> {
        self.mesh.xs_m.clone()
    }

    /// The terrain mesh's grid lines along z (m).
    pub fn terrain_zs(&self) -> Vec<f32> {
        self.mesh.zs_m.clone()
    }

    /// The terrain mesh's heights (m), row by row along x.
    pub fn terrain_heights(&self) -> Vec<f32> {
        self.mesh.heights_m.clone()
    }

    /// Side of the ground patch the touch region shows (m).
    pub fn region_ground_side_m(&self) -> f32 {
        self.ui.region.ground_side_m
    }

    /// A new on-screen region size (multiple of the paper's 4.25 cm); the ground it covers stays.
    pub fn set_region_scale(&mut self, scale: f32) {
        self.ui.region = TouchRegion::scaled(scale);
    }

    // --- protocol ---------------------------------------------------------------------------

    /// The first frame of a connection: a hello, resuming the session if there is one.
    pub fn hello_frame(&mut self) -> Vec<u8> {
        // Encoding a hello of strings cannot fail; an empty frame would be refused as bad_hello.
        self.protocol.hello_frame().map(binary).unwrap_or_default()
    }

    /// The frame ending the session for good.
    pub fn bye_frame(&mut self, reason: &str) -> Vec<u8> {
        self.protocol.bye_frame(reason).map(binary).unwrap_or_default()
    }

    /// The connection closed or dropped: the next hello resumes.
    pub fn disconnected(&mut self) {
        self.protocol.disconnected();
    }

    /// `disconnected`, `awaiting_hello`, `ready` or `ended`.
    pub fn phase(&self) -> String {
        match self.protocol.phase() {
            Phase::Disconnected => "disconnected",
            Phase::AwaitingHello => "awaiting_hello",
            Phase::Ready => "ready",
            Phase::Ended => "ended",
        }
        .into()
    }

    /// Reads one server frame (MessagePack bytes) at `now_ms` (`performance.now()`); returns
    /// what it was as JSON: `{kind: "hello", resumed, session_id, names, parents, offsets}`,
    /// `{kind: "pose", latency_ms}`, `{kind: "event", code, message, fatal}`,
    /// `{kind: "bye", reason}`, `{kind: "after_bye"}` (a pose in flight past this client's bye),
    /// `{kind: "clock_probe"}` (send [`Self::take_clock_reply`] at once) or `{kind: "error", message}`.
    pub fn receive(&mut self, frame: &[u8], now_ms: f64) -> String {
        let answer = match self.protocol.receive(WireFrame::Binary(frame.to_vec()), now_ms) {
            Ok(Received::Hello { resumed }) => self.on_hello(resumed, now_ms),
            Ok(Received::Pose { latency_ms }) => match self.on_pose(now_ms) {
                Ok(()) => serde_json::json!({ "kind": "pose", "latency_ms": latency_ms }),
                Err(message) => serde_json::json!({ "kind": "error", "message": message }),
            },
            Ok(Received::Event(event)) => serde_json::json!({
                "kind": "event",
                "code": event.code.as_str(),
                "message": event.message,
                // The protocol client has decided whether this refusal ends the session.
                "fatal": self.protocol.phase() == Phase::Ended,
            }),
            Ok(Received::Bye(reason)) => serde_json::json!({ "kind": "bye", "reason": reason }),
            Ok(Received::AfterBye) => serde_json::json!({ "kind": "after_bye" }),
            Ok(Received::ClockProbe { reply }) => {
                self.clock_reply = Some(binary(reply));
                serde_json::json!({ "kind": "clock_probe" })
            }
            Err(e) => serde_json::json!({ "kind": "error", "message": e.to_string() }),
        };
        answer.to_string()
    }

    /// The echo of the clock probe [`Self::receive`] just read (once), to send before anything else.
    pub fn take_clock_reply(&mut self) -> Option<Vec<u8>> {
        self.clock_reply.take()
    }

    fn on_hello(&mut self, resumed: bool, now_ms: f64) -> serde_json::Value {
        let Some(hello) = self.protocol.server() else {
            return serde_json::json!({ "kind": "error", "message": "hello without a session" });
        };
        let info = hello.skeleton.clone();
        let (session_id, tick_hz) = (hello.session_id.clone(), hello.tick_hz);
        // Full deflection asks for the documented maximum rate, within the server's limit.
        self.ui.joystick = FacingJoystick::for_server(tick_hz, hello.limits.max_turn_rad_per_tick);
        match AvatarSkeleton::from_info(&info) {
            Ok(skeleton) => self.skeleton = Some(skeleton),
            Err(e) => return serde_json::json!({ "kind": "error", "message": e.to_string() }),
        }
        self.track = DisplayTrack::new(tick_hz);
        self.input_clock = InputClock::new(SendAt::JustInTime, 1e3 / f64::from(tick_hz.max(1.0)), now_ms, 0);
        self.legs.reset();
        if let Some(shown) = self.latest_shown() {
            self.track.reset(shown, now_ms);
        }
        serde_json::json!({
            "kind": "hello",
            "resumed": resumed,
            "session_id": session_id,
            "names": info.names,
            "parents": info.parents,
            "offsets": info.offsets_m,
        })
    }

    fn on_pose(&mut self, now_ms: f64) -> Result<(), String> {
        if let Some(pose) = self.protocol.pose() {
            self.input_clock.pose(pose.input_seq, pose.next_input_by_ms, now_ms);
        }
        let shown = self.latest_shown().ok_or("a pose before the skeleton")?;
        self.track.push(shown, now_ms);
        self.observe_stage(now_ms);
        Ok(())
    }

    /// The newest pose, decoded for the skeleton.
    fn latest_shown(&self) -> Option<Shown> {
        let (pose, skeleton) = (self.protocol.pose()?, self.skeleton.as_ref()?);
        let local = LocalPose::from_wire(pose, skeleton).ok()?;
        let avatar = AvatarFrame { origin_m: Vec2::from(pose.avatar.origin_m), heading_rad: pose.avatar.heading_rad };
        Some(Shown { pose: local, avatar, contacts: pose.contacts, foot_heights_m: pose.foot_heights_m })
    }

    /// The UI's input with each stance finger where its slide puts it at `time_ms` (it may be
    /// between touch events: [`pacing`]).
    fn input_at(&self, time_ms: f64) -> FeetInput {
        let mut input = self.ui.input();
        for (foot, touch) in self.ui.foot_touches().iter().enumerate() {
            if let Some(t) = touch
                && let Some(pos) = self.tracks.at(t.id, time_ms)
            {
                input.feet[foot] = Some(self.ui.region.avatar_from_region(pos.clamp(Vec2::ZERO, Vec2::ONE)));
            }
        }
        input
    }

    /// The input frame for the input time `now_ms` (the page sends one every 25 ms on its clock up
    /// to [`Self::input_known_until_ms`], and fills a late timer's gap with the times it missed),
    /// or nothing (not in a session, or not touched yet).
    pub fn input_frame(&mut self, now_ms: f64) -> Option<Vec<u8>> {
        if !self.touched || self.protocol.phase() != Phase::Ready {
            return None;
        }
        if self.protocol.config().condition == Condition::Joystick {
            let turn_rad = self.ui.input().turn_rad;
            let frame = self.protocol.stick_frame(self.move_stick, turn_rad, now_ms).ok().map(binary);
            self.sent = Some(FeetInput { feet: [None, None], turn_rad });
            self.sent_stick = Some(self.move_stick);
            return frame;
        }
        // A lifted hand is brought to a stand by the server (runtime standing rule), for every client.
        let input = self.input_at(now_ms);
        let frame = self.protocol.input_frame(&input, now_ms).ok().map(binary);
        self.sent = Some(input);
        frame
    }

    /// The latest input time (ms, at most `now_ms`) the page may send now: a finger that has just
    /// landed holds the inputs at its landing until its next event tells its slide ([`pacing`]).
    pub fn input_known_until_ms(&self, now_ms: f64) -> f64 {
        self.tracks.known_until_ms(now_ms)
    }

    /// When (`performance.now()`) the page's next just-in-time input should go: a lead before the
    /// deadline the newest pose named (`next_input_by_ms`), so the fingers as they are then make
    /// the next tick and wait least; `NaN` until a pose has named one.
    pub fn just_in_time_ms(&self) -> f64 {
        if self.protocol.pose().and_then(|p| p.next_input_by_ms).is_some() {
            self.input_clock.next_send_ms()
        } else {
            f64::NAN
        }
    }

    /// The just-in-time input went out at `now_ms` (after [`Self::input_frame`]).
    pub fn just_in_time_sent(&mut self, now_ms: f64) {
        self.input_clock.sent(self.protocol.next_seq().saturating_sub(1), now_ms);
    }

    /// The just-in-time inputs that made the tick they aimed at, those that missed it, and the
    /// lead kept before the deadline (ms), as `[made, missed, lead_ms]` (for the benchmarks).
    pub fn just_in_time_figures(&self) -> Vec<f64> {
        let (made, missed) = self.input_clock.hits_and_misses();
        vec![made as f64, missed as f64, self.input_clock.lead_ms()]
    }

    // --- touches ----------------------------------------------------------------------------

    /// A finger lands at region position (`x`, `y`): (0, 0) bottom-left, (1, 1) top-right, at
    /// `time_ms` (the event's time stamp, on `performance.now()`'s clock).
    pub fn touch_down(&mut self, id: u32, x: f32, y: f32, time_ms: f64) {
        self.touched = true;
        self.ui.touch_down(id, Vec2::new(x, y));
        self.tracks.down(id, Vec2::new(x, y).clamp(Vec2::ZERO, Vec2::ONE), time_ms);
    }

    /// A finger moves (at `time_ms`, as for [`Self::touch_down`]).
    pub fn touch_move(&mut self, id: u32, x: f32, y: f32, time_ms: f64) {
        self.ui.touch_move(id, Vec2::new(x, y));
        self.tracks.moved(id, Vec2::new(x, y).clamp(Vec2::ZERO, Vec2::ONE), time_ms);
    }

    /// A finger lifts.
    pub fn touch_up(&mut self, id: u32) {
        self.ui.touch_up(id);
        self.tracks.up(id);
    }

    /// Every finger lifts and the joystick centres (touchcancel, lost focus, dropped connection).
    pub fn cancel_touches(&mut self) {
        self.ui.cancel_all();
        self.tracks.clear();
    }

    /// The joystick's deflection in the unit disc (x right, y up).
    pub fn set_joystick(&mut self, x: f32, y: f32) {
        let deflection = Vec2::new(x, y);
        self.touched |= deflection != Vec2::ZERO;
        self.ui.set_joystick(deflection);
    }

    /// The joystick condition's movement stick deflection in the unit disk (x right, y up = the
    /// avatar's front); longer ones are shortened to the rim.
    pub fn set_move_stick(&mut self, x: f32, y: f32) {
        let deflection = Vec2::new(x, y);
        if !deflection.is_finite() {
            return;
        }
        self.touched |= deflection != Vec2::ZERO;
        self.move_stick = deflection.clamp_length_max(1.0);
    }

    /// Finger markers for the region: `[x, y, foot]` per touch down, region coordinates, foot 0
    /// left, 1 right, -1 ignored (a third finger).
    pub fn finger_markers(&self) -> Vec<f32> {
        let mut out = Vec::new();
        for (foot, touch) in self.ui.foot_touches().iter().enumerate() {
            if let Some(t) = touch {
                out.extend([t.region_pos.x, t.region_pos.y, foot as f32]);
            }
        }
        out
    }

    // --- drawing ----------------------------------------------------------------------------

    /// Computes what to draw at `now_ms`: the blended pose fitted to the terrain.
    pub fn advance(&mut self, now_ms: f64) {
        let (Some(shown), Some(skeleton)) = (self.track.at(now_ms), self.skeleton.as_ref()) else {
            return;
        };
        let dt_secs = self.drawn_ms.map_or(0.0, |then| ((now_ms - then) / 1000.0) as f32);
        let fitted =
            self.legs.adjust(skeleton, &shown.pose, shown.contacts, shown.foot_heights_m, &self.terrain, dt_secs);
        self.joints_m = fitted.world.positions_m;
        self.joint_rotations = fitted.world.rotations;
        self.drawn_ms = Some(now_ms);
        self.avatar = shown.avatar;
    }

    /// Whether there is a pose to draw.
    pub fn has_pose(&self) -> bool {
        !self.joints_m.is_empty()
    }

    /// World joint positions drawn this frame, `[x, y, z]` per joint.
    pub fn joint_positions(&self) -> Vec<f32> {
        self.joints_m.iter().flat_map(|p| p.to_array()).collect()
    }

    /// World joint rotations drawn this frame, `[x, y, z, w]` per joint (for the skinned body).
    pub fn joint_rotations(&self) -> Vec<f32> {
        self.joint_rotations.iter().flat_map(|q| q.to_array()).collect()
    }

    /// The terrain's height at world (`x`, `z`) (m), for marks on the ground.
    pub fn ground_height_at(&self, x: f32, z: f32) -> f32 {
        self.terrain.height_at(Vec2::new(x, z))
    }

    /// The drawn avatar frame: `[x, ground height, z, heading_rad]`.
    pub fn avatar_frame(&self) -> Vec<f32> {
        let ground_m = self.terrain.height_at(self.avatar.origin_m);
        vec![self.avatar.origin_m.x, ground_m, self.avatar.origin_m.y, self.avatar.heading_rad]
    }

    /// The newest pose's contacts `[left, right]` (1 = on the ground).
    pub fn contacts(&self) -> Vec<u8> {
        self.protocol.pose().map_or(vec![0, 0], |p| p.contacts.map(u8::from).to_vec())
    }

    /// The newest pose's tick.
    pub fn tick(&self) -> f64 {
        self.protocol.pose().map_or(0.0, |p| p.tick as f64)
    }

    /// The test hook's view as JSON: `{phase, tick, root, heading, feet: [{contact, position}; 2],
    /// input}` (root and heading from the newest pose, foot positions as drawn on the terrain,
    /// `input` the last one sent: `{left, right, turn_rad, stick}`, avatar-local; `stick` in the
    /// joystick condition, `condition` the one asked for).
    pub fn state_json(&self) -> String {
        let pose: Option<&Pose> = self.protocol.pose();
        let feet: Vec<serde_json::Value> = (0..2)
            .map(|side| {
                let position =
                    self.skeleton.as_ref().and_then(|s| self.joints_m.get(s.legs[side].ankle)).map(|p| p.to_array());
                serde_json::json!({ "contact": pose.is_some_and(|p| p.contacts[side]), "position": position })
            })
            .collect();
        serde_json::json!({
            "phase": self.phase(),
            "tick": pose.map_or(0, |p| p.tick),
            "input_seq": pose.and_then(|p| p.input_seq),
            "sent_seq": self.protocol.next_seq().checked_sub(1),
            "root": pose.map(|p| p.root_position_m),
            "heading": pose.map(|p| p.avatar.heading_rad),
            "feet": feet,
            "input": self.sent.map(|i| serde_json::json!({
                "left": i.feet[0].map(|p| p.to_array()),
                "right": i.feet[1].map(|p| p.to_array()),
                "turn_rad": i.turn_rad,
                "stick": self.sent_stick.map(|s| s.to_array()),
            })),
            "condition": self.condition(),
        })
        .to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nothing_is_sent_before_a_session_or_a_first_touch() {
        let mut client = WebClient::new("test".into(), "t".into(), "p1".into(), String::new(), 1.0, String::new());
        assert_eq!(client.condition(), "touchwalker");
        assert_eq!(client.phase(), "disconnected");
        assert!(client.input_frame(0.0).is_none());
        client.touch_down(1, 0.45, 0.6, 0.0);
        assert!(client.input_frame(0.0).is_none(), "no session yet");
        assert_eq!(client.finger_markers(), vec![0.45, 0.6, 0.0]);
        assert!(!client.hello_frame().is_empty());
        assert_eq!(client.phase(), "awaiting_hello");
    }

    #[test]
    fn a_stance_foot_slides_on_between_sparse_touch_events() {
        let mut client = WebClient::new("test".into(), String::new(), String::new(), String::new(), 1.0, String::new());
        // A finger sliding back at 0.8 region per second, its events 125 ms apart (a slow page).
        client.touch_down(1, 0.45, 0.7, 0.0);
        client.touch_move(1, 0.45, 0.6, 125.0);
        let front_m = |t: f64| client.input_at(t).feet[0].expect("the left foot is down").y;
        let (at_event, between, next) = (front_m(125.0), front_m(187.5), front_m(250.0));
        assert!(at_event > between && between > next, "{at_event} {between} {next}");
        let per_ms = (at_event - next) / 125.0;
        assert!((per_ms - 0.1 * 2.0 / 125.0).abs() < 1e-6, "the finger's own slide: {per_ms} m/ms");
        assert_eq!(client.ui.input().feet[0].map(|p| p.y), Some(at_event), "the UI itself keeps the event's position");
        client.touch_up(1);
        assert_eq!(client.input_at(200.0).feet, [None, None]);
    }

    #[test]
    fn a_joystick_client_keeps_its_stick_in_the_unit_disk() {
        let mut client =
            WebClient::new("test".into(), String::new(), String::new(), String::new(), 1.0, "joystick".into());
        assert_eq!(client.condition(), "joystick");
        client.set_move_stick(2.0, 0.0);
        assert_eq!(client.move_stick, Vec2::new(1.0, 0.0));
        client.set_move_stick(f32::NAN, 0.0);
        assert_eq!(client.move_stick, Vec2::new(1.0, 0.0), "a non-finite deflection is ignored");
        assert!(client.input_frame(0.0).is_none(), "no session yet");
    }
}
