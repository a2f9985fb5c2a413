//! DiffusionNet (Sharp et al. 2022) as used by PDCMatch / ULRSSM: spectral diffusion with a
//! learned time per channel, "gradient features" in the ULRSSM form, a per-vertex MLP and a
//! residual, four blocks between an input and an output linear layer.
//!
//! Parameter names mirror the reference state dict (`first_linear.weight`,
//! `blocks.{b}.diffusion.diffusion_time`, `blocks.{b}.gradient_features.A_re.weight`,
//! `blocks.{b}.mlp.miniMLP_linear_{000,001,002}.{weight,bias}`, `last_linear.*`), so the
//! same module loads the converted checkpoints or starts from a `VarMap` for training.
//! Every op used here has a working candle backward (checked in `tests/dnet_gradcheck.rs`);
//! the fused no-backward candle ops (softmax_last_dim, LayerNorm, RmsNorm) are not used.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

use super::FeatureError;
pub use super::block_op::MIN_DIFFUSION_TIME;
use super::block_op::{AnySaved, BlockConsts, BlockOp, PackedLayout, SavedSlot};
use super::dropout::Dropout;
use super::inputs::ShapeInputs;
use super::kernels::{DropoutMask, splitmix64};
use super::linear_op::linear;

/// Architecture hyper-parameters. [`Default`] is the PDCMatch WKS model.
#[derive(Debug, Clone, PartialEq)]
pub struct DiffusionNetConfig {
    /// 128 for WKS input, 3 for xyz.
    pub in_channels: usize,
    /// Block width C (128).
    pub width: usize,
    /// Output feature dimension (256).
    pub out_channels: usize,
    pub n_blocks: usize,
    /// Hidden widths of each block's MLP (`[128, 128]`); input `3 C`, output `C`.
    pub mlp_hidden: Vec<usize>,
    /// Dropout probability between MLP layers, train mode only (0.5).
    pub dropout: f64,
    /// Eigenpairs used for diffusion (128).
    pub k_eig: usize,
}

impl Default for DiffusionNetConfig {
    fn default() -> Self {
        Self::pdcmatch(128)
    }
}

impl DiffusionNetConfig {
    /// The PDCMatch model with `in_channels` inputs (128: WKS, 3: xyz).
    pub fn pdcmatch(in_channels: usize) -> Self {
        Self {
            in_channels,
            width: 128,
            out_channels: 256,
            n_blocks: 4,
            mlp_hidden: vec![128, 128],
            dropout: 0.5,
            k_eig: 128,
        }
    }

    /// MLP layer sizes `[3C, hidden.., C]`.
    fn mlp_dims(&self) -> Vec<usize> {
        let mut d = vec![3 * self.width];
        d.extend(&self.mlp_hidden);
        d.push(self.width);
        d
    }

    /// Every parameter name with its shape, in the reference's storage order.
    pub fn parameter_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let (c, mut out) = (self.width, Vec::new());
        out.push(("first_linear.weight".into(), vec![c, self.in_channels]));
        out.push(("first_linear.bias".into(), vec![c]));
        out.push(("last_linear.weight".into(), vec![self.out_channels, c]));
        out.push(("last_linear.bias".into(), vec![self.out_channels]));
        let dims = self.mlp_dims();
        for b in 0..self.n_blocks {
            let p = format!("blocks.{b}");
            out.push((format!("{p}.diffusion.diffusion_time"), vec![c]));
            out.push((format!("{p}.gradient_features.A_re.weight"), vec![c, c]));
            out.push((format!("{p}.gradient_features.A_im.weight"), vec![c, c]));
            for (i, w) in dims.windows(2).enumerate() {
                out.push((
                    format!("{p}.mlp.miniMLP_linear_{i:03}.weight"),
                    vec![w[1], w[0]],
                ));
                out.push((format!("{p}.mlp.miniMLP_linear_{i:03}.bias"), vec![w[1]]));
            }
        }
        out
    }

    /// Total number of scalar parameters (510,336 for the WKS model).
    pub fn n_parameters(&self) -> usize {
        let sizes = self.parameter_shapes();
        sizes.iter().map(|(_, s)| s.iter().product::<usize>()).sum()
    }
}

