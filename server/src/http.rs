//! The HTTP API (axum), for curl and dashboards: the same operations as gRPC
//! as JSON, server-sent events for watching a session, health, readiness,
//! Prometheus metrics and the OpenAPI document.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::rejection::JsonRejection;
use axum::extract::{DefaultBodyLimit, FromRef, FromRequest, Multipart, Path, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::{self, Next};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Json, Router};
use base64::Engine as _;
use metrics_exporter_prometheus::PrometheusHandle;
use serde::Deserialize;
use tokio_stream::{Stream, StreamExt};
use tracing::Instrument;

use crate::app::{AppState, CorrectionRequest};
use crate::auth::Auth;
use crate::error::ServeError;
use crate::openpi::{self, OpenpiConfig, OpenpiState};
use crate::step::{check_deadline, run_step};
use crate::validation::{check_id, validate_step, FrameInput, Mode, RawStep, ResumeState};

pub const OPENAPI: &str = include_str!("openapi.json");

#[derive(Clone)]
struct HttpState {
    app: Arc<AppState>,
    metrics: PrometheusHandle,
    openpi: OpenpiState,
}

impl FromRef<HttpState> for OpenpiState {
    fn from_ref(s: &HttpState) -> Self {
        s.openpi.clone()
    }
}

pub fn router(
    app: Arc<AppState>,
    metrics: PrometheusHandle,
    openpi: Arc<OpenpiConfig>,
    body_read_timeout: Duration,
) -> Router {
    let limit = app.max_body_bytes;
    let auth = app.auth.clone();
    let openpi = OpenpiState {
        app: app.clone(),
        config: openpi,
    };
    let state = HttpState {
        app,
        metrics,
        openpi,
    };
    let api = Router::new()
        .route("/v1/model", get(model))
        .route("/v1/label", post(label))
        .route("/v1/motions", post(motions))
        .route("/v1/sessions/{id}", get(session))
        .route("/v1/sessions/{id}/step", post(step))
        .route(
            "/v1/sessions/{id}/correction",
            put(set_correction).delete(clear_correction),
        )
        .route("/v1/sessions/{id}/events", get(events))
        .route("/v1/sessions/{id}/outcome", post(end_episode))
        .route("/v1/openpi", get(openpi::upgrade))
        .route_layer(middleware::from_fn_with_state(auth, require_token));
    Router::new()
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics_text))
        .route("/openapi.json", get(openapi))
        .merge(api)
        .layer(middleware::from_fn_with_state(
            BodyReadLimits {
                timeout: body_read_timeout,
                max_bytes: limit,
            },
            read_body_in_time,
        ))
        .layer(DefaultBodyLimit::max(limit))
        .with_state(state)
}

#[derive(Clone, Copy)]
struct BodyReadLimits {
    timeout: Duration,
    max_bytes: usize,
}

/// Reads the whole request body, within its time and size limits, before
/// any handler runs: a trickled or stalled upload gets 408 instead of
/// holding its connection open.
async fn read_body_in_time(
    State(limits): State<BodyReadLimits>,
    request: Request,
    next: Next,
) -> Response {
    let (parts, body) = request.into_parts();
    let read = axum::body::to_bytes(body, limits.max_bytes);
    match tokio::time::timeout(limits.timeout, read).await {
        Ok(Ok(bytes)) => next.run(Request::from_parts(parts, bytes.into())).await,
        Ok(Err(e)) if e.to_string().contains("length limit") => ServeError::PayloadTooLarge(
            format!("over {} bytes (--max-body-bytes)", limits.max_bytes),
        )
        .into_response(),
        Ok(Err(e)) => {
            ServeError::invalid("body", format!("reading the request body: {e}")).into_response()
        }
        Err(_) => ServeError::RequestTimeout(format!(
            "the request body did not arrive within {} s (--body-read-timeout-secs)",
            limits.timeout.as_secs()
        ))
        .into_response(),
    }
}

