//! The RT-H policy network at small size, in the shape of PaLI-X: a ViT turns
//! a frame into image tokens; an encoder reads `[image tokens; prompt tokens]`
//! and a decoder generates output tokens with cross-attention.
//!
//! The encoder uses a prefix mask: image positions attend only to image
//! positions, prompt positions attend to everything. So a frame's image work
//! (ViT, image positions of the encoder, their cross-attention keys/values) is
//! independent of the prompt and is computed once, by [`RthModel::encode_images`],
//! into an [`ImageState`] that all queries about that frame share. Then
//! [`RthModel::prefill`] runs only prompt positions, and
//! [`RthModel::decode_step`] advances any set of sequences in a [`DecodeBatch`],
//! which sequences can join and leave between steps.

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use super::spatial_softmax;
use crate::config::ArchConfig;
use crate::error::{ModelError, Result};
use crate::nn::{
    additive_mask, attention, embedding_table, lookup, merge_heads, single_query_attention,
    softmax_last_dim, split_heads, Activation, Kernels, LayerNorm, Linear, Mlp,
};
use crate::stats::{ModelStats, StatsSnapshot};

/// Keys and values of one attention layer, each `[B, H, T, Dh]`.
pub type KeyValues = (Tensor, Tensor);

struct SelfAttention {
    qkv: Linear,
    out: Linear,
    heads: usize,
}

impl SelfAttention {
    fn new(vb: VarBuilder, width: usize, heads: usize) -> candle_core::Result<Self> {
        Ok(Self {
            qkv: Linear::new(vb.pp("qkv"), width, 3 * width)?,
            out: Linear::new(vb.pp("out"), width, width)?,
            heads,
        })
    }

    fn project(&self, h: &Tensor) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
        let width = h.dim(2)?;
        let qkv = self.qkv.forward(h)?;
        let part = |i: usize| split_heads(&qkv.narrow(2, i * width, width)?, self.heads);
        Ok((part(0)?, part(1)?, part(2)?))
    }
}

/// Pre-LN transformer block used by the ViT and the encoder. Queries attend to
/// `[prefix keys; own keys]`; returns the new activations and the own keys/values.
struct EncoderBlock {
    norm1: LayerNorm,
    attn: SelfAttention,
    norm2: LayerNorm,
    mlp: Mlp,
}

impl EncoderBlock {
    fn new(vb: VarBuilder, cfg: &ArchConfig) -> candle_core::Result<Self> {
        let (w, eps) = (cfg.width, cfg.layer_norm_eps);
        Ok(Self {
            norm1: LayerNorm::new(vb.pp("norm1"), w, eps)?,
            attn: SelfAttention::new(vb.pp("attn"), w, cfg.heads)?,
            norm2: LayerNorm::new(vb.pp("norm2"), w, eps)?,
            mlp: Mlp::new(vb.pp("mlp"), w, cfg.mlp_dim, cfg.activation)?,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        prefix: Option<&KeyValues>,
        mask: Option<&Tensor>,
        kernels: Kernels,
    ) -> candle_core::Result<(Tensor, KeyValues)> {
        let (q, k, v) = self.attn.project(&self.norm1.forward(x, kernels)?)?;
        let (keys, values) = match prefix {
            Some((pk, pv)) => (Tensor::cat(&[pk, &k], 2)?, Tensor::cat(&[pv, &v], 2)?),
            None => (k.clone(), v.clone()),
        };
        let a = merge_heads(&attention(&q, &keys, &values, mask, kernels)?)?;
        let x = (x + self.attn.out.forward(&a)?)?;
        let x = (&x
            + self
                .mlp
                .forward(&self.norm2.forward(&x, kernels)?, kernels)?)?;
        Ok((x, (k, v)))
    }
}

struct DecoderBlock {
    norm1: LayerNorm,
    self_attn: SelfAttention,
    norm2: LayerNorm,
    cross_q: Linear,
    cross_kv: Linear,
    cross_out: Linear,
    norm3: LayerNorm,
    mlp: Mlp,
    heads: usize,
}

impl DecoderBlock {
    fn new(vb: VarBuilder, cfg: &ArchConfig) -> candle_core::Result<Self> {
        let (w, eps) = (cfg.width, cfg.layer_norm_eps);
        Ok(Self {
            norm1: LayerNorm::new(vb.pp("norm1"), w, eps)?,
            self_attn: SelfAttention::new(vb.pp("self_attn"), w, cfg.heads)?,
            norm2: LayerNorm::new(vb.pp("norm2"), w, eps)?,
            cross_q: Linear::new(vb.pp("cross_attn.q"), w, w)?,
            cross_kv: Linear::new(vb.pp("cross_attn.kv"), w, 2 * w)?,
            cross_out: Linear::new(vb.pp("cross_attn.out"), w, w)?,
            norm3: LayerNorm::new(vb.pp("norm3"), w, eps)?,
            mlp: Mlp::new(vb.pp("mlp"), w, cfg.mlp_dim, cfg.activation)?,
            heads: cfg.heads,
        })
    }

    /// Cross-attention keys/values of encoder outputs `[B, M, D]`.
    fn cross_keys_values(&self, enc: &Tensor) -> candle_core::Result<KeyValues> {
        let width = enc.dim(2)?;
        let kv = self.cross_kv.forward(enc)?;
        Ok((
            split_heads(&kv.narrow(2, 0, width)?, self.heads)?,
            split_heads(&kv.narrow(2, width, width)?, self.heads)?,
        ))
    }

    fn forward(
        &self,
        x: &Tensor,
        past: Option<&KeyValues>,
        self_mask: &Tensor,
        cross: &KeyValues,
        cross_mask: &Tensor,
        kernels: Kernels,
    ) -> candle_core::Result<(Tensor, KeyValues)> {
        let (q, k, v) = self.self_attn.project(&self.norm1.forward(x, kernels)?)?;
        let (keys, values) = match past {
            Some((pk, pv)) => (Tensor::cat(&[pk, &k], 2)?, Tensor::cat(&[pv, &v], 2)?),
            None => (k, v),
        };
        let attend = if q.dim(2)? == 1 {
            single_query_attention
        } else {
            attention
        };
        let a = merge_heads(&attend(&q, &keys, &values, Some(self_mask), kernels)?)?;
        let x = (x + self.self_attn.out.forward(&a)?)?;
        let q = split_heads(
            &self.cross_q.forward(&self.norm2.forward(&x, kernels)?)?,
            self.heads,
        )?;
        let a = merge_heads(&attention(
            &q,
            &cross.0,
            &cross.1,
            Some(cross_mask),
            kernels,
        )?)?;
        let x = (&x + self.cross_out.forward(&a)?)?;
        let x = (&x
            + self
                .mlp
                .forward(&self.norm3.forward(&x, kernels)?, kernels)?)?;
        Ok((x, (keys, values)))
    }
}

/// A frame's prompt-independent work, shared by every query about that frame:
/// per encoder layer the keys/values of the image positions, and per decoder
/// layer the cross-attention keys/values of the image positions. Each `[1, H, N, Dh]`.
pub struct ImageState {
    encoder_kv: Vec<KeyValues>,
    cross_kv: Vec<KeyValues>,
}

impl ImageState {
    pub fn image_tokens(&self) -> usize {
        self.encoder_kv[0].0.dim(2).expect("rank 4")
    }
}

/// A query after prefill: its frame's shared state plus the cross-attention
/// keys/values of its own prompt positions (`[1, H, P, Dh]` per decoder layer).
pub struct PrefilledQuery {
    pub image: Arc<ImageState>,
    prompt_cross_kv: Vec<KeyValues>,
    pub prompt_len: usize,
}

impl PrefilledQuery {
    fn cross_len(&self) -> usize {
        self.image.image_tokens() + self.prompt_len
    }
}

/// One query to prefill: a prompt over a frame's image state.
pub struct PrefillItem<'a> {
    pub image: &'a Arc<ImageState>,
    pub prompt: &'a [u32],
}

struct DecodeRow {
    query: Arc<PrefilledQuery>,
    /// Self-attention columns before this one belong to rows that came earlier.
    first_column: usize,
    /// Tokens this row has fed to the decoder so far.
    position: usize,
}

/// Sequences being decoded together. Rows may join ([`DecodeBatch::join`])
/// and leave ([`DecodeBatch::retain`]) between steps; each has its own
/// self-attention history and length. All rows' cached keys/values live in one
/// `[B, H, C, Dh]` tensor per layer, and each row masks the columns written
/// before it joined, so a step costs the same few ops at any batch size.
pub struct DecodeBatch {
    rows: Vec<DecodeRow>,
    self_kv: Vec<Option<KeyValues>>,
    columns: usize,
    cross: Option<(Vec<KeyValues>, Tensor)>,
    heads: usize,
    head_dim: usize,
    device: Device,
}

impl DecodeBatch {
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Tokens row `i` has decoded so far (its position in the decoder).
    pub fn position(&self, row: usize) -> usize {
        self.rows[row].position
    }

