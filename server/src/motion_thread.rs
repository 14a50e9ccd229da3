//! The next-motion thread: decodes asynchronous steps' next-step motion
//! queries beside the model thread, on a core of its own, so that a step's
//! action never shares the model thread with the previous step's motion.
//! It takes whatever has queued, prefills it together, answers the queries
//! whose drafts pass and decodes the rest to the end, all in one batch.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Instant;

use rth_models::backend::ImageState;
use rth_models::decoding::{decode_greedy, QueryKind};
use rth_models::threads::side_model_thread;
use rth_models::Policy;

use crate::engine::{answer_next_motion, prefill_next_motions, NextMotion};
use crate::error::ServeError;
use crate::metrics as m;

/// A next-step motion query over its frame's image state.
struct Queued {
    image: Arc<ImageState>,
    motion: NextMotion,
    since: Instant,
}

/// Handle to the next-motion thread; it stops once every handle is gone.
pub struct MotionThread {
    tx: mpsc::Sender<Queued>,
}

impl MotionThread {
    pub fn start(policy: Arc<Policy>) -> anyhow::Result<Self> {
        let pool = side_model_thread("rth-next-motion")?;
        let (tx, rx) = mpsc::channel();
        std::thread::Builder::new()
            .name("rth-next-motion-loop".into())
            .spawn(move || pool.install(move || serve(&policy, &rx)))?;
        Ok(Self { tx })
    }

    /// Queues `motion` over `image`; gives it back if the thread has stopped.
    pub fn submit(&self, image: Arc<ImageState>, motion: NextMotion) -> Result<(), NextMotion> {
        let queued = Queued {
            image,
            motion,
            since: Instant::now(),
        };
        self.tx.send(queued).map_err(|e| e.0.motion)
    }
}

fn serve(policy: &Policy, rx: &mpsc::Receiver<Queued>) {
    while let Ok(first) = rx.recv() {
        let mut batch = vec![first];
        batch.extend(rx.try_iter());
        let before = batch.len();
        batch.retain(|q| !q.motion.reply.is_closed());
        if batch.len() < before {
            metrics::counter!(m::DROPPED_CANCELLED).increment((before - batch.len()) as u64);
        }
        if batch.is_empty() {
            continue;
        }
        let outcome = catch_unwind(AssertUnwindSafe(|| decode(policy, &batch)));
        let results = match outcome {
            Ok(Ok(tokens)) => tokens.into_iter().map(Ok).collect(),
            Ok(Err(e)) => vec![Err(e.to_string()); batch.len()],
            Err(_) => {
                tracing::error!("the model panicked on next-step motions");
                vec![Err("the model failed on this batch".to_string()); batch.len()]
            }
        };
        for (q, result) in batch.into_iter().zip(results) {
            match result {
                Ok(tokens) => answer_next_motion(q.motion.reply, q.since, tokens),
                Err(why) => {
                    let _ = q.motion.reply.send(Err(ServeError::Internal(why)));
                }
            }
        }
    }
}

/// Every query's motion tokens, in order.
fn decode(policy: &Policy, batch: &[Queued]) -> rth_models::Result<Vec<Vec<u32>>> {
    let motions: Vec<(&Arc<ImageState>, &NextMotion)> =
        batch.iter().map(|q| (&q.image, &q.motion)).collect();
    let (prefilled, mut tokens) = prefill_next_motions(policy, &motions)?;
    let rest: Vec<usize> = (0..batch.len()).filter(|&i| tokens[i].is_none()).collect();
    if !rest.is_empty() {
        let queries = rest
            .iter()
            .map(|&i| (QueryKind::Motion, prefilled[i].clone()))
            .collect();
        let decoded = decode_greedy(&policy.model, &policy.constraints, queries, false)?;
        for (&i, f) in rest.iter().zip(decoded) {
            tokens[i] = Some(f.tokens);
        }
    }
    Ok(tokens
        .into_iter()
        .map(|t| t.expect("checked or decoded"))
        .collect())
}
