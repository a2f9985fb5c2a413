//! The reference's `norm2`: each point set is centred by its own mean and divided by its RMS
//! radius, so the EM's fixed constants (uniform density `1/a` with `a = 0.05`, the `s2 > 1e-8`
//! floor, `lambda = 10`) always act on unit-scale data.

use faer::{Mat, MatRef};

use super::{PdcError, check_finite};

/// `p_normalized = (p - center) / scale` for every row `p` of a point set.
#[derive(Clone, Debug, PartialEq)]
pub struct NormTransform {
    /// `[d]`: the mean of the original points.
    pub center: Vec<f64>,
    /// RMS radius `sqrt(mean_i ||p_i - center||^2)` of the original points (> 0).
    pub scale: f64,
}

impl NormTransform {
    /// Maps original points `[m, d]` into normalized units.
    pub fn apply(&self, p: MatRef<'_, f64>) -> Mat<f64> {
        Mat::from_fn(p.nrows(), p.ncols(), |i, j| {
            (p[(i, j)] - self.center[j]) / self.scale
        })
    }

    /// Maps normalized points `[m, d]` back to original units, e.g. the deformed source
    /// `X_n + U W` into target units with the target's transform.
    pub fn invert(&self, p: MatRef<'_, f64>) -> Mat<f64> {
        Mat::from_fn(p.nrows(), p.ncols(), |i, j| {
            p[(i, j)] * self.scale + self.center[j]
        })
    }
}

/// Output of [`norm2`].
#[derive(Clone, Debug)]
pub struct Normalized {
    /// `[n, d]`: normalized source points.
    pub x: Mat<f64>,
    /// `[n, d]`: normalized target points.
    pub y: Mat<f64>,
    pub x_transform: NormTransform,
    pub y_transform: NormTransform,
}

/// Centres `p: [m, d]` by its mean and divides by its RMS radius.
///
/// Errors: empty input, non-finite entries, or all points coincident (zero radius).
pub fn normalize_points(p: MatRef<'_, f64>) -> Result<(Mat<f64>, NormTransform), PdcError> {
    let (m, d) = p.shape();
    if m == 0 || d == 0 {
        return Err(PdcError::ShapeMismatch(format!(
            "point set is {m}x{d}, need at least one point and one coordinate"
        )));
    }
    check_finite(p, "points")?;
    let center: Vec<f64> = (0..d)
        .map(|j| (0..m).map(|i| p[(i, j)]).sum::<f64>() / m as f64)
        .collect();
    let mut sq = 0.0;
    for (j, c) in center.iter().enumerate() {
        for i in 0..m {
            let v = p[(i, j)] - c;
            sq += v * v;
        }
    }
    let scale = (sq / m as f64).sqrt();
    if !(scale > 0.0 && scale.is_finite()) {
        return Err(PdcError::Degenerate(format!(
            "RMS radius of the point set is {scale}"
        )));
    }
    let t = NormTransform { center, scale };
    Ok((t.apply(p), t))
}

/// The reference `norm2(X, Y)`: normalizes the source `x: [n, d]` and the target `y: [m, d]`
/// independently (each by its own mean and RMS radius) and returns both transforms.
pub fn norm2(x: MatRef<'_, f64>, y: MatRef<'_, f64>) -> Result<Normalized, PdcError> {
    if x.ncols() != y.ncols() {
        return Err(PdcError::ShapeMismatch(format!(
            "source has {} coordinates, target {}",
            x.ncols(),
            y.ncols()
        )));
    }
    let (xn, x_transform) = normalize_points(x)?;
    let (yn, y_transform) = normalize_points(y)?;
    Ok(Normalized {
        x: xn,
        y: yn,
        x_transform,
        y_transform,
    })
}
