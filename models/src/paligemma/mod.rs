//! PaliGemma (SigLIP + Gemma, Hugging Face files) as an RT-H policy backend.
//!
//! A frame runs through the SigLIP vision tower (`candle-transformers`, no
//! head) and the projector once: its [`ImageFeatures`] are shared by every
//! query about the frame. Each query's prefix — the image tokens, `<bos>`, the
//! prompt and "\n" — attends both ways, so the image positions' keys and values
//! depend on the prompt and **cannot** be shared between a step's motion and
//! action queries; only the vision tower and projector output are. Generated
//! tokens attend causally, each row over its own cache ([`gemma`]).

pub mod checkpoint;
pub mod config;
pub mod gemma;
pub mod weights;

use std::path::Path;
use std::sync::Arc;

use candle_core::{DType, Device, Module, Tensor};
use candle_transformers::models::siglip;

use crate::error::{ModelError, Result};
use crate::stats::{ModelStats, StatsSnapshot};
use config::PaliGemmaConfig;
use gemma::{Gemma, HfLinear, RowCache};
use weights::KeyLayout;

/// Most queries prefilled in one batch: a prefix is hundreds of positions
/// (PaliGemma-3B: 256 image tokens and the prompt), so a few queries already
/// fill the matmuls, and larger batches only grow the MLP's intermediates.
const PREFILL_CHUNK: usize = 4;

/// A frame's projector output `[1, image_tokens, hidden]`, shared by its queries.
pub struct ImageFeatures {
    features: Tensor,
}

/// A query after its prefix ran: its cache and the first generated token's logits.
pub struct PrefilledQuery {
    pub image: Arc<ImageFeatures>,
    cache: RowCache,
    first_logits: Tensor,
    pub prompt_len: usize,
}

struct Row {
    query: Arc<PrefilledQuery>,
    /// `None` while the row's first logits (from its prefill) are not yet handed out.
    cache: Option<RowCache>,
}

/// Rows being decoded together; each has its own cache and length, so rows
/// join and leave between any two steps.
pub struct DecodeBatch {
    rows: Vec<Row>,
}

impl DecodeBatch {
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Tokens row `i` has been fed after its prefix.
    pub fn position(&self, row: usize) -> usize {
        let r = &self.rows[row];
        r.cache
            .as_ref()
            .map_or(0, |c| 1 + c.len() - r.query.cache.len())
    }

    pub fn join(&mut self, query: Arc<PrefilledQuery>) -> usize {
        self.rows.push(Row { query, cache: None });
        self.rows.len() - 1
    }

    /// Keeps the rows at `indices`, in that order; an index may repeat.
    pub fn retain(&mut self, indices: &[usize]) -> Result<()> {
        crate::backend::check_rows(indices, self.rows.len())?;
        self.rows = indices
            .iter()
            .map(|&i| Row {
                query: self.rows[i].query.clone(),
                cache: self.rows[i].cache.clone(),
            })
            .collect();
        Ok(())
    }
}

pub struct PaliGemma {
    config: PaliGemmaConfig,
    vision: siglip::VisionModel,
    vision_dtype: DType,
    projector: HfLinear,
    gemma: Gemma,
    /// Longest generated sequence a query may have (with its start token).
    max_decode_len: usize,
    encode_chunk: usize,
    stats: ModelStats,
    device: Device,
}

