//! The typed client against a real server on 127.0.0.1.

use std::time::Duration;

use rth_client::{Client, StepArgs};
use rth_server::config::ServerConfig;

const FRAME: &[u8] = include_bytes!("../../models/tests/fixtures/tabletop.png");

/// The simulator's home pose as robot state (hand_x, hand_y, hand_z, hand_yaw,
/// gripper), which the embedded checkpoint reads beside each frame.
const HOME_STATE: [f32; 5] = [0.0, 0.0, 0.25, 0.0, -1.0];

fn home_step(session: &str) -> StepArgs {
    StepArgs {
        state: HOME_STATE.to_vec(),
        ..StepArgs::new(session, "pick the red cube", FRAME.to_vec())
    }
}

/// A server on loopback with the embedded checkpoint, recording to `corrections`.
async fn start_server(corrections: &std::path::Path) -> rth_server::RunningServer {
    let server = rth_server::start(ServerConfig::for_tests(corrections.to_path_buf()))
        .await
        .unwrap();
    server.wait_ready(Duration::from_secs(60)).await.unwrap();
    server
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(&dir.path().join("c.rthc")).await;
    let mut c = Client::connect(&format!("http://{}", server.grpc_addr), None)
        .await
        .unwrap();
    assert_eq!(c.model().await.unwrap().trained, Some(true));
    let r = c.step(home_step("cli")).await.unwrap();
    assert_eq!((r.step_index, r.action.len()), (0, 8));
    let set = c
        .set_correction("cli", "move arm up", 1, 0.0)
        .await
        .unwrap();
    assert!(set.active);
    let mut watch = c.watch("cli").await.unwrap();
    assert!(watch.message().await.unwrap().unwrap().snapshot);
    let steps = vec![home_step("cli"); 2];
    let mut responses = c
        .stream_steps("cli", tokio_stream::iter(steps))
        .await
        .unwrap();
    let first = responses.message().await.unwrap().unwrap();
    assert_eq!(
        (first.step_index, first.motion_used.as_str()),
        (1, "move arm up")
    );
    let second = responses.message().await.unwrap().unwrap();
    assert!(!second.correction_active);
    assert!(responses.message().await.unwrap().is_none());
    assert_eq!(watch.message().await.unwrap().unwrap().step_index, 1);
    assert_eq!(c.session("cli").await.unwrap().step_index, 3);
    let labels = c
        .label(vec![vec![0.0, 0.0, -0.04, 0.0, 0.0, 0.0, 0.0, 0.0]])
        .await
        .unwrap();
    assert_eq!(labels, vec!["move arm right"]);
    assert_eq!(
        c.query_motions(FRAME.to_vec(), HOME_STATE.to_vec(), "pick the red cube", 2)
            .await
            .unwrap()
            .len(),
        2
    );
    assert!(!c.clear_correction("cli").await.unwrap().active);
    let teleop = StepArgs {
        operator_action: vec![0.0, 0.0, 0.04, 0.0, 0.0, 0.0, 0.0, 0.0],
        ..home_step("cli")
    };
    assert_eq!(c.step(teleop).await.unwrap().action.len(), 8);
    let ended = c.end_episode("cli", true).await.unwrap();
    assert_eq!((ended.success, ended.steps), (true, 4));
    server.shutdown().await;
    let log = rth_models::corrections::read_corrections(&dir.path().join("c.rthc")).unwrap();
    let summary = log.summary();
    assert_eq!((summary.language_steps, summary.teleop_steps), (1, 1));
    assert_eq!(summary.successful_steps, 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_and_its_correction_continue_on_another_replica() {
    let dir = tempfile::tempdir().unwrap();
    let mut replicas = Vec::new();
    for name in ["a.rthc", "b.rthc"] {
        replicas.push(start_server(&dir.path().join(name)).await);
    }
    let endpoint = |i: usize| format!("http://{}", replicas[i].grpc_addr);
    let mut first = Client::connect(&endpoint(0), None).await.unwrap();
    let step = || home_step("moving");
    first.step(step()).await.unwrap();
    first
        .set_correction("moving", "move arm up", 3, 0.0)
        .await
        .unwrap();
    let corrected = first.step(step()).await.unwrap();
    assert!(corrected.correction_active);
    let state = first.session_state("moving").unwrap();
    assert_eq!(state.step_index, 2);
    assert_eq!(state.correction.as_ref().unwrap().steps_left, 2);

    // The replica died; the robot reaches the other one with what it kept.
    let mut second = Client::connect(&endpoint(1), None).await.unwrap();
    let mut moved = step();
    moved.resume = Some(state);
    let r = second.step(moved).await.unwrap();
    assert_eq!(r.step_index, 2);
    assert!(r.correction_active);
    assert_eq!(r.motion_used, "move arm up");
    let mut stream = second
        .stream_steps("moving", tokio_stream::iter(vec![step()]))
        .await
        .unwrap();
    let last = stream.message().await.unwrap().unwrap();
    assert_eq!((last.step_index, last.correction_active), (3, true));
    assert!(
        second.session_state("moving").unwrap().correction.is_none(),
        "expired after its 3 steps, on two replicas"
    );

    // A carried correction is checked like a new one.
    let mut bad = step();
    bad.session_id = "other".into();
    bad.resume = Some(rth_client::AsyncState {
        correction: Some(rth_client::CorrectionState {
            active: true,
            motion: "juggle".into(),
            ..Default::default()
        }),
        ..Default::default()
    });
    let err = second.step(bad).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert!(
        err.message().contains("resume.correction.motion"),
        "{}",
        err.message()
    );
    for server in replicas {
        server.shutdown().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_cli_streams_an_episode_with_its_states() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(&dir.path().join("c.rthc")).await;
    let episode = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../models/tests/fixtures/episode-pick-seed0");
    let stream = |states: &std::path::Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_rth-client"))
            .args(["--server", &format!("http://{}", server.grpc_addr)])
            .args([
                "stream",
                "--session",
                "cli-episode",
                "--task",
                "pick the red cube",
            ])
            .arg("--frames")
            .arg(&episode)
            .arg("--states")
            .arg(states)
            .output()
            .unwrap()
    };
    let out = tokio::task::block_in_place(|| stream(&episode.join("states.csv")));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let replies: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(replies.len(), 11, "one reply per frame");
    assert_eq!(replies[10]["step_index"], 10);

    let short = dir.path().join("short.csv");
    std::fs::write(&short, "0,0,0.25,0,-1\n").unwrap();
    let out = tokio::task::block_in_place(|| stream(&short));
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("1 states for 11 frames"));
    server.shutdown().await;
}
