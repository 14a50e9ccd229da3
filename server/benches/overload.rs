//! Overload benchmark: `cargo bench -p rth-server --bench overload`.
//!
//! Starts the server in this process on 127.0.0.1 (embedded checkpoint, one
//! model thread, default limits), measures its capacity with 16 closed-loop
//! async sessions, then offers 4× that rate open-loop (a new step every
//! 1/rate s, spread over rate/10 sessions, robots at 10 Hz, each step with
//! the default 2 s deadline)
//! for 5 s, and then probes one session every 20 ms until a step is as fast
//! as at capacity again. Prints what was admitted and how fast, what was
//! refused and with which retry hint, and how long recovery took.

mod common;

use std::time::{Duration, Instant};

use rth_proto::v1 as pb;
use rth_proto::v1::policy_client::PolicyClient;
use rth_server::config::ServerConfig;
use tonic::transport::Channel;

const OVERLOAD_FACTOR: f64 = 4.0;
const OVERLOAD_SECS: f64 = 5.0;

fn request(session: usize) -> pb::StepRequest {
    common::step_request(&format!("robot-{session}"), "", pb::QueryingMode::Async)
}

fn percentile(values: &mut [f64], p: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(|a, b| a.total_cmp(b));
    values[((values.len() as f64 - 1.0) * p).round() as usize]
}

/// Admitted steps/s, their latencies (ms) and the refusals of 16 closed-loop
/// sessions for `secs`; a refused session waits out the retry hint, as a
/// client should.
async fn capacity(client: &PolicyClient<Channel>, secs: f64) -> (f64, Vec<f64>, usize) {
    let until = Instant::now() + Duration::from_secs_f64(secs);
    let start = Instant::now();
    let tasks: Vec<_> = (0..16)
        .map(|s| {
            let mut c = client.clone();
            tokio::spawn(async move {
                let (mut out, mut refused) = (Vec::new(), 0);
                while Instant::now() < until {
                    let t = Instant::now();
                    match c.step(request(10_000 + s)).await {
                        Ok(_) => out.push(t.elapsed().as_secs_f64() * 1e3),
                        Err(status) if status.code() == tonic::Code::ResourceExhausted => {
                            refused += 1;
                            tokio::time::sleep(Duration::from_millis(
                                retry_hint(&status).unwrap_or(10),
                            ))
                            .await;
                        }
                        Err(status) => panic!("step at capacity: {status:?}"),
                    }
                }
                (out, refused)
            })
        })
        .collect();
    let (mut latencies, mut refused) = (Vec::new(), 0);
    for t in tasks {
        let (out, r) = t.await.unwrap();
        latencies.extend(out);
        refused += r;
    }
    (
        latencies.len() as f64 / start.elapsed().as_secs_f64(),
        latencies,
        refused,
    )
}

fn retry_hint(status: &tonic::Status) -> Option<u64> {
    status
        .metadata()
        .get("retry-after-ms")?
        .to_str()
        .ok()?
        .parse()
        .ok()
}

enum Outcome {
    /// When it was sent (ms into the overload), its client latency, and the
    /// server's total, queue-wait and model time, in ms.
    Admitted(f64, f64, f64, f64, f64),
    Refused(Option<u64>),
    Failed(tonic::Code),
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let dir = std::env::temp_dir().join(format!("rth-overload-{}", std::process::id()));
    let cfg = ServerConfig::for_tests(dir.join("corrections.rthc"));
    let server = rth_server::start(cfg.clone()).await.unwrap();
    server.wait_ready(Duration::from_secs(60)).await.unwrap();
    let client = PolicyClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .unwrap();
    let model = client
        .clone()
        .get_model(pb::GetModelRequest {})
        .await
        .unwrap()
        .into_inner();

    capacity(&client, 1.0).await; // warm-up
    let (rate, mut at_capacity, refused_at_capacity) = capacity(&client, 3.0).await;
    let cap_p50 = percentile(&mut at_capacity, 0.5);
    let cap_p99 = percentile(&mut at_capacity, 0.99);