    /// Adds a freshly prefilled query as the last row; returns its index.
    pub fn join(&mut self, query: Arc<PrefilledQuery>) -> Result<usize> {
        if self.columns > 0 {
            for kv in self.self_kv.iter_mut() {
                let (k, v) = kv.as_ref().expect("columns > 0 means a cache");
                let zeros = Tensor::zeros(
                    (1, self.heads, self.columns, self.head_dim),
                    DType::F32,
                    &self.device,
                )?;
                *kv = Some((Tensor::cat(&[k, &zeros], 0)?, Tensor::cat(&[v, &zeros], 0)?));
            }
        }
        self.rows.push(DecodeRow {
            query,
            first_column: self.columns,
            position: 0,
        });
        Ok(self.rows.len() - 1)
    }

    /// Keeps the rows at `indices`, in that order; an index may repeat (beam
    /// search forks a row that way). Columns no remaining row can see are dropped.
    pub fn retain(&mut self, indices: &[usize]) -> Result<()> {
        crate::backend::check_rows(indices, self.rows.len())?;
        let stacked_all = self.stacked_rows() == self.rows.len();
        let rows: Vec<DecodeRow> = indices
            .iter()
            .map(|&i| {
                let r = &self.rows[i];
                DecodeRow {
                    query: r.query.clone(),
                    first_column: r.first_column,
                    position: r.position,
                }
            })
            .collect();
        self.rows = rows;
        if self.rows.is_empty() {
            self.self_kv.iter_mut().for_each(|kv| *kv = None);
            self.columns = 0;
            self.cross = None;
            return Ok(());
        }
        let drop = self.rows.iter().map(|r| r.first_column).min().unwrap_or(0);
        let ids = Tensor::new(
            indices.iter().map(|&i| i as u32).collect::<Vec<_>>(),
            &self.device,
        )?;
        let keep = self.columns - drop;
        for kv in self.self_kv.iter_mut() {
            if let Some((k, v)) = kv.as_ref() {
                let k = k.index_select(&ids, 0)?.narrow(2, drop, keep)?;
                let v = v.index_select(&ids, 0)?.narrow(2, drop, keep)?;
                *kv = if keep == 0 { None } else { Some((k, v)) };
            }
        }
        self.columns = keep;
        for r in self.rows.iter_mut() {
            r.first_column -= drop;
        }
        if let Some((cross, mask)) = self.cross.take().filter(|_| stacked_all) {
            let cross = cross
                .iter()
                .map(|(k, v)| Ok((k.index_select(&ids, 0)?, v.index_select(&ids, 0)?)))
                .collect::<candle_core::Result<Vec<_>>>()?;
            self.cross = Some((cross, mask.index_select(&ids, 0)?));
        }
        Ok(())
    }

    /// Rows whose cross keys/values are in the stack: the first ones; rows
    /// that joined since are stacked at the next decode step.
    fn stacked_rows(&self) -> usize {
        self.cross.as_ref().map_or(0, |(_, mask)| mask.dims()[0])
    }

