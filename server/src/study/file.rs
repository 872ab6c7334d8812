//! The study file (TOML, `docs/study.md`): the study's id, its conditions and their order rule,
//! the steps before, per condition and after, the questionnaires and their items, and the
//! touch-region sizes offered. Parsed once and checked, every mistake an error naming the file
//! and the field; then each participant's step list is expanded from it.

use std::collections::HashSet;
use std::path::Path;

use serde::{Deserialize, Serialize};

/// The conditions a session can run in (the hello's `condition`).
pub const CONDITIONS: &[&str] = &["touchwalker", "joystick"];

/// A study as its file describes it.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StudyFile {
    /// The study's id (the recording's `study_participants.study`).
    pub id: String,
    /// What participants and the dashboard call it.
    pub title: String,
    /// The conditions, as the hello names them.
    pub conditions: Vec<String>,
    /// How each participant's condition order is chosen.
    pub order: OrderRule,
    /// The touch-region sizes the TouchWalker tutorial offers (0.5..1.5).
    #[serde(default = "default_region_sizes")]
    pub region_sizes: Vec<f32>,
    /// Steps before the first condition.
    #[serde(default)]
    pub before: Vec<StepSpec>,
    /// Steps run once per condition, in the participant's order.
    pub per_condition: Vec<StepSpec>,
    /// Steps after the last condition.
    #[serde(default)]
    pub after: Vec<StepSpec>,
    /// The questionnaires.
    #[serde(default)]
    pub forms: Vec<Form>,
    /// The consent text.
    #[serde(default)]
    pub consent: Option<String>,
    /// What the participant reads during the interview.
    #[serde(default)]
    pub interview: Option<String>,
    /// The thank-you text.
    #[serde(default)]
    pub thanks: Option<String>,
}

fn default_region_sizes() -> Vec<f32> {
    vec![0.5, 0.75, 1.0, 1.25, 1.5]
}

/// How conditions are ordered across participants.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum OrderRule {
    /// A Latin square by rotation over creation order: with two conditions, participants
    /// alternate A-first, B-first (balanced).
    Counterbalanced,
    /// Every participant in the order listed.
    Fixed,
}

/// One step as the file names it.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StepSpec {
    /// What it is.
    pub kind: StepKind,
    /// A form step's form id.
    #[serde(default)]
    pub form: Option<String>,
    /// A tutorial or task step's task id (`tasks.json`) or single stage.
    #[serde(default)]
    pub task: Option<String>,
    /// What the participant reads before it.
    #[serde(default)]
    pub instruction: Option<String>,
}

/// The kinds of step.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum StepKind {
    /// The consent text and an "I agree".
    Consent,
    /// A questionnaire.
    Form,
    /// The condition's tutorial (a task; in TouchWalker with the region-size choice).
    Tutorial,
    /// A task.
    Task,
    /// The final interview (the experimenter advances it).
    Interview,
    /// The thank-you screen.
    Thanks,
}

impl StepKind {
    /// As in `study_steps.kind`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Consent => "consent",
            Self::Form => "form",
            Self::Tutorial => "tutorial",
            Self::Task => "task",
            Self::Interview => "interview",
            Self::Thanks => "thanks",
        }
    }
}

/// A questionnaire.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Form {
    /// Its id (`study_answers.form`).
    pub id: String,
    /// Its heading.
    pub title: String,
    /// Whether the shipped items are examples a lab replaces with its validated ones.
    #[serde(default)]
    pub example: bool,
    /// Its items, in order.
    pub items: Vec<Item>,
}

/// A questionnaire item.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Item {
    /// Its id (`study_answers.item`).
    pub id: String,
    /// The question or statement.
    pub text: String,
    /// Its answer's kind.
    #[serde(rename = "type")]
    pub kind: ItemKind,
    /// Its section (`embodiment`, `enjoyment`, `immersion`), if any.
    #[serde(default)]
    pub section: Option<String>,
    /// Smallest number (integer, number, likert: 1).
    #[serde(default)]
    pub min: Option<f64>,
    /// Largest number (likert: the scale's points).
    #[serde(default)]
    pub max: Option<f64>,
    /// A choice item's options.
    #[serde(default)]
    pub options: Vec<String>,
    /// The low and high anchors of a likert item.
    #[serde(default)]
    pub anchors: Option<[String; 2]>,
}

/// The kinds of answer.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum ItemKind {
    /// A whole number in `min..=max`.
    Integer,
    /// A number in `min..=max`.
    Number,
    /// One of `options`.
    Choice,
    /// Free text (at most 2000 characters).
    Text,
    /// A point `min..=max` of a Likert scale (whole numbers).
    Likert,
}

