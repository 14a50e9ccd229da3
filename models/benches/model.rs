//! Model benchmark: `cargo bench -p rth-models`.
//!
//! Times, on the committed checkpoint, the three model calls (encode, prefill,
//! decode) at batch 1, 4, 16 and 64, and one robot step for N robots in each
//! querying mode: flat (action query only), sync (motion round, then action
//! round), async (both queries over one shared image state, in one batch; and
//! action first, the next-step motions after, as the server runs it when not
//! saturated; and the motions on a thread of their own beside the actions,
//! as the server runs them with `--next-motion-thread`, where a core is
//! spare), async without sharing the image state, and async served one
//! robot at a time; the modes interleaved round-robin (each round runs every
//! mode once; medians over rounds). Prints one table with medians, per-item
//! times, achieved GFLOP/s (matmul FLOPs counted from the architecture) and
//! each step's ratio to flat.

use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use rth_models::decoding::{
    decode_greedy, verify_motion_drafts, GreedyBatch, MotionDraft, QueryKind,
};
use rth_models::threads::{default_threads, model_thread_pool, side_model_thread};
use rth_models::{
    load_policy_dir, ImageState, Policy, PrefillItem, PrefilledQuery, StepInput, StepMode,
};

const BATCHES: [usize; 4] = [1, 4, 16, 64];
const TASK: &str = "pick the red cube";
const PREVIOUS_MOTION: &str = "move arm forward";

/// Medians of the times `f` reports over repeated runs (one warm-up, at
/// least 9 runs and 0.8 s, at most 100 runs).
fn medians<const K: usize, F: FnMut() -> [Duration; K]>(mut f: F) -> [Duration; K] {
    f();
    let mut runs: Vec<[Duration; K]> = Vec::new();
    let start = Instant::now();
    while runs.len() < 9 || (start.elapsed() < Duration::from_millis(800) && runs.len() < 100) {
        runs.push(f());
    }
    std::array::from_fn(|i| {
        let mut times: Vec<Duration> = runs.iter().map(|r| r[i]).collect();
        times.sort();
        times[times.len() / 2]
    })
}

fn median<F: FnMut()>(mut f: F) -> Duration {
    medians(|| {
        let t = Instant::now();
        f();
        [t.elapsed()]
    })[0]
}

