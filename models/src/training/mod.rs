//! Training on demonstrations (`rth-models train`): the served model, in
//! candle, with differentiable kernels.
//!
//! Each optimizer step takes a batch of frames, encodes each frame's image once
//! and trains both RT-H queries on it at equal rates: the motion query on the
//! labeled motion of the *next* step (asynchronous querying uses it one step
//! later), the action query on the action given the step's own labeled motion.
//! `flat` trains the RT-2 baseline instead: the action query from the task alone.
//!
//! A run directory holds `best/` (the checkpoint with the best validation
//! action MSE, which is the one to ship), `last/` (the latest, with optimizer
//! state, for `--resume`), `log.jsonl` and `curve.png`.

pub mod corrections;
pub mod curve;
pub mod examples;
pub mod objects;
pub mod optim;

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var, D};
use candle_nn::{VarBuilder, VarMap};
use rand::{rngs::StdRng, Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{
    fresh_config, load_with_kernels, seeded_weights, write_checkpoint, CheckpointFiles, InitOptions,
};
use crate::config::{
    CheckpointConfig, CorrectionsUsed, MotionTarget, ParentCheckpoint, TrainingRun,
};
use crate::error::{ModelError, Result};
use crate::eval::{answer, normalized_mse, MotionSource};
use crate::nn::Kernels;
use crate::policy::Policy;
use crate::tabletop::model::{
    BatchLimits, PrefillItem, RthModel, PIXEL_MEAN, STATE_MEAN, STATE_STD,
};
use crate::vocab::PolicyTokenizer;
use crate::ActionSpace;
use corrections::{load_corrections, CorrectionQueries, MotionLabels};
use examples::{Augmentation, Examples};
use objects::{shared_object_position_names, ObjectHead, OBJECT_HEAD_FILE};
use optim::{clip_scale, learning_rate, AdamW, AdamWConfig};

pub const BEST_DIR: &str = "best";
pub const LAST_DIR: &str = "last";
pub const LOG_FILE: &str = "log.jsonl";
const OPTIMIZER_FILE: &str = "optimizer.safetensors";
const STATE_FILE: &str = "state.json";

#[derive(Debug, Clone)]
pub struct TrainOptions {
    pub datasets: Vec<PathBuf>,
    pub out: PathBuf,
    /// Name written into the checkpoints' config.
    pub name: String,
    pub preset: String,
    pub flat: bool,
    pub steps: u64,
    pub batch_frames: usize,
    pub peak_lr: f64,
    pub warmup_steps: u64,
    /// The learning rate decays to this fraction of the peak.
    pub final_lr_fraction: f64,
    pub max_grad_norm: f64,
    pub weight_decay: f64,
    pub seed: u64,
    pub val_fraction: f64,
    /// Validation steps scored each evaluation (spread over the held-out episodes).
    pub val_steps: usize,
    pub eval_every: u64,
    pub checkpoint_every: u64,
    pub augmentation: Augmentation,
    /// Train on failed episodes too (only for tiny test datasets).
    pub include_failed: bool,
    /// Read the robot state beside the frame (added to a pixels-only `init`).
    pub state: bool,
    /// Spatial-softmax keypoints to add (0: keep the checkpoint's).
    pub keypoints: usize,
    /// Train each frame on the action this many steps later (a robot that
    /// overlaps its round trip with the executing action needs 1).
    pub action_delay: usize,
    /// Which step's motion the motion query learns for a frame.
    pub motion_target: MotionTarget,
    /// Weight of the auxiliary loss that regresses the recorded object
    /// positions from the keypoints (0: none; see [`objects`]).
    pub object_loss: f64,
    /// Share of demonstration steps whose action query is conditioned on the
    /// previous step's labeled motion, so it learns to act on the frame when
    /// an asynchronous motion query lags.
    pub motion_jitter: f64,
    pub resume: bool,
    /// Start from this trained checkpoint's weights, mean frame, architecture
    /// and tokenizer (fine-tuning), with a fresh optimizer and schedule.
    pub init: Option<PathBuf>,
    /// Correction recordings to co-train on (RT-H-Intervene, flat-IWR).
    pub corrections: Vec<PathBuf>,
    /// Which queries learn from them (None: the motion query for RT-H, the
    /// action query for flat).
    pub correction_queries: Option<CorrectionQueries>,
    /// How many times as often a corrected step is drawn as a demonstration step.
    pub correction_weight: f64,
    /// Which correction labels a corrected frame for the motion query.
    pub correction_labels: MotionLabels,
    /// The command line, recorded in the checkpoint's config.
    pub command: String,
}

/// The paper's aim (appendix on interventions): "each correction sample ...
/// seen 50x as often as a corresponding demonstration dataset example". Its
/// mixture (4 % corrections) follows from that and its 300:1 data ratio; the
/// share here follows from the same weight and this run's sizes.
pub const DEFAULT_CORRECTION_WEIGHT: f64 = 50.0;

/// The corrected steps a run co-trains on.
struct CorrectionMix {
    examples: Examples,
    queries: CorrectionQueries,
    /// Corrected steps per optimizer step, on average.
    steps_per_batch: f64,
    used: CorrectionsUsed,
}

/// Steps of one example set in a batch, and which queries they train.
struct BatchPart<'a> {
    examples: &'a Examples,
    steps: Vec<usize>,
    action: bool,
    motion: bool,
}

