//! The embedded backend: one SQLite file in WAL mode with `synchronous = FULL`, so a committed
//! batch survives a killed process and a power loss, and readers (`recordings list`) never block
//! the recorder.

use std::path::Path;

use rusqlite::{Connection, OptionalExtension, params};

use super::rows::{
    AnswerRow, Batch, ClockOffsetRow, EventRow, FrameRow, ModelRow, ParticipantRow, ProgressRow, RunRow, SessionRow,
    SessionSummary, StepRow, TokenRow,
};
use super::schema::{self, Dialect, Migration};
use super::store::{OpenRun, SessionFilter, Store, StoreError};

/// A recording in a SQLite file.
pub struct SqliteStore {
    connection: Connection,
    path: std::path::PathBuf,
}

/// The shared SQL with SQLite's numbered parameters: `$1` is a *name* in SQLite (numbered by
/// first appearance), `?1` is parameter 1.
fn q(sql: &str) -> String {
    sql.replace('$', "?")
}

fn err(e: rusqlite::Error) -> StoreError {
    StoreError::Backend { backend: "sqlite", message: e.to_string() }
}

impl SqliteStore {
    /// Opens (creating if needed) and migrates the file.
    pub fn open(path: &Path) -> Result<Self, StoreError> {
        let at =
            |e: rusqlite::Error| StoreError::Backend { backend: "sqlite", message: format!("{}: {e}", path.display()) };
        let connection = Connection::open(path).map_err(at)?;
        connection.busy_timeout(std::time::Duration::from_secs(5)).map_err(at)?;
        // WAL: readers do not block the writer; FULL: every commit is on disk when it returns.
        let mode: String = connection.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0)).map_err(at)?;
        if !mode.eq_ignore_ascii_case("wal") {
            return Err(StoreError::Backend {
                backend: "sqlite",
                message: format!("{}: cannot use WAL mode (got `{mode}`)", path.display()),
            });
        }
        connection.pragma_update(None, "synchronous", "FULL").map_err(at)?;
        let mut store = Self { connection, path: path.to_owned() };
        super::store::migrate(&mut store)?;
        Ok(store)
    }

    /// Opens the file without migrating it (for tests of the migrations).
    #[cfg(test)]
    pub(crate) fn open_unmigrated(path: &Path) -> Result<Self, StoreError> {
        let connection = Connection::open(path).map_err(err)?;
        Ok(Self { connection, path: path.to_owned() })
    }

    /// Caps the file at `pages` pages (of 4 KiB): writes beyond it fail as on a full disk. For
    /// quotas and for testing what a full disk does.
    pub fn limit_pages(&mut self, pages: u64) -> Result<(), StoreError> {
        let _: i64 =
            self.connection.query_row(&format!("PRAGMA max_page_count = {pages}"), [], |r| r.get(0)).map_err(err)?;
        Ok(())
    }

    fn summary(row: &rusqlite::Row<'_>) -> rusqlite::Result<SessionSummary> {
        Ok(SessionSummary {
            session: SessionRow {
                session_id: row.get(0)?,
                run_id: row.get(1)?,
                participant: row.get(2)?,
                session_label: row.get(3)?,
                client: row.get(4)?,
                model_name: row.get(5)?,
                model_hash: row.get(6)?,
                mode: row.get(7)?,
                started_ms: row.get(8)?,
                condition: row.get(16)?,
            },
            ended_ms: row.get(9)?,
            end_reason: row.get(10)?,
            frames_lost: row.get(11)?,
            events_lost: row.get(12)?,
            frames: row.get(13)?,
            last_frame_ms: row.get(14)?,
            marks: row.get(15)?,
            clock_offset_ms: row.get(17)?,
            clock_uncertainty_ms: row.get(18)?,
        })
    }
}

fn pair(v: Option<[f32; 2]>, i: usize) -> Option<f32> {
    v.map(|p| p[i])
}

