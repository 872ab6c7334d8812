//! The recording's schema: numbered migrations, written once in SQL that both backends run
//! (`BIGINT`, `REAL` for 32-bit floats, `DOUBLE PRECISION`, `BOOLEAN`, `TEXT`; the two spots
//! where the dialects differ are `{blob}` and `{serial}`). A store applies the migrations it
//! lacks in order, each in its own transaction, and refuses a recording whose version is newer
//! than this code's.

/// The schema version this code writes.
pub const SCHEMA_VERSION: i64 = 7;

/// One step of the schema.
pub struct Migration {
    /// The version it brings the schema to.
    pub version: i64,
    /// What it does.
    pub description: &'static str,
    /// Its statements, separated by `;`.
    pub sql: &'static str,
}

/// Every migration, oldest first.
pub const MIGRATIONS: &[Migration] = &[
    Migration {
        version: 1,
        description: "server runs, models, sessions and frames",
        sql: "
CREATE TABLE runs (
    run_id TEXT PRIMARY KEY,
    started_ms BIGINT NOT NULL,
    heartbeat_ms BIGINT NOT NULL,
    stopped_ms BIGINT,
    host TEXT NOT NULL,
    pid BIGINT NOT NULL,
    server_version TEXT NOT NULL,
    smoothing_beta REAL NOT NULL,
    config_json TEXT NOT NULL
);
CREATE TABLE models (
    name TEXT NOT NULL,
    hash TEXT NOT NULL,
    fps REAL NOT NULL,
    max_turn_rad REAL NOT NULL,
    skeleton_json TEXT NOT NULL,
    PRIMARY KEY (name, hash)
);
CREATE TABLE sessions (
    session_id TEXT PRIMARY KEY,
    run_id TEXT NOT NULL,
    participant TEXT,
    session_label TEXT,
    client TEXT NOT NULL,
    model_name TEXT NOT NULL,
    model_hash TEXT NOT NULL,
    mode TEXT NOT NULL,
    started_ms BIGINT NOT NULL,
    ended_ms BIGINT,
    end_reason TEXT,
    frames_lost BIGINT NOT NULL DEFAULT 0,
    events_lost BIGINT NOT NULL DEFAULT 0
);
CREATE TABLE frames (
    session_id TEXT NOT NULL,
    tick BIGINT NOT NULL,
    server_time_ms BIGINT NOT NULL,
    input_seq BIGINT,
    reused BOOLEAN NOT NULL,
    client_time_ms DOUBLE PRECISION,
    latency_us BIGINT,
    left_x REAL,
    left_z REAL,
    right_x REAL,
    right_z REAL,
    turn_rad REAL,
    frame_tick BIGINT,
    root_x REAL NOT NULL,
    root_y REAL NOT NULL,
    root_z REAL NOT NULL,
    avatar_x REAL NOT NULL,
    avatar_z REAL NOT NULL,
    heading_rad REAL NOT NULL,
    contact_left BOOLEAN NOT NULL,
    contact_right BOOLEAN NOT NULL,
    foot_height_left REAL NOT NULL,
    foot_height_right REAL NOT NULL,
    dropped_poses BIGINT NOT NULL,
    rotations {blob} NOT NULL,
    PRIMARY KEY (session_id, tick)
)",
    },
    Migration {
        version: 2,
        description: "events (notices and client marks); sessions by participant",
        sql: "
CREATE TABLE events (
    event_id {serial},
    session_id TEXT NOT NULL,
    time_ms BIGINT NOT NULL,
    kind TEXT NOT NULL,
    message TEXT,
    seq BIGINT,
    label TEXT,
    data TEXT,
    client_time_ms DOUBLE PRECISION
);
CREATE INDEX events_by_session ON events (session_id, time_ms);
CREATE INDEX sessions_by_participant ON sessions (participant, started_ms)",
    },
    Migration {
        version: 3,
        description: "study conditions: each session's condition, each frame's movement stick",
        sql: "
ALTER TABLE sessions ADD COLUMN condition TEXT NOT NULL DEFAULT 'touchwalker';
ALTER TABLE frames ADD COLUMN stick_x REAL;
ALTER TABLE frames ADD COLUMN stick_y REAL",
    },
    Migration {
        version: 4,
        description: "studies: participants and their order, questionnaire answers, steps",
        sql: "
CREATE TABLE study_participants (
    participant TEXT PRIMARY KEY,
    study TEXT NOT NULL,
    order_json TEXT NOT NULL,
    created_ms BIGINT NOT NULL,
    region_scale REAL,
    notes TEXT
);
CREATE TABLE study_answers (
    participant TEXT NOT NULL,
    form TEXT NOT NULL,
    condition TEXT,
    item TEXT NOT NULL,
    section TEXT,
    value TEXT NOT NULL,
    answered_ms BIGINT NOT NULL
);
CREATE UNIQUE INDEX study_answers_key ON study_answers (participant, form, COALESCE(condition, ''), item);
CREATE TABLE study_steps (
    participant TEXT NOT NULL,
    step_index BIGINT NOT NULL,
    kind TEXT NOT NULL,
    condition TEXT,
    ref TEXT,
    started_ms BIGINT,
    ended_ms BIGINT,
    PRIMARY KEY (participant, step_index)
)",
    },
    Migration {
        version: 5,
        description: "studies: participant tokens (SHA-256 only) and the stage a participant reached",
        sql: "
CREATE TABLE study_tokens (
    token_sha256 TEXT PRIMARY KEY,
    study TEXT NOT NULL,
    participant TEXT NOT NULL,
    issued_ms BIGINT NOT NULL,
    voided_ms BIGINT,
    void_reason TEXT
);
CREATE INDEX study_tokens_by_study ON study_tokens (study, issued_ms);
CREATE TABLE study_progress (
    participant TEXT PRIMARY KEY,
    step_index BIGINT NOT NULL,
    stage_index BIGINT NOT NULL,
    updated_ms BIGINT NOT NULL
)",
    },
    Migration {
        version: 6,
        description: "one clock with the lab: each frame's reading of LSL's clock (docs/lsl.md)",
        sql: "ALTER TABLE frames ADD COLUMN lsl_time_s DOUBLE PRECISION",
    },
    Migration {
        version: 7,
        description: "one clock with the tablets: each session's clock offset estimates (docs/protocol.md)",
        sql: "
CREATE TABLE clock_offsets (
    session_id TEXT NOT NULL,
    server_time_ms DOUBLE PRECISION NOT NULL,
    offset_ms DOUBLE PRECISION NOT NULL,
    uncertainty_ms DOUBLE PRECISION NOT NULL,
    probes BIGINT NOT NULL
);
CREATE INDEX clock_offsets_by_session ON clock_offsets (session_id, server_time_ms)",
    },
];

