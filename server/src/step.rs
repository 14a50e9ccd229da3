//! One robot step: the querying mode decides which queries run in which
//! model round; the session supplies the previous motion or the operator's
//! correction; a corrected step is recorded before it is acknowledged.

use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use candle_core::Tensor;
use rth_models::corrections::{CorrectionKind, CorrectionMeta, CorrectionRecord};
use rth_models::decoding::QueryKind;
use rth_models::Policy;
use serde::Serialize;

use crate::app::AppState;
use crate::engine::{FollowUp, FrameJob, NextMotion, QuerySpec};
use crate::error::ServeError;
use crate::metrics as m;
use crate::sessions::{correction_view, NamedValue, PendingMotion, Session, SessionEvent};
use crate::validation::{Mode, ResumeCorrection, ResumeState, ValidStep};

#[derive(Debug, Clone, Default, Serialize)]
pub struct StepTimings {
    pub queue_wait_ms: f64,
    pub model_ms: f64,
    pub total_ms: f64,
    pub batch_sizes: Vec<u32>,
    pub model_rounds: u32,
}

/// A finished step, for either API to render.
#[derive(Debug, Clone, Serialize)]
pub struct StepOutcome {
    pub session_id: String,
    pub episode_id: String,
    pub step_index: u64,
    pub action: Vec<NamedValue>,
    pub action_tokens: Vec<u32>,
    pub motion_used: String,
    pub predicted_motion: String,
    pub correction_active: bool,
    pub mode: &'static str,
    pub timings: StepTimings,
    pub state: ResumeState,
    pub client_time_unix_us: u64,
}

/// No step finishes faster than this; a shorter deadline is refused at once.
pub const MIN_DEADLINE: Duration = Duration::from_millis(1);

/// Refuses, before any work is spent on it, a step whose deadline is too
/// short, or that the work already ahead of it would keep waiting too long.
pub fn check_deadline(app: &AppState, deadline: Duration) -> Result<(), ServeError> {
    if deadline < MIN_DEADLINE {
        metrics::counter!(m::DROPPED_EXPIRED).increment(1);
        return Err(ServeError::DeadlineExceeded);
    }
    app.engine.check_room(deadline)
}

pub fn unix_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

fn action_query(policy: &Policy, task: &str, motion: &str) -> Result<QuerySpec, ServeError> {
    Ok(QuerySpec {
        kind: QueryKind::Action,
        prompt: policy
            .action_prompt(task, motion)
            .map_err(|e| ServeError::from_model("task", e))?,
        draft: None,
    })
}

fn motion_text(policy: &Policy, tokens: &[u32]) -> Result<String, ServeError> {
    policy
        .motion_text(tokens)
        .map_err(|e| ServeError::Internal(e.to_string()))
}

/// Runs a step's engine jobs over its frame and adds up their timings.
struct Rounds<'a> {
    app: &'a AppState,
    pixels: &'a Tensor,
    state: &'a [f32],
    deadline: Instant,
    /// When the step arrived: the time since counts against the queue-wait limit.
    arrived: Instant,
    timings: StepTimings,
}