/// PyTorch's default `nn.Linear` init: kaiming-uniform with `a = sqrt(5)` for the weight and
/// `U(-1/sqrt(in), 1/sqrt(in))` for the bias, which are the same bound `1/sqrt(fan_in)`.
fn torch_linear(
    vb: VarBuilder,
    d_in: usize,
    d_out: usize,
    bias: bool,
) -> candle_core::Result<Linear> {
    let bound = 1.0 / (d_in as f64).sqrt();
    let init = Init::Uniform {
        lo: -bound,
        up: bound,
    };
    let w = vb.get_with_hints((d_out, d_in), "weight", init)?;
    let b = if bias {
        Some(vb.get_with_hints(d_out, "bias", init)?)
    } else {
        None
    };
    Ok(Linear::new(w, b))
}

/// Spectral diffusion with one learned time per channel (applied inside
/// [`super::block_op::BlockOp`]: `x -> evecs (exp(-evals t) * (evecs^T M x))`).
///
/// The reference clamps `t` to `>= 1e-8` in place, outside autograd, and then differentiates
/// at the clamped value. Here the clamp is a straight-through estimator: the forward uses
/// `max(t, 1e-8)` and the gradient reaches `t` unchanged, which is the reference's gradient.
/// Unlike the reference the parameter itself is not overwritten; a trainer that wants that
/// can clamp its `Var` after each step.
#[derive(Debug, Clone)]
struct LearnedTimeDiffusion {
    /// `[C]`
    diffusion_time: Tensor,
}

impl LearnedTimeDiffusion {
    fn new(vb: VarBuilder, width: usize) -> candle_core::Result<Self> {
        let diffusion_time = vb.get_with_hints(width, "diffusion_time", Init::Const(0.0))?;
        Ok(Self { diffusion_time })
    }
}

/// ULRSSM/PDCMatch gradient features: `re = A_re gX - A_im gY`, `im = A_re gX + A_im gY`,
/// `tanh(gX re + gY im)`. (The original diffusion-net has `im = A_re gY + A_im gX`; the
/// checkpoints were trained with this form.)
#[derive(Debug, Clone)]
struct GradientFeatures {
    a_re: Linear,
    a_im: Linear,
}

impl GradientFeatures {
    fn new(vb: VarBuilder, width: usize) -> candle_core::Result<Self> {
        Ok(Self {
            a_re: torch_linear(vb.pp("A_re"), width, width, false)?,
            a_im: torch_linear(vb.pp("A_im"), width, width, false)?,
        })
    }
}

/// Linear layers with ReLU and (train-mode) dropout between them, none after the last. The
/// reference puts Dropout before every Linear but the first, i.e. after each hidden ReLU.
#[derive(Debug, Clone)]
struct MiniMlp {
    layers: Vec<Linear>,
    dropout: f64,
}

impl MiniMlp {
    fn new(vb: VarBuilder, dims: &[usize], dropout: f64) -> candle_core::Result<Self> {
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| torch_linear(vb.pp(format!("miniMLP_linear_{i:03}")), w[0], w[1], true))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self { layers, dropout })
    }
}

#[derive(Debug, Clone)]
struct Block {
    diffusion: LearnedTimeDiffusion,
    gradient_features: GradientFeatures,
    mlp: MiniMlp,
}

/// Tensors recorded by [`DiffusionNet::forward_with_intermediates`], each `[n, C]`; names follow
/// the reference fixture `dnet_intermediates_*`.
#[derive(Debug, Clone)]
pub struct Intermediates {
    pub first_linear_out: Tensor,
    pub block0_diffused: Tensor,
    pub block0_grad_x_diffused: Tensor,
    pub block0_grad_y_diffused: Tensor,
    pub block0_gradient_features: Tensor,
    /// After the residual add, one per block.
    pub block_out: Vec<Tensor>,
}

/// Block-0 tensors (diffused, gX, gY, gradient features), collected while running.
type BlockTrace = (Tensor, Tensor, Tensor, Tensor);

/// How a forward treats dropout.
#[derive(Debug, Clone, Copy)]
enum Mode {
    Eval,
    /// Dropout masks derived from this seed (same seed, same masks).
    Train(u64),
}

/// A fresh seed per call for `forward(.., train = true)`: std's `RandomState` is randomly keyed
/// per process, and the counter makes successive calls differ.
fn random_seed() -> u64 {
    use std::hash::BuildHasher;
    use std::sync::atomic::{AtomicU64, Ordering};
    static CALLS: AtomicU64 = AtomicU64::new(0);
    std::collections::hash_map::RandomState::new().hash_one(CALLS.fetch_add(1, Ordering::Relaxed))
}

impl Block {
    fn new(vb: VarBuilder, cfg: &DiffusionNetConfig) -> candle_core::Result<Self> {
        Ok(Self {
            diffusion: LearnedTimeDiffusion::new(vb.pp("diffusion"), cfg.width)?,
            gradient_features: GradientFeatures::new(vb.pp("gradient_features"), cfg.width)?,
            mlp: MiniMlp::new(vb.pp("mlp"), &cfg.mlp_dims(), cfg.dropout)?,
        })
    }

