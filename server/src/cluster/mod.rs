//! Scale-out: the PostgreSQL store that instances behind one proxy share (`cluster =
//! "postgres://..."`). It owns two tables of its own, created here: `cluster_instances` (each
//! instance, its heartbeat and load) and `cluster_session_states` (each live session's saved
//! motion state, resume token hash, condition and model), and implements serve's
//! [`SessionStore`]: periodic saves are written on a thread of its own, claims and drains wait
//! on a second connection. The recording's schema is not touched (only read: a claimed
//! session's last recorded tick).
//!
//! Handoffs are fenced ([`crate::serve::handoff`]): each save renews its session's lease (the
//! row's `lease_ms`, on the database's clock, and the [`Lease`] the stepper checks, on this
//! process's), a save that finds the session claimed revokes it at once and, a moment later, tells
//! the claimant its last tick (`fence_tick`), and a claim of a session whose lease is still
//! running waits for that word or the lease's end. An instance with no connection to the
//! database any more (it died) is not waited for.
//!
//! The client is the synchronous `postgres` crate: every call here runs on a plain thread.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use postgres::{Client, NoTls, Transaction};
use tracing::{info, warn};

use crate::serve::SessionStore;
use crate::serve::handoff::{
    ClaimOutcome, ClaimedState, Lease, Predecessor, STATE_FORMAT, SaveRow, SavedSession, monotonic_ms,
};
use crate::serve::tap::now_ms;

/// Rows (in batches) the writer's queue holds; beyond it saves are dropped and counted (the
/// next save of each session brings it up to date).
const QUEUE: usize = 1024;
/// How often the instance's row is refreshed.
const HEARTBEAT: Duration = Duration::from_secs(1);
/// An instance silent for longer is shown as gone.
const ALIVE_MS: i64 = 5_000;
/// The advisory lock the table creation holds (instances starting together create them once).
const CREATE_LOCK: i64 = 0x0063_6c75_7374_6572;