/// What the loop reports after each optimizer step.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LogLine {
    pub step: u64,
    pub loss: f64,
    pub action_loss: f64,
    /// Absent for the flat baseline.
    pub motion_loss: Option<f64>,
    /// The object-position loss (scaled units, unweighted), with `--object-loss`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object_loss: Option<f64>,
    pub lr: f64,
    pub grad_norm: f64,
    pub examples_per_sec: f64,
    /// Set on evaluation steps: normalized action MSE on validation steps.
    pub val_action_mse: Option<f64>,
    pub elapsed_secs: f64,
}

/// Where a run stands, kept beside `last/` so `--resume` can go on.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RunState {
    step: u64,
    best_step: u64,
    best_val_action_mse: f64,
    elapsed_secs: f64,
}

/// Progress events for a bar or a log.
pub enum Progress<'a> {
    Loading {
        steps: usize,
    },
    Started {
        total_steps: u64,
        from_step: u64,
        train: usize,
        val: usize,
        /// Best validation action MSE so far (infinite for a new run).
        best_val_action_mse: f64,
    },
    /// The correction recordings were read.
    Corrections {
        steps: usize,
        episodes: usize,
    },
    Step(&'a LogLine),
    Saved {
        dir: &'a Path,
        best: bool,
    },
}

/// The result of a run.
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    pub best_dir: PathBuf,
    pub best_step: u64,
    pub best_val_action_mse: f64,
    pub last_step: u64,
    pub interrupted: bool,
}

struct Trainer {
    opts: TrainOptions,
    config: CheckpointConfig,
    parent: Option<Box<ParentCheckpoint>>,
    tokenizer_json: String,
    varmap: VarMap,
    train_model: RthModel,
    /// The same variables behind fused kernels, for validation decoding.
    policy: Policy,
    /// With `--object-loss`: the head that reads object positions off the keypoints.
    object_head: Option<ObjectHead>,
    optimizer: AdamW,
}