/// The openpi protocol alone at `/`, where openpi clients connect by default.
pub fn openpi_root_router(app: Arc<AppState>, openpi: Arc<OpenpiConfig>) -> Router {
    let auth = app.auth.clone();
    Router::new()
        .route("/", get(openpi::upgrade))
        .route_layer(middleware::from_fn_with_state(auth, require_token))
        .with_state(OpenpiState {
            app,
            config: openpi,
        })
}

async fn require_token(State(auth): State<Auth>, request: Request, next: Next) -> Response {
    let header = request
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    if auth.allows(header) {
        next.run(request).await
    } else {
        ServeError::Unauthenticated.into_response()
    }
}

async fn readyz(State(s): State<HttpState>) -> Response {
    if s.app.engine.is_ready() {
        (StatusCode::OK, "ready\n").into_response()
    } else {
        (StatusCode::SERVICE_UNAVAILABLE, "warming up\n").into_response()
    }
}

async fn metrics_text(State(s): State<HttpState>) -> Response {
    metrics::gauge!(crate::metrics::READY).set(if s.app.engine.is_ready() { 1.0 } else { 0.0 });
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        s.metrics.render(),
    )
        .into_response()
}

async fn openapi() -> Response {
    ([(header::CONTENT_TYPE, "application/json")], OPENAPI).into_response()
}

/// A JSON body, with extraction failures in the server's error format.
struct JsonBody<T>(T);

impl<T: serde::de::DeserializeOwned, S: Send + Sync> FromRequest<S> for JsonBody<T> {
    type Rejection = ServeError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        match Json::<T>::from_request(req, state).await {
            Ok(Json(v)) => Ok(JsonBody(v)),
            Err(rejection) => Err(json_error(rejection)),
        }
    }
}

fn json_error(rejection: JsonRejection) -> ServeError {
    match rejection.status() {
        StatusCode::PAYLOAD_TOO_LARGE => ServeError::PayloadTooLarge(rejection.body_text()),
        StatusCode::UNSUPPORTED_MEDIA_TYPE => {
            ServeError::UnsupportedMediaType("send application/json".into())
        }
        _ => ServeError::invalid("body", rejection.body_text()),
    }
}

