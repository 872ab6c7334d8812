//! A study run on the server (`serve --study FILE`, `docs/study.md`): the study file, its
//! participants (each with an assigned condition order and a join link of their own), each
//! participant's progress through the steps and the stage they reached in a tutorial or task,
//! their answers, and the experimenter's dashboard and API (`/study/...`). Everything lands in the
//! recording (`study_participants`, `study_answers`, `study_steps`, schema v4; `study_tokens`,
//! `study_progress`, v5) through the recorder's [`Store`], so a restarted server on the same
//! recording lets every link in again where its participant was. The recording keeps a link's
//! token only as its SHA-256; a link made void (the study ended, a new link given) is told apart
//! from a token never issued.
//!
//! # Layout
//! - [`file`]: the study file, checked, and each participant's expanded steps.
//! - [`live`]: every session's live figures for the dashboard (a tap observer).
//! - [`api`]: the HTTP routes: the admin API and dashboard, the participant's API.
//!
//! This layer sits above `record` (it writes through a store) and below `serve_command`.

pub mod api;
pub mod file;
pub mod live;

use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use axum::http::StatusCode;
use serde::Serialize;
use touchwalker_proto::Secret;

use crate::basics::{lock, random_hex};
use crate::record::csv::{self, Column};
use crate::record::rows::{AnswerRow, ParticipantRow, ProgressRow, StepRow, TokenRow};
use crate::record::{Store, StoreError, Target};
use crate::serve::{HttpError, ParticipantBook, TokenCheck};
use file::{Step, StepKind, StudyFile};
pub use live::Live;

/// Where a participant is.
#[derive(Clone, Copy, Debug, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// Created; the experimenter has not started them.
    Waiting,
    /// On a step.
    Running,
    /// Paused by the experimenter.
    Paused,
    /// Every step done.
    Done,
}

/// One participant, as the server holds them.
struct Participant {
    label: String,
    order: Vec<String>,
    steps: Vec<Step>,
    times: Vec<(Option<i64>, Option<i64>)>,
    created_ms: i64,
    /// The live link's token, when this run issued it (the recording keeps only its hash, so a
    /// link from before a restart still opens but cannot be shown again).
    token: Option<Secret>,
    /// The live link's token hash and when it was issued.
    token_sha256: String,
    link_issued_ms: i64,
    region_scale: Option<f32>,
    notes: Option<String>,
    current: usize,
    status: Status,
    /// The stage reached in a tutorial or task step: (step, stage).
    stage: Option<(usize, usize)>,
}

/// A token the study issued, by its hash.
struct Issued {
    label: String,
    issued_ms: i64,
    /// Why it no longer works, if it was made void.
    void: Option<String>,
}

/// Why a link is void, as the participant's page says it.
const VOID_ENDED: &str = "the study has ended";
const VOID_REPLACED: &str = "the experimenter gave a new link";

/// What the dashboard and the participant's page see of a participant.
#[derive(Clone, Debug, Serialize)]
pub struct ParticipantView {
    /// The label.
    pub participant: String,
    /// The condition order.
    pub order: Vec<String>,
    /// Where they are.
    pub status: Status,
    /// The current step's index.
    pub current: usize,
    /// The stage reached in the current step, if it is a tutorial or task the participant is in
    /// (0 = its first stage): where a reloaded page continues.
    pub stage: Option<usize>,
    /// Every step with its times.
    pub steps: Vec<StepView>,
    /// When they were created.
    pub created_ms: i64,
    /// The touch-region size chosen.
    pub region_scale: Option<f32>,
    /// The experimenter's notes (admin only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub notes: Option<String>,
    /// The join link's path and query (admin only: it carries the token). `None` for a link
    /// issued before the server restarted: it still works, but only its hash was kept.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub join: Option<String>,
    /// When the live link was issued (admin only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub link_issued_ms: Option<i64>,
}

/// A step with its times.
#[derive(Clone, Debug, Serialize)]
pub struct StepView {
    /// The step.
    #[serde(flatten)]
    pub step: Step,
    /// When it started.
    pub started_ms: Option<i64>,
    /// When it ended.
    pub ended_ms: Option<i64>,
}