    /// All parameters as one vector in [`PackedLayout`] order (a small copy; its backward
    /// splits the gradient back onto the parameters).
    fn packed(&self) -> candle_core::Result<Tensor> {
        let gf = &self.gradient_features;
        let mut parts = vec![
            self.diffusion.diffusion_time.flatten_all()?,
            gf.a_re.weight().flatten_all()?,
            gf.a_im.weight().flatten_all()?,
        ];
        for layer in &self.mlp.layers {
            parts.push(layer.weight().flatten_all()?);
            match layer.bias() {
                Some(b) => parts.push(b.flatten_all()?),
                None => candle_core::bail!("DiffusionNet: MLP layer without bias"),
            }
        }
        Tensor::cat(&parts, 0)
    }

    /// `x_in [n, C]` -> `[n, C]`, plus the block-0 trace when `record`.
    fn forward(
        &self,
        x_in: &Tensor,
        consts: &BlockConsts,
        layout: &PackedLayout,
        (mode, index): (Mode, usize),
        record: bool,
    ) -> candle_core::Result<(Tensor, Option<BlockTrace>)> {
        let p = self.mlp.dropout;
        let dropout = (0..self.mlp.layers.len().saturating_sub(1))
            .map(|l| match mode {
                Mode::Train(seed) if p > 0.0 => {
                    let key = seed ^ splitmix64((index * 1024 + l) as u64);
                    Some(DropoutMask::new(splitmix64(key), p))
                }
                _ => None,
            })
            .collect();
        let prm = self.packed()?;
        let x_in = x_in.contiguous()?;
        let keep = x_in.track_op() || prm.track_op() || record;
        let slot: Option<SavedSlot> = keep.then(|| Arc::new(Mutex::new(None)));
        let op = BlockOp {
            consts: consts.clone(),
            layout: layout.clone(),
            dropout,
            saved: slot.clone(),
        };
        let out = x_in.apply_op2(&prm, op)?;
        let trace = match (record, slot) {
            (true, Some(slot)) => {
                let guard = slot
                    .lock()
                    .map_err(|_| candle_core::Error::Msg("block: poisoned".into()))?;
                let (n, c) = out.dims2()?;
                let dev = out.device();
                let t = |v: &[f64]| Tensor::from_slice(v, (n, c), dev);
                let t32 = |v: &[f32]| Tensor::from_slice(v, (n, c), dev);
                Some(match &*guard {
                    Some(AnySaved::F32(s)) => (t32(&s.xd)?, t32(&s.gx)?, t32(&s.gy)?, t32(&s.g)?),
                    Some(AnySaved::F64(s)) => (t(&s.xd)?, t(&s.gx)?, t(&s.gy)?, t(&s.g)?),
                    None => candle_core::bail!("block: nothing recorded"),
                })
            }
            _ => None,
        };
        Ok((out, trace))
    }
}

/// The network. Shared between the two shapes of a pair (weights are per model, not per shape).
#[derive(Debug, Clone)]
pub struct DiffusionNet {
    first_linear: Linear,
    blocks: Vec<Block>,
    last_linear: Linear,
    cfg: DiffusionNetConfig,
}

