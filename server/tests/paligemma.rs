//! The real server on 127.0.0.1 serving the tiny random PaliGemma fixture
//! (`models/tests/fixtures/paligemma-tiny`) over real gRPC and HTTP, in every
//! querying mode, with corrections, recording and the motion watch.

use std::path::PathBuf;

use base64::Engine as _;
use rth_models::corrections::read_corrections;
use rth_proto::v1 as pb;

mod common;
use common::TestServer;

fn fixture() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../models/tests/fixtures/paligemma-tiny"
    ))
}

fn frame(i: usize) -> Vec<u8> {
    std::fs::read(fixture().join(format!("image{i}.png"))).unwrap()
}

fn step_req(session: &str, mode: pb::QueryingMode, i: usize) -> pb::StepRequest {
    pb::StepRequest {
        session_id: session.into(),
        episode_id: "ep-1".into(),
        task: "pick the red cube".into(),
        frame: Some(pb::Frame {
            image: Some(pb::frame::Image::Encoded(frame(i % 6))),
        }),
        mode: mode as i32,
        ..Default::default()
    }
}

async fn start() -> TestServer {
    TestServer::start(|cfg| cfg.checkpoint = Some(fixture())).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_serves_paligemma_in_every_mode() {
    let t = start().await;
    let mut c = t.grpc().await;
    let model = c
        .get_model(pb::GetModelRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(model.name, "paligemma-tiny-random");
    assert_eq!(model.trained, Some(false), "the fixture is UNTRAINED");
    assert_eq!(
        (model.backend.as_str(), model.dtype.as_str()),
        ("paligemma", "f32")
    );
    assert!(model.parameters > 40_000, "{}", model.parameters);
    assert_eq!(model.image_size, 20);
    assert!(model.state_names.is_empty());

    let mut watch = c
        .watch_session(pb::WatchSessionRequest {
            session_id: "a".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(watch.message().await.unwrap().unwrap().snapshot);
    let first = c
        .step(step_req("a", pb::QueryingMode::Async, 0))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(first.timings.as_ref().unwrap().model_rounds, 2);
    assert_eq!(first.action.len(), 8);
    assert!(!first.predicted_motion.is_empty());
    assert_eq!(first.motion_used, first.predicted_motion);
    let mut previous = first.predicted_motion.clone();
    for i in 1..4 {
        let r = c
            .step(step_req("a", pb::QueryingMode::Async, i))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.motion_used, previous);
        assert_eq!(r.timings.as_ref().unwrap().model_rounds, 1);
        let event = loop {
            let e = watch.message().await.unwrap().unwrap();
            if e.step_index == r.step_index {
                break e;
            }
        };
        assert!(!event.predicted_motion.is_empty(), "{event:?}");
        previous = event.predicted_motion;
    }
    let sync = c
        .step(step_req("b", pb::QueryingMode::Sync, 2))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(sync.timings.as_ref().unwrap().model_rounds, 2);
    assert_eq!(sync.motion_used, sync.predicted_motion);
    let flat = c
        .step(step_req("c", pb::QueryingMode::Flat, 3))
        .await
        .unwrap()
        .into_inner();
    assert!(flat.motion_used.is_empty());
    assert_eq!(flat.action_tokens.len(), 8);
    let mut ff = step_req("d", pb::QueryingMode::FixedFrequency, 4);
    ff.period = 2;
    let mut rounds = vec![];
    for _ in 0..3 {
        let r = c.step(ff.clone()).await.unwrap().into_inner();
        rounds.push(r.timings.unwrap().model_rounds);
    }
    assert_eq!(rounds, vec![2, 1, 2]);

    let motions = c
        .query_motions(pb::QueryMotionsRequest {
            frame: Some(pb::Frame {
                image: Some(pb::frame::Image::Encoded(frame(5))),
            }),
            task: "pick the red cube".into(),
            top_k: 3,
            beam_width: 4,
            state: vec![],
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(motions.motions.len(), 3);
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_frame_gets_the_same_action_alone_and_among_other_robots() {
    let t = start().await;
    let mut c = t.grpc().await;
    let alone = c
        .step(step_req("alone", pb::QueryingMode::Sync, 1))
        .await
        .unwrap()
        .into_inner();
    let mut handles = vec![];
    for r in 0..6 {
        let mut c = c.clone();
        handles.push(tokio::spawn(async move {
            c.step(step_req(&format!("r{r}"), pb::QueryingMode::Sync, r))
                .await
                .unwrap()
                .into_inner()
        }));
    }
    let together: Vec<pb::StepResponse> = futures_join(handles).await;
    assert_eq!(together[1].action_tokens, alone.action_tokens);
    assert_eq!(together[1].motion_used, alone.motion_used);
    t.server.shutdown().await;
}

async fn futures_join<T: Send + 'static>(handles: Vec<tokio::task::JoinHandle<T>>) -> Vec<T> {
    let mut out = vec![];
    for h in handles {
        out.push(h.await.unwrap());
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn corrections_steer_paligemma_and_are_recorded() {
    let t = start().await;
    let mut c = t.grpc().await;
    c.step(step_req("op", pb::QueryingMode::Async, 0))
        .await
        .unwrap();
    c.set_correction(pb::SetCorrectionRequest {
        session_id: "op".into(),
        motion: "move arm left".into(),
        expire_after_steps: 1,
        ..Default::default()
    })
    .await
    .unwrap();
    let r = c
        .step(step_req("op", pb::QueryingMode::Async, 1))
        .await
        .unwrap()
        .into_inner();
    assert!(r.correction_active);
    assert_eq!(r.motion_used, "move arm left");
    let path = t.dir.path().join("corrections.rthc");
    t.server.shutdown().await;
    let log = read_corrections(&path).unwrap();
    let steered: Vec<_> = log.steps().collect();
    assert_eq!(steered.len(), 1);
    assert_eq!(steered[0].frame, frame(1));
    assert_eq!(steered[0].meta.correction, "move arm left");
    assert_eq!(steered[0].meta.checkpoint, "paligemma-tiny-random");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_serves_paligemma() {
    let t = start().await;
    let http = reqwest::Client::new();
    let model = t.get_json("/v1/model").await;
    assert_eq!(model["backend"], "paligemma");
    assert_eq!(model["trained"], false);
    for mode in ["async", "sync", "flat"] {
        let json = serde_json::json!({
            "task": "push the blue cube left",
            "mode": mode,
            "image_base64": base64::engine::general_purpose::STANDARD.encode(frame(2)),
        });
        let r = http
            .post(t.url(&format!("/v1/sessions/h-{mode}/step")))
            .json(&json)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{mode}");
        let body: serde_json::Value = r.json().await.unwrap();
        assert_eq!(body["action"].as_array().unwrap().len(), 8, "{mode}");
    }
    // A frame of another size is resized to the model's 20 px, not refused.
    let big = image::RgbImage::from_pixel(64, 48, image::Rgb([200, 10, 10]));
    let mut png = std::io::Cursor::new(Vec::new());
    big.write_to(&mut png, image::ImageFormat::Png).unwrap();
    let json = serde_json::json!({
        "task": "pick the red cube",
        "image_base64": base64::engine::general_purpose::STANDARD.encode(png.into_inner()),
    });
    let r = http
        .post(t.url("/v1/sessions/big/step"))
        .json(&json)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_broken_paligemma_checkpoint_fails_to_start_with_the_file_named() {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(fixture()).unwrap() {
        let path = entry.unwrap().path();
        if path.file_name().unwrap() != "rth.json" {
            std::fs::copy(&path, dir.path().join(path.file_name().unwrap())).unwrap();
        }
    }
    let corrections = tempfile::tempdir().unwrap();
    let mut cfg =
        rth_server::config::ServerConfig::for_tests(corrections.path().join("corrections.rthc"));
    cfg.checkpoint = Some(dir.path().to_path_buf());
    let err = match rth_server::start(cfg).await {
        Ok(_) => panic!("a checkpoint without rth.json must not serve"),
        Err(e) => format!("{e:#}"),
    };
    assert!(err.contains("rth.json"), "{err}");
}

#[test]
fn the_binary_exits_2_with_one_line_naming_the_missing_file() {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(fixture()).unwrap() {
        let path = entry.unwrap().path();
        if path.file_name().unwrap() != "model.safetensors" {
            std::fs::copy(&path, dir.path().join(path.file_name().unwrap())).unwrap();
        }
    }
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_rth-server"))
        .args(["--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"])
        .arg("--checkpoint")
        .arg(dir.path())
        .arg("--corrections")
        .arg(dir.path().join("c.rthc"))
        .env("RUST_LOG", "error")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    let last = stderr.lines().last().unwrap_or_default();
    assert!(
        last.starts_with("rth-server: ") && last.contains("model.safetensors"),
        "{stderr}"
    );
}
