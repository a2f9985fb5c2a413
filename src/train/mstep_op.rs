//! The PDC EM's M-step (SPEC section 6) as one differentiable candle op:
//! `W = (U^T P U + lambda s2 K)^{-1} U^T P (Y - X)` from the posteriors `p: [m]`, the
//! residual `Y - X: [m, d]` and the variance `s2`, with the basis `U: [m, k]` and the
//! eigenvalues `K` constant.
//!
//! Composed from candle ops, each pass's backward costs two `m k^2` GEMMs (both sides of the
//! Gram's matmul, one of them for the constant `U`) on top of the forward's one. But the
//! Gram's cotangent has rank `d = 3`: with `L = A^{-1} dW` (A symmetric), `dA = -L W^T`, so
//! `dp_i = u_i^T dA u_i + u_i^T L (y - x)_i = sum_c (U L)_ic ((Y - X) - U W)_ic`.
//! The backward is therefore `O(m k d)` plus two triangular solves, and the forward
//! computes only the Gram's lower triangle (all the Cholesky reads).
//!
//! The rest: `d(Y - X)_i = p_i (U L)_i` and `ds2 = -lambda sum_j K_j <L_j, W_j>`.

use std::sync::{Arc, Mutex};

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, CustomOp3, DType, Layout, Shape, Tensor};
use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self as tri, BlockStructure};
use faer::{Accum, Mat, MatRef, Par};

use super::solve_op::{factor_in_place, from_mat, scratch, solve_with, tensor_from_mat};
use crate::features::kernels::par;
use crate::pdc::gram::scale_col;

/// The constant part of every M-step of one EM: `u: [m, k]` and `evals: [k]`.
#[derive(Debug)]
pub struct EmBasis {
    u: Mat<f64>,
    evals: Vec<f64>,
    /// `[m, k]` scratch for `p .* U`, reused by every pass: a fresh 3 MB buffer per pass
    /// costs more in page faults than the Gram's arithmetic.
    scaled: Mutex<Mat<f64>>,
}

impl EmBasis {
    /// `u: [m, k]` (any float dtype, read once into f64), `evals: [k]`.
    pub fn new(u: &Tensor, evals: &[f64]) -> candle_core::Result<Arc<Self>> {
        let (m, k) = u.dims2()?;
        if evals.len() != k {
            candle_core::bail!("EM basis: u is [{m}, {k}] but {} eigenvalues", evals.len());
        }
        let rows = u.to_dtype(DType::F64)?.to_vec2::<f64>()?;
        Ok(Arc::new(Self {
            u: Mat::from_fn(m, k, |i, j| rows[i][j]),
            evals: evals.to_vec(),
            scaled: Mutex::new(Mat::zeros(m, k)),
        }))
    }

    pub fn m(&self) -> usize {
        self.u.nrows()
    }

    pub fn k(&self) -> usize {
        self.u.ncols()
    }
}

/// `W: [k, d]` of one M-step for `p: [m]` (the clamped posteriors), `y_minus_x: [m, d]` and
/// the scalar `s2` (shape `[]`), all one float dtype; differentiable in all three.
/// Errors on mismatched shapes or when the system is not positive definite.
pub fn em_m_step(
    basis: &Arc<EmBasis>,
    lambda: f64,
    p: &Tensor,
    y_minus_x: &Tensor,
    s2: &Tensor,
) -> candle_core::Result<Tensor> {
    p.contiguous()?.apply_op3(
        &y_minus_x.contiguous()?,
        &s2.contiguous()?,
        MStep {
            basis: Arc::clone(basis),
            lambda,
            factor: Mutex::new(None),
        },
    )
}

/// `U w: [m, d]` for `w: [k, d]`, differentiable in `w` only (`dw = U^T dy`): candle's matmul
/// would also form the constant basis's `[m, k]` cotangent every pass.
pub fn basis_apply(basis: &Arc<EmBasis>, w: &Tensor) -> candle_core::Result<Tensor> {
    w.contiguous()?.apply_op1(BasisApply {
        basis: Arc::clone(basis),
    })
}

struct BasisApply {
    basis: Arc<EmBasis>,
}

