//! The model's batching contract: a query decoded alone and inside a batch of
//! mixed motion/action queries (other prompt lengths, joining mid-decode, over
//! shared and unshared image states) gives the same tokens and logits; the
//! second query over a shared image state does no image work; the training
//! path (teacher forcing) computes what incremental decoding computes.

use std::sync::Arc;

use candle_core::{Device, Tensor};
use rth_models::decoding::{
    decode_greedy, verify_motion_drafts, Finished, GreedyBatch, MotionDraft, QueryKind,
};
use rth_models::{
    load_policy_dir, ImageState, Policy, PrefillItem, PrefilledQuery, StepInput, StepMode,
};

fn policy() -> Policy {
    load_policy_dir(rth_models::UNTRAINED_CHECKPOINT_DIR.as_ref(), &Device::Cpu).unwrap()
}

fn frames(policy: &Policy, n: usize) -> Vec<Tensor> {
    let s = policy.config.image_size;
    (0..n)
        .map(|i| {
            Tensor::randn(0f32, 1.0, (3, s, s), &Device::Cpu)
                .unwrap()
                .affine(1.0, i as f64 * 0.1)
                .unwrap()
        })
        .collect()
}

struct Job {
    kind: QueryKind,
    frame: usize,
    prompt: Vec<u32>,
}

fn jobs(policy: &Policy) -> Vec<Job> {
    let task = |i: usize| {
        [
            "pick the red cube",
            "push the blue cylinder left",
            "place the green cube in the bowl",
        ][i]
    };
    vec![
        Job {
            kind: QueryKind::Motion,
            frame: 0,
            prompt: policy.motion_prompt(task(0)).unwrap(),
        },
        Job {
            kind: QueryKind::Action,
            frame: 0,
            prompt: policy.action_prompt(task(0), "move arm forward").unwrap(),
        },
        Job {
            kind: QueryKind::Action,
            frame: 1,
            prompt: policy
                .action_prompt(task(1), "move arm left and close gripper")
                .unwrap(),
        },
        Job {
            kind: QueryKind::Motion,
            frame: 1,
            prompt: policy.motion_prompt(task(1)).unwrap(),
        },
        Job {
            kind: QueryKind::Motion,
            frame: 2,
            prompt: policy.motion_prompt(task(2)).unwrap(),
        },
        Job {
            kind: QueryKind::Action,
            frame: 2,
            prompt: policy.flat_prompt(task(2)).unwrap(),
        },
    ]
}

/// The job's frame encoded and its prompt prefilled, each in a batch of one.
fn prefill_alone(policy: &Policy, pixels: &[Tensor], job: &Job) -> Arc<PrefilledQuery> {
    let image = policy
        .encode_pixels(&[pixels[job.frame].clone()], &[])
        .unwrap()
        .remove(0);
    let q = policy
        .model
        .prefill(&[PrefillItem {
            image: &image,
            prompt: &job.prompt,
        }])
        .unwrap()
        .remove(0);
    Arc::new(q)
}

fn alone(policy: &Policy, pixels: &[Tensor], job: &Job) -> Finished<usize> {
    let q = prefill_alone(policy, pixels, job);
    decode_greedy(
        &policy.model,
        &policy.constraints,
        vec![(job.kind, q)],
        true,
    )
    .unwrap()
    .remove(0)
}

fn assert_close(a: &Finished<usize>, b: &Finished<usize>, what: &str) {
    assert_eq!(a.tokens, b.tokens, "{what}: tokens differ");
    assert_eq!(a.step_logits.len(), b.step_logits.len());
    for (step, (x, y)) in a.step_logits.iter().zip(&b.step_logits).enumerate() {
        let scale = x.iter().fold(0f32, |m, v| m.max(v.abs()));
        let diff = x.iter().zip(y).fold(0f32, |m, (p, q)| m.max((p - q).abs()));
        assert!(
            diff <= 1e-4 * scale,
            "{what}: step {step} logits differ by {diff} (scale {scale})"
        );
    }
}

