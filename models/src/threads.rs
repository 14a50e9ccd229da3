//! The model's thread pool. candle parallelizes matmuls with rayon; measured
//! here (STACK-NOTES.md), calling the model from outside the pool makes each
//! parallel op wait for a worker to wake, and leaving `RAYON_NUM_THREADS`
//! unset makes candle query the CPU count on every matmul.

use crate::error::{ModelError, Result};

/// Sets `RAYON_NUM_THREADS` and builds the pool model calls must run in
/// (`pool.install(|| ...)`). Call once at start-up, before other threads start.
pub fn model_thread_pool(threads: usize) -> Result<rayon::ThreadPool> {
    if threads == 0 {
        return Err(ModelError::InvalidConfig(
            "model threads must be >= 1".into(),
        ));
    }
    std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("rth-model-{i}"))
        .build()
        .map_err(|e| {
            ModelError::InvalidConfig(format!("cannot start {threads} model threads: {e}"))
        })
}

/// A pool of one more model thread, for a second model loop beside the
/// first pool's; leaves `RAYON_NUM_THREADS` as [`model_thread_pool`] set it.
pub fn side_model_thread(name: &str) -> Result<rayon::ThreadPool> {
    let name = name.to_string();
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .thread_name(move |_| name.clone())
        .build()
        .map_err(|e| ModelError::InvalidConfig(format!("cannot start a model thread: {e}")))
}

/// The default thread count: all cores.
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}
