//! One DiffusionNet block (diffusion, gradient features, MLP, residual) as a single candle
//! op with a hand-written backward.
//!
//! Why one op: composed from candle ops, a block is ~40 graph nodes whose elementwise passes
//! are separate allocating loops and whose backward pays a `zeros_like` + `add` per gradient;
//! together with candle's AVX2 GEMM that was ~5x the FLOP-bound time. Here the forward is 9
//! faer GEMMs, two sparse products and three fused row-parallel passes, and the backward
//! reuses the intermediates the forward kept (only when some input tracks a gradient).
//!
//! Arguments: `x [n, C]` and the block's parameters packed into one vector (the op API takes
//! at most three tensors), in [`PackedLayout`] order. The spectral basis and gradient
//! operators are constants held by the op. The gradients it returns are constants, so only
//! first-order autograd goes through a block.

use std::ops::Range;
use std::sync::{Arc, Mutex};

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use faer::reborrow::ReborrowMut;
use rayon::prelude::*;

use super::dtype::for_real_dtype;
use super::kernels::{DropoutMask, Real, col_sums, gemm, gemm_new, par_rows, rm, rm_mut, slice};
use super::linear_op::with_slice;
use super::sparse_op::SparseCsr;

/// The reference clamps diffusion times from below at this value before every forward.
pub const MIN_DIFFUSION_TIME: f64 = 1e-8;

/// Clamp of the diffusion times, applied as a straight-through estimator: the forward uses
/// `max(t, MIN_DIFFUSION_TIME)`, the gradient reaches `t` unchanged.
const MIN_T: f64 = MIN_DIFFUSION_TIME;

/// Spectral coefficients below this are flushed to zero: long times on high modes underflow
/// into subnormals that make every later GEMM several times slower on x86, and a coefficient
/// under 1e-30 contributes below f32 rounding. Flushed entries get no gradient (a constant mask).
const SUBNORMAL_GUARD: f64 = 1e-30;

/// Where each block parameter sits in the packed vector:
/// `[t (C), A_re (C*C), A_im (C*C), W_0, b_0, W_1, b_1, ..]`, weights row-major `[out, in]`.
#[derive(Debug, Clone)]
pub(crate) struct PackedLayout {
    pub c: usize,
    /// MLP sizes `[3C, hidden.., C]`.
    pub dims: Vec<usize>,
    t: Range<usize>,
    a_re: Range<usize>,
    a_im: Range<usize>,
    layers: Vec<(Range<usize>, Range<usize>)>,
    pub len: usize,
}

impl PackedLayout {
    pub fn new(c: usize, dims: &[usize]) -> Self {
        let mut at = 0;
        let mut take = |len: usize| {
            at += len;
            at - len..at
        };
        let (t, a_re, a_im) = (take(c), take(c * c), take(c * c));
        let layers = dims
            .windows(2)
            .map(|w| (take(w[0] * w[1]), take(w[1])))
            .collect();
        Self {
            c,
            dims: dims.to_vec(),
            t,
            a_re,
            a_im,
            layers,
            len: at,
        }
    }
}

/// Per-shape constants, contiguous, in the network's dtype.
#[derive(Debug, Clone)]
pub(crate) struct BlockConsts {
    /// `[n, k]`, `[k, n]`, `[k]`
    pub evecs: Tensor,
    pub evecs_t_mass: Tensor,
    pub evals: Tensor,
    pub grad_x: SparseCsr,
    pub grad_y: SparseCsr,
}

/// Forward intermediates the backward needs (and `forward_with_intermediates` reports).
pub(crate) struct Saved<T> {
    /// Damped, flushed spectral coefficients `[k, C]`.
    sd: Vec<T>,
    /// `exp(-evals max(t, 1e-8))`, `[k, C]`.
    decay: Vec<T>,
    pub xd: Vec<T>,
    pub gx: Vec<T>,
    pub gy: Vec<T>,
    p: Vec<T>,
    q: Vec<T>,
    pub g: Vec<T>,
    /// Outputs of the hidden MLP layers (after ReLU and dropout).
    hidden: Vec<Vec<T>>,
}