#[test]
fn a_query_decodes_the_same_alone_and_in_a_mixed_batch() {
    let policy = policy();
    let pixels = frames(&policy, 3);
    let jobs = jobs(&policy);
    let reference: Vec<_> = jobs.iter().map(|j| alone(&policy, &pixels, j)).collect();

    // Shared image states: one encoding per frame, both of its queries use it.
    let shared = policy.encode_pixels(&pixels, &[]).unwrap();
    // Unshared: frame 0 encoded a second time for its action query.
    let extra = policy
        .encode_pixels(&[pixels[0].clone(), pixels[1].clone()], &[])
        .unwrap();
    let state_for = |i: usize| -> &Arc<ImageState> {
        if i == 1 {
            &extra[0]
        } else {
            &shared[jobs[i].frame]
        }
    };
    let items: Vec<PrefillItem> = (0..jobs.len())
        .map(|i| PrefillItem {
            image: state_for(i),
            prompt: &jobs[i].prompt,
        })
        .collect();
    // Prefill in two groups with different prompt lengths; the second joins mid-decode.
    let mut first = policy.model.prefill(&items[..3]).unwrap();
    let mut second = policy.model.prefill(&items[3..]).unwrap();
    let mut batch = GreedyBatch::new(&policy.model, true);
    for (i, q) in first.drain(..).enumerate() {
        batch.join(i, jobs[i].kind, Arc::new(q)).unwrap();
    }
    let mut results: Vec<Option<Finished<usize>>> = (0..jobs.len()).map(|_| None).collect();
    for _ in 0..2 {
        for f in batch.step(&policy.model, &policy.constraints).unwrap() {
            let i = f.tag;
            results[i] = Some(f);
        }
    }
    for (i, q) in second.drain(..).enumerate() {
        batch.join(3 + i, jobs[3 + i].kind, Arc::new(q)).unwrap();
    }
    while !batch.is_empty() {
        for f in batch.step(&policy.model, &policy.constraints).unwrap() {
            let i = f.tag;
            results[i] = Some(f);
        }
    }
    for (i, (r, got)) in reference.iter().zip(results).enumerate() {
        assert_close(r, &got.unwrap(), &format!("query {i}"));
    }
}

#[test]
fn rows_joining_one_per_step_or_leaving_before_a_step_decode_as_they_do_alone() {
    let policy = policy();
    let pixels = frames(&policy, 3);
    let jobs = jobs(&policy);
    // A long prompt first, then shorter ones (appended to the stacked cross
    // keys/values, padded) and a longer one (which restacks every row).
    let order = [1, 0, 3, 2, 4, 5];
    let longest_so_far = |n: usize| {
        order[..n]
            .iter()
            .map(|&i| jobs[i].prompt.len())
            .max()
            .unwrap()
    };
    assert!(jobs[order[1]].prompt.len() < longest_so_far(1));
    assert!(jobs[order[3]].prompt.len() > longest_so_far(3));
    let mut batch = GreedyBatch::new(&policy.model, true);
    let mut results: Vec<Option<Finished<usize>>> = (0..jobs.len()).map(|_| None).collect();
    // Action query 2's caller goes away just after query 4 joined, before
    // that row's cross keys/values are stacked.
    let dropped = 2;
    for &i in &order {
        batch
            .join(i, jobs[i].kind, prefill_alone(&policy, &pixels, &jobs[i]))
            .unwrap();
        if i == 4 {
            batch.retain(|&tag| tag != dropped).unwrap();
        }
        for f in batch.step(&policy.model, &policy.constraints).unwrap() {
            let tag = f.tag;
            results[tag] = Some(f);
        }
    }
    while !batch.is_empty() {
        for f in batch.step(&policy.model, &policy.constraints).unwrap() {
            let tag = f.tag;
            results[tag] = Some(f);
        }
    }
    for (i, got) in results.into_iter().enumerate() {
        if i == dropped {
            assert!(got.is_none(), "query {i} was dropped");
            continue;
        }
        let reference = alone(&policy, &pixels, &jobs[i]);
        assert_close(&reference, &got.unwrap(), &format!("query {i}"));
    }
}