const CREATE: &str = "
CREATE TABLE IF NOT EXISTS cluster_instances (
    instance_id TEXT PRIMARY KEY,
    address TEXT NOT NULL,
    host TEXT NOT NULL,
    pid BIGINT NOT NULL,
    server_version TEXT NOT NULL,
    started_ms BIGINT NOT NULL,
    heartbeat_ms BIGINT NOT NULL,
    stopped_ms BIGINT,
    draining BOOLEAN NOT NULL DEFAULT FALSE,
    sessions BIGINT NOT NULL DEFAULT 0,
    cpu_percent REAL NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS cluster_session_states (
    session_id TEXT PRIMARY KEY,
    instance_id TEXT NOT NULL,
    token_sha256 TEXT NOT NULL,
    state_format INTEGER NOT NULL,
    mode TEXT NOT NULL,
    condition TEXT NOT NULL,
    model_name TEXT NOT NULL,
    model_hash TEXT NOT NULL,
    owner TEXT,
    client TEXT NOT NULL,
    participant TEXT,
    session_label TEXT,
    last_seq BIGINT,
    steps BIGINT NOT NULL,
    saved_ms BIGINT NOT NULL,
    state BYTEA NOT NULL
);
CREATE INDEX IF NOT EXISTS cluster_session_states_by_token ON cluster_session_states (token_sha256);
ALTER TABLE cluster_session_states ADD COLUMN IF NOT EXISTS lease_ms BIGINT NOT NULL DEFAULT 0;
ALTER TABLE cluster_session_states ADD COLUMN IF NOT EXISTS lease_for_ms BIGINT NOT NULL DEFAULT 0;
ALTER TABLE cluster_session_states ADD COLUMN IF NOT EXISTS fenced_instance TEXT;
ALTER TABLE cluster_session_states ADD COLUMN IF NOT EXISTS fence_until_ms BIGINT NOT NULL DEFAULT 0;
ALTER TABLE cluster_session_states ADD COLUMN IF NOT EXISTS fence_tick BIGINT";

/// The database's clock in ms since the epoch (leases are compared on it, never across hosts).
const DB_NOW: &str = "(extract(epoch from clock_timestamp()) * 1000)::bigint";
/// How long after revoking a lease the claimant is told: a tick that began before the revocation
/// has finished by then.
const FENCE_SETTLE: Duration = Duration::from_millis(100);
/// How often a claim waiting for the previous holder looks again.
const FENCE_POLL: Duration = Duration::from_millis(20);

/// Saves a session's state and renews its lease (`$17` ms from now; 0: let go), unless another
/// instance has claimed it since.
const UPSERT: &str = "INSERT INTO cluster_session_states (session_id, instance_id, token_sha256, state_format, mode, \
     condition, model_name, model_hash, owner, client, participant, session_label, last_seq, steps, saved_ms, state, \
     lease_ms, lease_for_ms) \
     VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15, $16, \
     CASE WHEN $17::bigint > 0 THEN (extract(epoch from clock_timestamp()) * 1000)::bigint + $17::bigint ELSE 0 END, \
     $17::bigint) \
     ON CONFLICT (session_id) DO UPDATE SET token_sha256 = EXCLUDED.token_sha256, last_seq = EXCLUDED.last_seq, \
     steps = EXCLUDED.steps, saved_ms = EXCLUDED.saved_ms, state = EXCLUDED.state, lease_ms = EXCLUDED.lease_ms, \
     lease_for_ms = EXCLUDED.lease_for_ms \
     WHERE cluster_session_states.instance_id = EXCLUDED.instance_id";
/// The word a claimant waits for: this instance (`$2`) stopped stepping session `$1` after tick `$3`.
const FENCE_DONE: &str = "UPDATE cluster_session_states SET fenced_instance = NULL, fence_tick = $3 \
     WHERE session_id = $1 AND fenced_instance = $2";
const FORGET: &str = "DELETE FROM cluster_session_states WHERE session_id = $1 AND instance_id = $2";
/// Saved states nobody resumed within the resume grace (their instance died; the client never came).
const EXPIRE: &str = "DELETE FROM cluster_session_states WHERE saved_ms < $1";
const HEARTBEAT_SQL: &str = "INSERT INTO cluster_instances (instance_id, address, host, pid, server_version, started_ms, \
     heartbeat_ms, draining, sessions, cpu_percent) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10) \
     ON CONFLICT (instance_id) DO UPDATE SET address = EXCLUDED.address, host = EXCLUDED.host, pid = EXCLUDED.pid, \
     server_version = EXCLUDED.server_version, started_ms = EXCLUDED.started_ms, heartbeat_ms = EXCLUDED.heartbeat_ms, \
     stopped_ms = NULL, draining = EXCLUDED.draining, sessions = EXCLUDED.sessions, cpu_percent = EXCLUDED.cpu_percent";

/// What went wrong with the store, with PostgreSQL's own message.
fn pg_error(e: &postgres::Error) -> String {
    e.as_db_error().map_or_else(|| e.to_string(), |db| format!("{}: {}", db.code().code(), db.message()))
}

/// A connection named after the instance (`application_name`), so a claim can tell whether the
/// instance it waits for is still connected.
fn connect(url: &str, instance_id: &str) -> Result<Client, String> {
    let mut config: postgres::Config =
        url.parse().map_err(|e| format!("cluster store: {url:?} is not a PostgreSQL URL: {e}"))?;
    config.application_name(&application_name(instance_id));
    config.connect(NoTls).map_err(|e| format!("cluster store: cannot connect: {}", pg_error(&e)))
}

fn application_name(instance_id: &str) -> String {
    format!("touchwalker-cluster {instance_id}")
}

fn mode_name(mode: touchwalker_proto::Mode) -> &'static str {
    match mode {
        touchwalker_proto::Mode::Realtime => "realtime",
        touchwalker_proto::Mode::Lockstep => "lockstep",
    }
}

fn i64_of(v: u64) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

/// Who this instance is, for its row.
#[derive(Clone, Debug)]
pub struct Identity {
    /// Its unique name in the store.
    pub instance_id: String,
    /// Where it listens.
    pub address: String,
    /// The machine (or container) it runs on.
    pub host: String,
}

/// Counters for `/metrics`.
#[derive(Default)]
struct Counters {
    saved: AtomicU64,
    dropped: AtomicU64,
    failed_writes: AtomicU64,
    claimed: AtomicU64,
    taken: AtomicU64,
    sessions: AtomicU64,
    draining: AtomicBool,
}

enum Job {
    Save(Vec<SaveRow>),
    Forget(String),
    Stop,
}

