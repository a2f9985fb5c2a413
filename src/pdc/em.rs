//! The PDC EM (reference `GCPD_initial` / `get_P`, SPEC section 6) in `O(n k^2)`.
//!
//! Model: target `y_i` is drawn from an isotropic Gaussian around the deformed source
//! `t_i = x_i + (U W)_i` with probability `gamma` (the *inlier* weight, as in the code, not the
//! paper's outlier weight) or from a uniform density `1/a` otherwise. The E-step gives
//! posteriors `p_i`; the M-step solves the `k x k` system
//! `(U^T P U + lambda s2 K) W = U^T P (Y - X)` and updates `s2` and `gamma`.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};

pub use super::gram::GramPrecision;
use super::gram::{NormalEquations, scale_col};
use super::{PdcError, check_finite};
use crate::cancel::CancelFlag;
use crate::spectral::eigen::par_for;

/// Bounds of the inlier weight update `gamma = clamp(#{p > theta} / n, ..)` (reference).
pub const GAMMA_CLAMP: (f64, f64) = (0.05, 0.95);

/// Parameters of [`pdc_em`]. `Default` is the reference (`GCPD_initial_settings`).
#[derive(Clone, Debug, PartialEq)]
pub struct EmParams {
    /// The loop runs while `iter < max_iter` with `iter` starting at 1: at most
    /// `max_iter - 1` passes (19 for the default 20).
    pub max_iter: usize,
    /// Initial inlier weight, in (0, 1).
    pub gamma: f64,
    /// Smoothness weight `lambda` of `lambda/2 tr(W^T K W)`.
    pub lambda: f64,
    /// Posterior threshold of the `gamma` update.
    pub theta: f64,
    /// Volume of the uniform outlier domain (density `1/a`).
    pub a: f64,
    /// Stop when the relative energy change `|tecr| <= ecr`.
    pub ecr: f64,
    /// Floor of the posteriors after the energy is computed, in (0, 1].
    pub min_p: f64,
    /// Stop when `s2 <= min_sigma2` (the reference's `1e-8`).
    pub min_sigma2: f64,
    /// Threads for the `n x k` products (1 = sequential, 0 = rayon's global pool), as in
    /// [`crate::spectral::eigen::EigenParams::threads`].
    pub threads: usize,
    /// Arithmetic of the Gram `U^T (p .* U)`, the only `O(n k^2)` step. Everything else
    /// (right-hand side, Cholesky, residuals, energy) is f64 either way.
    pub gram_precision: GramPrecision,
}

impl Default for EmParams {
    fn default() -> Self {
        Self {
            max_iter: 20,
            gamma: 0.9,
            lambda: 10.0,
            theta: 0.75,
            a: 0.05,
            ecr: 1e-5,
            min_p: 1e-5,
            min_sigma2: 1e-8,
            threads: 1,
            gram_precision: GramPrecision::F64,
        }
    }
}

impl EmParams {
    fn validate(&self) -> Result<(), PdcError> {
        let bad = |what: &str, v: f64| Err(PdcError::InvalidParams(format!("{what} = {v}")));
        if !(self.gamma > 0.0 && self.gamma < 1.0) {
            return bad("gamma (must be in (0, 1))", self.gamma);
        }
        if !(self.a > 0.0 && self.a.is_finite()) {
            return bad("a (must be positive)", self.a);
        }
        if !(self.lambda >= 0.0 && self.lambda.is_finite()) {
            return bad("lambda (must be >= 0)", self.lambda);
        }
        if !(self.min_p > 0.0 && self.min_p <= 1.0) {
            return bad("min_p (must be in (0, 1])", self.min_p);
        }
        if !self.theta.is_finite() {
            return bad("theta", self.theta);
        }
        if self.ecr.is_nan() || self.ecr < 0.0 {
            return bad("ecr (must be >= 0)", self.ecr);
        }
        if self.min_sigma2.is_nan() || self.min_sigma2 < 0.0 {
            return bad("min_sigma2 (must be >= 0)", self.min_sigma2);
        }
        Ok(())
    }
}

