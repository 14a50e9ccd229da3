//! The model is trainable: with differentiable kernels, one optimizer step on
//! a tiny batch gives every parameter a non-zero gradient and changes it.

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use rth_models::nn::Kernels;
use rth_models::tabletop::model::PrefillItem;
use rth_models::vocab::{build_tokenizer_json, PolicyTokenizer};
use rth_models::{ArchConfig, RthModel};

/// A small model with differentiable kernels whose weights live in the returned map.
fn small_trainable_model(max_prompt_len: usize) -> (PolicyTokenizer, ArchConfig, VarMap, RthModel) {
    small_trainable_model_with(max_prompt_len, |_| {})
}

/// [`small_trainable_model`] with `change` applied to its architecture.
fn small_trainable_model_with(
    max_prompt_len: usize,
    change: impl FnOnce(&mut ArchConfig),
) -> (PolicyTokenizer, ArchConfig, VarMap, RthModel) {
    let tokenizer = PolicyTokenizer::from_bytes(build_tokenizer_json(256).as_bytes(), 256).unwrap();
    let mut cfg = ArchConfig {
        max_prompt_len,
        max_decode_len: 4,
        ..ArchConfig::micro(tokenizer.vocab_size())
    };
    change(&mut cfg);
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = RthModel::new(&cfg, vb, Kernels::Differentiable).unwrap();
    (tokenizer, cfg, varmap, model)
}

/// Teacher-forced logits of `inputs` for each frame of `pixels` with its prompt.
fn teacher_forced(
    model: &RthModel,
    pixels: &Tensor,
    prompts: &[&[u32]],
    inputs: &Tensor,
) -> Tensor {
    let images = model.encode_images(pixels, None).unwrap();
    let items: Vec<PrefillItem> = images
        .iter()
        .zip(prompts)
        .map(|(image, prompt)| PrefillItem { image, prompt })
        .collect();
    let queries: Vec<Arc<_>> = model
        .prefill(&items)
        .unwrap()
        .into_iter()
        .map(Arc::new)
        .collect();
    let refs: Vec<&_> = queries.iter().map(|q| q.as_ref()).collect();
    model.decode_teacher_forced(&refs, inputs).unwrap()
}

#[test]
fn one_optimizer_step_gives_every_parameter_a_gradient() {
    every_parameter_learns_in_one_step(|_| {});
}

#[test]
fn one_optimizer_step_gives_the_patch_stem_a_gradient() {
    every_parameter_learns_in_one_step(|cfg| {
        (cfg.stem_cell, cfg.stem_channels) = (3, 8);
    });
}

fn every_parameter_learns_in_one_step(change: impl FnOnce(&mut ArchConfig)) {
    let dev = Device::Cpu;
    let (tokenizer, cfg, varmap, model) = small_trainable_model_with(8, change);

    let pixels = Tensor::randn(0f32, 1.0, (2, 3, 24, 24), &dev).unwrap();
    // Prompts fill every prompt position so each positional row is used.
    let prompts = [
        tokenizer
            .encode("pick the red cube in the bowl now")
            .unwrap(),
        tokenizer
            .encode("push the blue cube left and then up")
            .unwrap(),
    ];
    let prompts: Vec<&[u32]> = prompts.iter().map(|p| &p[..8]).collect();
    let a = tokenizer.action_id(0);
    let inputs = Tensor::new(
        &[
            [tokenizer.bos, a + 3, a + 9, a + 200],
            [tokenizer.bos, a + 1, a + 2, a + 3],
        ],
        &dev,
    )
    .unwrap();
    let targets = Tensor::new(
        &[
            [a + 3, a + 9, a + 200, tokenizer.eos],
            [a + 1, a + 2, a + 3, tokenizer.eos],
        ],
        &dev,
    )
    .unwrap();
    let logits = teacher_forced(&model, &pixels, &prompts, &inputs);
    let loss = candle_nn::loss::cross_entropy(
        &logits.reshape(((), cfg.vocab_size)).unwrap(),
        &targets.flatten_all().unwrap(),
    )
    .unwrap();
    let grads = loss.backward().unwrap();
    let vars = varmap.data().lock().unwrap();
    assert!(vars.len() > 20, "{} parameters", vars.len());
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    let stem = names.iter().any(|n| n.starts_with("vit.stem"));
    assert_eq!(stem, cfg.stem_cell > 0, "{names:?}");
    for name in &names {
        let g = grads
            .get(vars[*name].as_tensor())
            .unwrap_or_else(|| panic!("{name} has no gradient"));
        let norm = g
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(norm > 0.0, "{name} has a zero gradient");
    }
    let before: Vec<Tensor> = names
        .iter()
        .map(|n| vars[*n].as_tensor().copy().unwrap())
        .collect();
    let mut opt = candle_nn::AdamW::new_lr(vars.values().cloned().collect(), 1e-3).unwrap();
    opt.step(&grads).unwrap();
    for (name, old) in names.iter().zip(before) {
        let moved = rth_models::nn::max_abs_diff(vars[*name].as_tensor(), &old).unwrap();
        assert!(moved > 0.0, "{name} did not change");
    }
    // The loss is a proper mean cross-entropy over the vocabulary.
    let l = loss.to_scalar::<f32>().unwrap();
    assert!(l.is_finite() && l > 0.0);
}