struct Row {
    threads: usize,
    what: String,
    batch: usize,
    time: Duration,
    flops: Option<f64>,
    vs_flat: Option<f64>,
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn pixels(policy: &Policy, n: usize) -> Vec<Tensor> {
    let s = policy.config.image_size;
    (0..n)
        .map(|_| Tensor::randn(0f32, 1.0, (3, s, s), &Device::Cpu).unwrap())
        .collect()
}

fn step(policy: &Policy, frames: &[Tensor], mode: StepMode) {
    let images = policy
        .encode_pixels(frames, &policy.zero_states(frames.len()))
        .unwrap();
    let inputs: Vec<StepInput> = images
        .iter()
        .map(|image| StepInput {
            image,
            task: TASK,
            previous_motion: Some(PREVIOUS_MOTION),
        })
        .collect();
    policy.step(&inputs, mode).unwrap();
}

/// Queries over shared image states, decoded in one continuous batch; the
/// time from `start` until every action has finished.
fn decode_all(
    policy: &Policy,
    items: &[PrefillItem],
    kinds: &[QueryKind],
    start: Instant,
) -> Duration {
    let mut batch = GreedyBatch::new(&policy.model, false);
    for (q, &kind) in policy.model.prefill(items).unwrap().into_iter().zip(kinds) {
        batch.join(kind, kind, Arc::new(q)).unwrap();
    }
    let mut actions_left = kinds.iter().filter(|&&k| k == QueryKind::Action).count();
    let mut action_ready = start.elapsed();
    while !batch.is_empty() {
        for done in batch.step(&policy.model, &policy.constraints).unwrap() {
            if done.tag == QueryKind::Action {
                actions_left -= 1;
                if actions_left == 0 {
                    action_ready = start.elapsed();
                }
            }
        }
    }
    action_ready
}

/// An async step: the action query with the previous motion and the motion
/// query for the next step, over one shared image state per robot. Either
/// both decoded in one batch (`action_first` false) or, as the server does
/// when it is not saturated, the actions first and the motions after. Returns
/// the time until every action is ready (what the robot waits for) and until
/// the next-step motions have finished too.
fn async_step_latency(policy: &Policy, frames: &[Tensor], action_first: bool) -> [Duration; 2] {
    let start = Instant::now();
    let images = policy
        .encode_pixels(frames, &policy.zero_states(frames.len()))
        .unwrap();
    let action = policy.action_prompt(TASK, PREVIOUS_MOTION).unwrap();
    let motion = policy.motion_prompt(TASK).unwrap();
    let n = frames.len();
    if action_first {
        let ready = decode_all(
            policy,
            &over(&images, &action),
            &vec![QueryKind::Action; n],
            start,
        );
        decode_all(
            policy,
            &over(&images, &motion),
            &vec![QueryKind::Motion; n],
            start,
        );
        return [ready, start.elapsed()];
    }
    let items: Vec<PrefillItem> = over(&images, &action)
        .into_iter()
        .chain(over(&images, &motion))
        .collect();
    let kinds: Vec<QueryKind> = [QueryKind::Action, QueryKind::Motion]
        .iter()
        .flat_map(|&k| std::iter::repeat_n(k, n))
        .collect();
    let ready = decode_all(policy, &items, &kinds, start);
    [ready, start.elapsed()]
}

/// One prompt over each image state.
fn over<'a>(images: &'a [Arc<ImageState>], prompt: &'a [u32]) -> Vec<PrefillItem<'a>> {
    images
        .iter()
        .map(|image| PrefillItem { image, prompt })
        .collect()
}

/// A thread of its own for next-step motion queries, as the server's
/// `--next-motion-thread` runs them beside the model thread: it prefills and
/// decodes the motion queries over the image states it is sent, then says so.
struct MotionBeside {
    tx: mpsc::Sender<(Vec<Arc<ImageState>>, mpsc::Sender<()>)>,
}

impl MotionBeside {
    fn start(policy: Arc<Policy>) -> Self {
        let pool = side_model_thread("bench-next-motion").unwrap();
        let (tx, rx) = mpsc::channel::<(Vec<Arc<ImageState>>, mpsc::Sender<()>)>();
        std::thread::spawn(move || {
            pool.install(move || {
                let prompt = policy.motion_prompt(TASK).unwrap();
                for (images, done) in rx {
                    let kinds = vec![QueryKind::Motion; images.len()];
                    decode_all(&policy, &over(&images, &prompt), &kinds, Instant::now());
                    let _ = done.send(());
                }
            })
        });
        Self { tx }
    }

