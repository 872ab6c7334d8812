//! The one storage trait both backends implement, and the choice between them from a target
//! string (a file path or a `postgres://` URL).

use std::path::PathBuf;

use super::rows::{
    AnswerRow, Batch, ClockOffsetRow, EventRow, FrameRow, ModelRow, ParticipantRow, ProgressRow, RunRow,
    SessionSummary, StepRow, TokenRow,
};
use super::schema::{MIGRATIONS, Migration, SCHEMA_VERSION};

/// A storage failure, with the backend's message.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database said no (full disk, read-only file, lost connection, bad SQL).
    #[error("{backend}: {message}")]
    Backend {
        /// `sqlite` or `postgres`.
        backend: &'static str,
        /// Its message.
        message: String,
    },
    /// The recording's schema is newer than this code's.
    #[error(
        "the recording has schema version {found}, newer than this server's {SCHEMA_VERSION}; use a newer touchwalker-server"
    )]
    TooNew {
        /// Its version.
        found: i64,
    },
    /// A row that does not make sense.
    #[error("bad recording: {0}")]
    Corrupt(String),
}

/// Where recordings are stored.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Target {
    /// A SQLite file.
    Sqlite(PathBuf),
    /// A PostgreSQL database (`postgres://` or `postgresql://` URL, or `host=... dbname=...`).
    Postgres(String),
}

impl Target {
    /// The target a `--record`/`--db` value names.
    pub fn parse(value: &str) -> Self {
        if value.starts_with("postgres://") || value.starts_with("postgresql://") {
            Self::Postgres(value.to_owned())
        } else {
            Self::Sqlite(PathBuf::from(value))
        }
    }

    /// For logs: the file, or the URL without its password.
    pub fn describe(&self) -> String {
        match self {
            Self::Sqlite(path) => path.display().to_string(),
            Self::Postgres(url) => redact(url),
        }
    }

    /// Opens the store, creating and migrating it as needed.
    pub fn open(&self) -> Result<Box<dyn Store>, StoreError> {
        Ok(match self {
            Self::Sqlite(path) => Box::new(super::sqlite::SqliteStore::open(path)?),
            Self::Postgres(url) => Box::new(super::postgres::PostgresStore::open(url)?),
        })
    }
}

/// `postgres://user:secret@host/db` → `postgres://user:***@host/db`.
pub fn redact(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_owned();
    };
    match rest.split_once('@') {
        Some((userinfo, host)) if userinfo.contains(':') => {
            let user = userinfo.split(':').next().unwrap_or_default();
            format!("{scheme}://{user}:***@{host}")
        }
        _ => url.to_owned(),
    }
}

/// A run with sessions that have no end.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OpenRun {
    /// Its id.
    pub run_id: String,
    /// Its host.
    pub host: String,
    /// Its process id.
    pub pid: i64,
    /// Its last heartbeat (ms since the Unix epoch).
    pub heartbeat_ms: i64,
    /// Whether it stopped cleanly.
    pub stopped: bool,
}

impl OpenRun {
    /// Whether the run is gone: stopped, silent since before `stale_before_ms`, or a process of
    /// this host that no longer exists.
    pub fn is_gone(&self, stale_before_ms: i64, host: &str) -> bool {
        let dead_here = self.host == host
            && self.pid != i64::from(std::process::id())
            && !std::path::Path::new(&format!("/proc/{}", self.pid)).exists();
        self.stopped || self.heartbeat_ms < stale_before_ms || dead_here
    }
}

/// Filters for listing sessions.
#[derive(Clone, Debug, Default)]
pub struct SessionFilter {
    /// Only this participant's.
    pub participant: Option<String>,
}

/// A recording store. Writing happens on the recorder's thread only; the readers are the
/// `recordings` and `replay` tools.
pub trait Store: Send {
    /// `sqlite` or `postgres`.
    fn backend(&self) -> &'static str;

    /// The schema version the store has.
    fn schema_version(&mut self) -> Result<i64, StoreError>;

    /// Applies `migration` (one transaction, recorded in `schema_version`).
    fn apply(&mut self, migration: &Migration) -> Result<(), StoreError>;

    /// Runs that have sessions without an end.
    fn open_runs(&mut self) -> Result<Vec<OpenRun>, StoreError>;

    /// Registers a run and marks the open sessions of the `gone` runs as interrupted; returns
    /// how many it marked.
    fn begin_run(&mut self, run: &RunRow, gone: &[String]) -> Result<u64, StoreError>;

    /// Writes a batch in one transaction (all or nothing); a frame whose (session, tick) the
    /// recording already holds is skipped, never failing the batch. Returns the frames skipped.
    fn write(&mut self, batch: &Batch) -> Result<u64, StoreError>;