impl From<StoreError> for HttpError {
    fn from(e: StoreError) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, format!("the recording refused the write: {e}"))
    }
}

/// A study in progress.
pub struct Study {
    /// The study file.
    pub file: StudyFile,
    /// Which task each stage belongs to (scenes/tasks.json).
    pub stage_tasks: HashMap<String, String>,
    /// Every session's live figures.
    pub live: Arc<Live>,
    store: Mutex<Box<dyn Store>>,
    participants: Mutex<Vec<Participant>>,
    /// Every token issued (live and void) by its SHA-256, apart from the participants (whose
    /// lock is held across recording writes), so a hello never waits on storage.
    tokens: Mutex<HashMap<String, Issued>>,
    /// How many stages each task (and each stage, 1) has, for the stage a participant reports.
    stage_counts: HashMap<String, usize>,
    /// When this server opened the study, and a random id of this opening: the dashboard tells a
    /// restart by them.
    pub opened_ms: i64,
    /// The opening's id.
    pub instance: String,
    ended: AtomicBool,
    /// The server is shutting down (the dashboard's streams end).
    closing: AtomicBool,
    /// Bumped at every change (the dashboard's stream sends when it moves).
    pub version: AtomicU64,
    /// Told of every step start and end as it is recorded (the LSL marker stream), once set.
    pub step_observer: std::sync::OnceLock<Arc<dyn StepObserver>>,
}

/// A study step started or ended (`event` is `study_step_start` or `study_step_end`).
#[derive(Clone, Debug, PartialEq)]
pub struct StepChange {
    /// `study_step_start` or `study_step_end`.
    pub event: &'static str,
    /// The step as recorded, with its times.
    pub step: StepRow,
    /// The participant's condition order.
    pub order: Vec<String>,
}

/// Something that watches the study's steps start and end (called with the study's lock held:
/// it must only note and return).
pub trait StepObserver: Send + Sync {
    /// A step started or ended.
    fn step_changed(&self, change: &StepChange);
}

/// A new participant token: 24 random bytes as hex.
fn new_token() -> Secret {
    Secret::new(random_hex(24))
}

/// The hex SHA-256 of a participant token (as of a resume token): all the recording keeps of it.
pub fn token_sha256(token: &Secret) -> String {
    crate::serve::handoff::token_sha256(token)
}

/// How many stages each task of `stage_tasks` (stage -> task) has; each stage alone has one.
fn stage_counts(stage_tasks: &HashMap<String, String>) -> HashMap<String, usize> {
    let mut counts: HashMap<String, usize> = HashMap::new();
    for task in stage_tasks.values() {
        *counts.entry(task.clone()).or_default() += 1;
    }
    // A stage named as its task (`t2`) is the task.
    for stage in stage_tasks.keys() {
        counts.entry(stage.clone()).or_insert(1);
    }
    counts
}

/// The task ids and stage names of `scenes_dir/tasks.json`, with each stage's task.
pub fn read_tasks(scenes_dir: &Path) -> Option<(Vec<String>, HashMap<String, String>)> {
    let text = std::fs::read_to_string(scenes_dir.join("tasks.json")).ok()?;
    let doc: serde_json::Value = serde_json::from_str(&text).ok()?;
    let mut names = Vec::new();
    let mut stage_tasks = HashMap::new();
    for task in doc.get("tasks")?.as_array()? {
        let id = task.get("id")?.as_str()?.to_owned();
        for stage in task.get("stages").and_then(|s| s.as_array()).into_iter().flatten() {
            if let Some(stage) = stage.as_str() {
                names.push(stage.to_owned());
                stage_tasks.insert(stage.to_owned(), id.clone());
            }
        }
        names.push(id);
    }
    Some((names, stage_tasks))
}

/// A participant label: 1 to 32 letters, digits, `-` or `_`.
fn check_label(label: &str) -> Result<(), HttpError> {
    let ok = !label.is_empty()
        && label.len() <= 32
        && label.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    if ok {
        Ok(())
    } else {
        Err(HttpError::new(
            StatusCode::BAD_REQUEST,
            format!("the label `{label}` must be 1 to 32 letters, digits, - or _"),
        ))
    }
}