    /// Brings the stacked cross keys/values up to the batch's rows. Rows that
    /// joined since the last step are stacked on their own, padded to the
    /// stack's length, and appended in one copy; only a row longer than the
    /// stack restacks every row (as does the first step).
    fn stack_joined(&mut self, layers: usize) -> Result<()> {
        let stacked = self.stacked_rows();
        if stacked == self.rows.len() && self.cross.is_some() {
            return Ok(());
        }
        let joined: Vec<&PrefilledQuery> = self.rows[stacked..]
            .iter()
            .map(|r| r.query.as_ref())
            .collect();
        let stack_len = self.cross.as_ref().map(|(_, mask)| mask.dims()[3]);
        self.cross = Some(match (self.cross.take(), stack_len) {
            (Some((cross, mask)), Some(len)) if joined.iter().all(|q| q.cross_len() <= len) => {
                let (rows, rows_mask) = stack_cross(&joined, layers, len, &self.device)?;
                let cross = cross
                    .iter()
                    .zip(&rows)
                    .map(|((k, v), (rk, rv))| {
                        Ok((Tensor::cat(&[k, rk], 0)?, Tensor::cat(&[v, rv], 0)?))
                    })
                    .collect::<candle_core::Result<Vec<_>>>()?;
                (cross, Tensor::cat(&[&mask, &rows_mask], 0)?)
            }
            _ => {
                let all: Vec<&PrefilledQuery> =
                    self.rows.iter().map(|r| r.query.as_ref()).collect();
                stack_cross(&all, layers, 0, &self.device)?
            }
        });
        Ok(())
    }

    fn self_mask(&self) -> Result<Tensor> {
        let width = self.columns + 1;
        let mut valid = Vec::with_capacity(self.rows.len() * width);
        for r in &self.rows {
            valid.extend((0..width).map(|c| c >= r.first_column));
        }
        Ok(Tensor::from_vec(
            additive_mask(&valid),
            (self.rows.len(), 1, 1, width),
            &self.device,
        )?)
    }
}

/// Splits indices sorted by length into runs of at most `limit` whose longest
/// length is at most 1.25× the shortest, so padding wastes little work.
fn length_groups(sorted: &[usize], len: impl Fn(usize) -> usize, limit: usize) -> Vec<&[usize]> {
    let mut groups = Vec::new();
    let mut start = 0;
    for i in 1..=sorted.len() {
        let full = i - start == limit;
        let too_long = i < sorted.len() && 4 * len(sorted[i]) > 5 * len(sorted[start]);
        if i == sorted.len() || full || too_long {
            groups.push(&sorted[start..i]);
            start = i;
        }
    }
    groups
}

/// Stacks cross-attention keys/values `[image; prompt]` of several queries,
/// padded to the longest or to `at_least` positions, with the additive mask
/// `[B, 1, 1, M]` that hides the padding.
fn stack_cross(
    queries: &[&PrefilledQuery],
    layers: usize,
    at_least: usize,
    device: &Device,
) -> candle_core::Result<(Vec<KeyValues>, Tensor)> {
    let longest = queries
        .iter()
        .map(|q| q.cross_len())
        .max()
        .unwrap_or(0)
        .max(at_least);
    let mut stacked = Vec::with_capacity(layers);
    for layer in 0..layers {
        let mut ks = Vec::with_capacity(queries.len());
        let mut vs = Vec::with_capacity(queries.len());
        for q in queries {
            let (ik, iv) = &q.image.cross_kv[layer];
            let (pk, pv) = &q.prompt_cross_kv[layer];
            let pad = longest - q.cross_len();
            if pad == 0 {
                ks.push(Tensor::cat(&[ik, pk], 2)?);
                vs.push(Tensor::cat(&[iv, pv], 2)?);
            } else {
                let (_, h, _, dh) = ik.dims4()?;
                let zeros = Tensor::zeros((1, h, pad, dh), DType::F32, device)?;
                ks.push(Tensor::cat(&[ik, pk, &zeros], 2)?);
                vs.push(Tensor::cat(&[iv, pv, &zeros], 2)?);
            }
        }
        stacked.push((Tensor::cat(&ks, 0)?, Tensor::cat(&vs, 0)?));
    }
    let mut valid = Vec::with_capacity(queries.len() * longest);
    for q in queries {
        valid.extend((0..longest).map(|j| j < q.cross_len()));
    }
    let mask = Tensor::from_vec(
        additive_mask(&valid),
        (queries.len(), 1, 1, longest),
        device,
    )?;
    Ok((stacked, mask))
}

/// How many frames or queries one encode or prefill call processes at once.
/// Larger batches fall out of cache on CPU: measured here (see
/// `models/README.md`), encoding ran at 2.2 ms a frame in batches of 4 but
/// 3.0–3.6 ms a frame in batches of 64.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchLimits {
    pub encode_frames: usize,
    pub prefill_queries: usize,
}

impl Default for BatchLimits {
    fn default() -> Self {
        Self {
            encode_frames: 8,
            prefill_queries: 16,
        }
    }
}

/// Name of the mean training frame in a checkpoint's weights (not trained).
pub const PIXEL_MEAN: &str = "vit.pixel_mean";

/// The mean training frame `[1, 3, S, S]` in normalized pixels, which
/// [`RthModel::encode_images`] subtracts from every frame. With a fixed camera
/// the static scene then contributes almost nothing and what moves (the arm,
/// the objects) dominates the patches. Zeros for checkpoints without one.
fn pixel_mean(vit_vb: &VarBuilder, cfg: &ArchConfig) -> candle_core::Result<Tensor> {
    let shape = (1, 3, cfg.image_size, cfg.image_size);
    if vit_vb.contains_tensor("pixel_mean") {
        vit_vb.get(shape, "pixel_mean")
    } else {
        Tensor::zeros(shape, DType::F32, vit_vb.device())
    }
}

/// Names of the robot state's normalization in a checkpoint's weights (not
/// trained): `(state - mean) / std` is what the state token embeds.
pub const STATE_MEAN: &str = "vit.state_mean";
pub const STATE_STD: &str = "vit.state_std";

/// The robot state's token: the normalized state through a linear map, for
/// a model with `state_dim > 0`.
struct StateToken {
    mean: Tensor,
    std: Tensor,
    embed: Linear,
}

impl StateToken {
    fn new(vit_vb: &VarBuilder, cfg: &ArchConfig) -> candle_core::Result<Option<Self>> {
        let n = cfg.state_dim;
        if n == 0 {
            return Ok(None);
        }
        Ok(Some(Self {
            mean: vit_vb.get_with_hints(n, "state_mean", candle_nn::Init::Const(0.0))?,
            std: vit_vb.get_with_hints(n, "state_std", candle_nn::Init::Const(1.0))?,
            embed: Linear::new(vit_vb.pp("state_embed"), n, cfg.width)?,
        }))
    }

