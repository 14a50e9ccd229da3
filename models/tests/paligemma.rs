//! The PaliGemma backend against what `transformers` computes on the same
//! tiny random checkpoint (`models/scripts/make_paligemma_fixture.py` made
//! `tests/fixtures/paligemma-tiny`, its `expected.json` included).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use rth_models::decoding::{decode_greedy, verify_motion_drafts, MotionDraft, QueryKind};
use rth_models::{
    load_policy_dir, load_policy_dir_as, Frame, ImageState, Policy, PrefillItem, PrefilledQuery,
};
use serde::Deserialize;

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/paligemma-tiny");

#[derive(Deserialize)]
struct Expected {
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    image: String,
    task: String,
    kind: String,
    motion: Option<String>,
    prompt_ids: Vec<u32>,
    tokens: Vec<u32>,
    text: Option<String>,
    first_logits: Vec<f32>,
}

fn expected() -> Expected {
    let text = std::fs::read_to_string(Path::new(FIXTURE).join("expected.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn image(policy: &Policy, name: &str) -> Arc<ImageState> {
    let bytes = std::fs::read(Path::new(FIXTURE).join(name)).unwrap();
    policy
        .encode_frames(&[Frame::Encoded(&bytes)], &[])
        .unwrap()
        .remove(0)
}

fn prompt(policy: &Policy, case: &Case) -> Vec<u32> {
    match case.kind.as_str() {
        "motion" => policy.motion_prompt(&case.task).unwrap(),
        _ => policy
            .action_prompt(&case.task, case.motion.as_deref().unwrap())
            .unwrap(),
    }
}

fn kind(case: &Case) -> QueryKind {
    if case.kind == "motion" {
        QueryKind::Motion
    } else {
        QueryKind::Action
    }
}

fn prefilled(policy: &Policy, image: &Arc<ImageState>, prompt: &[u32]) -> Arc<PrefilledQuery> {
    Arc::new(
        policy
            .model
            .prefill(&[PrefillItem { image, prompt }])
            .unwrap()
            .remove(0),
    )
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Every case decoded alone: tokens as transformers', first-step logits within `tol`.
fn check_against_transformers(policy: &Policy, tol: f32) {
    for case in expected().cases {
        let ids = prompt(policy, &case);
        assert_eq!(ids, case.prompt_ids, "{} {}", case.image, case.kind);
        let query = prefilled(policy, &image(policy, &case.image), &ids);
        let done = decode_greedy(
            &policy.model,
            &policy.constraints,
            vec![(kind(&case), query)],
            true,
        )
        .unwrap()
        .remove(0);
        let diff = max_diff(&done.step_logits[0], &case.first_logits);
        assert!(
            diff < tol,
            "{} {}: logits differ by {diff}",
            case.image,
            case.kind
        );
        assert_eq!(done.tokens, case.tokens, "{} {}", case.image, case.kind);
        if let Some(text) = &case.text {
            assert_eq!(&policy.motion_text(&done.tokens).unwrap(), text);
        }
    }
}

#[test]
fn the_fixture_decodes_as_transformers_does() {
    let policy = load_policy_dir(Path::new(FIXTURE), &Device::Cpu).unwrap();
    assert!(!policy.config.trained);
    assert!(policy.config.training.contains("UNTRAINED"));
    let info = policy.backend_info();
    assert_eq!((info.family, info.dtype), ("paligemma", "f32"));
    let stored: usize =
        candle_core::safetensors::load(Path::new(FIXTURE).join("model.safetensors"), &Device::Cpu)
            .unwrap()
            .values()
            .map(|t| t.elem_count())
            .sum();
    assert_eq!(info.parameters, stored);
    check_against_transformers(&policy, 1e-4);
}

#[test]
fn ragged_rows_in_one_batch_decode_as_each_alone() {
    let policy = load_policy_dir(Path::new(FIXTURE), &Device::Cpu).unwrap();
    let cases = expected().cases;
    let queries: Vec<(QueryKind, Arc<PrefilledQuery>)> = cases
        .iter()
        .map(|c| {
            (
                kind(c),
                prefilled(&policy, &image(&policy, &c.image), &prompt(&policy, c)),
            )
        })
        .collect();
    let together =
        decode_greedy(&policy.model, &policy.constraints, queries.clone(), true).unwrap();
    for ((kind, query), batched) in queries.into_iter().zip(together) {
        let alone = decode_greedy(
            &policy.model,
            &policy.constraints,
            vec![(kind, query)],
            true,
        )
        .unwrap()
        .remove(0);
        assert_eq!(alone.tokens, batched.tokens);
        for (a, b) in alone.step_logits.iter().zip(&batched.step_logits) {
            assert!(max_diff(a, b) < 1e-5);
        }
    }
    // Prefilled together (padded to the longest prompt) equals prefilled alone.
    let img = image(&policy, &cases[0].image);
    let prompts: Vec<Vec<u32>> = cases.iter().map(|c| prompt(&policy, c)).collect();
    let items: Vec<PrefillItem> = prompts
        .iter()
        .map(|p| PrefillItem {
            image: &img,
            prompt: p,
        })
        .collect();
    let batch = policy.model.prefill(&items).unwrap();
    for (p, q) in prompts.iter().zip(batch) {
        let logits = |q: Arc<PrefilledQuery>| {
            decode_greedy(
                &policy.model,
                &policy.constraints,
                vec![(QueryKind::Action, q)],
                true,
            )
            .unwrap()
            .remove(0)
            .step_logits
        };
        let (a, b) = (logits(Arc::new(q)), logits(prefilled(&policy, &img, p)));
        assert!(max_diff(&a[0], &b[0]) < 1e-5);
    }
}

#[test]
fn a_frame_runs_the_vision_tower_once_for_both_queries() {
    let policy = load_policy_dir(Path::new(FIXTURE), &Device::Cpu).unwrap();
    let before = policy.model.stats();
    let img = image(&policy, "image0.png");
    let motion = policy.motion_prompt("pick the red cube").unwrap();
    let action = policy.action_prompt("pick the red cube", "stop").unwrap();
    let queries = policy
        .model
        .prefill(&[
            PrefillItem {
                image: &img,
                prompt: &motion,
            },
            PrefillItem {
                image: &img,
                prompt: &action,
            },
        ])
        .unwrap();
    let work = policy.model.stats() - before;
    assert_eq!(work.vit_frames, 1);
    assert_eq!(work.prefill_queries, 2);
    // Each query runs its whole prompt, over the one set of image features.
    assert_eq!(work.prefill_tokens as usize, motion.len() + action.len());
    let [PrefilledQuery::PaliGemma(a), PrefilledQuery::PaliGemma(b)] = &queries[..] else {
        panic!("two PaliGemma queries");
    };
    assert!(Arc::ptr_eq(&a.image, &b.image));
}

#[test]
fn teacher_forced_drafts_compute_what_step_by_step_decoding_does() {
    let policy = load_policy_dir(Path::new(FIXTURE), &Device::Cpu).unwrap();
    let case = expected()
        .cases
        .into_iter()
        .find(|c| c.kind == "motion")
        .unwrap();
    let query = prefilled(
        &policy,
        &image(&policy, &case.image),
        &prompt(&policy, &case),
    );
    let right = case.tokens.clone();
    let wrong = policy.motion_draft("close gripper").unwrap();
    let checks = [
        MotionDraft {
            query: &query,
            draft: &right,
        },
        MotionDraft {
            query: &query,
            draft: &wrong,
        },
    ];
    let out = verify_motion_drafts(&policy.model, &policy.constraints, &checks).unwrap();
    assert_eq!(out[0].as_deref(), Some(&right[..]));
    assert_eq!(out[1], None);
}

fn copy_fixture(to: &Path, skip_weights: bool) {
    for entry in std::fs::read_dir(FIXTURE).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_str().unwrap().to_string();
        if skip_weights && name == "model.safetensors" {
            continue;
        }
        std::fs::copy(&path, to.join(name)).unwrap();
    }
}

fn fixture_tensors() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(Path::new(FIXTURE).join("model.safetensors"), &Device::Cpu)
        .unwrap()
}

/// The fixture's weights renamed to another layout of `transformers`.
fn with_layout(dir: &Path, rename: impl Fn(&str) -> String) {
    copy_fixture(dir, true);
    let renamed: HashMap<String, Tensor> = fixture_tensors()
        .into_iter()
        .map(|(k, v)| (rename(&k), v))
        .collect();
    candle_core::safetensors::save(&renamed, dir.join("model.safetensors")).unwrap();
}

#[test]
fn every_key_layout_and_a_sharded_copy_load_the_same_model() {
    // transformers ≤ 4.51 and Google's files: vision_tower.vision_model.*.
    let legacy = tempfile::tempdir().unwrap();
    with_layout(legacy.path(), |k| {
        k.replacen("vision_tower.", "vision_tower.vision_model.", 1)
    });
    // transformers ≥ 4.52 in memory: model.*, a separate lm_head.
    let new = tempfile::tempdir().unwrap();
    with_layout(new.path(), |k| {
        if let Some(rest) = k.strip_prefix("language_model.model.") {
            format!("model.language_model.{rest}")
        } else {
            format!(
                "model.{}",
                k.replacen("vision_tower.", "vision_tower.vision_model.", 1)
            )
        }
    });
    let mut tensors: HashMap<String, Tensor> =
        candle_core::safetensors::load(new.path().join("model.safetensors"), &Device::Cpu).unwrap();
    tensors.insert(
        "lm_head.weight".into(),
        tensors["model.language_model.embed_tokens.weight"]
            .copy()
            .unwrap(),
    );
    candle_core::safetensors::save(&tensors, new.path().join("model.safetensors")).unwrap();
    let sharded = tempfile::tempdir().unwrap();
    copy_fixture(sharded.path(), true);
    let mut names: Vec<String> = fixture_tensors().keys().cloned().collect();
    names.sort();
    let all = fixture_tensors();
    let mut weight_map = serde_json::Map::new();
    for (i, part) in names.chunks(names.len() / 2 + 1).enumerate() {
        let file = format!("model-0000{}-of-00002.safetensors", i + 1);
        let shard: HashMap<String, Tensor> =
            part.iter().map(|n| (n.clone(), all[n].clone())).collect();
        candle_core::safetensors::save(&shard, sharded.path().join(&file)).unwrap();
        for n in part {
            weight_map.insert(n.clone(), file.clone().into());
        }
    }
    let index = serde_json::json!({"metadata": {}, "weight_map": weight_map});
    std::fs::write(
        sharded.path().join("model.safetensors.index.json"),
        index.to_string(),
    )
    .unwrap();
    for dir in [legacy.path(), new.path(), sharded.path()] {
        let policy = load_policy_dir(dir, &Device::Cpu).unwrap();
        check_against_transformers(&policy, 1e-4);
    }
    // A shard the index lists is missing: named.
    std::fs::remove_file(sharded.path().join("model-00002-of-00002.safetensors")).unwrap();
    let err = load_policy_dir(sharded.path(), &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("model-00002-of-00002.safetensors"), "{err}");
}

#[test]
fn half_precision_weights_load_and_decode() {
    let f32 = load_policy_dir(Path::new(FIXTURE), &Device::Cpu).unwrap();
    for dtype in [DType::BF16, DType::F16] {
        let policy = load_policy_dir_as(Path::new(FIXTURE), dtype, &Device::Cpu).unwrap();
        assert_eq!(
            policy.backend_info().dtype,
            rth_models::backend::dtype_name(dtype)
        );
        let case = &expected().cases[1];
        let ids = prompt(&policy, case);
        let query = prefilled(&policy, &image(&policy, &case.image), &ids);
        let done = decode_greedy(
            &policy.model,
            &policy.constraints,
            vec![(kind(case), query)],
            true,
        )
        .unwrap()
        .remove(0);
        assert_eq!(done.tokens.len(), f32.actions.space().len());
        let diff = max_diff(&done.step_logits[0], &case.first_logits);
        assert!(diff < 0.5, "{dtype:?}: first logits differ by {diff}");
    }
    let err = load_policy_dir_as(
        Path::new(rth_models::UNTRAINED_CHECKPOINT_DIR),
        DType::BF16,
        &Device::Cpu,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("tabletop"), "{err}");
}

/// The fixture with one file edited; returns the load error's message.
fn broken(file: &str, edit: impl Fn(String) -> String) -> String {
    let dir = tempfile::tempdir().unwrap();
    copy_fixture(dir.path(), false);
    let path: PathBuf = dir.path().join(file);
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, edit(text)).unwrap();
    load_policy_dir(dir.path(), &Device::Cpu)
        .err()
        .expect("the broken checkpoint must not load")
        .to_string()
}

