//! PaliGemma's Gemma decoder, written here so that rows can join and leave
//! between decode steps: every row keeps its own key/value cache and its own
//! positions, while the projections and MLPs of all rows run as one batch.
//! (`candle-transformers`' Gemma keeps one cache per layer for a lock-step batch.)
//!
//! The math is `transformers`': RMSNorm scaling by `1 + w` in f32, tanh GELU,
//! grouped-query attention, RoPE (rotate-half) at 1-based positions, text
//! embeddings scaled by √hidden, the prefix attending both ways.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use super::config::TextConfig;

type CResult<T> = candle_core::Result<T>;

/// A linear layer stored as Hugging Face writes it (`[out, in]`), kept
/// transposed (`[in, out]`) so `x · w` reads the weight row by row.
pub(crate) struct HfLinear {
    weight_t: Tensor,
    bias: Option<Tensor>,
}

impl HfLinear {
    pub(crate) fn new(vb: VarBuilder, fan_in: usize, fan_out: usize, bias: bool) -> CResult<Self> {
        let weight = vb.get((fan_out, fan_in), "weight")?;
        Ok(Self {
            weight_t: weight.t()?.contiguous()?,
            bias: if bias {
                Some(vb.get(fan_out, "bias")?)
            } else {
                None
            },
        })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        let dims = x.dims();
        let fan_in = dims[dims.len() - 1];
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let mut y = x.reshape((rows, fan_in))?.matmul(&self.weight_t)?;
        if let Some(b) = &self.bias {
            y = y.broadcast_add(b)?;
        }
        let mut out = dims.to_vec();
        *out.last_mut().expect("rank >= 1") = self.weight_t.dim(1)?;
        y.reshape(out)
    }
}

/// Gemma's RMSNorm: `x / rms(x) · (1 + w)`, computed in f32.
struct RmsNorm {
    scale: Tensor,
    eps: f32,
}

impl RmsNorm {
    fn new(vb: VarBuilder, dim: usize, eps: f64) -> CResult<Self> {
        let w = vb.get(dim, "weight")?.to_dtype(DType::F32)?;
        Ok(Self {
            scale: (w + 1.0)?,
            eps: eps as f32,
        })
    }

    fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        let dtype = x.dtype();
        candle_nn::ops::rms_norm(
            &x.to_dtype(DType::F32)?.contiguous()?,
            &self.scale,
            self.eps,
        )?
        .to_dtype(dtype)
    }
}

struct Mlp {
    gate: HfLinear,
    up: HfLinear,
    down: HfLinear,
}

impl Mlp {
    fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        self.down.forward(&crate::nn::gated_gelu_tanh(
            &self.gate.forward(x)?,
            &self.up.forward(x)?,
        )?)
    }
}

struct Layer {
    input_norm: RmsNorm,
    q: HfLinear,
    k: HfLinear,
    v: HfLinear,
    o: HfLinear,
    post_attention_norm: RmsNorm,
    mlp: Mlp,
}

/// One row's keys and values per layer, each `[1, kv_heads, len, head_dim]`.
#[derive(Clone)]
pub struct RowCache {
    keys: Vec<Tensor>,
    values: Vec<Tensor>,
    len: usize,
}

