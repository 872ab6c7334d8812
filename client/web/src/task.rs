//! The study tasks in the browser: a scene file loaded into the client (its heights become the
//! terrain the legs and the view use), the stage rules run on every pose the server sends — the
//! same [`StageRunner`] the bot and the native tests run — and the marks and moves they ask for
//! queued as frames for the JS layer to send. JS draws the scene (`www/scene.js`) and the stage's
//! HUD (`www/tasks.js`) from [`WebClient::stage_json`].

use std::collections::VecDeque;

use touchwalker_client::proto::ClientMessage;
use touchwalker_client::protocol::Phase;
use touchwalker_client::task::feet::SceneFeet;
use touchwalker_client::task::scene::Facing;
use touchwalker_client::task::{Scene, StagePhase, StageRunner, TaskAction};
use wasm_bindgen::prelude::wasm_bindgen;

use super::mesh::TerrainMesh;
use super::{WebClient, binary};

/// The grid of a scene's heights in the browser (m): coarser than the bot's, for a small mesh.
pub const WEB_SCENE_CELL_M: f32 = 0.2;
/// How many recent mark labels the test hook shows.
const KEPT_MARKS: usize = 32;

/// A loaded stage.
pub(crate) struct WebStage {
    pub(crate) runner: StageRunner,
    feet: Option<SceneFeet>,
    outgoing: VecDeque<ClientMessage>,
    marks: VecDeque<String>,
}

impl WebClient {
    /// Judges the newest pose (called for every pose received).
    pub(crate) fn observe_stage(&mut self, now_ms: f64) {
        let (Some(stage), Some(pose), Some(skeleton)) = (self.stage.as_mut(), self.protocol.pose(), &self.skeleton)
        else {
            return;
        };
        let feet = stage.feet.get_or_insert_with(|| SceneFeet::new(skeleton.clone(), stage.runner.scene()));
        let Ok(observation) = feet.observe(pose, now_ms / 1e3) else {
            return;
        };
        let actions = stage.runner.observe(&observation);
        self.queue_actions(actions);
    }

    fn queue_actions(&mut self, actions: Vec<TaskAction>) {
        let Some(stage) = self.stage.as_mut() else {
            return;
        };
        for action in actions {
            match action {
                TaskAction::Mark(mark) => {
                    if stage.marks.len() == KEPT_MARKS {
                        stage.marks.pop_front();
                    }
                    stage.marks.push_back(mark.label.clone());
                    stage.outgoing.push_back(ClientMessage::Mark(mark));
                }
                TaskAction::Move(wire) => {
                    if wire.to.is_some() {
                        self.legs.reset();
                        if let Some(feet) = stage.feet.as_mut() {
                            feet.reset();
                        }
                    }
                    stage.outgoing.push_back(ClientMessage::Move(wire));
                }
            }
        }
    }
}

#[wasm_bindgen]
impl WebClient {
    /// Loads a scene file's text (`file` names it in errors): its heights become the terrain.
    /// Returns `""` or the error, which names the file, the field and the problem.
    pub fn load_scene(&mut self, file: &str, text: &str) -> String {
        match Scene::from_json(file, text) {
            Ok(scene) => {
                self.terrain = scene.terrain(WEB_SCENE_CELL_M);
                self.mesh = TerrainMesh::new(&self.terrain);
                self.legs.reset();
                self.bot = None;
                self.stage = Some(WebStage {
                    runner: StageRunner::new(scene),
                    feet: None,
                    outgoing: VecDeque::new(),
                    marks: VecDeque::new(),
                });
                String::new()
            }
            Err(e) => e.to_string(),
        }
    }

    /// Starts the loaded stage at `now_ms`: its start mark and the move to its spawn point are
    /// queued. False when no stage is loaded or no session is ready.
    pub fn stage_start(&mut self, now_ms: f64) -> bool {
        if self.protocol.phase() != Phase::Ready {
            return false;
        }
        let Some(stage) = self.stage.as_mut() else {
            return false;
        };
        stage.feet = None;
        let actions = stage.runner.start(now_ms / 1e3);
        self.queue_actions(actions);
        true
    }

