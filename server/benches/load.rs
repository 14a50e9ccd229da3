//! Load benchmark: `cargo bench -p rth-server --bench load`.
//!
//! Starts the server in this process on 127.0.0.1 (embedded checkpoint,
//! named in the table's title with whether it is trained; 1 model thread) and
//! drives it over real gRPC with N concurrent synthetic sessions, closed loop
//! (N = 1, 4, 16, 64: each session steps again as soon as it has its reply),
//! and with 8 and 16 sessions paced at 10 Hz (real arrivals). The machine's speed
//! drifts, so the modes are measured interleaved: every round runs each mode
//! once, and the table gives medians over rounds (steps/s, client-side
//! p50/p99) with each mode's p50 over flat's taken within a round. Async rows
//! also give the share of steps whose previous motion was ready when the step
//! arrived (from `rth_motion_waits_total`, where the server has it) and how long
//! the others waited for it, on average (from `rth_motion_wait_seconds`).
//! At one closed-loop robot each round also alternates flat steps over gRPC
//! with flat steps on the model alone (same checkpoint, frame, state and
//! thread count) for the end-to-end over model-only ratio, and with async
//! steps, and splits the server's part of both by the timings in its replies.
//! Arguments pick scenarios by label: `cargo bench -p rth-server --bench load -- 10hz 1closed`;
//! `RTH_MODEL_THREADS` and `RTH_MAX_BATCH` set the engine as they do the server's.

mod common;

use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use rth_models::{Policy, StepInput, StepMode};
use rth_proto::v1 as pb;
use rth_proto::v1::policy_client::PolicyClient;
use rth_server::config::ServerConfig;

const CLOSED_LOOP: [usize; 4] = [1, 4, 16, 64];
const PACED_ROBOTS: [usize; 2] = [8, 16];
const PACED_PERIOD: Duration = Duration::from_millis(100);
const ROUNDS: usize = 5;
const MODES: [(&str, pb::QueryingMode); 3] = [
    ("flat", pb::QueryingMode::Flat),
    ("async", pb::QueryingMode::Async),
    ("sync", pb::QueryingMode::Sync),
];

#[derive(Clone, Copy)]
enum Arrivals {
    ClosedLoop,
    Paced(Duration),
}

struct Run {
    steps_per_s: f64,
    p50_ms: f64,
    p99_ms: f64,
    mean_batch: f64,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() as f64 - 1.0) * p).round() as usize]
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    percentile(&v, 0.5)
}

