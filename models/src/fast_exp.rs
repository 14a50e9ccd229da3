//! Exponentials for the inference kernels: a polynomial without branches or
//! library calls, so loops over it compile to vector instructions, where
//! `f32::exp` is one library call per element. Profiled on the shipped
//! checkpoint (`models/README.md`), `exp` behind the keypoints' spatial
//! softmax and the MLPs' QuickGELU took a third of a frame's encoding.

/// Lanes the kernels' loops are written in, so they compile to vector instructions.
pub const LANES: usize = 8;

/// `e^x` for `x ≤ 0` to within about 2 ulp (Cephes' `expf` polynomial after
/// range reduction by `ln 2`); 0 below −87.3, where `e^x` leaves the normal
/// floats, so a masked (−∞) score gets exactly no weight.
#[inline(always)]
pub fn exp_nonpositive(x_in: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    const LN2_HIGH: f32 = 0.693_359_4;
    const LN2_LOW: f32 = -2.121_944_4e-4;
    // Adding 1.5 × 2²³ rounds to the nearest integer in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    let x = x_in.clamp(-87.3, 0.0);
    let shifted = x * LOG2_E + ROUND;
    let n = shifted - ROUND;
    let r = x - n * LN2_HIGH - n * LN2_LOW;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let mantissa = p * r * r + r + 1.0;
    let exponent = (shifted.to_bits() as i32 - ROUND.to_bits() as i32 + 127) as u32;
    let e = mantissa * f32::from_bits(exponent << 23);
    if x_in < -87.3 {
        0.0
    } else {
        e
    }
}

/// The logistic function `1 / (1 + e^−x)`, from `e^−|x|` so the exponential
/// never overflows.
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    let e = exp_nonpositive(-x.abs());
    let positive = 1.0 / (1.0 + e);
    if x >= 0.0 {
        positive
    } else {
        e * positive
    }
}

/// `x · σ(1.702 x)` (QuickGELU) of every element, in place.
pub fn quick_gelu_in_place(values: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU was just found to support AVX2.
        return unsafe { quick_gelu_avx2(values) };
    }
    quick_gelu_portable(values)
}

/// The same operations in the same order as [`quick_gelu_portable`], so the
/// same bits, with twice the lanes per instruction.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn quick_gelu_avx2(values: &mut [f32]) {
    quick_gelu_portable(values)
}

#[inline(always)]
fn quick_gelu_portable(values: &mut [f32]) {
    let mut chunks = values.chunks_exact_mut(LANES);
    for chunk in chunks.by_ref() {
        for x in chunk.iter_mut() {
            *x *= sigmoid(1.702 * *x);
        }
    }
    for x in chunks.into_remainder() {
        *x *= sigmoid(1.702 * *x);
    }
}

/// `gelu_tanh(g) · u` elementwise (Gemma's gated MLP), in one pass. GELU's tanh
/// form is rewritten through the logistic function, `0.5 (1 + tanh z) = σ(2z)`,
/// so it takes the vectorized exponential instead of a `tanhf` call per element.
pub fn gelu_tanh_gated(gate: &[f32], up: &[f32]) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU was just found to support AVX2.
        return unsafe { gelu_tanh_gated_avx2(gate, up) };
    }
    gelu_tanh_gated_portable(gate, up)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn gelu_tanh_gated_avx2(gate: &[f32], up: &[f32]) -> Vec<f32> {
    gelu_tanh_gated_portable(gate, up)
}

#[inline(always)]
fn gelu_tanh_gated_portable(gate: &[f32], up: &[f32]) -> Vec<f32> {
    // 2 · √(2/π), and 2 · √(2/π) · 0.044715.
    const A: f32 = 1.595_769;
    const B: f32 = 0.071_354_82;
    gate.iter()
        .zip(up)
        .map(|(&x, &u)| x * sigmoid(x * (A + B * x * x)) * u)
        .collect()
}

/// Softmax of each `row_len` run of `values`, in place: the row's maximum,
/// then `e^(x − max)` and their sum, then the division.
pub fn softmax_rows_in_place(values: &mut [f32], row_len: usize) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU was just found to support AVX2.
        return unsafe { softmax_rows_avx2(values, row_len) };
    }
    softmax_rows_portable(values, row_len)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn softmax_rows_avx2(values: &mut [f32], row_len: usize) {
    softmax_rows_portable(values, row_len)
}

