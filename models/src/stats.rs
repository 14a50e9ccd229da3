//! Operation counters of the model, so tests and benchmarks can check which
//! work a call did (e.g. that a second query over a shared image state runs
//! no ViT and no image-position encoder work).

use std::sync::atomic::{AtomicU64, Ordering};

#[derive(Debug, Default)]
pub struct ModelStats {
    vit_frames: AtomicU64,
    image_encoder_frames: AtomicU64,
    prefill_queries: AtomicU64,
    prefill_tokens: AtomicU64,
    decode_steps: AtomicU64,
    decode_rows: AtomicU64,
}

/// A copy of the counters at one moment; subtract two to get the work in between.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct StatsSnapshot {
    /// Frames that went through the ViT.
    pub vit_frames: u64,
    /// Frames whose image positions went through the encoder.
    pub image_encoder_frames: u64,
    pub prefill_queries: u64,
    pub prefill_tokens: u64,
    /// Batched decode calls.
    pub decode_steps: u64,
    /// Sequences advanced, summed over decode calls.
    pub decode_rows: u64,
}

impl std::ops::Sub for StatsSnapshot {
    type Output = StatsSnapshot;
    fn sub(self, o: Self) -> Self {
        StatsSnapshot {
            vit_frames: self.vit_frames - o.vit_frames,
            image_encoder_frames: self.image_encoder_frames - o.image_encoder_frames,
            prefill_queries: self.prefill_queries - o.prefill_queries,
            prefill_tokens: self.prefill_tokens - o.prefill_tokens,
            decode_steps: self.decode_steps - o.decode_steps,
            decode_rows: self.decode_rows - o.decode_rows,
        }
    }
}

impl ModelStats {
    pub(crate) fn images(&self, frames: usize) {
        self.vit_frames.fetch_add(frames as u64, Ordering::Relaxed);
        self.image_encoder_frames
            .fetch_add(frames as u64, Ordering::Relaxed);
    }

    pub(crate) fn prefill(&self, queries: usize, tokens: usize) {
        self.prefill_queries
            .fetch_add(queries as u64, Ordering::Relaxed);
        self.prefill_tokens
            .fetch_add(tokens as u64, Ordering::Relaxed);
    }

    pub(crate) fn decode(&self, rows: usize) {
        self.decode_steps.fetch_add(1, Ordering::Relaxed);
        self.decode_rows.fetch_add(rows as u64, Ordering::Relaxed);
    }

    pub fn snapshot(&self) -> StatsSnapshot {
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        StatsSnapshot {
            vit_frames: get(&self.vit_frames),
            image_encoder_frames: get(&self.image_encoder_frames),
            prefill_queries: get(&self.prefill_queries),
            prefill_tokens: get(&self.prefill_tokens),
            decode_steps: get(&self.decode_steps),
            decode_rows: get(&self.decode_rows),
        }
    }
}