/// Why the loop ended (checked at the loop head, in the reference's order).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum StopReason {
    MaxIter,
    /// `|tecr| <= ecr`.
    Converged,
    /// `s2 <= min_sigma2` (also when the inputs already coincide: zero passes).
    SigmaCollapsed,
}

/// Per-pass values, one entry per pass, named as in the reference fixture.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct EmTrace {
    /// `s2` entering the E-step (`trace_sigma2_in`).
    pub sigma2_in: Vec<f64>,
    /// `gamma` entering the E-step (`trace_gamma_in`).
    pub gamma_in: Vec<f64>,
    /// Energy of the E-step before the smoothness term (`trace_E_getP`).
    pub energy_get_p: Vec<f64>,
    /// Energy including `lambda/2 tr(W^T K W)` of the previous `W` (the one `tecr` uses).
    pub energy: Vec<f64>,
    /// `(E - E_old) / E`.
    pub tecr: Vec<f64>,
    /// Sum of the posteriors before the `min_p` floor (`trace_sumP_unclamped`).
    pub sum_p_unclamped: Vec<f64>,
}

/// Output of [`pdc_em`].
#[derive(Clone, Debug)]
pub struct EmResult {
    /// `[k, d]`: deformation coefficients in the basis `U`.
    pub w: Mat<f64>,
    /// `[n]`: posteriors of the last E-step, floored at `min_p`. All 1 if no pass ran.
    pub posteriors: Vec<f64>,
    /// `s2` after the last M-step (the value the next E-step would use).
    pub sigma2: f64,
    /// `gamma` after the last M-step.
    pub gamma: f64,
    /// Number of E/M passes run.
    pub passes: usize,
    pub stop: StopReason,
    /// `[n, d]`: `X + U W`.
    pub deformed: Mat<f64>,
    pub trace: EmTrace,
    /// Passes whose `k x k` system needed the ridge fallback (not SPD in floating point).
    pub ridge_passes: usize,
}

/// Runs the reference EM on source `x: [n, d]` and matched target `y: [n, d]` (row `i` of `y`
/// is the point matched to source vertex `i`; both normally from [`super::norm2`], `d = 3`),
/// with the source eigenbasis `evecs: [n, k]` (`U`) and `evals: [k]` (`diag K`, >= 0).
///
/// Cost per pass: one `k x k` Gram `U^T (p .* U)` (lower triangle, `n k^2` flops), two
/// `n x k x d` products and a `k x k` Cholesky, i.e. `O(n k^2)`; scratch beyond the inputs is
/// `O(n d + 512 k + k^2)`. The cancel flag is checked before every pass.
///
/// Errors: [`PdcError::ShapeMismatch`], [`PdcError::NonFinite`] (also a negative eigenvalue),
/// [`PdcError::InvalidParams`], [`PdcError::Singular`] if even the ridge fallback fails,
/// [`PdcError::Cancelled`].
pub fn pdc_em(
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    evecs: MatRef<'_, f64>,
    evals: &[f64],
    params: &EmParams,
    cancel: &CancelFlag,
) -> Result<EmResult, PdcError> {
    pdc_em_from(x, y, evecs, evals, params, None, cancel)
}

/// A warm start for [`pdc_em_from`]: a deformation fitted before (e.g. by the EM of the
/// previous refinement round, carried into this EM's normalized frame) and its noise level.
#[derive(Clone, Copy, Debug)]
pub struct EmStart<'a> {
    /// `[n, d]`: the starting displacement `T(x) - x`; the first E-step measures the residuals
    /// `||y_i - x_i - displacement_i||^2` against it instead of against `W = 0`.
    pub displacement: MatRef<'a, f64>,
    /// Starting `s2` (>= 0) and inlier weight `gamma` (in (0, 1)) instead of the reference's
    /// `mean ||y - x||^2 / d` and `params.gamma`.
    pub sigma2: f64,
    pub gamma: f64,
}