/// One batch's losses: the total to differentiate, and each part's value.
struct BatchLosses {
    total: Tensor,
    action: f64,
    motion: Option<f64>,
    objects: Option<f64>,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ModelError + '_ {
    move |source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl Trainer {
    fn new(
        opts: TrainOptions,
        weights: HashMap<String, Tensor>,
        config: CheckpointConfig,
        tokenizer_json: String,
        parent: Option<Box<ParentCheckpoint>>,
        object_outputs: usize,
    ) -> Result<Self> {
        let varmap = VarMap::new();
        {
            let mut data = varmap.data().lock().expect("not poisoned");
            for (name, t) in weights {
                data.insert(name, Var::from_tensor(&t.to_dtype(DType::F32)?)?);
            }
        }
        let device = Device::Cpu;
        let arch = &config.architecture;
        let mut train_model = RthModel::new(
            arch,
            VarBuilder::from_varmap(&varmap, DType::F32, &device),
            Kernels::Differentiable,
        )?;
        train_model.set_batch_limits(BatchLimits {
            encode_frames: opts.batch_frames.max(1),
            prefill_queries: 2 * opts.batch_frames.max(1),
        })?;
        let serve_model = RthModel::new(
            arch,
            VarBuilder::from_varmap(&varmap, DType::F32, &device),
            Kernels::Fused,
        )?;
        let tokenizer =
            PolicyTokenizer::from_bytes(tokenizer_json.as_bytes(), config.action_space.bins)?;
        let parameters = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
        let policy = Policy::new(config.clone(), tokenizer, serve_model, parameters)?;
        let mut vars: HashMap<String, Var> = varmap.data().lock().expect("not poisoned").clone();
        for fixed in [PIXEL_MEAN, STATE_MEAN, STATE_STD] {
            vars.remove(fixed);
        }
        let object_head = if opts.object_loss > 0.0 {
            if arch.keypoints == 0 {
                return Err(ModelError::InvalidConfig(
                    "--object-loss supervises the keypoints; the model has none (add --keypoints K)"
                        .into(),
                ));
            }
            let head = ObjectHead::new(arch.keypoints, object_outputs, opts.object_loss)?;
            vars.extend(head.vars());
            Some(head)
        } else {
            None
        };
        let optimizer = AdamW::new(
            &vars,
            AdamWConfig {
                weight_decay: opts.weight_decay,
                ..Default::default()
            },
        )?;
        Ok(Self {
            opts,
            config,
            parent,
            tokenizer_json,
            varmap,
            train_model,
            policy,
            object_head,
            optimizer,
        })
    }

    /// Sets a fixed (untrained) tensor both models share, such as the mean frame.
    fn set_fixed(&self, name: &str, value: &Tensor) -> Result<()> {
        let data = self.varmap.data().lock().expect("not poisoned");
        let var = data
            .get(name)
            .ok_or_else(|| ModelError::Checkpoint(format!("the run has no {name}")))?;
        Ok(var.set(value)?)
    }

    fn weights(&self) -> HashMap<String, Tensor> {
        self.varmap
            .data()
            .lock()
            .expect("not poisoned")
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect()
    }

    /// The loss of one batch: mean cross-entropy of the action tokens, plus
    /// that of the next-motion tokens where a part trains the motion query.
    /// Every frame's image is encoded once for all its queries. With an
    /// object head, plus its weighted loss on the frames that record object
    /// positions.
    fn batch_loss(&self, parts: &[BatchPart<'_>], rng: &mut StdRng) -> Result<BatchLosses> {
        let model = &self.train_model;
        let device = model.device().clone();
        let mut pixels = vec![];
        let mut states = vec![];
        for part in parts {
            pixels.extend(part.examples.pixels(
                &part.steps,
                &self.config.image,
                &self.opts.augmentation,
                rng,
                &device,
            )?);
            states.extend(part.examples.states(&part.steps));
        }
        let states = self.policy.state_tensor(&states, pixels.len())?;
        let pixels = Tensor::stack(&pixels, 0)?;
        let images = model.encode_images(&pixels, states.as_ref())?;
        // (image, example) of every step in batch order.
        let steps: Vec<(usize, &examples::Example, &BatchPart)> = parts
            .iter()
            .flat_map(|p| p.steps.iter().map(move |&i| (&p.examples.all[i], p)))
            .enumerate()
            .map(|(k, (ex, p))| (k, ex, p))
            .collect();
        let mut items: Vec<PrefillItem> = vec![];
        let mut action_targets: Vec<&[u32]> = vec![];
        for &(k, ex, _) in steps.iter().filter(|(_, _, p)| p.action) {
            let prompt = if self.opts.flat {
                &ex.flat_prompt
            } else if self.opts.motion_jitter > 0.0 && rng.random_bool(self.opts.motion_jitter) {
                &ex.lagged_action_prompt
            } else {
                &ex.action_prompt
            };
            items.push(PrefillItem {
                image: &images[k],
                prompt,
            });
            action_targets.push(&ex.action_tokens);
        }
        let mut motion_targets: Vec<&[u32]> = vec![];
        for &(k, ex, _) in steps.iter().filter(|(_, _, p)| p.motion) {
            items.push(PrefillItem {
                image: &images[k],
                prompt: &ex.motion_prompt,
            });
            motion_targets.push(&ex.motion_query_tokens);
        }
        let prefilled: Vec<_> = model.prefill(&items)?.into_iter().map(Arc::new).collect();
        let (action_queries, motion_queries) = prefilled.split_at(action_targets.len());
        let bos = self.policy.tokenizer.bos;
        let action_loss = self.sequence_loss(action_queries, &action_targets, bos, &device)?;
        let mut losses = BatchLosses {
            action: action_loss.to_scalar::<f32>()? as f64,
            total: action_loss,
            motion: None,
            objects: None,
        };
        if !motion_targets.is_empty() {
            let motion_loss = self.sequence_loss(motion_queries, &motion_targets, bos, &device)?;
            losses.motion = Some(motion_loss.to_scalar::<f32>()? as f64);
            losses.total = (losses.total + motion_loss)?;
        }
        if let Some(head) = &self.object_head {
            let objects: Vec<(usize, &[f32])> = steps
                .iter()
                .map(|&(k, ex, _)| (k, ex.objects.as_slice()))
                .filter(|(_, o)| !o.is_empty())
                .collect();
            if let (false, Some(keypoints)) =
                (objects.is_empty(), model.keypoint_coordinates(&pixels)?)
            {
                let rows: Vec<u32> = objects.iter().map(|&(k, _)| k as u32).collect();
                let rows = Tensor::new(rows, &device)?;
                let targets: Vec<&[f32]> = objects.iter().map(|&(_, o)| o).collect();
                let object_loss = head.loss(&keypoints.index_select(&rows, 0)?, &targets)?;
                losses.objects = Some(object_loss.to_scalar::<f32>()? as f64);
                losses.total = (losses.total + (object_loss * head.weight)?)?;
            }
        }
        Ok(losses)
    }

    /// Teacher-forced mean cross-entropy of `targets` (padded to the longest, padding masked).
    fn sequence_loss(
        &self,
        queries: &[Arc<crate::tabletop::model::PrefilledQuery>],
        targets: &[&[u32]],
        bos: u32,
        device: &Device,
    ) -> Result<Tensor> {
        let b = targets.len();
        let t = targets.iter().map(|s| s.len()).max().unwrap_or(1);
        let pad = self.policy.tokenizer.pad;
        let mut inputs = Vec::with_capacity(b * t);
        let mut outputs = Vec::with_capacity(b * t);
        let mut mask = Vec::with_capacity(b * t);
        for seq in targets {
            for j in 0..t {
                inputs.push(if j == 0 {
                    bos
                } else {
                    *seq.get(j - 1).unwrap_or(&pad)
                });
                outputs.push(*seq.get(j).unwrap_or(&pad));
                mask.push(if j < seq.len() { 1f32 } else { 0.0 });
            }
        }
        let inputs = Tensor::from_vec(inputs, (b, t), device)?;
        let outputs = Tensor::from_vec(outputs, (b, t, 1), device)?;
        let count: f32 = mask.iter().sum();
        let mask = Tensor::from_vec(mask, (b, t), device)?;
        let refs: Vec<&crate::tabletop::model::PrefilledQuery> =
            queries.iter().map(|q| q.as_ref()).collect();
        let logits = self.train_model.decode_teacher_forced(&refs, &inputs)?;
        let log_probs = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        let picked = log_probs.gather(&outputs, 2)?.squeeze(2)?;
        Ok(((picked * mask)?.sum_all()? / (-(count as f64)))?)
    }

    /// Normalized action MSE of the served query on validation steps: the
    /// flat query for flat; for RT-H the mode its motion target serves,
    /// async (motion from the previous frame) or sync (from the same frame).
    fn validate(&self, examples: &Examples, val: &[usize]) -> Result<f64> {
        let source = match (self.opts.flat, self.opts.motion_target) {
            (true, _) => MotionSource::Flat,
            (false, MotionTarget::Next) => MotionSource::PreviousFrame,
            (false, MotionTarget::Current) => MotionSource::SameFrame,
        };
        let answers = answer(&self.policy, examples, val, &source)?;
        let truth: Vec<&[f32]> = val
            .iter()
            .map(|&i| examples.all[i].action.as_slice())
            .collect();
        Ok(normalized_mse(&self.policy, &answers.actions, &truth))
    }

    fn trained_config(
        &self,
        examples: &Examples,
        corrections: Option<&CorrectionMix>,
        state: &RunState,
        split: (usize, usize),
    ) -> CheckpointConfig {
        let objective = if self.opts.flat { "flat" } else { "rt-h" };
        let mut config = self.config.clone();
        config.name = self.opts.name.clone();
        config.trained = true;
        let from = match &self.parent {
            Some(parent) => format!(", fine-tuned from {} ({})", parent.name, parent.path),
            None => String::new(),
        };
        let from = match corrections {
            Some(c) => format!(
                "{from}, with {} corrected steps of {} successful episodes ({} queries, drawn {}x as often as a demonstration step: {:.0} % of each batch's queries)",
                c.examples.all.len(),
                c.examples.episodes.len(),
                c.used.queries,
                c.used.weight,
                100.0 * c.used.share
            ),
            None => from,
        };
        let simulator = match config.action_space.known_name() {
            Some("metaworld") => "Meta-World MT10",
            Some("tabletop") => "the MuJoCo tabletop",
            _ => "its datasets",
        };
        config.training = format!(
            "TRAINED by `rth-models train` ({objective}) on {} expert-labeled steps of {simulator}{from}; weights of step {} of {}",
            examples.all.len(),
            state.best_step,
            self.opts.steps
        );
        config.training_run = Some(TrainingRun {
            command: self.opts.command.clone(),
            objective: objective.into(),
            datasets: examples.sources.clone(),
            seed: self.opts.seed,
            steps: self.opts.steps,
            batch_frames: self.opts.batch_frames,
            peak_lr: self.opts.peak_lr,
            best_step: state.best_step,
            best_val_action_mse: state.best_val_action_mse,
            train_episodes: split.0,
            val_episodes: split.1,
            wall_seconds: state.elapsed_secs,
            action_delay: self.opts.action_delay,
            motion_target: self.opts.motion_target,
            motion_jitter: self.opts.motion_jitter,
            object_loss: self.opts.object_loss,
            initialized_from: self.parent.clone(),
            corrections: corrections.map(|c| c.used.clone()),
        });
        config
    }
}

/// Replaces `dir` by what `write` puts in a fresh sibling directory: the old
/// one is moved aside first, so an interrupted save leaves one whole copy.
fn replace_dir(dir: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = dir.with_extension("tmp");
    let old = dir.with_extension("old");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    write(&tmp)?;
    if dir.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(io_err(&old))?;
        }
        std::fs::rename(dir, &old).map_err(io_err(dir))?;
    }
    std::fs::rename(&tmp, dir).map_err(io_err(&tmp))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io_err(&old))?;
    }
    Ok(())
}

