//! The keypoints' spatial softmax for inference on the CPU, in one pass per
//! (frame, keypoint): colour score, softmax over the frame and expected pixel
//! position, without the `[B, K, S·S]` score and weight tensors or the gemm
//! calls whose inner dimensions are 3 and 2. The exponentials are the cost
//! (16 keypoints × 9216 pixels a frame): [`crate::fast_exp`].

use candle_core::{Result, Tensor};

use crate::fast_exp::{exp_nonpositive, LANES};
use crate::nn::cpu_f32_kernel;

/// One keypoint's expected (x, y) over a frame of `side × side` pixels whose
/// scores are in `scores`, with pixel centres `centres` along either axis.
/// Compiled for AVX2 where the CPU has it: the same operations in the same
/// order per lane, so the same bits, twice as many lanes per instruction.
fn expected_position(scores: &[f32], side: usize, centres: &[f32]) -> [f32; 2] {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU was just found to support AVX2.
        return unsafe { expected_position_avx2(scores, side, centres) };
    }
    expected_position_portable(scores, side, centres)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn expected_position_avx2(scores: &[f32], side: usize, centres: &[f32]) -> [f32; 2] {
    expected_position_portable(scores, side, centres)
}

#[inline(always)]
fn expected_position_portable(scores: &[f32], side: usize, centres: &[f32]) -> [f32; 2] {
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let chunks = scores.chunks_exact(LANES);
    let mut max = chunks
        .remainder()
        .iter()
        .copied()
        .fold(f32::NEG_INFINITY, f32::max);
    for chunk in chunks {
        for i in 0..LANES {
            lanes[i] = lanes[i].max(chunk[i]);
        }
    }
    max = lanes.iter().copied().fold(max, f32::max);
    let (mut total, mut x_sum, mut y_sum) = (0f32, 0f32, 0f32);
    for (row, y) in scores.chunks_exact(side).zip(centres) {
        let mut weight = [0f32; LANES];
        let mut weighted_x = [0f32; LANES];
        let mut tail = (0f32, 0f32);
        let (values, xs) = (row.chunks_exact(LANES), centres.chunks_exact(LANES));
        for (s, x) in values.remainder().iter().zip(xs.remainder()) {
            let e = exp_nonpositive(s - max);
            tail.0 += e;
            tail.1 += e * x;
        }
        for (s, x) in values.zip(xs) {
            for i in 0..LANES {
                let e = exp_nonpositive(s[i] - max);
                weight[i] += e;
                weighted_x[i] += e * x[i];
            }
        }
        let row_weight = weight.iter().sum::<f32>() + tail.0;
        total += row_weight;
        x_sum += weighted_x.iter().sum::<f32>() + tail.1;
        y_sum += row_weight * y;
    }
    [x_sum / total, y_sum / total]
}

/// Keypoint coordinates `[B, K, 2]` of centred pixels `[B, 3, S, S]` under
/// colour weights `[3, K]` and biases `[K]`, pixel centres at `centres` (`S`
/// values, the same along x and y). Each frame is computed alone, so a frame's
/// coordinates do not depend on its batch. CPU and f32 only; `None` otherwise.
pub fn keypoint_coordinates(
    pixels: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    centres: &[f32],
) -> Result<Option<Tensor>> {
    let (b, c, h, w) = pixels.dims4()?;
    let k = bias.dim(0)?;
    if c != 3 || h != w || h != centres.len() || weight.dims() != [3, k] {
        return Ok(None);
    }
    cpu_f32_kernel(
        [pixels, weight, bias],
        (b, k, 2),
        |[values, weights, biases]| {
            let n = h * w;
            let mut scores = vec![0f32; n];
            let mut out = Vec::with_capacity(b * k * 2);
            for frame in values.chunks_exact(3 * n) {
                let (red, rest) = frame.split_at(n);
                let (green, blue) = rest.split_at(n);
                for j in 0..k {
                    let (wr, wg, wb, bj) =
                        (weights[j], weights[k + j], weights[2 * k + j], biases[j]);
                    for (((s, r), g), bl) in scores.iter_mut().zip(red).zip(green).zip(blue) {
                        *s = wr * r + wg * g + wb * bl + bj;
                    }
                    out.extend(expected_position(&scores, w, centres));
                }
            }
            out
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The tensor-op path of `model::KeypointToken`: scores, softmax, expectation.
    fn reference(pixels: &Tensor, weight: &Tensor, bias: &Tensor, centres: &[f32]) -> Tensor {
        let (b, _, s, _) = pixels.dims4().unwrap();
        let k = bias.dim(0).unwrap();
        let grid: Vec<f32> = (0..s * s)
            .flat_map(|n| [centres[n % s], centres[n / s]])
            .collect();
        let grid = Tensor::from_vec(grid, (s * s, 2), &Device::Cpu).unwrap();
        let scores = weight
            .t()
            .unwrap()
            .broadcast_matmul(&pixels.reshape((b, 3, s * s)).unwrap())
            .unwrap()
            .broadcast_add(&bias.reshape((k, 1)).unwrap())
            .unwrap();
        candle_nn::ops::softmax_last_dim(&scores)
            .unwrap()
            .reshape((b * k, s * s))
            .unwrap()
            .matmul(&grid)
            .unwrap()
            .reshape((b, k, 2))
            .unwrap()
    }

    #[test]
    fn matches_the_tensor_ops_and_a_frame_alone_gives_the_same_bits() {
        let dev = Device::Cpu;
        // 13 pixels a side: rows are not a whole number of lanes.
        for side in [13usize, 16] {
            let centres: Vec<f32> = (0..side)
                .map(|i| (2.0 * i as f32 + 1.0) / side as f32 - 1.0)
                .collect();
            let pixels = Tensor::randn(0f32, 1.0, (3, 3, side, side), &dev).unwrap();
            let weight = Tensor::randn(0f32, 5.0, (3, 4), &dev).unwrap();
            let bias = Tensor::randn(0f32, 1.0, 4, &dev).unwrap();
            let fused = keypoint_coordinates(&pixels, &weight, &bias, &centres)
                .unwrap()
                .expect("cpu f32");
            let expected = reference(&pixels, &weight, &bias, &centres);
            let diff = crate::nn::max_abs_diff(&fused, &expected).unwrap();
            assert!(diff < 1e-5, "side {side}: max difference {diff}");
            let alone =
                keypoint_coordinates(&pixels.narrow(0, 1, 1).unwrap(), &weight, &bias, &centres)
                    .unwrap()
                    .unwrap();
            let values = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(values(&alone), values(&fused.narrow(0, 1, 1).unwrap()));
        }
    }

    #[test]
    fn other_shapes_fall_back_to_the_tensor_ops() {
        let dev = Device::Cpu;
        let pixels = Tensor::zeros((1, 3, 8, 6), candle_core::DType::F32, &dev).unwrap();
        let weight = Tensor::zeros((3, 2), candle_core::DType::F32, &dev).unwrap();
        let bias = Tensor::zeros(2, candle_core::DType::F32, &dev).unwrap();
        let centres = vec![0f32; 8];
        assert!(keypoint_coordinates(&pixels, &weight, &bias, &centres)
            .unwrap()
            .is_none());
    }
}
