//! AdamW with decoupled weight decay, global-norm gradient clipping and a
//! warmup + cosine learning-rate schedule. Written here rather than taken from
//! candle-nn because `--resume` needs the moment estimates saved and restored.

use std::collections::HashMap;

use candle_core::{backprop::GradStore, Tensor, Var};

use crate::error::{ModelError, Result};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

struct Slot {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
    decay: bool,
}

pub struct AdamW {
    cfg: AdamWConfig,
    slots: Vec<Slot>,
    /// Updates applied so far (bias correction uses it).
    pub updates: u64,
}

impl AdamW {
    /// Optimizes `vars` (name → variable). Weight decay applies to matrices
    /// only, not to biases, norms' gains or position rows.
    pub fn new(vars: &HashMap<String, Var>, cfg: AdamWConfig) -> Result<Self> {
        let mut names: Vec<&String> = vars.keys().collect();
        names.sort();
        let slots = names
            .into_iter()
            .map(|name| {
                let var = vars[name].clone();
                let zeros = var.as_tensor().zeros_like()?;
                Ok(Slot {
                    decay: var.as_tensor().rank() == 2 && name.ends_with("weight"),
                    name: name.clone(),
                    m: zeros.clone(),
                    v: zeros,
                    var,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            cfg,
            slots,
            updates: 0,
        })
    }

    /// The L2 norm of all gradients together.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut total = 0f64;
        for s in &self.slots {
            if let Some(g) = grads.get(s.var.as_tensor()) {
                total += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
        }
        Ok(total.sqrt())
    }

    /// One update at learning rate `lr`, gradients scaled by `grad_scale`
    /// (clipping). A variable without a gradient is left as it is.
    pub fn step(&mut self, grads: &GradStore, lr: f64, grad_scale: f64) -> Result<()> {
        self.updates += 1;
        let t = self.updates as i32;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let correct1 = 1.0 - b1.powi(t);
        let correct2 = 1.0 - b2.powi(t);
        for s in &mut self.slots {
            let Some(g) = grads.get(s.var.as_tensor()) else {
                continue;
            };
            // Gradients carry the op graph that made them; detached moments
            // keep one step's graph from being held alive by the next.
            let g = (g.detach() * grad_scale)?;
            s.m = ((&s.m * b1)? + (&g * (1.0 - b1))?)?.detach();
            s.v = ((&s.v * b2)? + (g.sqr()? * (1.0 - b2))?)?.detach();
            let m_hat = (&s.m / correct1)?;
            let v_hat = (&s.v / correct2)?;
            let update = (m_hat / (v_hat.sqrt()? + self.cfg.eps)?)?;
            let theta = s.var.as_tensor();
            let theta = if s.decay {
                (theta * (1.0 - lr * self.cfg.weight_decay))?
            } else {
                theta.clone()
            };
            s.var.set(&(theta - (update * lr)?)?)?;
        }
        Ok(())
    }

    /// The moment estimates as `m.NAME` / `v.NAME` tensors, for saving.
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::with_capacity(2 * self.slots.len());
        for s in &self.slots {
            out.insert(format!("m.{}", s.name), s.m.clone());
            out.insert(format!("v.{}", s.name), s.v.clone());
        }
        out
    }

    /// Restores moment estimates saved by [`AdamW::state_tensors`].
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>, updates: u64) -> Result<()> {
        for s in &mut self.slots {
            for (prefix, slot) in [("m", &mut s.m), ("v", &mut s.v)] {
                let key = format!("{prefix}.{}", s.name);
                let t = state.get(&key).ok_or_else(|| {
                    ModelError::Checkpoint(format!("optimizer state has no tensor {key}"))
                })?;
                if t.dims() != slot.dims() {
                    return Err(ModelError::Checkpoint(format!(
                        "optimizer state {key} has shape {:?}, the model needs {:?}",
                        t.dims(),
                        slot.dims()
                    )));
                }
                *slot = t.clone();
            }
        }
        self.updates = updates;
        Ok(())
    }
}

/// Linear warmup to `peak`, then cosine decay to `floor × peak` at `total`.
pub fn learning_rate(step: u64, warmup: u64, total: u64, peak: f64, floor: f64) -> f64 {
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let span = total.saturating_sub(warmup).max(1) as f64;
    let progress = ((step - warmup) as f64 / span).min(1.0);
    let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
    peak * (floor + (1.0 - floor) * cosine)
}

/// The factor that brings a gradient of norm `norm` down to `max_norm`.
pub fn clip_scale(norm: f64, max_norm: f64) -> f64 {
    if norm > max_norm && norm.is_finite() {
        max_norm / norm
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn schedule_warms_up_then_decays_to_the_floor() {
        assert!((learning_rate(0, 10, 100, 1.0, 0.1) - 0.1).abs() < 1e-12);
        assert!((learning_rate(9, 10, 100, 1.0, 0.1) - 1.0).abs() < 1e-12);
        assert!((learning_rate(10, 10, 100, 1.0, 0.1) - 1.0).abs() < 1e-12);
        assert!((learning_rate(100, 10, 100, 1.0, 0.1) - 0.1).abs() < 1e-12);
        let mid = learning_rate(55, 10, 100, 1.0, 0.1);
        assert!((mid - 0.55).abs() < 1e-9, "{mid}");
    }

    #[test]
    fn clipping_only_shrinks() {
        assert_eq!(clip_scale(0.5, 1.0), 1.0);
        assert!((clip_scale(4.0, 1.0) - 0.25).abs() < 1e-12);
        assert_eq!(clip_scale(f64::NAN, 1.0), 1.0);
    }

    #[test]
    fn adamw_minimizes_a_quadratic_and_its_state_round_trips() {
        let dev = Device::Cpu;
        let mk = || Var::from_tensor(&Tensor::new(&[[3f32, -2.0]], &dev).unwrap()).unwrap();
        let run = |opt: &mut AdamW, w: &Var, steps: usize| {
            for _ in 0..steps {
                let loss = w.as_tensor().sqr().unwrap().sum_all().unwrap();
                let grads = loss.backward().unwrap();
                opt.step(&grads, 0.1, 1.0).unwrap();
            }
        };
        let cfg = AdamWConfig {
            weight_decay: 0.0,
            ..Default::default()
        };
        let w = mk();
        let vars = HashMap::from([("w.weight".to_string(), w.clone())]);
        let mut opt = AdamW::new(&vars, cfg).unwrap();
        run(&mut opt, &w, 200);
        let left: Vec<f32> = w.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        assert!(left.iter().all(|v| v.abs() < 0.05), "{left:?}");

        // 10 steps, save, 10 more on a fresh optimizer == 20 steps straight.
        let (a, b) = (mk(), mk());
        let mut straight =
            AdamW::new(&HashMap::from([("w.weight".into(), a.clone())]), cfg).unwrap();
        run(&mut straight, &a, 20);
        let mut first = AdamW::new(&HashMap::from([("w.weight".into(), b.clone())]), cfg).unwrap();
        run(&mut first, &b, 10);
        let state = first.state_tensors();
        let mut resumed =
            AdamW::new(&HashMap::from([("w.weight".into(), b.clone())]), cfg).unwrap();
        resumed.load_state(&state, first.updates).unwrap();
        run(&mut resumed, &b, 10);
        let (a, b): (Vec<f32>, Vec<f32>) = (
            a.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
            b.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
        );
        assert_eq!(a, b);
    }
}
