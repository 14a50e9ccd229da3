//! Transformer building blocks. Every op here has a backward pass in candle
//! when `Kernels::Differentiable` is chosen (training); `Kernels::Fused` uses
//! candle's fused layer-norm and this crate's one-pass softmax, QuickGELU
//! (`fast_exp`) and single-query attention, which are faster but not
//! differentiable (STACK-NOTES.md), for inference.

use candle_core::{DType, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

/// Which kernels the forward pass uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernels {
    Fused,
    Differentiable,
}

/// A linear layer whose weight is stored pre-transposed, `[in, out]`, so the
/// forward pass is `x · w + b` against a row-major right-hand side (the fast
/// case of gemm's AVX-512 kernels, STACK-NOTES.md).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    pub fn new(vb: VarBuilder, fan_in: usize, fan_out: usize) -> Result<Self> {
        let stdev = (1.0 / fan_in as f64).sqrt();
        let weight = vb.get_with_hints(
            (fan_in, fan_out),
            "weight",
            Init::Randn { mean: 0.0, stdev },
        )?;
        let bias = vb.get_with_hints(fan_out, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let fan_in = dims[dims.len() - 1];
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let y = x
            .reshape((rows, fan_in))?
            .matmul(&self.weight)?
            .broadcast_add(&self.bias)?;
        let mut out_dims = dims.to_vec();
        *out_dims.last_mut().expect("rank >= 1") = self.weight.dim(1)?;
        y.reshape(out_dims)
    }
}

#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn new(vb: VarBuilder, dim: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))?,
            eps,
        })
    }

    pub fn forward(&self, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
        match kernels {
            Kernels::Fused => candle_nn::ops::layer_norm(
                &x.contiguous()?,
                &self.weight,
                &self.bias,
                self.eps as f32,
            ),
            Kernels::Differentiable => {
                let mean = x.mean_keepdim(D::Minus1)?;
                let centered = x.broadcast_sub(&mean)?;
                let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
                centered
                    .broadcast_div(&(var + self.eps)?.sqrt()?)?
                    .broadcast_mul(&self.weight)?
                    .broadcast_add(&self.bias)
            }
        }
    }
}

/// The largest absolute difference between two tensors of one shape.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    (a - b)?
        .abs()?
        .max_all()?
        .to_dtype(DType::F32)?
        .to_scalar::<f32>()
}

pub fn softmax_last_dim(x: &Tensor, kernels: Kernels) -> Result<Tensor> {
    match kernels {
        Kernels::Fused => match fused_softmax_last_dim(x)? {
            Some(out) => Ok(out),
            None => candle_nn::ops::softmax_last_dim(&x.contiguous()?),
        },
        Kernels::Differentiable => {
            let max = x.max_keepdim(D::Minus1)?;
            let e = x.broadcast_sub(&max)?.exp()?;
            e.broadcast_div(&e.sum_keepdim(D::Minus1)?)
        }
    }
}

/// `[B, T, H*Dh]` → `[B, H, T, Dh]`, contiguous.
pub fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, t, d) = x.dims3()?;
    x.reshape((b, t, heads, d / heads))?
        .transpose(1, 2)?
        .contiguous()
}

/// `[B, H, T, Dh]` → `[B, T, H*Dh]`.
pub fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, h, t, dh) = x.dims4()?;
    x.transpose(1, 2)?.contiguous()?.reshape((b, t, h * dh))
}

/// Scaled dot-product attention. `mask` is additive (0 or -inf) and broadcasts
/// to `[B, H, Tq, Tk]`.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    kernels: Kernels,
) -> Result<Tensor> {
    let scale = 1.0 / (q.dim(D::Minus1)? as f64).sqrt();
    let mut scores = (q.matmul(&k.t()?)? * scale)?;
    if let Some(mask) = mask {
        scores = scores.broadcast_add(mask)?;
    }
    softmax_last_dim(&scores, kernels)?.matmul(v)
}

