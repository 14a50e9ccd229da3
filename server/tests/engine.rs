//! The model thread on a real (untrained) model, without a network:
//! a frame job whose caller has gone costs no model time; a follow-up query
//! reuses its job's image state; an async step's next-step motion is answered
//! after the step, over the same encoding, with the tokens it would have had
//! in the step's own round.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use rth_models::decoding::QueryKind;
use rth_models::Policy;
use rth_server::engine::{Engine, EngineConfig, FollowUp, FrameJob, NextMotion, QuerySpec};
use rth_server::error::ServeError;
use tokio::sync::oneshot;

const TASK: &str = "pick the red cube";

fn pixels(policy: &Policy) -> Tensor {
    let s = policy.config.image_size;
    Tensor::zeros((3, s, s), candle_core::DType::F32, &Device::Cpu).unwrap()
}

fn motion_query(policy: &Policy) -> QuerySpec {
    QuerySpec {
        kind: QueryKind::Motion,
        prompt: policy.motion_prompt(TASK).unwrap(),
        draft: None,
    }
}

fn action_query(policy: &Policy, motion: &str) -> QuerySpec {
    QuerySpec {
        kind: QueryKind::Action,
        prompt: policy.action_prompt(TASK, motion).unwrap(),
        draft: None,
    }
}

fn in_a_minute() -> Instant {
    Instant::now() + Duration::from_secs(60)
}

fn job(policy: &Policy) -> FrameJob {
    FrameJob::new(
        pixels(policy),
        vec![],
        vec![motion_query(policy)],
        in_a_minute(),
    )
}

/// An async step's job: its action query, and its next-step motion answered
/// on the returned channel.
fn async_step(policy: &Policy) -> (FrameJob, oneshot::Receiver<Result<Vec<u32>, ServeError>>) {
    let (reply, motion) = oneshot::channel();
    let mut step = FrameJob::new(
        pixels(policy),
        vec![],
        vec![action_query(policy, "move arm forward")],
        in_a_minute(),
    );
    step.next_motion = Some(NextMotion {
        prompt: motion_query(policy).prompt,
        draft: None,
        wanted: Arc::new(AtomicBool::new(false)),
        reply,
    });
    (step, motion)
}

async fn start(max_wait: Duration) -> (Arc<Policy>, Engine) {
    start_with(max_wait, false).await
}

