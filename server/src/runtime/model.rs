//! Loading MotionNet: ONNX Runtime found and loaded dynamically (never a panic when it is missing
//! or wrong), the ONNX graph, and its JSON sidecar checked against this build's feature layout.
//! Running it: each inference thread has a single-threaded ort session of its own (no thread pool
//! that wakes per graph node, nothing running between steps); a batch runs on the caller's thread
//! alone unless one thread would take longer than [`SPLIT_ABOVE`], then it is split across them.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use ort::session::Session;
use ort::value::TensorRef;
use touchwalker_motion::Skeleton;
use touchwalker_motion::contact::ContactThresholds;
use touchwalker_motion::contract::ModelSidecar;
use touchwalker_motion::features::{FeatureLayout, FrameState, HISTORY};
use touchwalker_motion::profile::JointRoles;

/// The ONNX Runtime version the project's set-up extracts (`scripts/setup.sh`).
pub const ORT_LIBRARY_NAME: &str = "libonnxruntime.so.1.31.1";

/// Why a model could not be loaded or run.
#[derive(Debug, thiserror::Error)]
#[allow(missing_docs)] // variant fields named for what they hold
pub enum ModelError {
    /// No ONNX Runtime library where we looked.
    #[error(
        "ONNX Runtime library not found (looked in: {looked}); run scripts/setup.sh, or pass --ort-lib or set ORT_DYLIB_PATH"
    )]
    LibraryMissing {
        /// Paths tried.
        looked: String,
    },
    /// The library exists but could not be loaded.
    #[error("cannot load ONNX Runtime from {path}: {message}")]
    LibraryBroken {
        path: String,
        /// The loader's words.
        message: String,
    },
    /// The model files are missing or unreadable.
    #[error("model {path}: {message}")]
    Files { path: String, message: String },
    /// The model was trained with a different feature layout.
    #[error("model {path} does not match this server's feature code: {message}")]
    LayoutMismatch {
        path: String,
        /// Which side differs.
        message: String,
    },
    /// ONNX Runtime failed.
    #[error("inference failed: {0}")]
    Inference(String),
}

/// The candidate library paths in order: `--ort-lib`, `ORT_DYLIB_PATH`, then `.ort/lib/` in the
/// working directory or above the executable (where the set-up puts it).
pub fn ort_library_candidates(explicit: Option<&Path>) -> Vec<PathBuf> {
    if let Some(path) = explicit {
        return vec![path.to_path_buf()];
    }
    if let Some(path) = std::env::var_os("ORT_DYLIB_PATH") {
        return vec![PathBuf::from(path)];
    }
    let mut roots: Vec<PathBuf> = std::env::current_dir().into_iter().collect();
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).map(Path::to_path_buf));
    }
    let mut candidates: Vec<PathBuf> = Vec::new();
    for root in roots {
        let candidate = root.join(".ort/lib").join(ORT_LIBRARY_NAME);
        if !candidates.contains(&candidate) {
            candidates.push(candidate);
        }
    }
    candidates
}

/// The ONNX Runtime library to load, or a clear error naming where we looked.
pub fn resolve_ort_library(explicit: Option<&Path>) -> Result<PathBuf, ModelError> {
    let candidates = ort_library_candidates(explicit);
    candidates.iter().find(|p| p.is_file()).cloned().ok_or_else(|| ModelError::LibraryMissing {
        looked: candidates.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "),
    })
}

/// The process's one ONNX Runtime: the library it was loaded from, and the environment or why not.
static ENVIRONMENT: OnceLock<(PathBuf, Result<ort::environment::Environment, String>)> = OnceLock::new();

/// Loads ONNX Runtime once per process (later calls reuse the first library, or its error).
fn environment(explicit: Option<&Path>) -> Result<&'static ort::environment::Environment, ModelError> {
    let path = resolve_ort_library(explicit)?;
    let (loaded_from, loaded) = ENVIRONMENT.get_or_init(|| {
        let env = ort::init_from(&path)
            .map_err(|e| e.to_string())
            // Microsoft's builds send usage telemetry (DNS queries for mobile.events.data.microsoft.com,
            // seen by tests/lsl's strace): its events off here; its uploader obeys only the environment
            // variable ORT_DISABLE_TELEMETRY=1 (scripts/run.sh sets it; docs/lsl.md).
            .and_then(|builder| {
                builder.with_name("touchwalker").with_telemetry(false).build().map_err(|e| e.to_string())
            });
        (path.clone(), env)
    });
    loaded.as_ref().map_err(|message| ModelError::LibraryBroken {
        path: loaded_from.display().to_string(),
        message: message.clone(),
    })
}

/// Rows each inference thread takes at least: below twice this a batch runs on one thread (a
/// thread's hand-off costs more than it saves on a few rows).
pub const MIN_ROWS_PER_THREAD: usize = 48;

/// A batch is split only when one thread would take longer than this: a split costs CPU (a
/// thread per tick, two caches warming; 25-50 % more per row on the 2-core machine), so it is
/// spent only where the tick needs the time.
pub const SPLIT_ABOVE: Duration = Duration::from_millis(8);