/// [`pdc_em`] from an optional warm start (`None`: exactly [`pdc_em`]). The returned `w` and
/// `deformed` always come from this run's own last M-step; if no pass runs, `w` is zero and
/// `deformed` is `x` plus the start's displacement.
pub fn pdc_em_from(
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    evecs: MatRef<'_, f64>,
    evals: &[f64],
    params: &EmParams,
    start: Option<EmStart<'_>>,
    cancel: &CancelFlag,
) -> Result<EmResult, PdcError> {
    let (n, d) = x.shape();
    let k = evecs.ncols();
    if y.shape() != (n, d) {
        return Err(PdcError::ShapeMismatch(format!(
            "x is {n}x{d} but y is {}x{}",
            y.nrows(),
            y.ncols()
        )));
    }
    if evecs.nrows() != n {
        return Err(PdcError::ShapeMismatch(format!(
            "evecs has {} rows, x has {n}",
            evecs.nrows()
        )));
    }
    if evals.len() != k {
        return Err(PdcError::ShapeMismatch(format!(
            "evecs has {k} columns but {} eigenvalues were given",
            evals.len()
        )));
    }
    if n == 0 || d == 0 || k == 0 {
        return Err(PdcError::ShapeMismatch(format!(
            "empty input: n = {n}, d = {d}, k = {k}"
        )));
    }
    params.validate()?;
    check_finite(x, "x")?;
    check_finite(y, "y")?;
    check_finite(evecs, "evecs")?;
    if let Some(j) = evals.iter().position(|&e| !(e >= 0.0 && e.is_finite())) {
        return Err(PdcError::NonFinite(format!(
            "evals[{j}] = {} (must be finite and >= 0)",
            evals[j]
        )));
    }

    let par = par_for(params.threads);
    let (nf, df) = (n as f64, d as f64);
    let log_gamma_term = |g: f64| (g.ln(), (1.0 - g).ln());

    // Y - X is fixed; the residual V = (Y - X) - U W is refreshed after every M-step.
    let dxy = Mat::<f64>::from_fn(n, d, |i, j| y[(i, j)] - x[(i, j)]);
    let mut w = Mat::<f64>::zeros(k, d);
    let mut uw = Mat::<f64>::zeros(n, d);
    // r_i = ||V_i||^2, initially ||Y_i - X_i||^2 (cold) or ||Y_i - X_i - D_i||^2 (warm).
    let (mut r, mut s2, mut gamma) = match start {
        None => {
            let r: Vec<f64> = (0..n).map(|i| row_sq(dxy.as_ref(), i)).collect();
            let s2 = r.iter().sum::<f64>() / (nf * df);
            (r, s2, params.gamma)
        }
        Some(st) => {
            if st.displacement.shape() != (n, d) {
                return Err(PdcError::ShapeMismatch(format!(
                    "warm-start displacement is {}x{}, x is {n}x{d}",
                    st.displacement.nrows(),
                    st.displacement.ncols()
                )));
            }
            check_finite(st.displacement, "warm-start displacement")?;
            // s2 <= min_sigma2 is allowed: the loop then stops before its first pass, as a
            // cold start on coincident points does.
            if !(st.sigma2 >= 0.0 && st.sigma2.is_finite()) {
                return Err(PdcError::InvalidParams(format!(
                    "warm-start sigma2 = {} (must be finite and >= 0)",
                    st.sigma2
                )));
            }
            if !(st.gamma > 0.0 && st.gamma < 1.0) {
                return Err(PdcError::InvalidParams(format!(
                    "warm-start gamma = {} (must be in (0, 1))",
                    st.gamma
                )));
            }
            uw.copy_from(st.displacement);
            let r = (0..n)
                .map(|i| {
                    (0..d)
                        .map(|c| (dxy[(i, c)] - uw[(i, c)]).powi(2))
                        .sum::<f64>()
                })
                .collect();
            (r, st.sigma2, st.gamma)
        }
    };
    let mut p = vec![1.0; n];
    let (mut e, mut tecr) = (1.0f64, 1.0f64);
    let mut iter = 1usize;

    // Scratch reused by every pass: O(n d + 512 k + k^2) (plus an [n, k] f32 copy of U in
    // f32 mode).
    let mut pd = Mat::<f64>::zeros(n, d);
    let mut sys = NormalEquations::new(evecs, d, params.gram_precision);

    let mut trace = EmTrace::default();
    let mut ridge_passes = 0;
    let stop = loop {
        if iter >= params.max_iter {
            break StopReason::MaxIter;
        }
        if tecr.abs() <= params.ecr {
            break StopReason::Converged;
        }
        if s2 <= params.min_sigma2 {
            break StopReason::SigmaCollapsed;
        }
        if cancel.is_cancelled() {
            return Err(PdcError::Cancelled);
        }
        let pass = iter - 1;
        let e_old = e;

        // E-step. The reference's p = e^{-r/2s2} / (e^{-r/2s2} + c) is evaluated as the
        // logistic 1 / (1 + exp(r/2s2 + ln c)): the same value in the normal range, but far
        // outliers give exp(+large) = inf -> p = 0 instead of 0/0 when e^{-r/2s2} underflows.
        let (lg, l1g) = log_gamma_term(gamma);
        let ln_c = 0.5 * df * (2.0 * std::f64::consts::PI * s2).ln() + l1g - lg - params.a.ln();
        let inv_2s2 = 0.5 / s2;
        let (mut sum_pr, mut sum_p) = (0.0, 0.0);
        for (pi, &ri) in p.iter_mut().zip(&r) {
            let v = 1.0 / (1.0 + (ri * inv_2s2 + ln_c).exp());
            *pi = v;
            sum_pr += v * ri;
            sum_p += v;
        }
        e = sum_pr * inv_2s2 + 0.5 * df * s2.ln() * sum_p - lg * sum_p - l1g * (nf - sum_p);
        trace.sigma2_in.push(s2);
        trace.gamma_in.push(gamma);
        trace.energy_get_p.push(e);
        trace.sum_p_unclamped.push(sum_p);
        for pi in &mut p {
            *pi = pi.max(params.min_p);
        }
        // Smoothness of the previous W (zero in the first pass).
        let reg: f64 = (0..k)
            .map(|j| evals[j] * (0..d).map(|c| w[(j, c)] * w[(j, c)]).sum::<f64>())
            .sum();
        e += 0.5 * params.lambda * reg;
        tecr = (e - e_old) / e;
        trace.energy.push(e);
        trace.tecr.push(tecr);

        // M-step: (U^T P U + lambda s2 K) W = U^T P (Y - X), with P never formed.
        for c in 0..d {
            scale_col(pd.col_as_slice_mut(c), &p, dxy.col(c));
        }
        sys.assemble(evecs, &p, pd.as_ref(), par);
        let (gram, rhs) = (&mut sys.gram, &mut sys.rhs);
        for (j, &ev) in evals.iter().enumerate() {
            gram[(j, j)] += params.lambda * s2 * ev;
        }
        let used_ridge = solve_spd_lower(gram, rhs, pass, par)?;
        ridge_passes += used_ridge as usize;
        std::mem::swap(&mut w, rhs);

        // T = X + U W, V = Y - T.
        matmul(uw.as_mut(), Accum::Replace, evecs, w.as_ref(), 1.0, par);
        let (mut num, mut den) = (0.0, 0.0);
        let mut inliers = 0usize;
        for i in 0..n {
            let mut ri = 0.0;
            for c in 0..d {
                let v = dxy[(i, c)] - uw[(i, c)];
                ri += v * v;
            }
            r[i] = ri;
            num += p[i] * ri;
            den += p[i];
            inliers += (p[i] > params.theta) as usize;
        }
        s2 = num / (df * den);
        gamma = (inliers as f64 / nf).clamp(GAMMA_CLAMP.0, GAMMA_CLAMP.1);
        iter += 1;
    };

    let deformed = Mat::from_fn(n, d, |i, j| x[(i, j)] + uw[(i, j)]);
    Ok(EmResult {
        w,
        posteriors: p,
        sigma2: s2,
        gamma,
        passes: iter - 1,
        stop,
        deformed,
        trace,
        ridge_passes,
    })
}