impl Study {
    /// Loads the study file (checked against the scenes' tasks) and the participants the
    /// recording already has for it, with their links (kept as hashes: a link from an earlier
    /// run opens again) and the stage each reached; a participant without a live link (the
    /// study was ended, or the recording is from before links were kept) gets a new one.
    pub fn open(path: &Path, scenes_dir: &Path, target: &Target) -> anyhow::Result<Self> {
        let tasks = read_tasks(scenes_dir);
        let file = StudyFile::load(path, tasks.as_ref().map(|(names, _)| names.as_slice()))?;
        let mut store = target
            .open()
            .map_err(|e| anyhow::anyhow!("the study cannot open the recording {}: {e}", target.describe()))?;
        let opened_ms = crate::record::now_ms();
        let mut tokens = HashMap::new();
        let mut live: HashMap<String, (String, i64)> = HashMap::new();
        for row in store.tokens(&file.id)? {
            let void = row.voided_ms.map(|_| row.void_reason.clone().unwrap_or_else(|| VOID_REPLACED.to_owned()));
            if void.is_none() {
                live.insert(row.participant.clone(), (row.token_sha256.clone(), row.issued_ms));
            }
            tokens.insert(row.token_sha256, Issued { label: row.participant, issued_ms: row.issued_ms, void });
        }
        let mut participants = Vec::new();
        for row in store.participants(&file.id)? {
            let order: Vec<String> = serde_json::from_str(&row.order_json)
                .map_err(|e| anyhow::anyhow!("participant {} has a bad order_json: {e}", row.participant))?;
            let steps = file.steps_for(&order);
            let mut times = vec![(None, None); steps.len()];
            for s in store.steps(&row.participant)? {
                if let Some(t) = usize::try_from(s.step_index).ok().and_then(|i| times.get_mut(i)) {
                    *t = (s.started_ms, s.ended_ms);
                }
            }
            let current = times.iter().position(|(_, end)| end.is_none()).unwrap_or(steps.len());
            let status = if current >= steps.len() {
                Status::Done
            } else if times[current].0.is_some() {
                Status::Running
            } else {
                Status::Waiting
            };
            let stage = store
                .progress(&row.participant)?
                .and_then(|g| Some((usize::try_from(g.step_index).ok()?, usize::try_from(g.stage_index).ok()?)))
                .filter(|(step, _)| *step == current);
            let (token, token_sha256, link_issued_ms) = match live.get(&row.participant) {
                Some((hash, issued_ms)) => (None, hash.clone(), *issued_ms),
                None => {
                    let (token, hash) = Self::issue(store.as_mut(), &file.id, &row.participant, opened_ms)?;
                    tokens.insert(
                        hash.clone(),
                        Issued { label: row.participant.clone(), issued_ms: opened_ms, void: None },
                    );
                    (Some(token), hash, opened_ms)
                }
            };
            participants.push(Participant {
                label: row.participant,
                order,
                steps,
                times,
                created_ms: row.created_ms,
                token,
                token_sha256,
                link_issued_ms,
                region_scale: row.region_scale,
                notes: row.notes,
                current,
                status,
                stage,
            });
        }
        let stage_tasks = tasks.map(|(_, s)| s).unwrap_or_default();
        Ok(Self {
            tokens: Mutex::new(tokens),
            file,
            stage_counts: stage_counts(&stage_tasks),
            stage_tasks,
            opened_ms,
            instance: random_hex(8),
            live: Arc::default(),
            store: Mutex::new(store),
            participants: Mutex::new(participants),
            ended: AtomicBool::new(false),
            closing: AtomicBool::new(false),
            version: AtomicU64::new(1),
            step_observer: std::sync::OnceLock::new(),
        })
    }

    fn changed(&self) {
        self.version.fetch_add(1, Ordering::Relaxed);
    }

    /// Whether the experimenter ended the study (every participant token is void).
    pub fn ended(&self) -> bool {
        self.ended.load(Ordering::Relaxed)
    }