/// The SQL dialect of a backend.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dialect {
    /// SQLite.
    Sqlite,
    /// PostgreSQL.
    Postgres,
}

impl Dialect {
    /// `sql` with the dialect's spellings filled in.
    pub fn render(self, sql: &str) -> String {
        let (blob, serial) = match self {
            Self::Sqlite => ("BLOB", "INTEGER PRIMARY KEY"),
            Self::Postgres => ("BYTEA", "BIGSERIAL PRIMARY KEY"),
        };
        sql.replace("{blob}", blob).replace("{serial}", serial)
    }

    /// The statements of a migration, rendered.
    pub fn statements(self, migration: &Migration) -> Vec<String> {
        self.render(migration.sql).split(';').map(str::trim).filter(|s| !s.is_empty()).map(String::from).collect()
    }
}

/// The table that says which migrations a recording has.
pub const VERSION_TABLE: &str = "CREATE TABLE IF NOT EXISTS schema_version (version BIGINT PRIMARY KEY, applied_ms BIGINT NOT NULL, description TEXT NOT NULL)";

/// Frame columns in insert order (the rows' [`super::rows::FrameRow`] fields).
pub const FRAME_COLUMNS: &[&str] = &[
    "session_id",
    "tick",
    "server_time_ms",
    "input_seq",
    "reused",
    "client_time_ms",
    "latency_us",
    "left_x",
    "left_z",
    "right_x",
    "right_z",
    "turn_rad",
    "frame_tick",
    "root_x",
    "root_y",
    "root_z",
    "avatar_x",
    "avatar_z",
    "heading_rad",
    "contact_left",
    "contact_right",
    "foot_height_left",
    "foot_height_right",
    "dropped_poses",
    "rotations",
    "stick_x",
    "stick_y",
    "lsl_time_s",
];

/// `INSERT INTO frames (...) VALUES ($1, ...)`, skipping a (session, tick) already recorded (a
/// tick two servers both stepped, a reused file): the row is counted, the batch goes on.
pub fn insert_frame_sql() -> String {
    let params: Vec<String> = (1..=FRAME_COLUMNS.len()).map(|i| format!("${i}")).collect();
    format!(
        "INSERT INTO frames ({}) VALUES ({}) ON CONFLICT (session_id, tick) DO NOTHING",
        FRAME_COLUMNS.join(", "),
        params.join(", ")
    )
}