/// `last/`, or `last.old/` if a save was cut off between its two renames.
/// Gives `weights` a mean frame (zeros, set from the training frames once they
/// are loaded) unless they have one; returns whether they had.
fn ensure_pixel_mean(weights: &mut HashMap<String, Tensor>, size: usize) -> Result<bool> {
    if weights.contains_key(PIXEL_MEAN) {
        return Ok(true);
    }
    let zeros = Tensor::zeros((1, 3, size, size), DType::F32, &Device::Cpu)?;
    weights.insert(PIXEL_MEAN.to_string(), zeros);
    Ok(false)
}

/// The known action space (and its name) a dataset's `action_names` describe:
/// what a run from scratch trains the model to emit.
pub fn dataset_action_space(dir: &Path) -> Result<(&'static str, ActionSpace)> {
    let names = crate::dataset::Dataset::open(dir)?.info.action_names;
    ActionSpace::known_by_names(&names).ok_or_else(|| ModelError::Dataset {
        path: dir.to_path_buf(),
        reason: format!(
            "action_names {names:?} are none of the known action spaces ({}); \
             train from a checkpoint with that space (--init)",
            ActionSpace::KNOWN.join(", ")
        ),
    })
}

/// Adds the inputs a run asks for and the checkpoint lacks: with `--state`
/// the robot state (the first dataset's `state_names`), with `--keypoints K`
/// spatial-softmax keypoints; their weights start fresh (seeded), the rest
/// are kept. Returns the config and whether the state input is new (so its
/// normalization still has to be computed from the training data).
fn with_added_inputs(
    mut config: CheckpointConfig,
    weights: &mut HashMap<String, Tensor>,
    opts: &TrainOptions,
) -> Result<(CheckpointConfig, bool)> {
    let arch = &mut config.architecture;
    let add_state = opts.state && arch.state_dim == 0;
    if add_state {
        let first = &opts.datasets[0];
        let names = crate::dataset::Dataset::open(first)?.info.state_names;
        if names.is_empty() {
            return Err(ModelError::Dataset {
                path: first.clone(),
                reason: "--state: the dataset records no robot state (its state_names is empty)"
                    .into(),
            });
        }
        arch.state_dim = names.len();
        config.state_names = names;
    }
    let add_keypoints = opts.keypoints > 0 && arch.keypoints != opts.keypoints;
    if add_keypoints && arch.keypoints > 0 {
        return Err(ModelError::InvalidConfig(format!(
            "--keypoints {}: the checkpoint already has {} keypoints",
            opts.keypoints, arch.keypoints
        )));
    }
    if add_keypoints {
        arch.keypoints = opts.keypoints;
    }
    if add_state || add_keypoints {
        for (name, tensor) in seeded_weights(&config.architecture, opts.seed)? {
            weights.entry(name).or_insert(tensor);
        }
    }
    Ok((config, add_state))
}