    /// The server is shutting down: open dashboard streams end (so the shutdown need not wait
    /// for them).
    pub fn close(&self) {
        self.closing.store(true, Ordering::Relaxed);
    }

    /// Whether [`Study::close`] was called.
    pub fn closing(&self) -> bool {
        self.closing.load(Ordering::Relaxed)
    }

    /// A new token for `label`, its hash written to the recording.
    fn issue(store: &mut dyn Store, study: &str, label: &str, now_ms: i64) -> Result<(Secret, String), StoreError> {
        let token = new_token();
        let hash = token_sha256(&token);
        store.put_token(&TokenRow {
            token_sha256: hash.clone(),
            study: study.to_owned(),
            participant: label.to_owned(),
            issued_ms: now_ms,
            voided_ms: None,
            void_reason: None,
        })?;
        Ok((token, hash))
    }

    /// Makes the token `hash` void for `why` (in the recording, then here).
    fn void(&self, store: &mut dyn Store, hash: &str, why: &str, now_ms: i64) -> Result<(), StoreError> {
        let mut tokens = lock(&self.tokens);
        let Some(issued) = tokens.get_mut(hash) else { return Ok(()) };
        if issued.void.is_some() {
            return Ok(());
        }
        store.put_token(&TokenRow {
            token_sha256: hash.to_owned(),
            study: self.file.id.clone(),
            participant: issued.label.clone(),
            issued_ms: issued.issued_ms,
            voided_ms: Some(now_ms),
            void_reason: Some(why.to_owned()),
        })?;
        issued.void = Some(why.to_owned());
        Ok(())
    }

    /// Ends the study: from now on no participant link opens anything (each is void in the
    /// recording too: a restarted server gives every participant a new one). Blocking.
    pub fn end(&self) -> Result<(), HttpError> {
        self.ended.store(true, Ordering::Relaxed);
        let hashes: Vec<String> = lock(&self.participants).iter().map(|p| p.token_sha256.clone()).collect();
        let now = crate::record::now_ms();
        let mut store = lock(&self.store);
        for hash in hashes {
            self.void(store.as_mut(), &hash, VOID_ENDED, now)?;
        }
        drop(store);
        self.changed();
        Ok(())
    }

    fn view(&self, p: &Participant, admin: bool) -> ParticipantView {
        ParticipantView {
            participant: p.label.clone(),
            order: p.order.clone(),
            status: p.status,
            current: p.current,
            stage: p.stage.filter(|(step, _)| *step == p.current).map(|(_, stage)| stage),
            steps: p
                .steps
                .iter()
                .zip(&p.times)
                .map(|(step, (started_ms, ended_ms))| StepView {
                    step: step.clone(),
                    started_ms: *started_ms,
                    ended_ms: *ended_ms,
                })
                .collect(),
            created_ms: p.created_ms,
            region_scale: p.region_scale,
            notes: if admin { p.notes.clone().or_else(|| Some(String::new())) } else { None },
            join: p
                .token
                .as_ref()
                .filter(|_| admin)
                .map(|token| format!("/?study={}&token={}", url_escape(&self.file.id), token.expose())),
            link_issued_ms: admin.then_some(p.link_issued_ms),
        }
    }

    /// Every participant (for the dashboard: with notes and join links).
    pub fn participants(&self) -> Vec<ParticipantView> {
        lock(&self.participants).iter().map(|p| self.view(p, true)).collect()
    }

    /// One participant as their own page sees them.
    pub fn participant_view(&self, label: &str) -> Option<ParticipantView> {
        lock(&self.participants).iter().find(|p| p.label == label).map(|p| self.view(p, false))
    }

