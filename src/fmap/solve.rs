//! The regularized functional-map solve of RegularizedFMNet (SPEC section 4): for descriptors
//! projected on both bases, `C = argmin ||C A - B||^2 + lambda sum_ij D_ij C_ij^2`, which
//! decouples into one small SPD system per row of `C`.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{
    LltRegularization, cholesky_in_place, cholesky_in_place_scratch,
};
use faer::linalg::cholesky::llt::solve::solve_in_place_with_conj;
use faer::linalg::matmul::matmul;
use faer::{Accum, Conj, Mat, MatRef, Par};
use rayon::prelude::*;

use super::{FmapError, expect_dim};
use crate::spectral::eigen::Eigenbasis;

/// Which commutativity penalty `D [k_t, k_s]` weights the fmap entries.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FmapRegularizer {
    /// The resolvent mask of Ren et al. (used by DPFM/ULRSSM/PDCMatch), with
    /// [`FmapSolveParams::gamma`]; see [`resolvent_mask`].
    Resolvent,
    /// Plain Laplacian commutativity `||C Lambda_s - Lambda_t C||^2`, i.e.
    /// `D[i,j] = ((ev_t[i] - ev_s[j]) / s)^2`, normalized like the resolvent mask by the largest
    /// eigenvalue `s` of both spectra (so `lambda` has a comparable, scale-free meaning);
    /// see [`laplacian_mask`].
    LaplacianCommutativity,
}

/// Parameters of [`regularized_fmap`]. Defaults are the reference's: lambda 100, resolvent
/// mask with gamma 0.5, sequential.
#[derive(Clone, Copy, Debug)]
pub struct FmapSolveParams {
    /// Weight of the commutativity penalty (>= 0).
    pub lambda: f64,
    /// Exponent of the resolvent mask (> 0); unused by the Laplacian regularizer.
    pub gamma: f64,
    pub regularizer: FmapRegularizer,
    /// Parallelism over the rows of the fmap (each row's Cholesky runs sequentially).
    pub par: Par,
}

impl Default for FmapSolveParams {
    fn default() -> Self {
        Self {
            lambda: 100.0,
            gamma: 0.5,
            regularizer: FmapRegularizer::Resolvent,
            par: Par::Seq,
        }
    }
}

/// Spectral coefficients of per-vertex descriptors: `evecs_t_mass[:k] * descr`.
///
/// `basis`: the shape's eigenbasis (`evecs_t_mass: [>= k, n]`), `descr: [n, d]`.
/// Returns `[k, d]` (the reference's `A_spec_x = evecs_x^T (mass_x * F_x)`).
pub fn spectral_descriptors(
    basis: &Eigenbasis,
    k: usize,
    descr: MatRef<'_, f64>,
) -> Result<Mat<f64>, FmapError> {
    let pinv = basis.evecs_t_mass.as_ref();
    if k > pinv.nrows() {
        return Err(FmapError::InvalidParameter(format!(
            "k = {k} but the basis has {} eigenpairs",
            pinv.nrows()
        )));
    }
    expect_dim("descriptor rows (vertices)", descr.nrows(), pinv.ncols())?;
    let mut out = Mat::zeros(k, descr.ncols());
    matmul(
        out.as_mut(),
        Accum::Replace,
        pinv.subrows(0, k),
        descr,
        1.0,
        Par::Seq,
    );
    Ok(out)
}

/// Largest eigenvalue of both spectra, the mask's scale; eigenvalues are clamped at 0 first
/// (the reference clips them there; a tiny negative value would make `x^gamma` NaN).
fn joint_scale(evals_source: &[f64], evals_target: &[f64]) -> f64 {
    evals_source
        .iter()
        .chain(evals_target)
        .fold(0.0f64, |a, &e| a.max(e))
}

fn scaled(ev: f64, s: f64) -> f64 {
    if s > 0.0 { ev.max(0.0) / s } else { 0.0 }
}

/// The resolvent commutativity mask `D: [k_t, k_s]`, rows over target eigenvalues (rows of
/// `fmap_target_from_source`), columns over source eigenvalues (SPEC 4, the reference `mask_D`
/// with X = source, Y = target):
///
/// `s = max(max ev_s, max ev_t)`, `gs_j = (ev_s[j]/s)^gamma`, `gt_i = (ev_t[i]/s)^gamma`,
/// `D[i,j] = (gt_i/(gt_i^2+1) - gs_j/(gs_j^2+1))^2 + (1/(gt_i^2+1) - 1/(gs_j^2+1))^2`.
pub fn resolvent_mask(evals_source: &[f64], evals_target: &[f64], gamma: f64) -> Mat<f64> {
    let s = joint_scale(evals_source, evals_target);
    // (real, imaginary) part of the resolvent 1 / (g i + 1)... per eigenvalue, computed once.
    let parts = |ev: &[f64]| -> Vec<(f64, f64)> {
        ev.iter()
            .map(|&e| {
                let g = scaled(e, s).powf(gamma);
                let den = g * g + 1.0;
                (g / den, 1.0 / den)
            })
            .collect()
    };
    let (ps, pt) = (parts(evals_source), parts(evals_target));
    Mat::from_fn(pt.len(), ps.len(), |i, j| {
        let (re, im) = (pt[i].0 - ps[j].0, pt[i].1 - ps[j].1);
        re * re + im * im
    })
}