    /// `[B, state_dim]` → `[B, 1, width]`.
    fn forward(&self, states: &Tensor) -> candle_core::Result<Tensor> {
        let normalized = states.broadcast_sub(&self.mean)?.broadcast_div(&self.std)?;
        self.embed.forward(&normalized)?.unsqueeze(1)
    }
}

/// Spatial-softmax keypoints, as in robot-learning CNNs, on the centred
/// pixels themselves: per keypoint a learned colour score for every pixel,
/// softmaxed over the frame, gives an expected (x, y) in [-1, 1]; all
/// coordinates go through a linear map into one token. With the mean frame
/// subtracted, the static scene scores near zero and a keypoint can lock on
/// one object's colour; the decoder then gets where it is as numbers, to the
/// pixel, instead of having to find a patch by attention.
struct KeypointToken {
    /// `[3, K]` colour weights and `[K]` biases of the per-pixel scores.
    score_weight: Tensor,
    score_bias: Tensor,
    embed: Linear,
    /// `[S·S, 2]` pixel centres, row-major, x then y.
    grid: Tensor,
    /// The `S` pixel centres along either axis.
    centres: Vec<f32>,
}

/// Starting scale of the keypoint colour scores: a strongly coloured pixel
/// of the centred frame (≈ ±1) then outscores the near-zero background by
/// enough that a keypoint starts on objects, not on the frame's centre.
const KEYPOINT_SCORE_INIT_STD: f64 = 5.0;

impl KeypointToken {
    fn new(vit_vb: &VarBuilder, cfg: &ArchConfig) -> candle_core::Result<Option<Self>> {
        let k = cfg.keypoints;
        if k == 0 {
            return Ok(None);
        }
        let s = cfg.image_size;
        let centre = |i: usize| (2.0 * i as f32 + 1.0) / s as f32 - 1.0;
        let centres: Vec<f32> = (0..s).map(centre).collect();
        let grid: Vec<f32> = (0..s * s)
            .flat_map(|n| [centres[n % s], centres[n / s]])
            .collect();
        let scores_vb = vit_vb.pp("keypoint_scores");
        let init = candle_nn::Init::Randn {
            mean: 0.0,
            stdev: KEYPOINT_SCORE_INIT_STD,
        };
        Ok(Some(Self {
            score_weight: scores_vb.get_with_hints((3, k), "weight", init)?,
            score_bias: scores_vb.get_with_hints(k, "bias", candle_nn::Init::Const(0.0))?,
            embed: Linear::new(vit_vb.pp("keypoint_embed"), 2 * k, cfg.width)?,
            grid: Tensor::from_vec(grid, (s * s, 2), vit_vb.device())?,
            centres,
        }))
    }

    /// Centred pixels `[B, 3, S, S]` → keypoint coordinates `[B, K, 2]`.
    fn coordinates(&self, pixels: &Tensor, kernels: Kernels) -> candle_core::Result<Tensor> {
        if kernels == Kernels::Fused {
            let fused = spatial_softmax::keypoint_coordinates(
                pixels,
                &self.score_weight,
                &self.score_bias,
                &self.centres,
            )?;
            if let Some(coordinates) = fused {
                return Ok(coordinates);
            }
        }
        let (b, c, h, w) = pixels.dims4()?;
        let k = self.score_bias.dim(0)?;
        // [K, 3] × [B, 3, S·S] → [B, K, S·S], contiguous: scoring in this
        // layout needs no transposed copy of the pixels or of the scores.
        let scores = self
            .score_weight
            .t()?
            .broadcast_matmul(&pixels.reshape((b, c, h * w))?)?
            .broadcast_add(&self.score_bias.reshape((k, 1))?)?;
        // Each keypoint's distribution over the pixels, then its expected position.
        softmax_last_dim(&scores, kernels)?
            .reshape((b * k, h * w))?
            .matmul(&self.grid)?
            .reshape((b, k, 2))
    }

    /// Centred pixels `[B, 3, S, S]` → `[B, 1, width]`.
    fn forward(&self, pixels: &Tensor, kernels: Kernels) -> candle_core::Result<Tensor> {
        let coords = self.coordinates(pixels, kernels)?;
        let flat = coords.reshape((pixels.dim(0)?, coords.dim(1)? * 2))?;
        self.embed.forward(&flat)?.unsqueeze(1)
    }
}

/// The patch-wise stem ([`ArchConfig::stem_cell`]): the cells of each patch
/// through one shared linear map and the activation.
struct PatchStem {
    cells: Linear,
    cell: usize,
    per_side: usize,
    activation: Activation,
}

impl PatchStem {
    fn new(vit_vb: &VarBuilder, cfg: &ArchConfig) -> candle_core::Result<Option<Self>> {
        if cfg.stem_cell == 0 {
            return Ok(None);
        }
        let cell = cfg.stem_cell;
        Ok(Some(Self {
            cells: Linear::new(vit_vb.pp("stem"), 3 * cell * cell, cfg.stem_channels)?,
            cell,
            per_side: cfg.stem_cells_per_side(),
            activation: cfg.activation,
        }))
    }

    /// Patches `[B, N, 3·P·P]` (channel, row, column) → `[B, N, R·R·C]`: the
    /// R×R cells of each patch in row-major order, C features each.
    fn forward(&self, patches: &Tensor, kernels: Kernels) -> candle_core::Result<Tensor> {
        let (b, n, _) = patches.dims3()?;
        let (r, c) = (self.per_side, self.cell);
        let cells = patches
            .reshape((b * n, 3, r, c, r, c))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b * n * r * r, 3 * c * c))?;
        let features = self
            .activation
            .apply(&self.cells.forward(&cells)?, kernels)?;
        features.reshape((b, n, ()))
    }
}

/// The whole network.
pub struct RthModel {
    cfg: ArchConfig,
    limits: BatchLimits,
    kernels: Kernels,
    device: Device,
    pixel_mean: Tensor,
    stem: Option<PatchStem>,
    patch_embed: Linear,
    vit_positions: Tensor,
    state_token: Option<StateToken>,
    keypoint_token: Option<KeypointToken>,
    vit: Vec<EncoderBlock>,
    vit_norm: LayerNorm,
    image_proj: Linear,
    token_embedding: Tensor,
    prompt_positions: Tensor,
    encoder: Vec<EncoderBlock>,
    encoder_norm: LayerNorm,
    decoder_positions: Tensor,
    decoder: Vec<DecoderBlock>,
    decoder_norm: LayerNorm,
    lm_head: Linear,
    stats: ModelStats,
}