/// A checkpoint directory's config, weights (as stored) and `tokenizer.json`.
fn read_checkpoint(dir: &Path) -> Result<(CheckpointConfig, HashMap<String, Tensor>, String)> {
    let files = CheckpointFiles::read_dir(dir)?;
    let config = CheckpointConfig::from_json(
        std::str::from_utf8(&files.config)
            .map_err(|_| ModelError::InvalidConfig("config.json is not UTF-8".into()))?,
    )?;
    let weights = candle_core::safetensors::load_buffer(&files.weights, &Device::Cpu)?;
    let tokenizer_json = String::from_utf8_lossy(&files.tokenizer).into_owned();
    Ok((config, weights, tokenizer_json))
}

/// The motion target a run trains for when none is asked for: that of the run
/// it resumes (`resume` in `out`) or of the checkpoint it starts from
/// (`init`), else `next`.
pub fn inherited_motion_target(
    out: &Path,
    resume: bool,
    init: Option<&Path>,
) -> Result<MotionTarget> {
    let parent = if resume {
        resumable_dir(out)
    } else {
        init.map(Path::to_path_buf)
    };
    let Some(dir) = parent else {
        return Ok(MotionTarget::Next);
    };
    let (config, _, _) = read_checkpoint(&dir)?;
    Ok(config
        .training_run
        .map_or(MotionTarget::Next, |r| r.motion_target))
}

fn resumable_dir(out: &Path) -> Option<PathBuf> {
    let last = out.join(LAST_DIR);
    let old = last.with_extension("old");
    [last, old]
        .into_iter()
        .find(|d| d.join(STATE_FILE).is_file())
}

fn episodes_of(examples: &Examples, idx: &[usize]) -> usize {
    idx.iter()
        .map(|&i| examples.all[i].episode)
        .collect::<std::collections::BTreeSet<_>>()
        .len()
}

/// Up to `n` steps spread evenly over `idx`.
fn spread(idx: &[usize], n: usize) -> Vec<usize> {
    if idx.len() <= n {
        return idx.to_vec();
    }
    (0..n).map(|k| idx[k * idx.len() / n]).collect()
}

