//! The `train` and `eval` subcommands: argument plumbing, the progress bar,
//! Ctrl-C, and the printed tables.

use std::collections::BTreeSet;
use std::io::IsTerminal;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{Context, Result};
use candle_core::Device;
use indicatif::{ProgressBar, ProgressStyle};
use rth_models::config::MotionTarget;
use rth_models::eval::{basic_motions, forced_motions, offline_report, ForcedRow, OfflineReport};
use rth_models::threads::model_thread_pool;
use rth_models::training::corrections::{CorrectionQueries, MotionLabels};
use rth_models::training::examples::{Augmentation, Examples};
use rth_models::training::objects::ObjectHead;
use rth_models::training::{curve::write_curve, read_log, train as run_training};
use rth_models::training::{inherited_motion_target, Progress, TrainOptions, LOG_FILE};
use rth_models::{load_policy_dir_as, Policy};
use serde_json::json;

use super::{EvalArgs, TrainArgs};

pub fn train(args: TrainArgs) -> Result<()> {
    let pool = model_thread_pool(args.threads)?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || {
            if stop.swap(true, Ordering::SeqCst) {
                eprintln!("\nsecond Ctrl-C: exiting without saving");
                std::process::exit(130);
            }
            eprintln!("\nCtrl-C: saving a resumable checkpoint after this step");
        })
        .context("installing the Ctrl-C handler")?;
    }
    let name = match &args.name {
        Some(name) => name.clone(),
        None => default_run_name(&args)?,
    };
    let motion_target = match &args.motion_target {
        Some(text) => MotionTarget::parse(text)?,
        None => inherited_motion_target(&args.out, args.resume, args.init.as_deref())?,
    };
    let correction_labels = match &args.correction_labels {
        Some(text) => MotionLabels::parse(text)?,
        None => MotionLabels::for_target(motion_target),
    };
    let opts = TrainOptions {
        datasets: args.data.clone(),
        out: args.out.clone(),
        name: name.clone(),
        preset: args.preset.clone(),
        flat: args.flat,
        steps: args.steps,
        batch_frames: args.batch,
        peak_lr: args.lr,
        warmup_steps: args.warmup,
        final_lr_fraction: args.final_lr_fraction,
        max_grad_norm: args.max_grad_norm,
        weight_decay: args.weight_decay,
        seed: args.seed,
        val_fraction: args.val_fraction,
        val_steps: args.val_steps,
        eval_every: args.eval_every,
        checkpoint_every: args.checkpoint_every,
        augmentation: Augmentation {
            max_shift: args.max_shift,
            ..if args.no_color_jitter {
                Augmentation::NONE
            } else {
                Augmentation::default()
            }
        },
        include_failed: args.include_failed,
        state: args.state,
        keypoints: args.keypoints,
        action_delay: args.action_delay,
        motion_target,
        motion_jitter: args.motion_jitter,
        object_loss: args.object_loss,
        resume: args.resume,
        init: args.init.clone(),
        corrections: args.corrections.clone(),
        correction_queries: args
            .correction_queries
            .as_deref()
            .map(CorrectionQueries::parse)
            .transpose()?,
        correction_weight: args.correction_weight,
        correction_labels,
        command: std::env::args()
            .map(|a| if a.contains(' ') { format!("'{a}'") } else { a })
            .collect::<Vec<_>>()
            .join(" "),
    };
    let bar = ProgressBar::new(args.steps);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} steps  {msg}  eta {eta}",
        )
        .expect("template parses"),
    );
    // Without a terminal the bar draws nothing, so progress goes out as lines.
    let plain = !std::io::stderr().is_terminal();
    let say = |line: String| {
        if plain {
            eprintln!("{line}");
        } else {
            bar.println(line);
        }
    };
    let mut best = f64::INFINITY;
    let outcome = pool.install(|| {
        run_training(opts, &stop, |p| match p {
            Progress::Loading { steps } => say(format!("loading: {steps} steps")),
            Progress::Corrections { steps, episodes } => say(format!(
                "corrections: {steps} corrected steps of {episodes} successful episodes"
            )),
            Progress::Started {
                total_steps,
                from_step,
                train,
                val,
                best_val_action_mse,
            } => {
                best = best_val_action_mse;
                bar.set_length(total_steps);
                bar.set_position(from_step);
                bar.reset_eta();
                say(format!(
                    "{name}: {train} training steps, {val} validation steps; optimizer steps {from_step}..{total_steps}"
                ));
            }
            Progress::Step(line) => {
                if let Some(mse) = line.val_action_mse {
                    best = best.min(mse);
                    say(format!(
                        "step {}: loss {:.4}, validation action MSE {mse:.5} (best {best:.5})",
                        line.step, line.loss
                    ));
                }
                let status = format!(
                    "loss {:.4} (action {:.4}{}{}) lr {:.1e} {:.1} ex/s",
                    line.loss,
                    line.action_loss,
                    line.motion_loss
                        .map(|m| format!(", motion {m:.4}"))
                        .unwrap_or_default(),
                    line.object_loss
                        .map(|o| format!(
                            ", objects {o:.4} = {:.1} cm rms",
                            100.0 * ObjectHead::rms_metres(o)
                        ))
                        .unwrap_or_default(),
                    line.lr,
                    line.examples_per_sec
                );
                if plain && line.step % 50 == 0 {
                    let left = (bar.length().unwrap_or(line.step) - line.step) as f64
                        / line.examples_per_sec.max(1e-9)
                        * args.batch as f64;
                    eprintln!(
                        "step {}/{}: {status}, eta {:.0} min",
                        line.step,
                        bar.length().unwrap_or(0),
                        left / 60.0
                    );
                }
                bar.set_position(line.step);
                bar.set_message(status);
            }
            Progress::Saved { dir, best: true } => say(format!("  new best -> {}", dir.display())),
            Progress::Saved { .. } => {}
        })
    })?;
    bar.finish();
    let log = args.out.join(LOG_FILE);
    let curve = args.out.join("curve.png");
    write_curve(&read_log(&log)?, &name, &curve)?;
    if outcome.interrupted {
        eprintln!(
            "stopped at step {}; `--resume` with the same arguments continues from {}",
            outcome.last_step,
            args.out.join("last").display()
        );
    }
    eprintln!(
        "best validation action MSE {:.5} at step {} -> {}; curve {}",
        outcome.best_val_action_mse,
        outcome.best_step,
        outcome.best_dir.display(),
        curve.display()
    );
    Ok(())
}