    let offered = rate * OVERLOAD_FACTOR;
    let gap = Duration::from_secs_f64(1.0 / offered);
    // Robots at 10 Hz each: the offered rate comes from more of them.
    let robots = ((offered / 10.0).round() as usize).max(1);
    // One connection per robot, as robots have: a shared one would queue
    // streams in the client beyond the server's stream limit.
    let mut connections = Vec::new();
    for _ in 0..robots {
        connections.push(
            PolicyClient::connect(format!("http://{}", server.grpc_addr))
                .await
                .unwrap(),
        );
    }
    let start = Instant::now();
    let mut tasks = Vec::new();
    let mut next = start;
    let mut i = 0;
    while start.elapsed().as_secs_f64() < OVERLOAD_SECS {
        tokio::time::sleep_until(next.into()).await;
        next += gap;
        let session = i % robots;
        let mut c = connections[session].clone();
        i += 1;
        tasks.push(tokio::spawn(async move {
            let t = Instant::now();
            match c.step(request(session)).await {
                Ok(r) => {
                    let timings = r.into_inner().timings.unwrap_or_default();
                    Outcome::Admitted(
                        t.duration_since(start).as_secs_f64() * 1e3,
                        t.elapsed().as_secs_f64() * 1e3,
                        timings.total_ms,
                        timings.queue_wait_ms,
                        timings.model_ms,
                    )
                }
                Err(s) if s.code() == tonic::Code::ResourceExhausted => {
                    Outcome::Refused(retry_hint(&s))
                }
                Err(s) => Outcome::Failed(s.code()),
            }
        }));
    }
    let stopped = Instant::now();
    // Probe one session every 20 ms until a step is as fast as at capacity.
    let mut probe = PolicyClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .unwrap();
    let mut recovered = None;
    let mut probes = 0;
    while stopped.elapsed() < Duration::from_secs(10) {
        let t = Instant::now();
        probes += 1;
        let ok = probe.step(request(20_000)).await.is_ok();
        if ok && t.elapsed().as_secs_f64() * 1e3 <= cap_p99 {
            recovered = Some(t.duration_since(stopped));
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let (mut admitted, mut retry_hints, mut refused, mut failed) = (Vec::new(), Vec::new(), 0, 0);
    let (mut server_total, mut queue_wait, mut model_time) = (Vec::new(), Vec::new(), Vec::new());
    let mut slowest = Vec::new();
    let sent = tasks.len();
    for t in tasks {
        match t.await.unwrap() {
            Outcome::Admitted(sent_at, ms, total, wait, model_ms) => {
                slowest.push((ms, sent_at));
                admitted.push(ms);
                server_total.push(total);
                queue_wait.push(wait);
                model_time.push(model_ms);
            }
            Outcome::Refused(hint) => {
                refused += 1;
                retry_hints.extend(hint.map(|h| h as f64));
            }
            Outcome::Failed(code) => {
                failed += 1;
                eprintln!("unexpected {code:?}");
            }
        }
    }
    server.shutdown().await;
    let _ = std::fs::remove_dir_all(&dir);

    println!(
        "rth-server over gRPC on 127.0.0.1, checkpoint {} ({}), {} model thread(s), async steps, max queue wait {} ms, default deadline {} ms",
        model.name,
        if model.trained == Some(true) { "trained" } else { "UNTRAINED" },
        cfg.threads,
        cfg.max_queue_wait_ms,
        cfg.default_deadline_ms
    );
    println!("| phase | offered steps/s | sent | admitted | refused | other errors | admitted p50 ms | admitted p99 ms | retry-after p50 / p99 ms |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    println!(
        "| capacity (16 closed-loop sessions) | {rate:.0} | {} | {} | {refused_at_capacity} | 0 | {cap_p50:.1} | {cap_p99:.1} | |",
        at_capacity.len() + refused_at_capacity,
        at_capacity.len()
    );
    let adm_p50 = percentile(&mut admitted, 0.5);
    let adm_p99 = percentile(&mut admitted, 0.99);
    println!(
        "| {OVERLOAD_FACTOR}× open-loop for {OVERLOAD_SECS} s ({robots} robots at 10 Hz) | {offered:.0} | {sent} | {} | {refused} | {failed} | {adm_p50:.1} | {adm_p99:.1} | {:.0} / {:.0} |",
        admitted.len(),
        percentile(&mut retry_hints.clone(), 0.5),
        percentile(&mut retry_hints, 0.99),
    );
    println!(
        "admitted steps under overload, server side: total p50 {:.1} / p99 {:.1} ms, of which waiting for the model p50 {:.1} / p99 {:.1} ms and model time p50 {:.1} / p99 {:.1} ms",
        percentile(&mut server_total.clone(), 0.5),
        percentile(&mut server_total, 0.99),
        percentile(&mut queue_wait.clone(), 0.5),
        percentile(&mut queue_wait, 0.99),
        percentile(&mut model_time.clone(), 0.5),
        percentile(&mut model_time, 0.99),
    );
    slowest.sort_by(|a, b| b.0.total_cmp(&a.0));
    let slowest: Vec<String> = slowest
        .iter()
        .take(5)
        .map(|(ms, at)| format!("{ms:.0} ms sent at +{at:.0} ms"))
        .collect();
    println!("slowest admitted steps: {}", slowest.join(", "));
    println!(
        "admitted p99 under overload: {:.1}× the p99 at capacity (target ≤ 3×); recovery: {} after the load stopped (target ≤ 200 ms; {probes} probe steps)",
        adm_p99 / cap_p99,
        recovered.map_or("not within 10 s".to_string(), |d| format!("{} ms", d.as_millis()))
    );
}
