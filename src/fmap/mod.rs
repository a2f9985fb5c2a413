//! Functional maps: the regularized least-squares solve, conversions between point maps and
//! functional maps, ZoomOut refinement, and the reference's test-time pair path from two
//! shapes' features ([`reference_pair`], used by the learned method and the trainer's
//! validation).
//!
//! Naming is by direction:
//! - `fmap_target_from_source: [k_t, k_s]` maps spectral coefficients of a function on the source
//!   to coefficients on the target (`g = Phi_t C a` transports `f = Phi_s a`). The reference's
//!   `Cxy` is `fmap_target_from_source` with X = source, Y = target.
//! - `source_from_target: [n_t]`: for each target vertex, the matched source vertex. The
//!   reference's `p2p` (Y -> X, length N_Y) is `source_from_target` with X = source.
//! - `target_from_source: [n_s]`: for each source vertex, the matched target vertex.
//!
//! A point map `source_from_target` pulls functions back: `f_t = f_s[source_from_target]`, so the
//! fmap it induces is `Phi_t^+ Phi_s[source_from_target]`, with `Phi^+ = Phi^T M`.
//!
//! Every function works in f64 with memory `O((n_s + n_t) k)` plus one nearest-neighbour block;
//! no `n_s x n_t` matrix is ever formed.

mod convert;
pub mod reference_pair;
mod sample;
mod solve;
mod warm_search;
mod zoomout;

pub use convert::{
    fmap_from_pointmap, source_from_target_by_features, source_from_target_from_fmap,
    target_from_source_by_pushforward, target_from_source_from_fmap,
};
pub use sample::sample_by_area;
pub use solve::{
    FmapRegularizer, FmapSolveParams, laplacian_mask, regularized_fmap, resolvent_mask,
    spectral_descriptors,
};
pub use warm_search::{WarmSearch, WarmSearchParams};
pub use zoomout::{
    ZoomOutParams, ZoomOutResult, polish_source_from_target, zoomout, zoomout_target_from_source,
};

use crate::knn::KnnError;

/// Errors of the functional-map layer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FmapError {
    /// Two inputs whose sizes must agree do not (the message names them and their shapes).
    #[error("shape mismatch: {0}")]
    ShapeMismatch(String),
    /// A parameter is out of range (negative lambda, zero step, k larger than the basis...).
    #[error("invalid parameter: {0}")]
    InvalidParameter(String),
    /// A point map refers to a vertex that does not exist.
    #[error("point map entry {position} = {value} is out of range (n = {n})")]
    IndexOutOfRange {
        position: usize,
        value: u32,
        n: usize,
    },
    /// The per-row normal matrix `A A^T + lambda diag(D_i)` is not numerically positive
    /// definite (e.g. fewer descriptors than basis functions and a zero mask entry).
    #[error("row {row} of the fmap solve is not positive definite")]
    NotPositiveDefinite { row: usize },
    /// Non-finite values in an input.
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    #[error(transparent)]
    Knn(#[from] KnnError),
    #[error("cancelled")]
    Cancelled,
}

/// `Err(ShapeMismatch)` unless `got == want`, naming `what` in the message.
pub(crate) fn expect_dim(what: &str, got: usize, want: usize) -> Result<(), FmapError> {
    if got == want {
        Ok(())
    } else {
        Err(FmapError::ShapeMismatch(format!(
            "{what} is {got}, expected {want}"
        )))
    }
}