impl PaliGemma {
    /// Loads the model from a checkpoint directory's `config.json` and weights.
    pub fn load(
        dir: &Path,
        config: PaliGemmaConfig,
        dtype: DType,
        device: &Device,
    ) -> Result<Self> {
        let files = weights::weight_files(dir)?;
        let vb = weights::map_weights(&files, dtype, device)?;
        // candle's CPU convolution has no bf16 kernel: there the vision tower
        // and projector run in f32 (for PaliGemma-3B 0.4 B of its 2.9 B weights).
        let vision_dtype = if dtype == DType::BF16 && device.is_cpu() {
            DType::F32
        } else {
            dtype
        };
        let vision_vb = weights::map_weights(&files, vision_dtype, device)?;
        let layout = KeyLayout::detect(|n| vb.contains_tensor(n), config.tie_word_embeddings)?;
        let named = |e: candle_core::Error| {
            ModelError::Checkpoint(format!(
                "{}: {}",
                if files.len() == 1 {
                    weights::SINGLE_FILE
                } else {
                    weights::INDEX_FILE
                },
                e.to_string().lines().next().unwrap_or_default()
            ))
        };
        let strip = |p: &str| p.trim_end_matches('.').to_string();
        let vision = siglip::VisionModel::new(
            &config.vision.to_candle(),
            false,
            vision_vb.pp(strip(&layout.vision)),
        )
        .map_err(named)?;
        let projector = HfLinear::new(
            vision_vb.pp(strip(&layout.projector)).pp("linear"),
            config.vision.hidden_size,
            config.projection_dim,
            true,
        )
        .map_err(named)?;
        let head = layout
            .head
            .as_ref()
            .map(|h| vb.get((config.text.vocab_size, config.text.hidden_size), h))
            .transpose()
            .map_err(named)?;
        let gemma =
            Gemma::new(&config.text, vb.pp(strip(&layout.language)), head).map_err(named)?;
        Ok(Self {
            config,
            vision,
            vision_dtype,
            projector,
            gemma,
            max_decode_len: 64,
            encode_chunk: 16,
            stats: ModelStats::default(),
            device: device.clone(),
        })
    }

    pub fn config(&self) -> &PaliGemmaConfig {
        &self.config
    }