#[test]
fn action_queries_emit_exactly_one_bin_per_dimension_and_motions_parse() {
    let policy = policy();
    let pixels = frames(&policy, 3);
    for job in jobs(&policy) {
        let f = alone(&policy, &pixels, &job);
        match job.kind {
            QueryKind::Action => {
                assert_eq!(f.tokens.len(), policy.actions.space().len());
                let (bins, action) = policy.action_values(&f.tokens).unwrap();
                assert!(bins.iter().all(|&b| b < 256));
                for (v, d) in action.iter().zip(&policy.actions.space().dims) {
                    assert!(*v >= d.low && *v <= d.high);
                }
            }
            QueryKind::Motion => {
                let text = policy.motion_text(&f.tokens).unwrap();
                policy
                    .labeler
                    .parse(&text)
                    .unwrap_or_else(|e| panic!("{text:?}: {e}"));
            }
        }
    }
}

#[test]
fn the_second_query_over_a_shared_image_state_does_no_image_work() {
    let policy = policy();
    let pixels = frames(&policy, 1);
    let before = policy.model.stats();
    let image = policy.encode_pixels(&pixels, &[]).unwrap().remove(0);
    let encoded = policy.model.stats() - before;
    assert_eq!((encoded.vit_frames, encoded.image_encoder_frames), (1, 1));

    let task = "pick the red cube";
    let after_encode = policy.model.stats();
    let input = StepInput {
        image: &image,
        task,
        previous_motion: Some("move arm forward"),
    };
    policy.step(&[input], StepMode::Async).unwrap();
    let work = policy.model.stats() - after_encode;
    assert_eq!(work.vit_frames, 0);
    assert_eq!(work.image_encoder_frames, 0);
    assert_eq!(work.prefill_queries, 2);
}

#[test]
fn async_step_is_one_model_round_and_sync_is_two() {
    let policy = policy();
    let image = policy
        .encode_pixels(&frames(&policy, 1), &[])
        .unwrap()
        .remove(0);
    let task = "pick the red cube";
    let run = |mode, previous| {
        let before = policy.model.stats();
        let out = policy
            .step(
                &[StepInput {
                    image: &image,
                    task,
                    previous_motion: previous,
                }],
                mode,
            )
            .unwrap()
            .remove(0);
        (out, policy.model.stats() - before)
    };
    let (sync, sync_work) = run(StepMode::Sync, None);
    let motion = sync.predicted_motion.clone().unwrap();
    let motion_steps = policy.tokenizer.encode(&motion).unwrap().len() as u64;
    let action_steps = policy.actions.space().len() as u64;
    // A motion query may end on a grammar leaf without <eos>, so allow one step less.
    assert!(sync_work.decode_steps >= motion_steps + action_steps);
    assert!(sync_work.decode_steps <= motion_steps + 1 + action_steps);
    assert_eq!(sync_work.prefill_queries, 2);

    let (async_out, async_work) = run(StepMode::Async, Some(&motion));
    assert_eq!(async_out.motion_used.as_deref(), Some(motion.as_str()));
    // The same motion conditioned the same action in both modes.
    assert_eq!(async_out.bins, sync.bins);
    assert_eq!(async_out.predicted_motion, sync.predicted_motion);
    assert_eq!(
        async_work.decode_steps,
        action_steps.max(sync_work.decode_steps - action_steps)
    );
    assert_eq!(async_work.decode_rows, sync_work.decode_rows);
}

#[test]
fn teacher_forcing_computes_what_incremental_decoding_computes() {
    let policy = policy();
    let pixels = frames(&policy, 3);
    for job in jobs(&policy).iter().take(3) {
        let f = alone(&policy, &pixels, job);
        let q = prefill_alone(&policy, &pixels, job);
        let mut inputs = vec![policy.constraints.bos];
        inputs.extend(&f.tokens);
        inputs.truncate(f.step_logits.len());
        let t = inputs.len();
        let ids = Tensor::from_vec(inputs, (1, t), &Device::Cpu).unwrap();
        let logits = policy
            .model
            .decode_teacher_forced(&[q.as_ref()], &ids)
            .unwrap();
        let logits: Vec<Vec<f32>> = logits.squeeze(0).unwrap().to_vec2().unwrap();
        for (step, (a, b)) in logits.iter().zip(&f.step_logits).enumerate() {
            let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
            let diff = a.iter().zip(b).fold(0f32, |m, (p, q)| m.max((p - q).abs()));
            assert!(diff <= 1e-4 * scale, "step {step}: {diff}");
        }
    }
}

