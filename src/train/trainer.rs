//! The training loop (SPEC section 7): every ordered training pair once per epoch in a seeded
//! permutation, Adam with a per-epoch cosine rate, gradient clipping, the deformation loss
//! after the warm-up, validation for model selection, JSONL logs, checkpoints and resume.
//!
//! Everything random (initial weights, pair order, dropout masks, vertex samples) is derived
//! from the run seed and the epoch or step number, never from a running generator, so a run
//! resumed from a checkpoint takes exactly the steps an uninterrupted run would have taken.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

use super::TrainError;
use super::adam::{Adam, AdamParams, cosine_lr};
use super::augment::{XyzAugment, augmented_inputs};
use super::checkpoint::{LoopState, load_checkpoint, save_checkpoint, save_model};
use super::data::TrainData;
use super::pair_loss::{LossValues, PairLossConfig, SampleBy, TrainShape, pair_loss};
use super::sampling::{mix, permutation, sample_vertices, sample_vertices_weighted};
use crate::features::dropout::SplitMix64;
use crate::features::{DiffusionNet, DiffusionNetConfig, Dropout, MIN_DIFFUSION_TIME};

/// Schedule and bookkeeping; [`Default`] is the reference FAUST/SCAPE configuration except
/// where noted.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainConfig {
    pub loss: PairLossConfig,
    pub adam: AdamParams,
    /// Cosine schedule floor (1e-4) and period in epochs (the reference: = epochs).
    pub eta_min: f64,
    pub epochs: usize,
    pub t_max: usize,
    /// Steps before the deformation loss switches on (1000).
    pub middle_iters: u64,
    /// Gradient-norm clip (1.0).
    pub grad_clip: f64,
    pub seed: u64,
    /// Input channels of the network (128: WKS; 3: xyz, as the reference's SMAL model).
    pub in_channels: usize,
    /// Train-time augmentation of xyz inputs (the reference's SMAL setting); `None`: off.
    /// Left out of the JSON when off, so configurations of earlier runs read as before.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub augment: Option<XyzAugment>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            loss: PairLossConfig::default(),
            adam: AdamParams::default(),
            eta_min: 1e-4,
            epochs: 10,
            t_max: 10,
            middle_iters: 1000,
            grad_clip: 1.0,
            seed: 1234,
            in_channels: 128,
            augment: None,
        }
    }
}

/// One logged step.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepRecord {
    pub step: u64,
    pub epoch: usize,
    pub x: String,
    pub y: String,
    pub lr: f64,
    pub loss: LossValues,
    pub grad_norm: f64,
    pub seconds: f64,
    /// Seconds in the two forwards, the pair loss, backward and the optimizer step.
    pub stage_seconds: [f64; 4],
}

/// The soft-map vertices of `shape`: `m` of them, drawn as `by` says.
fn sample_for(shape: &TrainShape, m: usize, by: SampleBy, seed: u64) -> Vec<u32> {
    match by {
        SampleBy::Uniform => sample_vertices(shape.n_vertices(), m, seed),
        SampleBy::Area => sample_vertices_weighted(&shape.mass, m, seed),
    }
}

/// The network being trained with its optimizer and loop position.
pub struct Trainer {
    pub cfg: TrainConfig,
    pub net: DiffusionNet,
    pub vars: BTreeMap<String, Var>,
    pub adam: Adam,
    pub state: LoopState,
    /// Dropout in the training forward passes (on, as the reference's train mode; test-time
    /// adaptation runs the network in eval mode).
    pub dropout: bool,
    _varmap: VarMap,
}

