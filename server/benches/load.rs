//! Load benchmark: `cargo bench -p rth-server`.
//!
//! Starts the server in this process on 127.0.0.1 (embedded checkpoint,
//! named in the table's title with whether it is trained; 1 model thread) and drives it over real gRPC with N concurrent synthetic
//! sessions (N = 1, 4, 16, 64), each stepping a fixed number of times, for
//! each mode. Prints one table: steps/s, client-side p50/p95/p99 step latency,
//! mean decode batch size, and async/flat latency at the same N.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use rth_proto::v1 as pb;
use rth_proto::v1::policy_client::PolicyClient;
use rth_server::config::ServerConfig;

const SESSIONS: [usize; 4] = [1, 4, 16, 64];
const FRAME: &[u8] = include_bytes!("../../models/tests/fixtures/tabletop.png");

struct Run {
    steps_per_s: f64,
    latencies_ms: Vec<f64>,
    mean_batch: f64,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() as f64 - 1.0) * p).round() as usize]
}

async fn drive(
    addr: &str,
    sessions: usize,
    steps: usize,
    mode: pb::QueryingMode,
    tag: &str,
) -> Run {
    let client = PolicyClient::connect(addr.to_string()).await.unwrap();
    let start = Instant::now();
    let mut tasks = Vec::new();
    for s in 0..sessions {
        let mut c = client.clone();
        let session_id = format!("{tag}-{s}");
        tasks.push(tokio::spawn(async move {
            let mut out = Vec::new();
            for _ in 0..steps {
                let req = pb::StepRequest {
                    session_id: session_id.clone(),
                    task: "pick the red cube".into(),
                    frame: Some(pb::Frame {
                        image: Some(pb::frame::Image::Encoded(FRAME.to_vec())),
                    }),
                    mode: mode as i32,
                    ..Default::default()
                };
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
        latencies_ms: latencies,
        mean_batch: batch_sum / batch_n.max(1.0),
    }
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let dir = std::env::temp_dir().join(format!("rth-load-{}", std::process::id()));
    let mut cfg = ServerConfig::for_tests(dir.join("corrections.rthc"));
    cfg.queue_capacity = 1024;
    cfg.default_deadline_ms = 30_000;
    // Latency under load is the measurement here: admit everything.
    cfg.max_queue_wait_ms = 30_000;
    let server = rth_server::start(cfg.clone()).await.unwrap();
    server.wait_ready(Duration::from_secs(60)).await.unwrap();
    let addr = format!("http://{}", server.grpc_addr);
    let model = PolicyClient::connect(addr.clone())
        .await
        .unwrap()
        .get_model(pb::GetModelRequest {})
        .await
        .unwrap()
        .into_inner();
    let modes = [
        ("flat", pb::QueryingMode::Flat),
        ("async", pb::QueryingMode::Async),
        ("sync", pb::QueryingMode::Sync),
    ];
    let mut p50: HashMap<(&str, usize), f64> = HashMap::new();
    let mut rows = Vec::new();
    for &n in &SESSIONS {
        let steps = if n >= 64 { 8 } else { 20 };
        for (name, mode) in modes {
            // One warm-up step per session so async runs in its steady state (t > 0).
            drive(&addr, n, 1, mode, &format!("{name}-{n}")).await;
            let run = drive(&addr, n, steps, mode, &format!("{name}-{n}")).await;
            let l = &run.latencies_ms;
            p50.insert((name, n), percentile(l, 0.5));
            rows.push((
                n,
                name,
                run.steps_per_s,
                percentile(l, 0.5),
                percentile(l, 0.95),
                percentile(l, 0.99),
                run.mean_batch,
                l.len(),
            ));
        }
    }
    server.shutdown().await;
    let _ = std::fs::remove_dir_all(&dir);
    println!(
        "rth-server over gRPC on 127.0.0.1, embedded checkpoint {} ({}), {} model thread(s), max batch {}, max wait {} ms",
        model.name,
        if model.trained == Some(true) { "trained" } else { "UNTRAINED" },
        cfg.threads,
        cfg.max_batch,
        cfg.max_wait_ms
    );
    println!("| sessions | mode  | steps | steps/s | p50 ms | p95 ms | p99 ms | mean batch | p50 vs flat |");
    println!("|---------:|-------|------:|--------:|-------:|-------:|-------:|-----------:|------------:|");
    for (n, name, sps, a, b, c, batch, count) in rows {
        println!(
            "| {n:>8} | {name:<5} | {count:>5} | {sps:>7.1} | {a:>6.1} | {b:>6.1} | {c:>6.1} | {batch:>10.1} | {:>10.2}x |",
            a / p50[&("flat", n)]
        );
    }
}