/// The corrected steps to co-train on, and how many per batch draw each of
/// them `correction_weight` times as often as each of the `demo_steps`.
fn correction_mix(
    opts: &TrainOptions,
    policy: &Policy,
    demo_steps: usize,
) -> Result<Option<CorrectionMix>> {
    if opts.corrections.is_empty() {
        return Ok(None);
    }
    let queries = opts.correction_queries.unwrap_or(if opts.flat {
        CorrectionQueries::Action
    } else {
        CorrectionQueries::Motion
    });
    if opts.flat && queries.motion() {
        return Err(ModelError::InvalidConfig(
            "--correction-queries: a flat run has no motion query; use action".into(),
        ));
    }
    let weight = opts.correction_weight;
    if !(weight.is_finite() && weight > 0.0) {
        return Err(ModelError::InvalidConfig(format!(
            "--correction-weight {weight}: must be a number above 0"
        )));
    }
    let (examples, recordings) =
        load_corrections(&opts.corrections, policy, queries, opts.correction_labels)?;
    let batch = opts.batch_frames as f64;
    let steps_per_batch = weight * batch * examples.all.len() as f64 / demo_steps.max(1) as f64;
    let demo_queries = if opts.flat { 1.0 } else { 2.0 } * batch;
    let correction_queries = steps_per_batch * queries.per_step() as f64;
    let name = |v: serde_json::Value| v.as_str().map(String::from).unwrap_or_default();
    Ok(Some(CorrectionMix {
        examples,
        queries,
        steps_per_batch,
        used: CorrectionsUsed {
            queries: name(serde_json::json!(queries)),
            labels: name(serde_json::json!(opts.correction_labels)),
            weight,
            share: correction_queries / (correction_queries + demo_queries),
            recordings,
        },
    }))
}