/// The PostgreSQL session-state store of one instance.
pub struct ClusterStore {
    jobs: SyncSender<Job>,
    /// The connection the waiting calls share (claims, token rotations, drains, the admin view).
    direct: Mutex<Client>,
    url: String,
    identity: Identity,
    counters: Arc<Counters>,
    /// Sessions found claimed by another instance, until serve asks.
    taken: Arc<Mutex<Vec<String>>>,
    writer: Mutex<Option<JoinHandle<()>>>,
}

impl ClusterStore {
    /// Connects, creates the tables if missing, registers this instance and starts the writer.
    /// `grace_ms`: saved states older than this are removed (nobody resumed them).
    pub fn start(url: &str, identity: Identity, grace_ms: i64) -> Result<Self, String> {
        let mut client = connect(url, &identity.instance_id)?;
        let mut tx = client.transaction().map_err(|e| pg_error(&e))?;
        tx.execute("SELECT pg_advisory_xact_lock($1)", &[&CREATE_LOCK]).map_err(|e| pg_error(&e))?;
        tx.batch_execute(CREATE).map_err(|e| format!("cluster store: cannot create its tables: {}", pg_error(&e)))?;
        tx.commit().map_err(|e| pg_error(&e))?;
        let counters = Arc::new(Counters::default());
        let started_ms = i64_of(now_ms());
        let mut writer_client = connect(url, &identity.instance_id)?;
        heartbeat(&mut writer_client, &identity, started_ms, &counters, 0.0)?;
        let (jobs, queue) = sync_channel(QUEUE);
        let taken = Arc::new(Mutex::new(Vec::new()));
        let writer = Writer {
            client: writer_client,
            url: url.to_owned(),
            identity: identity.clone(),
            counters: Arc::clone(&counters),
            taken: Arc::clone(&taken),
            started_ms,
            grace_ms,
            fenced: Vec::new(),
        };
        let thread = std::thread::Builder::new()
            .name("touchwalker-cluster".into())
            .spawn(move || writer.run(&queue))
            .map_err(|e| e.to_string())?;
        info!(instance = identity.instance_id.as_str(), "registered in the cluster store");
        Ok(Self {
            jobs,
            direct: Mutex::new(client),
            url: url.to_owned(),
            identity,
            counters,
            taken,
            writer: Mutex::new(Some(thread)),
        })
    }

    /// Writes what is queued, marks this instance stopped and ends the writer.
    pub fn finish(&self) {
        let _ = self.jobs.send(Job::Stop);
        if let Some(thread) = self.writer.lock().unwrap_or_else(|e| e.into_inner()).take() {
            let _ = thread.join();
        }
    }

    /// Waits until the instance this one claimed `session_id` from says it stopped stepping it
    /// (its last tick), or its lease ran out (then `lease_ran_out`); `None` if the session was
    /// claimed again meanwhile.
    fn await_fence(&self, session_id: &str, lease_ran_out: Predecessor) -> Result<Option<Predecessor>, String> {
        let query = format!(
            "SELECT instance_id, fenced_instance IS NULL, fence_tick, fence_until_ms - {DB_NOW} \
             FROM cluster_session_states WHERE session_id = $1"
        );
        loop {
            let row = self.with_direct(|client| client.query_opt(&query, &[&session_id]).map_err(|e| pg_error(&e)))?;
            let Some(row) = row else { return Ok(None) };
            if row.get::<_, &str>(0) != self.identity.instance_id {
                return Ok(None);
            }
            let (told, tick, left_ms): (bool, Option<i64>, i64) = (row.get(1), row.get(2), row.get(3));
            if told {
                let last_tick = tick.and_then(|t| u64::try_from(t).ok()).unwrap_or(0);
                return Ok(Some(Predecessor::Stopped { last_tick }));
            }
            if left_ms <= 0 {
                return Ok(Some(lease_ran_out));
            }
            let left = Duration::from_millis(u64::try_from(left_ms).unwrap_or(1));
            std::thread::sleep(FENCE_POLL.min(left));
        }
    }

    /// Runs `work` on the shared direct connection, reconnecting once if it was closed.
    fn with_direct<T>(&self, work: impl FnOnce(&mut Client) -> Result<T, String>) -> Result<T, String> {
        let mut client = self.direct.lock().unwrap_or_else(|e| e.into_inner());
        if client.is_closed() {
            *client = connect(&self.url, &self.identity.instance_id)?;
        }
        work(&mut client)
    }
}