#[test]
fn bad_checkpoints_name_the_file_and_the_field() {
    let err = broken("config.json", |t| t.replace("\"paligemma\"", "\"llava\""));
    assert!(
        err.contains("config.json") && err.contains("llava"),
        "{err}"
    );
    let err = broken("config.json", |t| {
        t.replace("\"intermediate_size\": 64", "\"intermediate_size\": 65")
    });
    assert!(
        err.contains("mlp.gate_proj.weight") || err.contains("shape"),
        "{err}"
    );
    let err = broken("rth.json", |t| {
        t.replace("\"max_motion_tokens\": 16", "\"max_motion_tokens\": 0")
    });
    assert!(
        err.contains("rth.json") && err.contains("max_motion_tokens"),
        "{err}"
    );
    let err = broken("rth.json", |t| {
        let list: Vec<String> = (0..256).map(|b| format!("<loc{b:04}>")).collect();
        t.replace("\"openvla\"", &serde_json::to_string(&list).unwrap())
    });
    assert!(err.contains("<loc0000>"), "{err}");
    let err = broken("rth.json", |t| t.replace("\"size\": 20", "\"size\": 24"));
    assert!(err.contains("image.size"), "{err}");
    let dir = tempfile::tempdir().unwrap();
    copy_fixture(dir.path(), true);
    let err = load_policy_dir(dir.path(), &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("model.safetensors"), "{err}");
    std::fs::write(dir.path().join("model.safetensors"), b"not safetensors").unwrap();
    let err = load_policy_dir(dir.path(), &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("model.safetensors"), "{err}");
}