    /// Creates a participant (`label`, or the next free `P01`, `P02`, ...) with the order the
    /// study's rule gives the next one. Blocking (writes the recording).
    pub fn create(&self, label: Option<String>) -> Result<ParticipantView, HttpError> {
        if self.ended() {
            return Err(HttpError::new(
                StatusCode::CONFLICT,
                "the study has ended; start the server again to run it again",
            ));
        }
        let mut participants = lock(&self.participants);
        let label = match label.filter(|l| !l.trim().is_empty()) {
            Some(label) => {
                check_label(&label)?;
                if participants.iter().any(|p| p.label == label) {
                    return Err(HttpError::new(StatusCode::CONFLICT, format!("participant `{label}` exists already")));
                }
                label
            }
            None => (1..)
                .map(|n| format!("P{n:02}"))
                .find(|l| !participants.iter().any(|p| &p.label == l))
                .unwrap_or_default(),
        };
        let order = self.file.order_for(participants.len());
        let steps = self.file.steps_for(&order);
        let created_ms = crate::record::now_ms();
        let row = ParticipantRow {
            participant: label.clone(),
            study: self.file.id.clone(),
            order_json: serde_json::to_string(&order).unwrap_or_default(),
            created_ms,
            region_scale: None,
            notes: None,
        };
        let mut store = lock(&self.store);
        store.put_participant(&row)?;
        let (token, token_sha256) = Self::issue(store.as_mut(), &self.file.id, &label, created_ms)?;
        let participant = Participant {
            label,
            times: vec![(None, None); steps.len()],
            order,
            steps,
            created_ms,
            token: Some(token),
            token_sha256: token_sha256.clone(),
            link_issued_ms: created_ms,
            region_scale: None,
            notes: None,
            current: 0,
            status: Status::Waiting,
            stage: None,
        };
        // Every step is in the recording from the start; its times follow.
        for index in 0..participant.steps.len() {
            store.put_step(&Self::step_row(&participant, index))?;
        }
        drop(store);
        let view = self.view(&participant, true);
        lock(&self.tokens)
            .insert(token_sha256, Issued { label: participant.label.clone(), issued_ms: created_ms, void: None });
        participants.push(participant);
        self.changed();
        Ok(view)
    }

    fn with_participant<R>(
        &self,
        label: &str,
        f: impl FnOnce(&mut Participant, &mut dyn Store) -> Result<R, HttpError>,
    ) -> Result<R, HttpError> {
        let mut participants = lock(&self.participants);
        let p = participants.iter_mut().find(|p| p.label == label).ok_or_else(|| {
            HttpError::new(StatusCode::NOT_FOUND, format!("there is no participant `{label}` in this study"))
        })?;
        let mut store = lock(&self.store);
        let before = p.times.clone();
        let out = f(p, store.as_mut())?;
        if let Some(observer) = self.step_observer.get() {
            for (index, (was, now)) in before.iter().zip(&p.times).enumerate() {
                let starts = (was.0.is_none() && now.0.is_some()).then_some("study_step_start");
                let ends = (was.1.is_none() && now.1.is_some()).then_some("study_step_end");
                for event in starts.into_iter().chain(ends) {
                    let step = Self::step_row(p, index);
                    observer.step_changed(&StepChange { event, step, order: p.order.clone() });
                }
            }
        }
        self.changed();
        Ok(out)
    }

    fn step_row(p: &Participant, index: usize) -> StepRow {
        let step = &p.steps[index];
        StepRow {
            participant: p.label.clone(),
            step_index: i64::try_from(index).unwrap_or(i64::MAX),
            kind: step.kind.as_str().to_owned(),
            condition: step.condition.clone(),
            reference: step.reference.clone(),
            started_ms: p.times[index].0,
            ended_ms: p.times[index].1,
        }
    }

    /// Ends the participant's current step and starts the next (or finishes them).
    fn advance_participant(p: &mut Participant, store: &mut dyn Store) -> Result<(), HttpError> {
        let now = crate::record::now_ms();
        if p.current < p.steps.len() {
            if p.times[p.current].0.is_none() {
                p.times[p.current].0 = Some(now);
            }
            p.times[p.current].1 = Some(now);
            store.put_step(&Self::step_row(p, p.current))?;
            p.current += 1;
        }
        if p.current < p.steps.len() {
            p.times[p.current].0 = Some(now);
            store.put_step(&Self::step_row(p, p.current))?;
            if p.status != Status::Paused {
                p.status = Status::Running;
            }
        } else {
            p.status = Status::Done;
        }
        Ok(())
    }