impl RthModel {
    /// Builds the network from `vb` (loaded weights, or an initializer).
    pub fn new(cfg: &ArchConfig, vb: VarBuilder, kernels: Kernels) -> candle_core::Result<Self> {
        let d = cfg.width;
        let vit_vb = vb.pp("vit");
        let enc_vb = vb.pp("encoder");
        let dec_vb = vb.pp("decoder");
        Ok(Self {
            pixel_mean: pixel_mean(&vit_vb, cfg)?,
            stem: PatchStem::new(&vit_vb, cfg)?,
            patch_embed: Linear::new(vit_vb.pp("patch_embed"), cfg.patch_embed_inputs(), d)?,
            vit_positions: embedding_table(vit_vb.clone(), cfg.patch_tokens(), d, "positions")?,
            state_token: StateToken::new(&vit_vb, cfg)?,
            keypoint_token: KeypointToken::new(&vit_vb, cfg)?,
            vit: (0..cfg.vit_layers)
                .map(|i| EncoderBlock::new(vit_vb.pp(format!("layers.{i}")), cfg))
                .collect::<candle_core::Result<_>>()?,
            vit_norm: LayerNorm::new(vit_vb.pp("norm"), d, cfg.layer_norm_eps)?,
            image_proj: Linear::new(vb.pp("image_proj"), d, d)?,
            token_embedding: embedding_table(vb.clone(), cfg.vocab_size, d, "token_embedding")?,
            prompt_positions: embedding_table(
                enc_vb.clone(),
                cfg.max_prompt_len,
                d,
                "prompt_positions",
            )?,
            encoder: (0..cfg.encoder_layers)
                .map(|i| EncoderBlock::new(enc_vb.pp(format!("layers.{i}")), cfg))
                .collect::<candle_core::Result<_>>()?,
            encoder_norm: LayerNorm::new(enc_vb.pp("norm"), d, cfg.layer_norm_eps)?,
            decoder_positions: embedding_table(dec_vb.clone(), cfg.max_decode_len, d, "positions")?,
            decoder: (0..cfg.decoder_layers)
                .map(|i| DecoderBlock::new(dec_vb.pp(format!("layers.{i}")), cfg))
                .collect::<candle_core::Result<_>>()?,
            decoder_norm: LayerNorm::new(dec_vb.pp("norm"), d, cfg.layer_norm_eps)?,
            lm_head: Linear::new(vb.pp("lm_head"), d, cfg.vocab_size)?,
            cfg: cfg.clone(),
            limits: BatchLimits::default(),
            kernels,
            device: vb.device().clone(),
            stats: ModelStats::default(),
        })
    }

    pub fn config(&self) -> &ArchConfig {
        &self.cfg
    }

    pub fn batch_limits(&self) -> BatchLimits {
        self.limits
    }