async fn model(State(s): State<HttpState>) -> Response {
    Json(s.app.model()).into_response()
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LabelBody {
    actions: Vec<Vec<f32>>,
}

async fn label(
    State(s): State<HttpState>,
    JsonBody(body): JsonBody<LabelBody>,
) -> Result<Response, ServeError> {
    let motions = s.app.label(&body.actions)?;
    Ok(Json(serde_json::json!({ "motions": motions })).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawJson {
    rgb8_base64: String,
    width: u32,
    height: u32,
}

fn decode_base64(field: &'static str, text: &str) -> Result<Vec<u8>, ServeError> {
    base64::engine::general_purpose::STANDARD
        .decode(text.trim())
        .map_err(|e| ServeError::invalid(field, format!("is not valid base64: {e}")))
}

fn json_frame(
    image_base64: Option<String>,
    raw: Option<RawJson>,
) -> Result<Option<FrameInput>, ServeError> {
    match (image_base64, raw) {
        (Some(_), Some(_)) => Err(ServeError::invalid(
            "frame",
            "send image_base64 or raw, not both",
        )),
        (Some(b), None) => Ok(Some(FrameInput::Encoded(decode_base64(
            "image_base64",
            &b,
        )?))),
        (None, Some(r)) => Ok(Some(FrameInput::Raw {
            data: decode_base64("raw.rgb8_base64", &r.rgb8_base64)?,
            width: r.width,
            height: r.height,
        })),
        (None, None) => Ok(None),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MotionsBody {
    task: String,
    image_base64: Option<String>,
    raw: Option<RawJson>,
    #[serde(default)]
    top_k: u32,
    #[serde(default)]
    beam_width: u32,
    #[serde(default)]
    state: Vec<f32>,
}

async fn motions(
    State(s): State<HttpState>,
    JsonBody(b): JsonBody<MotionsBody>,
) -> Result<Response, ServeError> {
    let frame = json_frame(b.image_base64, b.raw)?;
    let motions = s
        .app
        .top_motions(frame, b.state, b.task, b.top_k, b.beam_width)
        .await?;
    let motions: Vec<_> = motions
        .into_iter()
        .map(|m| serde_json::json!({ "motion": m.motion, "log_prob": m.log_prob }))
        .collect();
    Ok(Json(serde_json::json!({ "motions": motions })).into_response())
}

async fn session(
    State(s): State<HttpState>,
    Path(id): Path<String>,
) -> Result<Response, ServeError> {
    Ok(Json(s.app.session(&id)?).into_response())
}

/// The JSON body of `POST /v1/sessions/{id}/step`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepJson {
    task: String,
    #[serde(default)]
    episode_id: String,
    #[serde(default)]
    mode: String,
    #[serde(default)]
    period: u64,
    image_base64: Option<String>,
    raw: Option<RawJson>,
    #[serde(default)]
    client_time_unix_us: u64,
    resume: Option<ResumeState>,
    #[serde(default)]
    state: Vec<f32>,
    #[serde(default)]
    operator_action: Vec<f32>,
}

impl StepJson {
    /// The step it asks for, its frame decoded from base64; nothing is checked yet.
    pub fn into_raw(self, session_id: String) -> Result<RawStep, ServeError> {
        Ok(RawStep {
            session_id,
            frame: json_frame(self.image_base64, self.raw)?,
            mode: Mode::parse_requested(&self.mode, self.period)?,
            episode_id: self.episode_id,
            task: self.task,
            client_time_unix_us: self.client_time_unix_us,
            resume: self.resume,
            state: self.state,
            operator_action: self.operator_action,
        })
    }
}

/// A step body: JSON with a base64 frame, or a multipart form with an `image` file.
async fn step_from_request(session_id: String, request: Request) -> Result<RawStep, ServeError> {
    let content_type = request
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_ascii_lowercase();
    if content_type.starts_with("application/json") {
        let JsonBody(body) = JsonBody::<StepJson>::from_request(request, &()).await?;
        return body.into_raw(session_id);
    }
    if !content_type.starts_with("multipart/form-data") {
        return Err(ServeError::UnsupportedMediaType(format!(
            "{content_type:?}; send application/json or multipart/form-data"
        )));
    }
    let mut form = Multipart::from_request(request, &())
        .await
        .map_err(|e| ServeError::invalid("body", e.body_text()))?;
    let mut fields: std::collections::HashMap<String, Vec<u8>> = Default::default();
    loop {
        let field = match form.next_field().await {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) if e.status() == StatusCode::PAYLOAD_TOO_LARGE => {
                return Err(ServeError::PayloadTooLarge(e.body_text()))
            }
            Err(e) => return Err(ServeError::invalid("body", e.body_text())),
        };
        let name = field.name().unwrap_or("").to_string();
        if ![
            "image",
            "task",
            "episode_id",
            "mode",
            "period",
            "client_time_unix_us",
            "state",
            "operator_action",
        ]
        .contains(&name.as_str())
        {
            return Err(ServeError::invalid(
                "body",
                format!("unknown form field {name:?}"),
            ));
        }
        let bytes = field.bytes().await.map_err(|e| {
            if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                ServeError::PayloadTooLarge(e.body_text())
            } else {
                ServeError::invalid("body", e.body_text())
            }
        })?;
        fields.insert(name, bytes.to_vec());
    }
    let text = |name: &'static str| -> Result<String, ServeError> {
        fields
            .get(name)
            .map(|b| {
                String::from_utf8(b.clone()).map_err(|_| ServeError::invalid(name, "is not UTF-8"))
            })
            .transpose()
            .map(Option::unwrap_or_default)
    };
    let number = |name: &'static str| -> Result<u64, ServeError> {
        let t = text(name)?;
        if t.is_empty() {
            return Ok(0);
        }
        t.trim()
            .parse()
            .map_err(|_| ServeError::invalid(name, format!("{t:?} is not a number")))
    };
    let period = number("period")?;
    Ok(RawStep {
        session_id,
        task: text("task")?,
        episode_id: text("episode_id")?,
        mode: Mode::parse_requested(&text("mode")?, period)?,
        client_time_unix_us: number("client_time_unix_us")?,
        state: number_list("state", &text("state")?)?,
        operator_action: number_list("operator_action", &text("operator_action")?)?,
        frame: fields.remove("image").map(FrameInput::Encoded),
        resume: None,
    })
}