#[inline]
fn row_sq(m: MatRef<'_, f64>, i: usize) -> f64 {
    (0..m.ncols()).map(|c| m[(i, c)] * m[(i, c)]).sum()
}

/// Solves `A X = B` in place (`X` overwrites `b`) for the symmetric `a: [k, k]` of which only the
/// lower triangle is valid. Cholesky first; if `A` is not numerically SPD (a rank-deficient
/// basis with zero eigenvalues, or total outlier rejection), retries with a growing ridge
/// `delta I`, `delta = 1e-12 .. 1e-6` times the mean diagonal, which perturbs `W` far below the
/// reference tolerances. Returns whether the ridge was needed.
///
/// Uses faer's low-level factorization so that `par` is honoured: the convenience `llt()` runs
/// on the global rayon pool, which cost milliseconds per pass on a busy 2-core machine.
fn solve_spd_lower(
    a: &Mat<f64>,
    b: &mut Mat<f64>,
    pass: usize,
    par: Par,
) -> Result<bool, PdcError> {
    use faer::dyn_stack::{MemBuffer, MemStack};
    use faer::linalg::cholesky::llt::{factor, solve};

    let k = a.nrows();
    let mean_diag = (0..k).map(|j| a[(j, j)]).sum::<f64>() / k as f64;
    if !mean_diag.is_finite() {
        return Err(PdcError::Singular {
            pass,
            detail: format!("non-finite system (mean diagonal {mean_diag})"),
        });
    }
    let scale = if mean_diag > 0.0 { mean_diag } else { 1.0 };
    let mut mem = MemBuffer::new(
        factor::cholesky_in_place_scratch::<f64>(k, par, Default::default())
            .or(solve::solve_in_place_scratch::<f64>(k, b.ncols(), par)),
    );
    let stack = MemStack::new(&mut mem);
    for rel in [0.0, 1e-12, 1e-10, 1e-8, 1e-6] {
        // The factorization overwrites its input, so every attempt starts from `a`.
        let mut l = a.clone();
        for j in 0..k {
            l[(j, j)] += rel * scale;
        }
        let ok = factor::cholesky_in_place(
            l.as_mut(),
            Default::default(),
            par,
            stack,
            Default::default(),
        )
        .is_ok();
        if ok {
            let mut x = b.clone();
            solve::solve_in_place(l.as_ref(), x.as_mut(), par, stack);
            if x.as_ref().is_all_finite() {
                *b = x;
                return Ok(rel > 0.0);
            }
        }
    }
    Err(PdcError::Singular {
        pass,
        detail: format!("Cholesky failed even with a ridge of 1e-6 x {scale:.3e}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ridge_rescues_a_singular_system() {
        // [[1, 1], [1, 1]] is singular; the ridge makes it SPD and the solve finite.
        let a = Mat::from_fn(2, 2, |_, _| 1.0);
        let mut b = Mat::from_fn(2, 1, |_, _| 1.0);
        let ridged = solve_spd_lower(&a, &mut b, 0, Par::Seq).unwrap();
        assert!(ridged);
        assert!((b[(0, 0)] + b[(1, 0)] - 1.0).abs() < 1e-4, "{b:?}");
    }

    #[test]
    fn nan_system_is_a_typed_error() {
        let a = Mat::from_fn(2, 2, |i, j| if i == j { f64::NAN } else { 0.0 });
        let mut b = Mat::from_fn(2, 1, |_, _| 1.0);
        assert!(matches!(
            solve_spd_lower(&a, &mut b, 3, Par::Seq),
            Err(PdcError::Singular { pass: 3, .. })
        ));
    }
}