    pub fn set_batch_limits(&mut self, limits: BatchLimits) -> Result<()> {
        if limits.encode_frames == 0 || limits.prefill_queries == 0 {
            return Err(ModelError::InvalidConfig(
                "batch limits must be at least 1".into(),
            ));
        }
        self.limits = limits;
        Ok(())
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn stats(&self) -> StatsSnapshot {
        self.stats.snapshot()
    }

    /// The spatial-softmax keypoints `[B, K, 2]` (x, y in [-1, 1]) of a batch
    /// of frames `[B, 3, S, S]`, the same ones the keypoint token embeds; None
    /// for a model without keypoints. Training supervises them with where the
    /// objects are (`rth-models train --object-loss`).
    pub fn keypoint_coordinates(&self, pixels: &Tensor) -> Result<Option<Tensor>> {
        let Some(keypoints) = &self.keypoint_token else {
            return Ok(None);
        };
        let centered = pixels.broadcast_sub(&self.pixel_mean)?;
        Ok(Some(keypoints.coordinates(&centered, self.kernels)?))
    }

    /// `[B, 3, S, S]` → `[B, N, 3·P·P]` patches in row-major patch order.
    fn patchify(&self, pixels: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = pixels.dims4()?;
        let (s, p) = (self.cfg.image_size, self.cfg.patch_size);
        if c != 3 || h != s || w != s {
            return Err(ModelError::InvalidFrame(format!(
                "pixels must be [B, 3, {s}, {s}], got {:?}",
                pixels.dims()
            )));
        }
        let g = s / p;
        Ok(pixels
            .reshape((b, 3, g, p, g, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b, g * g, 3 * p * p))?)
    }

    /// The ViT and the image positions of the encoder for a batch of frames
    /// `[B, 3, S, S]` and, for a model that reads one, their robot states
    /// `[B, state_dim]` (ignored by a pixels-only model), run in chunks of at
    /// most [`BatchLimits::encode_frames`].
    pub fn encode_images(
        &self,
        pixels: &Tensor,
        states: Option<&Tensor>,
    ) -> Result<Vec<Arc<ImageState>>> {
        let batch = pixels.dim(0)?;
        let states = match (&self.state_token, states) {
            (None, _) => None,
            (Some(_), Some(s)) if s.dims() == [batch, self.cfg.state_dim] => Some(s),
            (Some(_), Some(s)) => {
                return Err(ModelError::InvalidFrame(format!(
                    "state must be [{batch}, {}], got {:?}",
                    self.cfg.state_dim,
                    s.dims()
                )))
            }
            (Some(_), None) => {
                return Err(ModelError::InvalidFrame(format!(
                    "state is required: the model reads {} robot state values beside the frame",
                    self.cfg.state_dim
                )))
            }
        };
        let chunk = self.limits.encode_frames;
        let mut out = Vec::with_capacity(batch);
        for start in (0..batch).step_by(chunk) {
            let len = chunk.min(batch - start);
            let part = states.map(|s| s.narrow(0, start, len)).transpose()?;
            out.extend(self.encode_chunk(&pixels.narrow(0, start, len)?, part.as_ref())?);
        }
        Ok(out)
    }

    fn encode_chunk(
        &self,
        pixels: &Tensor,
        states: Option<&Tensor>,
    ) -> Result<Vec<Arc<ImageState>>> {
        let batch = pixels.dim(0)?;
        let centered = pixels.broadcast_sub(&self.pixel_mean)?;
        let mut patches = self.patchify(&centered)?;
        if let Some(stem) = &self.stem {
            patches = stem.forward(&patches, self.kernels)?;
        }
        let mut x = self
            .patch_embed
            .forward(&patches)?
            .broadcast_add(&self.vit_positions)?;
        if let (Some(token), Some(states)) = (&self.state_token, states) {
            x = Tensor::cat(&[&x, &token.forward(states)?], 1)?;
        }
        for block in &self.vit {
            x = block.forward(&x, None, None, self.kernels)?.0;
        }
        let mut x = self
            .image_proj
            .forward(&self.vit_norm.forward(&x, self.kernels)?)?;
        if let Some(keypoints) = &self.keypoint_token {
            x = Tensor::cat(&[&x, &keypoints.forward(&centered, self.kernels)?], 1)?;
        }
        let mut encoder_kv = Vec::with_capacity(self.encoder.len());
        for block in &self.encoder {
            let (next, kv) = block.forward(&x, None, None, self.kernels)?;
            encoder_kv.push(kv);
            x = next;
        }
        let enc = self.encoder_norm.forward(&x, self.kernels)?;
        let cross_kv = self
            .decoder
            .iter()
            .map(|block| block.cross_keys_values(&enc))
            .collect::<candle_core::Result<Vec<_>>>()?;
        self.stats.images(batch);
        let frame = |kv: &KeyValues, b: usize| -> candle_core::Result<KeyValues> {
            Ok((kv.0.narrow(0, b, 1)?, kv.1.narrow(0, b, 1)?))
        };
        (0..batch)
            .map(|b| {
                Ok(Arc::new(ImageState {
                    encoder_kv: encoder_kv
                        .iter()
                        .map(|kv| frame(kv, b))
                        .collect::<candle_core::Result<_>>()?,
                    cross_kv: cross_kv
                        .iter()
                        .map(|kv| frame(kv, b))
                        .collect::<candle_core::Result<_>>()?,
                }))
            })
            .collect()
    }

    /// Runs the prompt positions of many queries, over their frames' shared
    /// image states. Queries are grouped by prompt length into chunks of at
    /// most [`BatchLimits::prefill_queries`] whose longest prompt is at most
    /// 1.25× their shortest, each padded to its longest prompt and masked;
    /// results come back in input order.
    pub fn prefill(&self, items: &[PrefillItem<'_>]) -> Result<Vec<PrefilledQuery>> {
        let mut order: Vec<usize> = (0..items.len()).collect();
        order.sort_by_key(|&i| items[i].prompt.len());
        let mut out: Vec<Option<PrefilledQuery>> = (0..items.len()).map(|_| None).collect();
        for group in length_groups(
            &order,
            |i| items[i].prompt.len(),
            self.limits.prefill_queries,
        ) {
            let chunk: Vec<PrefillItem> = group
                .iter()
                .map(|&i| PrefillItem {
                    image: items[i].image,
                    prompt: items[i].prompt,
                })
                .collect();
            for (&i, q) in group.iter().zip(self.prefill_chunk(&chunk)?) {
                out[i] = Some(q);
            }
        }
        Ok(out
            .into_iter()
            .map(|q| q.expect("every item is in one chunk"))
            .collect())
    }

    fn prefill_chunk(&self, items: &[PrefillItem<'_>]) -> Result<Vec<PrefilledQuery>> {
        if items.is_empty() {
            return Ok(vec![]);
        }
        let max_len = self.cfg.max_prompt_len;
        for item in items {
            if item.prompt.is_empty() || item.prompt.len() > max_len {
                return Err(ModelError::InvalidPrompt(format!(
                    "prompt has {} tokens, must be 1..={max_len}",
                    item.prompt.len()
                )));
            }
            if let Some(&t) = item
                .prompt
                .iter()
                .find(|&&t| t as usize >= self.cfg.vocab_size)
            {
                return Err(ModelError::InvalidPrompt(format!(
                    "token id {t} is outside the vocabulary of {}",
                    self.cfg.vocab_size
                )));
            }
        }
        let batch = items.len();
        let longest = items.iter().map(|i| i.prompt.len()).max().unwrap_or(0);
        let image_tokens = items[0].image.image_tokens();
        let mut ids = Vec::with_capacity(batch * longest);
        let mut valid = Vec::with_capacity(batch * (image_tokens + longest));
        for item in items {
            ids.extend_from_slice(item.prompt);
            ids.extend(std::iter::repeat_n(0u32, longest - item.prompt.len()));
            valid.extend(std::iter::repeat_n(true, image_tokens));
            valid.extend((0..longest).map(|j| j < item.prompt.len()));
        }
        let ids = Tensor::from_vec(ids, (batch, longest), &self.device)?;
        let mask = Tensor::from_vec(
            additive_mask(&valid),
            (batch, 1, 1, image_tokens + longest),
            &self.device,
        )?;
        let mut x = lookup(&self.token_embedding, &ids)?
            .broadcast_add(&self.prompt_positions.narrow(0, 0, longest)?)?;
        for (layer, block) in self.encoder.iter().enumerate() {
            let ks: Vec<&Tensor> = items.iter().map(|i| &i.image.encoder_kv[layer].0).collect();
            let vs: Vec<&Tensor> = items.iter().map(|i| &i.image.encoder_kv[layer].1).collect();
            let prefix = (Tensor::cat(&ks, 0)?, Tensor::cat(&vs, 0)?);
            x = block
                .forward(&x, Some(&prefix), Some(&mask), self.kernels)?
                .0;
        }
        let enc = self.encoder_norm.forward(&x, self.kernels)?;
        let cross = self
            .decoder
            .iter()
            .map(|block| block.cross_keys_values(&enc))
            .collect::<candle_core::Result<Vec<_>>>()?;
        self.stats
            .prefill(batch, items.iter().map(|i| i.prompt.len()).sum());
        items
            .iter()
            .enumerate()
            .map(|(b, item)| {
                let len = item.prompt.len();
                let own = |t: &Tensor| t.narrow(0, b, 1)?.narrow(2, 0, len);
                Ok(PrefilledQuery {
                    image: item.image.clone(),
                    prompt_cross_kv: cross
                        .iter()
                        .map(|(k, v)| Ok((own(k)?, own(v)?)))
                        .collect::<candle_core::Result<_>>()?,
                    prompt_len: len,
                })
            })
            .collect()
    }

    pub fn new_batch(&self) -> DecodeBatch {
        DecodeBatch {
            rows: vec![],
            self_kv: vec![None; self.decoder.len()],
            columns: 0,
            cross: None,
            heads: self.cfg.heads,
            head_dim: self.cfg.head_dim(),
            device: self.device.clone(),
        }
    }

    /// Feeds one token to every row of the batch; returns logits `[B, vocab]`.
    pub fn decode_step(&self, batch: &mut DecodeBatch, tokens: &[u32]) -> Result<Tensor> {
        crate::backend::check_step_tokens(tokens, batch.len(), self.cfg.vocab_size)?;
        if let Some(r) = batch
            .rows
            .iter()
            .find(|r| r.position >= self.cfg.max_decode_len)
        {
            return Err(ModelError::InvalidPrompt(format!(
                "a sequence reached the decoder's {} positions (at {})",
                self.cfg.max_decode_len, r.position
            )));
        }
        let b = batch.len();
        batch.stack_joined(self.decoder.len())?;
        let ids = Tensor::from_vec(tokens.to_vec(), (b, 1), &self.device)?;
        let positions: Vec<u32> = batch.rows.iter().map(|r| r.position as u32).collect();
        let positions = Tensor::from_vec(positions, (b, 1), &self.device)?;
        let mut x =
            (lookup(&self.token_embedding, &ids)? + lookup(&self.decoder_positions, &positions)?)?;
        let self_mask = batch.self_mask()?;
        let (cross, cross_mask) = batch.cross.as_ref().expect("built above");
        for (layer, block) in self.decoder.iter().enumerate() {
            let (next, kv) = block.forward(
                &x,
                batch.self_kv[layer].as_ref(),
                &self_mask,
                &cross[layer],
                cross_mask,
                self.kernels,
            )?;
            batch.self_kv[layer] = Some(kv);
            x = next;
        }
        batch.columns += 1;
        for r in batch.rows.iter_mut() {
            r.position += 1;
        }
        self.stats.decode(b);
        let logits = self
            .lm_head
            .forward(&self.decoder_norm.forward(&x, self.kernels)?)?;
        Ok(logits.squeeze(1)?)
    }

    /// Teacher-forced decoder over whole target sequences, for training:
    /// `inputs` is `[B, T]` (start token, then targets shifted right); returns
    /// logits `[B, T, vocab]`. Every position attends to itself and earlier ones.
    pub fn decode_teacher_forced(
        &self,
        queries: &[&PrefilledQuery],
        inputs: &Tensor,
    ) -> Result<Tensor> {
        let (b, t) = inputs.dims2()?;
        if b != queries.len() || t == 0 || t > self.cfg.max_decode_len {
            return Err(ModelError::InvalidPrompt(format!(
                "teacher-forced inputs {:?} do not fit {} queries and {} positions",
                inputs.dims(),
                queries.len(),
                self.cfg.max_decode_len
            )));
        }
        let (cross, cross_mask) = stack_cross(queries, self.decoder.len(), 0, &self.device)?;
        let causal: Vec<bool> = (0..t).flat_map(|i| (0..t).map(move |j| j <= i)).collect();
        let self_mask = Tensor::from_vec(additive_mask(&causal), (1, 1, t, t), &self.device)?;
        let mut x = lookup(&self.token_embedding, inputs)?
            .broadcast_add(&self.decoder_positions.narrow(0, 0, t)?)?;
        for (layer, block) in self.decoder.iter().enumerate() {
            x = block
                .forward(
                    &x,
                    None,
                    &self_mask,
                    &cross[layer],
                    &cross_mask,
                    self.kernels,
                )?
                .0;
        }
        Ok(self
            .lm_head
            .forward(&self.decoder_norm.forward(&x, self.kernels)?)?)
    }
}

impl ArchConfig {
    fn block_flops(&self, queries: f64, keys: f64) -> f64 {
        let (d, m) = (self.width as f64, self.mlp_dim as f64);
        queries * (2.0 * d * 3.0 * d + 2.0 * d * d + 4.0 * d * m) + 4.0 * queries * keys * d
    }

    /// Matmul FLOPs of encoding one frame (ViT, image positions, cross keys/values).
    pub fn encode_flops(&self) -> f64 {
        let n = self.image_tokens() as f64;
        let d = self.width as f64;
        let patches = self.patch_tokens() as f64;
        let cell_pixels = (3 * self.stem_cell * self.stem_cell) as f64;
        let stem = 2.0
            * patches
            * self.stem_cells_per_side().pow(2) as f64
            * cell_pixels
            * self.stem_channels as f64;
        let patch = stem + 2.0 * patches * self.patch_embed_inputs() as f64 * d;
        let layers = (self.vit_layers + self.encoder_layers) as f64 * self.block_flops(n, n);
        let proj = 2.0 * n * d * d;
        let cross = self.decoder_layers as f64 * 2.0 * n * d * 2.0 * d;
        patch + layers + proj + cross
    }

    /// Matmul FLOPs of prefilling one prompt of `prompt_len` tokens.
    pub fn prefill_flops(&self, prompt_len: usize) -> f64 {
        let p = prompt_len as f64;
        let d = self.width as f64;
        let keys = (self.image_tokens() + prompt_len) as f64;
        self.encoder_layers as f64 * self.block_flops(p, keys)
            + self.decoder_layers as f64 * 2.0 * p * d * 2.0 * d
    }

    /// Matmul FLOPs of one decode step of one row.
    pub fn decode_flops(&self, self_len: usize, cross_len: usize) -> f64 {
        let d = self.width as f64;
        let per_layer =
            self.block_flops(1.0, self_len as f64) + 2.0 * d * d * 2.0 + 4.0 * cross_len as f64 * d;
        self.decoder_layers as f64 * per_layer + 2.0 * d * self.vocab_size as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::seeded_weights;
    use crate::nn::Kernels;

    fn model_reading_state(dim: usize) -> RthModel {
        let cfg = ArchConfig {
            state_dim: dim,
            ..ArchConfig::micro(300)
        };
        let weights = seeded_weights(&cfg, 3).unwrap();
        let vb = VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu);
        RthModel::new(&cfg, vb, Kernels::Fused).unwrap()
    }

    fn cross_keys(state: &ImageState) -> Vec<f32> {
        state.cross_kv[0]
            .0
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    #[test]
    fn the_state_is_one_more_image_position_and_changes_what_the_decoder_sees() {
        let model = model_reading_state(3);
        let pixels = Tensor::zeros((2, 3, 24, 24), DType::F32, &Device::Cpu).unwrap();
        let states = Tensor::new(&[[0f32, 0.0, 0.0], [0.5, -1.0, 2.0]], &Device::Cpu).unwrap();
        let images = model.encode_images(&pixels, Some(&states)).unwrap();
        assert_eq!(images[0].image_tokens(), 16 + 1);
        assert_ne!(cross_keys(&images[0]), cross_keys(&images[1]));

        let err = model
            .encode_images(&pixels, None)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("state is required"), "{err}");
        let short = Tensor::zeros((2, 2), DType::F32, &Device::Cpu).unwrap();
        let err = model
            .encode_images(&pixels, Some(&short))
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("state must be [2, 3]"), "{err}");
    }

    /// A builder over exactly these named weights.
    fn weights_of(named: Vec<(&str, Tensor)>) -> VarBuilder<'static> {
        let weights = named
            .into_iter()
            .map(|(name, tensor)| (name.to_string(), tensor))
            .collect();
        VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu)
    }

