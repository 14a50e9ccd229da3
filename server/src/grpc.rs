//! The gRPC API (tonic): translates `rth.v1` messages to the domain calls in
//! `app.rs` and `step.rs` and back.

use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use rth_proto::v1 as pb;
use rth_proto::v1::policy_server::Policy;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::app::{AppState, CorrectionRequest, ModelView, SessionView};
use crate::error::ServeError;
use crate::sessions::{CorrectionView, NamedValue, SessionEvent};
use crate::step::{check_deadline, run_step, StepOutcome};
use crate::validation::{validate_step, FrameInput, Mode, RawStep, ResumeCorrection, ResumeState};

pub struct GrpcService {
    pub app: Arc<AppState>,
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

/// The deadline a gRPC client set (`grpc-timeout`), if any.
fn grpc_deadline(metadata: &tonic::metadata::MetadataMap) -> Option<Duration> {
    let value = metadata.get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = value.split_at(value.len().checked_sub(1)?);
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

fn frame_input(frame: Option<pb::Frame>) -> Result<Option<FrameInput>, ServeError> {
    match frame.and_then(|f| f.image) {
        None => Ok(None),
        Some(pb::frame::Image::Encoded(bytes)) => Ok(Some(FrameInput::Encoded(bytes))),
        Some(pb::frame::Image::Raw(raw)) => Ok(Some(FrameInput::Raw {
            data: raw.rgb8,
            width: raw.width,
            height: raw.height,
        })),
    }
}

/// A request's mode; `None` for `QUERYING_MODE_UNSPECIFIED` (the checkpoint's default).
fn mode_of(mode: i32, period: u64) -> Result<Option<Mode>, ServeError> {
    use pb::QueryingMode as Q;
    match Q::try_from(mode) {
        Ok(Q::Unspecified) => Ok(None),
        Ok(Q::Async) => Ok(Some(Mode::Async)),
        Ok(Q::Sync) => Ok(Some(Mode::Sync)),
        Ok(Q::FixedFrequency) => Mode::parse("fixed_frequency", period).map(Some),
        Ok(Q::Flat) => Ok(Some(Mode::Flat)),
        Err(_) => Err(ServeError::invalid(
            "mode",
            format!("unknown querying mode {mode}"),
        )),
    }
}

fn mode_to_pb(name: &str) -> pb::QueryingMode {
    match name {
        "sync" => pb::QueryingMode::Sync,
        "fixed_frequency" => pb::QueryingMode::FixedFrequency,
        "flat" => pb::QueryingMode::Flat,
        _ => pb::QueryingMode::Async,
    }
}

/// A step request off the wire, its mode and frame unpacked; nothing is checked yet.
pub fn raw_step(req: pb::StepRequest) -> Result<RawStep, ServeError> {
    Ok(RawStep {
        mode: mode_of(req.mode, req.period)?,
        frame: frame_input(req.frame)?,
        session_id: req.session_id,
        episode_id: req.episode_id,
        task: req.task,
        client_time_unix_us: req.client_time_unix_us,
        state: req.state,
        operator_action: req.operator_action,
        resume: req.resume.map(|r| ResumeState {
            step_index: r.step_index,
            next_motion: r.next_motion,
            episode_id: r.episode_id,
            correction: r.correction.filter(|c| c.active).map(|c| ResumeCorrection {
                motion: c.motion,
                steps_left: c.steps_left,
                seconds_left: c.seconds_left,
            }),
        }),
    })
}

fn action_values(action: &[NamedValue]) -> Vec<pb::ActionValue> {
    action
        .iter()
        .map(|a| pb::ActionValue {
            name: a.name.clone(),
            value: a.value,
        })
        .collect()
}

fn step_response(o: StepOutcome) -> pb::StepResponse {
    pb::StepResponse {
        action: action_values(&o.action),
        mode: mode_to_pb(o.mode) as i32,
        timings: Some(pb::Timings {
            queue_wait_ms: o.timings.queue_wait_ms,
            model_ms: o.timings.model_ms,
            total_ms: o.timings.total_ms,
            batch_sizes: o.timings.batch_sizes,
            model_rounds: o.timings.model_rounds,
        }),
        state: Some(pb::AsyncState {
            step_index: o.state.step_index,
            next_motion: o.state.next_motion,
            episode_id: o.state.episode_id,
            correction: o.state.correction.map(|c| pb::CorrectionState {
                session_id: o.session_id.clone(),
                active: true,
                motion: c.motion,
                steps_left: c.steps_left,
                seconds_left: c.seconds_left,
            }),
        }),
        session_id: o.session_id,
        episode_id: o.episode_id,
        step_index: o.step_index,
        action_tokens: o.action_tokens,
        motion_used: o.motion_used,
        predicted_motion: o.predicted_motion,
        correction_active: o.correction_active,
        client_time_unix_us: o.client_time_unix_us,
    }
}

fn correction_state(v: CorrectionView) -> pb::CorrectionState {
    pb::CorrectionState {
        session_id: v.session_id,
        active: v.active,
        motion: v.motion,
        steps_left: v.steps_left,
        seconds_left: v.seconds_left,
    }
}

fn session_info(v: SessionView) -> pb::SessionInfo {
    pb::SessionInfo {
        session_id: v.session_id,
        episode_id: v.episode_id,
        step_index: v.step_index,
        next_motion: v.next_motion,
        correction: Some(correction_state(v.correction)),
        task: v.task,
    }
}

fn session_event(e: SessionEvent) -> pb::SessionEvent {
    pb::SessionEvent {
        action: action_values(&e.action),
        session_id: e.session_id,
        episode_id: e.episode_id,
        step_index: e.step_index,
        predicted_motion: e.predicted_motion,
        motion_used: e.motion_used,
        correction_active: e.correction_active,
        correction: e.correction,
        task: e.task,
        server_time_unix_us: e.server_time_unix_us,
        snapshot: e.snapshot,
    }
}

fn model_info(v: ModelView) -> pb::ModelInfo {
    pb::ModelInfo {
        name: v.name,
        trained: Some(v.trained),
        training: v.training,
        action_space: v
            .action_space
            .into_iter()
            .map(|d| pb::ActionDimension {
                name: d.name.to_string(),
                low: d.low,
                high: d.high,
            })
            .collect(),
        bins: v.bins,
        image_size: v.image_size as u32,
        state_names: v.state_names,
        prompts: Some(pb::PromptTemplates {
            motion: v.prompts.motion,
            action: v.prompts.action,
            flat: v.prompts.flat,
        }),
        modes: v.modes.iter().map(|m| mode_to_pb(m) as i32).collect(),
        default_mode: mode_to_pb(v.default_mode) as i32,
        backend: v.backend.to_string(),
        parameters: v.parameters as u64,
        dtype: v.dtype.to_string(),
    }
}

impl GrpcService {
    async fn one_step(
        app: &Arc<AppState>,
        req: pb::StepRequest,
        deadline: Duration,
    ) -> Result<pb::StepResponse, ServeError> {
        let span =
            tracing::info_span!("step", session = %req.session_id, step = tracing::field::Empty);
        let received = Instant::now();
        async move {
            check_deadline(app, deadline)?;
            let valid = validate_step(&app.policy, raw_step(req)?).await?;
            let outcome = run_step(app, valid, received, deadline).await?;
            tracing::Span::current().record("step", outcome.step_index);
            tracing::debug!(motion = %outcome.motion_used, "step done");
            Ok(step_response(outcome))
        }
        .instrument(span)
        .await
    }
}

#[tonic::async_trait]
impl Policy for GrpcService {
    async fn step(
        &self,
        request: Request<pb::StepRequest>,
    ) -> Result<Response<pb::StepResponse>, Status> {
        let deadline = grpc_deadline(request.metadata()).unwrap_or(self.app.default_deadline);
        Ok(Response::new(
            Self::one_step(&self.app, request.into_inner(), deadline).await?,
        ))
    }

    type StreamStepsStream = BoxStream<pb::StepResponse>;

    async fn stream_steps(
        &self,
        request: Request<Streaming<pb::StepRequest>>,
    ) -> Result<Response<Self::StreamStepsStream>, Status> {
        let default = self.app.default_deadline;
        let inbound = request.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let app = self.app.clone();
        tokio::spawn(async move {
            let mut inbound = app.until_stopped(inbound);
            while let Some(next) = inbound.next().await {
                let reply = match next {
                    Ok(req) => Self::one_step(&app, req, default)
                        .await
                        .map_err(Status::from),
                    Err(status) => Err(status),
                };
                let stop = reply.is_err();
                if tx.send(reply).await.is_err() || stop {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn set_correction(
        &self,
        request: Request<pb::SetCorrectionRequest>,
    ) -> Result<Response<pb::CorrectionState>, Status> {
        let r = request.into_inner();
        let view = self.app.set_correction(CorrectionRequest {
            session_id: r.session_id,
            motion: r.motion,
            expire_after_steps: r.expire_after_steps,
            expire_after_seconds: r.expire_after_seconds,
            free_text: r.free_text,
        })?;
        Ok(Response::new(correction_state(view)))
    }

    async fn clear_correction(
        &self,
        request: Request<pb::ClearCorrectionRequest>,
    ) -> Result<Response<pb::CorrectionState>, Status> {
        let view = self
            .app
            .clear_correction(&request.into_inner().session_id)?;
        Ok(Response::new(correction_state(view)))
    }

    async fn end_episode(
        &self,
        request: Request<pb::EndEpisodeRequest>,
    ) -> Result<Response<pb::EpisodeEnded>, Status> {
        let r = request.into_inner();
        let ended = self
            .app
            .end_episode(&r.session_id, &r.episode_id, r.success)
            .await?;
        Ok(Response::new(pb::EpisodeEnded {
            session_id: ended.session_id,
            episode_id: ended.episode_id,
            success: ended.success,
            steps: ended.steps,
        }))
    }

    async fn get_session(
        &self,
        request: Request<pb::GetSessionRequest>,
    ) -> Result<Response<pb::SessionInfo>, Status> {
        Ok(Response::new(session_info(
            self.app.session(&request.into_inner().session_id)?,
        )))
    }

    type WatchSessionStream = BoxStream<pb::SessionEvent>;

    async fn watch_session(
        &self,
        request: Request<pb::WatchSessionRequest>,
    ) -> Result<Response<Self::WatchSessionStream>, Status> {
        let id = request.into_inner().session_id;
        crate::validation::check_id("session_id", &id, true)?;
        let events = self
            .app
            .until_stopped(self.app.sessions.get_or_create(&id)?.watch())
            .map(|e| Ok(session_event(e)));
        Ok(Response::new(Box::pin(events)))
    }

    async fn query_motions(
        &self,
        request: Request<pb::QueryMotionsRequest>,
    ) -> Result<Response<pb::QueryMotionsResponse>, Status> {
        let r = request.into_inner();
        let motions = self
            .app
            .top_motions(
                frame_input(r.frame)?,
                r.state,
                r.task,
                r.top_k,
                r.beam_width,
            )
            .await?;
        Ok(Response::new(pb::QueryMotionsResponse {
            motions: motions
                .into_iter()
                .map(|m| pb::RankedMotion {
                    motion: m.motion,
                    log_prob: m.log_prob,
                })
                .collect(),
        }))
    }

    async fn label(
        &self,
        request: Request<pb::LabelRequest>,
    ) -> Result<Response<pb::LabelResponse>, Status> {
        let actions: Vec<Vec<f32>> = request
            .into_inner()
            .actions
            .into_iter()
            .map(|a| a.values)
            .collect();
        Ok(Response::new(pb::LabelResponse {
            motions: self.app.label(&actions)?,
        }))
    }

    async fn get_model(
        &self,
        _: Request<pb::GetModelRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        Ok(Response::new(model_info(self.app.model())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeouts_parse() {
        let mut md = tonic::metadata::MetadataMap::new();
        md.insert("grpc-timeout", "250m".parse().unwrap());
        assert_eq!(grpc_deadline(&md), Some(Duration::from_millis(250)));
        md.insert("grpc-timeout", "3S".parse().unwrap());
        assert_eq!(grpc_deadline(&md), Some(Duration::from_secs(3)));
        md.insert("grpc-timeout", "x".parse().unwrap());
        assert_eq!(grpc_deadline(&md), None);
    }
}
