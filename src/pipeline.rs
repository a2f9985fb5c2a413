//! The per-pair matcher: two prepared shapes in, a dense correspondence with per-vertex
//! confidences out. The CLI, evaluation, training and the server all call [`Matcher`].

use faer::Mat;
use thiserror::Error;

use crate::cancel::CancelFlag;
use crate::prepare::PreparedShape;
use crate::timing::Timings;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum MatchError {
    #[error("cancelled")]
    Cancelled,
    #[error("invalid input: {0}")]
    InvalidInput(String),
    #[error("numerical failure in {stage}: {message}")]
    Numerical {
        stage: &'static str,
        message: String,
    },
}

/// A dense correspondence from `source` to `target`.
#[derive(Clone, Debug)]
pub struct MatchResult {
    /// `[n_source]`: for each source vertex, the matched target vertex (0-based, the caller's
    /// own vertex order).
    pub target_from_source: Vec<u32>,
    /// `[n_source]` in `[0, 1]`: how consistent the match of each source vertex is with one
    /// smooth deformation (the PDC posterior).
    pub confidence: Vec<f64>,
    /// `[k_target, k_source]`: maps spectral coefficients of functions on the source to the
    /// target (the reference's `Cxy` with X = source).
    pub fmap_target_from_source: Mat<f64>,
    /// `[n_source]`: the source deformed onto the target, in the target's normalized frame,
    /// when the method computes one.
    pub deformed_source: Option<Vec<[f64; 3]>>,
    pub timings: Timings,
    /// Method name (`axiomatic`, `learned`, ...) and the model identifier if weights are used.
    pub method: String,
    pub model: Option<String>,
}

/// A matching method. Implementations must check `cancel` inside long loops.
pub trait Matcher: Send + Sync {
    fn name(&self) -> &str;

    fn match_shapes(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
    ) -> Result<MatchResult, MatchError>;
}