impl Rounds<'_> {
    async fn run(&mut self, queries: Vec<QuerySpec>) -> Result<Vec<Vec<u32>>, ServeError> {
        self.run_job(queries, None, None).await
    }

    /// Runs `queries` (then `follow_up`'s) over the frame; `next_motion` is
    /// answered on its own channel, after this returns.
    async fn run_job(
        &mut self,
        queries: Vec<QuerySpec>,
        follow_up: Option<FollowUp>,
        next_motion: Option<NextMotion>,
    ) -> Result<Vec<Vec<u32>>, ServeError> {
        let mut job = FrameJob::new(
            self.pixels.clone(),
            self.state.to_vec(),
            queries,
            self.deadline,
        );
        job.waited = self.arrived.elapsed();
        job.follow_up = follow_up;
        job.next_motion = next_motion;
        let result = self.app.engine.run(job).await?;
        self.timings.queue_wait_ms += result.queue_wait.as_secs_f64() * 1e3;
        self.timings.model_ms += result.model_time.as_secs_f64() * 1e3;
        self.timings.batch_sizes.extend(&result.batch_sizes);
        self.timings.model_rounds += result.rounds;
        Ok(result.tokens)
    }

    /// The motion query, with the session's last motion as its draft: a
    /// language motion usually lasts many steps, and a draft that passes
    /// saves the query's decode steps.
    fn motion(&self, task: &str, last: Option<&str>) -> Result<QuerySpec, ServeError> {
        Ok(QuerySpec {
            kind: QueryKind::Motion,
            prompt: self
                .app
                .policy
                .motion_prompt(task)
                .map_err(|e| ServeError::from_model("task", e))?,
            draft: last.and_then(|m| self.app.policy.motion_draft(m)),
        })
    }

    fn action(&self, task: &str, motion: &str) -> Result<QuerySpec, ServeError> {
        action_query(&self.app.policy, task, motion)
    }

    fn flat(&self, task: &str) -> Result<QuerySpec, ServeError> {
        Ok(QuerySpec {
            kind: QueryKind::Action,
            prompt: self
                .app
                .policy
                .flat_prompt(task)
                .map_err(|e| ServeError::from_model("task", e))?,
            draft: None,
        })
    }

    fn text(&self, tokens: &[u32]) -> Result<String, ServeError> {
        motion_text(&self.app.policy, tokens)
    }

    /// The motion query (drafted from `last`, the session's last predicted
    /// motion), and the action query with `correction` or, without one, with
    /// the decoded motion (a follow-up over the same image state).
    async fn motion_then_action(
        &mut self,
        task: &str,
        last: Option<&str>,
        correction: Option<&str>,
    ) -> Result<(Vec<u32>, String, String), ServeError> {
        if let Some(used) = correction {
            let out = self
                .run(vec![self.motion(task, last)?, self.action(task, used)?])
                .await?;
            return Ok((out[1].clone(), used.to_string(), self.text(&out[0])?));
        }
        let policy = self.app.policy.clone();
        let task_text = task.to_string();
        let action_for: FollowUp = Box::new(move |tokens| {
            let motion = motion_text(&policy, &tokens[0])?;
            Ok(vec![action_query(&policy, &task_text, &motion)?])
        });
        let mut out = self
            .run_job(vec![self.motion(task, last)?], Some(action_for), None)
            .await?;
        let predicted = self.text(&out[0])?;
        Ok((out.swap_remove(1), predicted.clone(), predicted))
    }

    /// The action query with `used`; the next-step motion (drafted from
    /// `used`) is decoded after the reply and completes `pending`.
    async fn action_first(
        &mut self,
        task: &str,
        used: &str,
    ) -> Result<(Vec<u32>, DeferredMotion), ServeError> {
        let (pending, done) = PendingMotion::new();
        let (reply, tokens) = tokio::sync::oneshot::channel();
        let motion = self.motion(task, Some(used))?;
        let next = NextMotion {
            prompt: motion.prompt,
            draft: motion.draft,
            wanted: pending.wanted.clone(),
            reply,
        };
        let mut out = self
            .run_job(vec![self.action(task, used)?], None, Some(next))
            .await?;
        Ok((
            out.swap_remove(0),
            DeferredMotion {
                pending,
                done,
                tokens,
            },
        ))
    }
}

/// An async step's next-step motion, decoded after the step's reply.
struct DeferredMotion {
    pending: PendingMotion,
    done: tokio::sync::watch::Sender<crate::sessions::MotionOutcome>,
    tokens: tokio::sync::oneshot::Receiver<Result<Vec<u32>, ServeError>>,
}

impl DeferredMotion {
    /// Once decoded: writes the motion to the session (unless a later step
    /// has replaced it), wakes a step waiting for it and tells the watchers
    /// about `event`'s step, now with its predicted motion.
    async fn complete(self, app: Arc<AppState>, session: Arc<Session>, mut event: SessionEvent) {
        let motion = match self.tokens.await {
            Ok(Ok(tokens)) => app.policy.motion_text(&tokens).ok(),
            Ok(Err(e)) => {
                tracing::warn!(session = %session.id, "next-step motion failed: {e}");
                None
            }
            Err(_) => None,
        };
        {
            let mut state = session.state.lock().expect("not poisoned");
            if state
                .pending_motion
                .as_ref()
                .is_some_and(|p| p.is(&self.pending))
            {
                state.next_motion = motion.clone();
                state.last_predicted = motion.clone();
                state.pending_motion = None;
            }
        }
        let _ = self.done.send(Some(motion.clone()));
        event.predicted_motion = motion.unwrap_or_default();
        event.server_time_unix_us = unix_us();
        session.publish(event);
    }
}