    fn zeros(shape: impl Into<candle_core::Shape>) -> Tensor {
        Tensor::zeros(shape, DType::F32, &Device::Cpu).unwrap()
    }

    #[test]
    fn a_keypoint_lands_on_the_pixel_its_colour_score_picks() {
        let cfg = ArchConfig {
            image_size: 4,
            patch_size: 2,
            width: 4,
            keypoints: 1,
            ..ArchConfig::tiny(300)
        };
        let dev = Device::Cpu;
        // The keypoint scores red: 50 × the red channel.
        let vb = weights_of(vec![
            (
                "keypoint_scores.weight",
                Tensor::new(&[[50f32], [0.], [0.]], &dev).unwrap(),
            ),
            ("keypoint_scores.bias", zeros(1)),
            ("keypoint_embed.weight", zeros((2, 4))),
            ("keypoint_embed.bias", zeros(4)),
        ]);
        let token = KeypointToken::new(&vb, &cfg).unwrap().unwrap();
        // A 4×4 frame, red only at pixel (x 3, y 1).
        let mut pixels = vec![0f32; 3 * 16];
        pixels[4 + 3] = 1.0;
        let pixels = Tensor::from_vec(pixels, (1, 3, 4, 4), &dev).unwrap();
        let xy: Vec<f32> = token
            .coordinates(&pixels, Kernels::Fused)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(
            (xy[0] - 0.75).abs() < 1e-3 && (xy[1] + 0.25).abs() < 1e-3,
            "{xy:?}"
        );
    }