pub(crate) enum AnySaved {
    F32(Saved<f32>),
    F64(Saved<f64>),
}

pub(crate) type SavedSlot = Arc<Mutex<Option<AnySaved>>>;

pub(crate) struct BlockOp {
    pub consts: BlockConsts,
    pub layout: PackedLayout,
    /// One per hidden layer (`None`: eval mode or p = 0).
    pub dropout: Vec<Option<DropoutMask>>,
    /// Keep intermediates (for a backward or a recording caller).
    pub saved: Option<SavedSlot>,
}

impl From<Saved<f32>> for AnySaved {
    fn from(s: Saved<f32>) -> Self {
        AnySaved::F32(s)
    }
}

impl From<Saved<f64>> for AnySaved {
    fn from(s: Saved<f64>) -> Self {
        AnySaved::F64(s)
    }
}

/// Scale of hidden layer `l`'s mask: the value a kept unit is multiplied by.
fn scale_of(m: &Option<DropoutMask>) -> f64 {
    m.map_or(1.0, |m| m.scale)
}

impl BlockOp {
    fn fwd<T: Real>(
        &self,
        x: &[T],
        prm: &[T],
        n: usize,
    ) -> candle_core::Result<(Vec<T>, Saved<T>)> {
        let (c, lay) = (self.layout.c, &self.layout);
        let k = self.consts.evals.dims1()?;
        with_slice!(self.consts.evecs, T, |e| with_slice!(
            self.consts.evecs_t_mass,
            T,
            |etm| with_slice!(self.consts.evals, T, |evals| {
                if e.len() != n * k || etm.len() != k * n {
                    candle_core::bail!("block: basis is not [{n}, {k}]");
                }
                let t = &prm[lay.t.clone()];
                // Spectral diffusion: sd = exp(-evals t) * (evecs^T M x), flushed.
                let mut sd = gemm_new(rm(etm, k, n), rm(x, n, c));
                let (guard, min_t) = (T::from_f64(SUBNORMAL_GUARD), T::from_f64(MIN_T));
                let mut decay = vec![T::zero(); k * c];
                for (j, (row, dr)) in sd.chunks_mut(c).zip(decay.chunks_mut(c)).enumerate() {
                    for ((v, dv), &tc) in row.iter_mut().zip(dr).zip(t) {
                        let tc = if tc < min_t { min_t } else { tc };
                        *dv = Real::exp(T::zero() - evals[j] * tc);
                        let d = *v * *dv;
                        *v = if d >= guard || d <= T::zero() - guard {
                            d
                        } else {
                            T::zero()
                        };
                    }
                }
                let xd = gemm_new(rm(e, n, k), rm(&sd, k, c));
                Ok(self.fwd_rest(x, prm, n, (sd, decay), xd))
            })
        ))
    }