/// Refreshes the instance's row.
fn heartbeat(
    client: &mut Client,
    identity: &Identity,
    started_ms: i64,
    counters: &Counters,
    cpu_percent: f32,
) -> Result<(), String> {
    let sessions = i64_of(counters.sessions.load(Ordering::Relaxed));
    let draining = counters.draining.load(Ordering::Relaxed);
    client
        .execute(
            HEARTBEAT_SQL,
            &[
                &identity.instance_id,
                &identity.address,
                &identity.host,
                &i64::from(std::process::id()),
                &env!("CARGO_PKG_VERSION"),
                &started_ms,
                &i64_of(now_ms()),
                &draining,
                &sessions,
                &cpu_percent,
            ],
        )
        .map(|_| ())
        .map_err(|e| format!("cluster store: heartbeat: {}", pg_error(&e)))
}

/// A session another instance claimed: its lease here (revoked) and when.
struct Fenced {
    session_id: String,
    lease: Arc<Lease>,
    at: Instant,
}

/// Writes rows in one transaction (encoding each state here, off the stepper thread). The
/// sessions another instance has claimed meanwhile (their rows were left as they are) have their
/// leases revoked at once and go to `taken`; the leases of the rows written are returned, to
/// renew once the transaction commits.
fn write_rows(
    tx: &mut Transaction<'_>,
    instance_id: &str,
    rows: Vec<SaveRow>,
    taken: &mut Vec<Fenced>,
) -> Result<Vec<(Arc<Lease>, u64, u64)>, String> {
    let statement = tx.prepare(UPSERT).map_err(|e| pg_error(&e))?;
    let saved_ms = i64_of(now_ms());
    let mut written = Vec::new();
    for SaveRow { session: s, state, lease, made_ms, lease_ms } in rows {
        let state = match state.encode() {
            Ok(bytes) => bytes,
            Err(e) => {
                warn!(session_id = s.session_id.as_str(), "cannot encode a motion state: {e}");
                continue;
            }
        };
        let last_seq = s.last_seq.map(i64_of);
        let updated = tx
            .execute(
                &statement,
                &[
                    &s.session_id,
                    &instance_id,
                    &s.token_sha256,
                    &STATE_FORMAT,
                    &mode_name(s.mode),
                    &s.condition.as_str(),
                    &s.model_name,
                    &s.model_hash,
                    &s.owner,
                    &s.client,
                    &s.participant,
                    &s.session_label,
                    &last_seq,
                    &i64_of(s.steps),
                    &saved_ms,
                    &state,
                    &i64_of(lease_ms),
                ],
            )
            .map_err(|e| pg_error(&e))?;
        if updated == 0 {
            lease.revoke();
            taken.push(Fenced { session_id: s.session_id, lease, at: Instant::now() });
        } else {
            written.push((lease, made_ms, lease_ms));
        }
    }
    Ok(written)
}

/// Renews the leases of committed rows.
fn renew(written: &[(Arc<Lease>, u64, u64)]) {
    for (lease, made_ms, lease_ms) in written {
        if *lease_ms > 0 {
            lease.renew(*made_ms, *lease_ms);
        }
    }
}

/// The writer thread: periodic saves and removals, batched, and the heartbeat.
struct Writer {
    client: Client,
    url: String,
    identity: Identity,
    counters: Arc<Counters>,
    taken: Arc<Mutex<Vec<String>>>,
    started_ms: i64,
    grace_ms: i64,
    /// Sessions claimed elsewhere whose claimants have not yet been told this instance stopped.
    fenced: Vec<Fenced>,
}

impl Writer {
    fn run(mut self, queue: &Receiver<Job>) {
        let mut next_beat = Instant::now() + HEARTBEAT;
        let mut cpu = CpuClock::new();
        loop {
            let tell_at = self.fenced.iter().map(|f| f.at + FENCE_SETTLE).min();
            let wake = tell_at.map_or(next_beat, |t| t.min(next_beat));
            let wait = wake.saturating_duration_since(Instant::now());
            let mut jobs = Vec::new();
            let mut stop = false;
            match queue.recv_timeout(wait) {
                Ok(job) => jobs.push(job),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => stop = true,
            }
            // Everything queued meanwhile goes in the same transaction.
            while let Ok(job) = queue.try_recv() {
                jobs.push(job);
            }
            stop |= jobs.iter().any(|j| matches!(j, Job::Stop));
            if !jobs.is_empty() {
                self.write(jobs);
            }
            self.tell_fenced();
            if Instant::now() >= next_beat || stop {
                next_beat = Instant::now() + HEARTBEAT;
                self.beat(cpu.percent(), stop);
            }
            if stop {
                return;
            }
        }
    }