/// The previous step's motion, waiting for it if it is still being decoded;
/// `None` if that failed.
async fn previous_motion(
    pending: Option<PendingMotion>,
    ready: Option<String>,
    wait: &WaitLimits<'_>,
) -> Result<Option<String>, ServeError> {
    let Some(pending) = pending else {
        if ready.is_some() {
            metrics::counter!(m::MOTION_WAITS, "outcome" => "ready").increment(1);
            metrics::histogram!(m::MOTION_WAIT).record(0.0);
        }
        return Ok(ready);
    };
    let started = Instant::now();
    let motion = wait.bound(pending.wait()).await?;
    metrics::histogram!(m::MOTION_WAIT).record(started.elapsed().as_secs_f64());
    let outcome = if motion.is_some() { "waited" } else { "failed" };
    metrics::counter!(m::MOTION_WAITS, "outcome" => outcome).increment(1);
    Ok(motion)
}

/// How long a step may wait before its model work: until the queue-wait
/// limit (then it is refused as overloaded, with the engine's drain time as
/// the retry hint) or its deadline, whichever comes first.
struct WaitLimits<'a> {
    queue_limit: Instant,
    deadline: Instant,
    overloaded: &'a (dyn Fn() -> ServeError + Sync),
}

impl WaitLimits<'_> {
    async fn bound<T>(&self, wait: impl std::future::Future<Output = T>) -> Result<T, ServeError> {
        let until = self.queue_limit.min(self.deadline);
        match tokio::time::timeout_at(until.into(), wait).await {
            Ok(out) => Ok(out),
            Err(_) if self.deadline <= self.queue_limit => {
                metrics::counter!(m::DROPPED_EXPIRED).increment(1);
                Err(ServeError::DeadlineExceeded)
            }
            Err(_) => Err((self.overloaded)()),
        }
    }
}

/// Runs one step whose request arrived at `received` (its deadline and its
/// recorded duration count from then, validation included); a step that
/// fails leaves no session behind that it made.
pub async fn run_step(
    app: &Arc<AppState>,
    step: ValidStep,
    received: Instant,
    deadline: Duration,
) -> Result<StepOutcome, ServeError> {
    let session_id = step.session_id.clone();
    let outcome = step_in_session(app, step, received, deadline).await;
    if outcome.is_err() {
        app.sessions.remove_if_unused(&session_id);
    }
    outcome
}

