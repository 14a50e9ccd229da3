//! openpi's websocket policy protocol, so a robot runtime built on
//! Physical Intelligence's `openpi-client` can use rth unchanged: on connect
//! the server sends its metadata; each binary message is one observation,
//! served as one rth step on the connection's session, and answered with one
//! result holding `actions` of shape `[1, action_dim]`. An error goes back as
//! a text frame (what openpi clients raise as a server error) and the
//! connection stays usable; a message over the size limit closes it with 1009.

pub mod codec;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use axum::extract::ws::{close_code, CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::response::Response;
use rmpv::Value;
use tracing::Instrument;

use crate::app::AppState;
use crate::error::ServeError;
use crate::step::{check_deadline, run_step, StepOutcome};
use crate::validation::{validate_step, Mode, RawStep};
use codec::{Observation, ObservationKeys};

/// How observations are read on this server.
/// How long a connection closed for an oversized message stays open so the
/// client can read why.
const CLOSE_LINGER: std::time::Duration = std::time::Duration::from_secs(1);

#[derive(Debug, Clone)]
pub struct OpenpiConfig {
    pub keys: ObservationKeys,
    /// Used when an observation names no `mode`; `None`: the checkpoint's default.
    pub mode: Option<Mode>,
}

#[derive(Clone)]
pub struct OpenpiState {
    pub app: Arc<AppState>,
    pub config: Arc<OpenpiConfig>,
}

/// `GET` with a websocket upgrade, at `/v1/openpi` or at the root of `--openpi-addr`.
pub async fn upgrade(State(s): State<OpenpiState>, ws: WebSocketUpgrade) -> Response {
    let limit = s.app.max_body_bytes;
    ws.max_message_size(limit)
        .max_frame_size(limit)
        .on_upgrade(move |socket| serve_connection(s, socket))
}

fn connection_session_id() -> String {
    static NEXT: AtomicU64 = AtomicU64::new(1);
    let started = crate::step::unix_us() / 1_000_000;
    format!(
        "openpi-{started:x}-{}",
        NEXT.fetch_add(1, Ordering::Relaxed)
    )
}

/// What a client learns on connect (`WebsocketClientPolicy.get_server_metadata()`).
fn metadata(s: &OpenpiState, session_id: &str) -> Value {
    let model = s.app.model();
    let dims = &model.action_space;
    let floats = |f: fn(&crate::app::ActionDimView) -> f32| {
        Value::Array(dims.iter().map(|d| Value::F32(f(d))).collect())
    };
    codec::map(vec![
        ("server", Value::from("rth")),
        ("model", Value::from(model.name.as_str())),
        ("trained", Value::from(model.trained)),
        ("training", Value::from(model.training.as_str())),
        (
            "action_names",
            Value::Array(dims.iter().map(|d| Value::from(d.name)).collect()),
        ),
        ("action_low", floats(|d| d.low)),
        ("action_high", floats(|d| d.high)),
        ("action_dim", Value::from(dims.len() as u64)),
        ("action_horizon", Value::from(1u64)),
        ("image_size", Value::from(model.image_size as u64)),
        (
            "mode",
            Value::from(
                s.config
                    .mode
                    .unwrap_or_else(|| Mode::default_for(&s.app.policy))
                    .name(),
            ),
        ),
        ("image_keys", strings(&s.config.keys.image)),
        ("prompt_key", Value::from(s.config.keys.prompt.as_str())),
        ("state_keys", strings(&s.config.keys.state)),
        ("state_names", strings(&model.state_names)),
        ("session_id", Value::from(session_id)),
    ])
}

fn strings(items: &[String]) -> Value {
    Value::Array(items.iter().map(|k| Value::from(k.as_str())).collect())
}

fn reply(outcome: &StepOutcome) -> Value {
    let values: Vec<f32> = outcome.action.iter().map(|a| a.value).collect();
    let t = &outcome.timings;
    codec::map(vec![
        ("actions", codec::f32_array(&values, &[1, values.len()])),
        ("motion_used", Value::from(outcome.motion_used.as_str())),
        (
            "predicted_motion",
            Value::from(outcome.predicted_motion.as_str()),
        ),
        ("correction_active", Value::from(outcome.correction_active)),
        ("session_id", Value::from(outcome.session_id.as_str())),
        ("episode_id", Value::from(outcome.episode_id.as_str())),
        ("step_index", Value::from(outcome.step_index)),
        ("mode", Value::from(outcome.mode)),
        (
            "server_timing",
            codec::map(vec![
                ("infer_ms", Value::F64(t.model_ms)),
                ("queue_wait_ms", Value::F64(t.queue_wait_ms)),
                ("total_ms", Value::F64(t.total_ms)),
            ]),
        ),
    ])
}

async fn step(s: &OpenpiState, session_id: &str, bytes: &[u8]) -> Result<Value, ServeError> {
    let received = std::time::Instant::now();
    let Observation {
        prompt,
        frame,
        session_id: named_session,
        episode_id,
        mode,
        state,
    } = codec::parse_observation(bytes, &s.config.keys)?;
    let raw = RawStep {
        session_id: named_session.unwrap_or_else(|| session_id.to_string()),
        episode_id,
        task: prompt,
        frame: Some(frame),
        mode: mode.or(s.config.mode),
        client_time_unix_us: 0,
        resume: None,
        state,
        operator_action: vec![],
    };
    if raw.state.is_empty() && s.app.policy.reads_state() {
        return Err(missing_state(&s.app.policy, &s.config.keys.state));
    }
    check_deadline(&s.app, s.app.default_deadline)?;
    let valid = validate_step(&s.app.policy, raw).await?;
    let outcome = run_step(&s.app, valid, received, s.app.default_deadline).await?;
    Ok(reply(&outcome))
}

async fn serve_connection(s: OpenpiState, socket: WebSocket) {
    let session_id = connection_session_id();
    let span = tracing::info_span!("openpi", session = %session_id);
    metrics::gauge!(crate::metrics::OPENPI_CONNECTIONS).increment(1.0);
    connection_loop(&s, socket, &session_id)
        .instrument(span)
        .await;
    metrics::gauge!(crate::metrics::OPENPI_CONNECTIONS).decrement(1.0);
}

async fn connection_loop(s: &OpenpiState, mut socket: WebSocket, session_id: &str) {
    let hello = codec::encode(&metadata(s, session_id));
    if socket.send(Message::Binary(hello.into())).await.is_err() {
        return;
    }
    tracing::debug!("connected");
    let stopped = s.app.stopped();
    tokio::pin!(stopped);
    loop {
        let message = tokio::select! {
            m = socket.recv() => m,
            _ = &mut stopped => {
                close(&mut socket, close_code::AWAY, "the server is shutting down").await;
                break;
            }
        };
        let answer = match message {
            None | Some(Ok(Message::Close(_))) => break,
            Some(Ok(Message::Binary(bytes))) => match step(s, session_id, &bytes).await {
                Ok(value) => Message::Binary(codec::encode(&value).into()),
                Err(e) => error_text(e),
            },
            Some(Ok(Message::Text(_))) => error_text(ServeError::invalid(
                "message",
                "observations are msgpack in binary frames, not text",
            )),
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            Some(Err(e)) => {
                // tungstenite's only receive error a peer can cause on purpose
                // and survive is a message over the limit; anything else means
                // the connection is already gone.
                let text = e.to_string();
                if text.contains("too long") {
                    ServeError::PayloadTooLarge(text.clone()).count();
                    let reason = format!("at most {} bytes a message", s.app.max_body_bytes);
                    close(&mut socket, close_code::SIZE, &reason).await;
                    // Dropping the socket now, with the rest of the message
                    // unread, would reset the connection and lose the close
                    // frame; give the client a moment to read it.
                    tokio::time::sleep(CLOSE_LINGER).await;
                }
                tracing::debug!("connection ended: {text}");
                break;
            }
        };
        if socket.send(answer).await.is_err() {
            break;
        }
    }
}

/// The error for an observation without the robot state the model reads,
/// with the key and a numpy example an openpi client can paste.
fn missing_state(policy: &rth_models::Policy, state_keys: &[String]) -> ServeError {
    let names = &policy.config.state_names;
    let key = state_keys
        .first()
        .map_or("observation/state", String::as_str);
    ServeError::invalid(
        "state",
        format!(
            "is missing: the model reads the robot state ({}); send it under \"{key}\" as {} numbers in that order, e.g. \"{key}\": np.array([{}], np.float32)",
            names.join(", "),
            names.len(),
            vec!["0.0"; names.len()].join(", ")
        ),
    )
}

/// An error as openpi clients expect one: a text frame.
fn error_text(e: ServeError) -> Message {
    e.count();
    Message::Text(e.to_string().into())
}

async fn close(socket: &mut WebSocket, code: u16, reason: &str) {
    let frame = CloseFrame {
        code,
        reason: reason.into(),
    };
    let _ = socket.send(Message::Close(Some(frame))).await;
}
