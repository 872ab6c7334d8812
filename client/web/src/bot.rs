//! The scripted participant of the browser tests: the bots' planner
//! ([`touchwalker_client::task::planner`]) run on the loaded stage, answering "where are the
//! fingers now" so a test can put them on the real screen as touch events (the page's own
//! touch handlers then do the rest, as for a person). It follows the newest pose and the stage's
//! metrics: a pressed button lets it walk on, a fall starts its route over.

use glam::Vec2;
use touchwalker_client::motion::avatar::AvatarFrame;
use touchwalker_client::proto::Condition;
use touchwalker_client::task::planner::{FingerDriver, StickDriver, plan};
use wasm_bindgen::prelude::wasm_bindgen;

use super::WebClient;

/// The planner's drivers for one stage, and what of the stage they have seen.
pub(crate) struct StageBot {
    fingers: FingerDriver,
    stick: Option<StickDriver>,
    falls: u32,
    presses: u32,
}

#[wasm_bindgen]
impl WebClient {
    /// Plans the loaded stage for the scripted participant at `now_ms`; returns `""` or why not
    /// (no stage, no session, no route).
    pub fn bot_begin(&mut self, now_ms: f64) -> String {
        let (Some(stage), Some(hello)) = (self.stage.as_ref(), self.protocol.server()) else {
            return "no stage loaded or no session".into();
        };
        let scene = stage.runner.scene();
        let planned = match plan(scene) {
            Ok(p) => p,
            Err(e) => return e.to_string(),
        };
        let max_turn = self.ui.joystick.max_turn_rad;
        let mut fingers = FingerDriver::new(&planned, scene.facing, self.ui.region, max_turn);
        fingers.reset(now_ms / 1e3);
        let stick = hello.stick_speeds_m_per_s.map(|s| StickDriver::new(&planned, scene.facing, s, max_turn));
        let metrics = stage.runner.metrics();
        self.bot = Some(StageBot { fingers, stick, falls: metrics.falls, presses: metrics.button_presses });
        String::new()
    }

    /// Where the scripted participant's fingers are at `now_ms`, as JSON: `{touches: [[id, x,
    /// y], ...]` (region coordinates), `facing: [x, y]` (the facing joystick), `stick: [x, y]`
    /// (the movement stick, joystick condition)}, or `null` without [`Self::bot_begin`].
    pub fn bot_fingers(&mut self, now_ms: f64) -> String {
        let time_s = now_ms / 1e3;
        let avatar = self.protocol.pose().map_or(AvatarFrame::IDENTITY, |p| AvatarFrame {
            origin_m: Vec2::from(p.avatar.origin_m),
            heading_rad: p.avatar.heading_rad,
        });
        let joystick_condition = self.protocol.config().condition == Condition::Joystick;
        let (Some(bot), Some(stage)) = (self.bot.as_mut(), self.stage.as_ref()) else {
            return "null".into();
        };
        let metrics = stage.runner.metrics();
        if metrics.falls != bot.falls {
            bot.fingers.reset(time_s);
            if let Some(s) = bot.stick.as_mut() {
                s.reset();
            }
        }
        if metrics.button_presses != bot.presses {
            bot.fingers.release_hold();
            if let Some(s) = bot.stick.as_mut() {
                s.release_hold();
            }
        }
        (bot.falls, bot.presses) = (metrics.falls, metrics.button_presses);
        let joystick = self.ui.joystick;
        let answer = match (joystick_condition, bot.stick.as_mut()) {
            (true, Some(stick)) => {
                let (deflection, turn) = stick.input(&avatar, time_s);
                serde_json::json!({
                    "touches": [],
                    "facing": joystick.deflection_for_turn(turn).to_array(),
                    "stick": deflection.to_array(),
                })
            }
            _ => {
                let input = bot.fingers.input(&avatar, time_s);
                let touches: Vec<[f32; 3]> =
                    bot.fingers.touches(time_s).iter().map(|(id, p)| [*id as f32, p.x, p.y]).collect();
                serde_json::json!({
                    "touches": touches,
                    "facing": joystick.deflection_for_turn(input.turn_rad).to_array(),
                    "stick": null,
                })
            }
        };
        answer.to_string()
    }
}