/// Attention of a single query position per row without per-head matmuls:
/// `q` is `[B, H, 1, Dh]`, `k`/`v` `[B, H, T, Dh]`, `mask` broadcasts to
/// `[B, H, 1, T]`. candle runs a batched matmul as one gemm call per
/// (row, head); during decoding those calls are tiny and their count grows
/// with the batch, so broadcast multiply-and-sum is much cheaper here.
pub fn single_query_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    kernels: Kernels,
) -> Result<Tensor> {
    if kernels == Kernels::Fused {
        if let Some(out) = fused_single_query_attention(q, k, v, mask)? {
            return Ok(out);
        }
    }
    let scale = 1.0 / (q.dim(D::Minus1)? as f64).sqrt();
    // [B, H, T]
    let mut scores = (k.broadcast_mul(&(q * scale)?)?.sum(D::Minus1)?).unsqueeze(2)?;
    if let Some(mask) = mask {
        scores = scores.broadcast_add(mask)?;
    }
    let weights = softmax_last_dim(&scores, kernels)?; // [B, H, 1, T]
    weights.transpose(2, 3)?.broadcast_mul(v)?.sum_keepdim(2)
}

/// A CPU kernel: `f` computes the values of an f32 tensor of `shape` from
/// the f32 values of `inputs` (made contiguous); `None` where an input is on
/// another device or of another dtype.
pub(crate) fn cpu_f32_kernel<const N: usize>(
    inputs: [&Tensor; N],
    shape: impl Into<candle_core::Shape>,
    f: impl FnOnce([&[f32]; N]) -> Vec<f32>,
) -> Result<Option<Tensor>> {
    let device = inputs[0].device().clone();
    let contiguous = inputs
        .iter()
        .map(|t| t.contiguous())
        .collect::<Result<Vec<_>>>()?;
    let guards: Vec<_> = contiguous.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices: [&[f32]; N] = [&[]; N];
    for (slot, (storage, layout)) in slices.iter_mut().zip(&guards) {
        let candle_core::Storage::Cpu(cpu) = &**storage else {
            return Ok(None);
        };
        let Ok(values) = cpu.as_slice::<f32>() else {
            return Ok(None);
        };
        let start = layout.start_offset();
        *slot = &values[start..start + layout.shape().elem_count()];
    }
    Ok(Some(Tensor::from_vec(f(slices), shape, &device)?))
}

