//! The central backend: the same schema in a PostgreSQL database (`--record postgres://...`),
//! for labs that keep every server's recordings in one place. Frames go in with binary `COPY`
//! (one round trip per batch); migrations take an advisory lock so servers starting together
//! apply each one once.
//!
//! The client is the synchronous `postgres` crate: it runs its own small runtime, so every call
//! here must come from a plain thread (the recorder's, a tool's, or `spawn_blocking`).

use postgres::binary_copy::BinaryCopyInWriter;
use postgres::types::{ToSql, Type};
use postgres::{Client, NoTls, Row};

use super::rows::{
    AnswerRow, Batch, ClockOffsetRow, EventRow, FrameRow, ModelRow, ParticipantRow, ProgressRow, RunRow, SessionRow,
    SessionSummary, StepRow, TokenRow,
};
use super::schema::{self, Dialect, FRAME_COLUMNS, Migration};
use super::store::{OpenRun, SessionFilter, Store, StoreError};

/// The advisory lock migrations hold.
const MIGRATION_LOCK: i64 = 0x7475_6368_7761_6c6b;

/// A recording in a PostgreSQL database.
pub struct PostgresStore {
    client: Client,
    url: String,
    /// Whether this connection has its staging table for frames (a temporary table: made again
    /// after a reconnect).
    staging: bool,
}

/// Frames are copied into this per-connection table, then moved into `frames` skipping the
/// (session, tick) pairs already there (`COPY` itself cannot skip a conflict).
const CREATE_STAGING: &str = "CREATE TEMPORARY TABLE IF NOT EXISTS frames_incoming \
     (LIKE frames INCLUDING DEFAULTS) ON COMMIT DELETE ROWS";

fn err(e: postgres::Error) -> StoreError {
    // The server's own message (e.g. "could not extend file: No space left on device").
    let message = e.as_db_error().map_or_else(|| e.to_string(), |db| format!("{}: {}", db.code().code(), db.message()));
    StoreError::Backend { backend: "postgres", message }
}

impl PostgresStore {
    /// Connects and migrates.
    pub fn open(url: &str) -> Result<Self, StoreError> {
        let client = Client::connect(url, NoTls).map_err(err)?;
        let mut store = Self { client, url: url.to_owned(), staging: false };
        super::store::migrate(&mut store)?;
        Ok(store)
    }

    /// Runs one statement (for tests and tools).
    pub fn execute(&mut self, sql: &str) -> Result<(), StoreError> {
        self.client.batch_execute(sql).map_err(err)
    }
}

fn summary(row: &Row) -> SessionSummary {
    SessionSummary {
        session: SessionRow {
            session_id: row.get(0),
            run_id: row.get(1),
            participant: row.get(2),
            session_label: row.get(3),
            client: row.get(4),
            model_name: row.get(5),
            model_hash: row.get(6),
            mode: row.get(7),
            started_ms: row.get(8),
            condition: row.get(16),
        },
        ended_ms: row.get(9),
        end_reason: row.get(10),
        frames_lost: row.get(11),
        events_lost: row.get(12),
        frames: row.get(13),
        last_frame_ms: row.get(14),
        marks: row.get(15),
        clock_offset_ms: row.get(17),
        clock_uncertainty_ms: row.get(18),
    }
}

fn foot(x: Option<f32>, z: Option<f32>) -> Option<[f32; 2]> {
    x.zip(z).map(|(x, z)| [x, z])
}

fn frame_from(row: &Row) -> FrameRow {
    let rotations: Vec<u8> = row.get(24);
    FrameRow {
        session_id: row.get(0),
        tick: row.get(1),
        server_time_ms: row.get(2),
        input_seq: row.get(3),
        reused: row.get(4),
        client_time_ms: row.get(5),
        latency_us: row.get(6),
        left: foot(row.get(7), row.get(8)),
        right: foot(row.get(9), row.get(10)),
        turn_rad: row.get(11),
        frame_tick: row.get(12),
        root_m: [row.get(13), row.get(14), row.get(15)],
        avatar_m: [row.get(16), row.get(17)],
        heading_rad: row.get(18),
        contacts: [row.get(19), row.get(20)],
        foot_heights_m: [row.get(21), row.get(22)],
        dropped_poses: row.get(23),
        rotations: FrameRow::rotations_from_bytes(&rotations),
        stick: foot(row.get(25), row.get(26)),
        lsl_time_s: row.get(27),
    }
}