async fn step_in_session(
    app: &Arc<AppState>,
    step: ValidStep,
    started: Instant,
    deadline: Duration,
) -> Result<StepOutcome, ServeError> {
    let session = app.sessions.get_or_create(&step.session_id)?;
    // Steps of a session run in order; waiting behind earlier ones, and for
    // the previous step's motion, counts against the queue-wait limit like
    // waiting for the model does.
    let overloaded = || app.engine.waited_too_long();
    let wait = WaitLimits {
        queue_limit: app.engine.wait_limit(started),
        deadline: started + deadline,
        overloaded: &overloaded,
    };
    let _in_order = wait.bound(session.step_lock.lock()).await?;
    // Read the session; nothing is written back unless the step succeeds.
    let (step_index, previous, pending, last_predicted, correction) = {
        let mut state = session.state.lock().expect("not poisoned");
        let now = Instant::now();
        let mut correction = state.active_correction(now);
        let fresh = state.step_index == 0 && state.next_motion.is_none();
        let resume = step
            .resume
            .as_ref()
            .filter(|r| fresh && r.episode_id == step.episode_id);
        if let Some(r) = resume {
            // A session new to this replica continues where the client says it
            // was, with its correction unless one was set here since.
            if let (None, Some(carried)) = (&correction, &r.correction) {
                state.correction = Some(app.resumed_correction(&step.session_id, carried, now)?);
                correction = state.active_correction(now);
            }
            let motion = Some(r.next_motion.clone()).filter(|m| !m.is_empty());
            (r.step_index, motion.clone(), None, motion, correction)
        } else if state.episode_id == step.episode_id {
            (
                state.step_index,
                state.next_motion.clone(),
                state.pending_motion.clone(),
                state.last_predicted.clone(),
                correction,
            )
        } else {
            (0, None, None, None, correction)
        }
    };
    let mut rounds = Rounds {
        app,
        pixels: &step.pixels,
        state: &step.state,
        deadline: started + deadline,
        arrived: started,
        timings: StepTimings::default(),
    };
    let task = step.task.as_str();
    let mut deferred = None;
    let (action_tokens, motion_used, predicted) = match step.mode {
        Mode::Flat => {
            let action = rounds.run(vec![rounds.flat(task)?]).await?.remove(0);
            (action, String::new(), String::new())
        }
        Mode::Sync => {
            rounds
                .motion_then_action(task, last_predicted.as_deref(), correction.as_deref())
                .await?
        }
        Mode::Async => match &correction {
            Some(used) => {
                let queries = vec![
                    rounds.action(task, used)?,
                    rounds.motion(task, last_predicted.as_deref())?,
                ];
                let mut out = rounds.run(queries).await?;
                let predicted = rounds.text(&out[1])?;
                (out.swap_remove(0), used.clone(), predicted)
            }
            None => match previous_motion(pending, previous, &wait).await? {
                Some(used) => {
                    let (action, motion) = rounds.action_first(task, &used).await?;
                    deferred = Some(motion);
                    (action, used, String::new())
                }
                // t = 0: no previous motion, so the motion query runs first;
                // over the same frame it is also the next step's motion.
                None => {
                    rounds
                        .motion_then_action(task, last_predicted.as_deref(), None)
                        .await?
                }
            },
        },
        Mode::FixedFrequency(period) => {
            match last_predicted
                .clone()
                .filter(|_| step_index % period as u64 != 0)
            {
                Some(last) => {
                    let used = correction.clone().unwrap_or(last.clone());
                    let action = rounds
                        .run(vec![rounds.action(task, &used)?])
                        .await?
                        .remove(0);
                    (action, used, last)
                }
                None => {
                    rounds
                        .motion_then_action(task, last_predicted.as_deref(), correction.as_deref())
                        .await?
                }
            }
        }
    };
    let (bins, values) = app
        .policy
        .action_values(&action_tokens)
        .map_err(|e| ServeError::Internal(e.to_string()))?;
    let names = app.policy.actions.space().names();
    let action: Vec<NamedValue> = names
        .iter()
        .zip(values)
        .map(|(n, value)| NamedValue {
            name: n.to_string(),
            value,
        })
        .collect();
    let correction_active = correction.is_some() && step.mode != Mode::Flat;

    let executed: Vec<f32> = action.iter().map(|v| v.value).collect();
    if let Some(steered) = steering(
        app,
        &step,
        correction_active,
        &motion_used,
        &predicted,
        executed,
    )? {
        record_steered_step(app, &step, step_index, steered).await?;
    }
    let next_index = step_index + 1;
    let carried_correction = {
        let mut state = session.state.lock().expect("not poisoned");
        state.episode_id = step.episode_id.clone();
        state.task = step.task.clone();
        state.step_index = next_index;
        state.next_motion = Some(predicted.clone()).filter(|p| !p.is_empty());
        state.last_predicted = state.next_motion.clone();
        state.pending_motion = deferred
            .as_ref()
            .map(|d: &DeferredMotion| d.pending.clone());
        if correction_active {
            if let Some(c) = state.correction.as_mut() {
                if let Some(left) = c.steps_left.as_mut() {
                    *left = left.saturating_sub(1);
                }
            }
        }
        let now = Instant::now();
        state.active_correction(now);
        state.correction.as_ref().map(|c| {
            let view = correction_view(&step.session_id, Some(c), now);
            ResumeCorrection {
                motion: view.motion,
                steps_left: view.steps_left,
                seconds_left: view.seconds_left,
            }
        })
    };
    let event = SessionEvent {
        session_id: step.session_id.clone(),
        episode_id: step.episode_id.clone(),
        step_index,
        task: step.task.clone(),
        predicted_motion: predicted.clone(),
        motion_used: motion_used.clone(),
        action: action.clone(),
        correction_active,
        correction: if correction_active {
            motion_used.clone()
        } else {
            String::new()
        },
        server_time_unix_us: unix_us(),
        snapshot: false,
    };
    match deferred {
        Some(motion) => {
            tokio::spawn(motion.complete(app.clone(), session.clone(), event));
        }
        None => session.publish(event),
    }
    let mut timings = rounds.timings;
    timings.total_ms = started.elapsed().as_secs_f64() * 1e3;
    metrics::histogram!(m::STEP_DURATION, "mode" => step.mode.name())
        .record(started.elapsed().as_secs_f64());
    metrics::counter!(m::MODEL_ROUNDS, "mode" => step.mode.name())
        .increment(timings.model_rounds as u64);
    Ok(StepOutcome {
        state: ResumeState {
            step_index: next_index,
            next_motion: predicted.clone(),
            episode_id: step.episode_id.clone(),
            correction: carried_correction,
        },
        session_id: step.session_id,
        episode_id: step.episode_id,
        step_index,
        action,
        action_tokens: bins,
        motion_used,
        predicted_motion: predicted,
        correction_active,
        mode: step.mode.name(),
        timings,
        client_time_unix_us: step.client_time_unix_us,
    })
}