mod runs {
    //! `rth_models::training::train` on the committed dataset fixture.

    use std::path::{Path, PathBuf};
    use std::sync::atomic::{AtomicBool, Ordering};

    use candle_core::Device;
    use rth_models::config::MotionTarget;
    use rth_models::nn::max_abs_diff;
    use rth_models::tabletop::model::{PIXEL_MEAN, STATE_MEAN, STATE_STD};
    use rth_models::training::corrections::MotionLabels;
    use rth_models::training::examples::{Augmentation, Examples};
    use rth_models::training::{
        inherited_motion_target, read_log, train, Progress, TrainOptions, BEST_DIR, LAST_DIR,
        LOG_FILE,
    };
    use rth_models::{load_policy_dir, Frame, StepInput, StepMode};

    fn fixture() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dataset-tiny")
    }

    /// One sync step of `policy` on a PNG frame, for "pick the red cube".
    fn sync_step(policy: &rth_models::Policy, png: &[u8]) -> rth_models::policy::StepOutput {
        let images = policy.encode_frames(&[Frame::Encoded(png)], &[]).unwrap();
        let input = StepInput {
            image: &images[0],
            task: "pick the red cube",
            previous_motion: None,
        };
        policy.step(&[input], StepMode::Sync).unwrap().remove(0)
    }

    fn options(out: &Path, steps: u64, flat: bool) -> TrainOptions {
        TrainOptions {
            datasets: vec![fixture()],
            out: out.to_path_buf(),
            name: "test-run".into(),
            preset: "tiny".into(),
            flat,
            steps,
            batch_frames: 4,
            peak_lr: 1e-3,
            warmup_steps: 2,
            final_lr_fraction: 0.1,
            max_grad_norm: 1.0,
            weight_decay: 0.01,
            seed: 7,
            val_fraction: 0.5,
            val_steps: 3,
            eval_every: 4,
            checkpoint_every: 4,
            augmentation: Augmentation::default(),
            // The fixture's two episodes are cut short, so neither succeeded.
            include_failed: true,
            state: false,
            keypoints: 0,
            action_delay: 0,
            motion_target: MotionTarget::Next,
            motion_jitter: 0.0,
            object_loss: 0.0,
            resume: false,
            init: None,
            corrections: vec![],
            correction_queries: None,
            correction_weight: rth_models::training::DEFAULT_CORRECTION_WEIGHT,
            correction_labels: MotionLabels::NextStep,
            command: "test".into(),
        }
    }

    #[test]
    fn a_run_can_start_from_a_trained_checkpoint_and_records_it() {
        let parent = tempfile::tempdir().unwrap();
        train(
            options(parent.path(), 4, false),
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();
        let parent_best = parent.path().join(BEST_DIR);
        let child = tempfile::tempdir().unwrap();
        train(
            TrainOptions {
                init: Some(parent_best.clone()),
                ..options(child.path(), 4, false)
            },
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();
        let log = read_log(&child.path().join(LOG_FILE)).unwrap();
        let first_parent = read_log(&parent.path().join(LOG_FILE)).unwrap()[0].loss;
        assert!(
            log[0].loss < first_parent,
            "fine-tuning starts from the trained weights: {} vs {first_parent}",
            log[0].loss
        );
        let child_policy = load_policy_dir(&child.path().join(BEST_DIR), &Device::Cpu).unwrap();
        assert!(
            child_policy
                .config
                .training
                .contains("fine-tuned from test-run"),
            "{}",
            child_policy.config.training
        );
        let run = child_policy.config.training_run.unwrap();
        let from = run.initialized_from.expect("the parent is recorded");
        assert_eq!(from.path, parent_best.display().to_string());
        assert_eq!(from.training_run.unwrap().steps, 4);

        // The mean frame belongs to the data: a fine-tune computes it from its own.
        let weights_file = parent_best.join("model.safetensors");
        let mut weights = candle_core::safetensors::load(&weights_file, &Device::Cpu).unwrap();
        let data_mean = weights[PIXEL_MEAN].clone();
        weights.insert(PIXEL_MEAN.into(), data_mean.zeros_like().unwrap());
        candle_core::safetensors::save(&weights, &weights_file).unwrap();
        let again = tempfile::tempdir().unwrap();
        train(
            TrainOptions {
                init: Some(parent_best.clone()),
                ..options(again.path(), 1, false)
            },
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();
        let child_weights = candle_core::safetensors::load(
            again.path().join(LAST_DIR).join("model.safetensors"),
            &Device::Cpu,
        )
        .unwrap();
        let diff = max_abs_diff(&child_weights[PIXEL_MEAN], &data_mean).unwrap();
        assert!(
            diff < 1e-6,
            "the fine-tune's mean frame is its data's, off by {diff}"
        );

        let untrained =
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("checkpoints/rth-tiny-untrained");
        let err = train(
            TrainOptions {
                init: Some(untrained),
                ..options(tempfile::tempdir().unwrap().path(), 4, false)
            },
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("untrained"), "{err}");
    }

    fn mean(xs: &[f64]) -> f64 {
        xs.iter().sum::<f64>() / xs.len() as f64
    }

    #[test]
    fn training_lowers_the_loss_and_writes_a_checkpoint_that_serves() {
        let out = tempfile::tempdir().unwrap();
        let outcome = train(
            options(out.path(), 24, false),
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();
        assert_eq!(outcome.last_step, 24);
        assert!(!outcome.interrupted);
        let log = read_log(&out.path().join(LOG_FILE)).unwrap();
        assert_eq!(log.len(), 24);
        assert!(
            log.iter().all(|l| l.motion_loss.is_some()),
            "RT-H trains both queries"
        );
        let losses: Vec<f64> = log.iter().map(|l| l.loss).collect();
        let (first, last) = (mean(&losses[..4]), mean(&losses[20..]));
        assert!(last < 0.5 * first, "loss went from {first} to {last}");
        assert!(log.iter().filter(|l| l.val_action_mse.is_some()).count() >= 6);

        let policy = load_policy_dir(&out.path().join(BEST_DIR), &Device::Cpu).unwrap();
        assert!(policy.config.trained);
        let run = policy.config.training_run.as_ref().unwrap();
        assert_eq!(
            (run.objective.as_str(), run.steps, run.seed),
            ("rt-h", 24, 7)
        );
        assert_eq!(run.best_step, outcome.best_step);
        let png = std::fs::read(
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tabletop.png"),
        )
        .unwrap();
        assert_eq!(sync_step(&policy, &png).action.len(), 8);
    }

    #[test]
    fn a_run_from_scratch_takes_its_action_space_from_the_data() {
        let data =
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/metaworld-dataset-tiny");
        let out = tempfile::tempdir().unwrap();
        let opts = TrainOptions {
            datasets: vec![data.clone()],
            ..options(out.path(), 24, false)
        };
        train(opts, &AtomicBool::new(false), |_| {}).unwrap();
        let log = read_log(&out.path().join(LOG_FILE)).unwrap();
        let losses: Vec<f64> = log.iter().map(|l| l.loss).collect();
        let (first, last) = (mean(&losses[..4]), mean(&losses[20..]));
        assert!(last < 0.5 * first, "loss went from {first} to {last}");

        let policy = load_policy_dir(&out.path().join(BEST_DIR), &Device::Cpu).unwrap();
        assert_eq!(
            policy.config.action_space,
            rth_models::ActionSpace::metaworld()
        );
        let frame = rth_models::Dataset::open(&data)
            .unwrap()
            .steps()
            .next()
            .unwrap()
            .unwrap()
            .image_png;
        assert_eq!(sync_step(&policy, &frame).action.len(), 5);
    }

    #[test]
    fn flat_training_has_no_motion_query() {
        let out = tempfile::tempdir().unwrap();
        train(
            TrainOptions {
                action_delay: 1,
                ..options(out.path(), 4, true)
            },
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();
        let log = read_log(&out.path().join(LOG_FILE)).unwrap();
        assert!(log.iter().all(|l| l.motion_loss.is_none()));
        let policy = load_policy_dir(&out.path().join(BEST_DIR), &Device::Cpu).unwrap();
        let run = policy.config.training_run.unwrap();
        assert_eq!((run.objective.as_str(), run.action_delay), ("flat", 1));
    }

    fn untrained_policy() -> rth_models::Policy {
        load_policy_dir(
            Path::new(rth_models::UNTRAINED_CHECKPOINT_DIR),
            &Device::Cpu,
        )
        .unwrap()
    }

    #[test]
    fn an_action_delay_pairs_each_frame_with_a_later_steps_targets() {
        let policy = untrained_policy();
        let load = |delay| {
            Examples::load(
                &[fixture()],
                &policy,
                true,
                delay,
                MotionTarget::Next,
                |_| {},
            )
            .unwrap()
        };
        let (plain, delayed) = (load(0), load(1));
        assert_eq!(plain.all.len(), delayed.all.len());
        for (episode, delayed_episode) in plain.episodes.iter().zip(&delayed.episodes) {
            let last = episode.steps.len() - 1;
            let step = |k: usize| &plain.all[episode.steps[k.min(last)]];
            for k in 0..=last {
                let (now, next, after) = (step(k), step(k + 1), step(k + 2));
                let d = &delayed.all[delayed_episode.steps[k]];
                assert_eq!(
                    (d.frame_index, &d.pixels, &d.state),
                    (now.frame_index, &now.pixels, &now.state),
                    "the frame and state stay"
                );
                assert_eq!(
                    (&d.action, &d.action_tokens, &d.motion, &d.action_prompt),
                    (
                        &next.action,
                        &next.action_tokens,
                        &next.motion,
                        &next.action_prompt
                    ),
                    "step {k}: the action query learns the next step's action"
                );
                assert_eq!(
                    d.motion_query_target, after.motion,
                    "step {k}: motion query target"
                );
            }
        }
        assert!(
            plain
                .all
                .iter()
                .zip(&delayed.all)
                .any(|(a, b)| a.action != b.action),
            "the fixture's steps have different actions, so the test can fail"
        );
    }

    #[test]
    fn the_motion_target_and_the_lagged_prompt_follow_the_episode() {
        let policy = untrained_policy();
        let load = |target| Examples::load(&[fixture()], &policy, true, 0, target, |_| {}).unwrap();
        let (next, current) = (load(MotionTarget::Next), load(MotionTarget::Current));
        let mut transitions = 0;
        for episode in &next.episodes {
            let last = episode.steps.len() - 1;
            for k in 0..=last {
                let i = episode.steps[k];
                let later = &next.all[episode.steps[(k + 1).min(last)]];
                let earlier = &next.all[episode.steps[k.saturating_sub(1)]];
                assert_eq!(next.all[i].motion_query_target, later.motion, "step {k}");
                assert_eq!(current.all[i].motion_query_target, current.all[i].motion);
                assert_eq!(next.all[i].lagged_action_prompt, earlier.action_prompt);
                transitions += usize::from(later.motion != next.all[i].motion);
            }
        }
        assert!(
            transitions > 0,
            "the fixture's motions change, so the test can fail"
        );
    }

    #[test]
    fn motion_target_and_jitter_are_recorded_and_need_the_motion_query() {
        let out = tempfile::tempdir().unwrap();
        train(
            TrainOptions {
                motion_target: MotionTarget::Current,
                motion_jitter: 0.5,
                ..options(out.path(), 4, false)
            },
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();
        let policy = load_policy_dir(&out.path().join(BEST_DIR), &Device::Cpu).unwrap();
        assert_eq!(policy.motion_target(), MotionTarget::Current);
        let run = policy.config.training_run.unwrap();
        assert_eq!(
            (run.motion_target, run.motion_jitter),
            (MotionTarget::Current, 0.5)
        );
        // A fine-tune from it, or its resumption, keeps the target unless told otherwise.
        let best = out.path().join(BEST_DIR);
        let elsewhere = tempfile::tempdir().unwrap();
        assert_eq!(
            inherited_motion_target(elsewhere.path(), false, Some(&best)).unwrap(),
            MotionTarget::Current
        );
        assert_eq!(
            inherited_motion_target(out.path(), true, None).unwrap(),
            MotionTarget::Current
        );
        assert_eq!(
            inherited_motion_target(elsewhere.path(), false, None).unwrap(),
            MotionTarget::Next
        );
        assert_eq!(
            MotionLabels::for_target(MotionTarget::Current),
            MotionLabels::Steered
        );
        assert_eq!(
            MotionLabels::for_target(MotionTarget::Next),
            MotionLabels::NextStep
        );
        for (flat, jitter, target) in [
            (true, 0.0, MotionTarget::Current),
            (true, 0.2, MotionTarget::Next),
            (false, 1.5, MotionTarget::Next),
        ] {
            let out = tempfile::tempdir().unwrap();
            let err = train(
                TrainOptions {
                    motion_target: target,
                    motion_jitter: jitter,
                    ..options(out.path(), 4, flat)
                },
                &AtomicBool::new(false),
                |_| {},
            )
            .unwrap_err();
            assert!(err.to_string().contains("motion_"), "{err}");
        }
    }

    #[test]
    fn a_state_run_reads_the_datasets_state_and_its_checkpoint_needs_one() {
        let out = tempfile::tempdir().unwrap();
        let state_opts = |out: &Path, init| TrainOptions {
            state: true,
            init,
            ..options(out, 4, false)
        };
        train(
            state_opts(out.path(), None),
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();
        let best = out.path().join(BEST_DIR);
        let policy = load_policy_dir(&best, &Device::Cpu).unwrap();
        let names = ["hand_x", "hand_y", "hand_z", "hand_yaw", "gripper"];
        assert_eq!(policy.config.state_names, names);
        assert_eq!(policy.config.state_names.len(), 5);

        // The normalization is the training states', not the initial 0 and 1.
        let weights =
            candle_core::safetensors::load(best.join("model.safetensors"), &Device::Cpu).unwrap();
        let mean: Vec<f32> = weights[STATE_MEAN].to_vec1().unwrap();
        let std: Vec<f32> = weights[STATE_STD].to_vec1().unwrap();
        assert!(mean[2] > 0.0, "hand_z is above the table: {mean:?}");
        assert!(
            std.iter().all(|s| *s > 0.0) && std[..3].iter().all(|s| *s != 1.0),
            "{std:?}"
        );

        let png = std::fs::read(
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tabletop.png"),
        )
        .unwrap();
        let err = policy
            .encode_frames(&[Frame::Encoded(&png)], &[])
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("state is required"), "{err}");
        let err = policy
            .encode_frames(&[Frame::Encoded(&png)], &[vec![0.0; 4]])
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("has 4 values; the model reads 5: hand_x"),
            "{err}"
        );
        let images = policy
            .encode_frames(&[Frame::Encoded(&png)], &[vec![0.5, 0.0, 0.2, 0.0, 1.0]])
            .unwrap();
        let input = StepInput {
            image: &images[0],
            task: "pick the red cube",
            previous_motion: None,
        };
        assert_eq!(
            policy.step(&[input], StepMode::Sync).unwrap()[0]
                .action
                .len(),
            8
        );

        // --state on a pixels-only parent adds the input and keeps the rest.
        let parent = tempfile::tempdir().unwrap();
        train(
            options(parent.path(), 2, false),
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();
        let child = tempfile::tempdir().unwrap();
        let parent_best = parent.path().join(BEST_DIR);
        train(
            TrainOptions {
                steps: 1,
                peak_lr: 1e-9,
                ..state_opts(child.path(), Some(parent_best.clone()))
            },
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();
        let load = |dir: &Path| {
            candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap()
        };
        let (before, after) = (load(&parent_best), load(&child.path().join(LAST_DIR)));
        assert!(!before.contains_key(STATE_MEAN) && after.contains_key(STATE_MEAN));
        let name = "vit.patch_embed.weight";
        let diff = max_abs_diff(&before[name], &after[name]).unwrap();
        assert!(
            diff < 1e-4,
            "the parent's weights carry over, off by {diff}"
        );
    }

    fn object_fixture() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dataset-objects-tiny")
    }

    fn object_options(out: &Path, steps: u64) -> TrainOptions {
        TrainOptions {
            datasets: vec![object_fixture()],
            keypoints: 4,
            object_loss: 1.0,
            // The head starts at zero and Adam moves it about the learning rate
            // a step: a short run needs a large one to get anywhere.
            peak_lr: 2e-2,
            ..options(out, steps, false)
        }
    }

    #[test]
    fn the_object_loss_trains_a_head_the_served_checkpoint_does_not_carry() {
        let out = tempfile::tempdir().unwrap();
        train(
            object_options(out.path(), 30),
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();
        let log = read_log(&out.path().join(LOG_FILE)).unwrap();
        let losses: Vec<f64> = log.iter().map(|l| l.object_loss.unwrap()).collect();
        let (first, last) = (mean(&losses[..4]), mean(&losses[26..]));
        assert!(
            last < 0.5 * first,
            "object loss went from {first} to {last}"
        );
        // The total includes it, weighted.
        let line = &log[0];
        let parts = line.action_loss + line.motion_loss.unwrap() + losses[0];
        assert!((line.loss - parts).abs() < 1e-3 * parts, "{line:?}");

        // The served checkpoint loads (it has no tensor the model does not use)
        // and records the weight; the head is kept for --resume only.
        let policy = load_policy_dir(&out.path().join(BEST_DIR), &Device::Cpu).unwrap();
        assert_eq!(policy.config.training_run.unwrap().object_loss, 1.0);
        assert!(out
            .path()
            .join(LAST_DIR)
            .join(rth_models::training::objects::OBJECT_HEAD_FILE)
            .is_file());
        let resumed = train(
            TrainOptions {
                resume: true,
                ..object_options(out.path(), 34)
            },
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();
        assert_eq!(resumed.last_step, 34);
        let log = read_log(&out.path().join(LOG_FILE)).unwrap();
        let resumed_loss = log[30].object_loss.unwrap();
        assert!(
            resumed_loss < 0.5 * first,
            "the head restarted: {resumed_loss} vs {first}"
        );
    }

    #[test]
    fn the_object_loss_needs_keypoints_and_recorded_positions() {
        let out = tempfile::tempdir().unwrap();
        let err = train(
            TrainOptions {
                keypoints: 0,
                ..object_options(out.path(), 2)
            },
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("--keypoints"), "{err}");
        let err = train(
            TrainOptions {
                datasets: vec![object_fixture(), fixture()],
                ..object_options(out.path(), 2)
            },
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("dataset-tiny") && err.contains("no object_position_names"),
            "{err}"
        );
        for weight in [-1.0, f64::NAN] {
            let err = train(
                TrainOptions {
                    object_loss: weight,
                    ..object_options(out.path(), 2)
                },
                &AtomicBool::new(false),
                |_| {},
            )
            .unwrap_err()
            .to_string();
            assert!(err.contains("object_loss"), "{err}");
        }
    }

    #[test]
    fn a_stopped_run_resumes_where_it_stopped_and_matches_an_uninterrupted_one() {
        let straight = tempfile::tempdir().unwrap();
        train(
            options(straight.path(), 10, false),
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();

        let out = tempfile::tempdir().unwrap();
        let stop = AtomicBool::new(false);
        let first = train(options(out.path(), 10, false), &stop, |p| {
            if let Progress::Step(line) = p {
                if line.step == 6 {
                    stop.store(true, Ordering::SeqCst);
                }
            }
        })
        .unwrap();
        assert!(first.interrupted);
        assert_eq!(first.last_step, 6);
        // The interrupted run left a loadable checkpoint.
        load_policy_dir(&out.path().join("last"), &Device::Cpu).unwrap();
        let err = train(
            options(out.path(), 10, false),
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("--resume"), "{err}");

        let resumed = train(
            TrainOptions {
                resume: true,
                ..options(out.path(), 10, false)
            },
            &AtomicBool::new(false),
            |_| {},
        )
        .unwrap();
        assert_eq!(resumed.last_step, 10);
        let log = read_log(&out.path().join(LOG_FILE)).unwrap();
        let steps: Vec<u64> = log.iter().map(|l| l.step).collect();
        assert_eq!(steps, (1..=10).collect::<Vec<_>>());
        let reference = read_log(&straight.path().join(LOG_FILE)).unwrap();
        for (a, b) in log.iter().zip(&reference) {
            assert!(
                (a.loss - b.loss).abs() < 1e-3 * b.loss.abs().max(1.0),
                "step {}: resumed loss {} vs uninterrupted {}",
                a.step,
                a.loss,
                b.loss
            );
        }
    }

    #[test]
    fn eval_prints_the_offline_and_forced_motion_tables() {
        let dir = tempfile::tempdir().unwrap();
        let json = dir.path().join("offline.json");
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_rth-models"))
            .args([
                "eval",
                "--include-failed",
                "--forced-steps",
                "3",
                "--threads",
                "1",
            ])
            .arg("--json")
            .arg(&json)
            .arg("--data")
            .arg(fixture())
            .arg("--checkpoint")
            .arg(rth_models::UNTRAINED_CHECKPOINT_DIR)
            .arg("--flat-checkpoint")
            .arg(rth_models::UNTRAINED_CHECKPOINT_DIR)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            stdout.contains("6 held-out steps from 2 episodes"),
            "{stdout}"
        );
        for row in [
            "none (flat, RT-2)",
            "predicted from the previous frame (async)",
            "predicted from the same frame (sync)",
            "labeled (ground truth)",
            "| move arm forward |",
            "| close gripper |",
            "(frame t → motion of step t+1)",
            "Exact where the labels change",
            "Exact by task: ",
        ] {
            assert!(stdout.contains(row), "{row:?} missing from\n{stdout}");
        }
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        let acc = &report["offline"]["motion_accuracy"];
        let share = |key: &str| acc[key].as_f64().unwrap();
        let changes = share("label_changes_between_frames");
        assert!(changes > 0.0, "{acc}");
        let mixed = changes * share("exact_at_transitions")
            + (1.0 - changes) * share("exact_within_motions");
        assert!((mixed - share("exact")).abs() < 1e-9, "{acc}");
        assert_eq!(acc["target"], "next");
        let tasks = acc["by_task"].as_object().unwrap();
        let steps: u64 = tasks.values().map(|t| t["steps"].as_u64().unwrap()).sum();
        assert_eq!(steps, report["offline"]["steps"].as_u64().unwrap(), "{acc}");
        let right: f64 = tasks
            .values()
            .map(|t| t["exact"].as_f64().unwrap() * t["steps"].as_f64().unwrap())
            .sum();
        assert!(
            (right / steps as f64 - share("exact")).abs() < 1e-9,
            "{acc}"
        );
        let confused: u64 = acc["top_confusions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["steps"].as_u64().unwrap())
            .sum();
        assert!(
            confused as f64 <= (1.0 - share("exact")) * steps as f64 + 1e-9,
            "{acc}"
        );
    }

    mod corrections {
        //! `--corrections`: learning from the server's correction recording.

        use super::*;
        use rth_models::corrections::{
            encode_recording, CorrectionMeta, CorrectionRecord, EpisodeOutcome, Record,
        };
        use rth_models::training::corrections::CorrectionQueries;
        use rth_models::ActionSpace;

        const CORRECTION: &str = "move arm left";

        fn frame() -> Vec<u8> {
            std::fs::read(
                PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tabletop.png"),
            )
            .unwrap()
        }

        fn step(episode: &str, index: u64, correction: &str, names: &[&str]) -> Record {
            Record::Step(CorrectionRecord {
                meta: CorrectionMeta {
                    session_id: "robot".into(),
                    episode_id: episode.into(),
                    step_index: index,
                    task: "pick the red cube".into(),
                    correction: correction.into(),
                    frame_format: "png".into(),
                    action: vec![0.0; names.len()],
                    checkpoint: "test-run".into(),
                    action_names: names.iter().map(|n| n.to_string()).collect(),
                    ..Default::default()
                },
                frame: frame(),
            })
        }

        fn outcome(episode: &str, success: bool) -> Record {
            Record::Outcome(EpisodeOutcome {
                session_id: "robot".into(),
                episode_id: episode.into(),
                success,
                steps: 3,
                timestamp_unix_us: 2,
                checkpoint: "test-run".into(),
            })
        }

        /// The motion `policy` predicts for the fixture frame.
        fn predicted_motion(dir: &Path) -> String {
            let policy = load_policy_dir(dir, &Device::Cpu).unwrap();
            sync_step(&policy, &frame()).predicted_motion.unwrap()
        }

        fn parent() -> (tempfile::TempDir, PathBuf) {
            let dir = tempfile::tempdir().unwrap();
            train(
                options(dir.path(), 4, false),
                &AtomicBool::new(false),
                |_| {},
            )
            .unwrap();
            let best = dir.path().join(BEST_DIR);
            (dir, best)
        }

        #[test]
        fn the_motion_query_learns_the_corrections_of_successful_episodes() {
            let (_keep, parent) = parent();
            assert_ne!(predicted_motion(&parent), CORRECTION);
            let names = ActionSpace::tabletop().names();
            let dir = tempfile::tempdir().unwrap();
            let recording = dir.path().join("corrections.rthc");
            let mut records: Vec<Record> =
                (0..3).map(|i| step("won", i, CORRECTION, &names)).collect();
            records.push(outcome("won", true));
            // A failed episode's corrections teach failure: they are left out.
            records.extend((0..3).map(|i| step("lost", i, "close gripper", &names)));
            records.push(outcome("lost", false));
            std::fs::write(&recording, encode_recording(&records)).unwrap();

            let fine_tune = |out: &Path, corrections: Vec<PathBuf>| TrainOptions {
                init: Some(parent.clone()),
                corrections,
                correction_weight: 20.0,
                eval_every: 30,
                ..options(out, 30, false)
            };
            // The same steps on the demonstrations alone do not teach it.
            let control = tempfile::tempdir().unwrap();
            train(
                fine_tune(control.path(), vec![]),
                &AtomicBool::new(false),
                |_| {},
            )
            .unwrap();
            assert_ne!(predicted_motion(&control.path().join(BEST_DIR)), CORRECTION);

            let out = tempfile::tempdir().unwrap();
            let mut seen = None;
            train(
                fine_tune(out.path(), vec![recording.clone()]),
                &AtomicBool::new(false),
                |p| {
                    if let Progress::Corrections { steps, episodes } = p {
                        seen = Some((steps, episodes));
                    }
                },
            )
            .unwrap();
            assert_eq!(seen, Some((3, 1)), "only the successful episode's steps");
            let best = out.path().join(BEST_DIR);
            assert_eq!(predicted_motion(&best), CORRECTION);
            let policy = load_policy_dir(&best, &Device::Cpu).unwrap();
            let used = policy.config.training_run.unwrap().corrections.unwrap();
            assert_eq!((used.queries.as_str(), used.weight), ("motion", 20.0));
            assert_eq!(
                (
                    used.recordings[0].steps,
                    used.recordings[0].unsuccessful_steps
                ),
                (3, 3)
            );
        }

        #[test]
        fn a_recording_of_another_action_space_or_checkpoint_is_refused() {
            let (_keep, parent) = parent();
            let dir = tempfile::tempdir().unwrap();
            let refused = |records: Vec<Record>, queries| {
                let recording = dir.path().join("c.rthc");
                std::fs::write(&recording, encode_recording(&records)).unwrap();
                train(
                    TrainOptions {
                        init: Some(parent.clone()),
                        corrections: vec![recording],
                        correction_queries: queries,
                        ..options(tempfile::tempdir().unwrap().path(), 1, false)
                    },
                    &AtomicBool::new(false),
                    |_| {},
                )
                .unwrap_err()
                .to_string()
            };
            let mobile = ActionSpace::mobile_manipulator().names();
            let err = refused(
                vec![step("e", 0, CORRECTION, &mobile), outcome("e", true)],
                None,
            );
            assert!(
                err.contains("action_names") && err.contains("action space"),
                "{err}"
            );

            let tabletop = ActionSpace::tabletop().names();
            let mut other = step("e", 0, CORRECTION, &tabletop);
            if let Record::Step(r) = &mut other {
                r.meta.checkpoint = "someone-else".into();
            }
            let err = refused(vec![other, outcome("e", true)], None);
            assert!(err.contains("someone-else"), "{err}");

            // Language corrections are not what the flat action query learns from.
            let err = refused(
                vec![step("e", 0, CORRECTION, &tabletop), outcome("e", true)],
                Some(CorrectionQueries::Action),
            );
            assert!(err.contains("no teleoperated steps"), "{err}");
        }
    }
}

/// The image path learns: with one prompt and two frames that want different
/// answers, only the image can tell them apart.
#[test]
fn the_model_learns_to_answer_from_the_image() {
    use rth_models::training::optim::{AdamW, AdamWConfig};

    let dev = Device::Cpu;
    let (tokenizer, cfg, varmap, model) = small_trainable_model(16);
    let vars = varmap.data().lock().unwrap().clone();
    let mut opt = AdamW::new(&vars, AdamWConfig::default()).unwrap();
    // A dark frame and a bright one.
    let pixels = Tensor::cat(
        &[
            Tensor::full(-0.8f32, (1, 3, 24, 24), &dev).unwrap(),
            Tensor::full(0.8f32, (1, 3, 24, 24), &dev).unwrap(),
        ],
        0,
    )
    .unwrap();
    let prompt = tokenizer.encode("pick the red cube").unwrap();
    let a = tokenizer.action_id(0);
    let inputs = Tensor::new(&[[tokenizer.bos], [tokenizer.bos]], &dev).unwrap();
    let targets = Tensor::new(&[a + 10, a + 200], &dev).unwrap();
    let mut loss_value = f32::INFINITY;
    for _ in 0..150 {
        let logits = teacher_forced(&model, &pixels, &[&prompt, &prompt], &inputs);
        let loss = candle_nn::loss::cross_entropy(
            &logits.reshape(((), cfg.vocab_size)).unwrap(),
            &targets,
        )
        .unwrap();
        loss_value = loss.to_scalar::<f32>().unwrap();
        let grads = loss.backward().unwrap();
        opt.step(&grads, 3e-3, 1.0).unwrap();
    }
    // Telling the frames apart drives the loss to ~0; ignoring them leaves ln 2.
    assert!(loss_value < 0.1, "loss {loss_value}: the image is ignored");
}
