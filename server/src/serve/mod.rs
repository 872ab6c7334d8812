//! `touchwalker-server serve`: the motion server. `GET /ws` upgrades to a session speaking the
//! [`touchwalker_proto`] protocol (`docs/protocol.md`); `GET /healthz` and `GET /metrics`
//! (Prometheus text) are for operations; every other `GET` is the built web client.
//!
//! # Layout
//! - [`config`]: settings from defaults, a TOML file, the environment and flags.
//! - [`access`]: tokens (study, participant, admin) and the failed-attempt limit; [`check_browser`]
//!   (here): the `Host`, `Origin` and `Sec-Fetch-Site` check of `/ws`, the admin surface and writes.
//! - [`connection`]: the one type owning a socket and its codec.
//! - [`adapter`]: every proto <-> runtime conversion (input validation, poses, step errors).
//! - [`handshake`]: a connection's hello, turned into a new or resumed session or a refusal.
//! - [`session`]: a session's message loop and send task; [`gate`]: the future wrapper that keeps
//!   their quiet branches from being polled on every wake-up; [`budget`]: what a session may
//!   make the server store (marks a second, refusals as one row per kind a second).
//! - [`clock`]: a connection's clock probes and the client's clock offset their echoes give.
//! - [`lifetime`]: what happens to a session whose connection goes (resume grace).
//! - [`listener`]: TCP accept: per-address limits, every request head's deadline, socket options,
//!   the queue of connections waiting for their hello;
//!   [`tls`]: TLS served directly from a configured certificate and key.
//! - [`registry`]: which sessions exist, their resume tokens and attaches, the session caps.
//! - [`handoff`]: sessions that move between servers: what is saved of each, the
//!   [`SessionStore`] it goes to, the model check on resume; draining (`POST /admin/drain`,
//!   SIGUSR1) and the all-instances view (`GET /admin/cluster`).
//! - [`link`]: what a session's connection and the stepper share (inputs, outbox);
//!   [`playout`]: the buffer that applies realtime inputs at their sampling cadence.
//! - [`stepper`]: the thread owning the motion source; the 30 Hz batched realtime tick and
//!   lockstep steps; [`awake`]: the processors kept from deep sleep while the tick is large.
//! - [`source`]: the [`MotionSource`] trait and its MotionNet implementation;
//!   [`conditions`]: one source per study condition (MotionNet, the joystick baseline's
//!   [`ClipSource`](crate::serve::baseline::ClipSource)) behind one; [`scripted`]: a model-free source
//!   for tests.
//! - [`tap`]: the frame-path tap a recorder consumes.
//! - [`metrics`]: counters, histograms and their Prometheus rendering.
//! - [`web`]: the built browser client as static files at `/`.
//! - [`untrusted`]: every reader of outside bytes as one function, for the fuzz targets.
//! - [`baseline`]: the virtual-joystick condition: its clip file (`baseline build`) and the
//!   clip-playing blend space that steps joystick sessions.
//!
//! [`run`] takes an already-bound listener and a shutdown future, so tests bind `127.0.0.1:0`
//! and talk to the real server.

mod access;
pub(crate) mod adapter;
mod awake;
pub mod baseline;
mod budget;
pub mod clock;
pub mod conditions;
pub mod config;
mod connection;
mod forwarded;
mod gate;
pub mod handoff;
mod handshake;
mod http_error;
mod lifetime;
mod link;
mod listener;
pub mod metrics;
mod playout;
mod registry;
pub mod scripted;
mod session;
pub mod source;
mod stepper;
pub mod tap;
mod tls;
pub mod untrusted;
mod web;

use std::future::Future;
use std::sync::{Arc, Mutex};