    pub fn dtype(&self) -> DType {
        self.gemma.dtype()
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn stats(&self) -> StatsSnapshot {
        self.stats.snapshot()
    }

    pub fn max_decode_len(&self) -> usize {
        self.max_decode_len
    }

    /// Sets the longest generated sequence (start token included) and how
    /// many frames the vision tower takes at once.
    pub fn set_limits(&mut self, max_decode_len: usize, encode_frames: usize) -> Result<()> {
        if max_decode_len < 2 || encode_frames == 0 {
            return Err(ModelError::InvalidConfig(
                "decode length must be >= 2 and encode frames >= 1".into(),
            ));
        }
        self.max_decode_len = max_decode_len;
        self.encode_chunk = encode_frames;
        Ok(())
    }

    pub fn parameter_count(&self) -> usize {
        let v = &self.config.vision;
        let patches = v.image_tokens();
        let layer = 4 * (v.hidden_size * v.hidden_size + v.hidden_size)
            + 2 * v.hidden_size * v.intermediate_size
            + v.intermediate_size
            + v.hidden_size
            + 4 * v.hidden_size;
        let vision = 3 * v.patch_size * v.patch_size * v.hidden_size
            + v.hidden_size
            + patches * v.hidden_size
            + v.num_hidden_layers * layer
            + 2 * v.hidden_size;
        let projector = v.hidden_size * self.config.projection_dim + self.config.projection_dim;
        vision + projector + self.gemma.parameter_count(self.config.tie_word_embeddings)
    }

    /// The vision tower and projector over frames `[B, 3, S, S]`, in chunks.
    pub fn encode_images(&self, pixels: &Tensor) -> Result<Vec<Arc<ImageFeatures>>> {
        let (b, c, h, w) = pixels.dims4()?;
        let s = self.config.vision.image_size;
        if c != 3 || h != s || w != s {
            return Err(ModelError::InvalidFrame(format!(
                "pixels must be [B, 3, {s}, {s}], got {:?}",
                pixels.dims()
            )));
        }
        let mut out = Vec::with_capacity(b);
        for start in (0..b).step_by(self.encode_chunk) {
            let len = self.encode_chunk.min(b - start);
            let chunk = pixels.narrow(0, start, len)?.to_dtype(self.vision_dtype)?;
            let features = self
                .projector
                .forward(&self.vision.forward(&chunk)?)?
                .to_dtype(self.dtype())?;
            for i in 0..len {
                out.push(Arc::new(ImageFeatures {
                    features: features.narrow(0, i, 1)?,
                }));
            }
        }
        self.stats.images(b);
        Ok(out)
    }

    /// Runs each query's prefix (its frame's image features, then the prompt
    /// ids: `<bos>`, prompt, "\n"), in chunks of at most [`PREFILL_CHUNK`]
    /// queries, each padded to its longest prompt; results in input order.
    pub fn prefill(&self, items: &[(&Arc<ImageFeatures>, &[u32])]) -> Result<Vec<PrefilledQuery>> {
        let mut order: Vec<usize> = (0..items.len()).collect();
        order.sort_by_key(|&i| items[i].1.len());
        let mut out: Vec<Option<PrefilledQuery>> = (0..items.len()).map(|_| None).collect();
        for chunk in order.chunks(PREFILL_CHUNK) {
            let part: Vec<_> = chunk.iter().map(|&i| items[i]).collect();
            for (&i, q) in chunk.iter().zip(self.prefill_chunk(&part)?) {
                out[i] = Some(q);
            }
        }
        Ok(out
            .into_iter()
            .map(|q| q.expect("every item is in one chunk"))
            .collect())
    }

    fn prefill_chunk(
        &self,
        items: &[(&Arc<ImageFeatures>, &[u32])],
    ) -> Result<Vec<PrefilledQuery>> {
        if items.is_empty() {
            return Ok(vec![]);
        }
        let vocab = self.config.text.vocab_size;
        for (_, prompt) in items {
            if prompt.is_empty() {
                return Err(ModelError::InvalidPrompt("prompt is empty".into()));
            }
            if let Some(&t) = prompt.iter().find(|&&t| t as usize >= vocab) {
                return Err(ModelError::InvalidPrompt(format!(
                    "token id {t} is outside the vocabulary of {vocab}"
                )));
            }
        }
        let longest = items.iter().map(|(_, p)| p.len()).max().unwrap_or(0);
        let image_tokens = self.config.vision.image_tokens();
        let mut rows = Vec::with_capacity(items.len());
        let mut lens = Vec::with_capacity(items.len());
        for (image, prompt) in items {
            let mut ids = prompt.to_vec();
            ids.resize(longest, 0);
            let ids = Tensor::from_vec(ids, (1, longest), &self.device)?;
            let text = self.gemma.embed_tokens(&ids)?;
            rows.push(Tensor::cat(&[&image.features, &text], 1)?);
            lens.push(image_tokens + prompt.len());
        }
        let x = Tensor::cat(&rows, 0)?;
        let (caches, logits) = self.gemma.prefill(&x, &lens)?;
        self.stats
            .prefill(items.len(), items.iter().map(|(_, p)| p.len()).sum());
        items
            .iter()
            .zip(caches)
            .enumerate()
            .map(|(i, ((image, prompt), cache))| {
                Ok(PrefilledQuery {
                    image: (*image).clone(),
                    cache,
                    first_logits: logits.narrow(0, i, 1)?,
                    prompt_len: prompt.len(),
                })
            })
            .collect()
    }

    pub fn new_batch(&self) -> DecodeBatch {
        DecodeBatch { rows: vec![] }
    }

    /// One decode step: a row's first step hands out its prefill's logits (its
    /// input, the start token, is the "\n" the prefix already ended with); every
    /// other row is fed its token. Returns logits `[B, vocab]`.
    pub fn decode_step(&self, batch: &mut DecodeBatch, tokens: &[u32]) -> Result<Tensor> {
        crate::backend::check_step_tokens(tokens, batch.len(), self.config.text.vocab_size)?;
        if (0..batch.len()).any(|i| batch.position(i) >= self.max_decode_len) {
            return Err(ModelError::InvalidPrompt(format!(
                "a sequence reached the {} positions a query may generate",
                self.max_decode_len
            )));
        }
        let fed: Vec<usize> = (0..batch.len())
            .filter(|&i| batch.rows[i].cache.is_some())
            .collect();
        let mut logits: Vec<Option<Tensor>> = vec![None; batch.len()];
        if !fed.is_empty() {
            let caches: Vec<&RowCache> = fed
                .iter()
                .map(|&i| batch.rows[i].cache.as_ref().expect("filtered"))
                .collect();
            let ids: Vec<u32> = fed.iter().map(|&i| tokens[i]).collect();
            let ids = Tensor::from_vec(ids, (fed.len(), 1), &self.device)?;
            let (out, grown) = self.gemma.extend(&caches, &ids)?;
            let out = out.squeeze(1)?;
            for (j, (&i, cache)) in fed.iter().zip(grown).enumerate() {
                logits[i] = Some(out.narrow(0, j, 1)?);
                batch.rows[i].cache = Some(cache);
            }
            self.stats.decode(fed.len());
        }
        for (i, row) in batch.rows.iter_mut().enumerate() {
            if row.cache.is_none() {
                logits[i] = Some(row.query.first_logits.clone());
                row.cache = Some(row.query.cache.clone());
            }
        }
        let logits: Vec<Tensor> = logits.into_iter().map(|l| l.expect("set")).collect();
        Ok(Tensor::cat(&logits, 0)?)
    }

    /// Teacher-forced logits `[B, T, vocab]` for `inputs` `[B, T]` (the start
    /// token, then targets shifted right), as step-by-step decoding computes them.
    pub fn decode_teacher_forced(
        &self,
        queries: &[&PrefilledQuery],
        inputs: &Tensor,
    ) -> Result<Tensor> {
        let (b, t) = inputs.dims2()?;
        if b != queries.len() || t == 0 || t > self.max_decode_len {
            return Err(ModelError::InvalidPrompt(format!(
                "teacher-forced inputs {:?} do not fit {} queries and {} positions",
                inputs.dims(),
                queries.len(),
                self.max_decode_len
            )));
        }
        let first: Vec<&Tensor> = queries.iter().map(|q| &q.first_logits).collect();
        let first = Tensor::cat(&first, 0)?.unsqueeze(1)?;
        if t == 1 {
            return Ok(first);
        }
        let caches: Vec<&RowCache> = queries.iter().map(|q| &q.cache).collect();
        let (rest, _) = self
            .gemma
            .extend(&caches, &inputs.narrow(1, 1, t - 1)?.contiguous()?)?;
        Ok(Tensor::cat(&[&first, &rest], 1)?)
    }
}

/// The devices `--device` takes: `cpu`, or `cuda` / `metal` (device 0) in a
/// build with that cargo feature; a build without it says so.
pub fn parse_device(name: &str) -> Result<Device> {
    let device = match name {
        "cpu" => Ok(Device::Cpu),
        "cuda" => Device::new_cuda(0),
        "metal" => Device::new_metal(0),
        other => {
            return Err(ModelError::InvalidConfig(format!(
                "device {other:?} is not cpu, cuda or metal"
            )))
        }
    };
    device.map_err(|e| ModelError::InvalidConfig(format!("device {name}: {e}")))
}

/// The dtype names `--dtype` takes.
pub fn parse_dtype(name: &str) -> Result<DType> {
    match name {
        "f32" => Ok(DType::F32),
        "bf16" => Ok(DType::BF16),
        "f16" => Ok(DType::F16),
        other => Err(ModelError::InvalidConfig(format!(
            "dtype {other:?} is not f32, bf16 or f16"
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_and_dtypes_are_named_or_refused_by_name() {
        assert!(parse_device("cpu").unwrap().is_cpu());
        let err = parse_device("tpu").unwrap_err().to_string();
        assert!(err.contains("tpu"), "{err}");
        if !cfg!(feature = "cuda") {
            let err = parse_device("cuda").unwrap_err().to_string();
            assert!(err.contains("device cuda"), "{err}");
        }
        assert_eq!(parse_dtype("bf16").unwrap(), DType::BF16);
        assert!(parse_dtype("f64").unwrap_err().to_string().contains("f64"));
    }
}
