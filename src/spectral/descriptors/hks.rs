//! Heat kernel signature (Sun, Ovsjanikov, Guibas 2009).

use faer::{Mat, MatRef};

use super::{SpectralError, check_basis, filtered_squares, normalize_columns_mass, sorted_abs};

/// Parameters of [`hks_auto`]: log-spaced times between `4 ln 10 / lambda_max` and
/// `4 ln 10 / lambda_1`, as in Sun et al.
#[derive(Clone, Debug, PartialEq)]
pub struct HksParams {
    /// Number of diffusion times (output channels).
    pub n_times: usize,
    /// Divide each column by the heat trace `sum_k exp(-lambda_k t)` (pyFM `scaled=True`). Since
    /// the eigenvectors are M-orthonormal, the scaled column integrates to 1 over the surface,
    /// which removes the dependence of the magnitude on `t`.
    pub heat_trace_scaled: bool,
    /// Divide each column by its mass-weighted L2 norm (as WKS). Applied after the heat-trace
    /// scaling; makes channels comparable across meshes of different resolution and area.
    pub mass_normalize: bool,
}

impl Default for HksParams {
    fn default() -> Self {
        Self {
            n_times: 16,
            heat_trace_scaled: false,
            mass_normalize: false,
        }
    }
}

impl HksParams {
    /// `n_times` times, log-spaced from `4 ln 10 / lambda_max` to `4 ln 10 / lambda_1`, where
    /// `lambda_1` and `lambda_max` are the second-smallest and the largest of `|evals|` (the
    /// smallest is the constant mode, ~0).
    ///
    /// Errors: fewer than 2 eigenvalues, non-finite values, `lambda_1 == 0`, `n_times == 0`.
    pub fn times(&self, evals: &[f64]) -> Result<Vec<f64>, SpectralError> {
        if evals.len() < 2 || self.n_times == 0 {
            return Err(SpectralError::InvalidInput(format!(
                "HKS times need >= 2 eigenvalues and n_times > 0 (got {} and {})",
                evals.len(),
                self.n_times
            )));
        }
        if evals.iter().any(|v| !v.is_finite()) {
            return Err(SpectralError::InvalidInput(
                "eigenvalues must be finite".into(),
            ));
        }
        let ev = sorted_abs(evals);
        let (lo, hi) = (ev[1], ev[ev.len() - 1]);
        if lo <= 0.0 {
            return Err(SpectralError::InvalidInput(
                "HKS times need a positive second eigenvalue".into(),
            ));
        }
        let c = 4.0 * std::f64::consts::LN_10;
        let (a, b) = ((c / hi).ln(), (c / lo).ln());
        Ok(crate::stats::linspace(a, b, self.n_times)
            .into_iter()
            .map(f64::exp)
            .collect())
    }
}

/// Heat kernel signature `hks[n, t] = sum_k exp(-lambda_k t_t) phi_k(n)^2`,
/// `[n_vertices, times.len()]`, over all `k` eigenpairs.
///
/// Inputs: `evals: [k]` (negative values, i.e. solver noise, are clamped to 0), `evecs:
/// [n_vertices, k]` (any signs), `times: [T]` (finite, >= 0). With `mass: Some([n_vertices])`
/// each column is divided by its mass-weighted L2 norm (zero columns stay zero); with `None`
/// the raw signature is returned, which is positive and non-increasing in `t`.
pub fn hks(
    evals: &[f64],
    evecs: MatRef<'_, f64>,
    mass: Option<&[f64]>,
    times: &[f64],
) -> Result<Mat<f64>, SpectralError> {
    check_basis(evals, evecs, mass)?;
    if times.iter().any(|t| !t.is_finite() || *t < 0.0) {
        return Err(SpectralError::InvalidInput(
            "HKS times must be finite and >= 0".into(),
        ));
    }
    let filters = Mat::from_fn(evals.len(), times.len(), |k, t| {
        (-evals[k].max(0.0) * times[t]).exp()
    });
    let cols: Vec<usize> = (0..evals.len()).collect();
    let mut out = filtered_squares(evecs, &cols, filters.as_ref());
    if let Some(m) = mass {
        normalize_columns_mass(&mut out, m);
    }
    Ok(out)
}

/// HKS at the times of [`HksParams::times`], with the optional scalings of `params`.
/// `mass: [n_vertices]` is required only for `mass_normalize`.
pub fn hks_auto(
    evals: &[f64],
    evecs: MatRef<'_, f64>,
    mass: Option<&[f64]>,
    params: &HksParams,
) -> Result<Mat<f64>, SpectralError> {
    let times = params.times(evals)?;
    let mut out = hks(evals, evecs, None, &times)?;
    if params.heat_trace_scaled {
        for (t, &time) in times.iter().enumerate() {
            let trace: f64 = evals.iter().map(|l| (-l.max(0.0) * time).exp()).sum();
            // The trace is >= exp(-lambda_max t) > 0 at these times; guard underflow anyway.
            let inv = if trace > 0.0 { 1.0 / trace } else { 0.0 };
            let mut col = out.col_mut(t);
            for i in 0..col.nrows() {
                col[i] *= inv;
            }
        }
    }
    if params.mass_normalize {
        let m = mass.ok_or_else(|| {
            SpectralError::InvalidInput("HKS mass_normalize requires mass".into())
        })?;
        check_basis(evals, evecs, Some(m))?;
        normalize_columns_mass(&mut out, m);
    }
    Ok(out)
}