async fn drive(
    client: &PolicyClient<tonic::transport::Channel>,
    sessions: usize,
    steps: usize,
    mode: pb::QueryingMode,
    arrivals: Arrivals,
    tag: &str,
) -> Run {
    let start = Instant::now();
    let mut tasks = Vec::new();
    for s in 0..sessions {
        let mut c = client.clone();
        let session_id = format!("{tag}-{s}");
        tasks.push(tokio::spawn(async move {
            let mut out = Vec::new();
            // Paced robots start spread over one period, as independent robots would.
            let mut next = Instant::now();
            if let Arrivals::Paced(period) = arrivals {
                next += period.mul_f64(s as f64 / sessions as f64);
            }
            for _ in 0..steps {
                if let Arrivals::Paced(period) = arrivals {
                    tokio::time::sleep_until(next.into()).await;
                    next += period;
                }
                let req = common::step_request(&session_id, "", mode);
                let t = Instant::now();
                let r = c.step(req).await.expect("step").into_inner();
                let batches = r.timings.unwrap_or_default().batch_sizes;
                out.push((t.elapsed().as_secs_f64() * 1e3, batches));
            }
            out
        }));
    }
    let mut latencies = Vec::new();
    let mut batch_sum = 0.0;
    let mut batch_n = 0.0;
    for t in tasks {
        for (ms, batches) in t.await.unwrap() {
            latencies.push(ms);
            batch_sum += batches.iter().map(|&b| b as f64).sum::<f64>();
            batch_n += batches.len() as f64;
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    latencies.sort_by(|a, b| a.total_cmp(b));
    Run {
        steps_per_s: latencies.len() as f64 / elapsed,
        p50_ms: percentile(&latencies, 0.5),
        p99_ms: percentile(&latencies, 0.99),
        mean_batch: batch_sum / batch_n.max(1.0),
    }
}

/// One flat step of one robot on the model alone (encode, prefill, decode; no
/// frame decoding, no network), on a pool of `threads` like the server's.
fn model_only_flat_step(policy: &Policy, pool: &rayon::ThreadPool, pixels: &Tensor) -> f64 {
    pool.install(|| {
        let t = Instant::now();
        let images = policy
            .encode_pixels(std::slice::from_ref(pixels), &[common::HOME_STATE.to_vec()])
            .unwrap();
        let input = StepInput {
            image: &images[0],
            task: "pick the red cube",
            previous_motion: None,
        };
        policy.step(&[input], StepMode::Flat).unwrap();
        t.elapsed().as_secs_f64() * 1e3
    })
}

/// Where one robot's steps of one mode spend their time, by the timings in
/// the server's replies, milliseconds per step.
#[derive(Default)]
struct ServerSplit {
    client: Vec<f64>,
    /// Client latency minus the server's own total: gRPC, HTTP/2 and the network stack.
    transport: Vec<f64>,
    /// The server's total minus queue wait and model time: validation, frame decoding, replies.
    handling: Vec<f64>,
    queue: Vec<f64>,
    model: Vec<f64>,
}

impl ServerSplit {
    /// One step of `mode` over gRPC; its client-measured milliseconds.
    async fn step(
        &mut self,
        client: &mut PolicyClient<tonic::transport::Channel>,
        session: &str,
        mode: pb::QueryingMode,
    ) -> f64 {
        let req = common::step_request(session, "", mode);
        let t = Instant::now();
        let reply = client.step(req).await.expect("step").into_inner();
        let client_ms = t.elapsed().as_secs_f64() * 1e3;
        let timings = reply.timings.unwrap_or_default();
        self.client.push(client_ms);
        self.transport.push(client_ms - timings.total_ms);
        self.handling
            .push(timings.total_ms - timings.queue_wait_ms - timings.model_ms);
        self.queue.push(timings.queue_wait_ms);
        self.model.push(timings.model_ms);
        client_ms
    }
}

/// Where one robot's step spends its time beyond the model, and what an async
/// step adds to a flat one, milliseconds per step.
#[derive(Default)]
struct Overhead {
    flat: ServerSplit,
    /// Async steps, each beside a flat step of its own (not the one paired
    /// with the model alone, so that they do not change what runs just
    /// before an end-to-end pair).
    asynchronous: ServerSplit,
    flat_beside_async: ServerSplit,
    model_alone: Vec<f64>,
    ratio: Vec<f64>,
    async_over_flat: Vec<f64>,
    /// A `GetModel` call's round trip right after the model-alone step (a
    /// step's length in which the server's threads slept, as they do during
    /// every step): the gRPC floor of any call, wake-ups included.
    empty_call: Vec<f64>,
    /// The same call right after another one, with every thread still awake:
    /// what is left without the wake-ups.
    empty_call_back_to_back: Vec<f64>,
    /// Decoding the frame into model input, timed on its own.
    frame_decoding: Vec<f64>,
}

impl Overhead {
    /// `pairs` rounds of a flat step over gRPC and the same step on the model
    /// alone (same frame and state), then an async step and a flat step over
    /// gRPC, so each ratio is taken within the same moment.
    async fn measure(
        &mut self,
        client: &PolicyClient<tonic::transport::Channel>,
        policy: &Policy,
        pool: &rayon::ThreadPool,
        pixels: &Tensor,
        pairs: usize,
    ) {
        let mut c = client.clone();
        for _ in 0..pairs {
            let flat_ms = self
                .flat
                .step(&mut c, "overhead", pb::QueryingMode::Flat)
                .await;
            let alone = model_only_flat_step(policy, pool, pixels);
            self.model_alone.push(alone);
            self.ratio.push(flat_ms / alone);
            for calls in [&mut self.empty_call, &mut self.empty_call_back_to_back] {
                let t = Instant::now();
                c.get_model(pb::GetModelRequest {})
                    .await
                    .expect("get model");
                calls.push(t.elapsed().as_secs_f64() * 1e3);
            }
            let t = Instant::now();
            policy
                .frame_pixels(rth_models::Frame::Encoded(common::FRAME))
                .unwrap();
            self.frame_decoding.push(t.elapsed().as_secs_f64() * 1e3);
            let async_ms = self
                .asynchronous
                .step(&mut c, "overhead-async", pb::QueryingMode::Async)
                .await;
            let flat_ms = self
                .flat_beside_async
                .step(&mut c, "overhead-beside-async", pb::QueryingMode::Flat)
                .await;
            self.async_over_flat.push(async_ms / flat_ms);
        }
    }

    fn print(self) {
        let (flat, asynchronous) = (self.flat, self.asynchronous);
        println!(
            "1 robot, flat, {} alternating pairs: server p50 {:.2} ms over gRPC, model alone {:.2} ms; end-to-end / model-only {:.2} (median of pair ratios)",
            self.ratio.len(),
            median(flat.client),
            median(self.model_alone),
            median(self.ratio),
        );
        println!(
            "  server's model time {:.2} ms, queue wait {:.3} ms, validation/decoding/reply {:.3} ms (frame decoding alone {:.3}), gRPC and transport {:.3} ms (an empty GetModel call {:.3}, {:.3} right after another); medians",
            median(flat.model),
            median(flat.queue),
            median(flat.handling),
            median(self.frame_decoding),
            median(flat.transport),
            median(self.empty_call),
            median(self.empty_call_back_to_back),
        );
        println!(
            "1 robot, async and flat steps in the same rounds: p50 {:.2} against {:.2} ms, {:.2}x flat (median of pair ratios); server's model time {:.2} against {:.2} ms, validation/decoding/reply {:.3} against {:.3} ms, gRPC and transport {:.3} against {:.3} ms; medians",
            median(asynchronous.client),
            median(self.flat_beside_async.client),
            median(self.async_over_flat),
            median(asynchronous.model),
            median(self.flat_beside_async.model),
            median(asynchronous.handling),
            median(self.flat_beside_async.handling),
            median(asynchronous.transport),
            median(self.flat_beside_async.transport),
        );
    }
}

/// `rth_motion_waits_total` by outcome, when the server exports it.
/// Two outcomes of a counter labelled by `outcome`, as `/metrics` has them now.
async fn outcomes(metrics_url: &str, counter: &str, outcomes: [&str; 2]) -> Option<(f64, f64)> {
    let text = reqwest::get(metrics_url).await.ok()?.text().await.ok()?;
    let count = |outcome: &str| {
        text.lines()
            .find(|l| l.starts_with(&format!("{counter}{{outcome=\"{outcome}\"}}")))
            .and_then(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
    };
    Some((count(outcomes[0])?, count(outcomes[1])?))
}

/// Async steps whose previous motion was ready, and those that waited for it.
async fn motion_waits(metrics_url: &str) -> Option<(f64, f64)> {
    outcomes(metrics_url, "rth_motion_waits_total", ["ready", "waited"]).await
}

/// Seconds that async steps have waited for their previous motion, summed
/// (`rth_motion_wait_seconds`, where a step that found it ready adds 0).
async fn motion_wait_seconds(metrics_url: &str) -> Option<f64> {
    let text = reqwest::get(metrics_url).await.ok()?.text().await.ok()?;
    text.lines()
        .find_map(|l| l.strip_prefix("rth_motion_wait_seconds_sum "))
        .and_then(|v| v.trim().parse().ok())
}

/// Motion drafts accepted and rejected.
async fn motion_drafts(metrics_url: &str) -> Option<(f64, f64)> {
    outcomes(
        metrics_url,
        "rth_motion_drafts_total",
        ["accepted", "rejected"],
    )
    .await
}

/// What each counter of a pair added between two readings.
fn added_between(before: Option<(f64, f64)>, after: Option<(f64, f64)>) -> Option<(f64, f64)> {
    let (b, a) = (before?, after?);
    Some((a.0 - b.0, a.1 - b.1))
}

struct Row {
    label: String,
    mode: &'static str,
    steps: usize,
    steps_per_s: Vec<f64>,
    p50: Vec<f64>,
    p99: Vec<f64>,
    batch: Vec<f64>,
    vs_flat: Vec<f64>,
    motion_ready: Option<f64>,
    /// Mean milliseconds a step waited for its previous motion, over the steps that waited.
    motion_wait_ms: Option<f64>,
    /// Motion drafts accepted and rejected, summed over rounds.
    drafts: (f64, f64),
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let dir = std::env::temp_dir().join(format!("rth-load-{}", std::process::id()));
    let mut cfg = ServerConfig::for_tests(dir.join("corrections.rthc"));
    cfg.queue_capacity = 1024;
    cfg.default_deadline_ms = 30_000;
    // Latency under load is the measurement here: admit everything.
    cfg.max_queue_wait_ms = 30_000;
    cfg.max_sessions = 100_000;
    // The server's own variables pick the engine's threads and batch here too.
    for (var, field) in [
        ("RTH_MODEL_THREADS", &mut cfg.threads),
        ("RTH_MAX_BATCH", &mut cfg.max_batch),
    ] {
        if let Ok(value) = std::env::var(var) {
            *field = value
                .parse()
                .unwrap_or_else(|_| panic!("{var} must be a whole number, got {value:?}"));
        }
    }
    let server = rth_server::start(cfg.clone()).await.unwrap();
    server.wait_ready(Duration::from_secs(60)).await.unwrap();
    let addr = format!("http://{}", server.grpc_addr);
    let metrics_url = format!("http://{}/metrics", server.http_addr);
    let client = PolicyClient::connect(addr.clone()).await.unwrap();
    let model = client
        .clone()
        .get_model(pb::GetModelRequest {})
        .await
        .unwrap()
        .into_inner();
    let mut scenarios: Vec<(String, usize, usize, Arrivals)> = CLOSED_LOOP
        .iter()
        .map(|&n| {
            // One robot's p50 over 8 steps swung by 10 % between runs here.
            let steps = match n {
                1 => 40,
                n if n >= 64 => 4,
                _ => 8,
            };
            (format!("{n} closed loop"), n, steps, Arrivals::ClosedLoop)
        })
        .collect();
    for n in PACED_ROBOTS {
        scenarios.push((
            format!("{n} at 10 Hz"),
            n,
            20,
            Arrivals::Paced(PACED_PERIOD),
        ));
    }
    // `cargo bench --bench load -- 10hz` runs the scenarios whose label has "10hz".
    let only: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .map(|a| a.to_lowercase())
        .collect();
    scenarios.retain(|(label, ..)| {
        let label = label.to_lowercase().replace(' ', "");
        only.is_empty() || only.iter().any(|o| label.contains(o))
    });
    // The model alone, for the end-to-end over model-only ratio at one robot.
    let policy =
        rth_models::load_policy(&rth_server::embedded::default_checkpoint(), &Device::Cpu).unwrap();
    let pool = rth_models::threads::model_thread_pool(cfg.threads).unwrap();
    let pixels = policy
        .frame_pixels(rth_models::Frame::Encoded(common::FRAME))
        .unwrap();
    model_only_flat_step(&policy, &pool, &pixels);
    let mut overhead = Overhead::default();
    let mut rows = Vec::new();
    for (label, n, steps, arrivals) in scenarios {
        let mut runs: Vec<Row> = MODES
            .iter()
            .map(|(name, _)| Row {
                label: label.clone(),
                mode: name,
                steps: 0,
                steps_per_s: vec![],
                p50: vec![],
                p99: vec![],
                batch: vec![],
                vs_flat: vec![],
                motion_ready: None,
                motion_wait_ms: None,
                drafts: (0.0, 0.0),
            })
            .collect();
        let mut ready = (0.0, 0.0);
        let mut waited_s = 0.0;
        for round in 0..ROUNDS {
            let mut flat_p50 = f64::NAN;
            for (i, (name, mode)) in MODES.iter().enumerate() {
                let tag = format!("{label}-{name}-{round}").replace(' ', "_");
                // One warm-up step per session so async runs in its steady state (t > 0).
                drive(&client, n, 1, *mode, Arrivals::ClosedLoop, &tag).await;
                let before = motion_waits(&metrics_url).await;
                let wait_before = motion_wait_seconds(&metrics_url).await;
                let drafts_before = motion_drafts(&metrics_url).await;
                let run = drive(&client, n, steps, *mode, arrivals, &tag).await;
                if let (Some(d), "async") = (
                    added_between(before, motion_waits(&metrics_url).await),
                    *name,
                ) {
                    ready.0 += d.0;
                    ready.1 += d.1;
                    if let (Some(b), Some(a)) =
                        (wait_before, motion_wait_seconds(&metrics_url).await)
                    {
                        waited_s += a - b;
                    }
                }
                if let Some(d) = added_between(drafts_before, motion_drafts(&metrics_url).await) {
                    runs[i].drafts.0 += d.0;
                    runs[i].drafts.1 += d.1;
                }
                if *name == "flat" {
                    flat_p50 = run.p50_ms;
                    if n == 1 && matches!(arrivals, Arrivals::ClosedLoop) {
                        overhead
                            .measure(&client, &policy, &pool, &pixels, steps)
                            .await;
                    }
                }
                let row = &mut runs[i];
                row.steps += n * steps;
                row.steps_per_s.push(run.steps_per_s);
                row.p50.push(run.p50_ms);
                row.p99.push(run.p99_ms);
                row.batch.push(run.mean_batch);
                row.vs_flat.push(run.p50_ms / flat_p50);
            }
        }
        if ready.0 + ready.1 > 0.0 {
            runs[1].motion_ready = Some(ready.0 / (ready.0 + ready.1));
        }
        if ready.1 > 0.0 {
            runs[1].motion_wait_ms = Some(waited_s / ready.1 * 1e3);
        }
        rows.extend(runs);
    }
    server.shutdown().await;
    let _ = std::fs::remove_dir_all(&dir);
    println!(
        "rth-server over gRPC on 127.0.0.1, embedded checkpoint {} ({}), {} model thread(s), max batch {}, max wait {} ms; medians over {ROUNDS} interleaved rounds",
        model.name,
        if model.trained == Some(true) { "trained" } else { "UNTRAINED" },
        cfg.threads,
        cfg.max_batch,
        cfg.max_wait_ms
    );
    println!("| robots | mode | steps | steps/s | p50 ms | p99 ms | mean batch | p50 vs flat | next motion ready | motion drafts accepted |");
    println!("|--------|------|------:|--------:|-------:|-------:|-----------:|------------:|------------------:|-----------------------:|");
    for r in rows {
        println!(
            "| {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.2}x | {} | {} |",
            r.label,
            r.mode,
            r.steps,
            median(r.steps_per_s),
            median(r.p50),
            median(r.p99),
            median(r.batch),
            median(r.vs_flat),
            match (r.motion_ready, r.motion_wait_ms) {
                (Some(s), Some(w)) => format!("{:.1} % (the rest waited {w:.2} ms)", s * 100.0),
                (Some(s), None) => format!("{:.1} %", s * 100.0),
                _ => "-".to_string(),
            },
            match r.drafts {
                (a, b) if a + b > 0.0 => format!("{:.1} %", 100.0 * a / (a + b)),
                _ => "-".to_string(),
            },
        );
    }
    if !overhead.ratio.is_empty() {
        overhead.print();
    }
}
