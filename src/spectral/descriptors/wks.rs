//! Wave kernel signature with the reference's automatic energy scale (ULRSSM / pyFM
//! `compute_wks_autoscale` / `auto_WKS`, SPEC section 2).

use faer::{Mat, MatRef};

use super::{SpectralError, check_basis, filtered_squares, normalize_columns_mass, sorted_abs};
use crate::stats::linspace;

/// Eigenpairs with `eval <= WKS_EVAL_THRESHOLD` are dropped before filtering (the reference's
/// `evals > 1e-5` mask). The shifted constant mode (`lambda_0 ~ 5e-5` at 5k vertices, unit area)
/// survives it; its filter weight is ~0.
pub const WKS_EVAL_THRESHOLD: f64 = 1e-5;

/// Parameters of [`wks`].
#[derive(Clone, Debug, PartialEq)]
pub struct WksParams {
    /// Number of energies (output channels). Reference: 128.
    pub n_energies: usize,
    /// Width factor: `sigma = variance * (e_max - e_min) / n_energies`. Reference: 7.
    pub variance: f64,
    /// Eigenpairs with `eval <= eval_threshold` are ignored. Reference: 1e-5.
    pub eval_threshold: f64,
    /// Divide each channel by its mass-weighted L2 norm (reference: true). Requires `mass`.
    pub normalize: bool,
}

impl Default for WksParams {
    fn default() -> Self {
        Self {
            n_energies: 128,
            variance: 7.0,
            eval_threshold: WKS_EVAL_THRESHOLD,
            normalize: true,
        }
    }
}

/// The log-energy grid of the autoscaled WKS.
#[derive(Clone, Debug, PartialEq)]
pub struct WksScale {
    /// `E_t`, `[n_energies]`: `linspace(e_min + 2 sigma, e_max - 2 sigma, n_energies)`.
    pub log_energies: Vec<f64>,
    /// Gaussian width in log-eigenvalue units.
    pub sigma: f64,
}

/// The reference autoscale: `ev = sort(|evals|)`, `e_min = ln ev[1]`, `e_max = ln ev[k-1]`,
/// `sigma = variance (e_max - e_min) / n_energies`, the range shrunk by `2 sigma` on each side.
///
/// `ev[0]` is skipped because it is the (shifted) constant mode. With fewer than 29 energies at
/// variance 7, the shrink exceeds the range and the grid runs downwards; that is the reference's
/// behaviour and is kept.
///
/// Errors: `k < 2`, `n_energies == 0`, non-finite input, `ev[1] == 0` or `ev[1] == ev[k-1]`
/// (no usable range: the reference would produce NaN).
pub fn wks_autoscale(evals: &[f64], params: &WksParams) -> Result<WksScale, SpectralError> {
    let k = evals.len();
    if k < 2 {
        return Err(SpectralError::InvalidInput(format!(
            "WKS autoscale needs at least 2 eigenvalues, got {k}"
        )));
    }
    if params.n_energies == 0 {
        return Err(SpectralError::InvalidInput("n_energies must be > 0".into()));
    }
    if !(params.variance.is_finite() && params.variance > 0.0) {
        return Err(SpectralError::InvalidInput(
            "variance must be finite and > 0".into(),
        ));
    }
    if evals.iter().any(|v| !v.is_finite()) {
        return Err(SpectralError::InvalidInput(
            "eigenvalues must be finite".into(),
        ));
    }
    let ev = sorted_abs(evals);
    let (lo, hi) = (ev[1], ev[k - 1]);
    if !(lo > 0.0 && hi > lo) {
        return Err(SpectralError::InvalidInput(format!(
            "WKS autoscale needs 0 < |eval|[1] < |eval|[k-1], got {lo} and {hi}"
        )));
    }
    let (e_min, e_max) = (lo.ln(), hi.ln());
    let sigma = params.variance * (e_max - e_min) / params.n_energies as f64;
    Ok(WksScale {
        log_energies: linspace(e_min + 2.0 * sigma, e_max - 2.0 * sigma, params.n_energies),
        sigma,
    })
}

/// Autoscaled wave kernel signature, `[n_vertices, n_energies]`, exactly SPEC section 2:
///
/// `c[t, k] = exp(-(E_t - ln lambda_k)^2 / (2 sigma^2))` over the kept eigenpairs
/// (`lambda_k > eval_threshold`), `wks[n, t] = sum_k c[t, k] phi_k(n)^2 / sum_k c[t, k]`, then
/// (if `params.normalize`) each column divided by `sqrt(sum_n m_n wks[n, t]^2)`.
///
/// Inputs: `evals: [k]`, `evecs: [n_vertices, k]` (columns M-orthonormal, any signs),
/// `mass: [n_vertices]` (lumped, >= 0). The autoscale uses all `k` eigenvalues (see
/// [`wks_autoscale`]); the reference passes the first 128.
///
/// Documented deviations from NaN: a channel whose filter sum underflows to 0, or whose mass norm
/// is 0, is returned as zeros.
///
/// Errors ([`SpectralError::InvalidInput`]): shape mismatch, non-finite input, `k < 2`, a
/// degenerate spectrum (see [`wks_autoscale`]), or no eigenvalue above the threshold.
pub fn wks(
    evals: &[f64],
    evecs: MatRef<'_, f64>,
    mass: &[f64],
    params: &WksParams,
) -> Result<Mat<f64>, SpectralError> {
    check_basis(evals, evecs, Some(mass))?;
    let scale = wks_autoscale(evals, params)?;
    let kept: Vec<usize> = (0..evals.len())
        .filter(|&j| evals[j] > params.eval_threshold)
        .collect();
    if kept.is_empty() {
        return Err(SpectralError::InvalidInput(format!(
            "WKS: no eigenvalue above {}",
            params.eval_threshold
        )));
    }
    let log_l: Vec<f64> = kept.iter().map(|&j| evals[j].ln()).collect();
    let inv_two_var = 1.0 / (2.0 * scale.sigma * scale.sigma);
    let n_t = scale.log_energies.len();
    // Filters pre-divided by their sum over k, so the GEMM gives the scaled WKS directly.
    let mut filters = Mat::<f64>::zeros(kept.len(), n_t);
    for (t, &e) in scale.log_energies.iter().enumerate() {
        let mut col = filters.col_mut(t);
        let mut sum = 0.0;
        for (j, &l) in log_l.iter().enumerate() {
            let d = e - l;
            let c = (-d * d * inv_two_var).exp();
            col[j] = c;
            sum += c;
        }
        let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
        for j in 0..col.nrows() {
            col[j] *= inv;
        }
    }
    let mut out = filtered_squares(evecs, &kept, filters.as_ref());
    if params.normalize {
        normalize_columns_mass(&mut out, mass);
    }
    Ok(out)
}