    /// A run ended cleanly.
    fn stop_run(&mut self, run_id: &str, now_ms: i64) -> Result<(), StoreError>;

    /// Sessions, newest first.
    fn sessions(&mut self, filter: &SessionFilter) -> Result<Vec<SessionSummary>, StoreError>;

    /// A session's frames in tick order.
    fn frames(&mut self, session_id: &str) -> Result<Vec<FrameRow>, StoreError>;

    /// A session's events in time order.
    fn events(&mut self, session_id: &str) -> Result<Vec<EventRow>, StoreError>;

    /// A session's clock offset estimates in time order (`docs/protocol.md`, clock probes).
    fn clock_offsets(&mut self, session_id: &str) -> Result<Vec<ClockOffsetRow>, StoreError>;

    /// A model's description.
    fn model(&mut self, name: &str, hash: &str) -> Result<Option<ModelRow>, StoreError>;

    /// A run's pose smoothing weight and settings (JSON).
    fn run(&mut self, run_id: &str) -> Result<Option<(f32, String)>, StoreError>;

    /// Bytes the store takes (file size; the database's tables for PostgreSQL).
    fn size_bytes(&mut self) -> Result<u64, StoreError>;

    /// Writes a study participant (a new one, or its changed notes or region size).
    fn put_participant(&mut self, row: &ParticipantRow) -> Result<(), StoreError>;

    /// A study's participants in creation order.
    fn participants(&mut self, study: &str) -> Result<Vec<ParticipantRow>, StoreError>;

    /// Writes answers in one transaction; an answer given again replaces the earlier one.
    fn put_answers(&mut self, rows: &[AnswerRow]) -> Result<(), StoreError>;

    /// A participant's answers.
    fn answers(&mut self, participant: &str) -> Result<Vec<AnswerRow>, StoreError>;

    /// Writes a participant's step (its start, then its end).
    fn put_step(&mut self, row: &StepRow) -> Result<(), StoreError>;

    /// A participant's steps in order.
    fn steps(&mut self, participant: &str) -> Result<Vec<StepRow>, StoreError>;

    /// Writes a participant token's hash (a new one, or the same one made void).
    fn put_token(&mut self, row: &TokenRow) -> Result<(), StoreError>;

    /// A study's token hashes, oldest first.
    fn tokens(&mut self, study: &str) -> Result<Vec<TokenRow>, StoreError>;

    /// Writes the stage a participant reached (replacing the one before).
    fn put_progress(&mut self, row: &ProgressRow) -> Result<(), StoreError>;

    /// The stage a participant reached, if any was written.
    fn progress(&mut self, participant: &str) -> Result<Option<ProgressRow>, StoreError>;
}

/// Brings a store to this code's schema version (or refuses a newer one).
pub fn migrate(store: &mut dyn Store) -> Result<(), StoreError> {
    migrate_to(store, SCHEMA_VERSION)
}

/// Brings a store to `version` (for tests of the migrations themselves).
pub fn migrate_to(store: &mut dyn Store, version: i64) -> Result<(), StoreError> {
    let found = store.schema_version()?;
    if found > SCHEMA_VERSION {
        return Err(StoreError::TooNew { found });
    }
    for migration in MIGRATIONS.iter().filter(|m| m.version > found && m.version <= version) {
        store.apply(migration)?;
    }
    Ok(())
}

/// One session by id (or an error naming it and the file).
pub fn find_session(store: &mut dyn Store, session_id: &str) -> Result<SessionSummary, StoreError> {
    store
        .sessions(&SessionFilter::default())?
        .into_iter()
        .find(|s| s.session.session_id == session_id)
        .ok_or_else(|| StoreError::Corrupt(format!("no session `{session_id}` in this recording")))
}

#[cfg(test)]
mod tests {
    use super::super::rows::{EndRow, SessionRow};
    use super::super::sqlite::SqliteStore;
    use super::*;

    fn temp(name: &str) -> PathBuf {
        let path = std::env::temp_dir().join(format!("touchwalker-store-{name}-{}.db", std::process::id()));
        for suffix in ["", "-wal", "-shm"] {
            let _ = std::fs::remove_file(format!("{}{suffix}", path.display()));
        }
        path
    }

