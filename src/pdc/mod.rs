//! Probabilistic deformation consistency (PDC): the paper's linear EM in the spectral basis.
//!
//! Pipeline position: a point map `Pi` pulls target positions back onto the source vertices
//! (`Y = Pi verts_y`, one target point per source vertex). [`norm2`] centres and scales both
//! point sets as the reference does, then [`pdc_em`] fits a smooth deformation
//! `X + U W` (`U: [n, k]` Laplace-Beltrami eigenvectors of the source) with a Gaussian/uniform
//! mixture, so that every correspondence gets a posterior `p_i` of being an inlier.
//! [`deform_loss`] turns the result into the reference's deformation loss, and [`auroc`]
//! scores posteriors against known inlier labels.
//!
//! Everything is `O(n k^2)` time and `O(n k)` memory: the reference's dense `n x n` `diag(P)`
//! is never formed (`U^T P U = U^T (p .* U)`).

pub mod calibration;
pub mod confidence;
mod em;
pub(crate) mod gram;
mod loss;
mod norm;
pub mod refine;

pub use em::{
    EmParams, EmResult, EmStart, EmTrace, GAMMA_CLAMP, GramPrecision, StopReason, pdc_em,
    pdc_em_from,
};
pub use loss::{DeformLossKind, deform_loss};
pub use norm::{NormTransform, Normalized, norm2, normalize_points};

use thiserror::Error;

/// Errors of the PDC EM and its helpers.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PdcError {
    #[error("shape mismatch: {0}")]
    ShapeMismatch(String),
    #[error("non-finite input: {0}")]
    NonFinite(String),
    #[error("invalid parameter: {0}")]
    InvalidParams(String),
    #[error("degenerate input: {0}")]
    Degenerate(String),
    #[error("singular M-step system in pass {pass}: {detail}")]
    Singular { pass: usize, detail: String },
    #[error("cancelled")]
    Cancelled,
}

/// Checks that every entry of `m` is finite; `what` names the argument in the error.
pub(crate) fn check_finite(m: faer::MatRef<'_, f64>, what: &str) -> Result<(), PdcError> {
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            let v = m[(i, j)];
            if !v.is_finite() {
                return Err(PdcError::NonFinite(format!("{what}[{i}, {j}] = {v}")));
            }
        }
    }
    Ok(())
}
