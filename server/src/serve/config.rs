//! `serve`'s configuration: defaults, overlaid by a TOML file, then `TOUCHWALKER_*` environment
//! variables, then command-line flags. Every key is flat (`max_sessions = 64`); an unknown key or
//! a bad value is an error naming the key and where it came from.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;
use touchwalker_proto::Secret;

/// The model `serve` runs unless told otherwise: the int8 copy of the trained model (clip and
/// trace figures within 0.1 of the float one's, half its CPU; docs/performance.md).
pub const SERVED_MODEL: &str = "models/motionnet-int8.onnx";

/// The longest `network_coalesce_us` (µs): a tenth of a 30 Hz tick.
pub const MAX_NETWORK_COALESCE_US: u64 = 3_300;

/// The shortest study token accepted.
pub const MIN_TOKEN_CHARS: usize = 8;

/// The largest `max_foot_distance_m` a server may be configured with (m): beyond what a stance
/// foot can reach from the pelvis, inputs are not walking.
pub const MAX_FOOT_DISTANCE_M: f32 = 3.0;

/// The server's settings. `Debug` never shows the study token.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Address to listen on.
    pub listen: SocketAddr,
    /// The ONNX model (its `<name>.json` sidecar beside it).
    pub model: PathBuf,
    /// The ONNX Runtime library (default: `ORT_DYLIB_PATH`, then `.ort/lib/`).
    pub ort_lib: Option<PathBuf>,
    /// The virtual-joystick baseline's clips (`baseline build`); `None`: `joystick-clips.json.gz`
    /// beside the model, and without that file the server offers only the TouchWalker condition.
    pub joystick_clips: Option<PathBuf>,
    /// Inference threads: a large batch is split across them, each running a single-threaded
    /// ONNX Runtime session of its own.
    pub threads: usize,
    /// Threads for the network (WebSocket reading, writing, the web client and metrics).
    pub network_threads: usize,
    /// How long a network thread out of work waits before it sleeps (µs; 0: not at all): what
    /// arrives meanwhile is handled in the same wake-up, not one wake-up per message.
    pub network_coalesce_us: u64,
    /// From this many realtime sessions stepped in one tick, the processors are kept from deep
    /// sleep while the load lasts (a Linux PM QoS request: idle processors poll, each session-tick
    /// costs less CPU, the machine draws more power; `docs/performance.md`); 0: never.
    pub keep_awake_sessions: usize,
    /// Weight of the new prediction in pose smoothing (1 = none).
    pub smoothing_beta: f32,
    /// The study token every hello must carry; `None` admits any client (loopback only).
    pub study_token: Option<Secret>,
    /// Per-participant tokens, each `"LABEL:TOKEN"`: a hello carrying one opens sessions only as
    /// participant LABEL and resumes only LABEL's sessions (`docs/reliability.md`, access).
    pub participant_tokens: Vec<Secret>,
    /// The token the admin surface (`/metrics`) asks for as `Authorization: Bearer`; `None`: it
    /// answers loopback peers only.
    pub admin_token: Option<Secret>,
    /// Failed token attempts (study, participant, resume or admin) one IP address may make per
    /// minute; beyond that its hellos and admin requests are refused until the minute is over.
    pub max_failed_tokens_per_minute: usize,
    /// A PEM certificate chain: with `tls_key`, the server speaks TLS itself (`https://`,
    /// `wss://`).
    pub tls_cert: Option<PathBuf>,
    /// The PEM private key for `tls_cert`.
    pub tls_key: Option<PathBuf>,
    /// Browser origins allowed to connect (exact, e.g. `"http://lab-pc:8080"`; `"*"` for any).
    /// Requests without an `Origin` header (non-browser clients) are always allowed, same-origin
    /// requests when their `Host` is trusted (see `allowed_hosts`).
    pub allowed_origins: Vec<String>,
    /// Host names a same-origin browser page may use to reach the server (without port, e.g.
    /// `"lab-pc"`). IP addresses and `localhost` are always trusted, and with a study token every
    /// name is; without one, any other name is refused (a DNS-rebinding page).
    pub allowed_hosts: Vec<String>,
    /// Most connections from one IP address at once (HTTP and WebSocket); more are closed at
    /// accept.
    pub max_connections_per_address: usize,
    /// How long each HTTP request head has to arrive whole, from the connection's start or the
    /// head's first byte (seconds).
    pub request_timeout_secs: f32,
    /// How long an HTTP keep-alive connection may wait for its next request (seconds).
    pub keep_alive_secs: f32,
    /// Most WebSocket connections from one IP address that have not said hello yet.
    pub max_pending_per_address: usize,
    /// Whether the per-address limits also hold for loopback peers (bots, load tests and a reverse
    /// proxy on this machine are not limited by default).
    pub address_limits_on_loopback: bool,
    /// Reverse proxies (IP addresses and ranges, e.g. `"10.0.0.0/8"`) whose `X-Forwarded-For`
    /// names the client: the per-address limits, the failed-token limit and the logs then count
    /// the client, and the proxies themselves are not limited. A request that any other peer
    /// forwarded is never a local one (the admin surface wants its token).
    pub trusted_proxies: Vec<String>,
    /// Most sessions held at once (connected or awaiting resume); when full, a new session evicts
    /// the one detached longest, and is refused only if every one is connected.
    pub max_sessions: usize,
    /// Most sessions opened from one IP address held at once (loopback as the other per-address
    /// limits), the address's oldest detached one evicted first.
    pub max_sessions_per_address: usize,
    /// Most sessions one participant token holds at once, its oldest detached one evicted first.
    pub max_sessions_per_token: usize,
    /// Largest accepted client message (bytes).
    pub max_message_bytes: usize,
    /// Largest accepted distance of a foot from the avatar (m), at most the runtime's limit.
    pub max_foot_distance_m: f32,
    /// Seconds between server pings.
    pub heartbeat_secs: f32,
    /// A connection silent this long is closed (seconds).
    pub idle_timeout_secs: f32,
    /// How long a dropped session waits to be resumed (seconds).
    pub resume_grace_secs: f32,
    /// How long a new connection has to send its hello (seconds).
    pub hello_timeout_secs: f32,
    /// Messages queued per connection (events, lockstep poses) before the session waits.
    pub outgoing_queue: usize,
    /// How long shutdown waits for connections to say bye (seconds).
    pub shutdown_grace_secs: f32,
    /// `error`, `warn`, `info`, `debug` or `trace`.
    pub log_level: String,
    /// The built web client served at `/` (made by `scripts/build-web.sh`).
    pub web_dir: PathBuf,
    /// The study's scene files served at `/scenes/` (`docs/tasks.md`); a lab edits them there,
    /// no rebuild.
    pub scenes_dir: PathBuf,
    /// Where sessions are recorded: a SQLite file path, a `postgres://` URL, or `off`
    /// (`docs/recording.md`).
    pub record: String,
    /// Longest a recorded frame waits before its transaction commits (ms): what a crash loses.
    pub record_batch_ms: u64,
    /// Events the recorder's queue holds before the tap drops (and counts) them.
    pub record_queue: usize,
    /// Marks (and scene moves) one session may send a second; beyond it they are refused with a
    /// `rate_limited` event and not recorded (a burst of one second's worth is allowed).
    pub max_marks_per_sec: u32,
    /// Bytes of marks (label and data) one session may send a second, likewise.
    pub max_mark_bytes_per_sec: usize,
    /// The shared store of live sessions' motion states and of the instances (`postgres://...`),
    /// so a session resumes on another instance behind the same proxy; `off` (`docs/deploy.md`).
    pub cluster: String,
    /// This instance's name in the cluster store (empty: host name and listen port).
    pub instance: String,
    /// How often each live session's motion state is saved to the cluster store (ms): at most
    /// this much motion is lost when an instance dies.
    pub state_save_ms: u64,
    /// A study file (`docs/study.md`): with it the server offers the experimenter's dashboard
    /// at `/study/` and the participants' study flow.
    pub study: Option<PathBuf>,
    /// Publish every live session as Lab Streaming Layer streams (`docs/lsl.md`). Off by default:
    /// it needs liblsl (`lsl_lib`), and an outlet announces itself to whatever may discover it.
    pub lsl: bool,
    /// liblsl (default: `TOUCHWALKER_LSL_LIB`, then `.lsl/lib/liblsl.so`, where the set-up puts it).
    pub lsl_lib: Option<PathBuf>,
    /// A lab's own liblsl configuration (`lsl_api.cfg`: wider discovery); default: the file
    /// `LSLAPICFG` names, else discovery on this machine only.
    pub lsl_config: Option<PathBuf>,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            listen: SocketAddr::from(([127, 0, 0, 1], 8620)),
            model: PathBuf::from(SERVED_MODEL),
            ort_lib: None,
            joystick_clips: None,
            threads: 2,
            network_threads: 1,
            network_coalesce_us: 1000,
            keep_awake_sessions: 64,
            smoothing_beta: 0.7,
            study_token: None,
            participant_tokens: Vec::new(),
            admin_token: None,
            max_failed_tokens_per_minute: 10,
            tls_cert: None,
            tls_key: None,
            allowed_origins: Vec::new(),
            allowed_hosts: Vec::new(),
            max_connections_per_address: 256,
            request_timeout_secs: 5.0,
            keep_alive_secs: 75.0,
            max_pending_per_address: 8,
            address_limits_on_loopback: false,
            trusted_proxies: Vec::new(),
            max_sessions: 64,
            max_sessions_per_address: 16,
            max_sessions_per_token: 4,
            max_message_bytes: 16 * 1024,
            max_foot_distance_m: 1.5,
            heartbeat_secs: 5.0,
            idle_timeout_secs: 30.0,
            resume_grace_secs: 60.0,
            hello_timeout_secs: 5.0,
            outgoing_queue: 64,
            shutdown_grace_secs: 5.0,
            log_level: "info".into(),
            web_dir: PathBuf::from("build/web"),
            scenes_dir: PathBuf::from("scenes"),
            record: "recording.db".into(),
            record_batch_ms: 200,
            record_queue: 65_536,
            max_marks_per_sec: 50,
            max_mark_bytes_per_sec: 64 * 1024,
            cluster: "off".into(),
            instance: String::new(),
            state_save_ms: 500,
            study: None,
            lsl: false,
            lsl_lib: None,
            lsl_config: None,
        }
    }
}

