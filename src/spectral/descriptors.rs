//! Spectral point descriptors from a Laplace-Beltrami eigenbasis: the wave kernel signature
//! ([`wks`], exactly the reference's `compute_wks_autoscale`) and the heat kernel signature
//! ([`hks`]).
//!
//! Both are `[n_vertices, n_channels]` matrices of the form `(phi .* phi) C`, where `phi` is the
//! `[n_vertices, k]` eigenvector matrix and `C` a `[k, n_channels]` spectral filter bank, so each
//! is a single GEMM. Both depend on the eigenvectors only through `phi_k(n)^2` and are therefore
//! exactly invariant to eigenvector signs.

mod hks;
mod wks;

pub use hks::{HksParams, hks, hks_auto};
pub use wks::{WKS_EVAL_THRESHOLD, WksParams, WksScale, wks, wks_autoscale};

use faer::{Accum, Mat, MatRef};

use super::SpectralError;

/// Shape and finiteness checks shared by the descriptors.
fn check_basis(
    evals: &[f64],
    evecs: MatRef<'_, f64>,
    mass: Option<&[f64]>,
) -> Result<(), SpectralError> {
    if evals.len() != evecs.ncols() {
        return Err(SpectralError::InvalidInput(format!(
            "{} eigenvalues but {} eigenvector columns",
            evals.len(),
            evecs.ncols()
        )));
    }
    if let Some(m) = mass {
        if m.len() != evecs.nrows() {
            return Err(SpectralError::InvalidInput(format!(
                "mass has {} entries but the eigenvectors have {} rows",
                m.len(),
                evecs.nrows()
            )));
        }
        if m.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return Err(SpectralError::InvalidInput(
                "mass must be finite and non-negative".into(),
            ));
        }
    }
    if evals.iter().any(|v| !v.is_finite()) {
        return Err(SpectralError::InvalidInput(
            "eigenvalues must be finite".into(),
        ));
    }
    Ok(())
}

/// `out = (phi[:, cols] .* phi[:, cols]) filters`, `filters: [cols.len(), n_channels]`.
fn filtered_squares(evecs: MatRef<'_, f64>, cols: &[usize], filters: MatRef<'_, f64>) -> Mat<f64> {
    let n = evecs.nrows();
    let sq = Mat::from_fn(n, cols.len(), |i, j| {
        let v = evecs[(i, cols[j])];
        v * v
    });
    let mut out = Mat::<f64>::zeros(n, filters.ncols());
    faer::linalg::matmul::matmul(
        out.as_mut(),
        Accum::Replace,
        sq.as_ref(),
        filters,
        1.0,
        faer::get_global_parallelism(),
    );
    out
}

/// Divides every column by its mass-weighted L2 norm `sqrt(sum_n m_n x[n, t]^2)`.
///
/// A column whose norm is zero (or not finite) is set to zero: the reference would produce
/// NaN there, and a NaN channel would poison every downstream layer.
fn normalize_columns_mass(x: &mut Mat<f64>, mass: &[f64]) {
    for t in 0..x.ncols() {
        let mut col = x.col_mut(t);
        let mut s = 0.0;
        for (i, m) in mass.iter().enumerate() {
            s += m * col[i] * col[i];
        }
        let norm = s.sqrt();
        if norm > 0.0 && norm.is_finite() {
            let inv = 1.0 / norm;
            for i in 0..col.nrows() {
                col[i] *= inv;
            }
        } else {
            for i in 0..col.nrows() {
                col[i] = 0.0;
            }
        }
    }
}

/// `|evals|` sorted ascending (NaN-free by [`check_basis`]).
fn sorted_abs(evals: &[f64]) -> Vec<f64> {
    let mut ev: Vec<f64> = evals.iter().map(|v| v.abs()).collect();
    ev.sort_by(f64::total_cmp);
    ev
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_column_stays_zero() {
        let mut x = Mat::from_fn(3, 2, |i, j| if j == 0 { i as f64 + 1.0 } else { 0.0 });
        normalize_columns_mass(&mut x, &[1.0, 1.0, 1.0]);
        assert!((x[(0, 0)] - 1.0 / 14f64.sqrt()).abs() < 1e-15);
        assert!((0..3).all(|i| x[(i, 1)] == 0.0));
    }
}
