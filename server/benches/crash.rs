//! Crash benchmark: `cargo bench -p rth-server --bench crash`.
//!
//! Runs the `rth-server` binary on 127.0.0.1 and kills it with SIGKILL while
//! four robots record corrected steps and episode outcomes, `RTH_CRASH_TRIALS`
//! times (default 12), always on the same recording. After each kill it reads
//! the recording and checks that every record the server acknowledged is in
//! it, then restarts the server on that file (which must start, cutting off a
//! torn tail). Prints one row per trial and the totals; panics if an
//! acknowledged record is missing.

mod common;
#[path = "../tests/common/process.rs"]
mod server_process;

use std::collections::HashSet;
use std::path::Path;
use std::time::{Duration, Instant};

use rth_proto::v1 as pb;
use rth_proto::v1::policy_client::PolicyClient;
use server_process::ServerProcess;

const ROBOTS: usize = 4;
const STEPS_PER_EPISODE: u64 = 6;

/// (session, episode, step index) of a recorded step; step index `u64::MAX`
/// stands for the episode's outcome.
type RecordKey = (String, String, u64);
const OUTCOME: u64 = u64::MAX;

/// One robot: corrected episodes of a few steps, each ended with an outcome,
/// until the server goes away; returns what the server acknowledged.
async fn robot(grpc: std::net::SocketAddr, session: String) -> Vec<RecordKey> {
    let mut acknowledged = Vec::new();
    let Ok(mut client) = PolicyClient::connect(format!("http://{grpc}")).await else {
        return acknowledged;
    };
    for episode in 0.. {
        let episode = format!("ep-{episode}");
        let correction = pb::SetCorrectionRequest {
            session_id: session.clone(),
            motion: "move arm up".into(),
            ..Default::default()
        };
        if client.set_correction(correction).await.is_err() {
            return acknowledged;
        }
        for _ in 0..STEPS_PER_EPISODE {
            match client
                .step(common::step_request(
                    &session,
                    &episode,
                    pb::QueryingMode::Async,
                ))
                .await
            {
                Ok(r) => {
                    let r = r.into_inner();
                    if r.correction_active {
                        acknowledged.push((session.clone(), episode.clone(), r.step_index));
                    }
                }
                Err(_) => return acknowledged,
            }
        }
        let end = pb::EndEpisodeRequest {
            session_id: session.clone(),
            episode_id: episode.clone(),
            success: true,
        };
        match client.end_episode(end).await {
            Ok(_) => acknowledged.push((session.clone(), episode, OUTCOME)),
            Err(_) => return acknowledged,
        }
    }
    acknowledged
}

/// Every record in the recording, and the torn tail's length.
fn recorded(path: &Path) -> (HashSet<RecordKey>, u64) {
    let log = rth_models::corrections::read_corrections(path).expect("the recording reads");
    let mut keys: HashSet<RecordKey> = log
        .steps()
        .map(|s| {
            (
                s.meta.session_id.clone(),
                s.meta.episode_id.clone(),
                s.meta.step_index,
            )
        })
        .collect();
    keys.extend(
        log.outcomes()
            .keys()
            .map(|(s, e)| (s.to_string(), e.to_string(), OUTCOME)),
    );
    (keys, log.torn_tail_bytes)
}

fn percentile(values: &mut [f64], p: f64) -> f64 {
    values.sort_by(|a, b| a.total_cmp(b));
    values[((values.len() as f64 - 1.0) * p).round() as usize]
}

async fn start(path: &Path) -> (ServerProcess, f64) {
    let t = Instant::now();
    let server =
        ServerProcess::start_recording_to(path, 1024, &["--threads", "1"], Duration::from_secs(90))
            .await
            .expect("the server starts on the recording it was killed writing");
    (server, t.elapsed().as_secs_f64() * 1e3)
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let trials: usize = std::env::var("RTH_CRASH_TRIALS")
        .ok()
        .map(|v| v.parse().expect("RTH_CRASH_TRIALS: a number"))
        .unwrap_or(12);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("corrections.rthc");
    let mut all_acknowledged: Vec<RecordKey> = Vec::new();
    let (mut restarts, mut lost_total, mut torn_trials) = (Vec::new(), 0, 0);
    let (mut server, first_start) = start(&path).await;
    println!(
        "rth-server (release binary) on 127.0.0.1, 1 model thread, {ROBOTS} robots recording corrected async steps and episode outcomes, killed with SIGKILL {trials} times on one recording"
    );
    println!("| trial | killed after ms | steps acknowledged | outcomes acknowledged | missing after the kill | torn tail bytes | restart to ready ms |");
    println!("|---:|---:|---:|---:|---:|---:|---:|");
    for trial in 0..trials {
        // Kill at a different point of the recording each time: 150–1500 ms in.
        let kill_after = Duration::from_millis(150 + (trial as u64 * 7919) % 1350);
        let robots: Vec<_> = (0..ROBOTS)
            .map(|r| tokio::spawn(robot(server.grpc, format!("trial-{trial}-robot-{r}"))))
            .collect();
        tokio::time::sleep(kill_after).await;
        server.kill_9();
        let mut acknowledged = Vec::new();
        for r in robots {
            acknowledged.extend(r.await.unwrap());
        }
        let (on_disk, torn) = recorded(&path);
        let missing = acknowledged
            .iter()
            .filter(|k| !on_disk.contains(*k))
            .count();
        let outcomes = acknowledged.iter().filter(|k| k.2 == OUTCOME).count();
        lost_total += missing;
        torn_trials += usize::from(torn > 0);
        let (next, restart_ms) = start(&path).await;
        server = next;
        restarts.push(restart_ms);
        println!(
            "| {trial} | {} | {} | {outcomes} | {missing} | {torn} | {restart_ms:.0} |",
            kill_after.as_millis(),
            acknowledged.len() - outcomes,
        );
        all_acknowledged.extend(acknowledged);
    }
    server.kill_9();
    let (on_disk, torn) = recorded(&path);
    let missing_at_end = all_acknowledged
        .iter()
        .filter(|k| !on_disk.contains(*k))
        .count();
    println!(
        "{trials} kills: {} records acknowledged, {lost_total} missing right after a kill, {missing_at_end} missing from the final recording ({} records, torn tail {torn} bytes); {torn_trials} kills left a torn tail; the server started on the recording every time (first start {first_start:.0} ms; restarts p50 {:.0} / max {:.0} ms)",
        all_acknowledged.len(),
        on_disk.len(),
        percentile(&mut restarts.clone(), 0.5),
        percentile(&mut restarts, 1.0),
    );
    assert_eq!(
        lost_total + missing_at_end,
        0,
        "acknowledged records were lost"
    );
}
