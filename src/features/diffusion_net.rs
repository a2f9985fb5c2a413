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

use candle_core::{CpuStorage, CustomOp1, DType, Device, Layout, Shape, Tensor};
use candle_nn::{Init, Linear, Module, VarBuilder};
use rayon::prelude::*;

use super::FeatureError;
use super::dropout::Dropout;
use super::inputs::ShapeInputs;

/// The reference clamps diffusion times from below at this value before every forward.
pub const MIN_DIFFUSION_TIME: f64 = 1e-8;

/// Spectral coefficients smaller than this are flushed to zero (see `LearnedTimeDiffusion`).
const SUBNORMAL_GUARD: f64 = 1e-30;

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

/// Spectral diffusion with one learned time per channel.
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

    /// `x [n, C]` -> `evecs (exp(-evals t) * (evecs^T M x))`, `[n, C]`.
    ///
    /// The reference clamps `t` to `>= 1e-8` in place, outside autograd, and then
    /// differentiates at the clamped value. Here the clamp is a straight-through estimator:
    /// the forward uses `max(t, 1e-8)` and the gradient reaches `t` unchanged (identity), which
    /// is the reference's gradient. Unlike the reference the parameter itself is not
    /// overwritten; a trainer that wants that can clamp its `Var` after each step.
    fn forward(&self, x: &Tensor, inp: &ShapeInputs) -> candle_core::Result<Tensor> {
        let t = &self.diffusion_time;
        let t = (t + (t.maximum(MIN_DIFFUSION_TIME)? - t)?.detach())?;
        // [k, C] decay factors exp(-lambda_k t_c).
        let decay = inp
            .evals
            .unsqueeze(1)?
            .broadcast_mul(&t.unsqueeze(0)?)?
            .neg()?
            .exp()?;
        let spec = inp.evecs_t_mass.matmul(x)?; // [k, C]
        let damped = (spec * decay)?;
        // Long times on high modes underflow into subnormal floats, which make the next GEMM
        // (and the block's later ones) several times slower on x86. Zero every coefficient
        // below 1e-30 in magnitude (its contribution to x_d is below 1e-29, far under f32
        // rounding); the mask is a constant, so the kept entries keep their exact gradient.
        let keep = damped
            .abs()?
            .ge(SUBNORMAL_GUARD)?
            .to_dtype(damped.dtype())?;
        inp.evecs.matmul(&(damped * keep)?) // [n, C]
    }
}

/// `tanh` as a custom op. candle's CPU tanh is a single-threaded scalar `f32::tanh` loop
/// (~30 ns per element here, 19 ms per block at n = 5000, C = 128: the largest single cost of
/// the forward). This evaluates `sign(x) (1 - e) / (1 + e)` with `e = exp(-2|x|)`, which never
/// overflows and is within 2 ulp of `tanh` (abs error <= 1.2e-7 in f32), in parallel chunks.
/// Backward: `dy (1 - y^2)`, in differentiable candle ops.
struct Tanh;

const TANH_CHUNK: usize = 1 << 14;

fn tanh_slice<T: Copy + Send + Sync>(x: &[T], f: impl Fn(T) -> T + Sync) -> Vec<T> {
    let mut out = x.to_vec();
    out.par_chunks_mut(TANH_CHUNK)
        .for_each(|c| c.iter_mut().for_each(|v| *v = f(*v)));
    out
}

impl CustomOp1 for Tanh {
    fn name(&self) -> &'static str {
        "tanh-exp"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("tanh: input must be contiguous");
        };
        let shape = layout.shape().clone();
        match storage {
            CpuStorage::F32(d) => Ok((
                CpuStorage::F32(tanh_slice(&d[start..end], |x: f32| {
                    let e = (-2.0 * x.abs()).exp();
                    ((1.0 - e) / (1.0 + e)).copysign(x)
                })),
                shape,
            )),
            // f64 (gradient checks) keeps the exact libm tanh.
            CpuStorage::F64(d) => Ok((
                CpuStorage::F64(tanh_slice(&d[start..end], f64::tanh)),
                shape,
            )),
            _ => candle_core::bail!("tanh: only f32 and f64 are supported"),
        }
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad_res.mul(&res.sqr()?.affine(-1.0, 1.0)?)?))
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

    /// `gx, gy [n, C]` -> `[n, C]`.
    fn forward(&self, gx: &Tensor, gy: &Tensor) -> candle_core::Result<Tensor> {
        let p = self.a_re.forward(gx)?;
        let q = self.a_im.forward(gy)?;
        let re = (&p - &q)?;
        let im = (p + q)?;
        ((gx * re)? + (gy * im)?)?.contiguous()?.apply_op1(Tanh)
    }
}