    #[test]
    fn the_stem_reads_each_cell_of_a_patch_in_row_major_order() {
        let cfg = ArchConfig {
            image_size: 4,
            patch_size: 4,
            stem_cell: 2,
            stem_channels: 1,
            ..ArchConfig::tiny(300)
        };
        let dev = Device::Cpu;
        // One feature per cell: its green top-left pixel (index 1·4 of channel, row, column).
        let mut weight = vec![0f32; 12];
        weight[4] = 1.0;
        let vb = weights_of(vec![
            (
                "stem.weight",
                Tensor::from_vec(weight, (12, 1), &dev).unwrap(),
            ),
            ("stem.bias", zeros(1)),
        ]);
        let stem = PatchStem::new(&vb, &cfg).unwrap().unwrap();
        // A 4×4 frame of one patch, green only at pixel (row 2, column 0): the
        // top-left pixel of the cell in row 1, column 0, i.e. the third cell.
        let mut pixels = vec![0f32; 3 * 16];
        pixels[16 + 2 * 4] = 2.0;
        let patches = Tensor::from_vec(pixels, (1, 1, 48), &dev).unwrap();
        let features: Vec<f32> = stem
            .forward(&patches, Kernels::Fused)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let expected = 2.0 / (1.0 + (-1.702f32 * 2.0).exp()) * 1.0;
        assert_eq!(features.len(), 4);
        assert!(
            features[0] == 0.0 && features[1] == 0.0 && features[3] == 0.0,
            "{features:?}"
        );
        assert!((features[2] - expected).abs() < 1e-3, "{features:?}");
    }

    #[test]
    fn a_stem_model_keeps_the_patch_count() {
        let cfg = ArchConfig {
            stem_cell: 3,
            stem_channels: 8,
            ..ArchConfig::micro(300)
        };
        let weights = seeded_weights(&cfg, 5).unwrap();
        assert_eq!(weights["vit.stem.weight"].dims(), [27, 8]);
        assert_eq!(weights["vit.patch_embed.weight"].dims(), [4 * 8, 32]);
        let vb = VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu);
        let model = RthModel::new(&cfg, vb, Kernels::Fused).unwrap();
        let pixels = Tensor::rand(0f32, 1.0, (2, 3, 24, 24), &Device::Cpu).unwrap();
        let images = model.encode_images(&pixels, None).unwrap();
        assert_eq!(images[0].image_tokens(), 16);
        assert_ne!(cross_keys(&images[0]), cross_keys(&images[1]));
    }

    #[test]
    fn a_pixels_only_model_ignores_a_state() {
        let model = model_reading_state(0);
        let pixels = Tensor::zeros((1, 3, 24, 24), DType::F32, &Device::Cpu).unwrap();
        let state = Tensor::new(&[[1f32, 2.0]], &Device::Cpu).unwrap();
        let with = model.encode_images(&pixels, Some(&state)).unwrap();
        let without = model.encode_images(&pixels, None).unwrap();
        assert_eq!(with[0].image_tokens(), 16);
        assert_eq!(cross_keys(&with[0]), cross_keys(&without[0]));
    }

    #[test]
    fn length_groups_bound_padding_and_size() {
        let lens = [16, 16, 17, 20, 21, 24, 24, 24, 40];
        let order: Vec<usize> = (0..lens.len()).collect();
        let groups = length_groups(&order, |i| lens[i], 3);
        assert_eq!(groups, vec![&[0, 1, 2][..], &[3, 4, 5], &[6, 7], &[8]]);
        assert!(length_groups(&[], |i| i, 4).is_empty());
    }
}