/// Longest free-text answer (characters).
pub const MAX_TEXT_CHARS: usize = 2000;

/// One step of a participant's expanded list.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Step {
    /// Its place in the list.
    pub index: usize,
    /// What it is.
    pub kind: StepKind,
    /// Its condition (steps of a condition block).
    pub condition: Option<String>,
    /// The form or task id.
    pub reference: Option<String>,
    /// What the participant reads.
    pub instruction: Option<String>,
}

/// Why a study file was refused.
#[derive(Debug, thiserror::Error)]
#[error("study file {path}: {message}")]
pub struct StudyError {
    /// The file.
    pub path: String,
    /// What is wrong, naming the field.
    pub message: String,
}

impl StudyFile {
    /// Reads and checks a study file. `tasks`: the task ids and stage names the scenes offer
    /// (`None`: not checked).
    pub fn load(path: &Path, tasks: Option<&[String]>) -> Result<Self, StudyError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| StudyError { path: path.display().to_string(), message: format!("cannot be read: {e}") })?;
        Self::parse(&text, tasks).map_err(|message| StudyError { path: path.display().to_string(), message })
    }

    /// Parses and checks a study file's text; the error names the field.
    pub fn parse(text: &str, tasks: Option<&[String]>) -> Result<Self, String> {
        let study: Self = toml::from_str(text).map_err(|e| e.to_string().trim().to_owned())?;
        study.check(tasks)?;
        Ok(study)
    }

    fn check(&self, tasks: Option<&[String]>) -> Result<(), String> {
        if self.id.trim().is_empty() || self.id.len() > 64 || self.id.chars().any(char::is_control) {
            return Err("`id` must be 1 to 64 printable characters".into());
        }
        if self.conditions.is_empty() {
            return Err("`conditions` is empty; list at least one of touchwalker, joystick".into());
        }
        let mut seen = HashSet::new();
        for (i, c) in self.conditions.iter().enumerate() {
            if !CONDITIONS.contains(&c.as_str()) {
                return Err(format!("`conditions[{i}]` is `{c}`; a condition is one of {}", CONDITIONS.join(", ")));
            }
            if !seen.insert(c) {
                return Err(format!("`conditions[{i}]`: `{c}` is listed twice"));
            }
        }
        if self.region_sizes.is_empty() {
            return Err("`region_sizes` is empty; offer at least one size (0.5 to 1.5)".into());
        }
        for (i, s) in self.region_sizes.iter().enumerate() {
            if !(0.5..=1.5).contains(s) {
                return Err(format!("`region_sizes[{i}]` is {s}; sizes are 0.5 to 1.5 (× the paper's 4.25 cm)"));
            }
        }
        let mut form_ids = HashSet::new();
        for (f, form) in self.forms.iter().enumerate() {
            if form.id.trim().is_empty() || !form_ids.insert(form.id.as_str()) {
                return Err(format!("`forms[{f}].id` (`{}`) is empty or used twice", form.id));
            }
            if form.items.is_empty() {
                return Err(format!("`forms[{f}]` (`{}`) has no items", form.id));
            }
            let mut item_ids = HashSet::new();
            for (i, item) in form.items.iter().enumerate() {
                let at = format!("`forms[{f}].items[{i}]` (`{}`)", item.id);
                if item.id.trim().is_empty() || !item_ids.insert(item.id.as_str()) {
                    return Err(format!("{at}: the id is empty or used twice in the form"));
                }
                item.check().map_err(|m| format!("{at}: {m}"))?;
            }
        }
        if self.per_condition.is_empty() {
            return Err("`per_condition` is empty; list the steps each condition runs (tutorial, tasks, a form)".into());
        }
        for (list, steps) in [("before", &self.before), ("per_condition", &self.per_condition), ("after", &self.after)]
        {
            for (i, step) in steps.iter().enumerate() {
                let at = format!("`{list}[{i}]` ({})", step.kind.as_str());
                match step.kind {
                    StepKind::Form => {
                        let Some(form) = &step.form else {
                            return Err(format!("{at} needs `form`, the id of one of `forms`"));
                        };
                        if !form_ids.contains(form.as_str()) {
                            return Err(format!("{at}: `form = \"{form}\"` is not the id of any of `forms`"));
                        }
                    }
                    StepKind::Tutorial | StepKind::Task => {
                        if list != "per_condition" {
                            return Err(format!(
                                "{at}: tutorials and tasks belong in `per_condition` (they need a condition)"
                            ));
                        }
                        let Some(task) = &step.task else {
                            return Err(format!(
                                "{at} needs `task`, a task id from scenes/tasks.json (tutorial, t1, t2)"
                            ));
                        };
                        if let Some(known) = tasks
                            && !known.contains(task)
                        {
                            return Err(format!(
                                "{at}: `task = \"{task}\"` is neither a task nor a stage of scenes/tasks.json ({})",
                                known.join(", ")
                            ));
                        }
                    }
                    _ => {}
                }
            }
        }
        Ok(())
    }

    /// The form with this id.
    pub fn form(&self, id: &str) -> Option<&Form> {
        self.forms.iter().find(|f| f.id == id)
    }

    /// The condition order of the participant created `nth` (0-based).
    pub fn order_for(&self, nth: usize) -> Vec<String> {
        let n = self.conditions.len();
        match self.order {
            OrderRule::Fixed => self.conditions.clone(),
            OrderRule::Counterbalanced => (0..n).map(|i| self.conditions[(i + nth) % n].clone()).collect(),
        }
    }

    /// A participant's steps for a condition `order`.
    pub fn steps_for(&self, order: &[String]) -> Vec<Step> {
        let mut steps = Vec::new();
        let mut push = |spec: &StepSpec, condition: Option<&String>| {
            let reference = match spec.kind {
                StepKind::Form => spec.form.clone(),
                StepKind::Tutorial | StepKind::Task => spec.task.clone(),
                _ => None,
            };
            // A post-task form is about the condition it follows; demographics are not.
            let condition = match spec.kind {
                StepKind::Consent | StepKind::Interview | StepKind::Thanks => None,
                _ => condition.cloned(),
            };
            steps.push(Step {
                index: steps.len(),
                kind: spec.kind,
                condition,
                reference,
                instruction: spec.instruction.clone(),
            });
        };
        self.before.iter().for_each(|s| push(s, None));
        for condition in order {
            self.per_condition.iter().for_each(|s| push(s, Some(condition)));
        }
        self.after.iter().for_each(|s| push(s, None));
        steps
    }
}

