//! The study's HTTP surface (`docs/study.md`, "The API"). Under `/study/api/`:
//! - the experimenter's, behind the admin surface's check (the admin token, or a loopback peer
//!   without one): `state`, `stream` (server-sent events: the state every half second while it
//!   changes or sessions are live), `participants` (list, create), `participants/{label}/{action}`
//!   (start, pause, resume, advance, link), `participants/{label}/notes`, `answers.csv`,
//!   `recordings`, `recordings/{session}/{bvh|csv|jsonl}`, `end`;
//! - the participant's, with their own token as `Authorization: Bearer`: `me`, `me/answers`,
//!   `me/step`, `me/stage`, `me/region`. A participant token opens only its own participant's
//!   data and nothing of the experimenter's. A token never issued gets 401 and counts toward the
//!   address's failed attempts; a link made void (the study ended, a new link given) gets 410
//!   and does not count.
//!
//! `/study/` itself redirects to the dashboard page (`dashboard.html`, a file of the web
//! client that holds no data: it asks for the admin token and reads this API).

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use axum::Router;
use axum::body::{Body, Bytes};
use axum::extract::{ConnectInfo, Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde::Deserialize;
use touchwalker_proto::Secret;
use tracing::info;

use super::{Refusal, Study};
use crate::record::SessionFilter;
use crate::record::export;
use crate::serve::{AdminGate, ParticipantBook, PeerAddr, TokenCheck};

/// Largest request body the study API reads.
const MAX_BODY_BYTES: usize = 64 * 1024;
/// How often the dashboard's stream sends.
const STREAM_EVERY: Duration = Duration::from_millis(500);

struct Ctx {
    study: Arc<Study>,
    gate: AdminGate,
}

type Shared = State<Arc<Ctx>>;

/// The study's routes (merged into the server's).
pub fn routes(study: Arc<Study>, gate: AdminGate) -> Router {
    let ctx = Arc::new(Ctx { study, gate });
    Router::new()
        .route("/study", get(to_dashboard))
        .route("/study/", get(to_dashboard))
        .route("/study/api/state", get(state))
        .route("/study/api/stream", get(stream))
        .route("/study/api/participants", get(participants).post(create))
        .route("/study/api/participants/{label}/notes", post(notes))
        .route("/study/api/participants/{label}/{action}", post(control))
        .route("/study/api/answers.csv", get(answers_csv))
        .route("/study/api/recordings", get(recordings))
        .route("/study/api/recordings/{session}/{format}", get(export_session))
        .route("/study/api/end", post(end))
        .route("/study/api/me", get(me))
        .route("/study/api/me/answers", post(me_answers))
        .route("/study/api/me/step", post(me_step))
        .route("/study/api/me/stage", post(me_stage))
        .route("/study/api/me/region", post(me_region))
        .with_state(ctx)
}

fn json(status: StatusCode, value: &impl serde::Serialize) -> Response {
    let body = serde_json::to_string(value).unwrap_or_else(|_| "null".into()) + "\n";
    (status, [(header::CONTENT_TYPE, "application/json"), (header::CACHE_CONTROL, "no-store")], body).into_response()
}

fn text(status: StatusCode, message: String) -> Response {
    (status, [(header::CONTENT_TYPE, "text/plain; charset=utf-8")], message + "\n").into_response()
}

fn refused(r: Refusal) -> Response {
    text(StatusCode::from_u16(r.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR), r.message)
}

fn body_json<T: serde::de::DeserializeOwned>(body: &Bytes) -> Result<T, Response> {
    if body.len() > MAX_BODY_BYTES {
        return Err(text(StatusCode::PAYLOAD_TOO_LARGE, format!("the body is over {MAX_BODY_BYTES} bytes")));
    }
    serde_json::from_slice(body)
        .map_err(|e| text(StatusCode::BAD_REQUEST, format!("the body is not the JSON asked for: {e}")))
}

/// A participant's request: the participant its token names and its JSON body.
fn participant_request<T: serde::de::DeserializeOwned>(
    ctx: &Ctx,
    headers: &HeaderMap,
    peer: PeerAddr,
    body: &Bytes,
) -> Result<(String, T), Response> {
    let label = participant_of(ctx, headers, peer)?;
    Ok((label, body_json(body)?))
}

/// Runs blocking study work (it writes the recording) off the async threads.
async fn blocking<R: Send + 'static>(
    ctx: &Arc<Ctx>,
    f: impl FnOnce(&Study) -> Result<R, Refusal> + Send + 'static,
) -> Result<R, Response> {
    let study = Arc::clone(&ctx.study);
    match tokio::task::spawn_blocking(move || f(&study)).await {
        Ok(result) => result.map_err(refused),
        Err(e) => Err(text(StatusCode::INTERNAL_SERVER_ERROR, format!("the study request failed: {e}"))),
    }
}