/// Column types in [`FRAME_COLUMNS`] order, for binary COPY.
const FRAME_TYPES: [Type; 28] = [
    Type::TEXT,
    Type::INT8,
    Type::INT8,
    Type::INT8,
    Type::BOOL,
    Type::FLOAT8,
    Type::INT8,
    Type::FLOAT4,
    Type::FLOAT4,
    Type::FLOAT4,
    Type::FLOAT4,
    Type::FLOAT4,
    Type::INT8,
    Type::FLOAT4,
    Type::FLOAT4,
    Type::FLOAT4,
    Type::FLOAT4,
    Type::FLOAT4,
    Type::FLOAT4,
    Type::BOOL,
    Type::BOOL,
    Type::FLOAT4,
    Type::FLOAT4,
    Type::INT8,
    Type::BYTEA,
    Type::FLOAT4,
    Type::FLOAT4,
    Type::FLOAT8,
];

impl Store for PostgresStore {
    fn backend(&self) -> &'static str {
        "postgres"
    }

    fn schema_version(&mut self) -> Result<i64, StoreError> {
        // Under the migration lock: servers starting together would race to create the table
        // (PostgreSQL's `IF NOT EXISTS` does not guard concurrent creators).
        let mut tx = self.client.transaction().map_err(err)?;
        tx.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK]).map_err(err)?;
        tx.batch_execute(schema::VERSION_TABLE).map_err(err)?;
        let row = tx.query_one("SELECT COALESCE(MAX(version), 0) FROM schema_version", &[]).map_err(err)?;
        tx.commit().map_err(err)?;
        Ok(row.get(0))
    }

    fn apply(&mut self, migration: &Migration) -> Result<(), StoreError> {
        let mut tx = self.client.transaction().map_err(err)?;
        tx.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK]).map_err(err)?;
        let done =
            tx.query_opt("SELECT 1 FROM schema_version WHERE version = $1", &[&migration.version]).map_err(err)?;
        if done.is_none() {
            for statement in Dialect::Postgres.statements(migration) {
                tx.batch_execute(&statement).map_err(err)?;
            }
            tx.execute(
                "INSERT INTO schema_version (version, applied_ms, description) VALUES ($1, $2, $3)",
                &[&migration.version, &super::now_ms(), &migration.description],
            )
            .map_err(err)?;
        }
        tx.commit().map_err(err)
    }

    fn open_runs(&mut self) -> Result<Vec<OpenRun>, StoreError> {
        let rows = self.client.query(schema::OPEN_RUNS, &[]).map_err(err)?;
        Ok(rows
            .iter()
            .map(|r| OpenRun {
                run_id: r.get(0),
                host: r.get(1),
                pid: r.get(2),
                heartbeat_ms: r.get(3),
                stopped: r.get::<_, Option<i64>>(4).is_some(),
            })
            .collect())
    }

    fn begin_run(&mut self, run: &RunRow, gone: &[String]) -> Result<u64, StoreError> {
        let mut tx = self.client.transaction().map_err(err)?;
        tx.execute(
            schema::INSERT_RUN,
            &[
                &run.run_id,
                &run.started_ms,
                &run.host,
                &run.pid,
                &run.server_version,
                &run.smoothing_beta,
                &run.config_json,
            ],
        )
        .map_err(err)?;
        let mut marked = 0;
        for run_id in gone {
            marked += tx.execute(schema::MARK_INTERRUPTED, &[run_id]).map_err(err)?;
        }
        tx.commit().map_err(err)?;
        Ok(marked)
    }

    fn write(&mut self, batch: &Batch) -> Result<u64, StoreError> {
        if self.client.is_closed() {
            // The server restarted or the network dropped: connect again (the batch that failed
            // was counted lost; this one may make it).
            self.client = Client::connect(&self.url, NoTls).map_err(err)?;
            self.staging = false;
        }
        if !self.staging && !batch.frames.is_empty() {
            self.client.batch_execute(CREATE_STAGING).map_err(err)?;
            self.staging = true;
        }
        let mut duplicates = 0;
        let mut tx = self.client.transaction().map_err(err)?;
        for m in &batch.models {
            tx.execute(schema::INSERT_MODEL, &[&m.name, &m.hash, &m.fps, &m.max_turn_rad, &m.skeleton_json])
                .map_err(err)?;
        }
        for s in &batch.sessions {
            tx.execute(
                schema::INSERT_SESSION,
                &[
                    &s.session_id,
                    &s.run_id,
                    &s.participant,
                    &s.session_label,
                    &s.client,
                    &s.model_name,
                    &s.model_hash,
                    &s.mode,
                    &s.started_ms,
                    &s.condition,
                ],
            )
            .map_err(err)?;
        }
        if !batch.frames.is_empty() {
            let columns = FRAME_COLUMNS.join(", ");
            let sink = tx.copy_in(&format!("COPY frames_incoming ({columns}) FROM STDIN BINARY")).map_err(err)?;
            let mut writer = BinaryCopyInWriter::new(sink, &FRAME_TYPES);
            for f in &batch.frames {
                let part = |v: Option<[f32; 2]>, i: usize| v.map(|p| p[i]);
                let (lx, lz, rx, rz) = (part(f.left, 0), part(f.left, 1), part(f.right, 0), part(f.right, 1));
                let rotations = f.rotation_bytes();
                let (sx, sy) = (part(f.stick, 0), part(f.stick, 1));
                let values: [&(dyn ToSql + Sync); 28] = [
                    &f.session_id,
                    &f.tick,
                    &f.server_time_ms,
                    &f.input_seq,
                    &f.reused,
                    &f.client_time_ms,
                    &f.latency_us,
                    &lx,
                    &lz,
                    &rx,
                    &rz,
                    &f.turn_rad,
                    &f.frame_tick,
                    &f.root_m[0],
                    &f.root_m[1],
                    &f.root_m[2],
                    &f.avatar_m[0],
                    &f.avatar_m[1],
                    &f.heading_rad,
                    &f.contacts[0],
                    &f.contacts[1],
                    &f.foot_heights_m[0],
                    &f.foot_heights_m[1],
                    &f.dropped_poses,
                    &rotations,
                    &sx,
                    &sy,
                    &f.lsl_time_s,
                ];
                writer.write(&values).map_err(err)?;
            }
            writer.finish().map_err(err)?;
            let moved = tx
                .execute(
                    &format!(
                        "INSERT INTO frames ({columns}) SELECT {columns} FROM frames_incoming \
                         ON CONFLICT (session_id, tick) DO NOTHING"
                    ),
                    &[],
                )
                .map_err(err)?;
            duplicates = (batch.frames.len() as u64).saturating_sub(moved);
        }
        for e in &batch.events {
            tx.execute(
                schema::INSERT_EVENT,
                &[&e.session_id, &e.time_ms, &e.kind, &e.message, &e.seq, &e.label, &e.data, &e.client_time_ms],
            )
            .map_err(err)?;
        }
        for c in &batch.clocks {
            tx.execute(
                schema::INSERT_CLOCK_OFFSET,
                &[&c.session_id, &c.server_time_ms, &c.offset_ms, &c.uncertainty_ms, &c.probes],
            )
            .map_err(err)?;
        }
        for l in &batch.lost {
            tx.execute(schema::ADD_LOST, &[&l.session_id, &l.frames, &l.events]).map_err(err)?;
        }
        for end in &batch.ended {
            tx.execute(schema::END_SESSION, &[&end.session_id, &end.ended_ms, &end.reason]).map_err(err)?;
        }
        if let Some((run_id, now)) = &batch.heartbeat {
            tx.execute(schema::HEARTBEAT, &[run_id, now]).map_err(err)?;
        }
        tx.commit().map_err(err)?;
        Ok(duplicates)
    }

    fn stop_run(&mut self, run_id: &str, now_ms: i64) -> Result<(), StoreError> {
        self.client.execute(schema::STOP_RUN, &[&run_id, &now_ms]).map_err(err)?;
        Ok(())
    }

    fn sessions(&mut self, filter: &SessionFilter) -> Result<Vec<SessionSummary>, StoreError> {
        let rows = self.client.query(schema::LIST_SESSIONS, &[&filter.participant]).map_err(err)?;
        Ok(rows.iter().map(summary).collect())
    }

    fn frames(&mut self, session_id: &str) -> Result<Vec<FrameRow>, StoreError> {
        let rows = self.client.query(&schema::select_frames_sql(), &[&session_id]).map_err(err)?;
        Ok(rows.iter().map(frame_from).collect())
    }

    fn events(&mut self, session_id: &str) -> Result<Vec<EventRow>, StoreError> {
        let rows = self.client.query(schema::SELECT_EVENTS, &[&session_id]).map_err(err)?;
        Ok(rows
            .iter()
            .map(|r| EventRow {
                session_id: session_id.to_owned(),
                time_ms: r.get(0),
                kind: r.get(1),
                message: r.get(2),
                seq: r.get(3),
                label: r.get(4),
                data: r.get(5),
                client_time_ms: r.get(6),
            })
            .collect())
    }

    fn clock_offsets(&mut self, session_id: &str) -> Result<Vec<ClockOffsetRow>, StoreError> {
        let rows = self.client.query(schema::SELECT_CLOCK_OFFSETS, &[&session_id]).map_err(err)?;
        Ok(rows
            .iter()
            .map(|r| ClockOffsetRow {
                session_id: r.get(0),
                server_time_ms: r.get(1),
                offset_ms: r.get(2),
                uncertainty_ms: r.get(3),
                probes: r.get(4),
            })
            .collect())
    }

    fn model(&mut self, name: &str, hash: &str) -> Result<Option<ModelRow>, StoreError> {
        let row = self.client.query_opt(schema::SELECT_MODEL, &[&name, &hash]).map_err(err)?;
        Ok(row.map(|r| ModelRow {
            name: r.get(0),
            hash: r.get(1),
            fps: r.get(2),
            max_turn_rad: r.get(3),
            skeleton_json: r.get(4),
        }))
    }

    fn run(&mut self, run_id: &str) -> Result<Option<(f32, String)>, StoreError> {
        let row = self.client.query_opt(schema::SELECT_RUN, &[&run_id]).map_err(err)?;
        Ok(row.map(|r| (r.get(1), r.get(2))))
    }

    fn size_bytes(&mut self) -> Result<u64, StoreError> {
        let row = self
            .client
            .query_one(
                "SELECT (pg_total_relation_size('frames') + pg_total_relation_size('events') \
                 + pg_total_relation_size('sessions'))::BIGINT",
                &[],
            )
            .map_err(err)?;
        Ok(u64::try_from(row.get::<_, i64>(0)).unwrap_or(0))
    }

    fn put_participant(&mut self, row: &ParticipantRow) -> Result<(), StoreError> {
        self.client
            .execute(
                schema::UPSERT_PARTICIPANT,
                &[&row.participant, &row.study, &row.order_json, &row.created_ms, &row.region_scale, &row.notes],
            )
            .map_err(err)?;
        Ok(())
    }

    fn participants(&mut self, study: &str) -> Result<Vec<ParticipantRow>, StoreError> {
        let rows = self.client.query(schema::SELECT_PARTICIPANTS, &[&study]).map_err(err)?;
        Ok(rows
            .iter()
            .map(|r| ParticipantRow {
                participant: r.get(0),
                study: r.get(1),
                order_json: r.get(2),
                created_ms: r.get(3),
                region_scale: r.get(4),
                notes: r.get(5),
            })
            .collect())
    }

    fn put_answers(&mut self, rows: &[AnswerRow]) -> Result<(), StoreError> {
        let mut tx = self.client.transaction().map_err(err)?;
        for a in rows {
            tx.execute(schema::DELETE_ANSWER, &[&a.participant, &a.form, &a.condition, &a.item]).map_err(err)?;
            tx.execute(
                schema::INSERT_ANSWER,
                &[&a.participant, &a.form, &a.condition, &a.item, &a.section, &a.value, &a.answered_ms],
            )
            .map_err(err)?;
        }
        tx.commit().map_err(err)
    }

    fn answers(&mut self, participant: &str) -> Result<Vec<AnswerRow>, StoreError> {
        let rows = self.client.query(schema::SELECT_ANSWERS, &[&participant]).map_err(err)?;
        Ok(rows
            .iter()
            .map(|r| AnswerRow {
                participant: r.get(0),
                form: r.get(1),
                condition: r.get(2),
                item: r.get(3),
                section: r.get(4),
                value: r.get(5),
                answered_ms: r.get(6),
            })
            .collect())
    }

    fn put_step(&mut self, row: &StepRow) -> Result<(), StoreError> {
        self.client
            .execute(
                schema::UPSERT_STEP,
                &[
                    &row.participant,
                    &row.step_index,
                    &row.kind,
                    &row.condition,
                    &row.reference,
                    &row.started_ms,
                    &row.ended_ms,
                ],
            )
            .map_err(err)?;
        Ok(())
    }

    fn steps(&mut self, participant: &str) -> Result<Vec<StepRow>, StoreError> {
        let rows = self.client.query(schema::SELECT_STEPS, &[&participant]).map_err(err)?;
        Ok(rows
            .iter()
            .map(|r| StepRow {
                participant: r.get(0),
                step_index: r.get(1),
                kind: r.get(2),
                condition: r.get(3),
                reference: r.get(4),
                started_ms: r.get(5),
                ended_ms: r.get(6),
            })
            .collect())
    }

    fn put_token(&mut self, row: &TokenRow) -> Result<(), StoreError> {
        self.client
            .execute(
                schema::UPSERT_TOKEN,
                &[&row.token_sha256, &row.study, &row.participant, &row.issued_ms, &row.voided_ms, &row.void_reason],
            )
            .map_err(err)?;
        Ok(())
    }

    fn tokens(&mut self, study: &str) -> Result<Vec<TokenRow>, StoreError> {
        let rows = self.client.query(schema::SELECT_TOKENS, &[&study]).map_err(err)?;
        Ok(rows
            .iter()
            .map(|r| TokenRow {
                token_sha256: r.get(0),
                study: r.get(1),
                participant: r.get(2),
                issued_ms: r.get(3),
                voided_ms: r.get(4),
                void_reason: r.get(5),
            })
            .collect())
    }

    fn put_progress(&mut self, row: &ProgressRow) -> Result<(), StoreError> {
        self.client
            .execute(schema::UPSERT_PROGRESS, &[&row.participant, &row.step_index, &row.stage_index, &row.updated_ms])
            .map_err(err)?;
        Ok(())
    }

    fn progress(&mut self, participant: &str) -> Result<Option<ProgressRow>, StoreError> {
        let row = self.client.query_opt(schema::SELECT_PROGRESS, &[&participant]).map_err(err)?;
        Ok(row.map(|r| ProgressRow {
            participant: r.get(0),
            step_index: r.get(1),
            stage_index: r.get(2),
            updated_ms: r.get(3),
        }))
    }
}