/// Runs (or resumes) a training run; `stop` ends it early with a loadable `last/`.
pub fn train(
    opts: TrainOptions,
    stop: &AtomicBool,
    mut progress: impl FnMut(Progress<'_>),
) -> Result<TrainOutcome> {
    if opts.batch_frames == 0
        || opts.steps == 0
        || opts.eval_every == 0
        || opts.checkpoint_every == 0
    {
        return Err(ModelError::InvalidConfig(
            "steps, batch_frames, eval_every and checkpoint_every must be at least 1".into(),
        ));
    }
    if opts.datasets.is_empty() {
        return Err(ModelError::InvalidConfig("no dataset given".into()));
    }
    if !(0.0..=1.0).contains(&opts.motion_jitter) {
        return Err(ModelError::InvalidConfig(format!(
            "motion_jitter is {}, must be a share between 0 and 1",
            opts.motion_jitter
        )));
    }
    if !(opts.object_loss.is_finite() && opts.object_loss >= 0.0) {
        return Err(ModelError::InvalidConfig(format!(
            "object_loss is {}, must be a weight of at least 0",
            opts.object_loss
        )));
    }
    let object_outputs = if opts.object_loss > 0.0 {
        shared_object_position_names(&opts.datasets)?.len()
    } else {
        0
    };
    if opts.flat && (opts.motion_jitter > 0.0 || opts.motion_target != MotionTarget::Next) {
        return Err(ModelError::InvalidConfig(
            "motion_jitter and motion_target need RT-H's motion query; the flat baseline has none"
                .into(),
        ));
    }
    std::fs::create_dir_all(&opts.out).map_err(io_err(&opts.out))?;
    let resume_from = if opts.resume {
        Some(resumable_dir(&opts.out).ok_or_else(|| {
            ModelError::Checkpoint(format!(
                "--resume: {} has no {LAST_DIR}/ with {STATE_FILE} to resume from",
                opts.out.display()
            ))
        })?)
    } else {
        if opts.out.join(LOG_FILE).exists() {
            return Err(ModelError::Checkpoint(format!(
                "{} already holds a run (its {LOG_FILE}); pass --resume to continue it or choose another --out",
                opts.out.display()
            )));
        }
        None
    };

    let fresh_state = RunState {
        step: 0,
        best_step: 0,
        best_val_action_mse: f64::INFINITY,
        elapsed_secs: 0.0,
    };
    // Whether the weights already hold the mean frame (else it is computed
    // below), and whether the state input is new (its moments likewise).
    let mut new_state = false;
    let new_trainer = |weights, config, tokenizer_json, parent| {
        Trainer::new(
            opts.clone(),
            weights,
            config,
            tokenizer_json,
            parent,
            object_outputs,
        )
    };
    let (mut trainer, mut state, has_pixel_mean) = match (&resume_from, &opts.init) {
        (Some(dir), _) => {
            let (config, weights, tokenizer_json) = read_checkpoint(dir)?;
            let parent = config
                .training_run
                .as_ref()
                .and_then(|r| r.initialized_from.clone());
            let state: RunState = serde_json::from_str(
                &std::fs::read_to_string(dir.join(STATE_FILE)).map_err(io_err(dir))?,
            )
            .map_err(|e| ModelError::Checkpoint(format!("{STATE_FILE}: {e}")))?;
            let mut trainer = new_trainer(weights, config, tokenizer_json, parent)?;
            if let Some(head) = trainer.object_head.as_mut() {
                head.load(&dir.join(OBJECT_HEAD_FILE))?;
            }
            let moments = candle_core::safetensors::load(dir.join(OPTIMIZER_FILE), &Device::Cpu)?;
            trainer.optimizer.load_state(&moments, state.step)?;
            (trainer, state, true)
        }
        (None, Some(dir)) => {
            let (config, mut weights, tokenizer_json) = read_checkpoint(dir)?;
            if !config.trained {
                return Err(ModelError::Checkpoint(format!(
                    "--init {}: the checkpoint is untrained; leave --init out to train from scratch",
                    dir.display()
                )));
            }
            let parent = Some(Box::new(ParentCheckpoint {
                path: dir.display().to_string(),
                name: config.name.clone(),
                training_run: config.training_run.clone(),
            }));
            // The mean frame describes the data, so fine-tuning on other data
            // (another camera, say) computes it anew.
            ensure_pixel_mean(&mut weights, config.architecture.image_size)?;
            let (config, added) = with_added_inputs(config, &mut weights, &opts)?;
            new_state = added;
            let trainer = new_trainer(weights, config, tokenizer_json, parent)?;
            (trainer, fresh_state, false)
        }
        (None, None) => {
            let (config, tokenizer_json) = fresh_config(&InitOptions {
                name: opts.name.clone(),
                preset: opts.preset.clone(),
                action_space: dataset_action_space(&opts.datasets[0])?.1,
                seed: opts.seed,
                storage: DType::F32,
                state_names: vec![],
                keypoints: 0,
            })?;
            let mut weights = seeded_weights(&config.architecture, opts.seed)?;
            ensure_pixel_mean(&mut weights, config.architecture.image_size)?;
            let (config, added) = with_added_inputs(config, &mut weights, &opts)?;
            new_state = added;
            let trainer = new_trainer(weights, config, tokenizer_json, None)?;
            (trainer, fresh_state, false)
        }
    };

    let examples = Examples::load(
        &opts.datasets,
        &trainer.policy,
        opts.include_failed,
        opts.action_delay,
        opts.motion_target,
        |n| {
            if n % 2000 == 0 {
                progress(Progress::Loading { steps: n })
            }
        },
    )?;
    let (train_idx, val_idx) = examples.split(opts.val_fraction, opts.seed);
    if train_idx.is_empty() || val_idx.is_empty() {
        return Err(ModelError::InvalidConfig(format!(
            "the split left {} training and {} validation steps; give more episodes or another --val-fraction",
            train_idx.len(),
            val_idx.len()
        )));
    }
    if !has_pixel_mean {
        trainer.set_fixed(
            PIXEL_MEAN,
            &examples.mean_pixels(&train_idx, &trainer.config.image, &Device::Cpu)?,
        )?;
    }
    if new_state {
        let (mean, std) = examples.state_moments(&train_idx);
        trainer.set_fixed(STATE_MEAN, &Tensor::new(mean, &Device::Cpu)?)?;
        trainer.set_fixed(STATE_STD, &Tensor::new(std, &Device::Cpu)?)?;
    }
    let corrections = correction_mix(&opts, &trainer.policy, train_idx.len())?;
    if let Some(c) = &corrections {
        progress(Progress::Corrections {
            steps: c.examples.all.len(),
            episodes: c.examples.episodes.len(),
        });
    }
    let split = (
        episodes_of(&examples, &train_idx),
        episodes_of(&examples, &val_idx),
    );
    let val_subset = spread(&val_idx, opts.val_steps.max(1));
    progress(Progress::Started {
        total_steps: opts.steps,
        from_step: state.step,
        train: train_idx.len(),
        val: val_idx.len(),
        best_val_action_mse: state.best_val_action_mse,
    });

    let log_path = opts.out.join(LOG_FILE);
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(io_err(&log_path))?;
    let started = Instant::now();
    let elapsed_before = state.elapsed_secs;
    let mut window = (Instant::now(), 0usize);
    let mut interrupted = false;

    let save_last = |trainer: &Trainer, state: &RunState| -> Result<()> {
        let dir = opts.out.join(LAST_DIR);
        let mut config = trainer.trained_config(&examples, corrections.as_ref(), state, split);
        config.training = format!(
            "in training: step {} of {} (`rth-models train --resume` continues it)",
            state.step, opts.steps
        );
        config.trained = state.step > 0;
        replace_dir(&dir, |tmp| {
            write_checkpoint(tmp, &config, &trainer.tokenizer_json, &trainer.weights())?;
            candle_core::safetensors::save(
                &trainer.optimizer.state_tensors(),
                tmp.join(OPTIMIZER_FILE),
            )?;
            if let Some(head) = &trainer.object_head {
                head.save(&tmp.join(OBJECT_HEAD_FILE))?;
            }
            let text = serde_json::to_string_pretty(state).expect("state serializes");
            std::fs::write(tmp.join(STATE_FILE), text).map_err(io_err(tmp))
        })
    };

    while state.step < opts.steps {
        if stop.load(Ordering::SeqCst) {
            interrupted = true;
            break;
        }
        // One generator per step, from the seed and the step: a resumed run
        // draws the same batches and augmentations as an uninterrupted one.
        let mut rng =
            StdRng::seed_from_u64(opts.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ state.step);
        let batch: Vec<usize> = (0..opts.batch_frames)
            .map(|_| train_idx[rng.random_range(0..train_idx.len())])
            .collect();
        let mut parts = vec![BatchPart {
            examples: &examples,
            steps: batch,
            action: true,
            motion: !opts.flat,
        }];
        if let Some(c) = &corrections {
            // Whole steps on average `steps_per_batch`: the rounding is random.
            let whole = c.steps_per_batch.floor();
            let n = whole as usize + usize::from(rng.random_bool(c.steps_per_batch - whole));
            let n_all = c.examples.all.len();
            parts.push(BatchPart {
                examples: &c.examples,
                steps: (0..n).map(|_| rng.random_range(0..n_all)).collect(),
                action: c.queries.action(),
                motion: c.queries.motion(),
            });
        }
        let frames: usize = parts.iter().map(|p| p.steps.len()).sum();
        let losses = trainer.batch_loss(&parts, &mut rng)?;
        let loss = losses.total;
        let total = loss.to_scalar::<f32>()? as f64;
        if !total.is_finite() {
            return Err(ModelError::InvalidConfig(format!(
                "the loss became {total} at step {}; lower --lr",
                state.step
            )));
        }
        let grads = loss.backward()?;
        let norm = trainer.optimizer.grad_norm(&grads)?;
        let lr = learning_rate(
            state.step,
            opts.warmup_steps,
            opts.steps,
            opts.peak_lr,
            opts.final_lr_fraction,
        );
        trainer
            .optimizer
            .step(&grads, lr, clip_scale(norm, opts.max_grad_norm))?;
        state.step += 1;
        window.1 += frames;
        let rate = window.1 as f64 / window.0.elapsed().as_secs_f64().max(1e-9);
        if window.0.elapsed().as_secs() >= 30 {
            window = (Instant::now(), 0);
        }
        state.elapsed_secs = elapsed_before + started.elapsed().as_secs_f64();

        let evaluate = state.step % opts.eval_every == 0 || state.step == opts.steps;
        let val_action_mse = if evaluate {
            Some(trainer.validate(&examples, &val_subset)?)
        } else {
            None
        };
        let line = LogLine {
            step: state.step,
            loss: total,
            action_loss: losses.action,
            motion_loss: losses.motion,
            object_loss: losses.objects,
            lr,
            grad_norm: norm,
            examples_per_sec: rate,
            val_action_mse,
            elapsed_secs: state.elapsed_secs,
        };
        writeln!(
            log,
            "{}",
            serde_json::to_string(&line).expect("log serializes")
        )
        .map_err(io_err(&log_path))?;
        progress(Progress::Step(&line));
        if let Some(mse) = val_action_mse {
            if mse < state.best_val_action_mse {
                state.best_val_action_mse = mse;
                state.best_step = state.step;
                let dir = opts.out.join(BEST_DIR);
                let config = trainer.trained_config(&examples, corrections.as_ref(), &state, split);
                replace_dir(&dir, |tmp| {
                    write_checkpoint(tmp, &config, &trainer.tokenizer_json, &trainer.weights())
                })?;
                progress(Progress::Saved {
                    dir: &dir,
                    best: true,
                });
            }
        }
        if state.step % opts.checkpoint_every == 0 || state.step == opts.steps {
            save_last(&trainer, &state)?;
            progress(Progress::Saved {
                dir: &opts.out.join(LAST_DIR),
                best: false,
            });
        }
    }
    if interrupted {
        save_last(&trainer, &state)?;
        progress(Progress::Saved {
            dir: &opts.out.join(LAST_DIR),
            best: false,
        });
    }
    // The final `best/` records the whole run's length and time.
    let best_dir = opts.out.join(BEST_DIR);
    if best_dir.join(crate::checkpoint::CONFIG_FILE).is_file() && !interrupted {
        let files = CheckpointFiles::read_dir(&best_dir)?;
        let weights = candle_core::safetensors::load_buffer(&files.weights, &Device::Cpu)?;
        let config = trainer.trained_config(&examples, corrections.as_ref(), &state, split);
        write_checkpoint(&best_dir, &config, &trainer.tokenizer_json, &weights)?;
        load_with_kernels(
            &CheckpointFiles::read_dir(&best_dir)?,
            &Device::Cpu,
            Kernels::Fused,
        )?;
    }
    Ok(TrainOutcome {
        best_dir,
        best_step: state.best_step,
        best_val_action_mse: state.best_val_action_mse,
        last_step: state.step,
        interrupted,
    })
}

/// Reads a run's `log.jsonl`.
pub fn read_log(path: &Path) -> Result<Vec<LogLine>> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, l)| {
            serde_json::from_str(l).map_err(|e| ModelError::Dataset {
                path: path.to_path_buf(),
                reason: format!("line {}: {e}", n + 1),
            })
        })
        .collect()
}
