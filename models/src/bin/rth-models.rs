//! `rth-models`: create, inspect and query checkpoints; label actions; parse motions.

use std::io::BufRead;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use clap::{Parser, Subcommand};
use rth_models::threads::{default_threads, model_thread_pool};
use rth_models::{
    init_checkpoint, load_policy_dir, ActionSpace, Dataset, Frame, InitOptions, LanguageMotion,
    StepInput, StepMode,
};
use serde_json::json;

#[path = "rth-models/commands.rs"]
mod commands;

#[derive(Parser)]
#[command(
    name = "rth-models",
    about = "RT-H policy checkpoints, labeler and offline queries"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a randomly initialized (untrained) checkpoint directory.
    Init {
        #[arg(long)]
        out: PathBuf,
        /// Architecture preset: tiny, tiny-p8 (8 px patches), tiny-stem / tiny-stem2
        /// (a patch-wise stem of 4 / 2 px cells) or small.
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// Action space: tabletop (8 dims), mobile (10 dims) or metaworld (5 dims).
        #[arg(long, default_value = "tabletop")]
        action_space: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Checkpoint name (default: rth-PRESET-untrained, rth-PRESET-SPACE-untrained for a
        /// space other than tabletop, with -seedSEED for a seed other than 0).
        #[arg(long)]
        name: Option<String>,
        /// Weight storage type: f32 or f16 (weights load as f32 either way).
        #[arg(long, default_value = "f16")]
        dtype: String,
        /// Names of the robot state values the model reads beside each frame,
        /// comma-separated (e.g. hand_x,hand_y,hand_z,hand_yaw,gripper).
        #[arg(long, value_delimiter = ',')]
        state_names: Vec<String>,
        /// Spatial-softmax keypoints over the frame (0: none).
        #[arg(long, default_value_t = 0)]
        keypoints: usize,
    },
    /// Print a checkpoint's config: a tabletop config.json as it is; for
    /// PaliGemma the backend, its architecture, rth.json and the action tokens.
    Info {
        #[arg(long, env = "RTH_CHECKPOINT", default_value = rth_models::DEFAULT_CHECKPOINT_DIR)]
        checkpoint: PathBuf,
        /// Print instead every motion phrase the motion query may emit, one a line.
        #[arg(long)]
        motions: bool,
        /// Weight dtype for PaliGemma checkpoints: f32, bf16 or f16.
        #[arg(long, env = "RTH_DTYPE", default_value = "f32")]
        dtype: String,
    },
    /// Label action vectors: one JSON array per stdin line → one JSON line with the motion.
    Label {
        #[arg(long, env = "RTH_CHECKPOINT", default_value = rth_models::DEFAULT_CHECKPOINT_DIR)]
        checkpoint: PathBuf,
    },
    /// Check an rth-dataset/1 directory (from `rth-collect`) and print its summary as JSON.
    Dataset {
        dir: PathBuf,
        /// Also print the first N steps (motion, action, state, image size).
        #[arg(long, default_value_t = 0)]
        show: usize,
    },
    /// Summarize a correction recording of `rth-server --corrections` as JSON:
    /// steered steps by kind, episodes and their reported outcomes, and the
    /// steps training would use.
    Corrections { recording: PathBuf },
    /// Train a checkpoint on rth-dataset/1 directories: both RT-H queries, or
    /// the flat RT-2 baseline with --flat. Writes OUT/best (ship this), OUT/last,
    /// OUT/log.jsonl and OUT/curve.png; Ctrl-C stops with a resumable OUT/last.
    Train(Box<TrainArgs>),
    /// Offline evaluation on held-out datasets: action MSE by motion source,
    /// motion accuracy, and the forced-motion (contextuality) table.
    Eval(EvalArgs),
    /// Draw a run's learning curve (OUT/log.jsonl) as a PNG.
    Curve {
        log: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "rth")]
        title: String,
    },
    /// Parse a motion phrase into the dimensions and signs it names.
    Parse { phrase: String },
    /// Run one step on an image: motion query then action query (sync), or flat.
    Query {
        #[arg(long, env = "RTH_CHECKPOINT", default_value = rth_models::DEFAULT_CHECKPOINT_DIR)]
        checkpoint: PathBuf,
        #[arg(long)]
        image: PathBuf,
        #[arg(long)]
        task: String,
        /// Use this motion instead of predicting one (a correction).
        #[arg(long)]
        motion: Option<String>,
        /// The robot state the frame was seen in, comma-separated (for a
        /// checkpoint that reads one; its config lists `state_names`).
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        state: Vec<f32>,
        /// Also list the top-k motions by beam search.
        #[arg(long, default_value_t = 0)]
        top_k: usize,
        /// The flat RT-2 action query only (for flat checkpoints); ignores --motion.
        #[arg(long)]
        flat: bool,
        #[arg(long, env = "RTH_MODEL_THREADS", default_value_t = default_threads())]
        threads: usize,
        /// Weight dtype for PaliGemma checkpoints: f32, bf16 or f16.
        #[arg(long, env = "RTH_DTYPE", default_value = "f32")]
        dtype: String,
    },
}