fn foot(x: Option<f32>, z: Option<f32>) -> Option<[f32; 2]> {
    x.zip(z).map(|(x, z)| [x, z])
}

/// Reads a frame from a row in [`schema::FRAME_COLUMNS`] order.
fn frame_from(row: &rusqlite::Row<'_>) -> rusqlite::Result<FrameRow> {
    let rotations: Vec<u8> = row.get(24)?;
    Ok(FrameRow {
        session_id: row.get(0)?,
        tick: row.get(1)?,
        server_time_ms: row.get(2)?,
        input_seq: row.get(3)?,
        reused: row.get(4)?,
        client_time_ms: row.get(5)?,
        latency_us: row.get(6)?,
        left: foot(row.get(7)?, row.get(8)?),
        right: foot(row.get(9)?, row.get(10)?),
        turn_rad: row.get(11)?,
        frame_tick: row.get(12)?,
        root_m: [row.get(13)?, row.get(14)?, row.get(15)?],
        avatar_m: [row.get(16)?, row.get(17)?],
        heading_rad: row.get(18)?,
        contacts: [row.get(19)?, row.get(20)?],
        foot_heights_m: [row.get(21)?, row.get(22)?],
        dropped_poses: row.get(23)?,
        rotations: FrameRow::rotations_from_bytes(&rotations),
        stick: foot(row.get(25)?, row.get(26)?),
        lsl_time_s: row.get(27)?,
    })
}