use axum::Router;
use axum::extract::ws::WebSocketUpgrade;
use axum::extract::{ConnectInfo, FromRef, FromRequestParts, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use tokio::net::TcpListener;
use tokio::sync::{Semaphore, mpsc, watch};
use touchwalker_proto::{Encoding, Limits};
use tracing::{info, warn};

pub use access::{ParticipantBook, TokenCheck};
pub use conditions::Conditions;
pub use config::Config;
pub use handoff::SessionStore;
pub use http_error::HttpError;
pub use listener::PeerAddr;
pub use scripted::ScriptedSource;
pub use source::{MotionSource, SourceInfo};
pub use tap::{Tap, TapEvent, TapObserver};

use connection::Connection;
use link::lock;
use listener::{GuardedListener, HelloQueue, address_limit};
use metrics::Metrics;
use registry::Registry;
use stepper::StepperHandle;

use crate::runtime::{Engine, EngineOptions, Model};
use crate::serve::baseline::{ClipSet, ClipSource};

/// Each connection's WebSocket read buffer (a frame larger than it still arrives whole).
const READ_BUFFER_BYTES: usize = 4 * 1024;

/// How long an upgrade that evicted a connection still waiting for its hello waits for the slot
/// that one frees.
const EVICTED_SLOT_WAIT: std::time::Duration = std::time::Duration::from_secs(1);

/// Optional attachments to a running server.
#[derive(Clone, Default)]
pub struct Hooks {
    /// Where every session's frames go (the recorder).
    pub tap: Option<Tap>,
}

/// What layers above add to the server: a study's tokens and routes, the cluster's store.
#[derive(Clone, Default)]
pub struct Extensions {
    /// Participant tokens issued while the server runs (a study's).
    pub participants: Option<Arc<dyn ParticipantBook>>,
    /// More HTTP routes (a study's dashboard and API), given the server's [`AccessGuard`].
    pub routes: Option<Arc<dyn Fn(AccessGuard) -> Router + Send + Sync>>,
    /// The shared store every live session's motion state is saved to, so another server
    /// sharing it can resume it, and sessions others saved are taken over (the cluster's).
    pub sessions: Option<Arc<dyn SessionStore>>,
}

/// The admin surface's check (the admin token, or a local request without one) with the same
/// failed-attempt limit `/metrics` uses, for routes added through [`Extensions::routes`]; and the
/// book of failed session and participant token attempts (the hellos'), for their routes.
#[derive(Clone)]
pub struct AccessGuard(Arc<App>);

impl AccessGuard {
    /// `Ok` if the request may see the admin surface; else the refusal to send (401, 403, 429).
    pub fn check(&self, headers: &HeaderMap, peer: PeerAddr) -> Result<(), HttpError> {
        admin_check(&self.0, headers, peer)
    }

    /// Counts a failed participant token attempt of a request's client (the hellos' book, not the
    /// admin surface's).
    pub fn failed(&self, headers: &HeaderMap, peer: PeerAddr) {
        self.0.failures.failed(self.client_ip(headers, peer), tokio::time::Instant::now());
    }

    /// How long a request's client must still wait after spending its failed participant token
    /// attempts.
    pub fn blocked(&self, headers: &HeaderMap, peer: PeerAddr) -> Option<std::time::Duration> {
        self.0.failures.blocked(self.client_ip(headers, peer), tokio::time::Instant::now())
    }

    /// The address a request comes from: its peer's, or the client a trusted proxy names.
    pub fn client_ip(&self, headers: &HeaderMap, peer: PeerAddr) -> std::net::IpAddr {
        self.0.proxies.client(peer.0.ip(), headers).ip
    }
}

/// Everything a connection shares.
pub(crate) struct App {
    config: Config,
    limits: Limits,
    metrics: Arc<Metrics>,
    /// The recorder's tap (session notices and marks go there; frames go from the stepper).
    tap: Option<Tap>,
    stepper: StepperHandle,
    registry: Mutex<Registry>,
    shutdown: watch::Receiver<bool>,
    /// The session-state store, if sessions are saved for other servers.
    sessions: Option<Arc<dyn SessionStore>>,
    /// `true` once the server drains (no new sessions; live ones move).
    draining: watch::Sender<bool>,
    connections: Arc<Semaphore>,
    /// WebSocket connections that have not said hello yet.
    pending: Arc<HelloQueue>,
    /// The configured tokens.
    tokens: access::Tokens,
    /// Failed session and participant token attempts per address (hellos, a study's `me` routes).
    failures: access::Failures,
    /// Failed admin token attempts per address (the admin surface's own book).
    admin_failures: access::Failures,
    /// The reverse proxies whose `X-Forwarded-For` names the client.
    proxies: forwarded::TrustedProxies,
    /// Each connection holds a clone; shutdown waits until all are dropped. `None` once
    /// shutting down.
    done: Mutex<Option<mpsc::Sender<()>>>,
}

/// The whole HTTP surface.
fn router(app: Arc<App>) -> Router {
    Router::new()
        .route("/ws", get(upgrade))
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics_text))
        .route("/admin/drain", axum::routing::post(drain_request))
        .route("/admin/cluster", get(cluster_view))
        .route("/scenes", get(web::scene_list))
        .route("/scenes/", get(web::scene_list))
        .route("/scenes/{*path}", get(web::scene))
        .route("/", get(web::index))
        .route("/{*path}", get(web::asset))
        .with_state(app)
}

