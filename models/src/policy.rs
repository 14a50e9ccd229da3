//! The policy as a whole: a loaded checkpoint's model, tokenizer, action
//! tokenizer, labeler and prompts, with the RT-H queries and querying modes on top.

use std::sync::Arc;

use candle_core::Tensor;

use crate::action::ActionTokenizer;
use crate::backend::{Backend, BackendInfo, ImageState, PrefillItem, PrefilledQuery};
use crate::config::{CheckpointConfig, MotionTarget, PolicyConfig};
use crate::decoding::{beam_search_motions, decode_greedy, Constraints, Finished, QueryKind};
use crate::error::{ModelError, Result};
use crate::image_input::{frame_to_tensor_resampled, Frame};
use crate::motion::MotionLabeler;
use crate::tabletop::model::RthModel;
use crate::vocab::PolicyTokenizer;

/// How a robot step uses the two queries (DESIGN.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepMode {
    /// Action query only (RT-2).
    Flat,
    /// Motion query, then the action query with that motion: two rounds.
    Sync,
    /// The action query uses the motion predicted at the previous step while
    /// the motion for the next step is predicted in the same batch: one round.
    /// A step without a previous motion runs like `Sync`.
    Async,
}

/// One robot step's input.
pub struct StepInput<'a> {
    pub image: &'a Arc<ImageState>,
    pub task: &'a str,
    /// Motion predicted at the previous step (or an operator's correction).
    pub previous_motion: Option<&'a str>,
}

/// One robot step's result.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutput {
    pub action: Vec<f32>,
    pub bins: Vec<u32>,
    /// The motion the action query was conditioned on (None in flat mode).
    pub motion_used: Option<String>,
    /// The motion this step predicted (for the next step in async mode).
    pub predicted_motion: Option<String>,
}

/// A top-k motion from beam search.
#[derive(Debug, Clone, PartialEq)]
pub struct RankedMotion {
    pub motion: String,
    pub log_prob: f32,
}

pub struct Policy {
    pub config: PolicyConfig,
    pub model: Backend,
    /// Parameters in the weights.
    pub parameters: usize,
    pub tokenizer: PolicyTokenizer,
    pub actions: ActionTokenizer,
    pub labeler: MotionLabeler,
    pub constraints: Constraints,
}

impl Policy {
    /// A tabletop checkpoint's policy; `parameters` counts its weights.
    pub fn new(
        config: CheckpointConfig,
        tokenizer: PolicyTokenizer,
        model: RthModel,
        parameters: usize,
    ) -> Result<Self> {
        Self::with_backend(
            PolicyConfig::from(&config),
            tokenizer,
            Backend::Tabletop(model),
            parameters,
        )
    }

    /// A policy over any backend.
    pub fn with_backend(
        config: PolicyConfig,
        tokenizer: PolicyTokenizer,
        model: Backend,
        parameters: usize,
    ) -> Result<Self> {
        let actions = ActionTokenizer::new(config.action_space.clone())?;
        let labeler = MotionLabeler::new(&config.action_space, &config.labeler)?;
        let constraints = Constraints::new(
            &tokenizer,
            &labeler,
            config.vocab_size,
            config.action_space.len(),
            config.max_motion_tokens,
        )?;
        Ok(Self {
            config,
            model,
            parameters,
            tokenizer,
            actions,
            labeler,
            constraints,
        })
    }

    /// A frame as the model's `[3, S, S]` input.
    pub fn frame_pixels(&self, frame: Frame<'_>) -> Result<Tensor> {
        frame_to_tensor_resampled(
            frame,
            self.config.image_size,
            &self.config.image,
            self.config.resample,
            self.model.device(),
        )
    }

    /// The backend's family, size and dtype.
    pub fn backend_info(&self) -> BackendInfo {
        self.model.info(self.parameters)
    }

    /// The motion target the checkpoint was trained with (`next` for one
    /// without a training record).
    pub fn motion_target(&self) -> MotionTarget {
        self.config
            .training_run
            .as_ref()
            .map_or(MotionTarget::Next, |r| r.motion_target)
    }

    /// Whether the model reads a robot state beside each frame.
    pub fn reads_state(&self) -> bool {
        !self.config.state_names.is_empty()
    }

    /// All-zero robot states for `n` frames (for warm-up and benchmarks);
    /// none for a pixels-only model.
    pub fn zero_states(&self, n: usize) -> Vec<Vec<f32>> {
        match self.config.state_names.len() {
            0 => vec![],
            dim => vec![vec![0.0; dim]; n],
        }
    }

