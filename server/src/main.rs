//! `touchwalker-server`: the motion server and its tools.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use touchwalker_server::runtime::{Engine, EngineOptions, Model};
use touchwalker_server::tools::{bench, dataset, eval, traces};
use touchwalker_server::{record, serve};

/// The trained (float) model the tools (`eval`, `bench`, `dataset`) use unless told otherwise;
/// `serve` runs its int8 copy ([`touchwalker_server::serve::config::SERVED_MODEL`]).
const DEFAULT_MODEL: &str = "models/motionnet.onnx";

#[derive(Parser)]
#[command(name = "touchwalker-server", version, about = "TouchWalker motion server and tools")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a model autoregressively on clips and report FCPE, FCTE, MPJPE and FS; or, with
    /// --traces, replay touch traces and report how the avatar follows the fingers.
    Eval {
        /// The ONNX model (its sidecar <name>.json beside it).
        #[arg(long, default_value = DEFAULT_MODEL)]
        model: PathBuf,
        /// BVH files or directories.
        #[arg(long, required_unless_present = "traces", conflicts_with = "traces", num_args = 1..)]
        bvh: Vec<PathBuf>,
        /// Touch traces (.jsonl files or directories, docs/touch-trace.md) to replay instead of clips.
        #[arg(long, num_args = 1..)]
        traces: Vec<PathBuf>,
        /// Skeleton profile.
        #[arg(long, default_value = "bandai")]
        profile: String,
        /// `validation`: only the files the model's sidecar lists as held out; `all`: every file.
        #[arg(long, default_value = "validation")]
        split: String,
        /// Write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write per-clip (or per-trace) SVG plots into this directory.
        #[arg(long, alias = "plot")]
        plots: Option<PathBuf>,
        /// Smoothing weight of the new prediction (1 disables smoothing).
        #[arg(long, default_value_t = 0.7)]
        beta: f32,
        /// Start every step from the clip's own history (one-step error) instead of the model's.
        #[arg(long)]
        teacher_forced: bool,
        /// Foot locking, 0..=1: how much of the root's step planted fingers (stance feet) decide
        /// (0: the model's own step, the runtime before foot locking).
        #[arg(long, default_value_t = 1.0)]
        foot_lock: f32,
        /// Leave out the standing rule (a hand lifted longer than a running flight comes to a stand).
        #[arg(long)]
        no_stand: bool,
        /// Record the overall and per-content figures in the model's sidecar (`metrics.autoregressive`).
        #[arg(long)]
        record: bool,
        /// The ONNX Runtime library (default: ORT_DYLIB_PATH, then .ort/lib/).
        #[arg(long)]
        ort_lib: Option<PathBuf>,
    },
    /// Benchmark the batched step: µs per session-frame for several session counts.
    Bench {
        /// The ONNX model.
        #[arg(long, default_value = DEFAULT_MODEL)]
        model: PathBuf,
        /// Session counts.
        #[arg(long, num_args = 1.., default_values_t = [1usize, 8, 64, 256, 1024])]
        sessions: Vec<usize>,
        /// Ticks per session count.
        #[arg(long, default_value_t = 200)]
        frames: usize,
        /// Threads for ONNX Runtime.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Write the rows as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// The ONNX Runtime library.
        #[arg(long)]
        ort_lib: Option<PathBuf>,
    },
    /// Run the motion server: WebSocket sessions on /ws, /healthz, /metrics (see docs/protocol.md)
    /// and the web client at /.
    ///
    /// Settings come from defaults, then --config, then TOUCHWALKER_* environment variables
    /// (e.g. TOUCHWALKER_STUDY_TOKEN, TOUCHWALKER_MAX_SESSIONS), then these flags.
    Serve(ServeArgs),
    /// Recorded sessions: list, export (BVH, CSV, touch trace), benchmark the recorder.
    Recordings {
        #[command(subcommand)]
        command: record::cli::RecordingsCommand,
    },
    /// Re-run a recorded session's inputs through a model and report how far the poses differ.
    Replay(record::cli::ReplayArgs),
    /// Training data from motion capture.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
    /// The virtual-joystick baseline (the study's comparison condition).
    Baseline {
        #[command(subcommand)]
        command: BaselineCommand,
    },
}