    /// Gradient features, MLP and residual, from the diffused features.
    fn fwd_rest<T: Real>(
        &self,
        x: &[T],
        prm: &[T],
        n: usize,
        (sd, decay): (Vec<T>, Vec<T>),
        xd: Vec<T>,
    ) -> (Vec<T>, Saved<T>) {
        let (c, lay) = (self.layout.c, &self.layout);
        let mut gx = vec![T::zero(); n * c];
        let mut gy = vec![T::zero(); n * c];
        T::sparse_mul_acc(&self.consts.grad_x, &xd, c, &mut gx);
        T::sparse_mul_acc(&self.consts.grad_y, &xd, c, &mut gy);
        let p = gemm_new(rm(&gx, n, c), rm(&prm[lay.a_re.clone()], c, c).transpose());
        let q = gemm_new(rm(&gy, n, c), rm(&prm[lay.a_im.clone()], c, c).transpose());
        // ULRSSM form: tanh(gX (P - Q) + gY (P + Q)), P = A_re gX, Q = A_im gY.
        let mut g = vec![T::zero(); n * c];
        par_rows(&mut g, c, |r0, rows| {
            let o = r0 * c;
            for (i, v) in rows.iter_mut().enumerate() {
                let (a, b, pp, qq) = (gx[o + i], gy[o + i], p[o + i], q[o + i]);
                *v = Real::tanh(a * (pp - qq) + b * (pp + qq));
            }
        });
        let n_layers = lay.dims.len() - 1;
        let mut hidden: Vec<Vec<T>> = Vec::with_capacity(n_layers.saturating_sub(1));
        let mut out = Vec::new();
        for (l, (wr, br)) in lay.layers.iter().enumerate() {
            let (din, dout) = (lay.dims[l], lay.dims[l + 1]);
            let w = rm(&prm[wr.clone()], dout, din);
            let b = &prm[br.clone()];
            let mut h = vec![T::zero(); n * dout];
            if l == 0 {
                // [x | xd | g] W^T as three products: no [n, 3C] concatenation.
                gemm(
                    rm_mut(&mut h, n, dout),
                    false,
                    rm(x, n, c),
                    w.subcols(0, c).transpose(),
                );
                gemm(
                    rm_mut(&mut h, n, dout),
                    true,
                    rm(&xd, n, c),
                    w.subcols(c, c).transpose(),
                );
                gemm(
                    rm_mut(&mut h, n, dout),
                    true,
                    rm(&g, n, c),
                    w.subcols(2 * c, c).transpose(),
                );
            } else {
                let a = hidden.last().map_or(&[][..], |v| v.as_slice());
                gemm(rm_mut(&mut h, n, dout), false, rm(a, n, din), w.transpose());
            }
            if l + 1 < n_layers {
                let mask = self.dropout.get(l).copied().flatten();
                par_rows(&mut h, dout, |r0, rows| {
                    for (i, row) in rows.chunks_mut(dout).enumerate() {
                        let rk = mask.map(|m| (m, m.row_key(r0 + i), T::from_f64(m.scale)));
                        for (col, (v, &bb)) in row.iter_mut().zip(b).enumerate() {
                            let s = *v + bb;
                            let s = if s > T::zero() { s } else { T::zero() };
                            *v = match rk {
                                Some((m, key, scale)) if m.keep(key, col) => s * scale,
                                Some(_) => T::zero(),
                                None => s,
                            };
                        }
                    }
                });
                hidden.push(h);
            } else {
                par_rows(&mut h, dout, |r0, rows| {
                    let xs = &x[r0 * c..];
                    for (row, xr) in rows.chunks_mut(dout).zip(xs.chunks(c)) {
                        for ((v, &bb), &xx) in row.iter_mut().zip(b).zip(xr) {
                            *v += bb + xx;
                        }
                    }
                });
                out = h;
            }
        }
        let saved = Saved {
            sd,
            decay,
            xd,
            gx,
            gy,
            p,
            q,
            g,
            hidden,
        };
        (out, saved)
    }