impl Trainer {
    /// A fresh network with PyTorch's default init drawn from `cfg.seed`.
    pub fn new(cfg: TrainConfig) -> Result<Self, TrainError> {
        if cfg.augment.is_some() && cfg.in_channels != 3 {
            return Err(TrainError::Config(format!(
                "xyz augmentation needs 3 input channels, not {}",
                cfg.in_channels
            )));
        }
        let net_cfg = DiffusionNetConfig::pdcmatch(cfg.in_channels);
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let net = DiffusionNet::new(vb, &net_cfg)?;
        let vars: BTreeMap<String, Var> = varmap
            .data()
            .lock()
            .map_err(|_| TrainError::Internal("var map lock poisoned".into()))?
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        // candle's initializers draw from an unseeded generator: redraw every parameter.
        let shapes: HashMap<String, Vec<usize>> = net_cfg.parameter_shapes().into_iter().collect();
        let mut rng = SplitMix64::new(mix(cfg.seed, 0x1417));
        for (name, var) in &vars {
            let n = var.as_tensor().elem_count();
            let values: Vec<f32> = if name.ends_with("diffusion_time") {
                vec![0.0; n]
            } else {
                let weight = name.replace(".bias", ".weight");
                let fan_in = shapes
                    .get(&weight)
                    .and_then(|s| s.get(1))
                    .copied()
                    .unwrap_or(1);
                let bound = 1.0 / (fan_in as f64).sqrt();
                (0..n)
                    .map(|_| ((rng.next_f64() * 2.0 - 1.0) * bound) as f32)
                    .collect()
            };
            var.set(&Tensor::from_vec(
                values,
                var.as_tensor().shape(),
                &Device::Cpu,
            )?)?;
        }
        Ok(Self {
            adam: Adam::new(cfg.adam.clone()),
            cfg,
            net,
            vars,
            state: LoopState {
                epoch: 1,
                ..Default::default()
            },
            dropout: true,
            _varmap: varmap,
        })
    }

    pub fn config_json(&self) -> String {
        serde_json::to_string(&self.cfg).unwrap_or_default()
    }

    /// One optimizer step on pair `(x, y)` of `data` (the state's next step).
    pub fn step(&mut self, data: &TrainData, x: usize, y: usize) -> Result<StepRecord, TrainError> {
        let t0 = Instant::now();
        let step = self.state.step + 1;
        let seed = mix(self.cfg.seed, step);
        let (sx, sy) = (&data.shapes[x].train, &data.shapes[y].train);
        let dropout = |stream| match self.dropout {
            true => Dropout::Seeded(mix(seed, stream)),
            false => Dropout::Off,
        };
        let aug = self.cfg.augment.as_ref();
        let ix = augmented_inputs(aug, &sx.inputs, mix(seed, 5))?;
        let iy = augmented_inputs(aug, &sy.inputs, mix(seed, 6))?;
        let fx = self.net.forward_dropout(&ix, dropout(1))?;
        let fy = self.net.forward_dropout(&iy, dropout(2))?;
        let t_forward = t0.elapsed().as_secs_f64();
        let m = self.cfg.loss.sample;
        let by = self.cfg.loss.sample_by;
        let samp_x = sample_for(sx, m, by, mix(seed, 3));
        let samp_y = sample_for(sy, m, by, mix(seed, 4));
        let deform_active = step > self.cfg.middle_iters;
        let loss = pair_loss(
            &fx,
            &fy,
            sx,
            sy,
            &samp_x,
            &samp_y,
            &self.cfg.loss,
            deform_active,
        )?;
        if !loss.values.total.is_finite() {
            return Err(TrainError::NonFinite {
                step,
                what: format!("loss {:?} on ({}, {})", loss.values, sx.name, sy.name),
            });
        }
        let t_loss = t0.elapsed().as_secs_f64();
        let grads = loss.total.backward()?;
        let t_backward = t0.elapsed().as_secs_f64();
        let lr = cosine_lr(
            self.cfg.adam.lr,
            self.cfg.eta_min,
            self.state.epoch,
            self.cfg.t_max,
        );
        let info = self
            .adam
            .step(&self.vars, &grads, lr, Some(self.cfg.grad_clip))?;
        // The reference clamps diffusion times in place before every forward.
        for (name, var) in &self.vars {
            if name.ends_with("diffusion_time") {
                var.set(&var.as_tensor().maximum(MIN_DIFFUSION_TIME)?)?;
            }
        }
        self.state.step = step;
        let seconds = t0.elapsed().as_secs_f64();
        Ok(StepRecord {
            step,
            epoch: self.state.epoch,
            x: sx.name.clone(),
            y: sy.name.clone(),
            lr,
            loss: loss.values,
            grad_norm: info.grad_norm,
            seconds,
            stage_seconds: [
                t_forward,
                t_loss - t_forward,
                t_backward - t_loss,
                seconds - t_backward,
            ],
        })
    }

