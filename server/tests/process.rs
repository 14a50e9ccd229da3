//! The `rth-server` binary as a process on 127.0.0.1: out of file
//! descriptors it backs off instead of spinning and recovers; on SIGTERM it
//! finishes the step in flight, keeps the recording, and exits 0; on SIGKILL
//! every acknowledged record is already on disk.

#[path = "common/process.rs"]
mod server_process;

use std::io::Cursor;
use std::process::Command;
use std::time::{Duration, Instant};

use server_process::{get, ServerProcess};

use rth_proto::v1 as pb;
use rth_proto::v1::policy_client::PolicyClient;

/// The simulator's home pose as robot state (hand_x, hand_y, hand_z, hand_yaw, gripper),
/// which the embedded checkpoint reads beside each frame.
const HOME_STATE: [f32; 5] = [0.0, 0.0, 0.25, 0.0, -1.0];

fn png() -> Vec<u8> {
    let img = image::RgbImage::from_fn(32, 32, |x, y| image::Rgb([x as u8, y as u8, 9]));
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn step(session: &str) -> pb::StepRequest {
    pb::StepRequest {
        session_id: session.into(),
        episode_id: "ep-1".into(),
        task: "pick the red cube".into(),
        frame: Some(pb::Frame {
            image: Some(pb::frame::Image::Encoded(png())),
        }),
        mode: pb::QueryingMode::Async as i32,
        state: HOME_STATE.to_vec(),
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn out_of_file_descriptors_it_backs_off_and_recovers() {
    // The cap is above the descriptor limit, so accept itself fails (EMFILE).
    let server = ServerProcess::start(96, &["--max-connections", "1000"]).await;
    let mut idle = Vec::new();
    for _ in 0..120 {
        idle.push(tokio::net::TcpStream::connect(server.http).await.unwrap());
    }
    // A gRPC client waits in the listen backlog, which the accept loop cannot take.
    let waiting = tokio::net::TcpStream::connect(server.grpc).await.unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (cpu0, wall0) = (server.cpu_seconds(), Instant::now());
    tokio::time::sleep(Duration::from_secs(3)).await;
    let share = (server.cpu_seconds() - cpu0) / wall0.elapsed().as_secs_f64();
    assert!(
        share < 0.5,
        "the server used {:.0} % of a core while out of descriptors",
        share * 100.0
    );
    drop(idle);
    drop(waiting);
    let until = Instant::now() + Duration::from_secs(30);
    let mut client = loop {
        if let Ok(c) = PolicyClient::connect(format!("http://{}", server.grpc)).await {
            break c;
        }
        assert!(Instant::now() < until, "gRPC did not come back");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    client.get_model(pb::GetModelRequest {}).await.unwrap();
    assert_eq!(get(&server.url("/healthz")).await, Some(200));
    let metrics = reqwest::get(server.url("/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let accept_errors: f64 = metrics
        .lines()
        .filter(|l| l.starts_with("rth_accept_errors_total"))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum();
    assert!(
        accept_errors > 0.0,
        "accept errors were counted:\n{metrics}"
    );
}

/// A client of `server` whose session "robot" has a correction set.
async fn corrected_client(server: &ServerProcess) -> PolicyClient<tonic::transport::Channel> {
    let mut client = PolicyClient::connect(format!("http://{}", server.grpc))
        .await
        .unwrap();
    client
        .set_correction(pb::SetCorrectionRequest {
            session_id: "robot".into(),
            motion: "move arm up".into(),
            ..Default::default()
        })
        .await
        .unwrap();
    client
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_finishes_the_step_in_flight_keeps_the_recording_and_exits_0() {
    // A long batching wait keeps the step in flight when the signal comes.
    let mut server = ServerProcess::start(1024, &["--max-wait-ms", "1500"]).await;
    let mut client = corrected_client(&server).await;
    let in_flight = tokio::spawn(async move { client.step(step("robot")).await });
    tokio::time::sleep(Duration::from_millis(300)).await;
    let killed = Command::new("kill")
        .args(["-TERM", &server.child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let response = in_flight
        .await
        .unwrap()
        .expect("the step in flight is answered");
    assert!(response.into_inner().correction_active);
    let until = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(status) = server.child.try_wait().unwrap() {
            break status;
        }
        assert!(
            Instant::now() < until,
            "the server did not exit after SIGTERM"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert!(status.success(), "exit status {status}");
    let records = rth_models::corrections::read_corrections(&server.corrections).unwrap();
    assert_eq!(records.steps().count(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_acknowledged_episode_outcome_survives_kill_9() {
    let mut server = ServerProcess::start(1024, &[]).await;
    let mut client = corrected_client(&server).await;
    client.step(step("robot")).await.unwrap();
    client
        .end_episode(pb::EndEpisodeRequest {
            session_id: "robot".into(),
            episode_id: "ep-1".into(),
            success: true,
        })
        .await
        .unwrap();
    server.kill_9();
    let log = rth_models::corrections::read_corrections(&server.corrections).unwrap();
    let (kept, unsuccessful) = log.successful_steps();
    assert_eq!((kept.len(), unsuccessful), (1, 0));
    assert_eq!(log.outcomes().len(), 1);
    assert_eq!(log.torn_tail_bytes, 0);
}