    /// `(dL/dx, dL/dparams)` from `dL/dout`.
    fn bwd<T: Real>(
        &self,
        s: &Saved<T>,
        x: &[T],
        prm: &[T],
        dout: &[T],
        n: usize,
    ) -> candle_core::Result<(Vec<T>, Vec<T>)> {
        let (c, lay) = (self.layout.c, &self.layout);
        let k = self.consts.evals.dims1()?;
        let mut dprm = vec![T::zero(); lay.len];
        let mut dx = dout.to_vec(); // residual
        let n_layers = lay.dims.len() - 1;
        // MLP, last layer first. `da` is dL/d(pre-activation) of layer l.
        let mut da = dout.to_vec();
        let (mut dxd, mut dg) = (Vec::new(), Vec::new());
        for l in (0..n_layers).rev() {
            let (din, dout_l) = (lay.dims[l], lay.dims[l + 1]);
            let (wr, br) = &lay.layers[l];
            dprm[br.clone()].copy_from_slice(&col_sums(&da, dout_l));
            let w = rm(&prm[wr.clone()], dout_l, din);
            let dpre = rm(&da, n, dout_l);
            if l > 0 {
                let a = &s.hidden[l - 1];
                gemm(
                    rm_mut(&mut dprm[wr.clone()], dout_l, din),
                    false,
                    dpre.transpose(),
                    rm(a, n, din),
                );
                let mut da_prev = gemm_new(dpre, w);
                let scale = T::from_f64(scale_of(&self.dropout.get(l - 1).copied().flatten()));
                // Through dropout and ReLU: h = relu(pre) m, so dh/dpre is `scale` where h > 0.
                da_prev
                    .par_iter_mut()
                    .zip(a.par_iter())
                    .for_each(|(d, &h)| {
                        *d = if h > T::zero() { *d * scale } else { T::zero() };
                    });
                da = da_prev;
            } else {
                let mut dw = rm_mut(&mut dprm[wr.clone()], dout_l, din);
                gemm(
                    dw.rb_mut().subcols_mut(0, c),
                    false,
                    dpre.transpose(),
                    rm(x, n, c),
                );
                gemm(
                    dw.rb_mut().subcols_mut(c, c),
                    false,
                    dpre.transpose(),
                    rm(&s.xd, n, c),
                );
                gemm(
                    dw.rb_mut().subcols_mut(2 * c, c),
                    false,
                    dpre.transpose(),
                    rm(&s.g, n, c),
                );
                gemm(rm_mut(&mut dx, n, c), true, dpre, w.subcols(0, c));
                dxd = gemm_new(dpre, w.subcols(c, c));
                dg = gemm_new(dpre, w.subcols(2 * c, c));
            }
        }
        // Gradient features: z = gx (p - q) + gy (p + q), g = tanh z.
        let mut dgx = vec![T::zero(); n * c];
        let mut dgy = vec![T::zero(); n * c];
        let mut dp = vec![T::zero(); n * c];
        let mut dq = vec![T::zero(); n * c];
        let chunk = 64 * c;
        dgx.par_chunks_mut(chunk)
            .zip(dgy.par_chunks_mut(chunk))
            .zip(dp.par_chunks_mut(chunk).zip(dq.par_chunks_mut(chunk)))
            .enumerate()
            .for_each(|(ci, ((dgx, dgy), (dp, dq)))| {
                let o = ci * chunk;
                for i in 0..dgx.len() {
                    let j = o + i;
                    let gv = s.g[j];
                    let dz = dg[j] * (T::one() - gv * gv);
                    let (a, b, pp, qq) = (s.gx[j], s.gy[j], s.p[j], s.q[j]);
                    dgx[i] = dz * (pp - qq);
                    dgy[i] = dz * (pp + qq);
                    dp[i] = dz * (a + b);
                    dq[i] = dz * (b - a);
                }
            });
        let (are, aim) = (
            rm(&prm[lay.a_re.clone()], c, c),
            rm(&prm[lay.a_im.clone()], c, c),
        );
        gemm(
            rm_mut(&mut dprm[lay.a_re.clone()], c, c),
            false,
            rm(&dp, n, c).transpose(),
            rm(&s.gx, n, c),
        );
        gemm(
            rm_mut(&mut dprm[lay.a_im.clone()], c, c),
            false,
            rm(&dq, n, c).transpose(),
            rm(&s.gy, n, c),
        );
        gemm(rm_mut(&mut dgx, n, c), true, rm(&dp, n, c), are);
        gemm(rm_mut(&mut dgy, n, c), true, rm(&dq, n, c), aim);
        T::sparse_mul_acc(&self.consts.grad_x.t(), &dgx, c, &mut dxd);
        T::sparse_mul_acc(&self.consts.grad_y.t(), &dgy, c, &mut dxd);
        // Diffusion: xd = E sd, sd = S exp(-evals t) (kept entries), S = (E^T M) x.
        with_slice!(self.consts.evecs, T, |e| with_slice!(
            self.consts.evecs_t_mass,
            T,
            |etm| with_slice!(self.consts.evals, T, |evals| {
                let mut ds = gemm_new(rm(e, n, k).transpose(), rm(&dxd, n, c));
                let mut dt = vec![0f64; c];
                let rows = ds.chunks_mut(c).zip(s.sd.chunks(c)).zip(s.decay.chunks(c));
                for (j, ((row, sdr), dr)) in rows.enumerate() {
                    let lam = evals[j].to_f64();
                    for ch in 0..c {
                        // d sd / d t = -lambda sd; the flushed entries are a constant 0.
                        dt[ch] -= lam * row[ch].to_f64() * sdr[ch].to_f64();
                        row[ch] = if sdr[ch] != T::zero() {
                            row[ch] * dr[ch]
                        } else {
                            T::zero()
                        };
                    }
                }
                for (d, v) in dprm[lay.t.clone()].iter_mut().zip(dt) {
                    *d = T::from_f64(v);
                }
                gemm(
                    rm_mut(&mut dx, n, c),
                    true,
                    rm(etm, k, n).transpose(),
                    rm(&ds, k, c),
                );
                candle_core::Result::Ok(())
            })
        ))?;
        Ok((dx, dprm))
    }
}