async fn healthz(State(app): State<Arc<App>>) -> Response {
    let counts = lock(&app.registry).counts();
    let running = app.stepper.is_running();
    let recording = app.tap.as_ref().and_then(|t| t.shared().degraded());
    let draining = app.is_draining();
    let status = match (running, &recording) {
        (false, _) => "stepper stopped",
        _ if draining => "draining",
        (true, Some(_)) => "degraded",
        (true, None) => "ok",
    };
    let mut body = serde_json::json!({
        "status": status,
        "model": app.stepper.info.model.name,
        "sessions": counts.connected + counts.detached,
    });
    if let Some(why) = recording {
        body["recording"] = serde_json::Value::String(why);
    }
    let status = if running && !draining { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    (status, [(header::CONTENT_TYPE, "application/json")], body.to_string() + "\n").into_response()
}

impl App {
    /// Whether the server drains.
    pub(crate) fn is_draining(&self) -> bool {
        *self.draining.borrow()
    }
}

/// `POST /admin/drain`: starts draining (admin only); 202 with the sessions to move.
async fn drain_request(State(app): State<Arc<App>>, _: Admin) -> Response {
    let sessions = lock(&app.registry).len();
    if app.sessions.is_none() {
        warn!("drain asked without a session-state store: sessions end instead of moving");
    }
    app.draining.send_replace(true);
    info!(sessions, "draining: no new sessions; live ones move to other servers");
    let body = serde_json::json!({ "status": "draining", "sessions": sessions, "moves": app.sessions.is_some() });
    (StatusCode::ACCEPTED, [(header::CONTENT_TYPE, "application/json")], body.to_string() + "\n").into_response()
}

/// `GET /admin/cluster`: every instance and every saved session in the shared store (admin only).
async fn cluster_view(State(app): State<Arc<App>>, _: Admin) -> Result<Response, HttpError> {
    let Some(store) = app.sessions.clone() else {
        let message = "this server has no session-state store (the `cluster` setting is off)";
        return Err(HttpError::new(StatusCode::NOT_FOUND, message));
    };
    match tokio::task::spawn_blocking(move || store.overview()).await {
        Ok(Ok(view)) => {
            Ok(([(header::CONTENT_TYPE, "application/json")], serde_json::to_string_pretty(&view).unwrap_or_default())
                .into_response())
        }
        Ok(Err(e)) => {
            Err(HttpError::new(StatusCode::SERVICE_UNAVAILABLE, format!("the session-state store failed: {e}")))
        }
        Err(e) => Err(HttpError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string())),
    }
}

async fn metrics_text(State(app): State<Arc<App>>, _: Admin) -> Response {
    let counts = lock(&app.registry).counts();
    let mut text = app.metrics.render(counts);
    if let Some(tap) = &app.tap {
        tap.shared().render_metrics(&mut text);
    }
    if let Some(store) = &app.sessions {
        store.render_metrics(&mut text);
    }
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], text).into_response()
}

/// A request that passed [`AccessGuard::check`]: as a handler's argument, the admin surface's gate,
/// for the server's routes and for those of any state that holds the gate (the study's).
pub struct Admin;

impl FromRef<Arc<App>> for AccessGuard {
    fn from_ref(app: &Arc<App>) -> Self {
        AccessGuard(Arc::clone(app))
    }
}

impl<S: Send + Sync> FromRequestParts<S> for Admin
where
    AccessGuard: FromRef<S>,
{
    type Rejection = HttpError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, HttpError> {
        let peer = parts
            .extensions
            .get::<ConnectInfo<PeerAddr>>()
            .map(|info| info.0)
            .ok_or_else(|| HttpError::new(StatusCode::INTERNAL_SERVER_ERROR, "no peer address"))?;
        AccessGuard::from_ref(state).check(&parts.headers, peer).map(|()| Admin)
    }
}

