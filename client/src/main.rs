//! `touchwalker-client`: the scripted finger-walking client. `bot` runs concurrent sessions
//! against a server and reports latency and pose rate; `trace` writes a synthesized gait as a
//! touch-trace file (`docs/touch-trace.md`) for replay with `bot --trace`.

#[cfg(target_arch = "wasm32")]
fn main() {}

#[cfg(not(target_arch = "wasm32"))]
fn main() -> std::process::ExitCode {
    cli::main()
}

#[cfg(not(target_arch = "wasm32"))]
mod cli {
    use std::io::Write as _;
    use std::path::PathBuf;
    use std::process::ExitCode;
    use std::sync::Arc;

    use anyhow::{Context as _, bail};
    use clap::{Parser, Subcommand, ValueEnum};
    use touchwalker_client::gait::{Gait, GaitSynth};
    use touchwalker_client::native::bot::{self, BotOptions, BotReport, TouchSource};
    use touchwalker_client::native::task_bot::{self, TaskBotOptions};
    use touchwalker_client::proto::{Condition, Encoding};
    use touchwalker_client::timing::SendAt;
    use touchwalker_client::trace::{TouchTrace, TraceHeader};
    use touchwalker_client::ui::TouchRegion;

    #[derive(Parser)]
    #[command(version, about = "TouchWalker's scripted finger-walking client")]
    struct Cli {
        #[command(subcommand)]
        command: Command,
    }

    #[derive(Subcommand)]
    enum Command {
        /// Runs concurrent finger-walking sessions against a server and reports latency.
        Bot(BotArgs),
        /// Writes a synthesized gait as a touch-trace file.
        Trace(TraceArgs),
        /// Measures this machine's floor for one WebSocket frame in and one out per session
        /// (loopback, blocking sockets, no model) and prints it as JSON.
        Floor {
            /// Connections.
            #[arg(long, default_value_t = 200)]
            sessions: usize,
            /// Rounds (each: every session's input in, its pose out).
            #[arg(long, default_value_t = 2000)]
            rounds: usize,
        },
    }

    #[derive(Clone, Copy, ValueEnum)]
    enum Wire {
        Msgpack,
        Json,
    }

    #[derive(clap::Args)]
    struct BotArgs {
        /// The server's session URL.
        #[arg(long, default_value = "ws://127.0.0.1:8620/ws")]
        url: String,
        /// The study token (if the server requires one; default: $TOUCHWALKER_STUDY_TOKEN).
        #[arg(long)]
        token: Option<String>,
        /// The gait: walk, run, side, back, turn or mixed.
        #[arg(long, default_value = "walk")]
        gait: Gait,
        /// Replay this touch trace instead of a gait.
        #[arg(long, conflicts_with = "gait")]
        trace: Option<PathBuf>,
        /// Concurrent sessions.
        #[arg(long, default_value_t = 1)]
        sessions: usize,
        /// Seconds each session walks.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Lockstep sessions (one pose per input) instead of realtime.
        #[arg(long)]
        lockstep: bool,
        /// Inputs per second per session.
        #[arg(long, default_value_t = 30.0)]
        input_hz: f64,
        /// When each realtime session sends: `interval` (every 1/input-hz on its own clock),
        /// `random` (once per interval at a random moment) or `just-in-time` (a lead before each
        /// deadline the poses name in `next_input_by_ms`).
        #[arg(long, default_value = "interval")]
        send_at: SendAt,
        /// The wire encoding.
        #[arg(long, value_enum, default_value = "msgpack")]
        encoding: Wire,
        /// Spread the sessions' starts over this many seconds.
        #[arg(long, default_value_t = 0.0)]
        ramp_secs: f64,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Put every latency measurement in the JSON report (for plots).
        #[arg(long, requires = "json")]
        samples: bool,
        /// The study condition: `touchwalker` (the gait's fingers through TouchWalker-UI) or
        /// `joystick` (the movement stick along the gait's path).
        #[arg(long, default_value = "touchwalker")]
        condition: Condition,
        /// Put every input and pose (with world foot points) of each session in the JSON report,
        /// for scripts/compare-conditions.py.
        #[arg(long, requires = "json")]
        tracks: bool,
        /// Play a study task instead of walking a gait: a task id from the server's
        /// /scenes/tasks.json (`tutorial`, `t1`, `t2`) or one stage (`s3`); reports its metrics
        /// (docs/tasks.md). Lockstep, one session.
        #[arg(long, conflicts_with_all = ["trace", "sessions", "lockstep", "tracks", "samples"])]
        task: Option<String>,
        /// With --task: varies the bot's pace, first step and precision.
        #[arg(long, default_value_t = 1, requires = "task")]
        seed: u64,
        /// With --task: give up on a stage after this many (simulated) seconds.
        #[arg(long, default_value_t = 180.0, requires = "task")]
        max_stage_secs: f64,
        /// With --task: the participant label in the hello [default: bot-seed-SEED]; a study
        /// participant's token names its own.
        #[arg(long, requires = "task")]
        participant: Option<String>,
    }