#[test]
fn beam_search_returns_distinct_grammatical_motions_best_first() {
    let policy = policy();
    let image = policy
        .encode_pixels(&frames(&policy, 1), &[])
        .unwrap()
        .remove(0);
    let ranked = policy
        .top_motions(&image, "pick the red cube", 6, 4)
        .unwrap();
    assert_eq!(ranked.len(), 4);
    for pair in ranked.windows(2) {
        assert!(pair[0].log_prob >= pair[1].log_prob);
        assert_ne!(pair[0].motion, pair[1].motion);
    }
    for r in &ranked {
        policy.labeler.parse(&r.motion).unwrap();
        assert!(r.log_prob <= 0.0);
    }
}

#[test]
fn rows_dropped_mid_decode_leave_the_others_unchanged() {
    let policy = policy();
    let pixels = frames(&policy, 3);
    let jobs = jobs(&policy);
    let reference: Vec<Finished<usize>> = jobs.iter().map(|j| alone(&policy, &pixels, j)).collect();
    let images = policy.encode_pixels(&pixels, &[]).unwrap();
    let items: Vec<PrefillItem> = jobs
        .iter()
        .map(|j| PrefillItem {
            image: &images[j.frame],
            prompt: &j.prompt,
        })
        .collect();
    let mut batch = GreedyBatch::new(&policy.model, true);
    for (i, q) in policy
        .model
        .prefill(&items)
        .unwrap()
        .into_iter()
        .enumerate()
    {
        batch.join(i, jobs[i].kind, Arc::new(q)).unwrap();
    }
    let mut results: Vec<Option<Finished<usize>>> = (0..jobs.len()).map(|_| None).collect();
    for f in batch.step(&policy.model, &policy.constraints).unwrap() {
        let i = f.tag;
        results[i] = Some(f);
    }
    // The callers of the odd queries go away after the first token.
    batch.retain(|&i| i % 2 == 0).unwrap();
    assert_eq!(batch.len(), jobs.len().div_ceil(2));
    while !batch.is_empty() {
        for f in batch.step(&policy.model, &policy.constraints).unwrap() {
            let i = f.tag;
            results[i] = Some(f);
        }
    }
    for (i, got) in results.iter().enumerate() {
        if i % 2 == 0 {
            assert_close(&reference[i], got.as_ref().unwrap(), &format!("query {i}"));
        } else {
            assert!(got.is_none(), "query {i} was dropped");
        }
    }
}

#[test]
fn a_motion_draft_is_accepted_exactly_when_it_is_what_greedy_decoding_emits() {
    let policy = policy();
    let pixels = frames(&policy, 3);
    let mut phrases: Vec<Vec<u32>> = policy
        .labeler
        .all_phrases()
        .iter()
        .map(|p| policy.tokenizer.encode(p).unwrap())
        .filter(|ids| ids.len() <= policy.config.max_motion_tokens)
        .collect();
    phrases.sort();
    phrases.dedup();
    let bin = policy.tokenizer.action_id(0);
    for job in jobs(&policy).iter().filter(|j| j.kind == QueryKind::Motion) {
        let greedy = alone(&policy, &pixels, job).tokens;
        let q = prefill_alone(&policy, &pixels, job);
        let mut candidates = phrases.clone();
        candidates.extend([
            vec![],
            greedy[..greedy.len() - 1].to_vec(),
            [greedy.as_slice(), &[greedy[0]]].concat(),
            [greedy.as_slice(), &[policy.constraints.eos]].concat(),
            vec![bin; greedy.len()],
            vec![greedy[0]; policy.model.max_decode_len()],
        ]);
        let drafts: Vec<MotionDraft> = candidates
            .iter()
            .map(|d| MotionDraft {
                query: &q,
                draft: d,
            })
            .collect();
        let verdicts = verify_motion_drafts(&policy.model, &policy.constraints, &drafts).unwrap();
        let accepted: Vec<&Vec<u32>> = verdicts.iter().flatten().collect();
        assert_eq!(
            accepted,
            vec![&greedy],
            "of {} drafts only the greedy phrase passes",
            drafts.len()
        );
        let alone_verdict = verify_motion_drafts(
            &policy.model,
            &policy.constraints,
            &[MotionDraft {
                query: &q,
                draft: &greedy,
            }],
        )
        .unwrap();
        assert_eq!(alone_verdict, vec![Some(greedy.clone())]);
    }
}
