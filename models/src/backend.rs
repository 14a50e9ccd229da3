//! The one interface the engine and the querying modes talk to: encode a
//! batch of frames, prefill queries over an encoded frame, one batched decode
//! step over live rows, drop rows. Each model family implements it in its own
//! folder ([`crate::tabletop`], [`crate::paligemma`]); this enum dispatches.
//!
//! What a family shares between a frame's two queries differs: the tabletop
//! model shares the image's encoder states and cross keys/values; PaliGemma
//! shares the vision tower and projector output only (its prefix attends both
//! ways, so the prompt changes the image positions' keys and values).

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};

use crate::error::{ModelError, Result};
use crate::paligemma::{self, PaliGemma};
use crate::stats::StatsSnapshot;
use crate::tabletop::model::{self as tabletop, RthModel};

/// A loaded model of one family.
pub enum Backend {
    Tabletop(RthModel),
    PaliGemma(PaliGemma),
}

/// A frame's prompt-independent work, shared by every query about it.
pub enum ImageState {
    Tabletop(Arc<tabletop::ImageState>),
    PaliGemma(Arc<paligemma::ImageFeatures>),
}

/// A query after prefill, ready to join a [`DecodeBatch`].
pub enum PrefilledQuery {
    Tabletop(Arc<tabletop::PrefilledQuery>),
    PaliGemma(Arc<paligemma::PrefilledQuery>),
}

/// Rows decoded together; they join and leave between steps.
pub enum DecodeBatch {
    Tabletop(tabletop::DecodeBatch),
    PaliGemma(paligemma::DecodeBatch),
}

/// One query to prefill: a prompt over a frame's image state.
pub struct PrefillItem<'a> {
    pub image: &'a Arc<ImageState>,
    pub prompt: &'a [u32],
}

/// Checks the rows a batch is asked to keep (an index may repeat).
pub(crate) fn check_rows(indices: &[usize], rows: usize) -> Result<()> {
    match indices.iter().find(|&&i| i >= rows) {
        Some(&bad) => Err(ModelError::InvalidPrompt(format!(
            "row {bad} is not in a batch of {rows}"
        ))),
        None => Ok(()),
    }
}

/// Checks one decode step's input: a token per row, each in the vocabulary.
pub(crate) fn check_step_tokens(tokens: &[u32], rows: usize, vocab: usize) -> Result<()> {
    if tokens.len() != rows || rows == 0 {
        return Err(ModelError::InvalidPrompt(format!(
            "decode step got {} tokens for a batch of {rows}",
            tokens.len()
        )));
    }
    match tokens.iter().find(|&&t| t as usize >= vocab) {
        Some(&t) => Err(ModelError::InvalidPrompt(format!(
            "token id {t} is outside the vocabulary"
        ))),
        None => Ok(()),
    }
}

fn mixed() -> ModelError {
    ModelError::InvalidPrompt("a state of one model family was given to another".into())
}

impl DecodeBatch {
    pub fn len(&self) -> usize {
        match self {
            DecodeBatch::Tabletop(b) => b.len(),
            DecodeBatch::PaliGemma(b) => b.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Adds a freshly prefilled query as the last row; returns its index.
    pub fn join(&mut self, query: Arc<PrefilledQuery>) -> Result<usize> {
        match self {
            DecodeBatch::Tabletop(b) => match &*query {
                PrefilledQuery::Tabletop(q) => b.join(q.clone()),
                PrefilledQuery::PaliGemma(_) => Err(mixed()),
            },
            DecodeBatch::PaliGemma(b) => match &*query {
                PrefilledQuery::PaliGemma(q) => Ok(b.join(q.clone())),
                PrefilledQuery::Tabletop(_) => Err(mixed()),
            },
        }
    }

    /// Keeps the rows at `indices`, in that order; an index may repeat.
    pub fn retain(&mut self, indices: &[usize]) -> Result<()> {
        match self {
            DecodeBatch::Tabletop(b) => b.retain(indices),
            DecodeBatch::PaliGemma(b) => b.retain(indices),
        }
    }
}

/// What `GetModel` and `/v1/model` say about the backend.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BackendInfo {
    /// `tabletop` or `paligemma`.
    pub family: &'static str,
    pub parameters: usize,
    /// The dtype the weights run in (`f32`, `bf16`, `f16`).
    pub dtype: &'static str,
    /// What a frame's queries share.
    pub shared_per_frame: &'static str,
}

pub fn dtype_name(dtype: DType) -> &'static str {
    match dtype {
        DType::F32 => "f32",
        DType::BF16 => "bf16",
        DType::F16 => "f16",
        _ => "other",
    }
}

impl Backend {
    pub fn device(&self) -> &Device {
        match self {
            Backend::Tabletop(m) => m.device(),
            Backend::PaliGemma(m) => m.device(),
        }
    }

    pub fn stats(&self) -> StatsSnapshot {
        match self {
            Backend::Tabletop(m) => m.stats(),
            Backend::PaliGemma(m) => m.stats(),
        }
    }