#[derive(Subcommand)]
enum BaselineCommand {
    /// Cut one looped gait cycle per clip kind (walk, walk-back, walk-left, walk-right, run, dash)
    /// out of BVH files, posed on the model's skeleton, into the clip file `serve` plays.
    Build {
        /// One BVH file per kind (its content is read from the Bandai-Namco file name).
        #[arg(long, required = true, num_args = 1..)]
        bvh: Vec<PathBuf>,
        /// A BVH file whose stillest frame with both feet down is the standing pose [default:
        /// the walk clip].
        #[arg(long)]
        idle: Option<PathBuf>,
        /// Skeleton profile.
        #[arg(long, default_value = "bandai")]
        profile: String,
        /// The model whose sidecar gives the skeleton and contact thresholds.
        #[arg(long, default_value = DEFAULT_MODEL)]
        model: PathBuf,
        /// The clip file to write (gzip-compressed JSON).
        #[arg(long, default_value = touchwalker_server::serve::baseline::DEFAULT_CLIPS)]
        out: PathBuf,
    },
}

// `serve`'s flags; each one given overrides the config file and the environment.
#[derive(clap::Args)]
struct ServeArgs {
    /// A TOML file of settings (flat keys; docs/serve.toml lists them all).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Address to listen on [default: 127.0.0.1:8620].
    #[arg(long)]
    listen: Option<String>,
    /// The ONNX model [default: models/motionnet-int8.onnx].
    #[arg(long)]
    model: Option<PathBuf>,
    /// The ONNX Runtime library.
    #[arg(long)]
    ort_lib: Option<PathBuf>,
    /// Inference threads (a large batch is split across them) [default: 2].
    #[arg(long)]
    threads: Option<usize>,
    /// Network threads [default: 1].
    #[arg(long)]
    network_threads: Option<usize>,
    /// Most sessions at once [default: 64].
    #[arg(long)]
    max_sessions: Option<usize>,
    /// A browser origin allowed to connect (repeatable; `*` for any).
    #[arg(long)]
    allow_origin: Vec<String>,
    /// error, warn, info, debug or trace [default: info].
    #[arg(long)]
    log_level: Option<String>,
    /// The built web client served at / [default: build/web].
    #[arg(long)]
    web_dir: Option<PathBuf>,
    /// The scene files served at /scenes/ [default: scenes].
    #[arg(long)]
    scenes_dir: Option<PathBuf>,
    /// Record every session here: a SQLite file or a postgres:// URL [default: recording.db].
    #[arg(long, conflicts_with = "no_record")]
    record: Option<String>,
    /// Do not record sessions.
    #[arg(long)]
    no_record: bool,
    /// Run a study (docs/study.md): its dashboard at /study/, participants' join links.
    #[arg(long)]
    study: Option<PathBuf>,
    /// Publish every session as Lab Streaming Layer streams (docs/lsl.md).
    #[arg(long)]
    lsl: bool,
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Build MotionNet training tensors and their manifest from BVH clips.
    Build {
        /// BVH files (.bvh, .bvh.gz) or directories of them.
        #[arg(long, required = true, num_args = 1..)]
        bvh: Vec<PathBuf>,
        /// Skeleton profile: `bandai`, `lafan1` or a .toml file.
        #[arg(long, default_value = "bandai")]
        profile: String,
        /// Output directory (dataset.safetensors + manifest.json).
        #[arg(long)]
        out: PathBuf,
        /// Also add a left/right mirrored copy of every clip.
        #[arg(long)]
        mirror: bool,
        /// Also add samples from this model's autoregressive rollout of every clip (training
        /// against drift).
        #[arg(long)]
        rollout_model: Option<PathBuf>,
    },
    /// Print the feature layout for the skeleton of a BVH file.
    Layout {
        /// A BVH file whose skeleton to lay out.
        #[arg(long)]
        bvh: PathBuf,
        /// Skeleton profile.
        #[arg(long, default_value = "bandai")]
        profile: String,
    },
}