/// Linear layers with ReLU and (train-mode) dropout between them, none after the last.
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

    /// `layer_id` tells this MLP's dropout masks apart from other blocks'.
    fn forward(&self, x: &Tensor, dropout: Dropout, layer_id: u64) -> candle_core::Result<Tensor> {
        let mut x = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            // The reference puts Dropout before every Linear but the first, after the ReLU.
            if i > 0 {
                x = dropout.apply(&x, self.dropout, layer_id * 16 + i as u64)?;
            }
            x = layer.forward(&x)?;
            if i + 1 < self.layers.len() {
                x = x.relu()?;
            }
        }
        Ok(x)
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

/// Block-0 tensors, collected while running.
type BlockTrace = (Tensor, Tensor, Tensor, Tensor);

impl Block {
    fn new(vb: VarBuilder, cfg: &DiffusionNetConfig) -> candle_core::Result<Self> {
        Ok(Self {
            diffusion: LearnedTimeDiffusion::new(vb.pp("diffusion"), cfg.width)?,
            gradient_features: GradientFeatures::new(vb.pp("gradient_features"), cfg.width)?,
            mlp: MiniMlp::new(vb.pp("mlp"), &cfg.mlp_dims(), cfg.dropout)?,
        })
    }

    /// `x_in [n, C]` -> `[n, C]`, plus (diffused, gX, gY, gradient features).
    fn forward(
        &self,
        x_in: &Tensor,
        inp: &ShapeInputs,
        dropout: Dropout,
        block_id: u64,
    ) -> candle_core::Result<(Tensor, BlockTrace)> {
        let x_d = self.diffusion.forward(x_in, inp)?;
        let gx = inp.grad_x.matmul(&x_d)?;
        let gy = inp.grad_y.matmul(&x_d)?;
        let g = self.gradient_features.forward(&gx, &gy)?;
        let cat = Tensor::cat(&[x_in, &x_d, &g], 1)?; // [n, 3C]
        let out = (self.mlp.forward(&cat, dropout, block_id)? + x_in)?;
        Ok((out, (x_d, gx, gy, g)))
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

    /// Loads a converted reference checkpoint (`pdcmatch_<name>.safetensors`), taking
    /// `in_channels` from `first_linear.weight` and the rest from [`DiffusionNetConfig::pdcmatch`].
    /// The file must hold exactly the expected 40 keys with the expected shapes.
    pub fn load_safetensors(path: &Path, device: &Device) -> Result<Self, FeatureError> {
        let err = |message: String| FeatureError::Weights {
            path: path.display().to_string(),
            message,
        };
        let tensors =
            candle_core::safetensors::load(path, device).map_err(|e| err(e.to_string()))?;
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

    /// Per-vertex features `[n, out_channels]` of one shape. `train` enables dropout.
    pub fn forward(&self, inputs: &ShapeInputs, train: bool) -> Result<Tensor, FeatureError> {
        Ok(self.run(&inputs.features, inputs, Dropout::from_train(train), None)?)
    }

    /// [`DiffusionNet::forward`] with explicit dropout: [`Dropout::Seeded`] makes a training
    /// forward reproducible (the trainer derives the seed from the run seed and the step).
    pub fn forward_dropout(
        &self,
        inputs: &ShapeInputs,
        dropout: Dropout,
    ) -> Result<Tensor, FeatureError> {
        Ok(self.run(&inputs.features, inputs, dropout, None)?)
    }

    /// [`DiffusionNet::forward`] on explicit input features `x [n, in_channels]` (e.g. rotated
    /// xyz for augmentation), with the operators of `inputs`.
    pub fn forward_features(
        &self,
        x: &Tensor,
        inputs: &ShapeInputs,
        train: bool,
    ) -> Result<Tensor, FeatureError> {
        Ok(self.run(x, inputs, Dropout::from_train(train), None)?)
    }

    /// Forward that also returns the per-layer tensors compared against the reference.
    pub fn forward_with_intermediates(
        &self,
        inputs: &ShapeInputs,
        train: bool,
    ) -> Result<(Tensor, Intermediates), FeatureError> {
        let mut rec = None;
        let out = self.run(
            &inputs.features,
            inputs,
            Dropout::from_train(train),
            Some(&mut rec),
        )?;
        rec.map(|r| (out, r))
            .ok_or_else(|| FeatureError::InvalidInput("network has no blocks to record".into()))
    }

    fn run(
        &self,
        x: &Tensor,
        inp: &ShapeInputs,
        dropout: Dropout,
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
        let mut x = self.first_linear.forward(x)?; // [n, C]
        let first = x.clone();
        let mut block_out = Vec::with_capacity(self.blocks.len());
        let mut trace0 = None;
        for (b, block) in self.blocks.iter().enumerate() {
            let (out, trace) = block.forward(&x, inp, dropout, b as u64)?;
            if trace0.is_none() {
                trace0 = Some(trace);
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
        self.last_linear.forward(&x) // [n, out_channels]
    }
}