    /// The loss and the flattened gradient (all parameters, name order) of pair `(x, y)` with
    /// the given dropout seed and `sample` soft-map vertices drawn from `sample_seed`, without
    /// stepping: for checking how well a subsampled loss's gradient estimates the full one.
    #[allow(clippy::too_many_arguments)]
    pub fn gradient_probe(
        &self,
        data: &TrainData,
        x: usize,
        y: usize,
        dropout_seed: u64,
        sample: usize,
        sample_seed: u64,
        deform_active: bool,
    ) -> Result<(LossValues, Vec<f64>), TrainError> {
        let (sx, sy) = (&data.shapes[x].train, &data.shapes[y].train);
        let fx = self
            .net
            .forward_dropout(&sx.inputs, Dropout::Seeded(mix(dropout_seed, 1)))?;
        let fy = self
            .net
            .forward_dropout(&sy.inputs, Dropout::Seeded(mix(dropout_seed, 2)))?;
        let by = self.cfg.loss.sample_by;
        let samp_x = sample_for(sx, sample, by, mix(sample_seed, 3));
        let samp_y = sample_for(sy, sample, by, mix(sample_seed, 4));
        let mut cfg = self.cfg.loss.clone();
        cfg.sample = sample;
        let loss = pair_loss(&fx, &fy, sx, sy, &samp_x, &samp_y, &cfg, deform_active)?;
        let grads = loss.total.backward()?;
        let mut flat = Vec::new();
        for var in self.vars.values() {
            match grads.get(var.as_tensor()) {
                Some(g) => flat.extend(g.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?),
                None => flat.extend(std::iter::repeat_n(0.0, var.as_tensor().elem_count())),
            }
        }
        Ok((loss.values, flat))
    }

    /// The pair of the next step in the current epoch's permutation, advancing the epoch when
    /// one is exhausted; `None` after the last epoch.
    pub fn next_pair(&mut self, n_pairs: usize) -> Option<usize> {
        if n_pairs == 0 {
            return None;
        }
        if self.state.next_index >= n_pairs {
            self.state.epoch += 1;
            self.state.next_index = 0;
        }
        if self.state.epoch > self.cfg.epochs {
            return None;
        }
        let perm = permutation(n_pairs, mix(self.cfg.seed, self.state.epoch as u64));
        let pair = perm[self.state.next_index];
        self.state.next_index += 1;
        Some(pair)
    }

    pub fn save(&self, path: &Path) -> Result<(), TrainError> {
        save_checkpoint(
            path,
            &self.vars,
            &self.adam,
            &self.state,
            &self.config_json(),
        )
    }

    /// Restores a checkpoint saved with the same configuration.
    pub fn resume(&mut self, path: &Path) -> Result<(), TrainError> {
        let loaded = load_checkpoint(path, &self.vars, &mut self.adam)?;
        if loaded.config_json != self.config_json() {
            return Err(TrainError::Checkpoint {
                path: path.display().to_string(),
                message: format!(
                    "saved with another configuration:\n  saved: {}\n  now:   {}",
                    loaded.config_json,
                    self.config_json()
                ),
            });
        }
        self.state = loaded.state;
        Ok(())
    }