    /// The experimenter's `start`, `pause`, `resume`, `advance` or `link` (a new join link; the
    /// old one becomes void) of a participant. Blocking.
    pub fn control(&self, label: &str, action: &str) -> Result<ParticipantView, HttpError> {
        self.with_participant(label, |p, store| {
            match action {
                "start" => {
                    if p.status != Status::Waiting {
                        return Err(HttpError::new(StatusCode::CONFLICT, format!("{} has started already", p.label)));
                    }
                    p.status = Status::Running;
                    if p.current < p.steps.len() && p.times[p.current].0.is_none() {
                        p.times[p.current].0 = Some(crate::record::now_ms());
                        store.put_step(&Self::step_row(p, p.current))?;
                    }
                }
                "pause" => {
                    if p.status != Status::Running {
                        return Err(HttpError::new(
                            StatusCode::CONFLICT,
                            format!("{} is not running (they are {:?})", p.label, p.status),
                        ));
                    }
                    p.status = Status::Paused;
                }
                "resume" => {
                    if p.status != Status::Paused {
                        return Err(HttpError::new(StatusCode::CONFLICT, format!("{} is not paused", p.label)));
                    }
                    p.status = Status::Running;
                }
                "advance" => {
                    if p.status == Status::Done {
                        return Err(HttpError::new(StatusCode::CONFLICT, format!("{} has done every step", p.label)));
                    }
                    if p.status == Status::Waiting {
                        p.status = Status::Running;
                    }
                    Self::advance_participant(p, store)?;
                }
                "link" => {
                    if self.ended() {
                        return Err(HttpError::new(
                            StatusCode::CONFLICT,
                            "the study has ended; start the server again to run it again",
                        ));
                    }
                    let now = crate::record::now_ms();
                    self.void(store, &p.token_sha256, VOID_REPLACED, now)?;
                    let (token, hash) = Self::issue(store, &self.file.id, &p.label, now)?;
                    lock(&self.tokens)
                        .insert(hash.clone(), Issued { label: p.label.clone(), issued_ms: now, void: None });
                    (p.token, p.token_sha256, p.link_issued_ms) = (Some(token), hash, now);
                }
                other => {
                    return Err(HttpError::new(
                        StatusCode::NOT_FOUND,
                        format!("`{other}` is not an action; the actions are start, pause, resume, advance, link"),
                    ));
                }
            }
            Ok(())
        })?;
        self.participant_admin(label)
    }

    fn participant_admin(&self, label: &str) -> Result<ParticipantView, HttpError> {
        lock(&self.participants)
            .iter()
            .find(|p| p.label == label)
            .map(|p| self.view(p, true))
            .ok_or_else(|| HttpError::new(StatusCode::NOT_FOUND, format!("there is no participant `{label}`")))
    }

    /// The experimenter's notes on a participant. Blocking.
    pub fn set_notes(&self, label: &str, notes: String) -> Result<ParticipantView, HttpError> {
        if notes.chars().count() > 20_000 {
            return Err(HttpError::new(StatusCode::BAD_REQUEST, "notes are limited to 20000 characters"));
        }
        let study = self.file.id.clone();
        self.with_participant(label, |p, store| {
            p.notes = Some(notes);
            store.put_participant(&Self::participant_row(&study, p))?;
            Ok(())
        })?;
        self.participant_admin(label)
    }

    fn participant_row(study: &str, p: &Participant) -> ParticipantRow {
        ParticipantRow {
            participant: p.label.clone(),
            study: study.to_owned(),
            order_json: serde_json::to_string(&p.order).unwrap_or_default(),
            created_ms: p.created_ms,
            region_scale: p.region_scale,
            notes: p.notes.clone(),
        }
    }