/// `serve`: the config file and the flags given, as settings keys and values.
fn serve_flags(args: ServeArgs) -> (Option<PathBuf>, Vec<(&'static str, toml::Value)>) {
    let ServeArgs {
        config,
        listen,
        model,
        ort_lib,
        threads,
        network_threads,
        max_sessions,
        allow_origin,
        log_level,
        web_dir,
        scenes_dir,
        record,
        no_record,
        study,
        lsl,
    } = args;
    let text = |v: String| toml::Value::String(v);
    let path = |p: PathBuf| toml::Value::String(p.display().to_string());
    let count = |n: usize| toml::Value::Integer(i64::try_from(n).unwrap_or(i64::MAX));
    let mut flags: Vec<(&str, toml::Value)> = Vec::new();
    flags.extend(listen.map(|v| ("listen", text(v))));
    flags.extend(model.map(|v| ("model", path(v))));
    flags.extend(ort_lib.map(|v| ("ort_lib", path(v))));
    flags.extend(threads.map(|v| ("threads", count(v))));
    flags.extend(network_threads.map(|v| ("network_threads", count(v))));
    flags.extend(max_sessions.map(|v| ("max_sessions", count(v))));
    flags.extend(log_level.map(|v| ("log_level", text(v))));
    flags.extend(web_dir.map(|v| ("web_dir", path(v))));
    flags.extend(scenes_dir.map(|v| ("scenes_dir", path(v))));
    flags.extend(record.map(|v| ("record", text(v))));
    flags.extend(no_record.then(|| ("record", text("off".into()))));
    flags.extend(study.map(|v| ("study", path(v))));
    flags.extend(lsl.then_some(("lsl", toml::Value::Boolean(true))));
    if !allow_origin.is_empty() {
        flags.push(("allowed_origins", toml::Value::Array(allow_origin.into_iter().map(text).collect())));
    }
    (config, flags)
}

/// `serve`: merge the settings, start logging and the runtime, serve until a signal.
fn serve(file: Option<PathBuf>, flags: Vec<(&str, toml::Value)>) -> anyhow::Result<()> {
    let config = serve::Config::load(file.as_deref(), std::env::vars(), flags)?;
    let level = serve::config::tracing_level(&config.log_level).unwrap_or(tracing::Level::INFO);
    tracing_subscriber::fmt()
        .with_max_level(level)
        .with_target(false)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    // A thread out of work first waits `network_coalesce_us`: inputs arriving meanwhile (one per
    // session per tick, each its own wake-up otherwise) are read together (docs/performance.md).
    let coalesce = std::time::Duration::from_micros(config.network_coalesce_us);
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(config.network_threads)
        .on_thread_park(move || {
            if !coalesce.is_zero() {
                std::thread::sleep(coalesce);
            }
        })
        .enable_all()
        .build()?
        .block_on(touchwalker_server::serve_command::serve_recorded(config))
}

/// `dataset build`: the tensors and manifest, then a summary for people.
fn dataset_build(options: dataset::BuildOptions) -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let summary = dataset::build(&options)?;
    print!("{}", summary.describe());
    println!("wrote {} in {:.1} s", options.out_dir.display(), started.elapsed().as_secs_f32());
    Ok(())
}

/// `dataset layout`: the feature layout for the skeleton of one BVH file.
fn dataset_layout(bvh: &Path, profile: &str) -> anyhow::Result<()> {
    let profile = touchwalker_motion::SkeletonProfile::resolve(profile)?;
    let motion = profile.motion_from_bvh(&touchwalker_motion::read_bvh_file(bvh)?)?;
    print!("{}", touchwalker_motion::FeatureLayout::new(&motion.skeleton.names).describe());
    Ok(())
}

/// `baseline build`: the clip file, then one line per clip.
fn baseline_build(
    bvh: Vec<PathBuf>,
    idle: Option<PathBuf>,
    profile: String,
    model: &Path,
    out: &Path,
) -> anyhow::Result<()> {
    use touchwalker_server::serve::baseline::clips;
    let name = |p: &PathBuf| p.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_owned();
    let sources: Vec<String> = bvh.iter().map(name).collect();
    let built_by = format!(
        "touchwalker-server baseline build --profile {profile} --model {}{} --bvh {}",
        model.display(),
        idle.as_ref().map(|p| format!(" --idle {}", name(p))).unwrap_or_default(),
        sources.join(" ")
    );
    let options = clips::BuildOptions { inputs: bvh, idle, profile, sidecar: model.with_extension("json"), built_by };
    let set = clips::build(&options)?;
    set.save(out)?;
    print!("{}", clips::describe(&set));
    let bytes = std::fs::metadata(out).map(|m| m.len()).unwrap_or(0);
    println!("wrote {} ({} clips, {:.0} KB)", out.display(), set.clips.len() + 1, bytes as f64 / 1024.0);
    Ok(())
}

/// What `eval` was asked for, besides the model and the runtime library.
struct EvalRequest {
    bvh: Vec<PathBuf>,
    traces: Vec<PathBuf>,
    profile: String,
    split: String,
    json: Option<PathBuf>,
    plots: Option<PathBuf>,
    beta: f32,
    teacher_forced: bool,
    record: bool,
    foot_lock: f32,
    no_stand: bool,
}