/// A configuration problem, naming the key and its source.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("config file {path}: {message}")]
    File {
        /// The file.
        path: String,
        /// Why.
        message: String,
    },
    /// An environment variable's value does not fit its key.
    #[error("environment variable {name}: {message}")]
    Env {
        /// The variable.
        name: String,
        /// Why.
        message: String,
    },
    /// The merged settings do not make sense.
    #[error("configuration: {0}")]
    Invalid(String),
}

/// How an environment value is read.
#[derive(Clone, Copy)]
enum Kind {
    Text,
    Integer,
    Float,
    /// Comma-separated strings.
    List,
    /// `true` or `false`.
    Bool,
}

/// Every key, its type for environment values.
const KEYS: &[(&str, Kind)] = &[
    ("listen", Kind::Text),
    ("model", Kind::Text),
    ("ort_lib", Kind::Text),
    ("joystick_clips", Kind::Text),
    ("threads", Kind::Integer),
    ("network_threads", Kind::Integer),
    ("network_coalesce_us", Kind::Integer),
    ("keep_awake_sessions", Kind::Integer),
    ("smoothing_beta", Kind::Float),
    ("study_token", Kind::Text),
    ("participant_tokens", Kind::List),
    ("admin_token", Kind::Text),
    ("max_failed_tokens_per_minute", Kind::Integer),
    ("tls_cert", Kind::Text),
    ("tls_key", Kind::Text),
    ("allowed_origins", Kind::List),
    ("allowed_hosts", Kind::List),
    ("max_connections_per_address", Kind::Integer),
    ("request_timeout_secs", Kind::Float),
    ("keep_alive_secs", Kind::Float),
    ("max_pending_per_address", Kind::Integer),
    ("address_limits_on_loopback", Kind::Bool),
    ("trusted_proxies", Kind::List),
    ("max_sessions", Kind::Integer),
    ("max_sessions_per_address", Kind::Integer),
    ("max_sessions_per_token", Kind::Integer),
    ("max_message_bytes", Kind::Integer),
    ("max_foot_distance_m", Kind::Float),
    ("heartbeat_secs", Kind::Float),
    ("idle_timeout_secs", Kind::Float),
    ("resume_grace_secs", Kind::Float),
    ("hello_timeout_secs", Kind::Float),
    ("outgoing_queue", Kind::Integer),
    ("shutdown_grace_secs", Kind::Float),
    ("log_level", Kind::Text),
    ("web_dir", Kind::Text),
    ("scenes_dir", Kind::Text),
    ("record", Kind::Text),
    ("record_batch_ms", Kind::Integer),
    ("record_queue", Kind::Integer),
    ("max_marks_per_sec", Kind::Integer),
    ("max_mark_bytes_per_sec", Kind::Integer),
    ("cluster", Kind::Text),
    ("instance", Kind::Text),
    ("state_save_ms", Kind::Integer),
    ("study", Kind::Text),
    ("lsl", Kind::Bool),
    ("lsl_lib", Kind::Text),
    ("lsl_config", Kind::Text),
];