impl CustomOp2 for BlockOp {
    fn name(&self) -> &'static str {
        "diffusion-net-block"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (n, c) = l1.shape().dims2()?;
        if c != self.layout.c || l2.shape().elem_count() != self.layout.len {
            candle_core::bail!(
                "block: x {:?} and {} packed parameters, expected width {} and {}",
                l1.shape(),
                l2.shape().elem_count(),
                self.layout.c,
                self.layout.len
            );
        }
        for (name, g) in [
            ("grad_x", &self.consts.grad_x),
            ("grad_y", &self.consts.grad_y),
        ] {
            if g.shape() != (n, n) {
                candle_core::bail!("block: {name} is {:?} for {n} vertices", g.shape());
            }
        }
        macro_rules! go {
            ($ty:ty) => {{
                let x = slice::<$ty>(s1, l1, "block x")?;
                let prm = slice::<$ty>(s2, l2, "block params")?;
                let (out, saved) = self.fwd::<$ty>(x, prm, n)?;
                if let Some(slot) = &self.saved {
                    *slot
                        .lock()
                        .map_err(|_| candle_core::Error::Msg("block: poisoned".into()))? =
                        Some(AnySaved::from(saved));
                }
                Ok((<$ty>::to_cpu_storage_owned(out), Shape::from((n, c))))
            }};
        }
        use candle_core::WithDType;
        for_real_dtype!(s1.dtype(), "block", |T| go!(T))
    }

    fn bwd(
        &self,
        x: &Tensor,
        prm: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, c) = x.dims2()?;
        let dev = x.device();
        let Some(slot) = &self.saved else {
            candle_core::bail!("block: backward without saved intermediates");
        };
        let guard = slot
            .lock()
            .map_err(|_| candle_core::Error::Msg("block: poisoned".into()))?;
        let (dx, dprm) = match (&*guard, x.dtype()) {
            (Some(AnySaved::F32(s)), DType::F32) => {
                let (dx, dp) = with_slice!(grad, f32, |g| with_slice!(x, f32, |xs| with_slice!(
                    prm,
                    f32,
                    |ps| self.bwd::<f32>(s, xs, ps, g, n)
                )))?;
                (
                    Tensor::from_vec(dx, (n, c), dev)?,
                    Tensor::from_vec(dp, prm.shape(), dev)?,
                )
            }
            (Some(AnySaved::F64(s)), DType::F64) => {
                let (dx, dp) = with_slice!(grad, f64, |g| with_slice!(x, f64, |xs| with_slice!(
                    prm,
                    f64,
                    |ps| self.bwd::<f64>(s, xs, ps, g, n)
                )))?;
                (
                    Tensor::from_vec(dx, (n, c), dev)?,
                    Tensor::from_vec(dp, prm.shape(), dev)?,
                )
            }
            _ => candle_core::bail!("block: backward without matching saved intermediates"),
        };
        Ok((x.track_op().then_some(dx), prm.track_op().then_some(dprm)))
    }
}