impl Item {
    fn check(&self) -> Result<(), String> {
        match self.kind {
            ItemKind::Likert => {
                let (min, max) = (self.min.unwrap_or(1.0), self.max.unwrap_or(7.0));
                if min.fract() != 0.0 || max.fract() != 0.0 || min >= max || max - min > 20.0 {
                    return Err(format!("a likert scale needs whole `min` < `max` (got {min}..{max})"));
                }
            }
            ItemKind::Integer | ItemKind::Number => {
                if let (Some(min), Some(max)) = (self.min, self.max)
                    && min > max
                {
                    return Err(format!("`min` {min} is above `max` {max}"));
                }
            }
            ItemKind::Choice => {
                if self.options.len() < 2 {
                    return Err("a choice item needs at least two `options`".into());
                }
            }
            ItemKind::Text => {}
        }
        Ok(())
    }

    /// The Likert scale's points (`min..=max`), for a likert item.
    pub fn likert_range(&self) -> (i64, i64) {
        #[allow(clippy::cast_possible_truncation)]
        (self.min.unwrap_or(1.0) as i64, self.max.unwrap_or(7.0) as i64)
    }

    /// The answer `value` checked against the item, as it is stored; the error says why not.
    pub fn accept(&self, value: &serde_json::Value) -> Result<String, String> {
        let text = match value {
            serde_json::Value::String(s) => s.trim().to_owned(),
            serde_json::Value::Number(n) => n.to_string(),
            _ => return Err("the answer must be a string or a number".into()),
        };
        match self.kind {
            ItemKind::Text => {
                if text.chars().count() > MAX_TEXT_CHARS {
                    return Err(format!("the answer is longer than {MAX_TEXT_CHARS} characters"));
                }
                Ok(text)
            }
            ItemKind::Choice => {
                if self.options.contains(&text) {
                    Ok(text)
                } else {
                    Err(format!("`{text}` is not one of {}", self.options.join(", ")))
                }
            }
            ItemKind::Integer | ItemKind::Likert => {
                let n: i64 = text.parse().map_err(|_| format!("`{text}` is not a whole number"))?;
                let (min, max) = match self.kind {
                    ItemKind::Likert => {
                        let (a, b) = self.likert_range();
                        (Some(a as f64), Some(b as f64))
                    }
                    _ => (self.min, self.max),
                };
                in_range(n as f64, min, max)?;
                Ok(n.to_string())
            }
            ItemKind::Number => {
                let n: f64 = text.parse().map_err(|_| format!("`{text}` is not a number"))?;
                if !n.is_finite() {
                    return Err(format!("`{text}` is not a finite number"));
                }
                in_range(n, self.min, self.max)?;
                Ok(n.to_string())
            }
        }
    }
}

