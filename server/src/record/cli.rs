//! The command line of the recording tools: `recordings list|export|bench` and `replay`
//! (`docs/recording.md`). Each opens the store named by `--db` (a file or a `postgres://` URL).

use std::path::{Path, PathBuf};

use clap::{Args, Subcommand};
use touchwalker_proto::Condition;

use super::export::{self, Format};
use super::rows::SessionSummary;
use super::store::{self, SessionFilter, Store, Target};
use crate::runtime::{Engine, EngineOptions, Model};
use crate::serve::MotionSource;
use crate::serve::baseline::{ClipSet, ClipSource};
use crate::serve::config::SERVED_MODEL;

/// `touchwalker-server recordings ...`.
#[derive(Debug, Subcommand)]
pub enum RecordingsCommand {
    /// List the recorded sessions: labels, duration, frames, losses.
    List {
        /// The recording: a SQLite file or a postgres:// URL.
        #[arg(long, default_value = "recording.db")]
        db: String,
        /// Only this participant's sessions.
        #[arg(long)]
        participant: Option<String>,
        /// JSON (one array) instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Export a session (or all) as BVH, CSV or a JSON Lines touch trace.
    Export {
        /// The recording.
        #[arg(long, default_value = "recording.db")]
        db: String,
        /// The session id.
        #[arg(long, required_unless_present = "all", conflicts_with = "all")]
        session: Option<String>,
        /// Every session, into the folder --out (one <session>.<format> each).
        #[arg(long)]
        all: bool,
        /// bvh, csv, jsonl or xdf (docs/lsl.md).
        #[arg(long)]
        format: String,
        /// The file (or, with --all, the folder) to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Measure the recorder: sustained frames/s, losses and bytes per session-minute.
    Bench {
        /// The store to write into (a file or a postgres:// URL; a temporary file by default).
        #[arg(long)]
        db: Option<String>,
        /// Session counts.
        #[arg(long, num_args = 1.., default_values_t = [100usize, 1000])]
        sessions: Vec<usize>,
        /// Seconds per run.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Also run flat out (no 30 Hz pacing) to find the ceiling.
        #[arg(long)]
        flat_out: bool,
        /// The tap's queue (events).
        #[arg(long, default_value_t = 65_536)]
        queue: usize,
        /// Write the rows as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

/// `touchwalker-server replay ...`.
#[derive(Debug, Args)]
pub struct ReplayArgs {
    /// The recording.
    #[arg(long, default_value = "recording.db")]
    db: String,
    /// The session id.
    #[arg(long)]
    session: String,
    /// The model to replay with [default: the one it was recorded with, from models/].
    #[arg(long)]
    model: Option<PathBuf>,
    /// The ONNX Runtime library.
    #[arg(long)]
    ort_lib: Option<PathBuf>,
    /// The joystick clips a joystick session is replayed with [default: joystick-clips.json.gz
    /// beside --model, else the recorded clips from models/].
    #[arg(long)]
    clips: Option<PathBuf>,
    /// Print the report (with every frame's deviation) as JSON.
    #[arg(long)]
    json: bool,
}

fn open(db: &str) -> anyhow::Result<Box<dyn Store>> {
    let target = Target::parse(db);
    if let Target::Sqlite(path) = &target
        && !path.is_file()
    {
        anyhow::bail!("no recording at {} (serve records to recording.db by default)", path.display());
    }
    target.open().map_err(|e| anyhow::anyhow!("cannot open the recording {}: {e}", target.describe()))
}

fn time_of(ms: i64) -> String {
    // UTC, to the second: `2026-12-16 13:51:50`.
    let secs = ms.div_euclid(1000);
    let (days, rest) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil from days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02} {:02}:{:02}:{:02}", rest / 3600, rest / 60 % 60, rest % 60)
}

/// Client-supplied text as a terminal shows it safely: control characters (escape sequences,
/// carriage returns, newlines that would forge rows) and bidirectional overrides written as
/// `\u{..}` escapes, cut to `width` characters.
fn terminal_safe(text: &str, width: usize) -> String {
    let bidi = |c: char| matches!(c, '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}' | '\u{200e}' | '\u{200f}');
    text.chars()
        .flat_map(|c| {
            let escaped: Vec<char> = if c.is_control() || bidi(c) { c.escape_unicode().collect() } else { vec![c] };
            escaped
        })
        .take(width)
        .collect()
}

/// The sessions as a table.
pub fn table(sessions: &[SessionSummary]) -> String {
    let mut out = String::from(
        "session           participant  label         mode      client                started (UTC)        duration s  frames  lost  marks  clock ±ms  end\n",
    );
    for s in sessions {
        let r = &s.session;
        let cut = |v: &Option<String>, n: usize| terminal_safe(v.as_deref().unwrap_or("-"), n);
        out.push_str(&format!(
            "{:<17} {:<12} {:<13} {:<9} {:<21} {:<20} {:>10.1} {:>7} {:>5} {:>6}  {:>9}  {}\n",
            terminal_safe(&r.session_id, 17),
            cut(&r.participant, 12),
            cut(&r.session_label, 13),
            r.mode,
            terminal_safe(&r.client, 21),
            time_of(r.started_ms),
            s.duration_secs(),
            s.frames,
            s.frames_lost + s.events_lost,
            s.marks,
            s.clock_uncertainty_ms.map_or_else(|| "unknown".to_owned(), |u| format!("{u:.2}")),
            terminal_safe(s.end_reason.as_deref().unwrap_or("(running)"), 200)
        ));
    }
    out.push_str(&format!("{} sessions\n", sessions.len()));
    out
}

/// `recordings ...`.
pub fn recordings(command: RecordingsCommand) -> anyhow::Result<()> {
    match command {
        RecordingsCommand::List { db, participant, json } => {
            let mut store = open(&db)?;
            let sessions = store.sessions(&SessionFilter { participant })?;
            if json {
                let rows: Vec<serde_json::Value> = sessions
                    .iter()
                    .map(|s| {
                        let mut v = serde_json::to_value(s).unwrap_or_default();
                        v["duration_secs"] = serde_json::json!(s.duration_secs());
                        v
                    })
                    .collect();
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                print!("{}", table(&sessions));
            }
        }
        RecordingsCommand::Export { db, session, all, format, out } => {
            let format = Format::parse(&format).map_err(anyhow::Error::msg)?;
            let mut store = open(&db)?;
            if all {
                std::fs::create_dir_all(&out)?;
                let sessions = store.sessions(&SessionFilter::default())?;
                for s in &sessions {
                    let path = out.join(format!("{}.{}", s.session.session_id, format.extension()));
                    export_one(store.as_mut(), s, format, &path)?;
                }
                println!("wrote {} sessions into {}", sessions.len(), out.display());
            } else {
                let id = session.unwrap_or_default();
                let s = store::find_session(store.as_mut(), &id)?;
                let frames = export_one(store.as_mut(), &s, format, &out)?;
                println!("wrote {} ({frames} frames of session {id})", out.display());
            }
        }
        RecordingsCommand::Bench { db, sessions, seconds, flat_out, queue, json } => {
            let temporary = std::env::temp_dir().join(format!("touchwalker-bench-{}.db", std::process::id()));
            let target = db.map_or_else(|| Target::Sqlite(temporary.clone()), |d| Target::parse(&d));
            let mut rows = Vec::new();
            for &n in &sessions {
                for paced in std::iter::once(true).chain(flat_out.then_some(false)) {
                    let row = super::recorder_bench::run(&target, n, seconds, paced, queue)?;
                    eprintln!(
                        "{} {} sessions {}: {:.0} frames/s, {} lost, {} skipped as already recorded",
                        row.backend, n, row.load, row.frames_per_sec, row.lost, row.duplicates
                    );
                    rows.push(row);
                }
            }
            let machine = super::recorder_bench::machine();
            print!("{}", super::recorder_bench::table(&rows, &machine));
            if let Some(path) = json {
                let doc = serde_json::json!({ "machine": machine, "rows": rows });
                std::fs::write(&path, serde_json::to_string_pretty(&doc)? + "\n")?;
            }
            for suffix in ["", "-wal", "-shm"] {
                let _ = std::fs::remove_file(format!("{}{suffix}", temporary.display()));
            }
        }
    }
    Ok(())
}

/// Writes one session; returns its frame count.
fn export_one(store: &mut dyn Store, s: &SessionSummary, format: Format, path: &Path) -> anyhow::Result<usize> {
    let id = &s.session.session_id;
    let frames = store.frames(id)?;
    let model = store.model(&s.session.model_name, &s.session.model_hash)?.ok_or_else(|| {
        anyhow::anyhow!(
            "the recording lacks the description of model {} {}",
            s.session.model_name,
            s.session.model_hash
        )
    })?;
    let bytes = match format {
        Format::Bvh => export::to_bvh(&model, &frames).map_err(anyhow::Error::msg)?.into_bytes(),
        Format::Csv => export::to_csv(&model.skeleton()?.names, &frames).into_bytes(),
        Format::Jsonl => export::to_touch_trace(&frames, model.fps, model.max_turn_rad).into_bytes(),
        Format::Xdf => super::xdf::to_xdf(&model, s, &frames, &store.events(id)?, &store.clock_offsets(id)?)
            .map_err(anyhow::Error::msg)?,
    };
    std::fs::write(path, bytes).map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))?;
    Ok(frames.len())
}

/// `replay ...`; exits non-zero only on errors (a deviation is a result, not an error).
pub fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    let mut store = open(&args.db)?;
    let session = store::find_session(store.as_mut(), &args.session)?;
    let frames = store.frames(&args.session)?;
    let beta = store.run(&session.session.run_id)?.map_or(0.7, |(beta, _)| beta);
    drop(store);
    // By default what it was recorded with: the model (a joystick session: its clips) from models/.
    let joystick = session.session.condition == Condition::Joystick.as_str();
    let recorded = Path::new("models").join(&session.session.model_name);
    let model_path = match (&args.model, joystick) {
        (Some(path), _) => path.clone(),
        (None, true) => PathBuf::from(SERVED_MODEL),
        (None, false) => recorded.clone(),
    };
    let model = Model::load(&model_path, args.ort_lib.as_deref(), 1)?;
    let (replay_model, mut report) = if joystick {
        let path = (args.clips.clone())
            .or_else(|| args.model.as_ref().map(|m| m.with_file_name("joystick-clips.json.gz")))
            .unwrap_or(recorded);
        let set = ClipSet::load(&path)?;
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("joystick-clips").to_owned();
        let mut clips = ClipSource::new(&set, &name, model.max_turn_rad);
        let replay_model = format!("{} {}", clips.info().model.name, clips.info().model.hash);
        (replay_model, super::replay::replay_with(&mut clips, Condition::Joystick, &frames))
    } else {
        let replay_model = format!("{} {}", model.name, model.manifest_sha256);
        let mut engine = Engine::new(model, EngineOptions { smoothing_beta: beta, ..EngineOptions::default() });
        (replay_model, super::replay::replay(&mut engine, &frames))
    };
    report.session_id = args.session.clone();
    report.mode = session.session.mode.clone();
    report.recorded_model = format!("{} {}", session.session.model_name, session.session.model_hash);
    report.replay_model = replay_model;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.describe());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_are_shown_in_utc() {
        assert_eq!(time_of(0), "1970-01-01 00:00:00");
        assert_eq!(time_of(1_797_115_150_446), "2026-12-12 22:39:10");
    }

    #[test]
    fn client_supplied_names_cannot_drive_the_terminal() {
        assert_eq!(terminal_safe("P01", 12), "P01");
        assert_eq!(terminal_safe("\u{1b}[2J\u{1b}]0;x\u{7}", 40), "\\u{1b}[2J\\u{1b}]0;x\\u{7}");
        assert_eq!(terminal_safe("a\nforged row\r", 40), "a\\u{a}forged row\\u{d}");
        assert_eq!(terminal_safe("\u{202e}txt.exe", 40), "\\u{202e}txt.exe");
        assert_eq!(terminal_safe("\u{9b}31m", 40), "\\u{9b}31m", "a C1 control introducer too");
        assert_eq!(terminal_safe("Zoë 🙂", 12), "Zoë 🙂", "ordinary text is left alone");
        assert_eq!(terminal_safe("\u{1b}\u{1b}", 5).chars().count(), 5, "cut after escaping");
    }
}