    /// Checks one robot state against what the model reads: its length and
    /// that every value is finite. Any state passes for a pixels-only model,
    /// which ignores it.
    pub fn check_state(&self, state: &[f32]) -> Result<()> {
        let dim = self.config.state_names.len();
        if dim == 0 {
            return Ok(());
        }
        if state.len() != dim {
            return Err(ModelError::InvalidFrame(format!(
                "has {} values; the model reads {dim}: {}",
                state.len(),
                self.config.state_names.join(", ")
            )));
        }
        if let Some(i) = state.iter().position(|v| !v.is_finite()) {
            let name = &self.config.state_names[i];
            return Err(ModelError::InvalidFrame(format!(
                "value {i} ({name}) is not a finite number"
            )));
        }
        Ok(())
    }

    /// Encodes frames given as `[3, S, S]` pixel tensors, in one batch, with
    /// their robot states: one per frame for a model that reads the state
    /// (else an error), ignored by one that does not.
    pub fn encode_pixels(
        &self,
        pixels: &[Tensor],
        states: &[Vec<f32>],
    ) -> Result<Vec<Arc<ImageState>>> {
        if pixels.is_empty() {
            return Ok(vec![]);
        }
        let states = self.state_tensor(states, pixels.len())?;
        self.model
            .encode_images(&Tensor::stack(pixels, 0)?, states.as_ref())
    }

    pub(crate) fn state_tensor(
        &self,
        states: &[Vec<f32>],
        frames: usize,
    ) -> Result<Option<Tensor>> {
        let dim = self.config.state_names.len();
        if dim == 0 || states.is_empty() {
            return Ok(None);
        }
        if states.len() != frames {
            return Err(ModelError::InvalidFrame(format!(
                "{} robot states for {frames} frames",
                states.len()
            )));
        }
        for state in states {
            self.check_state(state)?;
        }
        let flat: Vec<f32> = states.concat();
        Ok(Some(Tensor::from_vec(
            flat,
            (frames, dim),
            self.model.device(),
        )?))
    }