impl Store for SqliteStore {
    fn backend(&self) -> &'static str {
        "sqlite"
    }

    fn schema_version(&mut self) -> Result<i64, StoreError> {
        self.connection.execute(schema::VERSION_TABLE, []).map_err(err)?;
        self.connection.query_row("SELECT COALESCE(MAX(version), 0) FROM schema_version", [], |r| r.get(0)).map_err(err)
    }

    fn apply(&mut self, migration: &Migration) -> Result<(), StoreError> {
        let tx = self.connection.transaction().map_err(err)?;
        for statement in Dialect::Sqlite.statements(migration) {
            tx.execute(&statement, []).map_err(err)?;
        }
        tx.execute(
            "INSERT INTO schema_version (version, applied_ms, description) VALUES (?1, ?2, ?3)",
            params![migration.version, super::now_ms(), migration.description],
        )
        .map_err(err)?;
        tx.commit().map_err(err)
    }

    fn open_runs(&mut self) -> Result<Vec<OpenRun>, StoreError> {
        let mut statement = self.connection.prepare(&q(schema::OPEN_RUNS)).map_err(err)?;
        let rows = statement
            .query_map([], |r| {
                Ok(OpenRun {
                    run_id: r.get(0)?,
                    host: r.get(1)?,
                    pid: r.get(2)?,
                    heartbeat_ms: r.get(3)?,
                    stopped: r.get::<_, Option<i64>>(4)?.is_some(),
                })
            })
            .map_err(err)?;
        rows.collect::<Result<_, _>>().map_err(err)
    }

    fn begin_run(&mut self, run: &RunRow, gone: &[String]) -> Result<u64, StoreError> {
        let tx = self.connection.transaction().map_err(err)?;
        tx.execute(
            &q(schema::INSERT_RUN),
            params![
                run.run_id,
                run.started_ms,
                run.host,
                run.pid,
                run.server_version,
                f64::from(run.smoothing_beta),
                run.config_json
            ],
        )
        .map_err(err)?;
        let mut marked = 0;
        for run_id in gone {
            marked += tx.execute(&q(schema::MARK_INTERRUPTED), params![run_id]).map_err(err)?;
        }
        tx.commit().map_err(err)?;
        Ok(marked as u64)
    }

    fn write(&mut self, batch: &Batch) -> Result<u64, StoreError> {
        let tx = self.connection.transaction().map_err(err)?;
        let mut duplicates = 0;
        for m in &batch.models {
            tx.prepare_cached(&q(schema::INSERT_MODEL))
                .and_then(|mut s| s.execute(params![m.name, m.hash, m.fps, m.max_turn_rad, m.skeleton_json]))
                .map_err(err)?;
        }
        for s in &batch.sessions {
            tx.prepare_cached(&q(schema::INSERT_SESSION))
                .and_then(|mut st| {
                    st.execute(params![
                        s.session_id,
                        s.run_id,
                        s.participant,
                        s.session_label,
                        s.client,
                        s.model_name,
                        s.model_hash,
                        s.mode,
                        s.started_ms,
                        s.condition
                    ])
                })
                .map_err(err)?;
        }
        if !batch.frames.is_empty() {
            let mut insert = tx.prepare_cached(&q(&schema::insert_frame_sql())).map_err(err)?;
            for f in &batch.frames {
                let inserted = insert
                    .execute(params![
                        f.session_id,
                        f.tick,
                        f.server_time_ms,
                        f.input_seq,
                        f.reused,
                        f.client_time_ms,
                        f.latency_us,
                        pair(f.left, 0),
                        pair(f.left, 1),
                        pair(f.right, 0),
                        pair(f.right, 1),
                        f.turn_rad,
                        f.frame_tick,
                        f.root_m[0],
                        f.root_m[1],
                        f.root_m[2],
                        f.avatar_m[0],
                        f.avatar_m[1],
                        f.heading_rad,
                        f.contacts[0],
                        f.contacts[1],
                        f.foot_heights_m[0],
                        f.foot_heights_m[1],
                        f.dropped_poses,
                        f.rotation_bytes(),
                        pair(f.stick, 0),
                        pair(f.stick, 1),
                        f.lsl_time_s,
                    ])
                    .map_err(err)?;
                duplicates += u64::from(inserted == 0);
            }
        }
        for e in &batch.events {
            tx.prepare_cached(&q(schema::INSERT_EVENT))
                .and_then(|mut s| {
                    s.execute(params![
                        e.session_id,
                        e.time_ms,
                        e.kind,
                        e.message,
                        e.seq,
                        e.label,
                        e.data,
                        e.client_time_ms
                    ])
                })
                .map_err(err)?;
        }
        for c in &batch.clocks {
            tx.prepare_cached(&q(schema::INSERT_CLOCK_OFFSET))
                .and_then(|mut s| {
                    s.execute(params![c.session_id, c.server_time_ms, c.offset_ms, c.uncertainty_ms, c.probes])
                })
                .map_err(err)?;
        }
        for l in &batch.lost {
            tx.execute(&q(&q(schema::ADD_LOST)), params![l.session_id, l.frames, l.events]).map_err(err)?;
        }
        for end in &batch.ended {
            tx.execute(&q(&q(schema::END_SESSION)), params![end.session_id, end.ended_ms, end.reason]).map_err(err)?;
        }
        if let Some((run_id, now)) = &batch.heartbeat {
            tx.execute(&q(&q(schema::HEARTBEAT)), params![run_id, now]).map_err(err)?;
        }
        tx.commit().map_err(err)?;
        Ok(duplicates)
    }

    fn stop_run(&mut self, run_id: &str, now_ms: i64) -> Result<(), StoreError> {
        self.connection.execute(&q(&q(schema::STOP_RUN)), params![run_id, now_ms]).map_err(err)?;
        // Fold the WAL into the file so a copied recording.db is complete on its own.
        let _ = self.connection.query_row("PRAGMA wal_checkpoint(TRUNCATE)", [], |_| Ok(()));
        Ok(())
    }

    fn sessions(&mut self, filter: &SessionFilter) -> Result<Vec<SessionSummary>, StoreError> {
        let mut statement = self.connection.prepare(&q(schema::LIST_SESSIONS)).map_err(err)?;
        let rows = statement.query_map(params![filter.participant], Self::summary).map_err(err)?;
        rows.collect::<Result<_, _>>().map_err(err)
    }

    fn frames(&mut self, session_id: &str) -> Result<Vec<FrameRow>, StoreError> {
        let mut statement = self.connection.prepare(&q(&schema::select_frames_sql())).map_err(err)?;
        let rows = statement.query_map(params![session_id], frame_from).map_err(err)?;
        rows.collect::<Result<_, _>>().map_err(err)
    }

    fn events(&mut self, session_id: &str) -> Result<Vec<EventRow>, StoreError> {
        let mut statement = self.connection.prepare(&q(schema::SELECT_EVENTS)).map_err(err)?;
        let rows = statement
            .query_map(params![session_id], |r| {
                Ok(EventRow {
                    session_id: session_id.to_owned(),
                    time_ms: r.get(0)?,
                    kind: r.get(1)?,
                    message: r.get(2)?,
                    seq: r.get(3)?,
                    label: r.get(4)?,
                    data: r.get(5)?,
                    client_time_ms: r.get(6)?,
                })
            })
            .map_err(err)?;
        rows.collect::<Result<_, _>>().map_err(err)
    }

    fn clock_offsets(&mut self, session_id: &str) -> Result<Vec<ClockOffsetRow>, StoreError> {
        let mut statement = self.connection.prepare(&q(schema::SELECT_CLOCK_OFFSETS)).map_err(err)?;
        let rows = statement
            .query_map(params![session_id], |r| {
                Ok(ClockOffsetRow {
                    session_id: r.get(0)?,
                    server_time_ms: r.get(1)?,
                    offset_ms: r.get(2)?,
                    uncertainty_ms: r.get(3)?,
                    probes: r.get(4)?,
                })
            })
            .map_err(err)?;
        rows.collect::<Result<_, _>>().map_err(err)
    }

    fn model(&mut self, name: &str, hash: &str) -> Result<Option<ModelRow>, StoreError> {
        self.connection
            .query_row(&q(&q(schema::SELECT_MODEL)), params![name, hash], |r| {
                Ok(ModelRow {
                    name: r.get(0)?,
                    hash: r.get(1)?,
                    fps: r.get(2)?,
                    max_turn_rad: r.get(3)?,
                    skeleton_json: r.get(4)?,
                })
            })
            .optional()
            .map_err(err)
    }

    fn run(&mut self, run_id: &str) -> Result<Option<(f32, String)>, StoreError> {
        self.connection
            .query_row(&q(&q(schema::SELECT_RUN)), params![run_id], |r| Ok((r.get(1)?, r.get(2)?)))
            .optional()
            .map_err(err)
    }

    fn size_bytes(&mut self) -> Result<u64, StoreError> {
        let wal = self
            .path
            .with_extension(format!("{}-wal", self.path.extension().and_then(|e| e.to_str()).unwrap_or_default()));
        let size = |p: &Path| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
        Ok(size(&self.path) + size(&wal))
    }

    fn put_participant(&mut self, row: &ParticipantRow) -> Result<(), StoreError> {
        self.connection
            .execute(
                &q(schema::UPSERT_PARTICIPANT),
                params![row.participant, row.study, row.order_json, row.created_ms, row.region_scale, row.notes],
            )
            .map_err(err)?;
        Ok(())
    }

    fn participants(&mut self, study: &str) -> Result<Vec<ParticipantRow>, StoreError> {
        let mut statement = self.connection.prepare(&q(schema::SELECT_PARTICIPANTS)).map_err(err)?;
        let rows = statement
            .query_map(params![study], |r| {
                Ok(ParticipantRow {
                    participant: r.get(0)?,
                    study: r.get(1)?,
                    order_json: r.get(2)?,
                    created_ms: r.get(3)?,
                    region_scale: r.get(4)?,
                    notes: r.get(5)?,
                })
            })
            .map_err(err)?;
        rows.collect::<Result<_, _>>().map_err(err)
    }

    fn put_answers(&mut self, rows: &[AnswerRow]) -> Result<(), StoreError> {
        let tx = self.connection.transaction().map_err(err)?;
        for a in rows {
            tx.execute(&q(schema::DELETE_ANSWER), params![a.participant, a.form, a.condition, a.item]).map_err(err)?;
            tx.execute(
                &q(schema::INSERT_ANSWER),
                params![a.participant, a.form, a.condition, a.item, a.section, a.value, a.answered_ms],
            )
            .map_err(err)?;
        }
        tx.commit().map_err(err)
    }

    fn answers(&mut self, participant: &str) -> Result<Vec<AnswerRow>, StoreError> {
        let mut statement = self.connection.prepare(&q(schema::SELECT_ANSWERS)).map_err(err)?;
        let rows = statement
            .query_map(params![participant], |r| {
                Ok(AnswerRow {
                    participant: r.get(0)?,
                    form: r.get(1)?,
                    condition: r.get(2)?,
                    item: r.get(3)?,
                    section: r.get(4)?,
                    value: r.get(5)?,
                    answered_ms: r.get(6)?,
                })
            })
            .map_err(err)?;
        rows.collect::<Result<_, _>>().map_err(err)
    }

    fn put_step(&mut self, row: &StepRow) -> Result<(), StoreError> {
        self.connection
            .execute(
                &q(schema::UPSERT_STEP),
                params![
                    row.participant,
                    row.step_index,
                    row.kind,
                    row.condition,
                    row.reference,
                    row.started_ms,
                    row.ended_ms
                ],
            )
            .map_err(err)?;
        Ok(())
    }

    fn steps(&mut self, participant: &str) -> Result<Vec<StepRow>, StoreError> {
        let mut statement = self.connection.prepare(&q(schema::SELECT_STEPS)).map_err(err)?;
        let rows = statement
            .query_map(params![participant], |r| {
                Ok(StepRow {
                    participant: r.get(0)?,
                    step_index: r.get(1)?,
                    kind: r.get(2)?,
                    condition: r.get(3)?,
                    reference: r.get(4)?,
                    started_ms: r.get(5)?,
                    ended_ms: r.get(6)?,
                })
            })
            .map_err(err)?;
        rows.collect::<Result<_, _>>().map_err(err)
    }

    fn put_token(&mut self, row: &TokenRow) -> Result<(), StoreError> {
        self.connection
            .execute(
                &q(schema::UPSERT_TOKEN),
                params![row.token_sha256, row.study, row.participant, row.issued_ms, row.voided_ms, row.void_reason],
            )
            .map_err(err)?;
        Ok(())
    }

    fn tokens(&mut self, study: &str) -> Result<Vec<TokenRow>, StoreError> {
        let mut statement = self.connection.prepare(&q(schema::SELECT_TOKENS)).map_err(err)?;
        let rows = statement
            .query_map(params![study], |r| {
                Ok(TokenRow {
                    token_sha256: r.get(0)?,
                    study: r.get(1)?,
                    participant: r.get(2)?,
                    issued_ms: r.get(3)?,
                    voided_ms: r.get(4)?,
                    void_reason: r.get(5)?,
                })
            })
            .map_err(err)?;
        rows.collect::<Result<_, _>>().map_err(err)
    }

    fn put_progress(&mut self, row: &ProgressRow) -> Result<(), StoreError> {
        self.connection
            .execute(
                &q(schema::UPSERT_PROGRESS),
                params![row.participant, row.step_index, row.stage_index, row.updated_ms],
            )
            .map_err(err)?;
        Ok(())
    }

    fn progress(&mut self, participant: &str) -> Result<Option<ProgressRow>, StoreError> {
        self.connection
            .query_row(&q(schema::SELECT_PROGRESS), params![participant], |r| {
                Ok(ProgressRow {
                    participant: r.get(0)?,
                    step_index: r.get(1)?,
                    stage_index: r.get(2)?,
                    updated_ms: r.get(3)?,
                })
            })
            .optional()
            .map_err(err)
    }
}