    /// The participant says they finished step `index` (a step the experimenter ends, the
    /// interview, is refused; a form step needs every item answered). Blocking.
    pub fn finish_step(&self, label: &str, index: usize) -> Result<ParticipantView, HttpError> {
        self.with_participant(label, |p, store| {
            Self::check_running(p)?;
            if index != p.current {
                return Err(HttpError::new(
                    StatusCode::CONFLICT,
                    format!("step {index} is not the current step ({})", p.current),
                ));
            }
            let step = &p.steps[index];
            if step.kind == StepKind::Interview {
                return Err(HttpError::new(StatusCode::CONFLICT, "the experimenter ends the interview"));
            }
            if step.kind == StepKind::Form {
                let form = step.reference.clone().unwrap_or_default();
                let answered = store.answers(&p.label)?;
                let missing: Vec<String> = self
                    .file
                    .form(&form)
                    .map(|f| f.items.iter().map(|i| i.id.clone()).collect::<Vec<_>>())
                    .unwrap_or_default()
                    .into_iter()
                    .filter(|item| {
                        !answered.iter().any(|a| a.form == form && a.condition == step.condition && &a.item == item)
                    })
                    .collect();
                if !missing.is_empty() {
                    return Err(HttpError::new(
                        StatusCode::CONFLICT,
                        format!("form `{form}` still lacks answers to {}", missing.join(", ")),
                    ));
                }
            }
            Self::advance_participant(p, store)
        })?;
        self.participant_view(label).ok_or_else(|| HttpError::new(StatusCode::NOT_FOUND, "gone"))
    }

    fn check_running(p: &Participant) -> Result<(), HttpError> {
        match p.status {
            Status::Running => Ok(()),
            Status::Waiting => {
                Err(HttpError::new(StatusCode::CONFLICT, "the experimenter has not started your session yet"))
            }
            Status::Paused => Err(HttpError::new(StatusCode::CONFLICT, "the experimenter has paused your session")),
            Status::Done => Err(HttpError::new(StatusCode::CONFLICT, "you have done every step")),
        }
    }

    /// A participant's answers to the current step's form (item id → value), checked against
    /// the study file; the condition is the step's. Blocking.
    pub fn answer(
        &self,
        label: &str,
        form: &str,
        answers: &serde_json::Map<String, serde_json::Value>,
    ) -> Result<usize, HttpError> {
        let definition = self
            .file
            .form(form)
            .ok_or_else(|| HttpError::new(StatusCode::NOT_FOUND, format!("the study has no form `{form}`")))?;
        self.with_participant(label, |p, store| {
            Self::check_running(p)?;
            let step = &p.steps[p.current];
            if step.kind != StepKind::Form || step.reference.as_deref() != Some(form) {
                return Err(HttpError::new(
                    StatusCode::CONFLICT,
                    format!("form `{form}` is not the current step (step {} is {})", p.current, step.kind.as_str()),
                ));
            }
            if answers.is_empty() {
                return Err(HttpError::new(StatusCode::BAD_REQUEST, "`answers` is empty"));
            }
            let now = crate::record::now_ms();
            let mut rows = Vec::new();
            for (item_id, value) in answers {
                let item = definition.items.iter().find(|i| &i.id == item_id).ok_or_else(|| {
                    HttpError::new(StatusCode::BAD_REQUEST, format!("form `{form}` has no item `{item_id}`"))
                })?;
                let value = item
                    .accept(value)
                    .map_err(|m| HttpError::new(StatusCode::BAD_REQUEST, format!("`{item_id}`: {m}")))?;
                rows.push(AnswerRow {
                    participant: p.label.clone(),
                    form: form.to_owned(),
                    condition: step.condition.clone(),
                    item: item_id.clone(),
                    section: item.section.clone(),
                    value,
                    answered_ms: now,
                });
            }
            store.put_answers(&rows)?;
            Ok(rows.len())
        })
    }

    /// The touch-region size the participant chose (one of the study's sizes). Blocking.
    pub fn choose_region(&self, label: &str, scale: f32) -> Result<(), HttpError> {
        if !self.file.region_sizes.iter().any(|s| (s - scale).abs() < 1e-4) {
            return Err(HttpError::new(
                StatusCode::BAD_REQUEST,
                format!("{scale} is not one of the study's region_sizes {:?}", self.file.region_sizes),
            ));
        }
        let study = self.file.id.clone();
        self.with_participant(label, |p, store| {
            p.region_scale = Some(scale);
            store.put_participant(&Self::participant_row(&study, p))?;
            Ok(())
        })
    }