/// A dot product in eight independent partial sums, which the compiler keeps
/// in vector registers (one running sum would be a chain of dependent adds).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0f32; 8];
    let (a8, b8) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = a8
        .remainder()
        .iter()
        .zip(b8.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in a8.zip(b8) {
        for i in 0..8 {
            lanes[i] += x[i] * y[i];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// [`single_query_attention`] in one pass over each (row, head)'s keys and
/// values: a dot product per key, a softmax, a weighted sum, with no
/// intermediate `[B, H, T, Dh]` products, broadcasts or per-head gemm calls.
/// It made a decode step 11–19 % faster at batch 1–64 (`models/README.md`);
/// for cross-attention (about 90 keys a row) it was no faster than the
/// batched matmul, which stays there. Each (row, head) is computed alone, so a
/// row's result does not depend on the batch it is in. CPU and f32 only,
/// `mask` `[B, 1, 1, T]` or none; `None` for anything else.
fn fused_single_query_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
) -> Result<Option<Tensor>> {
    let (b, h, one, dh) = q.dims4()?;
    let t = k.dim(2)?;
    if one != 1 || k.dims4()? != (b, h, t, dh) || v.dims4()? != (b, h, t, dh) || t == 0 {
        return Ok(None);
    }
    let mask = match mask {
        None => None,
        Some(m) if m.dims() == [b, 1, 1, t] => Some(m.flatten_all()?.to_vec1::<f32>()?),
        Some(_) => return Ok(None),
    };
    cpu_f32_kernel([q, k, v], (b, h, 1, dh), |[q, keys, values]| {
        let scale = 1.0 / (dh as f32).sqrt();
        let mut out = vec![0f32; b * h * dh];
        let mut scores = vec![0f32; t];
        for row in 0..b {
            let row_mask = mask.as_ref().map(|m| &m[row * t..(row + 1) * t]);
            for head in 0..h {
                let i = row * h + head;
                let query = &q[i * dh..(i + 1) * dh];
                let keys = &keys[i * t * dh..(i + 1) * t * dh];
                for (j, key) in keys.chunks_exact(dh).enumerate() {
                    scores[j] = dot(query, key) * scale + row_mask.map_or(0.0, |m| m[j]);
                }
                let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut total = 0f32;
                for s in scores.iter_mut() {
                    *s = (*s - max).exp();
                    total += *s;
                }
                let acc = &mut out[i * dh..(i + 1) * dh];
                let values = &values[i * t * dh..(i + 1) * t * dh];
                for (w, value) in scores.iter().zip(values.chunks_exact(dh)) {
                    let w = w / total;
                    acc.iter_mut().zip(value).for_each(|(a, x)| *a += w * x);
                }
            }
        }
        out
    })
}

/// An additive mask row from a validity list: 0 where valid, -inf elsewhere.
pub fn additive_mask(valid: &[bool]) -> Vec<f32> {
    valid
        .iter()
        .map(|&ok| if ok { 0.0 } else { f32::NEG_INFINITY })
        .collect()
}

/// The MLP nonlinearity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// `x · σ(1.702 x)` (CLIP's ViT). Measured here 1.7× faster for a whole
    /// encode than `gelu_tanh`, whose per-element `tanhf` dominated the profile.
    QuickGelu,
    /// GELU with the tanh approximation.
    GeluTanh,
}

impl Activation {
    pub fn apply(self, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
        match self {
            Activation::QuickGelu => {
                if kernels == Kernels::Fused {
                    if let Some(out) = fused_quick_gelu(x)? {
                        return Ok(out);
                    }
                }
                x * candle_nn::ops::sigmoid(&(x * 1.702)?)?
            }
            Activation::GeluTanh => x.gelu(),
        }
    }
}

/// `gelu_tanh(gate) · up`: one fused pass for f32 on the CPU, tensor ops elsewhere.
pub fn gated_gelu_tanh(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    if gate.shape() == up.shape() {
        if let Some(out) = cpu_f32_kernel([gate, up], gate.shape(), |[g, u]| {
            crate::fast_exp::gelu_tanh_gated(g, u)
        })? {
            return Ok(out);
        }
    }
    gate.gelu()? * up
}

/// The last dimension's softmax with the vectorized exponential (`fast_exp`).
fn fused_softmax_last_dim(x: &Tensor) -> Result<Option<Tensor>> {
    match x.dims().last() {
        Some(&row_len) if row_len > 0 => on_cpu_copy(x, |values| {
            crate::fast_exp::softmax_rows_in_place(values, row_len)
        }),
        _ => Ok(None),
    }
}

/// QuickGELU in one pass (`fast_exp`): five times fewer passes over memory
/// than the tensor ops, and a vectorized exponential.
fn fused_quick_gelu(x: &Tensor) -> Result<Option<Tensor>> {
    on_cpu_copy(x, crate::fast_exp::quick_gelu_in_place)
}

/// `f` applied in place to a copy of `x`'s values, as a tensor of `x`'s
/// shape; `None` unless `x` is f32 on the CPU.
fn on_cpu_copy(x: &Tensor, f: impl FnOnce(&mut [f32])) -> Result<Option<Tensor>> {
    cpu_f32_kernel([x], x.shape(), |[values]| {
        let mut out = values.to_vec();
        f(&mut out);
        out
    })
}

#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
    activation: Activation,
}

impl Mlp {
    pub fn new(
        vb: VarBuilder,
        width: usize,
        hidden: usize,
        activation: Activation,
    ) -> Result<Self> {
        Ok(Self {
            fc1: Linear::new(vb.pp("fc1"), width, hidden)?,
            fc2: Linear::new(vb.pp("fc2"), hidden, width)?,
            activation,
        })
    }

    pub fn forward(&self, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
        self.fc2
            .forward(&self.activation.apply(&self.fc1.forward(x)?, kernels)?)
    }
}

/// A learned table (token or position embedding), `[rows, width]`.
pub fn embedding_table(vb: VarBuilder, rows: usize, width: usize, name: &str) -> Result<Tensor> {
    vb.get_with_hints(
        (rows, width),
        name,
        Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        },
    )
}