/// `eval`: the model on the clips, the table, and the JSON, plots and sidecar record asked for.
fn eval(model_path: &Path, ort_lib: Option<&Path>, request: EvalRequest) -> anyhow::Result<()> {
    let model = Model::load(model_path, ort_lib, 2)?;
    let only = match request.split.as_str() {
        "validation" => Some(model.validation_files.clone()),
        "all" => None,
        other => anyhow::bail!("--split must be `validation` or `all`, not `{other}`"),
    };
    if !(0.0..=1.0).contains(&request.foot_lock) {
        anyhow::bail!("--foot-lock must be between 0 and 1, not {}", request.foot_lock);
    }
    let options = EngineOptions {
        smoothing_beta: request.beta,
        foot_lock: request.foot_lock,
        stand_after_steps: if request.no_stand { None } else { EngineOptions::default().stand_after_steps },
    };
    let mut engine = Engine::new(model, options);
    if !request.traces.is_empty() {
        return eval_traces(&mut engine, &request);
    }
    let report = eval::evaluate(
        &mut engine,
        &request.bvh,
        &request.profile,
        only.as_deref(),
        request.plots.as_deref(),
        request.teacher_forced,
    )?;
    print!("{}", report.table());
    if let Some(path) = request.json {
        std::fs::write(&path, serde_json::to_string_pretty(&report)? + "\n")?;
        println!("wrote {}", path.display());
    }
    if let Some(dir) = request.plots {
        println!("plots in {}", dir.display());
    }
    if request.record {
        let sidecar_path = model_path.with_extension("json");
        eval::record(&sidecar_path, &report, &request.split)?;
        println!("recorded in {}", sidecar_path.display());
    }
    Ok(())
}

/// `eval --traces`: the traces replayed, the table, and the JSON and plots asked for.
fn eval_traces(engine: &mut Engine, request: &EvalRequest) -> anyhow::Result<()> {
    let files = traces::collect_traces(&request.traces)?;
    let runtime = engine.options.describe();
    let report = traces::evaluate_traces(engine, &files, request.plots.as_deref(), &runtime)?;
    print!("{}", report.table());
    if let Some(path) = &request.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)? + "\n")?;
        println!("wrote {}", path.display());
    }
    if let Some(dir) = &request.plots {
        println!("plots in {}", dir.display());
    }
    Ok(())
}

/// `bench`: the step benchmark per session count, as a table and optionally JSON.
fn bench(
    model: &Path,
    ort_lib: Option<&Path>,
    sessions: Vec<usize>,
    frames: usize,
    threads: usize,
    json: Option<PathBuf>,
) -> anyhow::Result<()> {
    let mut engine = Engine::new(Model::load(model, ort_lib, threads)?, EngineOptions::default());
    let mut rows = Vec::new();
    for n in sessions {
        let row = bench::bench(&mut engine, n, frames, n <= 256);
        eprintln!("{n} sessions: {:.1} µs per session-frame (median)", row.total_us_median);
        rows.push(row);
    }
    let machine = bench::machine_description();
    print!("{}", bench::table(&rows, &machine));
    if let Some(path) = json {
        let doc = serde_json::json!({ "machine": machine, "threads": threads, "rows": rows });
        std::fs::write(&path, serde_json::to_string_pretty(&doc)? + "\n")?;
    }
    Ok(())
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Serve(args) => {
            let (config, flags) = serve_flags(args);
            serve(config, flags)
        }
        Command::Dataset { command: DatasetCommand::Build { bvh, profile, out, mirror, rollout_model } } => {
            dataset_build(dataset::BuildOptions {
                inputs: bvh,
                profile,
                out_dir: out,
                mirror,
                progress: true,
                rollout_model,
            })
        }
        Command::Dataset { command: DatasetCommand::Layout { bvh, profile } } => dataset_layout(&bvh, &profile),
        Command::Baseline { command: BaselineCommand::Build { bvh, idle, profile, model, out } } => {
            baseline_build(bvh, idle, profile, &model, &out)
        }
        Command::Eval {
            model,
            bvh,
            traces,
            profile,
            split,
            json,
            plots,
            beta,
            teacher_forced,
            foot_lock,
            no_stand,
            record,
            ort_lib,
        } => {
            let request = EvalRequest {
                bvh,
                traces,
                profile,
                split,
                json,
                plots,
                beta,
                teacher_forced,
                record,
                foot_lock,
                no_stand,
            };
            eval(&model, ort_lib.as_deref(), request)
        }
        Command::Bench { model, sessions, frames, threads, json, ort_lib } => {
            bench(&model, ort_lib.as_deref(), sessions, frames, threads, json)
        }
        Command::Recordings { command } => record::cli::recordings(command),
        Command::Replay(args) => record::cli::replay(args),
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