/// A multipart list field such as `state`: the values comma-separated (`0.1,-0.2,0.3`).
fn number_list(field: &'static str, text: &str) -> Result<Vec<f32>, ServeError> {
    let text = text.trim();
    if text.is_empty() {
        return Ok(vec![]);
    }
    text.split(',')
        .enumerate()
        .map(|(i, v)| {
            v.trim().parse::<f32>().map_err(|_| {
                ServeError::invalid(field, format!("value {i} ({:?}) is not a number", v.trim()))
            })
        })
        .collect()
}

fn deadline(headers: &HeaderMap, default: Duration) -> Result<Duration, ServeError> {
    match headers.get("x-rth-deadline-ms") {
        None => Ok(default),
        Some(v) => v
            .to_str()
            .ok()
            .and_then(|s| s.trim().parse::<u64>().ok())
            .map(Duration::from_millis)
            .ok_or_else(|| {
                ServeError::invalid("x-rth-deadline-ms", "must be a number of milliseconds")
            }),
    }
}

async fn step(
    State(s): State<HttpState>,
    Path(id): Path<String>,
    request: Request,
) -> Result<Response, ServeError> {
    let span = tracing::info_span!("step", session = %id, step = tracing::field::Empty);
    let received = Instant::now();
    async move {
        let deadline = deadline(request.headers(), s.app.default_deadline)?;
        check_deadline(&s.app, deadline)?;
        let raw = step_from_request(id, request).await?;
        let valid = validate_step(&s.app.policy, raw).await?;
        let outcome = run_step(&s.app, valid, received, deadline).await?;
        tracing::Span::current().record("step", outcome.step_index);
        tracing::debug!(motion = %outcome.motion_used, "step done");
        Ok(Json(outcome).into_response())
    }
    .instrument(span)
    .await
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CorrectionBody {
    motion: String,
    #[serde(default)]
    expire_after_steps: u64,
    #[serde(default)]
    expire_after_seconds: f64,
    #[serde(default)]
    free_text: bool,
}

async fn set_correction(
    State(s): State<HttpState>,
    Path(id): Path<String>,
    JsonBody(b): JsonBody<CorrectionBody>,
) -> Result<Response, ServeError> {
    let view = s.app.set_correction(CorrectionRequest {
        session_id: id,
        motion: b.motion,
        expire_after_steps: b.expire_after_steps,
        expire_after_seconds: b.expire_after_seconds,
        free_text: b.free_text,
    })?;
    Ok(Json(view).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct OutcomeBody {
    #[serde(default)]
    episode_id: String,
    success: bool,
}

async fn end_episode(
    State(s): State<HttpState>,
    Path(id): Path<String>,
    JsonBody(b): JsonBody<OutcomeBody>,
) -> Result<Response, ServeError> {
    let ended = s.app.end_episode(&id, &b.episode_id, b.success).await?;
    Ok(Json(ended).into_response())
}

async fn clear_correction(
    State(s): State<HttpState>,
    Path(id): Path<String>,
) -> Result<Response, ServeError> {
    Ok(Json(s.app.clear_correction(&id)?).into_response())
}

async fn events(
    State(s): State<HttpState>,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ServeError> {
    check_id("session_id", &id, true)?;
    let stream = s
        .app
        .until_stopped(s.app.sessions.get_or_create(&id)?.watch())
        .map(|e| {
            let name = if e.snapshot { "snapshot" } else { "step" };
            Ok(Event::default()
                .event(name)
                .json_data(e)
                .unwrap_or_default())
        });
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}