/// Rows of `table` picked by `ids` (any shape), giving `ids.shape + [width]`.
pub fn lookup(table: &Tensor, ids: &Tensor) -> Result<Tensor> {
    let mut dims = ids.dims().to_vec();
    dims.push(table.dim(1)?);
    table
        .index_select(&ids.flatten_all()?.to_dtype(DType::U32)?, 0)?
        .reshape(dims)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn fused_and_differentiable_kernels_agree() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 2.0, (3, 5, 16), &dev).unwrap();
        let vb = VarBuilder::zeros(DType::F32, &dev);
        let ln = LayerNorm {
            weight: Tensor::randn(1f32, 0.1, 16, &dev).unwrap(),
            bias: Tensor::randn(0f32, 0.1, 16, &dev).unwrap(),
            eps: 1e-5,
        };
        let _ = vb;
        let a = ln.forward(&x, Kernels::Fused).unwrap();
        let b = ln.forward(&x, Kernels::Differentiable).unwrap();
        let diff = max_abs_diff(&a, &b);
        assert!(diff < 1e-4, "layer norm differs by {diff}");
        let a = softmax_last_dim(&x, Kernels::Fused).unwrap();
        let b = softmax_last_dim(&x, Kernels::Differentiable).unwrap();
        let diff = max_abs_diff(&a, &b);
        assert!(diff < 1e-6, "softmax differs by {diff}");
    }

    #[test]
    fn single_query_attention_matches_matmul_attention() {
        let dev = Device::Cpu;
        let q = Tensor::randn(0f32, 1.0, (3, 2, 1, 8), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (3, 2, 5, 8), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (3, 2, 5, 8), &dev).unwrap();
        let valid: Vec<bool> = (0..15).map(|i| i % 5 != 3).collect();
        let mask = Tensor::from_vec(additive_mask(&valid), (3, 1, 1, 5), &dev).unwrap();
        let a = attention(&q, &k, &v, Some(&mask), Kernels::Fused).unwrap();
        let b = single_query_attention(&q, &k, &v, Some(&mask), Kernels::Fused).unwrap();
        assert_eq!(a.dims(), b.dims());
        let diff = max_abs_diff(&a, &b);
        assert!(diff < 1e-5, "{diff}");
    }

    #[test]
    fn masked_keys_get_no_weight() {
        let dev = Device::Cpu;
        let q = Tensor::randn(0f32, 1.0, (1, 1, 1, 4), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (1, 1, 3, 4), &dev).unwrap();
        let v = Tensor::new(
            &[[[[1f32, 0., 0., 0.], [0., 1., 0., 0.], [0., 0., 1e6, 0.]]]],
            &dev,
        )
        .unwrap();
        let mask = Tensor::new(additive_mask(&[true, true, false]), &dev).unwrap();
        let out = attention(&q, &k, &v, Some(&mask), Kernels::Fused).unwrap();
        let out: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(out[2], 0.0);
        assert!((out[0] + out[1] - 1.0).abs() < 1e-5);
    }

    #[test]
    fn fused_single_query_attention_matches_the_broadcast_one_and_ignores_the_batch() {
        let dev = Device::Cpu;
        // A head width that is not a multiple of 8 takes the dot product's tail too.
        let (b, h, t, dh) = (3, 2, 7, 12);
        let q = Tensor::randn(0f32, 1.0, (b, h, 1, dh), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (b, h, t, dh), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (b, h, t, dh), &dev).unwrap();
        // Row 1 sees only its last four keys.
        let valid: Vec<bool> = (0..b * t).map(|i| i / t != 1 || i % t >= 3).collect();
        let mask = Tensor::from_vec(additive_mask(&valid), (b, 1, 1, t), &dev).unwrap();
        let fused = single_query_attention(&q, &k, &v, Some(&mask), Kernels::Fused).unwrap();
        let broadcast =
            single_query_attention(&q, &k, &v, Some(&mask), Kernels::Differentiable).unwrap();
        assert_eq!(fused.dims(), &[b, h, 1, dh]);
        assert!(max_abs_diff(&fused, &broadcast) < 1e-5);
        let row = |x: &Tensor| x.narrow(0, 1, 1).unwrap();
        let alone = single_query_attention(
            &row(&q),
            &row(&k),
            &row(&v),
            Some(&row(&mask)),
            Kernels::Fused,
        )
        .unwrap();
        assert_eq!(
            alone.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            row(&fused).flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            "a row alone gives the same bits as in the batch"
        );
    }
}