fn in_range(n: f64, min: Option<f64>, max: Option<f64>) -> Result<(), String> {
    if min.is_some_and(|m| n < m) || max.is_some_and(|m| n > m) {
        let show = |v: Option<f64>| v.map_or_else(|| "…".to_owned(), |v| v.to_string());
        return Err(format!("{n} is outside {}..{}", show(min), show(max)));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> StudyFile {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../studies/example.toml");
        let tasks: Vec<String> = ["tutorial", "t1", "t2"].map(String::from).to_vec();
        StudyFile::load(&path, Some(&tasks)).unwrap()
    }

    #[test]
    fn the_example_study_expands_to_the_papers_procedure() {
        let study = example();
        assert_eq!(study.order_for(0), ["touchwalker", "joystick"]);
        assert_eq!(study.order_for(1), ["joystick", "touchwalker"]);
        assert_eq!(study.order_for(2), ["touchwalker", "joystick"]);
        let steps = study.steps_for(&study.order_for(1));
        let kinds: Vec<&str> = steps.iter().map(|s| s.kind.as_str()).collect();
        assert_eq!(
            kinds,
            [
                "consent",
                "form",
                "tutorial",
                "task",
                "task",
                "form",
                "tutorial",
                "task",
                "task",
                "form",
                "interview",
                "thanks"
            ]
        );
        assert_eq!(steps[1].reference.as_deref(), Some("demographics"));
        assert_eq!(steps[1].condition, None, "demographics belong to no condition");
        assert_eq!(steps[5].condition.as_deref(), Some("joystick"), "the post-task form is about its condition");
        assert_eq!(steps[6].reference.as_deref(), Some("tutorial"));
        let post = study.form("post_task").unwrap();
        assert_eq!(post.items.len(), 11);
        let sections: HashSet<_> = post.items.iter().filter_map(|i| i.section.as_deref()).collect();
        assert_eq!(sections, HashSet::from(["embodiment", "enjoyment", "immersion"]));
        let demo: Vec<&str> = study.form("demographics").unwrap().items.iter().map(|i| i.id.as_str()).collect();
        assert_eq!(demo, ["age", "gender", "dominant_hand", "vj_familiarity", "hand_length_cm"]);
    }

    #[test]
    fn mistakes_are_named_by_their_field() {
        let good =
            std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../studies/example.toml")).unwrap();
        let tasks: Vec<String> = ["tutorial", "t1", "t2"].map(String::from).to_vec();
        let refused = |from: &str, to: &str| {
            assert!(good.contains(from), "{from}");
            StudyFile::parse(&good.replacen(from, to, 1), Some(&tasks)).unwrap_err()
        };
        let e = refused("conditions = [\"touchwalker\", \"joystick\"]", "conditions = [\"touchwalker\", \"mouse\"]");
        assert!(e.contains("conditions[1]") && e.contains("mouse"), "{e}");
        let e = refused("task = \"t2\"", "task = \"t9\"");
        assert!(e.contains("per_condition[2]") && e.contains("t9"), "{e}");
        let e = refused("form = \"post_task\"", "form = \"post\"");
        assert!(e.contains("per_condition[3]") && e.contains("post"), "{e}");
        let e = refused("order = \"counterbalanced\"", "order = \"random\"");
        assert!(e.contains("order") && e.contains("random"), "{e}");
        let e = refused("region_sizes = [0.5,", "region_sizes = [0.2,");
        assert!(e.contains("region_sizes[0]"), "{e}");
        let e = refused("id = \"emb1\"", "id = \"emb2\"");
        assert!(e.contains("emb2") && e.contains("twice"), "{e}");
        let e = refused("title = \"About you\"", "titel = \"About you\"");
        assert!(e.contains("titel"), "{e}");
    }

    #[test]
    fn answers_are_checked_against_their_item() {
        let study = example();
        let demo = study.form("demographics").unwrap();
        let item = |id: &str| demo.items.iter().find(|i| i.id == id).unwrap();
        assert_eq!(item("age").accept(&serde_json::json!(31)), Ok("31".into()));
        assert!(item("age").accept(&serde_json::json!("thirty")).unwrap_err().contains("whole number"));
        assert!(item("vj_familiarity").accept(&serde_json::json!(6)).unwrap_err().contains("outside"));
        assert_eq!(item("dominant_hand").accept(&serde_json::json!("left")), Ok("left".into()));
        assert!(item("dominant_hand").accept(&serde_json::json!("both")).unwrap_err().contains("not one of"));
        assert_eq!(item("hand_length_cm").accept(&serde_json::json!("18.5")), Ok("18.5".into()));
        let likert = &study.form("post_task").unwrap().items[0];
        assert_eq!(likert.accept(&serde_json::json!(7)), Ok("7".into()));
        assert!(likert.accept(&serde_json::json!(0)).is_err());
        assert!(likert.accept(&serde_json::json!(true)).is_err());
    }
}