async fn start_with(max_wait: Duration, next_motion_thread: bool) -> (Arc<Policy>, Engine) {
    let policy = Arc::new(
        rth_models::load_policy_dir(rth_models::UNTRAINED_CHECKPOINT_DIR.as_ref(), &Device::Cpu)
            .unwrap(),
    );
    let engine = Engine::start(
        policy.clone(),
        EngineConfig {
            max_batch: 64,
            max_wait,
            queue_capacity: 8,
            max_queue_wait: Duration::from_secs(60),
            // Deferred motions wait for the action rows however slow the
            // machine: a deferral that times out would change the batches.
            motion_defer: Duration::from_secs(60),
            threads: 1,
            next_motion_thread,
        },
    )
    .unwrap();
    let until = Instant::now() + Duration::from_secs(60);
    while !engine.is_ready() {
        assert!(Instant::now() < until, "the engine did not warm up");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    (policy, engine)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_whose_caller_has_gone_is_dropped_before_any_model_work() {
    // A long batching wait: the job sits in the model thread's hands, not yet
    // admitted, while its caller gives up.
    let (policy, engine) = start(Duration::from_secs(2)).await;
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_motion_first_step_encodes_its_frame_once() {
    let (policy, engine) = start(Duration::ZERO).await;
    let motions = Arc::new(std::sync::Mutex::new(vec![]));
    let (p, seen) = (policy.clone(), motions.clone());
    let action_for: FollowUp = Box::new(move |tokens| {
        let motion = p.motion_text(&tokens[0]).unwrap();
        seen.lock().unwrap().push(motion.clone());
        Ok(vec![action_query(&p, &motion)])
    });
    let mut sync = job(&policy);
    sync.follow_up = Some(action_for);
    let before = policy.model.stats();
    let r = engine.run(sync).await.unwrap();
    let work = policy.model.stats() - before;
    assert_eq!((r.tokens.len(), r.rounds), (2, 2));
    assert_eq!(
        (work.vit_frames, work.prefill_queries),
        (1, 2),
        "one encoding for both queries"
    );
    // The follow-up is the action query for the decoded motion, as if run alone.
    let motion = motions.lock().unwrap()[0].clone();
    assert_eq!(policy.motion_text(&r.tokens[0]).unwrap(), motion);
    let alone = engine
        .run(FrameJob::new(
            pixels(&policy),
            vec![],
            vec![action_query(&policy, &motion)],
            in_a_minute(),
        ))
        .await
        .unwrap();
    assert_eq!(r.tokens[1], alone.tokens[0]);

    // A follow-up that fails fails its job, with its own error.
    let mut failing = job(&policy);
    failing.follow_up = Some(Box::new(|_| {
        Err(ServeError::invalid(
            "task",
            "cannot build the action prompt",
        ))
    }));
    let err = engine.run(failing).await.unwrap_err();
    assert!(err.to_string().contains("cannot build"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frame_queued_while_step_rows_decode_waits_for_them_instead_of_joining_mid_decode() {
    let (policy, engine) = start(Duration::ZERO).await;
    // A motion-first step: a motion round, then its action, a dozen decode
    // steps or more in all.
    let p = policy.clone();
    let action_for: FollowUp = Box::new(move |tokens| {
        let motion = p.motion_text(&tokens[0]).unwrap();
        Ok(vec![action_query(&p, &motion)])
    });
    let mut first = job(&policy);
    first.follow_up = Some(action_for);
    let before = policy.model.stats();
    let running = tokio::spawn({
        let engine = engine.clone();
        async move { engine.run(first).await }
    });
    let until = Instant::now() + Duration::from_secs(60);
    while (policy.model.stats() - before).decode_steps == 0 {
        assert!(Instant::now() < until, "the first job never decoded");
        tokio::task::yield_now().await;
    }
    // Queued while the first job's rows decode.
    let second = engine.run(job(&policy)).await.unwrap();
    let first = running.await.unwrap().unwrap();
    assert_eq!(
        first.batch_sizes,
        vec![1, 1],
        "nothing joined the first job's rows"
    );
    assert_eq!(second.batch_sizes, vec![1]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_next_motion_comes_after_the_action_over_the_same_encoding() {
    let (policy, engine) = start(Duration::ZERO).await;
    let (step, motion) = async_step(&policy);
    let before = policy.model.stats();
    let answered = engine.run(step).await.unwrap();
    assert_eq!(answered.tokens.len(), 1, "the step's reply is its action");
    assert_eq!(answered.batch_sizes, vec![1], "decoded alone");
    let motion = motion.await.unwrap().unwrap();
    let work = policy.model.stats() - before;
    assert_eq!((work.vit_frames, work.prefill_queries), (1, 2));
    // The same tokens as the motion query in a round of its own.
    let alone = engine.run(job(&policy)).await.unwrap();
    assert_eq!(motion, alone.tokens[0]);

    // A next motion nobody waits for any more is never decoded.
    let (step, gone) = async_step(&policy);
    drop(gone);
    let before = policy.model.stats();
    engine.run(step).await.unwrap();
    // Let the model thread look at its deferred motions once more.
    engine.run(job(&policy)).await.unwrap();
    let work = policy.model.stats() - before;
    assert_eq!(
        work.prefill_queries, 2,
        "the two actions' queries only: {work:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_motion_draft_that_passes_saves_the_decode_steps_and_one_that_fails_changes_nothing() {
    let (policy, engine) = start(Duration::ZERO).await;
    let greedy = engine.run(job(&policy)).await.unwrap().tokens.remove(0);
    let wrong = policy
        .motion_draft(if policy.motion_text(&greedy).unwrap() == "stop" {
            "move arm forward"
        } else {
            "stop"
        })
        .unwrap();
    let drafted = |draft: &Vec<u32>| {
        let mut j = job(&policy);
        j.queries[0].draft = Some(draft.clone());
        j
    };

    let before = policy.model.stats();
    let passed = engine.run(drafted(&greedy)).await.unwrap();
    assert_eq!(passed.tokens, vec![greedy.clone()]);
    assert_eq!(
        (policy.model.stats() - before).decode_steps,
        0,
        "no decode step for a draft that passes"
    );
    let before = policy.model.stats();
    let failed = engine.run(drafted(&wrong)).await.unwrap();
    assert_eq!(
        failed.tokens,
        vec![greedy.clone()],
        "decoded as without a draft"
    );
    assert!((policy.model.stats() - before).decode_steps > 0);

    // A motion-first step whose draft passes goes straight on to its action.
    let p = policy.clone();
    let mut sync = drafted(&greedy);
    sync.follow_up = Some(Box::new(move |tokens| {
        Ok(vec![action_query(&p, &p.motion_text(&tokens[0]).unwrap())])
    }));
    let both = engine.run(sync).await.unwrap();
    assert_eq!((both.tokens[0].clone(), both.rounds), (greedy.clone(), 2));
    assert_eq!(both.tokens[1].len(), policy.actions.space().len());

    // A next-step motion's draft, passing or not.
    for draft in [&greedy, &wrong] {
        let (mut step, motion) = async_step(&policy);
        step.next_motion.as_mut().unwrap().draft = Some(draft.clone());
        engine.run(step).await.unwrap();
        assert_eq!(motion.await.unwrap().unwrap(), greedy);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn next_motions_on_their_own_thread_decode_as_on_the_model_thread() {
    let (policy, engine) = start_with(Duration::ZERO, true).await;
    let greedy = engine.run(job(&policy)).await.unwrap().tokens.remove(0);
    let wrong = policy.motion_draft("move arm backward").unwrap();
    for draft in [None, Some(&greedy), Some(&wrong)] {
        let (mut step, motion) = async_step(&policy);
        step.next_motion.as_mut().unwrap().draft = draft.cloned();
        let before = policy.model.stats();
        let answered = engine.run(step).await.unwrap();
        assert_eq!(answered.batch_sizes, vec![1], "the action decoded alone");
        assert_eq!(motion.await.unwrap().unwrap(), greedy, "draft {draft:?}");
        let work = policy.model.stats() - before;
        assert_eq!((work.vit_frames, work.prefill_queries), (1, 2));
    }

    // A next motion nobody waits for any more is never decoded.
    let (step, gone) = async_step(&policy);
    drop(gone);
    let before = policy.model.stats();
    engine.run(step).await.unwrap();
    // The motion thread takes motions in order: once a later one is
    // answered, it is done with the dropped one.
    let (step, later) = async_step(&policy);
    engine.run(step).await.unwrap();
    later.await.unwrap().unwrap();
    let work = policy.model.stats() - before;
    assert_eq!(
        work.prefill_queries, 3,
        "two actions and the later motion: {work:?}"
    );
}