#[test]
fn openvla_normalization_decodes_bins_to_its_centres_and_percentiles() {
    let dir = tempfile::tempdir().unwrap();
    copy_fixture(dir.path(), false);
    let path = dir.path().join("rth.json");
    let mut rth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let q01: Vec<f32> = (0..8).map(|i| -0.1 * i as f32).collect();
    let q99: Vec<f32> = (0..8).map(|i| 0.2 * i as f32 + 0.1).collect();
    rth["normalization"] = serde_json::json!({"q01": q01, "q99": q99});
    std::fs::write(&path, rth.to_string()).unwrap();
    let policy = load_policy_dir(dir.path(), &Device::Cpu).unwrap();
    let case = &expected().cases[1];
    let (bins, action) = policy.action_values(&case.tokens).unwrap();
    for (i, (&b, &a)) in bins.iter().zip(&action).enumerate() {
        let centre = -1.0 + (2 * b.min(254) + 1) as f32 / 255.0;
        let want = 0.5 * (centre + 1.0) * (q99[i] - q01[i]) + q01[i];
        assert!((a - want).abs() < 1e-6, "dimension {i}: {a} vs {want}");
    }
    rth["normalization"]["q01"] = serde_json::json!([0.0]);
    std::fs::write(&path, rth.to_string()).unwrap();
    let err = load_policy_dir(dir.path(), &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("normalization"), "{err}");
}