impl CustomOp1 for BasisApply {
    fn name(&self) -> &'static str {
        "em-basis-apply"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (k, d) = l.shape().dims2()?;
        if k != self.basis.k() {
            candle_core::bail!(
                "EM basis apply: basis has {} columns, w is {:?}",
                self.basis.k(),
                l.shape()
            );
        }
        let w_v = values(s, l)?;
        let w = MatRef::from_row_major_slice(&w_v, k, d);
        let mut out = Mat::<f64>::zeros(self.basis.m(), d);
        matmul(
            out.as_mut(),
            Accum::Replace,
            self.basis.u.as_ref(),
            w,
            1.0,
            par(),
        );
        Ok((from_mat(&out, s.dtype())?, Shape::from(out.shape())))
    }

    fn bwd(&self, w: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let (m, d) = grad.dims2()?;
        let g_v = tensor_values(grad)?;
        let mut dw = Mat::<f64>::zeros(self.basis.k(), d);
        matmul(
            dw.as_mut(),
            Accum::Replace,
            self.basis.u.transpose(),
            MatRef::from_row_major_slice(&g_v, m, d),
            1.0,
            par(),
        );
        Ok(Some(tensor_from_mat(&dw, w)?))
    }
}

struct MStep {
    basis: Arc<EmBasis>,
    lambda: f64,
    /// The forward's Cholesky factor, for the backward's two solves.
    factor: Mutex<Option<Arc<Mat<f64>>>>,
}

/// The inputs as f64: `p: [m]`, `y_minus_x: [m, d]`, `s2`.
struct Inputs {
    p: Vec<f64>,
    yx: Mat<f64>,
    s2: f64,
}

fn values(s: &CpuStorage, l: &Layout) -> candle_core::Result<Vec<f64>> {
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("EM M-step: expected contiguous inputs");
    };
    Ok(match s {
        CpuStorage::F32(d) => d[a..b].iter().map(|&v| f64::from(v)).collect(),
        CpuStorage::F64(d) => d[a..b].to_vec(),
        _ => candle_core::bail!("EM M-step: only f32 and f64 tensors are supported"),
    })
}

fn tensor_values(t: &Tensor) -> candle_core::Result<Vec<f64>> {
    t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()
}

impl MStep {
    fn inputs(
        &self,
        (p, p_shape): (Vec<f64>, &Shape),
        (yx, yx_shape): (Vec<f64>, &Shape),
        (s2, s2_shape): (Vec<f64>, &Shape),
    ) -> candle_core::Result<Inputs> {
        let m = self.basis.m();
        let (rows, d) = yx_shape.dims2()?;
        if p_shape.dims1()? != m || rows != m || s2.len() != 1 || s2_shape.rank() != 0 {
            candle_core::bail!(
                "EM M-step: basis has {m} rows; p {p_shape:?}, Y - X {yx_shape:?}, s2 {s2_shape:?}"
            );
        }
        Ok(Inputs {
            p,
            yx: Mat::from_fn(m, d, |i, c| yx[i * d + c]),
            s2: s2[0],
        })
    }

    /// Cholesky factor of `U^T P U + lambda s2 K` (lower).
    fn factor(&self, x: &Inputs) -> candle_core::Result<Mat<f64>> {
        let u = self.basis.u.as_ref();
        let k = u.ncols();
        let mut scaled = self
            .basis
            .scaled
            .lock()
            .map_err(|_| candle_core::Error::Msg("EM M-step: scratch lock poisoned".into()))?;
        for j in 0..k {
            scale_col(scaled.col_as_slice_mut(j), &x.p, u.col(j));
        }
        // Two row halves on two tasks, summed in a fixed order: faer's own split of this
        // `[k, k]`-from-`[m, k]` product does not speed it up on two threads, and a split
        // that does not depend on the thread count keeps results reproducible across them.
        let half = u.nrows() / 2;
        let lower_gram = |rows: std::ops::Range<usize>| {
            let mut g = Mat::<f64>::zeros(k, k);
            tri::matmul(
                g.as_mut(),
                BlockStructure::TriangularLower,
                Accum::Replace,
                u.subrows(rows.start, rows.len()).transpose(),
                BlockStructure::Rectangular,
                scaled.as_ref().subrows(rows.start, rows.len()),
                BlockStructure::Rectangular,
                1.0,
                Par::Seq,
            );
            g
        };
        let (mut a, rest) = rayon::join(|| lower_gram(0..half), || lower_gram(half..u.nrows()));
        a += &rest;
        for (j, &ev) in self.basis.evals.iter().enumerate() {
            a[(j, j)] += self.lambda * x.s2 * ev;
        }
        let mut mem = scratch(k);
        factor_in_place(&mut a, &mut mem, "the M-step's system")?;
        Ok(a)
    }