/// Whether a request may see the admin surface (`/metrics`, `/admin/*`, the study's experimenter
/// routes); the refusal otherwise (403 for a page elsewhere ([`check_browser`]: with or without
/// the admin token) or a remote client without it, 401, or 429 for an address that spent its
/// failed admin token attempts: a participant page's refused link on the same address never
/// locks the dashboard out).
fn admin_check(app: &App, headers: &HeaderMap, peer: PeerAddr) -> Result<(), HttpError> {
    let client = app.proxies.client(peer.0.ip(), headers);
    if let Err(message) = check_browser(headers, &app.config, app.config.admin_token.is_some()) {
        info!(peer = %client.ip, "admin request refused: {message}");
        return Err(HttpError::new(StatusCode::FORBIDDEN, message));
    }
    let ip = client.ip;
    let now = tokio::time::Instant::now();
    if let Some(wait) = app.admin_failures.blocked(ip, now) {
        let message =
            format!("too many failed admin token attempts from this address; try again in {} s", wait.as_secs());
        return Err(HttpError::new(StatusCode::TOO_MANY_REQUESTS, message));
    }
    let authorization = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok());
    app.tokens.admin(authorization, client.is_local()).map_err(|denied| {
        let status = match denied {
            access::AdminDenied::NotLoopback => StatusCode::FORBIDDEN,
            access::AdminDenied::Missing => StatusCode::UNAUTHORIZED,
            access::AdminDenied::Wrong => {
                app.admin_failures.failed(ip, now);
                StatusCode::UNAUTHORIZED
            }
        };
        info!(peer = %ip, "admin request refused: {}", denied.message());
        HttpError::new(status, denied.message())
    })
}

/// Refuses a request that changes state (any method but `GET`, `HEAD` and `OPTIONS`) from a page
/// elsewhere, whatever its content type ([`check_browser`]; its own token guards the route).
async fn refuse_cross_site_writes(
    State(app): State<Arc<App>>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let method = request.method();
    let reads = [axum::http::Method::GET, axum::http::Method::HEAD, axum::http::Method::OPTIONS];
    if !reads.contains(method)
        && let Err(message) = check_browser(request.headers(), &app.config, true)
    {
        info!("{method} {} refused: {message}", adapter::loggable(request.uri().path()));
        return (StatusCode::FORBIDDEN, message + "\n").into_response();
    }
    next.run(request).await
}

/// Whether a browser page may make this request (`/ws`, the admin surface, any request that
/// changes state): its `Origin`, if it sends one, is `*` or an exact entry of `allowed_origins`,
/// or the same origin as the `Host` it asked for; its `Sec-Fetch-Site`, if sent, is not another
/// site's (unless its origin is listed); and unless a token `guarded` the surface, that `Host` is
/// one the server answers to ([`host_is_trusted`]), so a DNS-rebinding page is refused even
/// where it sends no `Origin` (a same-origin `GET`). No `Host` and no `Origin`: not a browser.
fn check_browser(headers: &HeaderMap, config: &Config, guarded: bool) -> Result<(), String> {
    let origin = headers.get(header::ORIGIN).map(|o| o.to_str().unwrap_or_default());
    if origin.is_some_and(|origin| config.allowed_origins.iter().any(|a| a == "*" || a == origin)) {
        return Ok(());
    }
    let host = headers.get(header::HOST).map(|h| h.to_str().unwrap_or_default());
    if let Some(origin) = origin {
        let origin_host = origin.split_once("://").map(|(_, rest)| rest);
        if host.is_none() || origin_host != host {
            return Err(format!(
                "origin `{}` is not allowed to reach this server; add it to allowed_origins",
                adapter::loggable(origin)
            ));
        }
    }
    let site = headers.get("sec-fetch-site").and_then(|v| v.to_str().ok());
    if let Some(site @ ("cross-site" | "same-site")) = site {
        return Err(format!(
            "a request from another site's page (Sec-Fetch-Site: {site}) is refused; add its origin to allowed_origins"
        ));
    }
    match host {
        Some(host) if !guarded && !host_is_trusted(host, &config.allowed_hosts) => Err(format!(
            "host `{}` is not a name this server answers to without a token; add it to allowed_hosts",
            adapter::loggable(host)
        )),
        _ => Ok(()),
    }
}

/// Whether a `Host` header (name or address, with or without port) is one the server trusts: an
/// IP address, `localhost`, or an entry of `allowed_hosts`.
fn host_is_trusted(host: &str, allowed_hosts: &[String]) -> bool {
    let name = match host.strip_prefix('[') {
        Some(bracketed) => bracketed.split(']').next().unwrap_or_default(),
        None => host.rsplit_once(':').map_or(host, |(name, _)| name),
    };
    name.parse::<std::net::IpAddr>().is_ok()
        || name.eq_ignore_ascii_case("localhost")
        || allowed_hosts.iter().any(|a| a.eq_ignore_ascii_case(name))
}

/// The encoding from the offered subprotocols (the client's order); JSON when none is offered.
fn choose_encoding(headers: &HeaderMap) -> Result<(Encoding, bool), String> {
    let offered: Vec<&str> = headers
        .get_all(header::SEC_WEBSOCKET_PROTOCOL)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .collect();
    if offered.is_empty() {
        return Ok((Encoding::Json, false));
    }
    offered.iter().find_map(|p| Encoding::from_subprotocol(p)).map(|e| (e, true)).ok_or_else(|| {
        format!(
            "none of the offered subprotocols ({}) is a TouchWalker encoding; offer {} or {}",
            offered.join(", "),
            Encoding::Json.subprotocol(),
            Encoding::MessagePack.subprotocol()
        )
    })
}