impl DiffusionNet {
    /// Builds the module from `vb`: a checkpoint (names and shapes must match) or a `VarMap`
    /// (fresh parameters with PyTorch's default init, diffusion times 0).
    pub fn new(vb: VarBuilder, cfg: &DiffusionNetConfig) -> candle_core::Result<Self> {
        let blocks = (0..cfg.n_blocks)
            .map(|b| Block::new(vb.pp("blocks").pp(b), cfg))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self {
            first_linear: torch_linear(vb.pp("first_linear"), cfg.in_channels, cfg.width, true)?,
            blocks,
            last_linear: torch_linear(vb.pp("last_linear"), cfg.width, cfg.out_channels, true)?,
            cfg: cfg.clone(),
        })
    }

    /// Loads a converted reference checkpoint (`pdcmatch_<name>.safetensors`) or a model or
    /// checkpoint written by `pdcmatch train`, taking `in_channels` from `first_linear.weight`
    /// and the rest from [`DiffusionNetConfig::pdcmatch`]. The file must hold exactly the
    /// expected 40 keys with the expected shapes (a training checkpoint: under `param.`, the
    /// optimizer state beside them is ignored).
    pub fn load_safetensors(path: &Path, device: &Device) -> Result<Self, FeatureError> {
        let tensors =
            candle_core::safetensors::load(path, device).map_err(|e| FeatureError::Weights {
                path: path.display().to_string(),
                message: e.to_string(),
            })?;
        Self::from_checkpoint_tensors(tensors, &path.display().to_string(), device)
    }

    /// [`Self::load_safetensors`] from the bytes of a safetensors file (the embedded model);
    /// `origin` names it in errors.
    pub fn from_safetensors_bytes(
        bytes: &[u8],
        origin: &str,
        device: &Device,
    ) -> Result<Self, FeatureError> {
        let tensors = candle_core::safetensors::load_buffer(bytes, device).map_err(|e| {
            FeatureError::Weights {
                path: origin.to_string(),
                message: e.to_string(),
            }
        })?;
        Self::from_checkpoint_tensors(tensors, origin, device)
    }

    fn from_checkpoint_tensors(
        tensors: HashMap<String, Tensor>,
        origin: &str,
        device: &Device,
    ) -> Result<Self, FeatureError> {
        let err = |message: String| FeatureError::Weights {
            path: origin.to_string(),
            message,
        };
        // A training checkpoint (`pdcmatch train`'s checkpoint.safetensors) keeps the
        // parameters under `param.` beside the optimizer state: take those, so that a run's
        // state can be evaluated without exporting it first.
        let tensors = if !tensors.contains_key("first_linear.weight")
            && tensors.contains_key("param.first_linear.weight")
        {
            tensors
                .into_iter()
                .filter_map(|(k, v)| k.strip_prefix("param.").map(|name| (name.to_string(), v)))
                .collect()
        } else {
            tensors
        };
        let in_channels = match tensors.get("first_linear.weight").map(|t| t.dims2()) {
            Some(Ok((_, c))) => c,
            Some(Err(e)) => return Err(err(format!("first_linear.weight: {e}"))),
            None => return Err(err("missing key first_linear.weight".into())),
        };
        let cfg = DiffusionNetConfig::pdcmatch(in_channels);
        Self::from_tensors(tensors, &cfg, device).map_err(|e| match e {
            FeatureError::Weights { message, .. } => err(message),
            other => other,
        })
    }

    /// From a name -> tensor map, checking the key set and shapes exactly (a clean error
    /// naming the first missing, unexpected or mis-shaped key) and converting to f32.
    pub fn from_tensors(
        tensors: HashMap<String, Tensor>,
        cfg: &DiffusionNetConfig,
        device: &Device,
    ) -> Result<Self, FeatureError> {
        let err = |message: String| FeatureError::Weights {
            path: "<tensors>".into(),
            message,
        };
        let expected: BTreeMap<String, Vec<usize>> = cfg.parameter_shapes().into_iter().collect();
        for (name, shape) in &expected {
            match tensors.get(name) {
                None => return Err(err(format!("missing key {name}"))),
                Some(t) if t.dims() != shape.as_slice() => {
                    return Err(err(format!(
                        "{name}: shape {:?}, expected {shape:?}",
                        t.dims()
                    )));
                }
                Some(_) => {}
            }
        }
        let mut extra: Vec<&String> = tensors
            .keys()
            .filter(|k| !expected.contains_key(*k))
            .collect();
        extra.sort();
        if let Some(k) = extra.first() {
            return Err(err(format!("unexpected key {k} ({} extra)", extra.len())));
        }
        let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
        Ok(Self::new(vb, cfg)?)
    }

    pub fn config(&self) -> &DiffusionNetConfig {
        &self.cfg
    }

    /// `[C]` per block, as stored (before the clamp).
    pub fn diffusion_times(&self) -> Vec<&Tensor> {
        self.blocks
            .iter()
            .map(|b| &b.diffusion.diffusion_time)
            .collect()
    }

    /// Per-vertex features `[n, out_channels]` of one shape. `train` enables dropout, with
    /// fresh random masks on every call; [`DiffusionNet::forward_dropout`] takes a seed instead.
    pub fn forward(&self, inputs: &ShapeInputs, train: bool) -> Result<Tensor, FeatureError> {
        Ok(self.run(&inputs.features, inputs, Self::mode(train), None)?)
    }

    /// [`DiffusionNet::forward`] with explicit dropout: with [`Dropout::Seeded`] the masks are
    /// a function of the seed only (same seed, same masks, on any thread count), so a training
    /// step is reproducible; the trainer derives the seed from the run seed and the step.
    pub fn forward_dropout(
        &self,
        inputs: &ShapeInputs,
        dropout: Dropout,
    ) -> Result<Tensor, FeatureError> {
        Ok(self.run(&inputs.features, inputs, Self::dropout_mode(dropout), None)?)
    }

    /// [`DiffusionNet::forward`] on explicit input features `x [n, in_channels]` (e.g. rotated
    /// xyz for augmentation), with the operators of `inputs`.
    pub fn forward_features(
        &self,
        x: &Tensor,
        inputs: &ShapeInputs,
        train: bool,
    ) -> Result<Tensor, FeatureError> {
        Ok(self.run(x, inputs, Self::mode(train), None)?)
    }

    /// [`DiffusionNet::forward_features`] with explicit dropout (see
    /// [`DiffusionNet::forward_dropout`]).
    pub fn forward_features_dropout(
        &self,
        x: &Tensor,
        inputs: &ShapeInputs,
        dropout: Dropout,
    ) -> Result<Tensor, FeatureError> {
        Ok(self.run(x, inputs, Self::dropout_mode(dropout), None)?)
    }

    /// Forward that also returns the per-layer tensors compared against the reference.
    pub fn forward_with_intermediates(
        &self,
        inputs: &ShapeInputs,
        train: bool,
    ) -> Result<(Tensor, Intermediates), FeatureError> {
        let mut rec = None;
        let out = self.run(&inputs.features, inputs, Self::mode(train), Some(&mut rec))?;
        rec.map(|r| (out, r))
            .ok_or_else(|| FeatureError::InvalidInput("network has no blocks to record".into()))
    }

    fn mode(train: bool) -> Mode {
        Self::dropout_mode(if train {
            Dropout::Unseeded
        } else {
            Dropout::Off
        })
    }

    fn dropout_mode(dropout: Dropout) -> Mode {
        match dropout {
            Dropout::Off => Mode::Eval,
            Dropout::Unseeded => Mode::Train(random_seed()),
            Dropout::Seeded(seed) => Mode::Train(seed),
        }
    }

    fn run(
        &self,
        x: &Tensor,
        inp: &ShapeInputs,
        mode: Mode,
        record: Option<&mut Option<Intermediates>>,
    ) -> candle_core::Result<Tensor> {
        let (n, c_in) = x.dims2()?;
        if c_in != self.cfg.in_channels || n != inp.n_vertices() {
            candle_core::bail!(
                "DiffusionNet: input [{n}, {c_in}], expected [{}, {}]",
                inp.n_vertices(),
                self.cfg.in_channels
            );
        }
        if inp.k_eig() != self.cfg.k_eig {
            candle_core::bail!(
                "DiffusionNet: inputs have {} eigenpairs, the model uses {}",
                inp.k_eig(),
                self.cfg.k_eig
            );
        }
        if !(0.0..1.0).contains(&self.cfg.dropout) {
            candle_core::bail!("DiffusionNet: dropout {} not in [0, 1)", self.cfg.dropout);
        }
        let consts = BlockConsts {
            evecs: inp.evecs.contiguous()?,
            evecs_t_mass: inp.evecs_t_mass.contiguous()?,
            evals: inp.evals.contiguous()?,
            grad_x: inp.grad_x.clone(),
            grad_y: inp.grad_y.clone(),
        };
        let layout = PackedLayout::new(self.cfg.width, &self.cfg.mlp_dims());
        let mut x = apply_linear(&self.first_linear, x)?; // [n, C]
        let first = x.clone();
        let mut block_out = Vec::with_capacity(self.blocks.len());
        let mut trace0 = None;
        for (b, block) in self.blocks.iter().enumerate() {
            let rec = record.is_some() && b == 0;
            let (out, trace) = block.forward(&x, &consts, &layout, (mode, b), rec)?;
            if trace.is_some() {
                trace0 = trace;
            }
            if record.is_some() {
                block_out.push(out.clone());
            }
            x = out;
        }
        if let (Some(slot), Some((d, gx, gy, g))) = (record, trace0) {
            *slot = Some(Intermediates {
                first_linear_out: first,
                block0_diffused: d,
                block0_grad_x_diffused: gx,
                block0_grad_y_diffused: gy,
                block0_gradient_features: g,
                block_out,
            });
        }
        apply_linear(&self.last_linear, &x) // [n, out_channels]
    }
}

/// A `Linear` through the fused [`linear`] op.
fn apply_linear(l: &Linear, x: &Tensor) -> candle_core::Result<Tensor> {
    match l.bias() {
        Some(b) => linear(x, l.weight(), b),
        None => candle_core::bail!("DiffusionNet: linear layer without bias"),
    }
}
