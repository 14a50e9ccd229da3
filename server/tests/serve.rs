//! The real server on 127.0.0.1 with ephemeral ports and the embedded
//! checkpoint, exercised over real gRPC and HTTP.

use std::io::Cursor;
use std::time::Duration;

use base64::Engine as _;
use rth_proto::v1 as pb;
use tonic::Code;

mod common;
use common::{TestServer, HOME_STATE};
use rth_models::corrections::{read_corrections, CorrectionKind, Record};

fn png(w: u32, h: u32, shade: u8) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8 ^ shade, y as u8, shade]));
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn step_req(session: &str, mode: pb::QueryingMode) -> pb::StepRequest {
    pb::StepRequest {
        session_id: session.into(),
        episode_id: "ep-1".into(),
        task: "pick the red cube".into(),
        frame: Some(pb::Frame {
            image: Some(pb::frame::Image::Encoded(png(64, 48, 3))),
        }),
        mode: mode as i32,
        state: HOME_STATE.to_vec(),
        ..Default::default()
    }
}

fn metric_value(text: &str, name: &str) -> f64 {
    text.lines()
        .filter(|l| l.starts_with(name) && !l.starts_with('#'))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_step_stream_model_and_label() {
    let t = TestServer::start(|_| {}).await;
    let mut c = t.grpc().await;
    let model = c
        .get_model(pb::GetModelRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        model.trained,
        Some(true),
        "the embedded default checkpoint is the trained one"
    );
    assert_eq!(model.name, "rth-tabletop");
    assert_eq!(
        model.state_names,
        ["hand_x", "hand_y", "hand_z", "hand_yaw", "gripper"]
    );
    assert_eq!(model.action_space.len(), 8);
    let r = c
        .step(step_req("g1", pb::QueryingMode::Async))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.step_index, 0);
    assert_eq!(r.action.len(), 8);
    assert_eq!(r.action_tokens.len(), 8);
    assert!(r.action_tokens.iter().all(|&b| b < 256));
    assert_eq!(r.action[1].name, "x");

    let reqs: Vec<pb::StepRequest> = (0..3)
        .map(|_| step_req("g2", pb::QueryingMode::Async))
        .collect();
    let mut stream = c
        .stream_steps(tokio_stream::iter(reqs))
        .await
        .unwrap()
        .into_inner();
    let mut indices = vec![];
    while let Some(r) = stream.message().await.unwrap() {
        indices.push(r.step_index);
    }
    assert_eq!(indices, vec![0, 1, 2]);

    let labels = c
        .label(pb::LabelRequest {
            actions: vec![pb::ActionVector {
                values: vec![0.0, 0.04, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5],
            }],
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(labels.motions, vec!["move arm forward and close gripper"]);
    let motions = c
        .query_motions(pb::QueryMotionsRequest {
            frame: Some(pb::Frame {
                image: Some(pb::frame::Image::Encoded(png(32, 32, 9))),
            }),
            task: "pick the red cube".into(),
            top_k: 3,
            beam_width: 6,
            state: HOME_STATE.to_vec(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(motions.motions.len(), 3);
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn async_uses_the_previous_prediction_in_one_round_and_sync_takes_two() {
    let t = TestServer::start(|_| {}).await;
    let mut c = t.grpc().await;
    let mut watch = c
        .watch_session(pb::WatchSessionRequest {
            session_id: "a".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(watch.message().await.unwrap().unwrap().snapshot);
    let first = c
        .step(step_req("a", pb::QueryingMode::Async))
        .await
        .unwrap()
        .into_inner();
    // t = 0 has no previous motion: the motion query runs first, and over the
    // same frame it is also the next step's motion.
    assert_eq!(first.timings.as_ref().unwrap().model_rounds, 2);
    assert_eq!(first.motion_used, first.predicted_motion);
    assert_eq!(
        first.state.as_ref().unwrap().next_motion,
        first.predicted_motion
    );
    let mut previous = first.predicted_motion.clone();
    for _ in 0..3 {
        let r = c
            .step(step_req("a", pb::QueryingMode::Async))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.motion_used, previous);
        assert_eq!(r.timings.as_ref().unwrap().model_rounds, 1);
        assert!(
            r.predicted_motion.is_empty() && r.state.as_ref().unwrap().next_motion.is_empty(),
            "answered once the action is decoded; the next motion follows"
        );
        let event = loop {
            let e = watch.message().await.unwrap().unwrap();
            if e.step_index == r.step_index {
                break e;
            }
        };
        assert_eq!(event.motion_used, r.motion_used);
        assert!(!event.predicted_motion.is_empty(), "{event:?}");
        previous = event.predicted_motion;
    }
    let info = c
        .get_session(pb::GetSessionRequest {
            session_id: "a".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        info.next_motion, previous,
        "written to the session once decoded"
    );
    let s = c
        .step(step_req("b", pb::QueryingMode::Sync))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(s.timings.as_ref().unwrap().model_rounds, 2);
    assert_eq!(s.motion_used, s.predicted_motion);
    let f = c
        .step(step_req("c", pb::QueryingMode::Flat))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(f.timings.as_ref().unwrap().model_rounds, 1);
    assert!(f.motion_used.is_empty());
    let mut ff = step_req("d", pb::QueryingMode::FixedFrequency);
    ff.period = 3;
    let rounds: Vec<u32> = {
        let mut v = vec![];
        for _ in 0..4 {
            v.push(
                c.step(ff.clone())
                    .await
                    .unwrap()
                    .into_inner()
                    .timings
                    .unwrap()
                    .model_rounds,
            );
        }
        v
    };
    assert_eq!(rounds, vec![2, 1, 1, 2]);

    // Resuming on another replica: a fresh session adopts the state it is sent.
    let mut moved = step_req("moved", pb::QueryingMode::Async);
    moved.resume = Some(pb::AsyncState {
        step_index: 7,
        next_motion: "move arm up".into(),
        episode_id: "ep-1".into(),
        correction: None,
    });
    let r = c.step(moved).await.unwrap().into_inner();
    assert_eq!((r.step_index, r.motion_used.as_str()), (7, "move arm up"));
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_step_naming_no_mode_runs_in_the_checkpoints_default_mode() {
    // Trained with --motion-target current: its motion is for the frame's own step.
    let current = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../models/checkpoints/rth-tabletop-motion-current"
    );
    let t = TestServer::start(|cfg| cfg.checkpoint = Some(current.into())).await;
    let mut c = t.grpc().await;
    let info = c
        .get_model(pb::GetModelRequest {})
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.default_mode, pb::QueryingMode::Sync as i32);
    for _ in 0..2 {
        let r = c
            .step(step_req("unset", pb::QueryingMode::Unspecified))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.mode, pb::QueryingMode::Sync as i32);
        assert_eq!(r.timings.as_ref().unwrap().model_rounds, 2);
        assert_eq!(r.motion_used, r.predicted_motion, "the frame's own motion");
    }
    let named = c
        .step(step_req("named", pb::QueryingMode::Async))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        named.mode,
        pb::QueryingMode::Async as i32,
        "a named mode is kept"
    );

    let http = reqwest::Client::new();
    let model = t.get_json("/v1/model").await;
    assert_eq!(model["default_mode"], "sync");
    let body: serde_json::Value = http
        .post(t.url("/v1/sessions/h-unset/step"))
        .json(&serde_json::json!({
            "task": "pick the red cube",
            "state": HOME_STATE,
            "image_base64": base64::engine::general_purpose::STANDARD.encode(png(40, 40, 2)),
        }))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(body["mode"], "sync", "{body}");
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn corrections_steer_expire_and_are_recorded_with_their_frames() {
    let t = TestServer::start(|_| {}).await;
    let mut c = t.grpc().await;
    c.step(step_req("op", pb::QueryingMode::Async))
        .await
        .unwrap();
    let set = c
        .set_correction(pb::SetCorrectionRequest {
            session_id: "op".into(),
            motion: "Move arm left".into(),
            expire_after_steps: 2,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert!(set.active);
    assert_eq!((set.motion.as_str(), set.steps_left), ("move arm left", 2));
    let mut watch = c
        .watch_session(pb::WatchSessionRequest {
            session_id: "op".into(),
        })
        .await
        .unwrap()
        .into_inner();
    let snapshot = watch.message().await.unwrap().unwrap();
    assert!(snapshot.snapshot && snapshot.correction_active);
    assert_eq!(
        (snapshot.step_index, snapshot.correction.as_str()),
        (1, "move arm left")
    );
    for _ in 0..2 {
        let r = c
            .step(step_req("op", pb::QueryingMode::Async))
            .await
            .unwrap()
            .into_inner();
        assert!(r.correction_active);
        assert_eq!(r.motion_used, "move arm left");
        assert!(
            !r.predicted_motion.is_empty(),
            "the policy's own motion is still predicted"
        );
    }
    let after = c
        .step(step_req("op", pb::QueryingMode::Async))
        .await
        .unwrap()
        .into_inner();
    assert!(!after.correction_active, "expired after two steps");
    let event = watch.message().await.unwrap().unwrap();
    assert!(!event.snapshot);
    assert_eq!(event.step_index, 1);
    assert!(event.correction_active);
    assert_eq!(event.motion_used, "move arm left");

    let log = read_corrections(&t.dir.path().join("corrections.rthc")).unwrap();
    let steps: Vec<_> = log.steps().collect();
    assert_eq!(steps.len(), 2);
    assert_eq!(steps[0].meta.correction, "move arm left");
    assert_eq!(steps[0].frame, png(64, 48, 3));
    assert_eq!(steps[0].meta.step_index, 1);
    assert_eq!(steps[0].meta.kind, CorrectionKind::Language);
    assert_eq!(steps[0].meta.action.len(), 8, "the executed action is kept");
    assert_eq!(steps[0].meta.checkpoint, "rth-tabletop");

    let err = c
        .set_correction(pb::SetCorrectionRequest {
            session_id: "op".into(),
            motion: "dance wildly".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("motion"), "{}", err.message());
    let cleared = c
        .clear_correction(pb::ClearCorrectionRequest {
            session_id: "op".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(!cleared.active);
    // Shutting down ends open watch streams instead of waiting on them.
    t.server.shutdown().await;
    let mut left = 0;
    while let Ok(Some(_)) = watch.message().await {
        left += 1;
        assert!(left <= 2, "the watch stream did not end");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn teleoperated_steps_and_episode_outcomes_are_recorded() {
    let t = TestServer::start(|_| {}).await;
    let mut c = t.grpc().await;
    let operator = vec![0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 0.0, 0.0];
    let r = c
        .step(pb::StepRequest {
            operator_action: operator.clone(),
            ..step_req("tele", pb::QueryingMode::Flat)
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.action.len(), 8, "the policy still answers");

    // Wrong length, out of range, not a number: refused by name, nothing recorded.
    for (bad, says) in [
        (vec![0.0; 3], "3 values"),
        (vec![0.0, 9.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], "outside"),
        (vec![f32::NAN; 8], "outside"),
    ] {
        let err = c
            .step(pb::StepRequest {
                operator_action: bad,
                ..step_req("tele", pb::QueryingMode::Flat)
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument);
        assert!(
            err.message().contains("operator_action") && err.message().contains(says),
            "{}",
            err.message()
        );
    }
    let http = reqwest::Client::new();
    let body = serde_json::json!({
        "task": "pick the red cube",
        "episode_id": "ep-1",
        "mode": "flat",
        "image_base64": base64::engine::general_purpose::STANDARD.encode(png(64, 48, 3)),
        "state": HOME_STATE,
        "operator_action": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0],
    });
    let resp = http
        .post(t.url("/v1/sessions/tele/step"))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 400);
    assert!(resp.text().await.unwrap().contains("operator_action"));

    let ended = c
        .end_episode(pb::EndEpisodeRequest {
            session_id: "tele".into(),
            episode_id: String::new(),
            success: true,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (ended.episode_id.as_str(), ended.success, ended.steps),
        ("ep-1", true, 1)
    );
    let err = c
        .end_episode(pb::EndEpisodeRequest {
            session_id: "tele".into(),
            episode_id: "ep-0".into(),
            success: true,
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("episode_id"), "{}", err.message());
    let err = c
        .end_episode(pb::EndEpisodeRequest {
            session_id: "nobody".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    let resp = http
        .post(t.url("/v1/sessions/tele/outcome"))
        .json(&serde_json::json!({ "success": false }))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    let json: serde_json::Value = resp.json().await.unwrap();
    assert_eq!(
        (json["success"].as_bool(), json["steps"].as_u64()),
        (Some(false), Some(1))
    );
    let resp = http
        .post(t.url("/v1/sessions/tele/outcome"))
        .json(&serde_json::json!({ "succes": true }))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 400);

    let log = read_corrections(&t.dir.path().join("corrections.rthc")).unwrap();
    let [Record::Step(step), Record::Outcome(won), Record::Outcome(lost)] = &log.records[..] else {
        panic!(
            "one teleoperated step, then two outcomes: {:?}",
            log.records.len()
        );
    };
    assert_eq!(step.meta.kind, CorrectionKind::Teleop);
    assert_eq!(step.meta.action, operator);
    assert_eq!(
        step.meta.correction, "move arm left",
        "the operator's action, labeled"
    );
    assert!(
        !step.meta.predicted_motion.is_empty(),
        "the policy's action, labeled"
    );
    assert_eq!(step.frame, png(64, 48, 3));
    assert!(won.success && !lost.success);
    let (kept, dropped) = log.successful_steps();
    assert_eq!(
        (kept.len(), dropped),
        (0, 1),
        "the last outcome reported counts"
    );
    let metrics = reqwest::get(t.url("/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert_eq!(
        metric_value(&metrics, "rth_corrections_total{kind=\"teleop\"}"),
        1.0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_sessions_share_batches() {
    let t = TestServer::start(|cfg| {
        cfg.max_wait_ms = 30;
        // Batching is the point here, not admission (a debug build is slow).
        cfg.max_queue_wait_ms = 30_000;
    })
    .await;
    let c = t.grpc().await;
    let mut tasks = vec![];
    for i in 0..8 {
        let mut c = c.clone();
        tasks.push(tokio::spawn(async move {
            let mut biggest = 0;
            for _ in 0..3 {
                let r = c
                    .step(step_req(&format!("robot-{i}"), pb::QueryingMode::Async))
                    .await
                    .unwrap()
                    .into_inner();
                biggest = biggest.max(
                    r.timings
                        .unwrap()
                        .batch_sizes
                        .into_iter()
                        .max()
                        .unwrap_or(0),
                );
            }
            biggest
        }));
    }
    let mut biggest = 0;
    for task in tasks {
        biggest = biggest.max(task.await.unwrap());
    }
    assert!(biggest > 2, "largest decode batch was {biggest}");
    let metrics = reqwest::get(t.url("/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(metrics.contains("rth_batch_size"), "{metrics}");
    assert!(metrics_value_present(&metrics, "rth_batch_decisions_total"));
    t.server.shutdown().await;
}

fn metrics_value_present(text: &str, name: &str) -> bool {
    metric_value(text, name) > 0.0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http_steps_corrections_and_info() {
    let t = TestServer::start(|_| {}).await;
    let http = reqwest::Client::new();
    for (path, body) in [("/healthz", "ok\n"), ("/readyz", "ready\n")] {
        let r = http.get(t.url(path)).send().await.unwrap();
        assert_eq!(r.status(), 200);
        assert_eq!(r.text().await.unwrap(), body, "{path}");
    }
    let model = t.get_json("/v1/model").await;
    assert_eq!(model["trained"], true);
    assert_eq!(model["default_mode"], "async", "the shipped checkpoint's");

    let form = reqwest::multipart::Form::new()
        .part(
            "image",
            reqwest::multipart::Part::bytes(png(40, 40, 1)).file_name("f.png"),
        )
        .text("task", "pick the red cube")
        .text("state", "0,0,0.25,0,-1")
        .text("mode", "sync");
    let r = http
        .post(t.url("/v1/sessions/h1/step"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["timings"]["model_rounds"], 2);
    assert_eq!(body["action"].as_array().unwrap().len(), 8);

    let json = serde_json::json!({
        "task": "pick the red cube",
        "state": HOME_STATE,
        "image_base64": base64::engine::general_purpose::STANDARD.encode(png(40, 40, 2)),
    });
    let r = http
        .post(t.url("/v1/sessions/h1/step"))
        .json(&json)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["step_index"], 1);
    let raw = serde_json::json!({
        "task": "pick the red cube",
        "state": HOME_STATE,
        "raw": { "rgb8_base64": base64::engine::general_purpose::STANDARD.encode(vec![7u8; 8 * 6 * 3]), "width": 8, "height": 6 },
    });
    assert_eq!(
        http.post(t.url("/v1/sessions/h1/step"))
            .json(&raw)
            .send()
            .await
            .unwrap()
            .status(),
        200
    );

    let r = http
        .put(t.url("/v1/sessions/h1/correction"))
        .json(&serde_json::json!({"motion": "close gripper", "expire_after_seconds": 30}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let session: serde_json::Value = http
        .get(t.url("/v1/sessions/h1"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(session["correction"]["motion"], "close gripper");
    assert_eq!(session["step_index"], 3);
    assert_eq!(
        http.delete(t.url("/v1/sessions/h1/correction"))
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
    let labels: serde_json::Value = http
        .post(t.url("/v1/label"))
        .json(&serde_json::json!({"actions": [[0, 0, 0, 0.04, 0, 0, 0, 0]]}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(labels["motions"][0], "move arm up");
    let openapi: serde_json::Value = http
        .get(t.url("/openapi.json"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert!(openapi["paths"]["/v1/sessions/{id}/step"].is_object());
    assert_eq!(
        http.get(t.url("/v1/sessions/nobody"))
            .send()
            .await
            .unwrap()
            .status(),
        404
    );
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_inputs_get_clear_errors_and_the_server_keeps_serving() {
    let t = TestServer::start(|cfg| cfg.max_body_bytes = 1 << 20).await;
    let mut c = t.grpc().await;
    c.step(step_req("victim", pb::QueryingMode::Async))
        .await
        .unwrap();
    let before = c
        .get_session(pb::GetSessionRequest {
            session_id: "victim".into(),
        })
        .await
        .unwrap()
        .into_inner();

    let with = |f: &dyn Fn(&mut pb::StepRequest)| {
        let mut r = step_req("victim", pb::QueryingMode::Async);
        f(&mut r);
        r
    };
    let cases: Vec<(pb::StepRequest, &str)> = vec![
        (
            with(&|r| {
                r.frame = Some(pb::Frame {
                    image: Some(pb::frame::Image::Encoded(
                        b"\x89PNG\r\n\x1a\nbroken".to_vec(),
                    )),
                })
            }),
            "frame",
        ),
        (
            with(&|r| {
                r.frame = Some(pb::Frame {
                    image: Some(pb::frame::Image::Encoded(vec![])),
                })
            }),
            "frame",
        ),
        (with(&|r| r.frame = None), "frame"),
        (
            with(&|r| {
                r.frame = Some(pb::Frame {
                    image: Some(pb::frame::Image::Raw(pb::RawImage {
                        rgb8: vec![0; 10],
                        width: 4,
                        height: 4,
                    })),
                })
            }),
            "needs 48 bytes",
        ),
        (with(&|r| r.task = String::new()), "task"),
        (with(&|r| r.task = "pick ".repeat(2000)), "task"),
        (
            with(&|r| r.task = "pick up the red cube and then ".repeat(5)),
            "task",
        ),
        (with(&|r| r.mode = 99), "mode"),
        (
            with(&|r| {
                r.mode = pb::QueryingMode::FixedFrequency as i32;
                r.period = 0;
            }),
            "period",
        ),
        (with(&|r| r.session_id = "bad id!".into()), "session_id"),
        (with(&|r| r.state.clear()), "state"),
        (with(&|r| r.state.truncate(3)), "state"),
        (with(&|r| r.state[2] = f32::NAN), "state"),
    ];
    for (req, field) in cases {
        let err = c.step(req).await.unwrap_err();
        assert_eq!(
            err.code(),
            Code::InvalidArgument,
            "{field}: {}",
            err.message()
        );
        assert!(err.message().contains(field), "{field}: {}", err.message());
    }
    let after = c
        .get_session(pb::GetSessionRequest {
            session_id: "victim".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        before.step_index, after.step_index,
        "bad requests changed no state"
    );

    let http = reqwest::Client::new();
    let url = t.url("/v1/sessions/h2/step");
    let r = http
        .post(&url)
        .body("task=pick")
        .header("content-type", "text/plain")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 415);
    let huge = serde_json::json!({"task": "pick", "image_base64": "A".repeat(2 << 20)});
    // The server answers 413 without reading the body and closes that
    // connection, so the oversized request gets a connection of its own.
    let r = reqwest::Client::new()
        .post(&url)
        .json(&huge)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 413);
    let r = http
        .post(&url)
        .json(&serde_json::json!({"task": "pick", "mode": "turbo", "image_base64": ""}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let e: serde_json::Value = r.json().await.unwrap();
    assert_eq!(e["error"]["field"], "mode");
    let r = http
        .post(&url)
        .header("content-type", "application/json")
        .body("{not json")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let r = http
        .put(t.url("/v1/sessions/h2/correction"))
        .json(&serde_json::json!({"motion": "move arm sideways"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let e: serde_json::Value = r.json().await.unwrap();
    assert!(e["error"]["message"].as_str().unwrap().contains("sideways"));

    // Still serving.
    let ok = c
        .step(step_req("victim", pb::QueryingMode::Async))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(ok.step_index, before.step_index);
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_and_expired_deadlines_are_refused_and_counted() {
    let t = TestServer::start(|cfg| {
        cfg.queue_capacity = 1;
        cfg.max_batch = 2;
        cfg.max_wait_ms = 0;
    })
    .await;
    let c = t.grpc().await;
    let mut tasks = vec![];
    for i in 0..32 {
        let mut c = c.clone();
        tasks.push(tokio::spawn(async move {
            c.step(step_req(&format!("load-{i}"), pb::QueryingMode::Sync))
                .await
        }));
    }
    let mut exhausted = 0;
    for task in tasks {
        match task.await.unwrap() {
            Ok(_) => {}
            Err(status) => {
                assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
                assert!(status.metadata().get("retry-after-ms").is_some());
                exhausted += 1;
            }
        }
    }
    assert!(
        exhausted > 0,
        "32 concurrent steps never filled a queue of 1"
    );

    let mut c = t.grpc().await;
    let mut req = tonic::Request::new(step_req("late", pb::QueryingMode::Async));
    req.set_timeout(Duration::from_micros(500));
    let err = c.step(req).await.unwrap_err();
    // Ours says DEADLINE_EXCEEDED; when tonic's own grpc-timeout layer fires
    // first (a loaded machine), it answers CANCELLED "Timeout expired".
    let timed_out = err.code() == Code::DeadlineExceeded
        || (err.code() == Code::Cancelled && err.message().contains("Timeout expired"));
    assert!(timed_out, "{err:?}");
    let http = reqwest::Client::new();
    let json = serde_json::json!({
        "task": "pick the red cube",
        "state": HOME_STATE,
        "image_base64": base64::engine::general_purpose::STANDARD.encode(png(16, 16, 0)),
    });
    let r = http
        .post(t.url("/v1/sessions/late/step"))
        .header("x-rth-deadline-ms", "0")
        .json(&json)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 504);
    let metrics = http
        .get(t.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(metric_value(&metrics, "rth_dropped_expired_total") >= 2.0);
    assert!(metric_value(&metrics, "rth_rejected_overload_total") >= 1.0);
    let r = http
        .post(t.url("/v1/sessions/busy/step"))
        .json(&json)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bearer_tokens_guard_both_apis_but_not_health() {
    let t = TestServer::start(|cfg| cfg.auth_tokens = Some("tok-1,tok-2".into())).await;
    let mut c = t.grpc().await;
    let err = c.get_model(pb::GetModelRequest {}).await.unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    let mut req = tonic::Request::new(pb::GetModelRequest {});
    req.metadata_mut()
        .insert("authorization", "Bearer tok-2".parse().unwrap());
    assert!(c.get_model(req).await.is_ok());
    let http = reqwest::Client::new();
    let refused = http.get(t.url("/v1/model")).send().await.unwrap();
    assert_eq!(refused.status(), 401);
    assert_eq!(refused.headers()["www-authenticate"], "Bearer");
    for scheme in ["bearer", "BEARER", "Api-Key"] {
        let r = http
            .get(t.url("/v1/model"))
            .header("authorization", format!("{scheme} tok-1"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{scheme}");
    }
    assert_eq!(
        http.get(t.url("/v1/model"))
            .bearer_auth("wrong")
            .send()
            .await
            .unwrap()
            .status(),
        401
    );
    assert_eq!(
        http.get(t.url("/v1/model"))
            .bearer_auth("tok-1")
            .send()
            .await
            .unwrap()
            .status(),
        200
    );
    assert_eq!(
        http.get(t.url("/healthz")).send().await.unwrap().status(),
        200
    );
    assert_eq!(
        http.get(t.url("/metrics")).send().await.unwrap().status(),
        200
    );
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", t.server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let status = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "rth.v1.Policy".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        status.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn new_sessions_beyond_the_cap_are_refused_and_known_ones_go_on() {
    let t = TestServer::start(|cfg| cfg.max_sessions = 1).await;
    let mut c = t.grpc().await;
    c.step(step_req("robot-a", pb::QueryingMode::Async))
        .await
        .unwrap();
    let err = c
        .step(step_req("robot-b", pb::QueryingMode::Async))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted);
    assert!(
        err.message().contains("--max-sessions"),
        "{}",
        err.message()
    );
    let http = reqwest::Client::new();
    let r = http
        .put(t.url("/v1/sessions/robot-c/correction"))
        .json(&serde_json::json!({ "motion": "move arm up" }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 429);
    c.step(step_req("robot-a", pb::QueryingMode::Async))
        .await
        .unwrap();
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wire_integers_out_of_range_are_refused_by_name_not_truncated() {
    let t = TestServer::start(|_| {}).await;
    let mut c = t.grpc().await;
    let err = c
        .set_correction(pb::SetCorrectionRequest {
            session_id: "robot-a".into(),
            motion: "move arm up".into(),
            expire_after_steps: 1_000_000_000_000,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("expire_after_steps:"),
        "{}",
        err.message()
    );
    let mut req = step_req("robot-a", pb::QueryingMode::FixedFrequency);
    req.period = 1 << 40;
    let err = c.step(req).await.unwrap_err();
    assert!(err.message().starts_with("period:"), "{}", err.message());
    let r = reqwest::Client::new()
        .put(t.url("/v1/sessions/robot-a/correction"))
        .json(&serde_json::json!({ "motion": "move arm up", "expire_after_steps": 1_000_000_000_000u64 }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["error"]["field"], "expire_after_steps");
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_first_step_leaves_no_session_behind() {
    let t = TestServer::start(|_| {}).await;
    let mut c = t.grpc().await;
    // The resumed correction is checked inside the step, after the session is looked up.
    let mut req = step_req("robot-x", pb::QueryingMode::Async);
    req.resume = Some(pb::AsyncState {
        step_index: 3,
        next_motion: "move arm up".into(),
        episode_id: "ep-1".into(),
        correction: Some(pb::CorrectionState {
            active: true,
            motion: "juggle the cubes".into(),
            ..Default::default()
        }),
    });
    let err = c.step(req).await.unwrap_err();
    assert!(
        err.message().starts_with("resume.correction.motion:"),
        "{}",
        err.message()
    );
    let err = c
        .get_session(pb::GetSessionRequest {
            session_id: "robot-x".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn waiting_behind_the_same_sessions_earlier_steps_counts_against_the_queue_wait_limit() {
    let t = TestServer::start(|cfg| {
        cfg.queue_capacity = 1024;
        cfg.max_queue_wait_ms = 1;
    })
    .await;
    let c = t.grpc().await;
    // One session at a time never has model work ahead of it in the queue, so
    // only the wait behind its own earlier steps can refuse these.
    let mut tasks = vec![];
    for _ in 0..16 {
        let mut c = c.clone();
        tasks.push(tokio::spawn(async move {
            c.step(step_req("one-robot", pb::QueryingMode::Flat)).await
        }));
    }
    let (mut admitted, mut refused) = (0u64, 0);
    for task in tasks {
        match task.await.unwrap() {
            Ok(_) => admitted += 1,
            Err(status) => {
                assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
                assert!(status.metadata().get("retry-after-ms").is_some());
                refused += 1;
            }
        }
    }
    assert!(admitted >= 1, "the first step of the burst runs");
    assert!(
        refused >= 8,
        "each of 16 steps waits behind the earlier ones, and a step is more than 1 ms of model work: {refused} refused"
    );
    let info = c
        .clone()
        .get_session(pb::GetSessionRequest {
            session_id: "one-robot".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        info.step_index, admitted,
        "refused steps leave the session as it was"
    );
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn steps_that_would_wait_past_the_queue_wait_limit_are_refused_with_a_drain_hint() {
    // A roomy queue: only the expected wait can refuse here.
    let t = TestServer::start(|cfg| {
        cfg.queue_capacity = 1024;
        cfg.max_queue_wait_ms = 1;
    })
    .await;
    let c = t.grpc().await;
    // The first step measures the model's cost per query.
    c.clone()
        .step(step_req("measure", pb::QueryingMode::Sync))
        .await
        .unwrap();
    let mut tasks = vec![];
    for i in 0..64 {
        let mut c = c.clone();
        tasks.push(tokio::spawn(async move {
            c.step(step_req(&format!("burst-{i}"), pb::QueryingMode::Sync))
                .await
        }));
    }
    let (mut admitted, mut refused) = (0, 0);
    for task in tasks {
        match task.await.unwrap() {
            Ok(_) => admitted += 1,
            Err(status) => {
                assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
                assert!(
                    status.message().contains("--max-queue-wait-ms"),
                    "{}",
                    status.message()
                );
                let hint: u64 = status
                    .metadata()
                    .get("retry-after-ms")
                    .expect("a retry hint")
                    .to_str()
                    .unwrap()
                    .parse()
                    .unwrap();
                assert!(hint >= 1);
                refused += 1;
            }
        }
    }
    assert!(admitted >= 1, "an idle server admits the first of a burst");
    assert!(
        refused >= 1,
        "64 queued sync steps are more than 1 ms of model work"
    );
    // Once the burst has drained, steps are admitted again.
    c.clone()
        .step(step_req("after", pb::QueryingMode::Sync))
        .await
        .unwrap();
    t.server.shutdown().await;
}