#[inline(always)]
fn softmax_rows_portable(values: &mut [f32], row_len: usize) {
    for row in values.chunks_exact_mut(row_len) {
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut lanes = [0f32; LANES];
        let mut chunks = row.chunks_exact_mut(LANES);
        for chunk in chunks.by_ref() {
            for i in 0..LANES {
                chunk[i] = exp_nonpositive(chunk[i] - max);
                lanes[i] += chunk[i];
            }
        }
        let mut total = 0f32;
        for x in chunks.into_remainder() {
            *x = exp_nonpositive(*x - max);
            total += *x;
        }
        let scale = 1.0 / (lanes.iter().sum::<f32>() + total);
        row.iter_mut().for_each(|x| *x *= scale);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_exponential_is_within_a_few_ulp_of_the_library_one() {
        let mut worst = 0f32;
        for i in 0..=87_000 {
            let x = -(i as f32) / 1000.0;
            let (ours, exact) = (exp_nonpositive(x), x.exp());
            worst = worst.max((ours - exact).abs() / exact);
        }
        assert!(worst < 5e-7, "relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert_eq!(exp_nonpositive(-1e4), 0.0);
        assert_eq!(exp_nonpositive(f32::NEG_INFINITY), 0.0);
        assert!(exp_nonpositive(f32::NAN).is_nan());
    }

    #[test]
    fn quick_gelu_matches_the_library_exponential_and_saturates() {
        let mut values: Vec<f32> = (-2000..=2000).map(|i| i as f32 / 100.0).collect();
        let exact: Vec<f32> = values
            .iter()
            .map(|&x| x / (1.0 + (-1.702 * x).exp()))
            .collect();
        quick_gelu_in_place(&mut values);
        for (ours, exact) in values.iter().zip(&exact) {
            assert!(
                (ours - exact).abs() <= 1e-6 * exact.abs().max(1.0),
                "{ours} vs {exact}"
            );
        }
        let mut extremes = [-1e30f32, 1e30, 0.0];
        quick_gelu_in_place(&mut extremes);
        assert_eq!(extremes, [-0.0, 1e30, 0.0]);
    }

    #[test]
    fn gated_gelu_matches_the_tanh_formula() {
        let gate: Vec<f32> = (-2000..=2000).map(|i| i as f32 / 100.0).collect();
        let up: Vec<f32> = gate.iter().map(|g| 1.5 - g / 10.0).collect();
        let ours = gelu_tanh_gated(&gate, &up);
        for ((&x, &u), ours) in gate.iter().zip(&up).zip(ours) {
            let z = (2.0 / std::f32::consts::PI).sqrt() * (x + 0.044715 * x * x * x);
            let exact = 0.5 * x * (1.0 + z.tanh()) * u;
            assert!(
                (ours - exact).abs() <= 2e-6 * exact.abs().max(1.0),
                "{x}: {ours} vs {exact}"
            );
        }
    }

    #[test]
    fn softmax_rows_sum_to_one_and_masked_entries_get_nothing() {
        // Rows of 11: a whole number of lanes and a tail.
        let mut values: Vec<f32> = (0..33).map(|i| ((i * 7) % 13) as f32 - 6.0).collect();
        values[4] = f32::NEG_INFINITY;
        let exact: Vec<f32> = values
            .chunks(11)
            .flat_map(|row| {
                let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let total: f32 = row.iter().map(|x| (x - max).exp()).sum();
                row.iter()
                    .map(move |x| (x - max).exp() / total)
                    .collect::<Vec<_>>()
            })
            .collect();
        softmax_rows_in_place(&mut values, 11);
        assert_eq!(values[4], 0.0);
        for (ours, exact) in values.iter().zip(&exact) {
            assert!((ours - exact).abs() < 1e-6, "{ours} vs {exact}");
        }
        for row in values.chunks(11) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_vector_build_gives_the_portable_bits() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            return;
        }
        let original: Vec<f32> = (0..1003)
            .map(|i| ((i * 37) % 200) as f32 / 10.0 - 10.0)
            .collect();
        let (mut portable, mut vector) = (original.clone(), original);
        quick_gelu_portable(&mut portable);
        // SAFETY: AVX2 support was checked above.
        unsafe { quick_gelu_avx2(&mut vector) };
        assert_eq!(portable, vector);
    }
}