impl RowCache {
    /// Positions cached (the prefix, then every token fed since).
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

pub struct Gemma {
    cfg: TextConfig,
    embed: Tensor,
    layers: Vec<Layer>,
    norm: RmsNorm,
    /// `[vocab, hidden]`; the token embeddings when tied.
    head: Tensor,
    inv_freq: Vec<f32>,
    dtype: DType,
    device: Device,
}

impl Gemma {
    /// `vb` at the decoder's prefix (`…embed_tokens`, `…layers.N`, `…norm`);
    /// `head` the output head's weight, `None` when tied to the embeddings.
    pub fn new(cfg: &TextConfig, vb: VarBuilder, head: Option<Tensor>) -> CResult<Self> {
        let (h, heads, kv, hd) = (
            cfg.hidden_size,
            cfg.num_attention_heads,
            cfg.num_key_value_heads,
            cfg.head_dim,
        );
        let embed = vb.get((cfg.vocab_size, h), "embed_tokens.weight")?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| {
                let vb = vb.pp(format!("layers.{i}"));
                let attn = vb.pp("self_attn");
                let mlp = vb.pp("mlp");
                Ok(Layer {
                    input_norm: RmsNorm::new(vb.pp("input_layernorm"), h, cfg.rms_norm_eps)?,
                    q: HfLinear::new(attn.pp("q_proj"), h, heads * hd, false)?,
                    k: HfLinear::new(attn.pp("k_proj"), h, kv * hd, false)?,
                    v: HfLinear::new(attn.pp("v_proj"), h, kv * hd, false)?,
                    o: HfLinear::new(attn.pp("o_proj"), heads * hd, h, false)?,
                    post_attention_norm: RmsNorm::new(
                        vb.pp("post_attention_layernorm"),
                        h,
                        cfg.rms_norm_eps,
                    )?,
                    mlp: Mlp {
                        gate: HfLinear::new(mlp.pp("gate_proj"), h, cfg.intermediate_size, false)?,
                        up: HfLinear::new(mlp.pp("up_proj"), h, cfg.intermediate_size, false)?,
                        down: HfLinear::new(mlp.pp("down_proj"), cfg.intermediate_size, h, false)?,
                    },
                })
            })
            .collect::<CResult<Vec<_>>>()?;
        let head = match head {
            Some(w) => {
                if w.dims() != [cfg.vocab_size, h] {
                    candle_core::bail!(
                        "lm_head.weight has shape {:?}, expected [{}, {h}]",
                        w.dims(),
                        cfg.vocab_size
                    );
                }
                w
            }
            None => embed.clone(),
        };
        let inv_freq = (0..hd / 2)
            .map(|i| (1.0 / cfg.rope_theta.powf(2.0 * i as f64 / hd as f64)) as f32)
            .collect();
        Ok(Self {
            norm: RmsNorm::new(vb.pp("norm"), h, cfg.rms_norm_eps)?,
            cfg: cfg.clone(),
            dtype: embed.dtype(),
            device: embed.device().clone(),
            embed,
            layers,
            head,
            inv_freq,
        })
    }

