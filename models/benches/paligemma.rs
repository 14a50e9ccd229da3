//! PaliGemma backend benchmark, on any PaliGemma checkpoint directory, for N
//! robots batched: one async step with both queries (each frame through the
//! vision tower once, then its action and next-step motion queries prefilled
//! and decoded together, constrained), split by phase, whose rounds give the
//! steps/s; and how long the robots wait for their actions when the action
//! queries run first, as the server runs them. Loading time and resident
//! memory are reported too.
//!
//! `cargo bench -p rth-models --bench paligemma -- --checkpoint DIR
//! [--robots 1,4,16] [--rounds 5] [--threads 2] [--dtype f32] [--device cpu] [--json]`
//!
//! `models/benches/paligemma_vs_transformers.py` runs it beside
//! `transformers` on the same weights and prints both in one table.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::Tensor;
use rth_models::decoding::{decode_greedy, QueryKind};
use rth_models::threads::model_thread_pool;
use rth_models::{load_policy_dir_as, Policy, PrefillItem};

const TASK: &str = "pick the red cube";
const PREVIOUS_MOTION: &str = "move arm forward";

struct Args {
    checkpoint: PathBuf,
    robots: Vec<usize>,
    rounds: usize,
    threads: usize,
    dtype: String,
    device: String,
    json: bool,
}

fn args() -> Args {
    let mut a = Args {
        checkpoint: PathBuf::new(),
        robots: vec![1, 4, 16],
        rounds: 5,
        threads: 2,
        dtype: "f32".into(),
        device: "cpu".into(),
        json: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--checkpoint" => a.checkpoint = value().into(),
            "--robots" => {
                a.robots = value()
                    .split(',')
                    .map(|n| n.parse().expect("robots"))
                    .collect()
            }
            "--rounds" => a.rounds = value().parse().expect("rounds"),
            "--threads" => a.threads = value().parse().expect("threads"),
            "--dtype" => a.dtype = value(),
            "--device" => a.device = value(),
            "--json" => a.json = true,
            "--bench" => {}
            other => panic!("unknown argument {other}"),
        }
    }
    if a.checkpoint.as_os_str().is_empty() {
        eprintln!("usage: cargo bench -p rth-models --bench paligemma -- --checkpoint DIR (make one with models/scripts/make_paligemma_fixture.py --mid-size)");
        std::process::exit(2);
    }
    a
}

/// Resident memory of this process, from /proc (Linux), in bytes.
fn resident_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Frames of the model's size, a different one per robot.
fn frames(policy: &Policy, n: usize) -> Vec<Tensor> {
    let s = policy.config.image_size;
    (0..n)
        .map(|r| {
            let values: Vec<f32> = (0..3 * s * s)
                .map(|i| (((i * 31 + r * 97) % 255) as f32 / 127.5) - 1.0)
                .collect();
            Tensor::from_vec(values, (3, s, s), policy.model.device()).expect("shape")
        })
        .collect()
}

/// The times of one round's phases.
struct Round {
    /// Vision tower and projector, once per frame (shared by both queries).
    encode: Duration,
    /// Each query's prefix (image tokens, prompt) through Gemma.
    prefill: Duration,
    /// Constrained greedy decoding of all rows together.
    decode: Duration,
    tokens: usize,
}

impl Round {
    fn total(&self) -> Duration {
        self.encode + self.prefill + self.decode
    }
}

/// One async step for every robot: encode, then action + next-motion queries
/// prefilled and decoded in one batch.
fn async_round(policy: &Policy, pixels: &[Tensor]) -> Round {
    let t = Instant::now();
    let images = policy.encode_pixels(pixels, &[]).expect("encode");
    let encode = t.elapsed();
    let prompts: Vec<(QueryKind, Vec<u32>)> = vec![
        (
            QueryKind::Action,
            policy.action_prompt(TASK, PREVIOUS_MOTION).expect("prompt"),
        ),
        (
            QueryKind::Motion,
            policy.motion_prompt(TASK).expect("prompt"),
        ),
    ];
    let items: Vec<PrefillItem> = images
        .iter()
        .flat_map(|image| {
            prompts
                .iter()
                .map(move |(_, prompt)| PrefillItem { image, prompt })
        })
        .collect();
    let t = Instant::now();
    let prefilled = policy.model.prefill(&items).expect("prefill");
    let prefill = t.elapsed();
    let jobs = prefilled
        .into_iter()
        .zip(prompts.iter().cycle())
        .map(|(q, (kind, _))| (*kind, Arc::new(q)))
        .collect();
    let t = Instant::now();
    let done = decode_greedy(&policy.model, &policy.constraints, jobs, false).expect("decode");
    Round {
        encode,
        prefill,
        decode: t.elapsed(),
        tokens: done.iter().map(|f| f.tokens.len()).sum(),
    }
}

