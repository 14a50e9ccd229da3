//! The state both APIs share and the operations they expose, in domain
//! types; `grpc.rs` and `http.rs` only translate to and from their wire formats.

use std::sync::Arc;
use std::time::{Duration, Instant};

use rth_models::corrections::{EpisodeOutcome, Record};
use rth_models::Policy;
use serde::Serialize;

use crate::auth::Auth;
use crate::engine::Engine;
use crate::error::ServeError;
use crate::recorder::CorrectionRecorder;
use crate::sessions::{correction_view, Correction, CorrectionView, Session, SessionStore};
use crate::validation::{
    check_id, check_state, check_task, frame_pixels, FrameInput, Mode, ResumeCorrection,
};

pub struct AppState {
    pub policy: Arc<Policy>,
    pub engine: Engine,
    pub sessions: SessionStore,
    pub recorder: CorrectionRecorder,
    pub auth: Auth,
    pub default_deadline: Duration,
    pub allow_free_text_corrections: bool,
    pub max_body_bytes: usize,
    /// Turns true when the server is shutting down.
    pub stopping: tokio::sync::watch::Receiver<bool>,
}

/// A correction request from either API.
pub struct CorrectionRequest {
    pub session_id: String,
    pub motion: String,
    pub expire_after_steps: u64,
    pub expire_after_seconds: f64,
    pub free_text: bool,
}

pub const MAX_CORRECTION_BYTES: usize = 200;
pub const MAX_CORRECTION_SECONDS: f64 = 24.0 * 3600.0;
/// A day of steps at 10 Hz, and then some.
pub const MAX_CORRECTION_STEPS: u64 = 1_000_000;

#[derive(Debug, Clone, Serialize)]
pub struct SessionView {
    pub session_id: String,
    pub episode_id: String,
    pub task: String,
    pub step_index: u64,
    pub next_motion: String,
    pub correction: CorrectionView,
}

#[derive(Debug, Clone, Serialize)]
pub struct ActionDimView {
    pub name: &'static str,
    pub low: f32,
    pub high: f32,
}

#[derive(Debug, Clone, Serialize)]
pub struct ModelView {
    pub name: String,
    pub trained: bool,
    pub training: String,
    pub action_space: Vec<ActionDimView>,
    pub bins: u32,
    pub image_size: usize,
    pub prompts: rth_models::prompts::PromptTemplates,
    pub modes: Vec<&'static str>,
    /// The mode a step that names none runs in.
    pub default_mode: &'static str,
    /// The robot state values each step must send, in order (empty: none).
    pub state_names: Vec<String>,
    /// `tabletop` or `paligemma`.
    pub backend: &'static str,
    pub parameters: usize,
    pub dtype: &'static str,
}

/// An episode's reported outcome, as recorded.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeEndedView {
    pub session_id: String,
    pub episode_id: String,
    pub success: bool,
    pub steps: u64,
}

pub const MODES: [&str; 4] = ["async", "sync", "fixed_frequency", "flat"];