/// Loads any checkpoint directory, its weights in `dtype` (f32, bf16, f16).
/// A checkpoint that does not load ends the command with one line naming
/// what is wrong and exit status 2.
pub fn load(dir: &Path, dtype: &str) -> Result<Policy> {
    let loaded = rth_models::paligemma::parse_dtype(dtype)
        .and_then(|dtype| load_policy_dir_as(dir, dtype, &Device::Cpu));
    match loaded {
        Ok(policy) => Ok(policy),
        Err(e) => {
            eprintln!("rth-models: loading {}: {e}", dir.display());
            std::process::exit(2);
        }
    }
}

/// `rth-models info`: a tabletop `config.json` as it is; for PaliGemma the
/// backend, the architecture after defaults, `rth.json` and the action tokens.
pub fn info_json(dir: &Path, policy: &Policy) -> Result<String> {
    match policy.model {
        rth_models::Backend::Tabletop(_) => {
            let text = std::fs::read_to_string(dir.join("config.json"))?;
            Ok(rth_models::CheckpointConfig::from_json(&text)?.to_json())
        }
        rth_models::Backend::PaliGemma(ref model) => {
            let (_, rth) = rth_models::paligemma::checkpoint::read_configs(dir)?;
            let ids = policy.tokenizer.action_ids();
            let info = json!({
                "backend": policy.backend_info(),
                "architecture": model.config(),
                "rth": rth,
                "action_token_ids": {
                    "bin_0": ids.first(),
                    "bin_last": ids.last(),
                    "count": ids.len(),
                },
                "policy": policy.config,
            });
            Ok(serde_json::to_string_pretty(&info)?)
        }
    }
}

fn spread(n: usize, limit: usize) -> Vec<usize> {
    if n <= limit {
        return (0..n).collect();
    }
    (0..limit).map(|k| k * n / limit).collect()
}

