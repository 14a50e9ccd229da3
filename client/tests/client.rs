//! The typed client against a real server on 127.0.0.1.

use std::time::Duration;

use rth_client::{Client, StepArgs};
use rth_server::config::ServerConfig;

const FRAME: &[u8] = include_bytes!("../../models/tests/fixtures/tabletop.png");

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let server = rth_server::start(ServerConfig::for_tests(dir.path().join("c.rthc")))
        .await
        .unwrap();
    server.wait_ready(Duration::from_secs(60)).await.unwrap();
    let mut c = Client::connect(&format!("http://{}", server.grpc_addr), None)
        .await
        .unwrap();
    assert_eq!(c.model().await.unwrap().trained, Some(true));
    let r = c
        .step(StepArgs::new("cli", "pick the red cube", FRAME.to_vec()))
        .await
        .unwrap();
    assert_eq!((r.step_index, r.action.len()), (0, 8));
    let set = c
        .set_correction("cli", "move arm up", 1, 0.0)
        .await
        .unwrap();
    assert!(set.active);
    let mut watch = c.watch("cli").await.unwrap();
    assert!(watch.message().await.unwrap().unwrap().snapshot);
    let steps = vec![StepArgs::new("cli", "pick the red cube", FRAME.to_vec()); 2];
    let mut responses = c.stream_steps(tokio_stream::iter(steps)).await.unwrap();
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
        c.query_motions(FRAME.to_vec(), "pick the red cube", 2)
            .await
            .unwrap()
            .len(),
        2
    );
    assert!(!c.clear_correction("cli").await.unwrap().active);
    server.shutdown().await;
}