/// The environment variable for a key: `TOUCHWALKER_` and the key in capitals.
pub fn env_name(key: &str) -> String {
    format!("TOUCHWALKER_{}", key.to_uppercase())
}

fn env_value(name: &str, raw: &str, kind: Kind) -> Result<toml::Value, ConfigError> {
    let bad = |what: &str| ConfigError::Env { name: name.into(), message: format!("`{raw}` is not {what}") };
    Ok(match kind {
        Kind::Text => toml::Value::String(raw.into()),
        Kind::Integer => toml::Value::Integer(raw.trim().parse().map_err(|_| bad("an integer"))?),
        Kind::Float => toml::Value::Float(raw.trim().parse().map_err(|_| bad("a number"))?),
        Kind::Bool => toml::Value::Boolean(raw.trim().parse().map_err(|_| bad("true or false"))?),
        Kind::List => toml::Value::Array(
            raw.split(',').map(str::trim).filter(|s| !s.is_empty()).map(|s| toml::Value::String(s.into())).collect(),
        ),
    })
}

impl Config {
    /// Merges defaults, the file (if any), the environment and `flags` (key, value pairs, in
    /// order), then checks the result.
    pub fn load(
        file: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
        flags: Vec<(&str, toml::Value)>,
    ) -> Result<Self, ConfigError> {
        let mut table = toml::Table::new();
        if let Some(path) = file {
            let text = std::fs::read_to_string(path)
                .map_err(|e| ConfigError::File { path: path.display().to_string(), message: e.to_string() })?;
            table = Self::file_table(&text, path)?;
        }
        let env: Vec<(String, String)> = env.into_iter().collect();
        for (key, kind) in KEYS {
            let name = env_name(key);
            if let Some((_, raw)) = env.iter().find(|(n, _)| *n == name) {
                let value = env_value(&name, raw, *kind)?;
                let mut one = toml::Table::new();
                one.insert((*key).into(), value.clone());
                Self::deserialize(toml::Value::Table(one))
                    .map_err(|e| ConfigError::Env { name: name.clone(), message: e.to_string() })?;
                table.insert((*key).into(), value);
            }
        }
        for (key, value) in flags {
            table.insert(key.into(), value);
        }
        let config = Self::deserialize(toml::Value::Table(table)).map_err(|e| ConfigError::Invalid(e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// A settings file's text (`path` names it in errors) as its table, checked on its own so that
    /// its mistakes are reported as its own.
    fn file_table(text: &str, path: &Path) -> Result<toml::Table, ConfigError> {
        let shown = || path.display().to_string();
        let table: toml::Table =
            toml::from_str(text).map_err(|e| ConfigError::File { path: shown(), message: e.to_string() })?;
        Self::deserialize(toml::Value::Table(table.clone()))
            .map_err(|e| ConfigError::File { path: shown(), message: e.to_string() })?;
        Ok(table)
    }

    /// The settings a file's text gives over the defaults (no environment, no flags), checked.
    pub fn from_file_text(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let table = Self::file_table(text, path)?;
        let config = Self::deserialize(toml::Value::Table(table)).map_err(|e| ConfigError::Invalid(e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// Checks values against each other and the runtime's limits.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let invalid = |m: String| Err(ConfigError::Invalid(m));
        if self.max_sessions == 0 || self.max_sessions_per_address == 0 || self.max_sessions_per_token == 0 {
            return invalid(
                "max_sessions, max_sessions_per_address and max_sessions_per_token must be at least 1".into(),
            );
        }
        if self.threads == 0 {
            return invalid("threads must be at least 1".into());
        }
        if self.network_threads == 0 {
            return invalid("network_threads must be at least 1".into());
        }
        if self.network_coalesce_us > MAX_NETWORK_COALESCE_US {
            return invalid(format!(
                "network_coalesce_us is {}, it must be at most {MAX_NETWORK_COALESCE_US} (every message waits up to that long)",
                self.network_coalesce_us
            ));
        }
        if self.max_marks_per_sec == 0 || self.max_mark_bytes_per_sec < touchwalker_proto::MARK_DATA_MAX {
            return invalid(format!(
                "max_marks_per_sec must be at least 1 and max_mark_bytes_per_sec at least {} (one full mark); they are {} and {}",
                touchwalker_proto::MARK_DATA_MAX,
                self.max_marks_per_sec,
                self.max_mark_bytes_per_sec
            ));
        }
        if self.outgoing_queue == 0 {
            return invalid("outgoing_queue must be at least 1".into());
        }
        if self.max_message_bytes < 512 {
            return invalid(format!(
                "max_message_bytes is {}, too small for a hello (at least 512)",
                self.max_message_bytes
            ));
        }
        if !(self.max_foot_distance_m > 0.0 && self.max_foot_distance_m <= MAX_FOOT_DISTANCE_M) {
            return invalid(format!(
                "max_foot_distance_m is {}, it must be in (0, {MAX_FOOT_DISTANCE_M}] m",
                self.max_foot_distance_m
            ));
        }
        if !(self.smoothing_beta > 0.0 && self.smoothing_beta <= 1.0) {
            return invalid(format!("smoothing_beta is {}, it must be in (0, 1]", self.smoothing_beta));
        }
        for (key, secs) in [
            ("heartbeat_secs", self.heartbeat_secs),
            ("idle_timeout_secs", self.idle_timeout_secs),
            ("resume_grace_secs", self.resume_grace_secs),
            ("hello_timeout_secs", self.hello_timeout_secs),
            ("request_timeout_secs", self.request_timeout_secs),
            ("keep_alive_secs", self.keep_alive_secs),
            ("shutdown_grace_secs", self.shutdown_grace_secs),
        ] {
            if !(secs.is_finite() && secs > 0.0 && secs < 86_400.0) {
                return invalid(format!("{key} is {secs}, it must be a positive number of seconds"));
            }
        }
        if self.idle_timeout_secs <= self.heartbeat_secs {
            return invalid(format!(
                "idle_timeout_secs ({}) must exceed heartbeat_secs ({}), or every connection times out",
                self.idle_timeout_secs, self.heartbeat_secs
            ));
        }
        if !(10..=1000).contains(&self.record_batch_ms) {
            return invalid(format!(
                "record_batch_ms is {}, it must be 10 to 1000 (a crash loses at most that much)",
                self.record_batch_ms
            ));
        }
        if !(100..=5000).contains(&self.state_save_ms) {
            return invalid(format!(
                "state_save_ms is {}, it must be 100 to 5000 (an instance that dies loses at most that much motion)",
                self.state_save_ms
            ));
        }
        if self.cluster != "off"
            && !self.cluster.starts_with("postgres://")
            && !self.cluster.starts_with("postgresql://")
        {
            // Not echoed: a URL may carry a password.
            return invalid("cluster must be a postgres:// URL or `off`".into());
        }
        if self.record_queue == 0 {
            return invalid("record_queue must be at least 1".into());
        }
        if tracing_level(&self.log_level).is_none() {
            return invalid(format!("log_level `{}` is not one of error, warn, info, debug, trace", self.log_level));
        }
        if !self.requires_tokens() && !self.listen.ip().is_loopback() {
            return invalid(format!(
                "refusing to listen on {} without a study token: set study_token (or {}) or participant_tokens, \
                 or listen on 127.0.0.1",
                self.listen,
                env_name("study_token")
            ));
        }
        if let Err(message) = super::forwarded::TrustedProxies::parse(&self.trusted_proxies) {
            return invalid(message);
        }
        for (key, token) in [("study_token", &self.study_token), ("admin_token", &self.admin_token)] {
            if let Some(token) = token {
                check_token(key, token.expose()).or_else(invalid)?;
            }
        }
        let mut seen = Vec::new();
        for entry in &self.participant_tokens {
            let Some((label, token)) = entry.expose().split_once(':') else {
                return invalid("participant_tokens entries are \"LABEL:TOKEN\"; one has no `:`".into());
            };
            if label.trim().is_empty() || label.trim() != label {
                return invalid("participant_tokens: an entry's LABEL is empty or padded with spaces".into());
            }
            check_token(&format!("participant_tokens ({label})"), token).or_else(invalid)?;
            if seen.contains(&token) || self.study_token.as_ref().is_some_and(|s| s.expose() == token) {
                return invalid(format!("participant_tokens ({label}): the token is used twice; each must be unique"));
            }
            seen.push(token);
        }
        if self.max_failed_tokens_per_minute == 0 {
            return invalid("max_failed_tokens_per_minute must be at least 1".into());
        }
        if self.tls_cert.is_some() != self.tls_key.is_some() {
            return invalid("tls_cert and tls_key go together: set both (PEM files) or neither".into());
        }
        if self.max_connections_per_address == 0 || self.max_pending_per_address == 0 {
            return invalid("max_connections_per_address and max_pending_per_address must be at least 1".into());
        }
        Ok(())
    }

    /// Whether hellos must carry a token (a study token or participant tokens are configured).
    pub fn requires_tokens(&self) -> bool {
        self.study_token.is_some() || !self.participant_tokens.is_empty()
    }

    /// Most WebSocket connections at once: every session plus as many again (at least 16) still
    /// saying hello, being refused or closing.
    pub fn max_connections(&self) -> usize {
        self.max_sessions.saturating_add(self.max_sessions.max(16))
    }

    /// Most WebSocket connections waiting for their hello at once, the rest of
    /// [`max_connections`](Self::max_connections) beside the sessions (a new one beyond evicts
    /// the one waiting longest).
    pub fn max_pending(&self) -> usize {
        self.max_connections().saturating_sub(self.max_sessions).max(1)
    }

    /// The transport's hard message limit: larger messages drop the connection. Messages between
    /// `max_message_bytes` and this are read, refused with an event, and the session goes on.
    pub fn transport_message_limit(&self) -> usize {
        self.max_message_bytes.saturating_mul(16).max(64 * 1024)
    }

    /// A seconds setting as a duration.
    pub fn secs(value: f32) -> Duration {
        Duration::from_secs_f32(value)
    }
}

/// A token's shape: at least [`MIN_TOKEN_CHARS`] characters, no surrounding spaces.
fn check_token(key: &str, token: &str) -> Result<(), String> {
    if token.trim().is_empty() {
        return Err(format!("{key} is empty or only whitespace"));
    }
    if token.chars().count() < MIN_TOKEN_CHARS || token.trim() != token {
        return Err(format!(
            "{key} must be at least {MIN_TOKEN_CHARS} characters without leading or trailing spaces \
             (it guards sessions; try `openssl rand -hex 8`)"
        ));
    }
    Ok(())
}

/// The tracing level a `log_level` names.
pub fn tracing_level(name: &str) -> Option<tracing::Level> {
    name.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs.iter().map(|(k, v)| ((*k).into(), (*v).into())).collect()
    }

    #[test]
    fn no_arguments_means_the_shipped_model_on_localhost() {
        let config = Config::load(None, Vec::new(), Vec::new()).unwrap();
        assert_eq!(config.model, PathBuf::from("models/motionnet-int8.onnx"));
        assert!(config.listen.ip().is_loopback());
        assert!(config.study_token.is_none());
    }

    #[test]
    fn the_documented_example_file_lists_every_key_at_its_default() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/serve.toml");
        let config = Config::load(Some(&file), Vec::new(), Vec::new()).unwrap();
        assert_eq!(config, Config::default());
        let text = std::fs::read_to_string(&file).unwrap();
        for (key, _) in KEYS {
            assert!(text.contains(&format!("{key} =")), "docs/serve.toml lacks `{key}`");
        }
    }

    #[test]
    fn file_then_environment_then_flags() {
        let dir = std::env::temp_dir().join(format!("touchwalker-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("serve.toml");
        std::fs::write(
            &file,
            "max_sessions = 8\nstudy_token = \"from-file\"\nallowed_origins = [\"http://a\"]\nthreads = 1\n",
        )
        .unwrap();
        let config = Config::load(
            Some(&file),
            env(&[
                ("TOUCHWALKER_MAX_SESSIONS", "9"),
                ("TOUCHWALKER_ALLOWED_ORIGINS", "http://b, http://c"),
                ("TOUCHWALKER_STUDY_TOKEN", "12345678"),
                ("UNRELATED", "x"),
            ]),
            vec![("max_sessions", toml::Value::Integer(10))],
        )
        .unwrap();
        assert_eq!(config.max_sessions, 10);
        assert_eq!(config.threads, 1);
        assert_eq!(config.allowed_origins, vec!["http://b".to_string(), "http://c".to_string()]);
        assert_eq!(config.study_token, Some(Secret::new("12345678")));
        assert!(!format!("{config:?}").contains("12345678"), "the token never shows in Debug");
    }

    #[test]
    fn mistakes_name_the_key_and_its_source() {
        let err = Config::load(None, env(&[("TOUCHWALKER_MAX_SESSIONS", "many")]), Vec::new()).unwrap_err();
        assert!(err.to_string().contains("TOUCHWALKER_MAX_SESSIONS") && err.to_string().contains("many"), "{err}");
        let dir = std::env::temp_dir().join(format!("touchwalker-config-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("serve.toml");
        std::fs::write(&file, "max_sesions = 8\n").unwrap();
        let err = Config::load(Some(&file), Vec::new(), Vec::new()).unwrap_err();
        assert!(err.to_string().contains("serve.toml") && err.to_string().contains("max_sesions"), "{err}");
        let err =
            Config::load(None, Vec::new(), vec![("listen", toml::Value::String("0.0.0.0:8620".into()))]).unwrap_err();
        assert!(err.to_string().contains("without a study token"), "{err}");
        let err = Config::load(None, Vec::new(), vec![("max_foot_distance_m", toml::Value::Float(9.0))]).unwrap_err();
        assert!(err.to_string().contains("max_foot_distance_m"), "{err}");
        for weak in [" ", "   \t", "abc", " padded-token "] {
            let listen = toml::Value::String("0.0.0.0:8620".into());
            let token = toml::Value::String(weak.into());
            let err = Config::load(None, Vec::new(), vec![("listen", listen), ("study_token", token)]).unwrap_err();
            assert!(err.to_string().contains("study_token"), "`{weak}`: {err}");
        }
    }
}