    #[derive(clap::Args)]
    struct TraceArgs {
        /// The gait.
        #[arg(long, default_value = "walk")]
        gait: Gait,
        /// Length (s).
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Snapshots per second.
        #[arg(long, default_value_t = 60.0)]
        hz: f64,
        /// The file to write (JSON Lines).
        #[arg(long)]
        out: PathBuf,
    }

    pub fn main() -> ExitCode {
        let cli = Cli::parse();
        let result = match cli.command {
            Command::Bot(args) => run_bot(args),
            Command::Trace(args) => write_trace(&args),
            Command::Floor { sessions, rounds } => touchwalker_client::native::floor::run(sessions, rounds)
                .and_then(|report| Ok(serde_json::to_string_pretty(&report)?))
                .map(|json| {
                    println!("{json}");
                    ExitCode::SUCCESS
                }),
        };
        match result {
            Ok(code) => code,
            Err(e) => {
                eprintln!("touchwalker-client: error: {e:#}");
                ExitCode::FAILURE
            }
        }
    }

    fn run_bot(args: BotArgs) -> anyhow::Result<ExitCode> {
        if let Some(task) = args.task.clone() {
            return run_task_bot(args, task);
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if args.sessions == 0
            || !positive(args.seconds)
            || !positive(args.input_hz)
            || !(positive(args.ramp_secs) || args.ramp_secs == 0.0)
        {
            bail!("--sessions, --seconds and --input-hz must be positive and --ramp-secs not negative");
        }
        let touches = match &args.trace {
            Some(path) => TouchSource::Trace(Arc::new(TouchTrace::from_path(path)?)),
            None => TouchSource::Gait(args.gait),
        };
        let options = BotOptions {
            url: args.url,
            token: args.token.or_else(|| std::env::var("TOUCHWALKER_STUDY_TOKEN").ok()),
            touches,
            sessions: args.sessions,
            seconds: args.seconds,
            lockstep: args.lockstep,
            input_hz: args.input_hz,
            send_at: args.send_at,
            encoding: match args.encoding {
                Wire::Msgpack => Encoding::MessagePack,
                Wire::Json => Encoding::Json,
            },
            ramp_secs: args.ramp_secs,
            keep_samples: args.samples,
            condition: args.condition,
            keep_tracks: args.tracks,
        };
        let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
        let report = runtime.block_on(bot::run(options, |line| {
            eprint!("\r{line}   ");
            let _ = std::io::stderr().flush();
        }));
        eprintln!();
        print_report(&report);
        if let Some(path) = &args.json {
            let json = serde_json::to_string_pretty(&report)?;
            std::fs::write(path, json + "\n").with_context(|| format!("writing {}", path.display()))?;
            println!("report written to {}", path.display());
        }
        let connected = report.per_session.iter().any(|s| !s.session_id.is_empty());
        Ok(if connected { ExitCode::SUCCESS } else { ExitCode::FAILURE })
    }

    fn run_task_bot(args: BotArgs, task: String) -> anyhow::Result<ExitCode> {
        let options = TaskBotOptions {
            url: args.url,
            token: args.token.or_else(|| std::env::var("TOUCHWALKER_STUDY_TOKEN").ok()),
            task,
            condition: args.condition,
            seed: args.seed,
            encoding: match args.encoding {
                Wire::Msgpack => Encoding::MessagePack,
                Wire::Json => Encoding::Json,
            },
            max_stage_secs: args.max_stage_secs,
            participant: args.participant,
        };
        let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
        let report = runtime.block_on(task_bot::run(&options))?;
        println!(
            "task {} ({}, seed {}) against {} (bot on {})",
            report.task, report.condition, report.seed, report.url, report.machine
        );
        println!(
            "{:>12} {:>5} {:>8} {:>6} {:>6} {:>8} {:>8} {:>7} {:>9} {:>9}",
            "stage", "done", "time s", "falls", "water", "buttons", "collide", "speed s", "footholds", "landed"
        );
        for s in &report.stages {
            let m = &s.metrics;
            println!(
                "{:>12} {:>5} {:>8.1} {:>6} {:>6} {:>8} {:>8} {:>7.2} {:>9} {:>9}",
                m.stage,
                if s.completed { "yes" } else { "NO" },
                m.completion_time_s.unwrap_or(f64::NAN),
                m.falls,
                m.water_contacts,
                m.button_presses,
                m.collisions,
                m.speed_violation_s(),
                s.footholds_planned,
                s.footholds_landed
            );
        }
        for e in &report.errors {
            println!("       server: {e}");
        }
        if let Some(path) = &args.json {
            let json = serde_json::to_string_pretty(&report)?;
            std::fs::write(path, json + "\n").with_context(|| format!("writing {}", path.display()))?;
            println!("report written to {}", path.display());
        }
        Ok(if report.completed { ExitCode::SUCCESS } else { ExitCode::from(2) })
    }

    fn print_report(report: &BotReport) {
        println!(
            "{} {} session(s), {} for {} s against {} (bot on {}; inputs sent: {})",
            report.sessions, report.mode, report.touches, report.seconds, report.url, report.machine, report.send_at
        );
        println!(
            "{:>4} {:>10} {:>6} {:>7} {:>8} {:>8} {:>8} {:>7} {:>6} {:>5} {:>7} {:>6}",
            "#",
            "session",
            "poses",
            "rate/s",
            "p50 ms",
            "p95 ms",
            "p99 ms",
            "missed",
            "late",
            "drop",
            "reconn",
            "errors"
        );
        for s in &report.per_session {
            let id: String = s.session_id.chars().take(10).collect();
            println!(
                "{:>4} {:>10} {:>6} {:>7.1} {:>8.1} {:>8.1} {:>8.1} {:>7} {:>6} {:>5} {:>7} {:>6}",
                s.index,
                id,
                s.poses,
                s.pose_rate_hz,
                s.latency_ms.p50,
                s.latency_ms.p95,
                s.latency_ms.p99,
                s.missed_ticks,
                s.late_poses,
                s.dropped_poses,
                s.reconnects,
                s.errors
            );
            for message in &s.error_messages {
                println!("       error: {message}");
            }
        }
        let l = report.latency_ms;
        println!(
            "overall: latency p50 {:.1} ms, p95 {:.1} ms, p99 {:.1} ms (max {:.1}, n={}); {:.1}% of expected poses; \
             {:.1} poses/s per session; missed {}, late {}, dropped {}, reconnects {}, errors {}",
            l.p50,
            l.p95,
            l.p99,
            l.max,
            l.count,
            100.0 * report.pose_ratio,
            report.pose_rate_hz,
            report.missed_ticks,
            report.late_poses,
            report.dropped_poses,
            report.reconnects,
            report.errors
        );
        if report.send_at == "just-in-time" {
            let (hit, miss) = (report.inputs_on_time, report.inputs_missed_tick);
            println!(
                "just in time: {hit} inputs made the tick they aimed at, {miss} missed it ({:.1} %)",
                100.0 * miss as f64 / (hit + miss).max(1) as f64
            );
        }
        match &report.server {
            Some(s) => println!(
                "server: {} ticks, p50 <= {} ms, p99 <= {} ms, {} skipped, {} poses dropped",
                s.ticks,
                s.tick_p50_ms_at_most.map_or("?".into(), |v| format!("{v:.1}")),
                s.tick_p99_ms_at_most.map_or("> 1000".into(), |v| format!("{v:.1}")),
                s.ticks_skipped,
                s.dropped_poses
            ),
            None => println!("server: /metrics not available"),
        }
    }

    fn write_trace(args: &TraceArgs) -> anyhow::Result<ExitCode> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(args.seconds) || !positive(args.hz) {
            bail!("--seconds and --hz must be positive");
        }
        let region = TouchRegion::default();
        let synth = GaitSynth::new(args.gait, region);
        let trace =
            TouchTrace { header: Some(TraceHeader::for_region(&region)), frames: synth.frames(args.hz, args.seconds) };
        std::fs::write(&args.out, trace.to_jsonl()).with_context(|| format!("writing {}", args.out.display()))?;
        println!(
            "wrote {} snapshots ({} s of {}) to {}",
            trace.frames.len(),
            args.seconds,
            args.gait,
            args.out.display()
        );
        Ok(ExitCode::SUCCESS)
    }
}