    #[test]
    fn an_older_recording_is_migrated_keeping_its_sessions_and_a_newer_one_is_refused() {
        let path = temp("migrate");
        {
            // A recording made by a version-1 server.
            let connection = rusqlite::Connection::open(&path).unwrap();
            drop(connection);
            let mut store = SqliteStore::open_unmigrated(&path).unwrap();
            migrate_to(&mut store, 1).unwrap();
            assert_eq!(store.schema_version().unwrap(), 1);
            let session = SessionRow {
                session_id: "0123456789abcdef".into(),
                run_id: "r".into(),
                participant: Some("P01".into()),
                session_label: None,
                client: "old".into(),
                model_name: "m.onnx".into(),
                model_hash: "h".into(),
                mode: "lockstep".into(),
                started_ms: 5,
                condition: "touchwalker".into(),
            };
            let connection = rusqlite::Connection::open(&path).unwrap();
            connection
                .execute(
                    "INSERT INTO sessions (session_id, run_id, participant, client, model_name, model_hash, mode, started_ms) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
                    rusqlite::params![session.session_id, session.run_id, session.participant, session.client, session.model_name, session.model_hash, session.mode, session.started_ms],
                )
                .unwrap();
        }
        let mut store = Target::Sqlite(path.clone()).open().unwrap();
        assert_eq!(store.schema_version().unwrap(), SCHEMA_VERSION);
        let sessions = store.sessions(&SessionFilter { participant: Some("P01".into()) }).unwrap();
        assert_eq!(sessions.len(), 1, "the old session survives the migration");
        assert_eq!(sessions[0].marks, 0, "and the new events table answers for it");
        drop(store);
        let connection = rusqlite::Connection::open(&path).unwrap();
        connection.execute("INSERT INTO schema_version VALUES (99, 0, 'from the future')", []).unwrap();
        let err = Target::Sqlite(path).open().err().expect("refused");
        assert!(err.to_string().contains("99") && err.to_string().contains("newer"), "{err}");
    }

    #[test]
    fn a_session_resumed_after_its_dead_server_restarted_is_open_again_and_a_finished_one_stays_ended() {
        let path = temp("reopen");
        let mut store = Target::Sqlite(path.clone()).open().unwrap();
        let run = |run_id: &str| RunRow {
            run_id: run_id.into(),
            started_ms: 1,
            host: "here".into(),
            pid: 1,
            server_version: "test".into(),
            smoothing_beta: 0.7,
            config_json: "{}".into(),
        };
        let session = |id: &str, run_id: &str| SessionRow {
            session_id: id.into(),
            run_id: run_id.into(),
            participant: None,
            session_label: None,
            client: "bot".into(),
            model_name: "m.onnx".into(),
            model_hash: "h".into(),
            mode: "realtime".into(),
            started_ms: 5,
            condition: "touchwalker".into(),
        };
        let write = |store: &mut Box<dyn Store>, sessions: Vec<SessionRow>, ended: Vec<EndRow>| {
            store.write(&Batch { sessions, ended, ..Batch::default() }).unwrap();
        };
        let end_of = |store: &mut Box<dyn Store>, id: &str| {
            let all = store.sessions(&SessionFilter::default()).unwrap();
            let found = all.into_iter().find(|s| s.session.session_id == id).unwrap();
            (found.session.run_id, found.end_reason)
        };
        store.begin_run(&run("dead"), &[]).unwrap();
        write(&mut store, vec![session("moving", "dead"), session("done", "dead")], Vec::new());
        write(&mut store, Vec::new(), vec![EndRow { session_id: "done".into(), ended_ms: 9, reason: "bye".into() }]);
        // The dead server restarts before the session's new server has written its resume.
        assert_eq!(store.begin_run(&run("restarted"), &["dead".into()]).unwrap(), 1);
        assert_eq!(end_of(&mut store, "moving"), ("dead".into(), Some("interrupted".into())));
        write(&mut store, vec![session("moving", "elsewhere"), session("done", "elsewhere")], Vec::new());
        assert_eq!(end_of(&mut store, "moving"), ("elsewhere".into(), None), "open again, on its new run");
        assert_eq!(end_of(&mut store, "done"), ("dead".into(), Some("bye".into())), "a finished session stays so");
        write(&mut store, Vec::new(), vec![EndRow { session_id: "moving".into(), ended_ms: 20, reason: "bye".into() }]);
        assert_eq!(end_of(&mut store, "moving"), ("elsewhere".into(), Some("bye".into())));
    }

    #[test]
    fn a_run_is_gone_when_stopped_silent_or_its_process_on_this_host_is_gone() {
        let run = |host: &str, pid: i64, heartbeat_ms: i64, stopped: bool| OpenRun {
            run_id: "r".into(),
            host: host.into(),
            pid,
            heartbeat_ms,
            stopped,
        };
        let me = i64::from(std::process::id());
        assert!(!run("here", me, 1_000, false).is_gone(500, "here"), "alive: this very process, heartbeating");
        assert!(run("here", me, 1_000, true).is_gone(500, "here"), "stopped");
        assert!(run("there", me, 400, false).is_gone(500, "here"), "silent for too long");
        assert!(!run("there", i64::from(u32::MAX), 1_000, false).is_gone(500, "here"), "another host's live run");
        assert!(run("here", i64::from(u32::MAX), 1_000, false).is_gone(500, "here"), "no such process here");
    }
}