/// `SELECT ... FROM frames WHERE session_id = $1 ORDER BY tick`.
pub fn select_frames_sql() -> String {
    format!("SELECT {} FROM frames WHERE session_id = $1 ORDER BY tick", FRAME_COLUMNS.join(", "))
}

/// Inserts a session. A second start of the same id (a session another server resumed from its
/// saved state, docs/deploy.md) keeps the row and moves it to the new run, so a restart of the
/// first server does not mark it interrupted; a row that restart marked interrupted before the
/// resume was written is open again (the session was not cut: it went on elsewhere).
pub const INSERT_SESSION: &str = "INSERT INTO sessions (session_id, run_id, participant, session_label, client, \
     model_name, model_hash, mode, started_ms, condition) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10) \
     ON CONFLICT (session_id) DO UPDATE SET run_id = excluded.run_id, ended_ms = NULL, end_reason = NULL \
     WHERE sessions.ended_ms IS NULL OR sessions.end_reason = 'interrupted'";
/// Inserts a model description (known ones are kept).
pub const INSERT_MODEL: &str = "INSERT INTO models (name, hash, fps, max_turn_rad, skeleton_json) VALUES ($1, $2, $3, $4, $5) \
     ON CONFLICT (name, hash) DO NOTHING";
/// Inserts a run.
pub const INSERT_RUN: &str = "INSERT INTO runs (run_id, started_ms, heartbeat_ms, host, pid, server_version, \
     smoothing_beta, config_json) VALUES ($1, $2, $2, $3, $4, $5, $6, $7)";
/// A run is alive.
pub const HEARTBEAT: &str = "UPDATE runs SET heartbeat_ms = $2 WHERE run_id = $1";
/// A run stopped cleanly.
pub const STOP_RUN: &str = "UPDATE runs SET heartbeat_ms = $2, stopped_ms = $2 WHERE run_id = $1";
/// Ends a session (once).
pub const END_SESSION: &str =
    "UPDATE sessions SET ended_ms = $2, end_reason = $3 WHERE session_id = $1 AND ended_ms IS NULL";
/// Adds losses to a session.
pub const ADD_LOST: &str =
    "UPDATE sessions SET frames_lost = frames_lost + $2, events_lost = events_lost + $3 WHERE session_id = $1";
/// Inserts an event.
pub const INSERT_EVENT: &str = "INSERT INTO events (session_id, time_ms, kind, message, seq, label, data, client_time_ms) \
     VALUES ($1, $2, $3, $4, $5, $6, $7, $8)";
/// Runs that have sessions without an end: `run_id, host, pid, heartbeat_ms, stopped_ms`.
pub const OPEN_RUNS: &str = "SELECT r.run_id, r.host, r.pid, r.heartbeat_ms, r.stopped_ms FROM runs r \
     WHERE r.run_id IN (SELECT s.run_id FROM sessions s WHERE s.ended_ms IS NULL)";
/// Marks the open sessions of run `$1` (which is gone) as interrupted, ended at their last
/// recorded frame.
pub const MARK_INTERRUPTED: &str = "UPDATE sessions SET end_reason = 'interrupted', ended_ms = COALESCE(\
     (SELECT MAX(f.server_time_ms) FROM frames f WHERE f.session_id = sessions.session_id), started_ms) \
     WHERE ended_ms IS NULL AND run_id = $1";
/// Sessions with their frame counts and durations, newest first; `$1` a participant or NULL.
pub const LIST_SESSIONS: &str = "SELECT s.session_id, s.run_id, s.participant, s.session_label, s.client, \
     s.model_name, s.model_hash, s.mode, s.started_ms, s.ended_ms, s.end_reason, s.frames_lost, s.events_lost, \
     (SELECT COUNT(*) FROM frames f WHERE f.session_id = s.session_id), \
     (SELECT MAX(f.server_time_ms) FROM frames f WHERE f.session_id = s.session_id), \
     (SELECT COUNT(*) FROM events e WHERE e.session_id = s.session_id AND e.kind = 'mark'), s.condition, \
     (SELECT c.offset_ms FROM clock_offsets c WHERE c.session_id = s.session_id \
      ORDER BY c.uncertainty_ms, c.server_time_ms LIMIT 1), \
     (SELECT MIN(c.uncertainty_ms) FROM clock_offsets c WHERE c.session_id = s.session_id) \
     FROM sessions s WHERE (CAST($1 AS TEXT) IS NULL OR s.participant = $1) ORDER BY s.started_ms DESC, s.session_id";