impl AppState {
    /// Completes when the server starts shutting down; long-lived streams end on it.
    pub fn stopped(&self) -> impl std::future::Future<Output = ()> + Send + 'static {
        let mut stopping = self.stopping.clone();
        async move {
            let _ = stopping.wait_for(|s| *s).await;
        }
    }

    /// Forwards a stream until it ends, its reader goes away, or the server stops.
    pub fn until_stopped<S>(&self, stream: S) -> tokio_stream::wrappers::ReceiverStream<S::Item>
    where
        S: tokio_stream::Stream + Send + 'static,
        S::Item: Send + 'static,
    {
        use tokio_stream::StreamExt;
        let (tx, rx) = tokio::sync::mpsc::channel(16);
        let stop = self.stopped();
        tokio::spawn(async move {
            tokio::pin!(stream);
            tokio::pin!(stop);
            loop {
                tokio::select! {
                    _ = &mut stop => break,
                    _ = tx.closed() => break,
                    item = stream.next() => {
                        let Some(item) = item else { break };
                        if tx.send(item).await.is_err() {
                            break;
                        }
                    }
                }
            }
        });
        tokio_stream::wrappers::ReceiverStream::new(rx)
    }

    /// A checked correction; `fields` names the request's motion, free-text and
    /// seconds fields in errors.
    fn checked_correction(
        &self,
        fields: [&'static str; 4],
        req: &CorrectionRequest,
        now: Instant,
    ) -> Result<Correction, ServeError> {
        let [motion_field, free_text_field, steps_field, seconds_field] = fields;
        let motion = req.motion.trim();
        if motion.is_empty() {
            return Err(ServeError::invalid(motion_field, "is empty"));
        }
        if motion.len() > MAX_CORRECTION_BYTES || motion.chars().any(char::is_control) {
            return Err(ServeError::invalid(
                motion_field,
                format!("must be at most {MAX_CORRECTION_BYTES} bytes of printable text"),
            ));
        }
        let motion = match self.policy.labeler.parse(motion) {
            Ok(parsed) => parsed.to_string(),
            Err(_) if req.free_text && self.allow_free_text_corrections => motion.to_string(),
            Err(e) if req.free_text => {
                return Err(ServeError::invalid(
                    free_text_field,
                    format!("this server does not accept free-text corrections (start it with --allow-free-text-corrections); {e}"),
                ))
            }
            Err(e) => return Err(ServeError::invalid(motion_field, e.to_string())),
        };
        let secs = req.expire_after_seconds;
        if !(secs.is_finite() && (0.0..=MAX_CORRECTION_SECONDS).contains(&secs)) {
            return Err(ServeError::invalid(
                seconds_field,
                format!("must be in 0..={MAX_CORRECTION_SECONDS}"),
            ));
        }
        let steps = u32::try_from(req.expire_after_steps)
            .ok()
            .filter(|s| u64::from(*s) <= MAX_CORRECTION_STEPS)
            .ok_or_else(|| {
                ServeError::invalid(
                    steps_field,
                    format!(
                        "{} is more than {MAX_CORRECTION_STEPS} steps",
                        req.expire_after_steps
                    ),
                )
            })?;
        Ok(Correction {
            motion,
            steps_left: (steps > 0).then_some(steps),
            expires_at: (secs > 0.0).then(|| now + Duration::from_secs_f64(secs)),
        })
    }

    /// A correction carried in a step's resume state, checked as a new one would
    /// be (free text only where this server accepts it).
    pub fn resumed_correction(
        &self,
        session_id: &str,
        carried: &ResumeCorrection,
        now: Instant,
    ) -> Result<Correction, ServeError> {
        let req = CorrectionRequest {
            session_id: session_id.to_string(),
            motion: carried.motion.clone(),
            expire_after_steps: carried.steps_left.into(),
            expire_after_seconds: carried.seconds_left,
            free_text: self.allow_free_text_corrections,
        };
        self.checked_correction(
            [
                "resume.correction.motion",
                "resume.correction.motion",
                "resume.correction.steps_left",
                "resume.correction.seconds_left",
            ],
            &req,
            now,
        )
    }

    pub fn set_correction(&self, req: CorrectionRequest) -> Result<CorrectionView, ServeError> {
        check_id("session_id", &req.session_id, true)?;
        let now = Instant::now();
        let correction = self.checked_correction(
            [
                "motion",
                "free_text",
                "expire_after_steps",
                "expire_after_seconds",
            ],
            &req,
            now,
        )?;
        let session = self.sessions.get_or_create(&req.session_id)?;
        let view = correction_view(&session.id, Some(&correction), now);
        session.state.lock().expect("not poisoned").correction = Some(correction);
        tracing::info!(session = %session.id, motion = %view.motion, "correction set");
        Ok(view)
    }

    fn existing_session(&self, session_id: &str) -> Result<Arc<Session>, ServeError> {
        check_id("session_id", session_id, true)?;
        self.sessions
            .get(session_id)
            .ok_or_else(|| ServeError::NotFound(format!("no session {session_id:?}")))
    }

    pub fn clear_correction(&self, session_id: &str) -> Result<CorrectionView, ServeError> {
        let session = self.existing_session(session_id)?;
        session.state.lock().expect("not poisoned").correction = None;
        Ok(session.correction_view(Instant::now()))
    }

    /// Records how the session's current episode ended and waits until the
    /// record is on disk. `episode_id`, when given, must be that episode.
    pub async fn end_episode(
        self: &Arc<Self>,
        session_id: &str,
        episode_id: &str,
        success: bool,
    ) -> Result<EpisodeEndedView, ServeError> {
        check_id("episode_id", episode_id, false)?;
        let session = self.existing_session(session_id)?;
        let (current, steps) = {
            let state = session.state.lock().expect("not poisoned");
            (state.episode_id.clone(), state.step_index)
        };
        if !episode_id.is_empty() && episode_id != current {
            return Err(ServeError::invalid(
                "episode_id",
                format!("{episode_id:?} is not the session's current episode ({current:?})"),
            ));
        }
        let outcome = EpisodeOutcome {
            session_id: session.id.clone(),
            episode_id: current,
            success,
            steps,
            timestamp_unix_us: crate::step::unix_us(),
            checkpoint: self.policy.config.name.clone(),
        };
        let view = EpisodeEndedView {
            session_id: outcome.session_id.clone(),
            episode_id: outcome.episode_id.clone(),
            success,
            steps,
        };
        self.record(outcome.into(), "episode outcome").await?;
        tracing::info!(session = %view.session_id, episode = %view.episode_id, success, "episode ended");
        Ok(view)
    }

    /// Appends a record to the correction recording on a blocking thread and
    /// waits for the fsync; `what` names it in the error.
    pub async fn record(self: &Arc<Self>, record: Record, what: &str) -> Result<(), ServeError> {
        let app = self.clone();
        tokio::task::spawn_blocking(move || app.recorder.append(&record))
            .await
            .map_err(|e| ServeError::Internal(format!("recording task failed: {e}")))?
            .map_err(|e| {
                ServeError::Unavailable(format!(
                    "the {what} could not be recorded ({e}); it is not acknowledged"
                ))
            })
    }

    pub fn session(&self, session_id: &str) -> Result<SessionView, ServeError> {
        let session = self.existing_session(session_id)?;
        let correction = session.correction_view(Instant::now());
        let state = session.state.lock().expect("not poisoned");
        Ok(SessionView {
            session_id: session.id.clone(),
            episode_id: state.episode_id.clone(),
            task: state.task.clone(),
            step_index: state.step_index,
            next_motion: state.next_motion.clone().unwrap_or_default(),
            correction,
        })
    }

    pub fn model(&self) -> ModelView {
        let cfg = &self.policy.config;
        let backend = self.policy.backend_info();
        ModelView {
            name: cfg.name.clone(),
            trained: cfg.trained,
            training: cfg.training.clone(),
            action_space: cfg
                .action_space
                .dims
                .iter()
                .map(|d| ActionDimView {
                    name: d.name.name(),
                    low: d.low,
                    high: d.high,
                })
                .collect(),
            bins: cfg.action_space.bins,
            image_size: cfg.image_size,
            prompts: cfg.prompts.clone(),
            modes: MODES.to_vec(),
            default_mode: Mode::default_for(&self.policy).name(),
            state_names: cfg.state_names.clone(),
            backend: backend.family,
            parameters: backend.parameters,
            dtype: backend.dtype,
        }
    }

    pub fn label(&self, actions: &[Vec<f32>]) -> Result<Vec<String>, ServeError> {
        if actions.is_empty() || actions.len() > 10_000 {
            return Err(ServeError::invalid(
                "actions",
                "must hold 1 to 10000 action vectors",
            ));
        }
        actions
            .iter()
            .enumerate()
            .map(|(i, a)| {
                self.policy
                    .labeler
                    .label(a)
                    .map(|m| m.to_string())
                    .map_err(|e| ServeError::invalid("actions", format!("action {i}: {e}")))
            })
            .collect()
    }

    pub async fn top_motions(
        &self,
        frame: Option<FrameInput>,
        state: Vec<f32>,
        task: String,
        top_k: u32,
        beam_width: u32,
    ) -> Result<Vec<rth_models::policy::RankedMotion>, ServeError> {
        check_task(&task)?;
        check_state(&self.policy, &state)?;
        let top_k = if top_k == 0 { 5 } else { top_k as usize };
        let beam_width = if beam_width == 0 {
            top_k.max(8)
        } else {
            beam_width as usize
        };
        if top_k > 32 || beam_width > 64 || top_k > beam_width {
            return Err(ServeError::invalid(
                "top_k",
                "needs top_k <= beam_width, top_k <= 32 and beam_width <= 64",
            ));
        }
        // Reject a task that does not fit the prompt before spending model time.
        self.policy
            .motion_prompt(&task)
            .map_err(|e| ServeError::from_model("task", e))?;
        let frame = frame.ok_or_else(|| ServeError::invalid("frame", "is missing"))?;
        let (_, pixels) = frame_pixels(&self.policy, frame).await?;
        self.engine
            .top_motions(pixels, state, task, beam_width, top_k)
            .await
    }
}