/// A loaded MotionNet: one ort session per inference thread plus what its sidecar says about it.
pub struct Model {
    sessions: Vec<Session>,
    /// Each extra thread's output rows (reused between steps).
    chunk_outputs: Vec<Vec<f32>>,
    /// One thread's time per row (a running mean of the stepper thread's own runs), ns.
    row_cost_ns: f64,
    /// A batch one thread would run longer than this is split ([`SPLIT_ABOVE`]; zero: every
    /// batch with enough rows).
    pub split_above: Duration,
    /// `int8` when the sidecar records a quantization, else `fp32`.
    pub precision: &'static str,
    /// The feature layout (checked equal to this build's).
    pub layout: FeatureLayout,
    /// The skeleton the model poses.
    pub skeleton: Skeleton,
    /// Pelvis, hips, feet and toes.
    pub roles: JointRoles,
    /// Frames per second.
    pub fps: f32,
    /// Per-frame turning limit (the training data's 99th percentile), radians.
    pub max_turn_rad: f32,
    /// Contact thresholds the data was labelled with.
    pub contact: ContactThresholds,
    /// The k+1 frames a new session starts from, in its own avatar frame.
    pub seed: Vec<FrameState>,
    /// Model file name.
    pub name: String,
    /// The dataset manifest hash the sidecar records.
    pub manifest_sha256: String,
    /// Source files held out from training.
    pub validation_files: Vec<String>,
}

/// Checks a sidecar's layout and hash against this build's feature code; `Err` says what differs.
fn check_layout(theirs: &FeatureLayout, their_hash: &str) -> Result<(), String> {
    let ours = FeatureLayout::new(&theirs.joints);
    if their_hash != theirs.hash() {
        return Err(format!(
            "its sidecar's layout hash {their_hash} does not fit the layout it lists (hash {}): the sidecar was edited or is corrupt",
            theirs.hash()
        ));
    }
    if ours.hash() == their_hash && ours == *theirs {
        return Ok(());
    }
    let differs: Vec<String> = ours
        .input
        .iter()
        .chain(&ours.output)
        .filter(|s| !theirs.input.iter().chain(&theirs.output).any(|t| t == *s))
        .map(|s| format!("`{}` (here offset {} size {})", s.name, s.offset, s.size))
        .collect();
    Err(format!(
        "the model was trained on layout v{} hash {their_hash}, this server builds v{} hash {}; segments that differ here: {}",
        theirs.version,
        ours.version,
        ours.hash(),
        if differs.is_empty() { "none (descriptions or joints differ)".into() } else { differs.join(", ") }
    ))
}