    fn cached_factor(&self, x: &Inputs) -> candle_core::Result<Arc<Mat<f64>>> {
        match self.factor.lock().ok().and_then(|s| s.clone()) {
            Some(l) => Ok(l),
            None => Ok(Arc::new(self.factor(x)?)),
        }
    }
}

impl CustomOp3 for MStep {
    fn name(&self) -> &'static str {
        "em-m-step"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = self.inputs(
            (values(s1, l1)?, l1.shape()),
            (values(s2, l2)?, l2.shape()),
            (values(s3, l3)?, l3.shape()),
        )?;
        let l = self.factor(&x)?;
        let u = self.basis.u.as_ref();
        let (m, d) = x.yx.shape();
        let pd = Mat::from_fn(m, d, |i, c| x.p[i] * x.yx[(i, c)]);
        let mut w = Mat::<f64>::zeros(self.basis.k(), d);
        matmul(
            w.as_mut(),
            Accum::Replace,
            u.transpose(),
            pd.as_ref(),
            1.0,
            par(),
        );
        solve_with(&l, &mut w, &mut scratch(self.basis.k()));
        if let Ok(mut slot) = self.factor.lock() {
            *slot = Some(Arc::new(l));
        }
        Ok((from_mat(&w, s1.dtype())?, Shape::from(w.shape())))
    }

    fn bwd(
        &self,
        p: &Tensor,
        y_minus_x: &Tensor,
        s2: &Tensor,
        w: &Tensor,
        grad_w: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let x = self.inputs(
            (tensor_values(p)?, p.shape()),
            (tensor_values(y_minus_x)?, y_minus_x.shape()),
            (tensor_values(s2)?, s2.shape()),
        )?;
        let l = self.cached_factor(&x)?;
        let u = self.basis.u.as_ref();
        let (m, d) = x.yx.shape();
        let k = self.basis.k();
        let (w_v, g_v) = (tensor_values(w)?, tensor_values(grad_w)?);
        let w = Mat::from_fn(k, d, |j, c| w_v[j * d + c]);
        // L = A^{-1} dW: the cotangent of the right-hand side.
        let mut lam = Mat::from_fn(k, d, |j, c| g_v[j * d + c]);
        solve_with(&l, &mut lam, &mut scratch(k));
        let mut z = Mat::<f64>::zeros(m, d); // U L
        matmul(z.as_mut(), Accum::Replace, u, lam.as_ref(), 1.0, par());
        let mut uw = Mat::<f64>::zeros(m, d); // U W
        matmul(uw.as_mut(), Accum::Replace, u, w.as_ref(), 1.0, par());

        let dev = p.device();
        let grad_p: Vec<f64> = (0..m)
            .map(|i| {
                (0..d)
                    .map(|c| z[(i, c)] * (x.yx[(i, c)] - uw[(i, c)]))
                    .sum()
            })
            .collect();
        let grad_yx: Vec<f64> = (0..m)
            .flat_map(|i| {
                let (z, pi) = (&z, x.p[i]);
                (0..d).map(move |c| pi * z[(i, c)])
            })
            .collect();
        let grad_s2: f64 = -self.lambda
            * (0..k)
                .map(|j| self.basis.evals[j] * (0..d).map(|c| lam[(j, c)] * w[(j, c)]).sum::<f64>())
                .sum::<f64>();
        let dtype = p.dtype();
        Ok((
            p.track_op()
                .then(|| Tensor::from_vec(grad_p, m, dev)?.to_dtype(dtype))
                .transpose()?,
            y_minus_x
                .track_op()
                .then(|| Tensor::from_vec(grad_yx, (m, d), dev)?.to_dtype(dtype))
                .transpose()?,
            s2.track_op()
                .then(|| Tensor::new(grad_s2, dev)?.to_dtype(dtype))
                .transpose()?,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::solve_op::spd_solve;
    use crate::train::test_util::{random, rel};
    use candle_core::{Device, Var};

    /// The candle ops the op replaces (the unrolled EM's M-step before it existed).
    fn composed(
        u: &Tensor,
        evals: &Tensor,
        lambda: f64,
        p: &Tensor,
        yx: &Tensor,
        s2: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let k = u.dims2()?.1;
        let pu = u.broadcast_mul(&p.unsqueeze(1)?)?;
        let gram = pu.t()?.matmul(u)?;
        let eye = Tensor::eye(k, DType::F64, u.device())?;
        let reg = eye.broadcast_mul(&evals.broadcast_mul(&(s2 * lambda)?)?.unsqueeze(0)?)?;
        let rhs = pu.t()?.matmul(yx)?;
        spd_solve(&(gram + reg)?.contiguous()?, &rhs.contiguous()?)
    }

    /// Values and the gradients of p, Y - X and s2 equal the composed ops' (f64), for a
    /// weighted sum of W so every column's cotangent differs.
    #[test]
    fn matches_composed_ops_values_and_gradients() {
        let (m, k, d) = (301, 24, 3);
        let dev = Device::Cpu;
        let u = random(1, (m, k), DType::F64);
        let evals: Vec<f64> = (0..k).map(|j| 0.1 * j as f64).collect();
        let evals_t = Tensor::from_vec(evals.clone(), k, &dev).expect("evals");
        // Posteriors in (0, 1], some near the clamp, as in the EM.
        let p0 =
            (random(2, (m, 1), DType::F64).flatten_all().expect("p") + (0.5 + 1e-5)).expect("p");
        let p = Var::from_tensor(&p0).expect("p");
        let yx = Var::from_tensor(&random(3, (m, d), DType::F64)).expect("yx");
        let s2 = Var::from_tensor(&Tensor::new(0.37f64, &dev).expect("s2")).expect("s2");
        let weights = random(4, (k, d), DType::F64);
        let lambda = 10.0 * 0.4;

        let basis = EmBasis::new(&u, &evals).expect("basis");
        let ours = em_m_step(&basis, lambda, &p, &yx, &s2).expect("op");
        let theirs = composed(&u, &evals_t, lambda, &p, &yx, &s2).expect("composed");
        assert!(rel(&ours, &theirs) < 1e-12, "W rel {}", rel(&ours, &theirs));

        let g1 = (ours * &weights)
            .and_then(|t| t.sum_all()?.backward())
            .expect("bwd");
        let g2 = (theirs * &weights)
            .and_then(|t| t.sum_all()?.backward())
            .expect("bwd");
        for (name, var) in [
            ("p", p.as_tensor()),
            ("Y - X", yx.as_tensor()),
            ("s2", s2.as_tensor()),
        ] {
            let (a, b) = (g1.get(var).expect("ours"), g2.get(var).expect("theirs"));
            assert!(rel(a, b) < 1e-10, "grad {name} rel {}", rel(a, b));
        }
    }

    #[test]
    fn mismatched_inputs_are_an_error() {
        let dev = Device::Cpu;
        let u = random(1, (10, 4), DType::F64);
        assert!(EmBasis::new(&u, &[1.0; 3]).is_err());
        let basis = EmBasis::new(&u, &[0.0, 1.0, 2.0, 3.0]).expect("basis");
        let s2 = Tensor::new(1.0f64, &dev).expect("s2");
        let p = Tensor::ones(9, DType::F64, &dev).expect("p");
        let yx = Tensor::zeros((10, 3), DType::F64, &dev).expect("yx");
        assert!(em_m_step(&basis, 1.0, &p, &yx, &s2).is_err());
        let p = Tensor::ones(10, DType::F64, &dev).expect("p");
        let s2_vec = Tensor::ones(1, DType::F64, &dev).expect("s2");
        assert!(em_m_step(&basis, 1.0, &p, &yx, &s2_vec).is_err());
        // Not positive definite: all posteriors zero and no regularization.
        let zero = Tensor::zeros(10, DType::F64, &dev).expect("p");
        assert!(em_m_step(&basis, 0.0, &zero, &yx, &s2).is_err());
        assert!(em_m_step(&basis, 1.0, &p, &yx, &s2).is_ok());
    }
}
