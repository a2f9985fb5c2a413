//! Differentiable dense symmetric positive definite solves for candle (which has no solve,
//! inverse or Cholesky): the regularized fmap's row-wise systems and the EM's M-step.
//!
//! Both ops factor in f64 with faer whatever the tensor dtype, keep the Cholesky factors from
//! the forward for the backward (the systems are `k x k` with `k = 200`: refactoring would
//! double the cost), and have analytic backwards:
//! for `x = A^{-1} b`, `g_b = A^{-1} g_x` and `g_A = -g_b x^T` (A symmetric).

use std::sync::{Arc, Mutex};

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{
    LltRegularization, cholesky_in_place, cholesky_in_place_scratch,
};
use faer::linalg::cholesky::llt::solve::solve_in_place_with_conj;
use faer::{Conj, Mat, Par};
use rayon::prelude::*;

/// Reads a 2-d CPU tensor (any strides, f32 or f64) into an f64 matrix.
fn to_mat(storage: &CpuStorage, layout: &Layout) -> candle_core::Result<Mat<f64>> {
    let dims = layout.shape().dims();
    let [rows, cols] = dims else {
        candle_core::bail!("solve: expected a 2-d tensor, got {dims:?}");
    };
    let (rows, cols) = (*rows, *cols);
    let stride = layout.stride();
    let (rs, cs, off) = (stride[0], stride[1], layout.start_offset());
    let at = |i: usize, j: usize| off + i * rs + j * cs;
    Ok(match storage {
        CpuStorage::F32(d) => Mat::from_fn(rows, cols, |i, j| f64::from(d[at(i, j)])),
        CpuStorage::F64(d) => Mat::from_fn(rows, cols, |i, j| d[at(i, j)]),
        _ => candle_core::bail!("solve: only f32 and f64 tensors are supported"),
    })
}

/// Row-major storage of `m` in `dtype`.
pub(super) fn from_mat(m: &Mat<f64>, dtype: DType) -> candle_core::Result<CpuStorage> {
    let (r, c) = m.shape();
    let it = (0..r).flat_map(|i| (0..c).map(move |j| m[(i, j)]));
    Ok(match dtype {
        DType::F32 => CpuStorage::F32(it.map(|v| v as f32).collect()),
        DType::F64 => CpuStorage::F64(it.collect()),
        other => candle_core::bail!("solve: unsupported dtype {other:?}"),
    })
}

pub(super) fn tensor_from_mat(m: &Mat<f64>, like: &Tensor) -> candle_core::Result<Tensor> {
    let (r, c) = m.shape();
    let data: Vec<f64> = (0..r)
        .flat_map(|i| (0..c).map(move |j| m[(i, j)]))
        .collect();
    Tensor::from_vec(data, (r, c), like.device())?.to_dtype(like.dtype())
}

/// Lower Cholesky factor of `a` in place; `what` names the system in the error.
pub(super) fn factor_in_place(
    a: &mut Mat<f64>,
    mem: &mut MemBuffer,
    what: &str,
) -> candle_core::Result<()> {
    cholesky_in_place(
        a.as_mut(),
        LltRegularization::default(),
        Par::Seq,
        MemStack::new(mem),
        Default::default(),
    )
    .map(|_| ())
    .map_err(|_| candle_core::Error::Msg(format!("solve: {what} is not positive definite")))
}

pub(super) fn solve_with(l: &Mat<f64>, rhs: &mut Mat<f64>, mem: &mut MemBuffer) {
    solve_in_place_with_conj(
        l.as_ref(),
        Conj::No,
        rhs.as_mut(),
        Par::Seq,
        MemStack::new(mem),
    );
}

pub(super) fn scratch(k: usize) -> MemBuffer {
    // The triangular solves need no scratch; the factorization's is reused for them.
    MemBuffer::new(cholesky_in_place_scratch::<f64>(
        k,
        Par::Seq,
        Default::default(),
    ))
}

/// `X = A^{-1} B` for a symmetric positive definite `A: [k, k]` and `B: [k, r]`.
#[derive(Default)]
struct SpdSolve {
    factor: Mutex<Option<Arc<Mat<f64>>>>,
}

impl CustomOp2 for SpdSolve {
    fn name(&self) -> &'static str {
        "spd-solve"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let mut a = to_mat(s1, l1)?;
        let mut b = to_mat(s2, l2)?;
        let k = a.nrows();
        if a.ncols() != k || b.nrows() != k {
            candle_core::bail!("spd_solve: A is {:?}, B is {:?}", a.shape(), b.shape());
        }
        let mut mem = scratch(k.max(b.ncols()));
        factor_in_place(&mut a, &mut mem, "A")?;
        solve_with(&a, &mut b, &mut mem);
        if let Ok(mut slot) = self.factor.lock() {
            *slot = Some(Arc::new(a));
        }
        Ok((from_mat(&b, s1.dtype())?, Shape::from(b.shape())))
    }

    fn bwd(
        &self,
        a: &Tensor,
        _b: &Tensor,
        x: &Tensor,
        grad_x: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let cached = self.factor.lock().ok().and_then(|s| s.clone());
        let l = match cached {
            Some(l) => l,
            None => {
                let (s, lay) = a.storage_and_layout();
                let candle_core::Storage::Cpu(s) = &*s else {
                    candle_core::bail!("spd_solve: CPU only");
                };
                let mut m = to_mat(s, lay)?;
                let mut mem = scratch(m.nrows());
                factor_in_place(&mut m, &mut mem, "A")?;
                Arc::new(m)
            }
        };
        let mut g = {
            let (s, lay) = grad_x.storage_and_layout();
            let candle_core::Storage::Cpu(s) = &*s else {
                candle_core::bail!("spd_solve: CPU only");
            };
            to_mat(s, lay)?
        };
        let mut mem = scratch(l.nrows().max(g.ncols()));
        solve_with(&l, &mut g, &mut mem);
        let grad_b = tensor_from_mat(&g, x)?;
        let grad_a = grad_b.matmul(&x.t()?)?.neg()?;
        Ok((Some(grad_a), Some(grad_b)))
    }
}