impl Model {
    /// Loads `onnx_path` and `<same name>.json`, with ONNX Runtime from `ort_lib` or the defaults,
    /// for `threads` inference threads.
    pub fn load(onnx_path: &Path, ort_lib: Option<&Path>, threads: usize) -> Result<Self, ModelError> {
        let shown = onnx_path.display().to_string();
        let files = |message: String| ModelError::Files { path: shown.clone(), message };
        if !onnx_path.is_file() {
            return Err(files("no such file".into()));
        }
        let sidecar_path = onnx_path.with_extension("json");
        let text = std::fs::read_to_string(&sidecar_path)
            .map_err(|e| files(format!("cannot read its sidecar {}: {e}", sidecar_path.display())))?;
        let sidecar = ModelSidecar::from_json(&text)
            .map_err(|e| files(format!("sidecar {} is not valid: {e}", sidecar_path.display())))?;
        let m = sidecar.manifest;
        check_layout(&m.layout, &m.layout_hash)
            .map_err(|message| ModelError::LayoutMismatch { path: shown.clone(), message })?;
        let skeleton = m.skeleton.skeleton();
        if m.seed.frames.len() != HISTORY {
            return Err(files(format!("sidecar has {} seed frames, {HISTORY} needed", m.seed.frames.len())));
        }
        let env = environment(ort_lib)?;
        let sessions = (0..threads.max(1))
            .map(|_| {
                single_threaded_session(env, onnx_path).map_err(|e| files(format!("ONNX Runtime cannot open it: {e}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            chunk_outputs: vec![Vec::new(); sessions.len() - 1],
            sessions,
            row_cost_ns: 0.0,
            split_above: SPLIT_ABOVE,
            precision: if sidecar.quantization.is_some() { "int8" } else { "fp32" },
            layout: m.layout,
            skeleton,
            roles: m.skeleton.roles,
            fps: m.fps,
            max_turn_rad: m.turn_rad_per_frame.p99,
            contact: m.contact.thresholds,
            seed: m.seed.frames,
            name: onnx_path.file_name().and_then(|n| n.to_str()).unwrap_or("model").to_owned(),
            manifest_sha256: sidecar.manifest_sha256,
            validation_files: sidecar.data.validation_files,
        })
    }

    /// Inference threads (ort sessions).
    pub fn threads(&self) -> usize {
        self.sessions.len()
    }

    /// Runs one row through every session: ONNX Runtime's first run sets itself up (tens of ms),
    /// better before the first participant's tick than in it.
    pub fn warm_up(&mut self) -> Result<(), ModelError> {
        let (input_size, output_size) = (self.layout.input_size(), self.layout.output_size());
        let (x, mut y) = (vec![0.0; input_size], Vec::new());
        for session in &mut self.sessions {
            run_rows(session, &x, 1, input_size, output_size, &mut y)?;
        }
        Ok(())
    }

    /// Runs y = MotionNet(x) for `batch` rows of x (row-major) into `y`, split across the
    /// inference threads when one thread would take longer than [`Model::split_above`].
    pub fn infer(&mut self, x: &[f32], batch: usize, y: &mut Vec<f32>) -> Result<(), ModelError> {
        let (input_size, output_size) = (self.layout.input_size(), self.layout.output_size());
        debug_assert_eq!(x.len(), batch * input_size);
        let threads = self.threads_for(batch);
        y.clear();
        if threads == 1 {
            let started = Instant::now();
            let ran = run_rows(&mut self.sessions[0], x, batch, input_size, output_size, y);
            self.note_row_cost(started.elapsed(), batch);
            return ran;
        }
        let rows_per_thread = batch.div_ceil(threads);
        let (first, rest) = self.sessions.split_at_mut(1);
        let spawned = std::thread::scope(|scope| {
            let mut chunks = x.chunks(rows_per_thread * input_size);
            let first_rows = chunks.next().unwrap_or_default();
            let others: Vec<_> = rest
                .iter_mut()
                .zip(self.chunk_outputs.iter_mut())
                .zip(chunks)
                .map(|((session, out), rows)| {
                    scope.spawn(move || {
                        out.clear();
                        run_rows(session, rows, rows.len() / input_size, input_size, output_size, out)
                    })
                })
                .collect();
            let started = Instant::now();
            let mine = run_rows(&mut first[0], first_rows, first_rows.len() / input_size, input_size, output_size, y);
            let my_time = started.elapsed();
            let spawned = others.len();
            let theirs = others.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(panicked()))).collect::<Vec<_>>();
            mine.and(theirs.into_iter().collect::<Result<(), _>>()).map(|()| (spawned, my_time))
        });
        let (spawned, my_time) = spawned?;
        self.note_row_cost(my_time, rows_per_thread.min(batch));
        // Only the buffers this step filled (a stale one from an earlier, larger split stays out).
        for out in &self.chunk_outputs[..spawned] {
            y.extend_from_slice(out);
        }
        Ok(())
    }
}

impl Model {
    /// How many threads a batch of `batch` rows runs on: one, unless one would take longer than
    /// `split_above` (by the running row cost) and every thread gets enough rows.
    fn threads_for(&self, batch: usize) -> usize {
        let by_rows = self.sessions.len().min(batch / MIN_ROWS_PER_THREAD).max(1);
        if self.split_above.is_zero() {
            return by_rows;
        }
        let one_thread_ns = self.row_cost_ns * batch as f64;
        let by_time = (one_thread_ns / self.split_above.as_nanos().max(1) as f64).ceil() as usize;
        by_rows.min(by_time.max(1))
    }

    /// Folds one run's time per row into the running cost (a few ticks' memory).
    fn note_row_cost(&mut self, elapsed: Duration, rows: usize) {
        let ns = elapsed.as_nanos() as f64 / rows.max(1) as f64;
        self.row_cost_ns = if self.row_cost_ns == 0.0 { ns } else { 0.8 * self.row_cost_ns + 0.2 * ns };
    }
}

fn panicked() -> ModelError {
    ModelError::Inference("an inference thread panicked".into())
}

/// One ort session running on its caller's thread only.
fn single_threaded_session(env: &ort::environment::Environment, onnx_path: &Path) -> ort::Result<Session> {
    Session::builder(env)?.with_intra_threads(1)?.with_inter_threads(1)?.commit_from_file(onnx_path)
}

/// Runs `batch` rows of `x` through `session`, appending the outputs to `y`.
fn run_rows(
    session: &mut Session,
    x: &[f32],
    batch: usize,
    input_size: usize,
    output_size: usize,
    y: &mut Vec<f32>,
) -> Result<(), ModelError> {
    let tensor =
        TensorRef::from_array_view(([batch, input_size], x)).map_err(|e| ModelError::Inference(e.to_string()))?;
    let outputs = session.run(ort::inputs!["x" => tensor]).map_err(|e| ModelError::Inference(e.to_string()))?;
    let (_, values) = outputs["y"].try_extract_tensor::<f32>().map_err(|e| ModelError::Inference(e.to_string()))?;
    if values.len() != batch * output_size {
        return Err(ModelError::Inference(format!("model returned {} values for {batch} rows", values.len())));
    }
    y.extend_from_slice(values);
    Ok(())
}
