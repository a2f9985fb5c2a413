//! Adam as PyTorch's `torch.optim.Adam` (no weight decay, not AMSGrad), gradient-norm
//! clipping as `clip_grad_norm_`, and the per-epoch cosine schedule as `CosineAnnealingLR`.
//!
//! Written here instead of using `candle_nn::AdamW` so the optimizer state can be saved and
//! restored exactly: a resumed run must continue bit for bit.

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Tensor, Var};

/// Adam hyper-parameters (PyTorch defaults; the reference's lr 1e-3).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamParams {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamParams {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// First and second moments of one parameter, `[numel]` each.
#[derive(Clone, Debug, PartialEq)]
struct Moments {
    m: Vec<f32>,
    v: Vec<f32>,
}

/// The optimizer over named parameters (visited in name order, so runs are reproducible).
#[derive(Clone, Debug)]
pub struct Adam {
    pub params: AdamParams,
    /// Steps taken (PyTorch's `state['step']`).
    pub step: u64,
    moments: BTreeMap<String, Moments>,
}

/// What one optimizer step saw.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepInfo {
    /// Total gradient L2 norm before clipping.
    pub grad_norm: f64,
    /// Factor the gradients were scaled by (1 when under the limit).
    pub clip_scale: f64,
}

fn to_vec(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()
}

impl Adam {
    pub fn new(params: AdamParams) -> Self {
        Self {
            params,
            step: 0,
            moments: BTreeMap::new(),
        }
    }

    /// One step: gradients of `vars` from `grads` (a parameter without one counts as zero),
    /// clipped to total norm `max_norm` (`None`: no clipping), then the Adam update at `lr`.
    pub fn step(
        &mut self,
        vars: &BTreeMap<String, Var>,
        grads: &candle_core::backprop::GradStore,
        lr: f64,
        max_norm: Option<f64>,
    ) -> candle_core::Result<StepInfo> {
        let mut g_all: Vec<(String, Vec<f32>)> = Vec::with_capacity(vars.len());
        let mut sq = 0.0f64;
        for (name, var) in vars {
            let g = match grads.get(var.as_tensor()) {
                Some(g) => to_vec(g)?,
                None => vec![0.0; var.as_tensor().elem_count()],
            };
            sq += g.iter().map(|&v| f64::from(v) * f64::from(v)).sum::<f64>();
            g_all.push((name.clone(), g));
        }
        let grad_norm = sq.sqrt();
        if !grad_norm.is_finite() {
            candle_core::bail!("gradient norm is {grad_norm}; step skipped");
        }
        // clip_grad_norm_: scale by max_norm / (norm + 1e-6) when that is below 1.
        let clip_scale = match max_norm {
            Some(max) => (max / (grad_norm + 1e-6)).min(1.0),
            None => 1.0,
        };
        self.step += 1;
        let p = &self.params;
        let (b1, b2, eps) = (p.beta1 as f32, p.beta2 as f32, p.eps as f32);
        let bc1 = 1.0 - p.beta1.powi(self.step as i32);
        let bc2_sqrt = (1.0 - p.beta2.powi(self.step as i32)).sqrt() as f32;
        let step_size = (lr / bc1) as f32;
        let scale = clip_scale as f32;
        for (name, g) in g_all {
            let var = &vars[&name];
            let mut theta = to_vec(var.as_tensor())?;
            let mom = self.moments.entry(name).or_insert_with(|| Moments {
                m: vec![0.0; theta.len()],
                v: vec![0.0; theta.len()],
            });
            for i in 0..theta.len() {
                let gi = if clip_scale < 1.0 { g[i] * scale } else { g[i] };
                mom.m[i] = b1 * mom.m[i] + (1.0 - b1) * gi;
                mom.v[i] = b2 * mom.v[i] + (1.0 - b2) * gi * gi;
                let denom = mom.v[i].sqrt() / bc2_sqrt + eps;
                theta[i] -= step_size * mom.m[i] / denom;
            }
            let t = Tensor::from_vec(theta, var.as_tensor().shape(), var.device())?
                .to_dtype(var.dtype())?;
            var.set(&t)?;
        }
        Ok(StepInfo {
            grad_norm,
            clip_scale,
        })
    }

