//! A frame job whose caller has gone costs no model time: the model thread
//! drops it before encoding or prefilling anything, and a later job still runs.

use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use rth_models::decoding::QueryKind;
use rth_server::engine::{Engine, EngineConfig, FrameJob, QuerySpec};

fn job(policy: &rth_models::Policy) -> FrameJob {
    let s = policy.config.architecture.image_size;
    FrameJob::new(
        Tensor::zeros((3, s, s), candle_core::DType::F32, &Device::Cpu).unwrap(),
        vec![QuerySpec {
            kind: QueryKind::Motion,
            prompt: policy.motion_prompt("pick the red cube").unwrap(),
        }],
        Instant::now() + Duration::from_secs(60),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_whose_caller_has_gone_is_dropped_before_any_model_work() {
    let policy = Arc::new(
        rth_models::load_policy_dir(rth_models::UNTRAINED_CHECKPOINT_DIR.as_ref(), &Device::Cpu)
            .unwrap(),
    );
    // A long batching wait: the job sits in the model thread's hands, not yet
    // admitted, while its caller gives up.
    let engine = Engine::start(
        policy.clone(),
        EngineConfig {
            max_batch: 64,
            max_wait: Duration::from_secs(2),
            queue_capacity: 8,
            max_queue_wait: Duration::from_secs(60),
            motion_defer: Duration::from_millis(20),
            threads: 1,
        },
    )
    .unwrap();
    let until = Instant::now() + Duration::from_secs(60);
    while !engine.is_ready() {
        assert!(Instant::now() < until, "the engine did not warm up");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    // Jobs closer together than the wait make an idle engine wait for more.
    for _ in 0..2 {
        engine.run(job(&policy)).await.unwrap();
    }
    let before = policy.model.stats();
    // The first poll submits the job; the timeout then drops the caller.
    let gone = tokio::time::timeout(Duration::from_millis(1), engine.run(job(&policy))).await;
    assert!(
        gone.is_err(),
        "the job cannot finish within the batching wait"
    );
    // The next job is admitted after the first one's batching wait ends.
    let served = engine.run(job(&policy)).await.unwrap();
    assert_eq!(served.tokens.len(), 1);
    let work = policy.model.stats() - before;
    assert_eq!(
        (work.vit_frames, work.prefill_queries),
        (1, 1),
        "only the job whose caller waited was encoded and prefilled"
    );
}
