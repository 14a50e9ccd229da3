//! Encodes an asynchronous step's frame on a model thread of its own while the
//! step waits for its previous step's motion query, which is still decoding
//! on the engine thread. Without it a robot that sends its next frame as soon
//! as it has its action pays for that motion's remaining decode steps and then
//! for its own frame's encoding, one after the other on one core; with it the
//! two run at once on the machine's second core, and the step's action query
//! joins the engine with its image state ready.
//!
//! One frame at a time: when the encoder is busy, the step's frame is encoded
//! by the engine as before, so under load this thread adds at most one core's
//! worth of encoding and never holds a queue of its own.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;

use candle_core::Tensor;
use rth_models::model::ImageState;
use rth_models::threads::side_thread_pool;
use rth_models::Policy;
use tokio::sync::oneshot;

use crate::error::ServeError;

struct Request {
    pixels: Tensor,
    state: Vec<f32>,
    reply: oneshot::Sender<Result<Arc<ImageState>, ServeError>>,
}

#[derive(Clone)]
pub struct EncodeAhead {
    tx: mpsc::SyncSender<Request>,
    /// Set from a frame's hand-over until its image state is ready.
    busy: Arc<AtomicBool>,
}

impl EncodeAhead {
    /// Starts the encoder thread. Its matmuls run in a one-thread pool of its
    /// own, whatever `--threads` gives the engine.
    pub fn start(policy: Arc<Policy>) -> anyhow::Result<Self> {
        let pool = side_thread_pool("rth-encode-ahead")?;
        // Room for the one frame `busy` lets through.
        let (tx, rx) = mpsc::sync_channel::<Request>(1);
        let busy = Arc::new(AtomicBool::new(false));
        let thread_busy = busy.clone();
        std::thread::Builder::new()
            .name("rth-encode-ahead-host".into())
            .spawn(move || {
                pool.install(|| {
                    for request in rx {
                        if request.reply.is_closed() {
                            thread_busy.store(false, Ordering::SeqCst);
                            continue;
                        }
                        let encoded = catch_unwind(AssertUnwindSafe(|| {
                            policy.encode_pixels(&[request.pixels], &[request.state])
                        }));
                        let result = match encoded {
                            Ok(Ok(mut images)) => images
                                .pop()
                                .ok_or_else(|| ServeError::Internal("no image state".into())),
                            Ok(Err(e)) => Err(ServeError::Internal(e.to_string())),
                            Err(_) => {
                                tracing::error!("encoding a frame ahead panicked");
                                Err(ServeError::Internal(
                                    "the model failed on this frame".into(),
                                ))
                            }
                        };
                        // Free before the reply, so its receiver can hand over the next frame.
                        thread_busy.store(false, Ordering::SeqCst);
                        let _ = request.reply.send(result);
                    }
                })
            })?;
        Ok(Self { tx, busy })
    }

    /// Starts encoding the frame if the encoder is free; `None` if it is busy
    /// (the engine encodes the frame then). Dropping the receiver abandons it.
    pub fn try_encode(
        &self,
        pixels: &Tensor,
        state: &[f32],
    ) -> Option<oneshot::Receiver<Result<Arc<ImageState>, ServeError>>> {
        if self
            .busy
            .compare_exchange(false, true, Ordering::SeqCst, Ordering::SeqCst)
            .is_err()
        {
            return None;
        }
        let (reply, done) = oneshot::channel();
        let request = Request {
            pixels: pixels.clone(),
            state: state.to_vec(),
            reply,
        };
        // The channel is empty while `busy` was clear; it fails only once the
        // thread has stopped, and then stays busy.
        self.tx.try_send(request).ok().map(|()| done)
    }
}