    fn ensure_connected(&mut self) -> Result<(), String> {
        if self.client.is_closed() {
            self.client = connect(&self.url, &self.identity.instance_id)?;
        }
        Ok(())
    }

    /// Tells the claimants of sessions fenced at least [`FENCE_SETTLE`] ago which tick was the
    /// last stepped here (kept for the next round if the database does not answer).
    fn tell_fenced(&mut self) {
        let due: Vec<Fenced> = {
            let (due, wait) =
                std::mem::take(&mut self.fenced).into_iter().partition(|f| f.at.elapsed() >= FENCE_SETTLE);
            self.fenced = wait;
            due
        };
        for fenced in due {
            let tick = i64_of(fenced.lease.last_tick());
            let told = self.ensure_connected().and_then(|()| {
                let id = &self.identity.instance_id;
                self.client.execute(FENCE_DONE, &[&fenced.session_id, id, &tick]).map_err(|e| pg_error(&e))
            });
            match told {
                Ok(_) => info!(
                    session_id = fenced.session_id.as_str(),
                    tick, "stopped stepping a session another instance claimed"
                ),
                Err(e) => {
                    warn!("cluster store: cannot tell a claimant this instance stopped: {e}");
                    self.fenced.push(fenced);
                    return;
                }
            }
        }
    }

    fn write(&mut self, jobs: Vec<Job>) {
        let mut rows = Vec::new();
        let mut forget = Vec::new();
        for job in jobs {
            match job {
                Job::Save(batch) => rows.extend(batch),
                Job::Forget(id) => forget.push(id),
                Job::Stop => {}
            }
        }
        // A session saved and ended in the same round is only removed.
        rows.retain(|r| !forget.contains(&r.session.session_id));
        let count = rows.len();
        let instance_id = self.identity.instance_id.clone();
        let mut taken = Vec::new();
        let result = self.ensure_connected().and_then(|()| {
            let mut tx = self.client.transaction().map_err(|e| pg_error(&e))?;
            let written = write_rows(&mut tx, &instance_id, rows, &mut taken)?;
            for id in &forget {
                tx.execute(FORGET, &[id, &instance_id]).map_err(|e| pg_error(&e))?;
            }
            tx.commit().map_err(|e| pg_error(&e))?;
            Ok(written)
        });
        match result {
            Ok(written) => {
                renew(&written);
                self.counters.saved.fetch_add(written.len() as u64, Ordering::Relaxed);
                if !taken.is_empty() {
                    self.counters.taken.fetch_add(taken.len() as u64, Ordering::Relaxed);
                    let ids = taken.iter().map(|f| f.session_id.clone());
                    self.taken.lock().unwrap_or_else(|e| e.into_inner()).extend(ids);
                    self.fenced.extend(taken);
                }
            }
            Err(e) => {
                self.counters.failed_writes.fetch_add(1, Ordering::Relaxed);
                self.counters.dropped.fetch_add(count as u64, Ordering::Relaxed);
                warn!("cluster store: {count} session saves lost: {e}");
            }
        }
    }

    fn beat(&mut self, cpu_percent: f32, stopping: bool) {
        let result = self.ensure_connected().and_then(|()| {
            heartbeat(&mut self.client, &self.identity, self.started_ms, &self.counters, cpu_percent)?;
            let expired = i64_of(now_ms()) - self.grace_ms;
            self.client.execute(EXPIRE, &[&expired]).map_err(|e| pg_error(&e))?;
            if stopping {
                let sql = "UPDATE cluster_instances SET stopped_ms = $2, sessions = 0 WHERE instance_id = $1";
                self.client.execute(sql, &[&self.identity.instance_id, &i64_of(now_ms())]).map_err(|e| pg_error(&e))?;
            }
            Ok(())
        });
        if let Err(e) = result {
            warn!("{e}");
        }
    }
}

/// This process's CPU use between two readings (`/proc/self/stat`; 0 where there is none).
struct CpuClock {
    last: Option<(Instant, f64)>,
}