    /// Stops (`true`) or runs again (`false`) the stage's clock at `now_ms`: the study paused.
    pub fn stage_pause(&mut self, paused: bool, now_ms: f64) {
        if let Some(stage) = self.stage.as_mut() {
            if paused {
                stage.runner.pause(now_ms / 1e3);
            } else {
                stage.runner.resume(now_ms / 1e3);
            }
        }
    }

    /// Ends the running stage at `now_ms` without its goals (`reason`: `time_limit`); its end
    /// mark is queued. False when no stage runs.
    pub fn stage_stop(&mut self, now_ms: f64, reason: &str) -> bool {
        let Some(stage) = self.stage.as_mut() else {
            return false;
        };
        if stage.runner.phase() != StagePhase::Running {
            return false;
        }
        let actions = stage.runner.stop(now_ms / 1e3, reason);
        self.queue_actions(actions);
        true
    }

    /// The next frame the stage wants sent (a mark or a move), if any.
    pub fn stage_next_frame(&mut self) -> Option<Vec<u8>> {
        let message = self.stage.as_mut()?.outgoing.pop_front()?;
        let frame = match &message {
            ClientMessage::Mark(mark) => self.protocol.mark_frame(mark),
            ClientMessage::Move(wire) => self.protocol.move_frame(wire),
            _ => return None,
        };
        frame.ok().map(binary)
    }

    /// Whether the loaded stage holds the facing (the joystick is not used).
    pub fn stage_facing_fixed(&self) -> bool {
        self.stage.as_ref().is_some_and(|s| s.runner.scene().facing == Facing::Fixed)
    }

    /// The loaded scene as JSON (as checked), or `null`.
    pub fn scene_json(&self) -> String {
        self.stage.as_ref().map_or_else(|| "null".into(), |s| s.runner.scene().to_json())
    }

    /// The stage for the screen and the test hook: `{name, title, instruction, time_limit_s,
    /// phase, metrics, view, marks}` (`view`: next goal, buttons, plank sinks, balls, elapsed,
    /// speed), or `null`.
    pub fn stage_json(&self) -> String {
        let Some(stage) = self.stage.as_ref() else {
            return "null".into();
        };
        let scene = stage.runner.scene();
        let phase = match stage.runner.phase() {
            StagePhase::Waiting => "waiting",
            StagePhase::Running => "running",
            StagePhase::Complete => "complete",
        };
        serde_json::json!({
            "name": scene.name,
            "title": scene.title,
            "instruction": scene.instruction,
            "time_limit_s": scene.time_limit_s,
            "phase": phase,
            "metrics": stage.runner.metrics(),
            "view": stage.runner.view(),
            "marks": stage.marks,
            "paused": stage.runner.paused(),
        })
        .to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn client() -> WebClient {
        WebClient::new("test".into(), String::new(), String::new(), String::new(), 1.0, String::new())
    }

    #[test]
    fn a_loaded_scene_becomes_the_terrain_and_a_bad_one_names_its_field() {
        let mut client = client();
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenes/s1.json");
        let text = std::fs::read_to_string(path).expect("the shipped S1");
        assert_eq!(client.load_scene("scenes/s1.json", &text), "");
        assert!(client.terrain_heights().iter().any(|h| *h < -0.5), "S1's holes are pits in the terrain");
        let stage: serde_json::Value = serde_json::from_str(&client.stage_json()).expect("JSON");
        assert_eq!((stage["name"].as_str(), stage["phase"].as_str()), (Some("s1"), Some("waiting")));
        assert!(!client.stage_start(0.0), "no session yet: nothing starts");
        assert!(client.stage_next_frame().is_none());
        let error = client.load_scene("lab.json", &text.replace("\"radius_m\": 0.8", "\"radius_m\": \"big\""));
        assert!(error.starts_with("scene lab.json: ") && error.contains("radius_m"), "{error}");
    }
}
