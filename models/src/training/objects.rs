//! Where the objects are, as an auxiliary training target
//! (`rth-models train --object-loss W`): a linear head reads the
//! spatial-softmax keypoints and regresses the positions the dataset recorded
//! beside each frame (its `objects` column), so the keypoints learn to sit on
//! the objects. The head lives beside the model, in the run's `last/` only:
//! a served checkpoint neither has it nor reads object positions.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Linear, VarBuilder, VarMap};

use crate::dataset::Dataset;
use crate::error::{ModelError, Result};

/// The head's weights in a run's `last/`, for `--resume`.
pub const OBJECT_HEAD_FILE: &str = "object_head.safetensors";
/// Positions in metres are scaled by this before the loss: the objects lie
/// within ±0.12 m of the table's centre, so the targets come out near ±1.
const POSITION_SCALE: f64 = 10.0;
const PREFIX: &str = "object_head";

/// The object-position names every dataset of a run records, the same in all
/// of them; an error names the first dataset without them or with others.
pub fn shared_object_position_names(datasets: &[PathBuf]) -> Result<Vec<String>> {
    let mut shared: Option<(Vec<String>, &Path)> = None;
    for dir in datasets {
        let names = Dataset::open(dir)?.info.object_position_names;
        let bad = |reason: String| ModelError::Dataset {
            path: dir.clone(),
            reason,
        };
        if names.is_empty() {
            return Err(bad(
                "--object-loss: meta/info.json has no object_position_names (collect it again with this rth-collect)".into(),
            ));
        }
        match &shared {
            None => shared = Some((names, dir)),
            Some((first, first_dir)) if *first != names => {
                return Err(bad(format!(
                    "--object-loss: object_position_names {names:?} differ from {}'s {first:?}",
                    first_dir.display()
                )))
            }
            Some(_) => {}
        }
    }
    shared
        .map(|(names, _)| names)
        .ok_or_else(|| ModelError::InvalidConfig("no dataset given".into()))
}

/// A linear map from `K` keypoints' (x, y) to the recorded object positions.
pub struct ObjectHead {
    varmap: VarMap,
    linear: Linear,
    /// The loss's weight beside the action and motion losses.
    pub weight: f64,
}

impl ObjectHead {
    /// A head from `keypoints` keypoints to `outputs` position values, starting
    /// at zero (so it first learns from the keypoints, not the reverse).
    pub fn new(keypoints: usize, outputs: usize, weight: f64) -> Result<Self> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu).pp(PREFIX);
        let zero = candle_nn::Init::Const(0.0);
        let linear = Linear::new(
            vb.get_with_hints((outputs, 2 * keypoints), "weight", zero)?,
            Some(vb.get_with_hints(outputs, "bias", zero)?),
        );
        Ok(Self {
            varmap,
            linear,
            weight,
        })
    }

    /// The head's variables, named apart from the model's, for the optimizer.
    pub fn vars(&self) -> HashMap<String, Var> {
        self.varmap.data().lock().expect("not poisoned").clone()
    }

    /// Mean squared error, in scaled units, of the positions predicted from
    /// keypoints `[B, K, 2]` against `targets` (one row of metres per frame).
    pub fn loss(&self, keypoints: &Tensor, targets: &[&[f32]]) -> Result<Tensor> {
        let (b, k, _) = keypoints.dims3()?;
        let outputs = self.linear.weight().dim(0)?;
        if targets.len() != b || targets.iter().any(|t| t.len() != outputs) {
            return Err(ModelError::InvalidConfig(format!(
                "object positions: {} frames of {outputs} values needed, got {:?}",
                b,
                targets.iter().map(|t| t.len()).collect::<Vec<_>>()
            )));
        }
        let flat: Vec<f32> = targets.iter().flat_map(|t| t.iter().copied()).collect();
        let truth = (Tensor::from_vec(flat, (b, outputs), keypoints.device())? * POSITION_SCALE)?;
        let predicted = self.linear.forward(&keypoints.reshape((b, 2 * k))?)?;
        Ok((predicted - truth)?.sqr()?.mean_all()?)
    }

    /// Root-mean-square error in metres from a [`ObjectHead::loss`] value.
    pub fn rms_metres(loss: f64) -> f64 {
        loss.max(0.0).sqrt() / POSITION_SCALE
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        Ok(self.varmap.save(path)?)
    }

    pub fn load(&mut self, path: &Path) -> Result<()> {
        self.varmap
            .load(path)
            .map_err(|e| ModelError::Checkpoint(format!("{}: {e}", path.display())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::training::optim::{AdamW, AdamWConfig};

    fn keypoints(values: &[f32], b: usize) -> Tensor {
        Tensor::from_vec(
            values.to_vec(),
            (b, values.len() / (2 * b), 2),
            &Device::Cpu,
        )
        .unwrap()
    }

    #[test]
    fn a_zero_head_scores_the_scaled_positions_squared() {
        let head = ObjectHead::new(1, 2, 1.0).unwrap();
        let loss = head
            .loss(&keypoints(&[0.5, -0.5], 1), &[&[0.1, -0.2]])
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        // (1² + 2²) / 2 in units of POSITION_SCALE.
        assert!((loss - 2.5).abs() < 1e-5, "{loss}");
        assert!((ObjectHead::rms_metres(loss as f64) - 0.158_1).abs() < 1e-3);
    }

    #[test]
    fn wrong_target_shapes_are_an_error_not_a_panic() {
        let head = ObjectHead::new(1, 3, 1.0).unwrap();
        let err = head
            .loss(&keypoints(&[0.0, 0.0], 1), &[&[0.1]])
            .unwrap_err();
        assert!(err.to_string().contains("3 values"), "{err}");
    }

    #[test]
    fn the_head_learns_positions_that_are_linear_in_the_keypoints() {
        let head = ObjectHead::new(1, 1, 1.0).unwrap();
        let mut optimizer = AdamW::new(&head.vars(), AdamWConfig::default()).unwrap();
        // position = 0.05 · x + 0.02
        let xs = [-1.0f32, -0.5, 0.0, 0.5, 1.0];
        let points = keypoints(&xs.iter().flat_map(|&x| [x, 0.3]).collect::<Vec<_>>(), 5);
        let truth: Vec<[f32; 1]> = xs.iter().map(|x| [0.05 * x + 0.02]).collect();
        let targets: Vec<&[f32]> = truth.iter().map(|t| t.as_slice()).collect();
        let first = head
            .loss(&points, &targets)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let mut last = first;
        for _ in 0..300 {
            let loss = head.loss(&points, &targets).unwrap();
            last = loss.to_scalar::<f32>().unwrap();
            optimizer
                .step(&loss.backward().unwrap(), 0.05, 1.0)
                .unwrap();
        }
        assert!(last < first / 100.0, "{first} -> {last}");
    }

    #[test]
    fn the_head_round_trips_through_its_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(OBJECT_HEAD_FILE);
        let head = ObjectHead::new(2, 3, 1.0).unwrap();
        head.vars()["object_head.bias"]
            .set(&Tensor::new(&[1f32, 2.0, 3.0], &Device::Cpu).unwrap())
            .unwrap();
        head.save(&path).unwrap();
        let mut other = ObjectHead::new(2, 3, 1.0).unwrap();
        other.load(&path).unwrap();
        let bias = other.vars()["object_head.bias"]
            .as_tensor()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(bias, vec![1.0, 2.0, 3.0]);
    }
}