/// How an operator steered a step: what the recording keeps besides the frame.
struct StepSteering {
    kind: CorrectionKind,
    /// The operator's motion (for teleoperation, its action's label).
    motion: String,
    /// What the policy predicted or would have done.
    predicted: String,
    /// The action the robot executed.
    action: Vec<f32>,
}

/// How the step was steered, if it was: by a teleoperator's action (which
/// wins), or by a language correction that the action query ran on.
fn steering(
    app: &AppState,
    step: &ValidStep,
    correction_active: bool,
    motion_used: &str,
    predicted: &str,
    policy_action: Vec<f32>,
) -> Result<Option<StepSteering>, ServeError> {
    let label = |a: &[f32]| {
        app.policy
            .labeler
            .label(a)
            .map(|m| m.to_string())
            .map_err(|e| ServeError::Internal(e.to_string()))
    };
    Ok(match &step.operator_action {
        Some(operator_action) => Some(StepSteering {
            kind: CorrectionKind::Teleop,
            motion: label(operator_action)?,
            // An async step answered before its motion was decoded, or a flat
            // one, says what the policy would have done by its action's label.
            predicted: if predicted.is_empty() {
                label(&policy_action)?
            } else {
                predicted.to_string()
            },
            action: operator_action.clone(),
        }),
        None if correction_active => Some(StepSteering {
            kind: CorrectionKind::Language,
            motion: motion_used.to_string(),
            predicted: predicted.to_string(),
            action: policy_action,
        }),
        None => None,
    })
}

/// Appends the steered step with its frame and waits for the fsync.
async fn record_steered_step(
    app: &Arc<AppState>,
    step: &ValidStep,
    step_index: u64,
    steered: StepSteering,
) -> Result<(), ServeError> {
    let (format, width, height) = step.frame.describe();
    let kind = match steered.kind {
        CorrectionKind::Language => m::CORRECTION_KINDS[0],
        CorrectionKind::Teleop => m::CORRECTION_KINDS[1],
    };
    let record = CorrectionRecord {
        meta: CorrectionMeta {
            session_id: step.session_id.clone(),
            episode_id: step.episode_id.clone(),
            step_index,
            task: step.task.clone(),
            correction: steered.motion,
            predicted_motion: steered.predicted,
            timestamp_unix_us: unix_us(),
            frame_format: format.to_string(),
            frame_width: width,
            frame_height: height,
            state: step.state.clone(),
            kind: steered.kind,
            action: steered.action,
            checkpoint: app.policy.config.name.clone(),
            action_names: app
                .policy
                .actions
                .space()
                .names()
                .iter()
                .map(|n| n.to_string())
                .collect(),
        },
        frame: step.frame.clone().into_bytes(),
    };
    app.record(record.into(), "corrected step").await?;
    metrics::counter!(m::CORRECTIONS, "kind" => kind).increment(1);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits(
        queue_ms: u64,
        deadline_ms: u64,
        overloaded: &(dyn Fn() -> ServeError + Sync),
    ) -> WaitLimits<'_> {
        let now = Instant::now();
        WaitLimits {
            queue_limit: now + Duration::from_millis(queue_ms),
            deadline: now + Duration::from_millis(deadline_ms),
            overloaded,
        }
    }

    fn refused() -> ServeError {
        ServeError::Overloaded { retry_after_ms: 7 }
    }

    #[tokio::test]
    async fn a_previous_motion_still_decoding_past_the_queue_wait_limit_is_refused_as_overloaded() {
        let (pending, _still_decoding) = PendingMotion::new();
        let wait = limits(20, 10_000, &refused);
        let started = Instant::now();
        let out = previous_motion(Some(pending.clone()), None, &wait).await;
        assert!(
            matches!(out, Err(ServeError::Overloaded { retry_after_ms: 7 })),
            "{out:?}"
        );
        assert!(
            started.elapsed() < Duration::from_secs(5),
            "refused at the limit, not the deadline"
        );
        assert!(
            pending.wanted.load(std::sync::atomic::Ordering::SeqCst),
            "the model thread was asked for it"
        );
    }

    #[tokio::test]
    async fn a_finished_motion_is_used_and_a_deadline_before_the_limit_expires_the_step() {
        let (pending, done) = PendingMotion::new();
        done.send(Some(Some("move arm up".into()))).unwrap();
        let wait = limits(10_000, 10_000, &refused);
        let out = previous_motion(Some(pending), None, &wait).await.unwrap();
        assert_eq!(out.as_deref(), Some("move arm up"));
        let wait = limits(10_000, 20, &refused);
        let out = wait.bound(std::future::pending::<()>()).await;
        assert!(matches!(out, Err(ServeError::DeadlineExceeded)), "{out:?}");
    }
}