/// How long a robot waits for its action when the action query runs first
/// (as `rth-server` runs an async step: the next-step motion follows, beside
/// or after it): the frames encoded, then only their action queries.
fn action_first(policy: &Policy, pixels: &[Tensor]) -> Duration {
    let t = Instant::now();
    let images = policy.encode_pixels(pixels, &[]).expect("encode");
    let prompt = policy.action_prompt(TASK, PREVIOUS_MOTION).expect("prompt");
    let queries: Vec<_> = images
        .iter()
        .map(|image| (QueryKind::Action, image, prompt.clone()))
        .collect();
    policy.run_queries(&queries).expect("decode");
    t.elapsed()
}

fn main() {
    let a = args();
    let pool = model_thread_pool(a.threads).expect("threads");
    let before = resident_bytes().unwrap_or(0);
    let t = Instant::now();
    let dtype = rth_models::paligemma::parse_dtype(&a.dtype).expect("dtype");
    let device = rth_models::paligemma::parse_device(&a.device).expect("device");
    let policy = load_policy_dir_as(&a.checkpoint, dtype, &device).expect("load");
    let load = t.elapsed();
    let resident = resident_bytes().unwrap_or(0).saturating_sub(before);
    let info = policy.backend_info();
    let weight_bytes: u64 = std::fs::read_dir(&a.checkpoint)
        .expect("dir")
        .filter_map(|e| e.ok())
        .filter(|e| e.path().extension().is_some_and(|x| x == "safetensors"))
        .map(|e| e.metadata().map(|m| m.len()).unwrap_or(0))
        .sum();
    if a.json {
        println!(
            "{}",
            serde_json::json!({"impl": "rth", "what": "load", "seconds": load.as_secs_f64(),
                "resident_bytes": resident, "weight_file_bytes": weight_bytes,
                "parameters": info.parameters, "dtype": info.dtype})
        );
    } else {
        println!(
            "{}: {:.1} M parameters ({}), loaded in {:.2} s, resident {:.2} GB for {:.2} GB of weight files ({:.2}x), {} threads",
            policy.config.name,
            info.parameters as f64 / 1e6,
            info.dtype,
            load.as_secs_f64(),
            resident as f64 / 1e9,
            weight_bytes as f64 / 1e9,
            resident as f64 / weight_bytes.max(1) as f64,
            a.threads
        );
        println!("| robots | action ready, action first, ms | both queries, batched, ms | steps/s | encode ms | prefill ms | decode ms | tokens/round |");
        println!("|---|---|---|---|---|---|---|---|");
    }
    pool.install(|| {
        for &n in &a.robots {
            let pixels = frames(&policy, n);
            async_round(&policy, &pixels);
            let mut rounds: Vec<Round> = (0..a.rounds)
                .map(|_| async_round(&policy, &pixels))
                .collect();
            rounds.sort_by_key(Round::total);
            let mut firsts: Vec<Duration> = (0..a.rounds)
                .map(|_| action_first(&policy, &pixels))
                .collect();
            firsts.sort();
            let first = firsts[firsts.len() / 2];
            let r = &rounds[rounds.len() / 2];
            let ms = |d: Duration| d.as_secs_f64() * 1e3;
            let med = r.total().as_secs_f64();
            if a.json {
                println!(
                    "{}",
                    serde_json::json!({"impl": "rth", "robots": n, "round_ms": med * 1e3,
                        "steps_per_s": n as f64 / med, "action_first_ms": ms(first),
                        "encode_ms": ms(r.encode),
                        "prefill_ms": ms(r.prefill), "decode_ms": ms(r.decode), "tokens": r.tokens})
                );
            } else {
                println!(
                    "| {n} | {:.1} | {:.1} | {:.2} | {:.1} | {:.1} | {:.1} | {} |",
                    ms(first),
                    med * 1e3,
                    n as f64 / med,
                    ms(r.encode),
                    ms(r.prefill),
                    ms(r.decode),
                    r.tokens
                );
            }
        }
    });
}