    pub fn encode_frames(
        &self,
        frames: &[Frame<'_>],
        states: &[Vec<f32>],
    ) -> Result<Vec<Arc<ImageState>>> {
        let pixels = frames
            .iter()
            .map(|&f| self.frame_pixels(f))
            .collect::<Result<Vec<_>>>()?;
        self.encode_pixels(&pixels, states)
    }

    fn prompt_ids(&self, prompt: String, field: &str) -> Result<Vec<u32>> {
        let ids = self.tokenizer.encode_prompt(&prompt)?;
        let max = self.config.max_prompt_len;
        if ids.len() > max {
            return Err(ModelError::InvalidPrompt(format!(
                "{field} is too long: the prompt has {} tokens, the model takes at most {max}",
                ids.len()
            )));
        }
        Ok(ids)
    }

    fn check_task(task: &str) -> Result<()> {
        if task.trim().is_empty() {
            return Err(ModelError::InvalidPrompt("task is empty".into()));
        }
        Ok(())
    }

    pub fn motion_prompt(&self, task: &str) -> Result<Vec<u32>> {
        Self::check_task(task)?;
        self.prompt_ids(self.config.prompts.motion_prompt(task), "task")
    }

    pub fn action_prompt(&self, task: &str, motion: &str) -> Result<Vec<u32>> {
        Self::check_task(task)?;
        if motion.trim().is_empty() {
            return Err(ModelError::InvalidPrompt("motion is empty".into()));
        }
        self.prompt_ids(
            self.config.prompts.action_prompt(task, motion),
            "task with motion",
        )
    }

    pub fn flat_prompt(&self, task: &str) -> Result<Vec<u32>> {
        Self::check_task(task)?;
        self.prompt_ids(self.config.prompts.flat_prompt(task), "task")
    }

    /// Prefills all queries in one batch, then decodes them in one batch.
    pub fn run_queries(
        &self,
        queries: &[(QueryKind, &Arc<ImageState>, Vec<u32>)],
    ) -> Result<Vec<Finished<usize>>> {
        let items: Vec<PrefillItem> = queries
            .iter()
            .map(|(_, image, prompt)| PrefillItem { image, prompt })
            .collect();
        let prefilled = self.model.prefill(&items)?;
        let jobs = queries
            .iter()
            .zip(prefilled)
            .map(|((kind, _, _), p)| (*kind, Arc::new(p)))
            .collect();
        decode_greedy(&self.model, &self.constraints, jobs, false)
    }

    /// A motion query's draft (see [`crate::decoding::verify_motion_drafts`]):
    /// the tokens of `motion`, or `None` when it is not a phrase the motion
    /// query could emit (empty, an unknown word, too long).
    pub fn motion_draft(&self, motion: &str) -> Option<Vec<u32>> {
        let ids = self.tokenizer.encode(motion).ok()?;
        let fits = !ids.is_empty()
            && ids.len() <= self.config.max_motion_tokens
            && !self.tokenizer.unk.is_some_and(|unk| ids.contains(&unk));
        fits.then_some(ids)
    }

    /// Text of a finished motion query.
    pub fn motion_text(&self, tokens: &[u32]) -> Result<String> {
        self.tokenizer.decode_words(tokens)
    }

    /// Bins and detokenized action of a finished action query.
    pub fn action_values(&self, tokens: &[u32]) -> Result<(Vec<u32>, Vec<f32>)> {
        let bins: Vec<u32> = tokens
            .iter()
            .map(|&t| {
                self.tokenizer.bin_of(t).ok_or_else(|| {
                    ModelError::InvalidAction(format!("token {t} is not an action token"))
                })
            })
            .collect::<Result<_>>()?;
        let action = match &self.config.openvla_normalization {
            Some(norm) => norm.decode(&bins),
            None => self.actions.detokenize(&bins)?,
        };
        Ok((bins, action))
    }

    /// Runs one step for each input in the given mode, batching all queries
    /// of a round together.
    pub fn step(&self, inputs: &[StepInput<'_>], mode: StepMode) -> Result<Vec<StepOutput>> {
        match mode {
            StepMode::Flat => {
                let queries = inputs
                    .iter()
                    .map(|i| Ok((QueryKind::Action, i.image, self.flat_prompt(i.task)?)))
                    .collect::<Result<Vec<_>>>()?;
                self.run_queries(&queries)?
                    .iter()
                    .map(|f| self.step_output(&f.tokens, None, None))
                    .collect()
            }
            StepMode::Sync => {
                let motions = self.predict_motions(inputs)?;
                let used: Vec<Option<&str>> = motions.iter().map(|m| Some(m.as_str())).collect();
                self.actions_for(inputs, &used, motions.clone())
            }
            StepMode::Async => {
                // Without a previous motion the motion query has to run first (t = 0).
                if inputs.iter().any(|i| i.previous_motion.is_none()) {
                    return self.step(inputs, StepMode::Sync);
                }
                let mut queries = Vec::with_capacity(2 * inputs.len());
                for i in inputs {
                    let motion = i.previous_motion.expect("checked above");
                    queries.push((
                        QueryKind::Action,
                        i.image,
                        self.action_prompt(i.task, motion)?,
                    ));
                    queries.push((QueryKind::Motion, i.image, self.motion_prompt(i.task)?));
                }
                let done = self.run_queries(&queries)?;
                inputs
                    .iter()
                    .zip(done.chunks(2))
                    .map(|(i, pair)| {
                        let predicted = self.motion_text(&pair[1].tokens)?;
                        self.step_output(&pair[0].tokens, i.previous_motion, Some(predicted))
                    })
                    .collect()
            }
        }
    }

    fn predict_motions(&self, inputs: &[StepInput<'_>]) -> Result<Vec<String>> {
        let queries = inputs
            .iter()
            .map(|i| Ok((QueryKind::Motion, i.image, self.motion_prompt(i.task)?)))
            .collect::<Result<Vec<_>>>()?;
        self.run_queries(&queries)?
            .iter()
            .map(|f| self.motion_text(&f.tokens))
            .collect()
    }

    fn actions_for(
        &self,
        inputs: &[StepInput<'_>],
        motions: &[Option<&str>],
        predicted: Vec<String>,
    ) -> Result<Vec<StepOutput>> {
        let queries = inputs
            .iter()
            .zip(motions)
            .map(|(i, m)| {
                let motion = m.expect("sync steps always have a motion");
                Ok((
                    QueryKind::Action,
                    i.image,
                    self.action_prompt(i.task, motion)?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        self.run_queries(&queries)?
            .iter()
            .zip(motions.iter().zip(predicted))
            .map(|(f, (m, p))| self.step_output(&f.tokens, *m, Some(p)))
            .collect()
    }

    fn step_output(
        &self,
        tokens: &[u32],
        used: Option<&str>,
        predicted: Option<String>,
    ) -> Result<StepOutput> {
        let (bins, action) = self.action_values(tokens)?;
        Ok(StepOutput {
            action,
            bins,
            motion_used: used.map(str::to_string),
            predicted_motion: predicted,
        })
    }

    /// Top-k motions for a frame and task by beam search.
    pub fn top_motions(
        &self,
        image: &Arc<ImageState>,
        task: &str,
        beam_width: usize,
        top_k: usize,
    ) -> Result<Vec<RankedMotion>> {
        let prompt = self.motion_prompt(task)?;
        let query: PrefilledQuery = self
            .model
            .prefill(&[PrefillItem {
                image,
                prompt: &prompt,
            }])?
            .pop()
            .expect("one query in, one out");
        beam_search_motions(
            &self.model,
            &self.constraints,
            Arc::new(query),
            beam_width,
            top_k,
        )?
        .into_iter()
        .map(|h| {
            Ok(RankedMotion {
                motion: self.motion_text(&h.tokens)?,
                log_prob: h.log_prob,
            })
        })
        .collect()
    }
}