    /// The moments as tensors named `adam.m.<param>` / `adam.v.<param>` (for checkpoints).
    pub fn state_tensors(
        &self,
        vars: &BTreeMap<String, Var>,
    ) -> candle_core::Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (name, mom) in &self.moments {
            let shape = vars
                .get(name)
                .map(|v| v.as_tensor().shape().clone())
                .unwrap_or_else(|| mom.m.len().into());
            out.insert(
                format!("adam.m.{name}"),
                Tensor::from_slice(&mom.m, shape.clone(), &Device::Cpu)?,
            );
            out.insert(
                format!("adam.v.{name}"),
                Tensor::from_slice(&mom.v, shape, &Device::Cpu)?,
            );
        }
        Ok(out)
    }

    /// Restores moments saved by [`Adam::state_tensors`]; `step` comes from the checkpoint's
    /// metadata. Every parameter of `vars` must have both moments (or none, for step 0).
    pub fn restore(
        &mut self,
        step: u64,
        tensors: &HashMap<String, Tensor>,
        vars: &BTreeMap<String, Var>,
    ) -> candle_core::Result<()> {
        self.step = step;
        self.moments.clear();
        if step == 0 {
            return Ok(());
        }
        for (name, var) in vars {
            let get = |which: &str| {
                tensors
                    .get(&format!("adam.{which}.{name}"))
                    .ok_or_else(|| {
                        candle_core::Error::Msg(format!("checkpoint lacks adam.{which}.{name}"))
                    })
                    .and_then(to_vec)
            };
            let (m, v) = (get("m")?, get("v")?);
            if m.len() != var.as_tensor().elem_count() || v.len() != m.len() {
                candle_core::bail!("adam state of {name} has {} values", m.len());
            }
            self.moments.insert(name.clone(), Moments { m, v });
        }
        Ok(())
    }
}

/// `CosineAnnealingLR(T_max, eta_min)` stepped once per epoch: the rate of 1-based `epoch`.
/// PyTorch's closed form `eta_min + (lr - eta_min)(1 + cos(pi (epoch - 1) / T_max)) / 2` (it is
/// periodic past `T_max`, as the reference's SMAL schedule relies on).
pub fn cosine_lr(lr: f64, eta_min: f64, epoch: usize, t_max: usize) -> f64 {
    let e = epoch.saturating_sub(1) as f64;
    let t = t_max.max(1) as f64;
    eta_min + (lr - eta_min) * (1.0 + (std::f64::consts::PI * e / t).cos()) / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_schedule_endpoints() {
        assert!((cosine_lr(1e-3, 1e-4, 1, 10) - 1e-3).abs() < 1e-15);
        assert!((cosine_lr(1e-3, 1e-4, 11, 10) - 1e-4).abs() < 1e-15);
        let mid = cosine_lr(1e-3, 1e-4, 6, 10);
        assert!((mid - 5.5e-4).abs() < 1e-12, "{mid}");
    }

    #[test]
    fn adam_first_step_moves_each_parameter_by_lr() {
        // With bias correction, step 1 moves every coordinate by lr * sign(g) (up to eps).
        let v = Var::from_slice(&[1.0f32, -2.0, 3.0], 3, &Device::Cpu).unwrap();
        let vars = BTreeMap::from([("w".to_string(), v.clone())]);
        let loss = (v.as_tensor() * Tensor::new(&[2.0f32, -0.5, 0.0], &Device::Cpu).unwrap())
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let mut adam = Adam::new(AdamParams::default());
        let info = adam.step(&vars, &grads, 1e-3, None).unwrap();
        assert!((info.grad_norm - (4.25f64).sqrt()).abs() < 1e-6);
        let after: Vec<f32> = v.as_tensor().to_vec1().unwrap();
        assert!((after[0] - (1.0 - 1e-3)).abs() < 1e-6);
        assert!((after[1] - (-2.0 + 1e-3)).abs() < 1e-6);
        assert_eq!(after[2], 3.0);
    }

    #[test]
    fn clipping_scales_to_the_max_norm() {
        let v = Var::from_slice(&[0.0f32, 0.0], 2, &Device::Cpu).unwrap();
        let vars = BTreeMap::from([("w".to_string(), v.clone())]);
        let loss = (v.as_tensor() * Tensor::new(&[30.0f32, 40.0], &Device::Cpu).unwrap())
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        let mut adam = Adam::new(AdamParams::default());
        let info = adam.step(&vars, &grads, 1e-3, Some(1.0)).unwrap();
        assert!((info.grad_norm - 50.0).abs() < 1e-4);
        assert!((info.clip_scale - 1.0 / (50.0 + 1e-6)).abs() < 1e-9);
    }
}