    /// Continues another run's checkpoint (weights, Adam moments, step, epoch and pair order)
    /// under this trainer's configuration, which may differ from the saved one in the loss
    /// settings only: the branch point of an ablation arm (e.g. the same run without the
    /// deformation loss from the step it would switch on). Anything else that differs (the
    /// schedule, the seed, the network) is refused, since the loop state would not fit it.
    pub fn branch(&mut self, path: &Path) -> Result<(), TrainError> {
        let loaded = load_checkpoint(path, &self.vars, &mut self.adam)?;
        let strip_loss = |json: &str| -> Option<serde_json::Value> {
            let mut v: serde_json::Value = serde_json::from_str(json).ok()?;
            v.as_object_mut()?.remove("loss");
            Some(v)
        };
        let (saved, now) = (
            strip_loss(&loaded.config_json),
            strip_loss(&self.config_json()),
        );
        if saved.is_none() || saved != now {
            return Err(TrainError::Checkpoint {
                path: path.display().to_string(),
                message: format!(
                    "a branch may change the loss settings only; saved with:\n  {}\n  now:   {}",
                    loaded.config_json,
                    self.config_json()
                ),
            });
        }
        self.state = loaded.state;
        Ok(())
    }

    /// Sets the parameters from a model file (plain state-dict names) or a training checkpoint
    /// (`param.<name>`), leaving the optimizer and loop state as they are: the start of a new
    /// run from another run's weights. Every parameter must be present with its shape.
    pub fn load_weights(&mut self, path: &Path) -> Result<(), TrainError> {
        let bytes = std::fs::read(path).map_err(|e| TrainError::Checkpoint {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        self.load_weights_bytes(&bytes, &path.display().to_string())
    }

    /// [`Self::load_weights`] from the bytes of a safetensors file (`origin` labels errors).
    pub fn load_weights_bytes(&mut self, bytes: &[u8], origin: &str) -> Result<(), TrainError> {
        let err = |message: String| TrainError::Checkpoint {
            path: origin.to_string(),
            message,
        };
        let tensors = candle_core::safetensors::load_buffer(bytes, &candle_core::Device::Cpu)
            .map_err(|e| err(e.to_string()))?;
        for (name, var) in &self.vars {
            let t = tensors
                .get(name)
                .or_else(|| tensors.get(&format!("param.{name}")))
                .ok_or_else(|| err(format!("no tensor {name}")))?;
            if t.dims() != var.dims() {
                return Err(err(format!(
                    "{name} has shape {:?}, the network {:?}",
                    t.dims(),
                    var.dims()
                )));
            }
            var.set(&t.to_dtype(var.dtype())?)?;
        }
        Ok(())
    }

    /// Writes the parameters alone (a model file for `--weights`).
    pub fn save_model(&self, path: &Path, extra: &[(&str, String)]) -> Result<(), TrainError> {
        let mut meta: HashMap<String, String> = extra
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect();
        meta.insert("step".into(), self.state.step.to_string());
        meta.insert("config".into(), self.config_json());
        save_model(path, &self.vars, meta)
    }
}

/// Appends JSON lines to a log file, dropping (on open) lines of steps after `keep_until`, so
/// a resumed run's log reads as one run.
pub struct JsonlLog {
    path: PathBuf,
    file: std::fs::File,
}

impl JsonlLog {
    pub fn open(path: &Path, keep_until: u64) -> Result<Self, TrainError> {
        let err = |e: std::io::Error| TrainError::Checkpoint {
            path: path.display().to_string(),
            message: e.to_string(),
        };
        if let Ok(text) = std::fs::read_to_string(path) {
            let kept: String = text
                .lines()
                .filter(|l| {
                    serde_json::from_str::<serde_json::Value>(l)
                        .ok()
                        .and_then(|v| v.get("step").and_then(|s| s.as_u64()))
                        .is_some_and(|s| s <= keep_until)
                })
                .map(|l| format!("{l}\n"))
                .collect();
            std::fs::write(path, kept).map_err(err)?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(err)?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
        })
    }

    pub fn write(&mut self, value: &impl serde::Serialize) -> Result<(), TrainError> {
        let line = serde_json::to_string(value).map_err(|e| TrainError::Internal(e.to_string()))?;
        writeln!(self.file, "{line}").map_err(|e| TrainError::Checkpoint {
            path: self.path.display().to_string(),
            message: e.to_string(),
        })
    }
}