    pub fn config(&self) -> &TextConfig {
        &self.cfg
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Text embeddings `[B, T, hidden]`, scaled by √hidden as Gemma scales them.
    pub fn embed_tokens(&self, ids: &Tensor) -> CResult<Tensor> {
        let (b, t) = ids.dims2()?;
        let rows = self.embed.index_select(&ids.flatten_all()?, 0)?;
        let scale = Tensor::new((self.cfg.hidden_size as f64).sqrt() as f32, &self.device)?
            .to_dtype(self.dtype)?;
        rows.broadcast_mul(&scale)?
            .reshape((b, t, self.cfg.hidden_size))
    }

    /// RoPE tables `[B, T, head_dim / 2]` for each row's positions.
    fn rope_tables(&self, positions: &[Vec<usize>]) -> CResult<(Tensor, Tensor)> {
        let b = positions.len();
        let t = positions.first().map_or(0, Vec::len);
        let half = self.inv_freq.len();
        let mut cos = Vec::with_capacity(b * t * half);
        let mut sin = Vec::with_capacity(b * t * half);
        for row in positions {
            for &p in row {
                for &f in &self.inv_freq {
                    let angle = p as f32 * f;
                    cos.push(angle.cos());
                    sin.push(angle.sin());
                }
            }
        }
        let shape = (b, t, half);
        Ok((
            Tensor::from_vec(cos, shape, &self.device)?.to_dtype(self.dtype)?,
            Tensor::from_vec(sin, shape, &self.device)?.to_dtype(self.dtype)?,
        ))
    }

    /// `[B, T, heads · head_dim]` → `[B, heads, T, head_dim]`.
    fn heads(&self, x: &Tensor, heads: usize) -> CResult<Tensor> {
        let (b, t, _) = x.dims3()?;
        x.reshape((b, t, heads, self.cfg.head_dim))?
            .transpose(1, 2)?
            .contiguous()
    }

    /// Grouped-query attention of `q` `[B, heads, T, hd]` over `k`, `v`
    /// `[B, kv_heads, S, hd]`, with an additive f32 mask broadcastable to
    /// `[B, 1, T, S]`. Each key/value head serves its group of query heads
    /// in one matmul, without copying the keys per head.
    fn attend(&self, q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> CResult<Tensor> {
        let (b, heads, t, hd) = q.dims4()?;
        let kv = self.cfg.num_key_value_heads;
        let group = heads / kv;
        let s = k.dim(2)?;
        let q = q.reshape((b, kv, group * t, hd))?;
        let scale = (hd as f64).powf(-0.5);
        let mut scores = (q.matmul(&k.t()?)? * scale)?.to_dtype(DType::F32)?;
        if let Some(mask) = mask {
            scores = scores
                .reshape((b, kv, group, t, s))?
                .broadcast_add(&mask.unsqueeze(2)?)?
                .reshape((b, kv, group * t, s))?;
        }
        let probs = candle_nn::ops::softmax_last_dim(&scores)?.to_dtype(self.dtype)?;
        probs.matmul(v)?.reshape((b, heads, t, hd))
    }

    /// A layer's queries, keys (both rotated) and values, `[B, heads, T, hd]`.
    fn project(
        &self,
        layer: &Layer,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
    ) -> CResult<(Tensor, Tensor, Tensor)> {
        let h = layer.input_norm.forward(x)?;
        let rotated = |proj: &HfLinear, heads: usize| {
            candle_nn::rotary_emb::rope(&self.heads(&proj.forward(&h)?, heads)?, cos, sin)
        };
        Ok((
            rotated(&layer.q, self.cfg.num_attention_heads)?,
            rotated(&layer.k, self.cfg.num_key_value_heads)?,
            self.heads(&layer.v.forward(&h)?, self.cfg.num_key_value_heads)?,
        ))
    }

    /// The attention output `a` into the residual stream, then the MLP.
    fn finish_layer(layer: &Layer, x: &Tensor, a: &Tensor) -> CResult<Tensor> {
        let x = (x + layer.o.forward(&Self::merge(a)?)?)?;
        &x + layer.mlp.forward(&layer.post_attention_norm.forward(&x)?)?
    }

    fn merge(x: &Tensor) -> CResult<Tensor> {
        let (b, h, t, d) = x.dims4()?;
        x.transpose(1, 2)?.contiguous()?.reshape((b, t, h * d))
    }

    /// Logits `[.., vocab]` in f32 of final hidden states `[.., hidden]`.
    fn logits(&self, x: &Tensor) -> CResult<Tensor> {
        let x = self.norm.forward(x)?;
        let dims = x.dims().to_vec();
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let logits = x
            .reshape((rows, self.cfg.hidden_size))?
            .matmul(&self.head.t()?)?
            .to_dtype(DType::F32)?;
        let mut out = dims;
        *out.last_mut().expect("rank >= 1") = self.cfg.vocab_size;
        logits.reshape(out)
    }

    /// Runs whole prefixes `[B, L, hidden]` (row `r` valid for its first
    /// `lens[r]` positions, the rest padding), every position attending to
    /// every valid one. Returns each row's cache and the logits `[B, vocab]`
    /// at its last valid position: the first generated token's.
    pub fn prefill(&self, x: &Tensor, lens: &[usize]) -> CResult<(Vec<RowCache>, Tensor)> {
        let (b, l, _) = x.dims3()?;
        let positions: Vec<Vec<usize>> = (0..b).map(|_| (1..=l).collect()).collect();
        let (cos, sin) = self.rope_tables(&positions)?;
        let mask: Vec<f32> = lens
            .iter()
            .flat_map(|&len| (0..l).map(move |j| if j < len { 0.0 } else { f32::NEG_INFINITY }))
            .collect();
        let mask = Tensor::from_vec(mask, (b, 1, 1, l), &self.device)?;
        let mut caches: Vec<RowCache> = lens
            .iter()
            .map(|&len| RowCache {
                keys: Vec::with_capacity(self.layers.len()),
                values: Vec::with_capacity(self.layers.len()),
                len,
            })
            .collect();
        let mut x = x.clone();
        for layer in &self.layers {
            let (q, k, v) = self.project(layer, &x, &cos, &sin)?;
            for (r, cache) in caches.iter_mut().enumerate() {
                let own = |t: &Tensor| t.narrow(0, r, 1)?.narrow(2, 0, cache.len)?.contiguous();
                cache.keys.push(own(&k)?);
                cache.values.push(own(&v)?);
            }
            let a = self.attend(&q, &k, &v, Some(&mask))?;
            x = Self::finish_layer(layer, &x, &a)?;
        }
        let last = lens
            .iter()
            .enumerate()
            .map(|(r, &len)| x.narrow(0, r, 1)?.narrow(1, len - 1, 1))
            .collect::<CResult<Vec<_>>>()?;
        let last = Tensor::cat(&last, 0)?.squeeze(1)?;
        Ok((caches, self.logits(&last)?))
    }

    /// Feeds `tokens` `[B, T]` after each row's cache, causally (a token sees
    /// the whole cache, itself and the tokens before it). Returns the logits
    /// `[B, T, vocab]` and each row's cache extended by the `T` tokens.
    pub fn extend(
        &self,
        caches: &[&RowCache],
        tokens: &Tensor,
    ) -> CResult<(Tensor, Vec<RowCache>)> {
        let (b, t) = tokens.dims2()?;
        if b != caches.len() {
            candle_core::bail!("{b} token rows for {} caches", caches.len());
        }
        let positions: Vec<Vec<usize>> = caches
            .iter()
            .map(|c| (c.len + 1..=c.len + t).collect())
            .collect();
        let (cos, sin) = self.rope_tables(&positions)?;
        let mut out: Vec<RowCache> = caches
            .iter()
            .map(|c| RowCache {
                keys: Vec::with_capacity(self.layers.len()),
                values: Vec::with_capacity(self.layers.len()),
                len: c.len + t,
            })
            .collect();
        let mut x = self.embed_tokens(tokens)?;
        for (li, layer) in self.layers.iter().enumerate() {
            let (q, k, v) = self.project(layer, &x, &cos, &sin)?;
            let mut rows = Vec::with_capacity(b);
            for (r, cache) in caches.iter().enumerate() {
                let keys = Tensor::cat(&[&cache.keys[li], &k.narrow(0, r, 1)?], 2)?;
                let values = Tensor::cat(&[&cache.values[li], &v.narrow(0, r, 1)?], 2)?;
                let mask = if t > 1 {
                    Some(causal_mask(t, cache.len, &self.device)?)
                } else {
                    None
                };
                rows.push(self.attend(&q.narrow(0, r, 1)?, &keys, &values, mask.as_ref())?);
                out[r].keys.push(keys);
                out[r].values.push(values);
            }
            let a = Tensor::cat(&rows, 0)?;
            x = Self::finish_layer(layer, &x, &a)?;
        }
        Ok((self.logits(&x)?, out))
    }

    /// Parameters in the decoder (the head counted once when tied).
    pub fn parameter_count(&self, tied: bool) -> usize {
        let c = &self.cfg;
        let attn =
            c.hidden_size * c.head_dim * (2 * c.num_attention_heads + 2 * c.num_key_value_heads);
        let mlp = 3 * c.hidden_size * c.intermediate_size;
        let per_layer = attn + mlp + 2 * c.hidden_size;
        let embed = c.vocab_size * c.hidden_size;
        embed + c.num_hidden_layers * per_layer + c.hidden_size + if tied { 0 } else { embed }
    }
}

/// `[1, 1, T, C + T]`: new token `i` sees the `C` cached positions and new tokens `0..=i`.
fn causal_mask(t: usize, cached: usize, device: &Device) -> CResult<Tensor> {
    let s = cached + t;
    let mask: Vec<f32> = (0..t)
        .flat_map(|i| {
            (0..s).map(move |j| {
                if j <= cached + i {
                    0.0
                } else {
                    f32::NEG_INFINITY
                }
            })
        })
        .collect();
    Tensor::from_vec(mask, (1, 1, t, s), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_new_token_sees_the_cache_and_the_tokens_before_it() {
        let m = causal_mask(2, 3, &Device::Cpu).unwrap();
        let rows = m
            .squeeze(0)
            .unwrap()
            .squeeze(0)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert_eq!(rows[0][..4], [0.0; 4]);
        assert_eq!(rows[0][4], f32::NEG_INFINITY);
        assert_eq!(rows[1], vec![0.0; 5]);
    }
}