    /// Decodes the motions over `images`; the receiver hears when they are done.
    fn submit(&self, images: Vec<Arc<ImageState>>) -> mpsc::Receiver<()> {
        let (done, finished) = mpsc::channel();
        self.tx.send((images, done)).unwrap();
        finished
    }
}

/// An async step as the server runs it with a next-motion thread: the frames
/// encoded, their motion queries sent to `beside`, the actions decoded here
/// meanwhile. Returns the time until every action is ready and until the
/// motions are done too.
fn async_step_motion_beside(
    policy: &Policy,
    frames: &[Tensor],
    beside: &MotionBeside,
) -> [Duration; 2] {
    let start = Instant::now();
    let images = policy
        .encode_pixels(frames, &policy.zero_states(frames.len()))
        .unwrap();
    let motions_done = beside.submit(images.clone());
    let action = policy.action_prompt(TASK, PREVIOUS_MOTION).unwrap();
    let kinds = vec![QueryKind::Action; frames.len()];
    let ready = decode_all(policy, &over(&images, &action), &kinds, start);
    motions_done.recv().unwrap();
    [ready, start.elapsed()]
}

fn timed(f: impl FnOnce()) -> Duration {
    let t = Instant::now();
    f();
    t.elapsed()
}

/// Async without sharing: each query encodes its own copy of the frame.
fn async_unshared(policy: &Policy, frames: &[Tensor]) {
    let doubled: Vec<Tensor> = frames.iter().flat_map(|f| [f.clone(), f.clone()]).collect();
    let images = policy
        .encode_pixels(&doubled, &policy.zero_states(doubled.len()))
        .unwrap();
    let action = policy.action_prompt(TASK, PREVIOUS_MOTION).unwrap();
    let motion = policy.motion_prompt(TASK).unwrap();
    let queries: Vec<(QueryKind, &Arc<ImageState>, Vec<u32>)> = images
        .chunks(2)
        .flat_map(|pair| {
            [
                (QueryKind::Action, &pair[0], action.clone()),
                (QueryKind::Motion, &pair[1], motion.clone()),
            ]
        })
        .collect();
    policy.run_queries(&queries).unwrap();
}

fn prefill_all(policy: &Policy, items: &[PrefillItem]) -> Vec<Arc<PrefilledQuery>> {
    let prefilled = policy.model.prefill(items).unwrap();
    prefilled.into_iter().map(Arc::new).collect()
}

/// A motion query decoded token by token, and the same query's draft (the
/// phrase it decodes to) checked in one pass, interleaved.
fn motion_decoding_rows(
    policy: &Policy,
    images: &[Arc<ImageState>],
    prompt: &[u32],
    threads: usize,
) -> [Row; 2] {
    let prefilled = prefill_all(policy, &over(images, prompt));
    let decode = || {
        let jobs = prefilled
            .iter()
            .map(|q| (QueryKind::Motion, q.clone()))
            .collect();
        decode_greedy(&policy.model, &policy.constraints, jobs, false).unwrap()
    };
    let phrases: Vec<Vec<u32>> = decode().into_iter().map(|f| f.tokens).collect();
    let drafts: Vec<MotionDraft> = prefilled
        .iter()
        .zip(&phrases)
        .map(|(q, phrase)| MotionDraft {
            query: q,
            draft: phrase,
        })
        .collect();
    let [step_by_step, checked] = medians(|| {
        let stepped = timed(|| {
            decode();
        });
        let checked = timed(|| {
            let verdicts =
                verify_motion_drafts(&policy.model, &policy.constraints, &drafts).unwrap();
            assert!(
                verdicts.iter().all(Option::is_some),
                "the decoded phrase passes"
            );
        });
        [stepped, checked]
    });
    let row = |what: &str, time| Row {
        threads,
        what: what.into(),
        batch: images.len(),
        time,
        flops: None,
        vs_flat: None,
    };
    [
        row("motion rows: decode to <eos>", step_by_step),
        row("motion rows: draft check, one pass", checked),
    ]
}

fn main() {
    let most = default_threads();
    let thread_counts: Vec<usize> = if most > 1 { vec![1, most] } else { vec![1] };
    let policy = Arc::new(
        load_policy_dir(rth_models::DEFAULT_CHECKPOINT_DIR.as_ref(), &Device::Cpu).unwrap(),
    );
    let arch = policy
        .model
        .tabletop()
        .expect("the bench runs the tabletop model")
        .config()
        .clone();
    let motion_prompt = policy.motion_prompt(TASK).unwrap();
    let action_prompt = policy.action_prompt(TASK, PREVIOUS_MOTION).unwrap();
    let action_dims = policy.actions.space().len();
    let mut rows: Vec<Row> = Vec::new();

    let only: Option<String> = std::env::args()
        .skip(1)
        .find(|a| a == "ops" || a == "steps");
    let mut motion_tokens = 0;
    for &threads in &thread_counts {
        let pool = model_thread_pool(threads).unwrap();
        // As the server's `--next-motion-thread auto`: only with a core to spare.
        let beside = (threads < most).then(|| MotionBeside::start(policy.clone()));
        pool.install(|| {
            for &b in BATCHES.iter().filter(|_| only.as_deref() != Some("steps")) {
                let frames = pixels(&policy, b);
                let stacked = Tensor::stack(&frames, 0).unwrap();
                let states = (arch.state_dim > 0).then(|| {
                    Tensor::zeros((b, arch.state_dim), candle_core::DType::F32, &Device::Cpu)
                        .unwrap()
                });
                rows.push(Row {
                    threads,
                    what: "encode (ViT + image positions)".into(),
                    batch: b,
                    time: median(|| {
                        policy
                            .model
                            .encode_images(&stacked, states.as_ref())
                            .unwrap();
                    }),
                    flops: Some(b as f64 * arch.encode_flops()),
                    vs_flat: None,
                });
                let images = policy
                    .model
                    .encode_images(&stacked, states.as_ref())
                    .unwrap();
                let items: Vec<PrefillItem> = images
                    .iter()
                    .map(|image| PrefillItem {
                        image,
                        prompt: &action_prompt,
                    })
                    .collect();
                rows.push(Row {
                    threads,
                    what: format!("prefill ({}-token prompt)", action_prompt.len()),
                    batch: b,
                    time: median(|| {
                        policy.model.prefill(&items).unwrap();
                    }),
                    flops: Some(b as f64 * arch.prefill_flops(action_prompt.len())),
                    vs_flat: None,
                });
                let prefilled = prefill_all(&policy, &items);
                let cross = arch.image_tokens() + action_prompt.len();
                let decode_flops: f64 =
                    (1..=action_dims).map(|c| arch.decode_flops(c, cross)).sum();
                let whole = median(|| {
                    let jobs = prefilled
                        .iter()
                        .map(|q| (QueryKind::Action, q.clone()))
                        .collect();
                    decode_greedy(&policy.model, &policy.constraints, jobs, false).unwrap();
                });
                rows.push(Row {
                    threads,
                    what: "decode step (action rows)".into(),
                    batch: b,
                    time: whole / action_dims as u32,
                    flops: Some(b as f64 * decode_flops / action_dims as f64),
                    vs_flat: None,
                });
                rows.extend(motion_decoding_rows(
                    &policy,
                    &images,
                    &motion_prompt,
                    threads,
                ));
            }
            motion_tokens = {
                let image = policy
                    .encode_pixels(&pixels(&policy, 1), &policy.zero_states(1))
                    .unwrap();
                let q = vec![(QueryKind::Motion, &image[0], motion_prompt.clone())];
                policy.run_queries(&q).unwrap()[0].tokens.len()
            };

            for &n in BATCHES.iter().filter(|_| only.as_deref() != Some("ops")) {
                let frames = pixels(&policy, n);
                // Interleaved round-robin: every round runs each mode once, so
                // no ratio is taken across a drift of the machine's speed.
                let [flat, sync, ready, total, first_ready, first_total, unshared, serial, beside_ready, beside_total] =
                    medians(|| {
                        let flat = timed(|| step(&policy, &frames, StepMode::Flat));
                        let sync = timed(|| step(&policy, &frames, StepMode::Sync));
                        let [ready, total] = async_step_latency(&policy, &frames, false);
                        let [first_ready, first_total] = async_step_latency(&policy, &frames, true);
                        let unshared = timed(|| async_unshared(&policy, &frames));
                        let serial = timed(|| {
                            for f in &frames {
                                step(&policy, std::slice::from_ref(f), StepMode::Async);
                            }
                        });
                        let [beside_ready, beside_total] = match &beside {
                            Some(b) => async_step_motion_beside(&policy, &frames, b),
                            None => [Duration::ZERO; 2],
                        };
                        [
                            flat,
                            sync,
                            ready,
                            total,
                            first_ready,
                            first_total,
                            unshared,
                            serial,
                            beside_ready,
                            beside_total,
                        ]
                    });
                for (what, time) in [
                    ("step: flat", flat),
                    ("step: sync (2 rounds)", sync),
                    ("step: async, action ready", ready),
                    ("step: async, next motion ready", total),
                    ("step: async action first, action", first_ready),
                    ("step: async action first, motion", first_total),
                    ("step: async, image not shared", unshared),
                    ("step: async, one robot at a time", serial),
                    ("step: async, motion beside, action", beside_ready),
                    ("step: async, motion beside, motion", beside_total),
                ]
                .into_iter()
                .filter(|(what, _)| beside.is_some() || !what.contains("beside"))
                {
                    rows.push(Row {
                        threads,
                        what: what.into(),
                        batch: n,
                        time,
                        flops: None,
                        vs_flat: Some(time.as_secs_f64() / flat.as_secs_f64()),
                    });
                }
            }
        });
    }

    println!(
        "checkpoint {} (trained: {}), width {}, {} image tokens; medians of >= 9 runs",
        policy.config.name,
        policy.config.trained,
        arch.width,
        arch.image_tokens()
    );
    println!(
        "| {:>7} | {:<34} | {:>5} | {:>10} | {:>12} | {:>8} | {:>7} |",
        "threads", "what", "batch", "median ms", "ms per item", "GFLOP/s", "vs flat"
    );
    println!(
        "|{:->9}|{:-<36}|{:->7}|{:->12}|{:->14}|{:->10}|{:->9}|",
        "", "", "", "", "", "", ""
    );
    for r in &rows {
        let gflops = r.flops.map_or("".into(), |f| {
            format!("{:.1}", f / r.time.as_secs_f64() / 1e9)
        });
        let vs = r.vs_flat.map_or("".into(), |v| format!("{v:.2}x"));
        println!(
            "| {:>7} | {:<34} | {:>5} | {:>10.3} | {:>12.3} | {:>8} | {:>7} |",
            r.threads,
            r.what,
            r.batch,
            ms(r.time),
            ms(r.time) / r.batch as f64,
            gflops,
            vs
        );
    }
    if motion_tokens > 0 {
        let flat_prompt = policy.flat_prompt(TASK).unwrap().len();
        let cross = |p: usize| arch.image_tokens() + p;
        let decode = |steps: usize, p: usize| -> f64 {
            (1..=steps).map(|c| arch.decode_flops(c, cross(p))).sum()
        };
        let flat = arch.encode_flops()
            + arch.prefill_flops(flat_prompt)
            + decode(action_dims, flat_prompt);
        let asynchronous = arch.encode_flops()
            + arch.prefill_flops(action_prompt.len())
            + arch.prefill_flops(motion_prompt.len())
            + decode(action_dims, action_prompt.len())
            + decode(motion_tokens + 1, motion_prompt.len());
        println!(
            "FLOPs per robot step: flat {:.1} M, async {:.1} M (ratio {:.3}; this checkpoint's motion query decodes {motion_tokens} words + <eos> for the benchmark task)",
            flat / 1e6,
            asynchronous / 1e6,
            asynchronous / flat
        );
        print_ceiling(&rows, flat);
    }
}

/// Flat steps/s at 16 robots against the machine's ceiling: the fastest
/// GFLOP/s any model call reached in this run over one flat step's FLOPs.
fn print_ceiling(rows: &[Row], flat_flops: f64) {
    for threads in [1, 2] {
        let peak = rows
            .iter()
            .filter(|r| r.threads == threads)
            .filter_map(|r| Some(r.flops? / r.time.as_secs_f64()))
            .fold(0.0, f64::max);
        let flat16 = rows
            .iter()
            .find(|r| r.threads == threads && r.batch == 16 && r.what == "step: flat");
        if let (Some(flat16), true) = (flat16, peak > 0.0) {
            let steps_per_s = 16.0 / flat16.time.as_secs_f64();
            let ceiling = peak / flat_flops;
            println!(
                "{threads} thread(s): flat at 16 robots {steps_per_s:.0} steps/s; ceiling {ceiling:.0} steps/s (peak {:.1} GFLOP/s of this run / {:.1} MFLOP a step): {:.2} of it",
                peak / 1e9,
                flat_flops / 1e6,
                steps_per_s / ceiling
            );
        }
    }
}