async fn to_dashboard() -> Response {
    (StatusCode::SEE_OTHER, [(header::LOCATION, "/dashboard.html")]).into_response()
}

fn admin(ctx: &Ctx, headers: &HeaderMap, peer: PeerAddr) -> Result<(), Response> {
    ctx.gate.check(headers, peer)
}

/// The participant a request's bearer token belongs to, or the refusal.
fn participant_of(ctx: &Ctx, headers: &HeaderMap, peer: PeerAddr) -> Result<String, Response> {
    if let Some(wait) = ctx.gate.blocked(headers, peer) {
        let seconds = wait.as_secs().max(1);
        let message = format!("too many failed token attempts from this address; try again in {seconds} s");
        let mut refusal = text(StatusCode::TOO_MANY_REQUESTS, message);
        refusal.headers_mut().insert(header::RETRY_AFTER, seconds.into());
        return Err(refusal);
    }
    let offered = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::trim);
    let Some(offered) = offered else {
        return Err(text(
            StatusCode::UNAUTHORIZED,
            "this needs your participant token as `Authorization: Bearer <token>`".into(),
        ));
    };
    match ParticipantBook::check(ctx.study.as_ref(), &Secret::new(offered)) {
        TokenCheck::Valid(label) => Ok(label),
        TokenCheck::Void(why) => {
            info!(client = %ctx.gate.client_ip(headers, peer), "study request refused: a void participant link");
            Err(text(
                StatusCode::GONE,
                format!("this link no longer works ({why}); ask the experimenter for a new link"),
            ))
        }
        TokenCheck::Unknown => {
            ctx.gate.failed(headers, peer);
            info!(client = %ctx.gate.client_ip(headers, peer), "study request refused: not a participant token");
            Err(text(
                StatusCode::UNAUTHORIZED,
                "this link's token is not known to this server; open the whole link again, or ask the experimenter \
                 for a new link"
                    .into(),
            ))
        }
    }
}

fn state_value(study: &Study) -> serde_json::Value {
    let mut sessions = study.live.snapshot(crate::serve::tap::now_ms());
    for s in &mut sessions {
        if s.task.is_none() {
            s.task = s.stage.as_ref().and_then(|stage| study.stage_tasks.get(stage)).cloned();
        }
    }
    serde_json::json!({
        "study": {
            "id": study.file.id,
            "title": study.file.title,
            "conditions": study.file.conditions,
            "order": study.file.order,
            "ended": study.ended(),
        },
        // A changed instance tells the dashboard the server restarted (its links still work).
        "server": { "instance": study.instance, "opened_ms": study.opened_ms },
        "participants": study.participants(),
        "sessions": sessions,
        "version": study.version.load(Ordering::Relaxed),
    })
}

async fn state(State(ctx): Shared, ConnectInfo(peer): ConnectInfo<PeerAddr>, headers: HeaderMap) -> Response {
    if let Err(r) = admin(&ctx, &headers, peer) {
        return r;
    }
    json(StatusCode::OK, &state_value(&ctx.study))
}

async fn stream(State(ctx): Shared, ConnectInfo(peer): ConnectInfo<PeerAddr>, headers: HeaderMap) -> Response {
    if let Err(r) = admin(&ctx, &headers, peer) {
        return r;
    }
    let study = Arc::clone(&ctx.study);
    let events = futures_util::stream::unfold((study, 0u64, true), |(study, last, first)| async move {
        if !first {
            tokio::time::sleep(STREAM_EVERY).await;
        }
        if study.closing() {
            return None;
        }
        let value = state_value(&study);
        let version = study.version.load(Ordering::Relaxed);
        let live = value["sessions"].as_array().is_some_and(|s| !s.is_empty());
        // A comment keeps the connection open when nothing moved.
        let chunk = if first || version != last || live {
            format!("event: state\ndata: {value}\n\n")
        } else {
            ": idle\n\n".to_owned()
        };
        Some((Ok::<_, std::convert::Infallible>(Bytes::from(chunk)), (study, version, false)))
    });
    ([(header::CONTENT_TYPE, "text/event-stream"), (header::CACHE_CONTROL, "no-store")], Body::from_stream(events))
        .into_response()
}

