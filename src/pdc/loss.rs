//! The reference deformation loss (`losses/deform_loss.py`, SPEC section 5).

use faer::MatRef;

use super::PdcError;

/// Variant of [`deform_loss`] (the reference's `'full'`, `'noP'`, `'noOutlier'`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum DeformLossKind {
    /// `weight * D * (n - sum P) / sum P`.
    Full,
    /// `weight * D`.
    NoP,
    /// `weight * (n - sum P) / sum P`.
    NoOutlier,
}

/// `D = sum_i P_i ||a_i - b_i||_2` with `a = deformed: [n, d]` (`X_n + U W` from the EM),
/// `b = y: [n, d]` (`Y_n`) and `P = posteriors: [n]`, combined as [`DeformLossKind`] says and
/// multiplied by `weight` (2.0 for FAUST/SCAPE training, 0.1 for SMAL/DT4D).
///
/// Note the reference's `(n - sum P) / sum P` has no `1/n` (SPEC discrepancy 5). Errors on
/// mismatched shapes, non-finite values, or `sum P <= 0` for the kinds that divide by it.
pub fn deform_loss(
    deformed: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    posteriors: &[f64],
    kind: DeformLossKind,
    weight: f64,
) -> Result<f64, PdcError> {
    let (n, d) = deformed.shape();
    if y.shape() != (n, d) || posteriors.len() != n {
        return Err(PdcError::ShapeMismatch(format!(
            "deformed is {n}x{d}, y is {}x{}, posteriors has {}",
            y.nrows(),
            y.ncols(),
            posteriors.len()
        )));
    }
    let mut dist = 0.0;
    let mut sum_p = 0.0;
    for (i, &p) in posteriors.iter().enumerate() {
        let sq: f64 = (0..d)
            .map(|c| {
                let v = deformed[(i, c)] - y[(i, c)];
                v * v
            })
            .sum();
        dist += p * sq.sqrt();
        sum_p += p;
    }
    if !(dist.is_finite() && sum_p.is_finite()) {
        return Err(PdcError::NonFinite(format!(
            "deform loss inputs give D = {dist}, sum P = {sum_p}"
        )));
    }
    let outlier_ratio = || {
        if sum_p > 0.0 {
            Ok((n as f64 - sum_p) / sum_p)
        } else {
            Err(PdcError::Degenerate(format!(
                "sum of posteriors is {sum_p}"
            )))
        }
    };
    Ok(weight
        * match kind {
            DeformLossKind::Full => dist * outlier_ratio()?,
            DeformLossKind::NoP => dist,
            DeformLossKind::NoOutlier => outlier_ratio()?,
        })
}