/// Inserts a clock offset estimate.
pub const INSERT_CLOCK_OFFSET: &str = "INSERT INTO clock_offsets (session_id, server_time_ms, offset_ms, \
     uncertainty_ms, probes) VALUES ($1, $2, $3, $4, $5)";
/// A session's clock offset estimates in time order.
pub const SELECT_CLOCK_OFFSETS: &str = "SELECT session_id, server_time_ms, offset_ms, uncertainty_ms, probes \
     FROM clock_offsets WHERE session_id = $1 ORDER BY server_time_ms";
/// The events of a session in order.
pub const SELECT_EVENTS: &str = "SELECT time_ms, kind, message, seq, label, data, client_time_ms FROM events \
     WHERE session_id = $1 ORDER BY time_ms, event_id";
/// A model's description.
pub const SELECT_MODEL: &str =
    "SELECT name, hash, fps, max_turn_rad, skeleton_json FROM models WHERE name = $1 AND hash = $2";
/// A run's settings.
pub const SELECT_RUN: &str = "SELECT run_id, smoothing_beta, config_json FROM runs WHERE run_id = $1";

/// Inserts or replaces a study participant (`notes` and `region_scale` included).
pub const UPSERT_PARTICIPANT: &str = "INSERT INTO study_participants (participant, study, order_json, created_ms, \
     region_scale, notes) VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (participant) DO UPDATE SET \
     study = excluded.study, order_json = excluded.order_json, region_scale = excluded.region_scale, \
     notes = excluded.notes";
/// A study's participants in creation order.
pub const SELECT_PARTICIPANTS: &str = "SELECT participant, study, order_json, created_ms, region_scale, notes \
     FROM study_participants WHERE study = $1 ORDER BY created_ms, participant";
/// Removes an answer before it is written again (the key holds a nullable condition).
pub const DELETE_ANSWER: &str = "DELETE FROM study_answers WHERE participant = $1 AND form = $2 \
     AND COALESCE(condition, '') = COALESCE(CAST($3 AS TEXT), '') AND item = $4";
/// Inserts an answer.
pub const INSERT_ANSWER: &str = "INSERT INTO study_answers (participant, form, condition, item, section, value, \
     answered_ms) VALUES ($1, $2, $3, $4, $5, $6, $7)";
/// A participant's answers in the order given.
pub const SELECT_ANSWERS: &str = "SELECT participant, form, condition, item, section, value, answered_ms \
     FROM study_answers WHERE participant = $1 ORDER BY answered_ms, form, item";
/// Inserts or replaces a participant's step.
pub const UPSERT_STEP: &str = "INSERT INTO study_steps (participant, step_index, kind, condition, ref, started_ms, \
     ended_ms) VALUES ($1, $2, $3, $4, $5, $6, $7) ON CONFLICT (participant, step_index) DO UPDATE SET \
     kind = excluded.kind, condition = excluded.condition, ref = excluded.ref, started_ms = excluded.started_ms, \
     ended_ms = excluded.ended_ms";
/// A participant's steps in order.
pub const SELECT_STEPS: &str = "SELECT participant, step_index, kind, condition, ref, started_ms, ended_ms \
     FROM study_steps WHERE participant = $1 ORDER BY step_index";
/// Inserts a participant token's hash, or marks it void (a hash is never changed otherwise).
pub const UPSERT_TOKEN: &str = "INSERT INTO study_tokens (token_sha256, study, participant, issued_ms, voided_ms, \
     void_reason) VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (token_sha256) DO UPDATE SET \
     voided_ms = excluded.voided_ms, void_reason = excluded.void_reason";
/// A study's token hashes, oldest first.
pub const SELECT_TOKENS: &str = "SELECT token_sha256, study, participant, issued_ms, voided_ms, void_reason \
     FROM study_tokens WHERE study = $1 ORDER BY issued_ms, token_sha256";
/// Inserts or replaces the stage a participant reached in their current step.
pub const UPSERT_PROGRESS: &str = "INSERT INTO study_progress (participant, step_index, stage_index, updated_ms) \
     VALUES ($1, $2, $3, $4) ON CONFLICT (participant) DO UPDATE SET step_index = excluded.step_index, \
     stage_index = excluded.stage_index, updated_ms = excluded.updated_ms";
/// The stage a participant reached.
pub const SELECT_PROGRESS: &str =
    "SELECT participant, step_index, stage_index, updated_ms FROM study_progress WHERE participant = $1";