async fn participants(State(ctx): Shared, ConnectInfo(peer): ConnectInfo<PeerAddr>, headers: HeaderMap) -> Response {
    if let Err(r) = admin(&ctx, &headers, peer) {
        return r;
    }
    json(StatusCode::OK, &ctx.study.participants())
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct CreateBody {
    #[serde(default)]
    label: Option<String>,
}

async fn create(
    State(ctx): Shared,
    ConnectInfo(peer): ConnectInfo<PeerAddr>,
    headers: HeaderMap,
    body: Bytes,
) -> Response {
    if let Err(r) = admin(&ctx, &headers, peer) {
        return r;
    }
    let request: CreateBody = if body.is_empty() {
        CreateBody::default()
    } else {
        match body_json(&body) {
            Ok(b) => b,
            Err(r) => return r,
        }
    };
    match blocking(&ctx, move |s| s.create(request.label)).await {
        Ok(view) => {
            info!(participant = view.participant.as_str(), order = ?view.order, "study participant created");
            json(StatusCode::CREATED, &view)
        }
        Err(r) => r,
    }
}

async fn control(
    State(ctx): Shared,
    ConnectInfo(peer): ConnectInfo<PeerAddr>,
    Path((label, action)): Path<(String, String)>,
    headers: HeaderMap,
) -> Response {
    if let Err(r) = admin(&ctx, &headers, peer) {
        return r;
    }
    match blocking(&ctx, move |s| s.control(&label, &action)).await {
        Ok(view) => json(StatusCode::OK, &view),
        Err(r) => r,
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NotesBody {
    notes: String,
}

async fn notes(
    State(ctx): Shared,
    ConnectInfo(peer): ConnectInfo<PeerAddr>,
    Path(label): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> Response {
    if let Err(r) = admin(&ctx, &headers, peer) {
        return r;
    }
    let request: NotesBody = match body_json(&body) {
        Ok(b) => b,
        Err(r) => return r,
    };
    match blocking(&ctx, move |s| s.set_notes(&label, request.notes)).await {
        Ok(view) => json(StatusCode::OK, &view),
        Err(r) => r,
    }
}

async fn answers_csv(State(ctx): Shared, ConnectInfo(peer): ConnectInfo<PeerAddr>, headers: HeaderMap) -> Response {
    if let Err(r) = admin(&ctx, &headers, peer) {
        return r;
    }
    match blocking(&ctx, Study::answers_csv).await {
        Ok(csv) => (
            [
                (header::CONTENT_TYPE, "text/csv; charset=utf-8".to_owned()),
                (header::CONTENT_DISPOSITION, format!("attachment; filename=\"{}-answers.csv\"", ctx.study.file.id)),
            ],
            csv,
        )
            .into_response(),
        Err(r) => r,
    }
}

async fn recordings(State(ctx): Shared, ConnectInfo(peer): ConnectInfo<PeerAddr>, headers: HeaderMap) -> Response {
    if let Err(r) = admin(&ctx, &headers, peer) {
        return r;
    }
    match blocking(&ctx, |s| s.with_store(|store| store.sessions(&SessionFilter::default()))).await {
        Ok(sessions) => json(StatusCode::OK, &sessions),
        Err(r) => r,
    }
}

async fn export_session(
    State(ctx): Shared,
    ConnectInfo(peer): ConnectInfo<PeerAddr>,
    Path((session, format)): Path<(String, String)>,
    headers: HeaderMap,
) -> Response {
    if let Err(r) = admin(&ctx, &headers, peer) {
        return r;
    }
    let format = match export::Format::parse(&format) {
        Ok(f) => f,
        Err(_) => {
            return text(StatusCode::NOT_FOUND, format!("`{format}` is not an export format; use bvh, csv or jsonl"));
        }
    };
    let id = session.clone();
    let exported = blocking(&ctx, move |s| {
        s.with_store(|store| {
            let summary = crate::record::store::find_session(store, &id)?;
            let frames = store.frames(&id)?;
            let model = store.model(&summary.session.model_name, &summary.session.model_hash)?;
            Ok((frames, model))
        })
        .and_then(|(frames, model)| {
            let model =
                model.ok_or_else(|| Refusal::new(500, "the recording lacks this session's model description"))?;
            let bad = |m: String| Refusal::new(500, m);
            Ok(match format {
                export::Format::Bvh => export::to_bvh(&model, &frames).map_err(bad)?,
                export::Format::Csv => {
                    export::to_csv(&model.skeleton().map_err(|e| bad(e.to_string()))?.names, &frames)
                }
                export::Format::Jsonl => export::to_touch_trace(&frames, model.fps, model.max_turn_rad),
                export::Format::Xdf => {
                    return Err(Refusal::new(404, "XDF comes from `recordings export --format xdf` (docs/lsl.md)"));
                }
            })
        })
    })
    .await;
    match exported {
        Ok(body) => (
            [
                (header::CONTENT_TYPE, "application/octet-stream".to_owned()),
                (header::CONTENT_DISPOSITION, format!("attachment; filename=\"{session}.{}\"", format.extension())),
            ],
            body,
        )
            .into_response(),
        Err(r) => r,
    }
}

async fn end(State(ctx): Shared, ConnectInfo(peer): ConnectInfo<PeerAddr>, headers: HeaderMap) -> Response {
    if let Err(r) = admin(&ctx, &headers, peer) {
        return r;
    }
    match blocking(&ctx, Study::end).await {
        Ok(()) => {
            info!(study = ctx.study.file.id.as_str(), "study ended: participant links are void");
            json(StatusCode::OK, &serde_json::json!({ "ended": true }))
        }
        Err(r) => r,
    }
}

/// What a participant's page needs: their progress, the study's forms and texts.
async fn me(State(ctx): Shared, ConnectInfo(peer): ConnectInfo<PeerAddr>, headers: HeaderMap) -> Response {
    let label = match participant_of(&ctx, &headers, peer) {
        Ok(l) => l,
        Err(r) => return r,
    };
    let study = &ctx.study;
    json(
        StatusCode::OK,
        &serde_json::json!({
            "study": {
                "id": study.file.id,
                "title": study.file.title,
                "region_sizes": study.file.region_sizes,
                "consent": study.file.consent,
                "interview": study.file.interview,
                "thanks": study.file.thanks,
                "forms": study.file.forms,
            },
            "me": study.participant_view(&label),
        }),
    )
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AnswersBody {
    form: String,
    answers: serde_json::Map<String, serde_json::Value>,
}

async fn me_answers(
    State(ctx): Shared,
    ConnectInfo(peer): ConnectInfo<PeerAddr>,
    headers: HeaderMap,
    body: Bytes,
) -> Response {
    let (label, request): (String, AnswersBody) = match participant_request(&ctx, &headers, peer, &body) {
        Ok(r) => r,
        Err(r) => return r,
    };
    match blocking(&ctx, move |s| s.answer(&label, &request.form, &request.answers)).await {
        Ok(count) => json(StatusCode::OK, &serde_json::json!({ "recorded": count })),
        Err(r) => r,
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StepBody {
    /// The step the participant finished.
    done: usize,
}

async fn me_step(
    State(ctx): Shared,
    ConnectInfo(peer): ConnectInfo<PeerAddr>,
    headers: HeaderMap,
    body: Bytes,
) -> Response {
    let (label, request): (String, StepBody) = match participant_request(&ctx, &headers, peer, &body) {
        Ok(r) => r,
        Err(r) => return r,
    };
    match blocking(&ctx, move |s| s.finish_step(&label, request.done)).await {
        Ok(view) => json(StatusCode::OK, &view),
        Err(r) => r,
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StageBody {
    /// The current step (a tutorial or task).
    step: usize,
    /// The stage of its task the page shows now (0 = the first).
    stage: usize,
}

async fn me_stage(
    State(ctx): Shared,
    ConnectInfo(peer): ConnectInfo<PeerAddr>,
    headers: HeaderMap,
    body: Bytes,
) -> Response {
    let (label, request): (String, StageBody) = match participant_request(&ctx, &headers, peer, &body) {
        Ok(r) => r,
        Err(r) => return r,
    };
    match blocking(&ctx, move |s| s.reach_stage(&label, request.step, request.stage)).await {
        Ok(view) => json(StatusCode::OK, &view),
        Err(r) => r,
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RegionBody {
    scale: f32,
}

async fn me_region(
    State(ctx): Shared,
    ConnectInfo(peer): ConnectInfo<PeerAddr>,
    headers: HeaderMap,
    body: Bytes,
) -> Response {
    let (label, request): (String, RegionBody) = match participant_request(&ctx, &headers, peer, &body) {
        Ok(r) => r,
        Err(r) => return r,
    };
    match blocking(&ctx, move |s| s.choose_region(&label, request.scale)).await {
        Ok(()) => json(StatusCode::OK, &serde_json::json!({ "region_scale": request.scale })),
        Err(r) => r,
    }
}