    pub fn info(&self, parameters: usize) -> BackendInfo {
        match self {
            Backend::Tabletop(_) => BackendInfo {
                family: "tabletop",
                parameters,
                dtype: "f32",
                shared_per_frame: "ViT, the encoder's image positions and their cross keys/values",
            },
            Backend::PaliGemma(m) => BackendInfo {
                family: "paligemma",
                parameters,
                dtype: dtype_name(m.dtype()),
                shared_per_frame: "SigLIP vision tower and projector output",
            },
        }
    }

    /// The tabletop model, for what only it does (training, its benchmarks).
    pub fn tabletop(&self) -> Result<&RthModel> {
        match self {
            Backend::Tabletop(m) => Ok(m),
            Backend::PaliGemma(_) => Err(ModelError::Checkpoint(
                "this needs a tabletop (rth) checkpoint; the loaded one is PaliGemma".into(),
            )),
        }
    }

    /// Longest output, in tokens including the start token, a query may decode.
    pub fn max_decode_len(&self) -> usize {
        match self {
            Backend::Tabletop(m) => m.config().max_decode_len,
            Backend::PaliGemma(m) => m.max_decode_len(),
        }
    }

    /// Encodes frames `[B, 3, S, S]` with their robot states `[B, state_dim]`
    /// (for a model that reads them).
    pub fn encode_images(
        &self,
        pixels: &Tensor,
        states: Option<&Tensor>,
    ) -> Result<Vec<Arc<ImageState>>> {
        Ok(match self {
            Backend::Tabletop(m) => m
                .encode_images(pixels, states)?
                .into_iter()
                .map(|s| Arc::new(ImageState::Tabletop(s)))
                .collect(),
            Backend::PaliGemma(m) => m
                .encode_images(pixels)?
                .into_iter()
                .map(|s| Arc::new(ImageState::PaliGemma(s)))
                .collect(),
        })
    }

    pub fn prefill(&self, items: &[PrefillItem<'_>]) -> Result<Vec<PrefilledQuery>> {
        match self {
            Backend::Tabletop(m) => {
                let items = items
                    .iter()
                    .map(|i| match &**i.image {
                        ImageState::Tabletop(image) => Ok(tabletop::PrefillItem {
                            image,
                            prompt: i.prompt,
                        }),
                        ImageState::PaliGemma(_) => Err(mixed()),
                    })
                    .collect::<Result<Vec<_>>>()?;
                Ok(m.prefill(&items)?
                    .into_iter()
                    .map(|q| PrefilledQuery::Tabletop(Arc::new(q)))
                    .collect())
            }
            Backend::PaliGemma(m) => {
                let items = items
                    .iter()
                    .map(|i| match &**i.image {
                        ImageState::PaliGemma(image) => Ok((image, i.prompt)),
                        ImageState::Tabletop(_) => Err(mixed()),
                    })
                    .collect::<Result<Vec<_>>>()?;
                Ok(m.prefill(&items)?
                    .into_iter()
                    .map(|q| PrefilledQuery::PaliGemma(Arc::new(q)))
                    .collect())
            }
        }
    }

    pub fn new_batch(&self) -> DecodeBatch {
        match self {
            Backend::Tabletop(m) => DecodeBatch::Tabletop(m.new_batch()),
            Backend::PaliGemma(m) => DecodeBatch::PaliGemma(m.new_batch()),
        }
    }

    /// Feeds one token to every row; returns logits `[B, vocab]`.
    pub fn decode_step(&self, batch: &mut DecodeBatch, tokens: &[u32]) -> Result<Tensor> {
        match (self, batch) {
            (Backend::Tabletop(m), DecodeBatch::Tabletop(b)) => m.decode_step(b, tokens),
            (Backend::PaliGemma(m), DecodeBatch::PaliGemma(b)) => m.decode_step(b, tokens),
            _ => Err(mixed()),
        }
    }

    /// Teacher-forced logits `[B, T, vocab]` of `inputs` `[B, T]` (the start
    /// token, then the targets shifted right).
    pub fn decode_teacher_forced(
        &self,
        queries: &[&PrefilledQuery],
        inputs: &Tensor,
    ) -> Result<Tensor> {
        match self {
            Backend::Tabletop(m) => {
                let qs = queries
                    .iter()
                    .map(|q| match q {
                        PrefilledQuery::Tabletop(q) => Ok(&**q),
                        PrefilledQuery::PaliGemma(_) => Err(mixed()),
                    })
                    .collect::<Result<Vec<_>>>()?;
                m.decode_teacher_forced(&qs, inputs)
            }
            Backend::PaliGemma(m) => {
                let qs = queries
                    .iter()
                    .map(|q| match q {
                        PrefilledQuery::PaliGemma(q) => Ok(&**q),
                        PrefilledQuery::Tabletop(_) => Err(mixed()),
                    })
                    .collect::<Result<Vec<_>>>()?;
                m.decode_teacher_forced(&qs, inputs)
            }
        }
    }
}