impl CpuClock {
    fn new() -> Self {
        Self { last: Self::read().map(|t| (Instant::now(), t)) }
    }

    /// User plus system CPU seconds so far.
    fn read() -> Option<f64> {
        let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
        // Fields after the command name (which is in parentheses and may hold spaces).
        let rest = stat.rsplit_once(')')?.1;
        let fields: Vec<&str> = rest.split_whitespace().collect();
        let ticks = |i: usize| fields.get(i).and_then(|v| v.parse::<f64>().ok());
        // utime and stime are fields 14 and 15 of the line, 12 and 13 after the name; Linux
        // reports them in USER_HZ, 100 on every common configuration.
        Some((ticks(11)? + ticks(12)?) / 100.0)
    }

    /// Percent of one core since the last call.
    fn percent(&mut self) -> f32 {
        let Some(now_cpu) = Self::read() else { return 0.0 };
        let now = Instant::now();
        let percent = self.last.map_or(0.0, |(then, cpu)| {
            let wall = now.duration_since(then).as_secs_f64();
            if wall > 0.0 { (now_cpu - cpu) / wall * 100.0 } else { 0.0 }
        });
        self.last = Some((now, now_cpu));
        percent as f32
    }
}

impl SessionStore for ClusterStore {
    fn save(&self, rows: Vec<SaveRow>) {
        let count = rows.len() as u64;
        match self.jobs.try_send(Job::Save(rows)) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.counters.dropped.fetch_add(count, Ordering::Relaxed);
            }
        }
    }

    fn save_now(&self, rows: Vec<SaveRow>) -> Result<(), String> {
        let count = rows.len() as u64;
        let instance_id = self.identity.instance_id.clone();
        let mut taken = Vec::new();
        self.with_direct(|client| {
            let mut tx = client.transaction().map_err(|e| pg_error(&e))?;
            let written = write_rows(&mut tx, &instance_id, rows, &mut taken)?;
            tx.commit().map_err(|e| pg_error(&e))?;
            renew(&written);
            Ok(())
        })?;
        if !taken.is_empty() {
            let ids: Vec<&str> = taken.iter().map(|f| f.session_id.as_str()).collect();
            return Err(format!("session {} was claimed by another instance meanwhile", ids.join(", ")));
        }
        self.counters.saved.fetch_add(count, Ordering::Relaxed);
        Ok(())
    }

    fn claim(
        &self,
        token_sha256: &str,
        new_token_sha256: &str,
        participant: Option<&str>,
        lease_ms: u64,
        check: &dyn Fn(&SavedSession, i32) -> Result<(), String>,
    ) -> Result<ClaimOutcome, String> {
        let instance_id = self.identity.instance_id.clone();
        let lease_from_ms = monotonic_ms();
        let claimed = self.with_direct(|client| {
            let mut tx = client.transaction().map_err(|e| pg_error(&e))?;
            let select = format!(
                "SELECT session_id, instance_id, state_format, mode, condition, model_name, model_hash, owner, \
                 client, participant, session_label, last_seq, steps, saved_ms, state, lease_ms, lease_for_ms, {DB_NOW} \
                 FROM cluster_session_states WHERE token_sha256 = $1 FOR UPDATE"
            );
            let Some(row) = tx.query_opt(&select, &[&token_sha256]).map_err(|e| pg_error(&e))? else {
                return Ok(Err(ClaimOutcome::Unknown));
            };
            let owner: Option<String> = row.get(7);
            if participant.is_some_and(|p| owner.as_deref() != Some(p)) {
                return Ok(Err(ClaimOutcome::Unknown));
            }
            let mode = match row.get::<_, &str>(3) {
                "lockstep" => touchwalker_proto::Mode::Lockstep,
                _ => touchwalker_proto::Mode::Realtime,
            };
            let condition_text: String = row.get(4);
            let Ok(condition) = condition_text.parse() else {
                return Ok(Err(ClaimOutcome::Incompatible(format!("its condition `{condition_text}` is unknown here"))));
            };
            let session = SavedSession {
                session_id: row.get(0),
                token_sha256: new_token_sha256.to_owned(),
                mode,
                condition,
                model_name: row.get(5),
                model_hash: row.get(6),
                owner,
                client: row.get(8),
                participant: row.get(9),
                session_label: row.get(10),
                last_seq: row.get::<_, Option<i64>>(11).and_then(|v| u64::try_from(v).ok()),
                steps: u64::try_from(row.get::<_, i64>(12)).unwrap_or(0),
            };
            if let Err(why) = check(&session, row.get(2)) {
                return Ok(Err(ClaimOutcome::Incompatible(why)));
            }
            // The recording, where it is in this same database: the session's last recorded tick.
            let has_frames: bool =
                tx.query_one("SELECT to_regclass('frames') IS NOT NULL", &[]).map_err(|e| pg_error(&e))?.get(0);
            let recorded: Option<i64> = if has_frames {
                tx.query_one("SELECT MAX(tick) FROM frames WHERE session_id = $1", &[&session.session_id])
                    .map_err(|e| pg_error(&e))?
                    .get(0)
            } else {
                None
            };
            // The previous holder's lease: still running and the instance still connected, the
            // claim waits for it to stop (or the lease to end).
            let from_instance: String = row.get(1);
            let (lease_until, lease_for, db_now): (i64, i64, i64) = (row.get(15), row.get(16), row.get(17));
            let connected: bool = lease_until > db_now
                && tx
                    .query_one(
                        "SELECT EXISTS (SELECT 1 FROM pg_stat_activity WHERE application_name = $1)",
                        &[&application_name(&from_instance)],
                    )
                    .map_err(|e| pg_error(&e))?
                    .get(0);
            let wait_for = connected.then(|| from_instance.clone());
            let update = format!(
                "UPDATE cluster_session_states SET instance_id = $2, token_sha256 = $3, lease_ms = {DB_NOW} + $4, \
                 lease_for_ms = $4, fenced_instance = $5, fence_until_ms = $6, fence_tick = NULL WHERE session_id = $1"
            );
            tx.execute(
                &update,
                &[&session.session_id, &instance_id, &new_token_sha256, &i64_of(lease_ms), &wait_for, &lease_until],
            )
            .map_err(|e| pg_error(&e))?;
            tx.commit().map_err(|e| pg_error(&e))?;
            let previous = if lease_until > 0 {
                Predecessor::LeaseRanOut { lease_ms: u64::try_from(lease_for).unwrap_or(0) }
            } else {
                Predecessor::Released
            };
            let claimed = ClaimedState {
                session,
                state: row.get(14),
                from_instance,
                saved_ms: row.get(13),
                recorded_steps: recorded.and_then(|t| u64::try_from(t).ok()),
                previous,
                lease_from_ms,
            };
            Ok(Ok((claimed, wait_for.is_some())))
        })?;
        let (mut claimed, wait) = match claimed {
            Ok(claimed) => claimed,
            Err(outcome) => return Ok(outcome),
        };
        if wait {
            match self.await_fence(&claimed.session.session_id, claimed.previous)? {
                Some(previous) => {
                    claimed.previous = previous;
                    // The wait used up part of the claim's lease: it starts again now.
                    claimed.lease_from_ms = monotonic_ms();
                    let renew = format!(
                        "UPDATE cluster_session_states SET lease_ms = {DB_NOW} + $2 WHERE session_id = $1 AND instance_id = $3"
                    );
                    let id = &claimed.session.session_id;
                    self.with_direct(|client| {
                        client.execute(&renew, &[id, &i64_of(lease_ms), &instance_id]).map_err(|e| pg_error(&e))
                    })?;
                }
                None => {
                    let message = "another server claimed it meanwhile; resume again".to_owned();
                    return Ok(ClaimOutcome::Incompatible(message));
                }
            }
        }
        info!(
            session_id = claimed.session.session_id.as_str(),
            from = claimed.from_instance.as_str(),
            previous = ?claimed.previous,
            "claimed a session"
        );
        self.counters.claimed.fetch_add(1, Ordering::Relaxed);
        Ok(ClaimOutcome::Claimed(Box::new(claimed)))
    }

    fn rotate_token(&self, session_id: &str, token_sha256: &str) -> Result<(), String> {
        let instance_id = self.identity.instance_id.clone();
        self.with_direct(|client| {
            client
                .execute(
                    "UPDATE cluster_session_states SET token_sha256 = $3 WHERE session_id = $1 AND instance_id = $2",
                    &[&session_id, &instance_id, &token_sha256],
                )
                .map(|_| ())
                .map_err(|e| pg_error(&e))
        })
    }

    fn forget(&self, session_id: &str) {
        if self.jobs.try_send(Job::Forget(session_id.to_owned())).is_err() {
            // The row expires after the resume grace.
            self.counters.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn report_load(&self, sessions: usize, draining: bool) {
        self.counters.sessions.store(sessions as u64, Ordering::Relaxed);
        self.counters.draining.store(draining, Ordering::Relaxed);
    }

    fn taken_elsewhere(&self) -> Vec<String> {
        std::mem::take(&mut *self.taken.lock().unwrap_or_else(|e| e.into_inner()))
    }

    fn overview(&self) -> Result<serde_json::Value, String> {
        self.with_direct(|client| {
            let now = i64_of(now_ms());
            let instances = client
                .query(
                    "SELECT instance_id, address, host, pid, server_version, started_ms, heartbeat_ms, stopped_ms, \
                     draining, sessions, cpu_percent FROM cluster_instances ORDER BY instance_id",
                    &[],
                )
                .map_err(|e| pg_error(&e))?;
            let instances: Vec<serde_json::Value> = instances
                .iter()
                .map(|r| {
                    let heartbeat: i64 = r.get(6);
                    let stopped: Option<i64> = r.get(7);
                    serde_json::json!({
                        "instance": r.get::<_, String>(0),
                        "address": r.get::<_, String>(1),
                        "host": r.get::<_, String>(2),
                        "pid": r.get::<_, i64>(3),
                        "version": r.get::<_, String>(4),
                        "started_ms": r.get::<_, i64>(5),
                        "heartbeat_age_ms": now - heartbeat,
                        "alive": stopped.is_none() && now - heartbeat < ALIVE_MS,
                        "stopped_ms": stopped,
                        "draining": r.get::<_, bool>(8),
                        "sessions": r.get::<_, i64>(9),
                        "cpu_percent": r.get::<_, f32>(10),
                    })
                })
                .collect();
            let sessions = client
                .query(
                    "SELECT session_id, instance_id, mode, condition, model_name, participant, session_label, steps, \
                     saved_ms FROM cluster_session_states ORDER BY instance_id, session_id",
                    &[],
                )
                .map_err(|e| pg_error(&e))?;
            let sessions: Vec<serde_json::Value> = sessions
                .iter()
                .map(|r| {
                    serde_json::json!({
                        "session_id": r.get::<_, String>(0),
                        "instance": r.get::<_, String>(1),
                        "mode": r.get::<_, String>(2),
                        "condition": r.get::<_, String>(3),
                        "model": r.get::<_, String>(4),
                        "participant": r.get::<_, Option<String>>(5),
                        "session_label": r.get::<_, Option<String>>(6),
                        "steps": r.get::<_, i64>(7),
                        "saved_age_ms": now - r.get::<_, i64>(8),
                    })
                })
                .collect();
            Ok(serde_json::json!({ "this_instance": self.identity.instance_id, "instances": instances, "sessions": sessions }))
        })
    }

    fn render_metrics(&self, out: &mut String) {
        use std::fmt::Write;
        let c = &self.counters;
        let lines = [
            (
                "touchwalker_cluster_states_saved_total",
                "Session states written to the cluster store.",
                c.saved.load(Ordering::Relaxed),
            ),
            (
                "touchwalker_cluster_states_dropped_total",
                "Session saves dropped (queue full or write failed).",
                c.dropped.load(Ordering::Relaxed),
            ),
            (
                "touchwalker_cluster_write_failures_total",
                "Cluster store transactions that failed.",
                c.failed_writes.load(Ordering::Relaxed),
            ),
            (
                "touchwalker_cluster_sessions_claimed_total",
                "Sessions taken over from another instance's save.",
                c.claimed.load(Ordering::Relaxed),
            ),
            (
                "touchwalker_cluster_sessions_taken_total",
                "Sessions another instance took over from this one.",
                c.taken.load(Ordering::Relaxed),
            ),
        ];
        for (name, help, value) in lines {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {value}");
        }
        let draining = u8::from(c.draining.load(Ordering::Relaxed));
        let _ = writeln!(
            out,
            "# HELP touchwalker_draining Whether this instance drains (1) or takes sessions (0).\n# TYPE touchwalker_draining gauge\ntouchwalker_draining {draining}"
        );
    }
}
