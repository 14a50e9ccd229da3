//! PaliGemma backend benchmark: one async robot step (a frame through the
//! vision tower once, then its action and next-step motion queries prefilled
//! and decoded together, constrained) for N robots batched, on any PaliGemma
//! checkpoint directory. Loading time and resident memory are reported too.
//!
//! `cargo bench -p rth-models --bench paligemma -- --checkpoint DIR
//! [--robots 1,4,16] [--rounds 5] [--threads 2] [--dtype f32] [--json]`
//!
//! `models/benches/paligemma_vs_transformers.py` runs it beside
//! `transformers` on the same weights and prints both in one table.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use rth_models::decoding::QueryKind;
use rth_models::threads::model_thread_pool;
use rth_models::{load_policy_dir_as, Policy};

const TASK: &str = "pick the red cube";
const PREVIOUS_MOTION: &str = "move arm forward";

struct Args {
    checkpoint: PathBuf,
    robots: Vec<usize>,
    rounds: usize,
    threads: usize,
    dtype: String,
    json: bool,
}

fn args() -> Args {
    let mut a = Args {
        checkpoint: PathBuf::new(),
        robots: vec![1, 4, 16],
        rounds: 5,
        threads: 2,
        dtype: "f32".into(),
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
            Tensor::from_vec(values, (3, s, s), &Device::Cpu).expect("shape")
        })
        .collect()
}

/// One async step for every robot: encode, then action + next-motion queries
/// prefilled and decoded in one batch. Returns (wall time, tokens decoded).
fn async_round(policy: &Policy, pixels: &[Tensor]) -> (Duration, usize) {
    let start = Instant::now();
    let images = policy.encode_pixels(pixels, &[]).expect("encode");
    let mut queries = Vec::with_capacity(2 * images.len());
    for image in &images {
        let action = policy.action_prompt(TASK, PREVIOUS_MOTION).expect("prompt");
        queries.push((QueryKind::Action, image, action));
        queries.push((
            QueryKind::Motion,
            image,
            policy.motion_prompt(TASK).expect("prompt"),
        ));
    }
    let done = policy.run_queries(&queries).expect("decode");
    (start.elapsed(), done.iter().map(|f| f.tokens.len()).sum())
}

fn main() {
    let a = args();
    let pool = model_thread_pool(a.threads).expect("threads");
    let before = resident_bytes().unwrap_or(0);
    let t = Instant::now();
    let dtype = rth_models::paligemma::parse_dtype(&a.dtype).expect("dtype");
    let policy = load_policy_dir_as(&a.checkpoint, dtype, &Device::Cpu).expect("load");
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
        println!("| robots | async step, median ms | steps/s | tokens/round |");
        println!("|---|---|---|---|");
    }
    pool.install(|| {
        for &n in &a.robots {
            let pixels = frames(&policy, n);
            async_round(&policy, &pixels);
            let mut times = vec![];
            let mut tokens = 0;
            for _ in 0..a.rounds {
                let (time, t) = async_round(&policy, &pixels);
                times.push(time);
                tokens = t;
            }
            times.sort();
            let med = times[times.len() / 2].as_secs_f64();
            if a.json {
                println!(
                    "{}",
                    serde_json::json!({"impl": "rth", "robots": n, "round_ms": med * 1e3,
                        "steps_per_s": n as f64 / med, "tokens": tokens})
                );
            } else {
                println!(
                    "| {n} | {:.1} | {:.2} | {tokens} |",
                    med * 1e3,
                    n as f64 / med
                );
            }
        }
    });
}
