//! The `task:stage_end` mark's data: a study task's stage ended, with its metrics. Typed once
//! here for its producer (the client's stage rules, `client/src/task/stage.rs`), its readers (the
//! server's live view of a study) and the Python analysis, which reads the field list from
//! `study-analysis/touchwalker_study/stage_end.json` (a test here keeps the two the same).

use serde::{Deserialize, Serialize};

/// The mark's label.
pub const STAGE_END_LABEL: &str = "task:stage_end";

/// A stage's metrics (`docs/tasks.md`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageMetrics {
    /// The scene's name.
    pub stage: String,
    /// Seconds from the start to the end (`None` while running, and for a stage stopped early).
    pub completion_time_s: Option<f64>,
    /// Whether the stage took longer than its time limit.
    pub over_time: bool,
    /// Goals reached.
    pub goals_reached: usize,
    /// Falls into holes (each one a reset to the spawn point).
    pub falls: u32,
    /// Foot touches of the water (a sunk plank counts as water).
    pub water_contacts: u32,
    /// Buttons pressed.
    pub button_presses: u32,
    /// Hits by rolling obstacles.
    pub collisions: u32,
    /// Seconds inside wind zones slower than their minimum speed.
    pub wind_violation_s: f64,
    /// Seconds inside speed-limit zones faster than their limit.
    pub limit_violation_s: f64,
}

impl StageMetrics {
    /// All speed violations (s).
    pub fn speed_violation_s(&self) -> f64 {
        self.wind_violation_s + self.limit_violation_s
    }
}

/// The data of a `task:stage_end` mark: the metrics, and for a stage stopped before its goals,
/// why and when.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageEnd {
    /// The stage's metrics at its end.
    #[serde(flatten)]
    pub metrics: StageMetrics,
    /// Why a stage ended without its goals (`time_limit`, or the participant moving on); absent
    /// for a completed stage.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ended: Option<String>,
    /// Seconds from the start to a stop before the goals; absent for a completed stage.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t: Option<f64>,
}

impl StageEnd {
    /// The mark's data as JSON.
    pub fn to_data(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }

    /// Reads a mark's data (JSON text).
    pub fn from_data(data: &str) -> Result<Self, serde_json::Error> {
        serde_json::from_str(data)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The field list the Python analysis reads.
    const FIELDS_FILE: &str = include_str!("../../study-analysis/touchwalker_study/stage_end.json");

    #[test]
    fn the_analysis_field_list_is_the_type_s() {
        let file: serde_json::Value = serde_json::from_str(FIELDS_FILE).unwrap();
        assert_eq!(file["label"], STAGE_END_LABEL);
        let mut listed: Vec<&str> =
            file["fields"].as_array().unwrap().iter().map(|f| f["name"].as_str().unwrap()).collect();
        let full = StageEnd { ended: Some("time_limit".into()), t: Some(1.0), ..StageEnd::default() };
        let mut typed: Vec<String> = full.to_data().as_object().unwrap().keys().cloned().collect();
        listed.sort_unstable();
        typed.sort_unstable();
        assert_eq!(listed, typed, "study-analysis/touchwalker_study/stage_end.json must list StageEnd's fields");
        for field in file["fields"].as_array().unwrap() {
            let name = field["name"].as_str().unwrap();
            let unit = field.get("unit").and_then(|u| u.as_str());
            assert_eq!(unit == Some("s"), name.ends_with("_s"), "{name}'s unit in the file is {unit:?}");
        }
    }

    #[test]
    fn a_stage_end_reads_back() {
        let end = StageEnd {
            metrics: StageMetrics { stage: "s1".into(), falls: 2, completion_time_s: Some(31.5), ..Default::default() },
            ..StageEnd::default()
        };
        let text = end.to_data().to_string();
        assert!(!text.contains("ended"), "a completed stage names no reason: {text}");
        assert_eq!(StageEnd::from_data(&text).unwrap(), end);
        assert!(StageEnd::from_data(r#"{"stage": 3}"#).is_err());
    }
}