    /// The participant's page reached stage `stage` (0 = the first) of step `step`, a tutorial or
    /// task they are in: a reload or a restarted server continues there. Blocking.
    pub fn reach_stage(&self, label: &str, step: usize, stage: usize) -> Result<ParticipantView, HttpError> {
        self.with_participant(label, |p, store| {
            if !matches!(p.status, Status::Running | Status::Paused) {
                return Self::check_running(p);
            }
            if step != p.current {
                return Err(HttpError::new(
                    StatusCode::CONFLICT,
                    format!("step {step} is not the current step ({})", p.current),
                ));
            }
            let current = &p.steps[step];
            if !matches!(current.kind, StepKind::Tutorial | StepKind::Task) {
                return Err(HttpError::new(
                    StatusCode::CONFLICT,
                    format!("step {step} is a {} step: it has no stages", current.kind.as_str()),
                ));
            }
            let task = current.reference.clone().unwrap_or_default();
            let count = self.stage_counts.get(&task).copied().unwrap_or(1);
            if stage >= count {
                return Err(HttpError::new(
                    StatusCode::BAD_REQUEST,
                    format!("`{task}` has {count} stage(s): stage {stage} is not one of them (the first is 0)"),
                ));
            }
            store.put_progress(&ProgressRow {
                participant: p.label.clone(),
                step_index: i64::try_from(step).unwrap_or(i64::MAX),
                stage_index: i64::try_from(stage).unwrap_or(i64::MAX),
                updated_ms: crate::record::now_ms(),
            })?;
            p.stage = Some((step, stage));
            Ok(())
        })?;
        self.participant_view(label).ok_or_else(|| HttpError::new(StatusCode::NOT_FOUND, "gone"))
    }

    /// Reads the recording (blocking): the answers of every participant as CSV.
    pub fn answers_csv(&self) -> Result<String, HttpError> {
        let labels: Vec<String> = lock(&self.participants).iter().map(|p| p.label.clone()).collect();
        let mut store = lock(&self.store);
        let mut answers = Vec::new();
        for label in labels {
            answers.extend(store.answers(&label)?);
        }
        Ok(csv::table(ANSWER_COLUMNS, &answers))
    }

    /// Runs `f` on the recording (blocking).
    pub fn with_store<R>(&self, f: impl FnOnce(&mut dyn Store) -> Result<R, StoreError>) -> Result<R, HttpError> {
        Ok(f(lock(&self.store).as_mut())?)
    }
}

impl ParticipantBook for Study {
    /// Looked up by the offered token's SHA-256 (what the recording keeps): a lookup's timing
    /// tells nothing of a token, only of a hash nobody can steer.
    fn check(&self, token: &Secret) -> TokenCheck {
        let tokens = lock(&self.tokens);
        match tokens.get(&token_sha256(token)) {
            None => TokenCheck::Unknown,
            Some(Issued { void: Some(why), .. }) => TokenCheck::Void(why.clone()),
            Some(_) if self.ended() => TokenCheck::Void(VOID_ENDED.to_owned()),
            Some(Issued { label, .. }) => TokenCheck::Valid(label.clone()),
        }
    }
}

/// The columns of `answers.csv`: the `study_answers` table's (`docs/study.md`).
const ANSWER_COLUMNS: &[Column<AnswerRow>] = &[
    Column { name: "participant", field: |a, _| a.participant.clone() },
    Column { name: "form", field: |a, _| a.form.clone() },
    Column { name: "condition", field: |a, _| a.condition.clone().unwrap_or_default() },
    Column { name: "item", field: |a, _| a.item.clone() },
    Column { name: "section", field: |a, _| a.section.clone().unwrap_or_default() },
    Column { name: "value", field: |a, _| a.value.clone() },
    Column { name: "answered_ms", field: |a, _| a.answered_ms.to_string() },
];

/// Percent-encodes what is not unreserved in a URL query value.
fn url_escape(text: &str) -> String {
    text.bytes()
        .map(|b| {
            if b.is_ascii_alphanumeric() || b"-_.~".contains(&b) {
                (b as char).to_string()
            } else {
                format!("%{b:02X}")
            }
        })
        .collect()
}