#[derive(clap::Args)]
struct EvalArgs {
    /// Held-out rth-dataset/1 directories (seeds disjoint from training).
    #[arg(long = "data", required = true)]
    data: Vec<PathBuf>,
    /// The RT-H checkpoint.
    #[arg(long, env = "RTH_CHECKPOINT", default_value = rth_models::DEFAULT_CHECKPOINT_DIR)]
    checkpoint: PathBuf,
    /// The flat baseline trained on the same data.
    #[arg(long)]
    flat_checkpoint: Option<PathBuf>,
    /// Score at most this many steps, spread over the episodes.
    #[arg(long, default_value_t = 2000)]
    max_steps: usize,
    /// Steps each forced motion is tried on (0 skips the table).
    #[arg(long, default_value_t = 200)]
    forced_steps: usize,
    /// Also write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Also score failed episodes' steps.
    #[arg(long)]
    include_failed: bool,
    /// Score each frame against the action this many steps later (default:
    /// the RT-H checkpoint's training `action_delay`, 0 if it has none).
    #[arg(long)]
    action_delay: Option<usize>,
    #[arg(long, env = "RTH_MODEL_THREADS", default_value_t = default_threads())]
    threads: usize,
    /// Weight dtype for PaliGemma checkpoints: f32, bf16 or f16.
    #[arg(long, env = "RTH_DTYPE", default_value = "f32")]
    dtype: String,
}

#[derive(clap::Args)]
struct TrainArgs {
    /// rth-dataset/1 directories from `rth-collect` (repeatable).
    #[arg(long = "data", required = true)]
    data: Vec<PathBuf>,
    /// Run directory.
    #[arg(long)]
    out: PathBuf,
    /// Train the flat RT-2 baseline (action query from the task alone).
    #[arg(long)]
    flat: bool,
    /// Name written into the checkpoint (default after the data's action space:
    /// rth-tabletop or rth-metaworld-mt10, with -flat for --flat).
    #[arg(long)]
    name: Option<String>,
    /// Architecture preset of a run from scratch: tiny, tiny-p8 (8 px patches),
    /// tiny-stem / tiny-stem2 (a patch-wise stem of 4 / 2 px cells) or small.
    #[arg(long, default_value = "tiny")]
    preset: String,
    #[arg(long, default_value_t = 6000)]
    steps: u64,
    /// Frames per optimizer step (each trains both queries for RT-H).
    #[arg(long, default_value_t = 32)]
    batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[arg(long, default_value_t = 300)]
    warmup: u64,
    #[arg(long, default_value_t = 0.05)]
    final_lr_fraction: f64,
    #[arg(long, default_value_t = 1.0)]
    max_grad_norm: f64,
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Share of each task's episodes held out for validation.
    #[arg(long, default_value_t = 0.05)]
    val_fraction: f64,
    /// Validation steps scored at each evaluation.
    #[arg(long, default_value_t = 300)]
    val_steps: usize,
    #[arg(long, default_value_t = 250)]
    eval_every: u64,
    #[arg(long, default_value_t = 250)]
    checkpoint_every: u64,
    /// Largest random image shift in pixels (0 turns shifting off).
    #[arg(long, default_value_t = 3)]
    max_shift: i32,
    /// Turn colour jitter off.
    #[arg(long)]
    no_color_jitter: bool,
    /// Also train on failed episodes (only sensible for tiny test datasets).
    #[arg(long)]
    include_failed: bool,
    /// Give the model the robot state (the datasets' `state_names`) as an
    /// input beside the frame; with --init, adds it to a pixels-only checkpoint.
    #[arg(long)]
    state: bool,
    /// Add this many spatial-softmax keypoints over the image patches (a
    /// token of where things are); 0 keeps the checkpoint's.
    #[arg(long, default_value_t = 0)]
    keypoints: usize,
    /// Pair each frame with the action (and motion) this many steps later:
    /// 1 trains for a robot that sends its next frame while the current
    /// action executes (`rth-run`'s default), whose answers are applied one
    /// control period after their frame. Recorded in the checkpoint.
    #[arg(long, default_value_t = 0)]
    action_delay: usize,
    /// The motion query's target for a frame: next (the next step's motion,
    /// for asynchronous querying) or current (the frame's own step's, for
    /// synchronous querying: the server's default mode for it is sync).
    /// Recorded in the checkpoint. Default: that of the --init checkpoint or
    /// the resumed run, else next.
    #[arg(long)]
    motion_target: Option<String>,
    /// Share of demonstration steps whose action query is conditioned on the
    /// previous step's labeled motion (what a lagging motion query gives), so
    /// it learns to act on the frame when the motion is stale. Recorded in
    /// the checkpoint.
    #[arg(long, default_value_t = 0.0)]
    motion_jitter: f64,
    /// Weight of an auxiliary loss that regresses where the objects are (the
    /// datasets' `objects` column) from the keypoints, teaching them to find
    /// the objects; 0 leaves it out. Needs keypoints; training only (the
    /// served checkpoint does not change shape). Recorded in the checkpoint.
    #[arg(long, default_value_t = 0.0)]
    object_loss: f64,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Fine-tune: start from this trained checkpoint's weights and mean frame
    /// (fresh optimizer and schedule); its record goes into the new config.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Also learn from this correction recording of `rth-server` (repeatable):
    /// the steered steps of episodes reported successful, served by the
    /// --init checkpoint. RT-H learns from language corrections
    /// (RT-H-Intervene), flat from teleoperated steps (flat-IWR).
    #[arg(long)]
    corrections: Vec<PathBuf>,
    /// Which queries learn from the corrected steps: motion (RT-H-Intervene,
    /// the default for RT-H), motion,action (RT-H-InterveneAction), or action
    /// (flat-IWR, the default and only choice for --flat).
    #[arg(long)]
    correction_queries: Option<String>,
    /// How many times as often a corrected step is drawn as a demonstration
    /// step (the paper's appendix: 50).
    #[arg(long, default_value_t = rth_models::training::DEFAULT_CORRECTION_WEIGHT)]
    correction_weight: f64,
    /// The motion query's label for a corrected frame: next (the next step's
    /// correction when it was corrected too, as asynchronous querying uses the
    /// motion one step later) or steered (the frame's own correction).
    /// Default: the one that matches the motion target (next for next,
    /// steered for current).
    #[arg(long)]
    correction_labels: Option<String>,
    #[arg(long, env = "RTH_MODEL_THREADS", default_value_t = default_threads())]
    threads: usize,
}