/// The Laplacian commutativity mask `D: [k_t, k_s]`, `D[i,j] = ((ev_t[i] - ev_s[j]) / s)^2` with
/// `s = max(max ev_s, max ev_t)` (see [`FmapRegularizer::LaplacianCommutativity`]).
pub fn laplacian_mask(evals_source: &[f64], evals_target: &[f64]) -> Mat<f64> {
    let s = joint_scale(evals_source, evals_target);
    Mat::from_fn(evals_target.len(), evals_source.len(), |i, j| {
        let d = scaled(evals_target[i], s) - scaled(evals_source[j], s);
        d * d
    })
}

/// The regularized functional map `fmap_target_from_source: [k_t, k_s]` from spectral
/// descriptors `a_source: [k_s, d]` (coefficients on the source basis) and `b_target: [k_t, d]`,
/// with `evals_source: [k_s]`, `evals_target: [k_t]`.
///
/// Row i of C solves `(A A^T + lambda diag(D[i,:])) c_i = A b_i` (b_i = row i of B), i.e.
/// `C[i,:] = ((A A^T + lambda diag(D_i))^{-1} (B A^T)[i,:]^T)^T` as in the reference
/// RegularizedFMNet, with `D` from [`resolvent_mask`] or [`laplacian_mask`]. The reference's
/// `Cxy` is this with (source, target) = (X, Y); its `Cyx` swaps both pairs of arguments.
/// `A A^T` is formed once; each row is one Cholesky of a `k_s x k_s` SPD matrix (rows in
/// parallel under `params.par`, deterministic).
pub fn regularized_fmap(
    a_source: MatRef<'_, f64>,
    b_target: MatRef<'_, f64>,
    evals_source: &[f64],
    evals_target: &[f64],
    params: &FmapSolveParams,
) -> Result<Mat<f64>, FmapError> {
    let (k_s, k_t) = (a_source.nrows(), b_target.nrows());
    expect_dim(
        "target descriptor dimension (columns of b_target)",
        b_target.ncols(),
        a_source.ncols(),
    )?;
    expect_dim("evals_source length", evals_source.len(), k_s)?;
    expect_dim("evals_target length", evals_target.len(), k_t)?;
    if !(params.lambda >= 0.0 && params.lambda.is_finite()) {
        return Err(FmapError::InvalidParameter(format!(
            "lambda = {} must be finite and >= 0",
            params.lambda
        )));
    }
    if params.regularizer == FmapRegularizer::Resolvent
        && !(params.gamma > 0.0 && params.gamma.is_finite())
    {
        return Err(FmapError::InvalidParameter(format!(
            "gamma = {} must be finite and > 0",
            params.gamma
        )));
    }
    if !all_finite(a_source) {
        return Err(FmapError::NonFinite("a_source"));
    }
    if !all_finite(b_target) {
        return Err(FmapError::NonFinite("b_target"));
    }
    if !evals_source
        .iter()
        .chain(evals_target)
        .all(|e| e.is_finite())
    {
        return Err(FmapError::NonFinite("eigenvalues"));
    }
    let mask = match params.regularizer {
        FmapRegularizer::Resolvent => resolvent_mask(evals_source, evals_target, params.gamma),
        FmapRegularizer::LaplacianCommutativity => laplacian_mask(evals_source, evals_target),
    };

    // Normal matrix G = A A^T [k_s, k_s] and right-hand sides R^T = A B^T [k_s, k_t]: column i
    // of R^T is the right-hand side of row i, contiguous for the solve.
    let mut gram = Mat::zeros(k_s, k_s);
    matmul(
        gram.as_mut(),
        Accum::Replace,
        a_source,
        a_source.transpose(),
        1.0,
        Par::Seq,
    );
    let mut rhs = Mat::zeros(k_s, k_t);
    matmul(
        rhs.as_mut(),
        Accum::Replace,
        a_source,
        b_target.transpose(),
        1.0,
        Par::Seq,
    );

    let lambda = params.lambda;
    let scratch = cholesky_in_place_scratch::<f64>(k_s, Par::Seq, Default::default());
    let init = || (Mat::<f64>::zeros(k_s, k_s), MemBuffer::new(scratch));
    let solve_row =
        |(m, mem): &mut (Mat<f64>, MemBuffer), i: usize| -> Result<Vec<f64>, FmapError> {
            m.copy_from(&gram);
            for j in 0..k_s {
                m[(j, j)] += lambda * mask[(i, j)];
            }
            let stack = MemStack::new(mem);
            cholesky_in_place(
                m.as_mut(),
                LltRegularization::default(),
                Par::Seq,
                stack,
                Default::default(),
            )
            .map_err(|_| FmapError::NotPositiveDefinite { row: i })?;
            let mut x = rhs.col(i).to_owned();
            solve_in_place_with_conj(
                m.as_ref(),
                Conj::No,
                x.as_mat_mut(),
                Par::Seq,
                MemStack::new(mem),
            );
            Ok(x.iter().copied().collect())
        };
    let rows: Vec<Result<Vec<f64>, FmapError>> = if params.par.degree() > 1 {
        (0..k_t).into_par_iter().map_init(init, solve_row).collect()
    } else {
        let mut state = init();
        (0..k_t).map(|i| solve_row(&mut state, i)).collect()
    };
    let mut fmap = Mat::zeros(k_t, k_s);
    for (i, row) in rows.into_iter().enumerate() {
        for (j, v) in row?.into_iter().enumerate() {
            fmap[(i, j)] = v;
        }
    }
    Ok(fmap)
}

fn all_finite(m: MatRef<'_, f64>) -> bool {
    (0..m.ncols()).all(|j| (0..m.nrows()).all(|i| m[(i, j)].is_finite()))
}
