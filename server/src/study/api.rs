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
use axum::extract::{ConnectInfo, FromRef, Path, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde::Deserialize;
use touchwalker_proto::Secret;
use tracing::info;

use super::Study;
use crate::record::SessionFilter;
use crate::record::export;
use crate::serve::{AccessGuard, Admin, HttpError, ParticipantBook, PeerAddr, TokenCheck};

/// Largest request body the study API reads.
const MAX_BODY_BYTES: usize = 64 * 1024;
/// How often the dashboard's stream sends.
const STREAM_EVERY: Duration = Duration::from_millis(500);

struct Ctx {
    study: Arc<Study>,
    gate: AccessGuard,
}

type Shared = State<Arc<Ctx>>;

/// The experimenter's routes take [`Admin`], which checks the request through the server's gate.
impl FromRef<Arc<Ctx>> for AccessGuard {
    fn from_ref(ctx: &Arc<Ctx>) -> Self {
        ctx.gate.clone()
    }
}

/// A handler's answer: its response, or the refusal.
type Answer = Result<Response, HttpError>;

/// The study's routes (merged into the server's).
pub fn routes(study: Arc<Study>, gate: AccessGuard) -> Router {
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

fn body_json<T: serde::de::DeserializeOwned>(body: &Bytes) -> Result<T, HttpError> {
    if body.len() > MAX_BODY_BYTES {
        return Err(HttpError::new(StatusCode::PAYLOAD_TOO_LARGE, format!("the body is over {MAX_BODY_BYTES} bytes")));
    }
    serde_json::from_slice(body)
        .map_err(|e| HttpError::new(StatusCode::BAD_REQUEST, format!("the body is not the JSON asked for: {e}")))
}

/// A participant's request: the participant its token names and its JSON body.
fn participant_request<T: serde::de::DeserializeOwned>(
    ctx: &Ctx,
    headers: &HeaderMap,
    peer: PeerAddr,
    body: &Bytes,
) -> Result<(String, T), HttpError> {
    let label = participant_of(ctx, headers, peer)?;
    Ok((label, body_json(body)?))
}

/// Runs blocking study work (it writes the recording) off the async threads.
async fn blocking<R: Send + 'static>(
    ctx: &Arc<Ctx>,
    f: impl FnOnce(&Study) -> Result<R, HttpError> + Send + 'static,
) -> Result<R, HttpError> {
    let study = Arc::clone(&ctx.study);
    match tokio::task::spawn_blocking(move || f(&study)).await {
        Ok(result) => result,
        Err(e) => Err(HttpError::new(StatusCode::INTERNAL_SERVER_ERROR, format!("the study request failed: {e}"))),
    }
}

async fn to_dashboard() -> Response {
    (StatusCode::SEE_OTHER, [(header::LOCATION, "/dashboard.html")]).into_response()
}

/// The participant a request's bearer token belongs to, or the refusal.
fn participant_of(ctx: &Ctx, headers: &HeaderMap, peer: PeerAddr) -> Result<String, HttpError> {
    if let Some(wait) = ctx.gate.blocked(headers, peer) {
        let seconds = wait.as_secs().max(1);
        let message = format!("too many failed token attempts from this address; try again in {seconds} s");
        return Err(HttpError::new(StatusCode::TOO_MANY_REQUESTS, message).retry_after(seconds));
    }
    let offered = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::trim);
    let Some(offered) = offered else {
        return Err(HttpError::new(
            StatusCode::UNAUTHORIZED,
            "this needs your participant token as `Authorization: Bearer <token>`",
        ));
    };
    match ParticipantBook::check(ctx.study.as_ref(), &Secret::new(offered)) {
        TokenCheck::Valid(label) => Ok(label),
        TokenCheck::Void(why) => {
            info!(client = %ctx.gate.client_ip(headers, peer), "study request refused: a void participant link");
            Err(HttpError::new(
                StatusCode::GONE,
                format!("this link no longer works ({why}); ask the experimenter for a new link"),
            ))
        }
        TokenCheck::Unknown => {
            ctx.gate.failed(headers, peer);
            info!(client = %ctx.gate.client_ip(headers, peer), "study request refused: not a participant token");
            Err(HttpError::new(
                StatusCode::UNAUTHORIZED,
                "this link's token is not known to this server; open the whole link again, or ask the experimenter \
                 for a new link",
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

async fn state(State(ctx): Shared, _: Admin) -> Response {
    json(StatusCode::OK, &state_value(&ctx.study))
}

async fn stream(State(ctx): Shared, _: Admin) -> Response {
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

async fn participants(State(ctx): Shared, _: Admin) -> Response {
    json(StatusCode::OK, &ctx.study.participants())
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct CreateBody {
    #[serde(default)]
    label: Option<String>,
}

async fn create(State(ctx): Shared, _: Admin, body: Bytes) -> Answer {
    let request: CreateBody = if body.is_empty() { CreateBody::default() } else { body_json(&body)? };
    let view = blocking(&ctx, move |s| s.create(request.label)).await?;
    info!(participant = view.participant.as_str(), order = ?view.order, "study participant created");
    Ok(json(StatusCode::CREATED, &view))
}

async fn control(State(ctx): Shared, _: Admin, Path((label, action)): Path<(String, String)>) -> Answer {
    let view = blocking(&ctx, move |s| s.control(&label, &action)).await?;
    Ok(json(StatusCode::OK, &view))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NotesBody {
    notes: String,
}

async fn notes(State(ctx): Shared, _: Admin, Path(label): Path<String>, body: Bytes) -> Answer {
    let request: NotesBody = body_json(&body)?;
    let view = blocking(&ctx, move |s| s.set_notes(&label, request.notes)).await?;
    Ok(json(StatusCode::OK, &view))
}

async fn answers_csv(State(ctx): Shared, _: Admin) -> Answer {
    let csv = blocking(&ctx, Study::answers_csv).await?;
    let disposition = format!("attachment; filename=\"{}-answers.csv\"", ctx.study.file.id);
    let headers =
        [(header::CONTENT_TYPE, "text/csv; charset=utf-8".to_owned()), (header::CONTENT_DISPOSITION, disposition)];
    Ok((headers, csv).into_response())
}

async fn recordings(State(ctx): Shared, _: Admin) -> Answer {
    let sessions = blocking(&ctx, |s| s.with_store(|store| store.sessions(&SessionFilter::default()))).await?;
    Ok(json(StatusCode::OK, &sessions))
}

async fn export_session(State(ctx): Shared, _: Admin, Path((session, format)): Path<(String, String)>) -> Answer {
    let format = export::Format::parse(&format).map_err(|_| {
        HttpError::new(StatusCode::NOT_FOUND, format!("`{format}` is not an export format; use bvh, csv or jsonl"))
    })?;
    let id = session.clone();
    let body = blocking(&ctx, move |s| {
        let (frames, model) = s.with_store(|store| {
            let summary = crate::record::store::find_session(store, &id)?;
            let frames = store.frames(&id)?;
            let model = store.model(&summary.session.model_name, &summary.session.model_hash)?;
            Ok((frames, model))
        })?;
        let bad = |m: String| HttpError::new(StatusCode::INTERNAL_SERVER_ERROR, m);
        let model = model.ok_or_else(|| bad("the recording lacks this session's model description".into()))?;
        Ok(match format {
            export::Format::Bvh => export::to_bvh(&model, &frames).map_err(bad)?,
            export::Format::Csv => export::to_csv(&model.skeleton().map_err(|e| bad(e.to_string()))?.names, &frames),
            export::Format::Jsonl => export::to_touch_trace(&frames, model.fps, model.max_turn_rad),
            export::Format::Xdf => {
                let message = "XDF comes from `recordings export --format xdf` (docs/lsl.md)";
                return Err(HttpError::new(StatusCode::NOT_FOUND, message));
            }
        })
    })
    .await?;
    let disposition = format!("attachment; filename=\"{session}.{}\"", format.extension());
    let headers =
        [(header::CONTENT_TYPE, "application/octet-stream".to_owned()), (header::CONTENT_DISPOSITION, disposition)];
    Ok((headers, body).into_response())
}

async fn end(State(ctx): Shared, _: Admin) -> Answer {
    blocking(&ctx, Study::end).await?;
    info!(study = ctx.study.file.id.as_str(), "study ended: participant links are void");
    Ok(json(StatusCode::OK, &serde_json::json!({ "ended": true })))
}

/// What a participant's page needs: their progress, the study's forms and texts.
async fn me(State(ctx): Shared, ConnectInfo(peer): ConnectInfo<PeerAddr>, headers: HeaderMap) -> Answer {
    let label = participant_of(&ctx, &headers, peer)?;
    let study = &ctx.study;
    Ok(json(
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
    ))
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
) -> Answer {
    let (label, request): (String, AnswersBody) = participant_request(&ctx, &headers, peer, &body)?;
    let count = blocking(&ctx, move |s| s.answer(&label, &request.form, &request.answers)).await?;
    Ok(json(StatusCode::OK, &serde_json::json!({ "recorded": count })))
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
) -> Answer {
    let (label, request): (String, StepBody) = participant_request(&ctx, &headers, peer, &body)?;
    let view = blocking(&ctx, move |s| s.finish_step(&label, request.done)).await?;
    Ok(json(StatusCode::OK, &view))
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
) -> Answer {
    let (label, request): (String, StageBody) = participant_request(&ctx, &headers, peer, &body)?;
    let view = blocking(&ctx, move |s| s.reach_stage(&label, request.step, request.stage)).await?;
    Ok(json(StatusCode::OK, &view))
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
) -> Answer {
    let (label, request): (String, RegionBody) = participant_request(&ctx, &headers, peer, &body)?;
    blocking(&ctx, move |s| s.choose_region(&label, request.scale)).await?;
    Ok(json(StatusCode::OK, &serde_json::json!({ "region_scale": request.scale })))
}