fn main() -> Result<()> {
    // SAFETY: restores SIGPIPE's default (Rust starts with it ignored), so `rth-models … | head`
    // ends quietly as other Unix tools do instead of panicking in println!.
    #[cfg(unix)]
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = Cli::parse();
    match cli.command {
        Command::Train(args) => commands::train(*args)?,
        Command::Eval(args) => commands::eval(args)?,
        Command::Curve { log, out, title } => {
            let lines = rth_models::training::read_log(&log)?;
            rth_models::training::curve::write_curve(&lines, &title, &out)?;
            eprintln!("wrote {}", out.display());
        }
        Command::Init {
            out,
            preset,
            action_space,
            seed,
            name,
            state_names,
            keypoints,
            dtype,
        } => {
            let space_name = action_space;
            let Some(action_space) = ActionSpace::known(&space_name) else {
                bail!(
                    "unknown action space {space_name:?}; use one of {}",
                    ActionSpace::KNOWN.join(", ")
                );
            };
            let storage = match dtype.as_str() {
                "f32" => DType::F32,
                "f16" => DType::F16,
                other => bail!("unknown dtype {other:?}; use f32 or f16"),
            };
            let name = name.unwrap_or_else(|| {
                let space = match space_name.as_str() {
                    "tabletop" => String::new(),
                    other => format!("-{other}"),
                };
                match seed {
                    0 => format!("rth-{preset}{space}-untrained"),
                    _ => format!("rth-{preset}{space}-untrained-seed{seed}"),
                }
            });
            let cfg = init_checkpoint(
                &out,
                &InitOptions {
                    name,
                    preset,
                    action_space,
                    seed,
                    storage,
                    state_names,
                    keypoints,
                },
            )?;
            eprintln!(
                "wrote UNTRAINED checkpoint {} to {} (vocab {}, width {})",
                cfg.name,
                out.display(),
                cfg.architecture.vocab_size,
                cfg.architecture.width
            );
        }
        Command::Info {
            checkpoint,
            motions,
            dtype,
        } => {
            let policy = commands::load(&checkpoint, &dtype)?;
            if motions {
                for phrase in policy.labeler.all_phrases() {
                    println!("{phrase}");
                }
            } else {
                println!("{}", commands::info_json(&checkpoint, &policy)?);
            }
        }
        Command::Label { checkpoint } => {
            let policy = load_policy_dir(&checkpoint, &Device::Cpu)
                .with_context(|| format!("loading {}", checkpoint.display()))?;
            for (n, line) in std::io::stdin().lock().lines().enumerate() {
                let line = line?;
                if line.trim().is_empty() {
                    continue;
                }
                let action: Vec<f32> = serde_json::from_str(&line)
                    .with_context(|| format!("line {}: expected a JSON array of numbers", n + 1))?;
                let motion = policy
                    .labeler
                    .label(&action)
                    .with_context(|| format!("line {}", n + 1))?;
                println!("{}", json!({"motion": motion.to_string()}));
            }
        }
        Command::Corrections { recording } => {
            if !recording.is_file() {
                anyhow::bail!("{}: no such correction recording", recording.display());
            }
            let log = rth_models::corrections::read_corrections(&recording)?;
            println!("{}", serde_json::to_string_pretty(&log.summary())?);
        }
        Command::Dataset { dir, show } => {
            let dataset = Dataset::open(&dir)?;
            let summary = dataset.validate()?;
            let mut steps = Vec::new();
            for step in dataset.steps().take(show) {
                let step = step?;
                let image = step.decode_image()?;
                let mut shown = json!({
                    "episode_index": step.episode_index,
                    "frame_index": step.frame_index,
                    "task": step.task,
                    "motion": step.motion,
                    "action": step.action,
                    "state": step.state,
                    "done": step.done,
                    "image": [image.width(), image.height()],
                });
                if !step.objects.is_empty() {
                    shown["objects"] = json!(step.objects);
                }
                steps.push(shown);
            }
            let out = json!({
                "format": dataset.info.format,
                "labeler": dataset.info.labeler,
                "summary": summary,
                "steps": steps,
            });
            println!("{}", serde_json::to_string_pretty(&out)?);
            eprintln!(
                "valid: {} episodes ({} successful), {} frames, {} tasks",
                summary.episodes,
                summary.successful_episodes,
                summary.frames,
                summary.tasks.len()
            );
        }
        Command::Parse { phrase } => {
            let motion = LanguageMotion::parse(&phrase)?;
            let parts: Vec<_> = motion
                .components
                .iter()
                .map(|c| json!({"dim": c.dim.name(), "sign": if c.positive { 1 } else { -1 }}))
                .collect();
            println!(
                "{}",
                json!({"motion": motion.to_string(), "components": parts})
            );
        }
        Command::Query {
            checkpoint,
            image,
            task,
            motion,
            state,
            top_k,
            flat,
            threads,
            dtype,
        } => {
            let pool = model_thread_pool(threads)?;
            let policy = commands::load(&checkpoint, &dtype)?;
            let bytes =
                std::fs::read(&image).with_context(|| format!("reading {}", image.display()))?;
            let out = pool.install(|| -> Result<serde_json::Value> {
                let states: Vec<Vec<f32>> = if state.is_empty() {
                    vec![]
                } else {
                    vec![state]
                };
                let images = policy.encode_frames(&[Frame::Encoded(&bytes)], &states)?;
                let input = StepInput {
                    image: &images[0],
                    task: &task,
                    previous_motion: motion.as_deref(),
                };
                let mode = if flat {
                    StepMode::Flat
                } else if motion.is_some() {
                    StepMode::Async
                } else {
                    StepMode::Sync
                };
                let step = policy.step(&[input], mode)?.remove(0);
                let names = policy.actions.space().names();
                let action: serde_json::Map<_, _> = names
                    .iter()
                    .zip(&step.action)
                    .map(|(n, v)| (n.to_string(), json!(v)))
                    .collect();
                let mut out = json!({
                    "checkpoint": policy.config.name,
                    "trained": policy.config.trained,
                    "motion_used": step.motion_used,
                    "predicted_motion": step.predicted_motion,
                    "action": action,
                    "action_tokens": step.bins,
                });
                if top_k > 0 {
                    let ranked = policy.top_motions(&images[0], &task, top_k.max(4), top_k)?;
                    out["top_motions"] = ranked
                        .iter()
                        .map(|r| json!({"motion": r.motion, "log_prob": r.log_prob}))
                        .collect();
                }
                Ok(out)
            })?;
            println!("{}", serde_json::to_string_pretty(&out)?);
        }
    }
    Ok(())
}