/// `x = A^{-1} b` for a symmetric positive definite `a: [k, k]`, `b: [k, r]` -> `[k, r]`,
/// differentiable in both. Errors when `a` is not positive definite.
/// (The EM's M-step has its own fused op, [`super::mstep_op`]; this general solve is what its
/// test composes as the reference.)
pub fn spd_solve(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    a.apply_op2(b, SpdSolve::default())
}

/// `X[i, :] = (G + diag(D[i, :]))^{-1} R[i, :]^T` for `G: [k, k]`, `R: [m, k]`, constant
/// `D: [m, k]` (the fmap's `lambda * mask`); differentiable in `G` and `R`.
struct RowRegularizedSolve {
    diag: Arc<Mat<f64>>,
    factors: Mutex<Option<Arc<Vec<Mat<f64>>>>>,
}

impl RowRegularizedSolve {
    fn factor_rows(&self, g: &Mat<f64>) -> candle_core::Result<Vec<Mat<f64>>> {
        let k = g.nrows();
        (0..self.diag.nrows())
            .into_par_iter()
            .map_init(
                || scratch(k),
                |mem, i| {
                    let mut a = g.clone();
                    for j in 0..k {
                        a[(j, j)] += self.diag[(i, j)];
                    }
                    factor_in_place(&mut a, mem, &format!("row {i}'s system"))?;
                    Ok(a)
                },
            )
            .collect()
    }

    /// Row `i` of the result is `factors[i]^{-1} rhs[i, :]`.
    fn solve_rows(factors: &[Mat<f64>], rhs: &Mat<f64>) -> Mat<f64> {
        let k = rhs.ncols();
        let rows: Vec<Vec<f64>> = (0..rhs.nrows())
            .into_par_iter()
            .map_init(
                || scratch(k),
                |mem, i| {
                    let mut x = Mat::from_fn(k, 1, |j, _| rhs[(i, j)]);
                    solve_with(&factors[i], &mut x, mem);
                    (0..k).map(|j| x[(j, 0)]).collect()
                },
            )
            .collect();
        Mat::from_fn(rhs.nrows(), k, |i, j| rows[i][j])
    }
}

impl CustomOp2 for RowRegularizedSolve {
    fn name(&self) -> &'static str {
        "row-regularized-solve"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = to_mat(s1, l1)?;
        let r = to_mat(s2, l2)?;
        let k = g.nrows();
        if g.ncols() != k || r.ncols() != k || self.diag.shape() != r.shape() {
            candle_core::bail!(
                "row_regularized_solve: G {:?}, R {:?}, D {:?}",
                g.shape(),
                r.shape(),
                self.diag.shape()
            );
        }
        let factors = self.factor_rows(&g)?;
        let x = Self::solve_rows(&factors, &r);
        if let Ok(mut slot) = self.factors.lock() {
            *slot = Some(Arc::new(factors));
        }
        Ok((from_mat(&x, s1.dtype())?, Shape::from(x.shape())))
    }

    fn bwd(
        &self,
        g: &Tensor,
        _r: &Tensor,
        x: &Tensor,
        grad_x: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let read = |t: &Tensor| -> candle_core::Result<Mat<f64>> {
            let (s, lay) = t.storage_and_layout();
            let candle_core::Storage::Cpu(s) = &*s else {
                candle_core::bail!("row_regularized_solve: CPU only");
            };
            to_mat(s, lay)
        };
        let cached = self.factors.lock().ok().and_then(|s| s.clone());
        let factors = match cached {
            Some(f) => f,
            None => Arc::new(self.factor_rows(&read(g)?)?),
        };
        let grad_r = tensor_from_mat(&Self::solve_rows(&factors, &read(grad_x)?), x)?;
        // d/dG of sum_i <g_i, A_i^{-1} r_i> = -sum_i (A_i^{-1} g_i) x_i^T = -grad_R^T X.
        let grad_g = grad_r.t()?.matmul(x)?.neg()?;
        Ok((Some(grad_g), Some(grad_r)))
    }
}

/// Row-wise regularized solve (see the module docs): `g: [k, k]` symmetric positive
/// semi-definite, `r: [m, k]`, `diag: [m, k]` non-negative with `G + diag(D[i, :])` positive
/// definite for every row -> `[m, k]`.
pub fn row_regularized_solve(
    g: &Tensor,
    r: &Tensor,
    diag: Arc<Mat<f64>>,
) -> candle_core::Result<Tensor> {
    g.apply_op2(
        r,
        RowRegularizedSolve {
            diag,
            factors: Mutex::new(None),
        },
    )
}