pub fn eval(args: EvalArgs) -> Result<()> {
    let EvalArgs {
        data,
        checkpoint,
        flat_checkpoint,
        max_steps,
        forced_steps,
        json: json_out,
        include_failed,
        action_delay,
        threads,
        dtype,
    } = args;
    let pool = model_thread_pool(threads)?;
    let rth = load(&checkpoint, &dtype)?;
    let trained_delay = rth
        .config
        .training_run
        .as_ref()
        .map_or(0, |r| r.action_delay);
    let action_delay = action_delay.unwrap_or(trained_delay);
    let flat = flat_checkpoint
        .as_deref()
        .map(|dir| load(dir, &dtype))
        .transpose()?;
    let examples = Examples::load(
        &data,
        &rth,
        include_failed,
        action_delay,
        rth.motion_target(),
        |_| {},
    )?;
    let idx = spread(examples.all.len(), max_steps);
    eprintln!(
        "scoring {} of {} held-out steps ({} episodes), action delay {action_delay}",
        idx.len(),
        examples.all.len(),
        examples.episodes.len()
    );
    let (report, forced) = pool.install(|| -> Result<(OfflineReport, Vec<ForcedRow>)> {
        let report = offline_report(&rth, flat.as_ref(), &examples, &idx)?;
        let forced = if forced_steps > 0 {
            let seen: BTreeSet<String> = training_motions(&rth);
            let fidx = spread(examples.all.len(), forced_steps);
            forced_motions(&rth, &examples, &fidx, &basic_motions(&rth), &seen)?
        } else {
            vec![]
        };
        Ok((report, forced))
    })?;
    print_report(&rth, &report, &forced);
    if let Some(path) = json_out.as_deref() {
        let doc = json!({
            "checkpoint": rth.config.name,
            "flat_checkpoint": flat.as_ref().map(|f| f.config.name.clone()),
            "data": data,
            "action_delay": action_delay,
            "offline": report,
            "forced_motions": forced,
            "action_names": rth.actions.space().names(),
        });
        std::fs::write(path, serde_json::to_string_pretty(&doc)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// Motions that occur in the checkpoint's training data, from its record.
fn training_motions(policy: &Policy) -> BTreeSet<String> {
    let Some(run) = &policy.config.training_run else {
        return BTreeSet::new();
    };
    let mut seen = BTreeSet::new();
    for d in &run.datasets {
        if let Ok(ds) = rth_models::Dataset::open(&d.path) {
            if let Ok(summary) = ds.validate() {
                seen.extend(summary.motions.into_keys());
            }
        }
    }
    seen
}

fn print_report(policy: &Policy, report: &OfflineReport, forced: &[ForcedRow]) {
    println!(
        "Offline evaluation on {} held-out steps from {} episodes (normalized action MSE, lower is better)\n",
        report.steps, report.episodes
    );
    println!("| model | motion given to the action query | action MSE |\n|---|---|---:|");
    for row in &report.rows {
        println!("| {} | {} | {:.5} |", row.model, row.motion, row.mse);
    }
    let acc = &report.motion_accuracy;
    println!(
        "\nMotion query (frame t → motion of step {}): exact phrase {:.1} %, leading dimension and sign {:.1} %",
        match acc.target {
            MotionTarget::Next => "t+1",
            MotionTarget::Current => "t",
        },
        100.0 * acc.exact,
        100.0 * acc.dominant
    );
    println!(
        "Its answer changes between consecutive frames on {:.1} % of steps (the labels change on {:.1} %; a query blind to the image never changes)",
        100.0 * acc.changes_between_frames,
        100.0 * acc.label_changes_between_frames
    );
    println!(
        "Exact where the labels change {:.1} %, elsewhere {:.1} %; {:.1} % of wrong answers name the motion one step before the target's (the query lags)",
        100.0 * acc.exact_at_transitions,
        100.0 * acc.exact_within_motions,
        100.0 * acc.wrong_answers_that_lag
    );
    let tasks: Vec<String> = acc
        .by_task
        .iter()
        .map(|(task, t)| format!("{task} {:.1} % of {}", 100.0 * t.exact, t.steps))
        .collect();
    println!("Exact by task: {}", tasks.join("; "));
    if !acc.top_confusions.is_empty() {
        println!("\n| most frequent wrong answers: label | answer | steps |\n|---|---|---:|");
        for c in &acc.top_confusions {
            println!("| {} | {} | {} |", c.label, c.answer, c.steps);
        }
    }
    let first = &report.first_frames;
    println!(
        "On the {} first frames (arm at home, only the objects differ): same directions as the label {:.1} %; {} distinct answers over the tasks against {} distinct labels (a query that cannot locate the objects gives one per task)",
        first.frames,
        100.0 * first.same_directions,
        first.distinct_predicted,
        first.distinct_labeled
    );
    if forced.is_empty() {
        return;
    }
    let names = policy.actions.space().names();
    println!("\nForced motions: mean ± std of each action dimension, and agreement of the action's leading dimension and sign with the motion\n");
    println!(
        "| motion | in training data | {} | agreement |",
        names.join(" | ")
    );
    println!("|---|---|{}---:|", "---:|".repeat(names.len()));
    for row in forced {
        let cells: Vec<String> = row
            .mean
            .iter()
            .zip(&row.std)
            .map(|(m, s)| format!("{m:.3} ± {s:.3}"))
            .collect();
        println!(
            "| {} | {} | {} | {:.0} % |",
            row.motion,
            if row.in_training_data { "yes" } else { "no" },
            cells.join(" | "),
            100.0 * row.agreement
        );
    }
}

/// rth-tabletop, rth-metaworld-mt10 or rth-mobile after the data's action
/// space, with -flat for the baseline. A run that starts from a checkpoint
/// trains that checkpoint's space, so its data name it just the same; data of
/// a space rth does not know (which only `--init` can train) give rth-policy.
fn default_run_name(args: &TrainArgs) -> Result<String> {
    let space = rth_models::training::dataset_action_space(&args.data[0]).map(|(name, _)| name);
    let base = match space {
        Ok("metaworld") => "rth-metaworld-mt10".to_string(),
        Ok(other) => format!("rth-{other}"),
        Err(rth_models::ModelError::Dataset { .. }) => "rth-policy".to_string(),
        Err(e) => return Err(e.into()),
    };
    Ok(if args.flat { base + "-flat" } else { base })
}