async fn upgrade(
    State(app): State<Arc<App>>,
    ConnectInfo(peer): ConnectInfo<PeerAddr>,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> Response {
    let refuse = |status: StatusCode, message: String| {
        app.metrics.upgrades_refused.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        info!("upgrade refused: {message}");
        (status, message + "\n").into_response()
    };
    if let Err(message) = check_browser(&headers, &app.config, app.config.requires_tokens()) {
        return refuse(StatusCode::FORBIDDEN, message);
    }
    let (encoding, echo) = match choose_encoding(&headers) {
        Ok(chosen) => chosen,
        Err(message) => return refuse(StatusCode::BAD_REQUEST, message),
    };
    let client = app.proxies.client(peer.0.ip(), &headers).ip;
    let limit = address_limit(client, app.config.max_pending_per_address, app.config.address_limits_on_loopback);
    let (pending, evicted) = match app.pending.admit(client, limit, app.config.max_pending()) {
        Ok(admitted) => admitted,
        Err(listener::AddressWaiting(limit)) => {
            let message = format!("{limit} connections from {client} have not sent their hello yet; try again later");
            return refuse(StatusCode::TOO_MANY_REQUESTS, message);
        }
    };
    let permit = match Arc::clone(&app.connections).try_acquire_owned() {
        Ok(permit) => Some(permit),
        // The connection just evicted frees its slot in a moment.
        Err(_) if evicted => {
            let freed = Arc::clone(&app.connections).acquire_owned();
            tokio::time::timeout(EVICTED_SLOT_WAIT, freed).await.ok().and_then(Result::ok)
        }
        Err(_) => None,
    };
    let Some(permit) = permit else {
        let message =
            format!("the server has its maximum of {} connections; try again later", app.config.max_connections());
        return refuse(StatusCode::SERVICE_UNAVAILABLE, message);
    };
    let Some(done) = lock(&app.done).clone() else {
        return refuse(StatusCode::SERVICE_UNAVAILABLE, "the server is shutting down".into());
    };
    let limit = app.config.transport_message_limit();
    // tungstenite zeroes its whole read buffer (128 KiB by default) on every read: a small one
    // keeps that cheap; a larger frame still reserves what it needs.
    let mut ws = ws.max_message_size(limit).max_frame_size(limit).read_buffer_size(READ_BUFFER_BYTES);
    if echo {
        ws = ws.protocols([encoding.subprotocol()]);
    }
    let max_message_bytes = app.config.max_message_bytes;
    ws.on_upgrade(move |socket| async move {
        let _held = (permit, done);
        session::run(Connection::new(socket, encoding, max_message_bytes), app, pending).await;
    })
}

/// The joystick baseline's clips: the configured file (an error if it cannot be read), or
/// `joystick-clips.json.gz` beside the model (`None`, with a warning, if there is none).
fn joystick_source(config: &Config, max_turn_rad: f32) -> anyhow::Result<Option<ClipSource>> {
    let (path, explicit) = match &config.joystick_clips {
        Some(path) => (path.clone(), true),
        None => (config.model.with_file_name("joystick-clips.json.gz"), false),
    };
    if !explicit && !path.is_file() {
        warn!(
            clips = %path.display(),
            "no joystick clips beside the model (touchwalker-server baseline build): only the touchwalker condition is offered"
        );
        return Ok(None);
    }
    let set = ClipSet::load(&path)?;
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("joystick-clips").to_owned();
    Ok(Some(ClipSource::new(&set, &name, max_turn_rad)))
}

/// Loads the configured model and serves on `listener` until `shutdown` completes; then every
/// client gets a bye and the function returns once they are closed (or the shutdown grace
/// passed).
pub async fn run(
    listener: TcpListener,
    config: Config,
    hooks: Hooks,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    run_extended(listener, config, hooks, Extensions::default(), shutdown).await
}

/// [`run`] with a layer's [`Extensions`] (a study's tokens and routes, the cluster's session
/// store).
pub async fn run_extended(
    listener: TcpListener,
    config: Config,
    hooks: Hooks,
    extensions: Extensions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    config.validate()?;
    let (path, ort_lib, threads, beta) =
        (config.model.clone(), config.ort_lib.clone(), config.threads, config.smoothing_beta);
    let engine = tokio::task::spawn_blocking(move || {
        let mut model = Model::load(&path, ort_lib.as_deref(), threads)?;
        model.warm_up()?;
        anyhow::Ok(Engine::new(model, EngineOptions { smoothing_beta: beta, ..EngineOptions::default() }))
    })
    .await??;
    info!(
        model = %config.model.display(),
        precision = engine.model.precision,
        inference_threads = engine.model.threads(),
        network_threads = config.network_threads,
        "model loaded"
    );
    let joystick = joystick_source(&config, engine.model.max_turn_rad)?;
    if let Some(clips) = &joystick
        && clips.skeleton() != &engine.model.skeleton
    {
        anyhow::bail!(
            "the joystick clips are posed on another skeleton than the model {}; rebuild them from its sidecar (touchwalker-server baseline build)",
            config.model.display()
        );
    }
    let conditions = Conditions::new(engine, joystick)?;
    run_with_source_extended(listener, config, conditions, hooks, extensions, shutdown).await
}

/// [`run`] with any motion source.
pub async fn run_with_source<S: MotionSource>(
    listener: TcpListener,
    config: Config,
    source: S,
    hooks: Hooks,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    run_with_source_extended(listener, config, source, hooks, Extensions::default(), shutdown).await
}

/// [`run_with_source`] with a layer's [`Extensions`].
pub async fn run_with_source_extended<S: MotionSource>(
    listener: TcpListener,
    config: Config,
    source: S,
    hooks: Hooks,
    extensions: Extensions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    config.validate()?;
    let tls = match (&config.tls_cert, &config.tls_key) {
        (Some(cert), Some(key)) => Some(tls::acceptor(cert, key)?),
        _ => None,
    };
    let metrics = Arc::new(Metrics::default());
    let tap = hooks.tap.clone();
    let Extensions { participants: book, routes, sessions } = extensions;
    let saving = sessions.clone().map(|store| stepper::Saving {
        store,
        every_ticks: (f64::from(source.info().fps) * config.state_save_ms as f64 / 1e3).round().max(1.0) as u64,
        lease_ms: handoff::lease_ms(config.state_save_ms),
    });
    let awake = awake::KeepAwake::new(config.keep_awake_sessions);
    let stepper = StepperHandle::spawn(source, Arc::clone(&metrics), hooks.tap, saving, awake)?;
    let info = stepper.info.clone();
    if let Some(tap) = &tap {
        tap.set_source(&info);
    }
    let (stopping, shutdown_rx) = watch::channel(false);
    let (done, mut all_done) = mpsc::channel::<()>(1);
    let app = Arc::new(App {
        limits: Limits {
            max_message_bytes: u32::try_from(config.max_message_bytes).unwrap_or(u32::MAX),
            max_foot_distance_m: config.max_foot_distance_m,
            max_turn_rad_per_tick: info.max_turn_rad,
            heartbeat_secs: config.heartbeat_secs,
            idle_timeout_secs: config.idle_timeout_secs,
            resume_grace_secs: config.resume_grace_secs,
        },
        connections: Arc::new(Semaphore::new(config.max_connections())),
        pending: Arc::default(),
        tokens: access::Tokens::new(&config).with_book(book),
        failures: access::Failures::new(config.max_failed_tokens_per_minute),
        admin_failures: access::Failures::new(config.max_failed_tokens_per_minute),
        proxies: forwarded::TrustedProxies::parse(&config.trusted_proxies).map_err(anyhow::Error::msg)?,
        config,
        metrics,
        tap,
        stepper,
        registry: Mutex::new(Registry::default()),
        shutdown: shutdown_rx,
        sessions,
        draining: watch::channel(false).0,
        done: Mutex::new(Some(done)),
    });
    let address = listener.local_addr()?;
    info!(
        %address,
        model = info.model.name.as_str(),
        hash = info.model.hash.as_str(),
        tick_hz = info.fps,
        tls = tls.is_some(),
        study_token = if app.config.study_token.is_some() { "required" } else { "none" },
        participant_tokens = app.config.participant_tokens.len(),
        admin = if app.config.admin_token.is_some() { "token" } else { "loopback only" },
        "listening"
    );
    if !app.config.requires_tokens() {
        warn!("no study token configured: any local client may connect");
    }
    if app.config.web_dir.is_dir() {
        info!(web_dir = %app.config.web_dir.display(), "serving the web client at /");
    } else {
        warn!(
            web_dir = %app.config.web_dir.display(),
            "the web client is not built (run `bash scripts/setup.sh`): / answers 404"
        );
    }
    let mut drain_asked = app.draining.subscribe();
    let signal = async move {
        // A drain stops accepting at once (the proxy sends new connections elsewhere); the
        // sessions move before the bye below.
        tokio::select! {
            () = shutdown => {}
            () = lifetime::stopping(&mut drain_asked) => {}
        }
    };
    tokio::spawn(report_load(Arc::clone(&app)));
    #[cfg(unix)]
    tokio::spawn(drain_on_sigusr1(Arc::clone(&app)));
    let mut listener = GuardedListener::new(
        listener,
        app.config.max_connections_per_address,
        app.config.address_limits_on_loopback,
        listener::Timeouts {
            head: Config::secs(app.config.request_timeout_secs),
            idle: Config::secs(app.config.keep_alive_secs),
        },
    )
    .with_proxies(app.proxies.clone());
    if let Some(acceptor) = tls {
        listener = listener.with_tls(acceptor);
    }
    let mut http = router(Arc::clone(&app));
    if let Some(routes) = routes {
        http = http.merge(routes(AccessGuard(Arc::clone(&app))));
    }
    let http = http.layer(axum::middleware::from_fn_with_state(Arc::clone(&app), refuse_cross_site_writes));
    let service = http.into_make_service_with_connect_info::<PeerAddr>();
    let served = axum::serve(listener, service).with_graceful_shutdown(signal).await;
    if app.is_draining() {
        drain(&app).await;
    }
    info!("shutting down: saying bye to every client");
    let _ = stopping.send(true);
    // Upgraded connections outlive axum's own tracking: wait for ours to finish their bye.
    lock(&app.done).take();
    let grace = Config::secs(app.config.shutdown_grace_secs);
    if tokio::time::timeout(grace, all_done.recv()).await.is_err() {
        warn!("some connections did not close within {grace:?}");
    }
    let stopper = Arc::clone(&app);
    tokio::task::spawn_blocking(move || stopper.stepper.stop()).await?;
    info!("stopped");
    Ok(served?)
}

/// Moves every session away (connected ones move themselves when told; detached ones are saved
/// here) and waits until none is left or the shutdown grace passed.
async fn drain(app: &Arc<App>) {
    let grace = Config::secs(app.config.shutdown_grace_secs);
    let deadline = tokio::time::Instant::now() + grace;
    let detached = lock(&app.registry).detached();
    for (id, epoch) in detached {
        session::move_session(app, &id, epoch).await;
    }
    while lock(&app.registry).len() > 0 && tokio::time::Instant::now() < deadline {
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    let left = lock(&app.registry).len();
    if left > 0 {
        warn!(left, "drained with sessions left after {grace:?}; they end");
    } else {
        info!("drained: every session moved");
    }
}

/// Tells the session-state store this server's load, and lets go of sessions others took over,
/// every second.
async fn report_load(app: Arc<App>) {
    let Some(store) = app.sessions.clone() else { return };
    let mut every = tokio::time::interval(std::time::Duration::from_secs(1));
    let mut shutdown = app.shutdown.clone();
    loop {
        tokio::select! {
            _ = every.tick() => {
                store.report_load(lock(&app.registry).len(), app.is_draining());
                for id in store.taken_elsewhere() {
                    if lock(&app.registry).take_away(&id) {
                        info!(session_id = id.as_str(), "another server took this session over; it goes on there");
                        let reason = "another server resumed it".to_owned();
                        let _ = app.stepper.request(|reply| stepper::Command::Release { id, reason, reply }).await;
                    }
                }
            }
            () = lifetime::stopping(&mut shutdown) => return,
        }
    }
}

/// SIGUSR1 starts draining.
#[cfg(unix)]
async fn drain_on_sigusr1(app: Arc<App>) {
    let Ok(mut signal) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::user_defined1()) else {
        return;
    };
    let mut shutdown = app.shutdown.clone();
    tokio::select! {
        _ = signal.recv() => {
            info!("SIGUSR1: draining");
            app.draining.send_replace(true);
        }
        () = lifetime::stopping(&mut shutdown) => {}
    }
}

/// Completes on SIGINT (Ctrl-C) or SIGTERM.
pub async fn shutdown_signal() {
    let interrupt = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = interrupt => {},
        () = terminate => {},
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    fn headers(pairs: &[(header::HeaderName, &'static str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.append(k.clone(), HeaderValue::from_static(v));
        }
        h
    }

    /// `/ws`'s check: a study token guards it.
    fn ws_check(headers: &HeaderMap, config: &Config) -> Result<(), String> {
        check_browser(headers, config, config.requires_tokens())
    }

    #[test]
    fn origins_are_checked_against_the_allow_list_and_the_host() {
        let config = Config { allowed_origins: vec!["http://lab:8080".to_string()], ..Config::default() };
        assert!(ws_check(&headers(&[]), &config).is_ok(), "no Origin: not a browser");
        assert!(ws_check(&headers(&[(header::ORIGIN, "http://lab:8080")]), &config).is_ok());
        let same = headers(&[(header::ORIGIN, "http://127.0.0.1:8620"), (header::HOST, "127.0.0.1:8620")]);
        assert!(ws_check(&same, &config).is_ok(), "same origin");
        let err = ws_check(&headers(&[(header::ORIGIN, "http://evil.example")]), &config).unwrap_err();
        assert!(err.contains("http://evil.example"), "{err}");
        let any = Config { allowed_origins: vec!["*".into()], ..Config::default() };
        assert!(ws_check(&headers(&[(header::ORIGIN, "http://x")]), &any).is_ok());
    }

    #[test]
    fn a_dns_rebinding_page_is_refused_without_a_token() {
        let rebound = headers(&[(header::ORIGIN, "http://evil.example:8620"), (header::HOST, "evil.example:8620")]);
        let err = ws_check(&rebound, &Config::default()).unwrap_err();
        assert!(err.contains("evil.example") && err.contains("allowed_hosts"), "{err}");
        let named = Config { allowed_hosts: vec!["evil.example".into()], ..Config::default() };
        assert!(ws_check(&rebound, &named).is_ok(), "a listed name is trusted");
        let tokened =
            Config { study_token: Some(touchwalker_proto::Secret::new("lab-token-123")), ..Config::default() };
        assert!(ws_check(&rebound, &tokened).is_ok(), "with a token the token guards the session");
        for host in ["localhost:8620", "[::1]:8620", "10.0.0.7:8620", "LOCALHOST"] {
            assert!(host_is_trusted(host, &[]), "{host}");
        }
        assert!(!host_is_trusted("lab-pc:8620", &[]));
    }

    #[test]
    fn a_page_elsewhere_cannot_reach_the_admin_surface_even_without_an_origin() {
        let open = Config::default();
        let admin = |h: &HeaderMap| check_browser(h, &open, open.admin_token.is_some());
        // DNS rebinding: a same-origin GET sends no Origin, only the Host the page was loaded from.
        let err = admin(&headers(&[(header::HOST, "evil.example:8620")])).unwrap_err();
        assert!(err.contains("evil.example") && err.contains("allowed_hosts"), "{err}");
        // A "simple request" from another page: its Origin or its Sec-Fetch-Site gives it away.
        let simple = headers(&[(header::HOST, "127.0.0.1:8620"), (header::ORIGIN, "http://evil.example")]);
        assert!(admin(&simple).unwrap_err().contains("allowed_origins"));
        let fetched = headers(&[
            (header::HOST, "127.0.0.1:8620"),
            (header::HeaderName::from_static("sec-fetch-site"), "cross-site"),
        ]);
        assert!(admin(&fetched).unwrap_err().contains("cross-site"));
        let guarded =
            Config { admin_token: Some(touchwalker_proto::Secret::new("admin-token-123")), ..Config::default() };
        assert!(check_browser(&simple, &guarded, true).is_err(), "a token does not let another page in");
        // The dashboard on this machine, and curl.
        for host in ["127.0.0.1:8620", "localhost:8620"] {
            let page = headers(&[
                (header::HOST, host),
                (header::ORIGIN, if host.starts_with('l') { "http://localhost:8620" } else { "http://127.0.0.1:8620" }),
                (header::HeaderName::from_static("sec-fetch-site"), "same-origin"),
            ]);
            assert!(admin(&page).is_ok(), "{host}");
        }
        assert!(admin(&headers(&[(header::HOST, "127.0.0.1:8620")])).is_ok(), "curl");
        assert!(admin(&headers(&[])).is_ok(), "no Host, no Origin: not a browser");
    }

    #[test]
    fn the_subprotocol_chooses_the_encoding() {
        assert_eq!(choose_encoding(&headers(&[])), Ok((Encoding::Json, false)));
        let both = headers(&[(header::SEC_WEBSOCKET_PROTOCOL, "chat, touchwalker.msgpack, touchwalker.json")]);
        assert_eq!(choose_encoding(&both), Ok((Encoding::MessagePack, true)));
        let err = choose_encoding(&headers(&[(header::SEC_WEBSOCKET_PROTOCOL, "chat")])).unwrap_err();
        assert!(err.contains("chat") && err.contains("touchwalker.json"), "{err}");
    }
}
