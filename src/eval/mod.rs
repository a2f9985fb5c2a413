//! Evaluation harness: benchmark layouts, the reference's geodesic error, PCK/AUC, confidence
//! quality metrics, JSON reports and a PCK plot.
//!
//! # Direction convention
//! The reference evaluates a benchmark pair `(X, Y)` with a point map `p2p: Y -> X` (for every
//! vertex of Y a vertex of X) and measures on X:
//! `err_l = d_X(X.vts[l], p2p[Y.vts[l]])`.
//! Our [`crate::matcher::Matcher`] maps **source -> target** (`target_from_source`), so for the
//! pair `(X, Y)` the harness matches **source = Y, target = X** and computes
//! `err_l = d_target(corr_target[l], target_from_source[corr_source[l]])`.
//! Every [`report::PairReport`] names its `source` and `target` explicitly.
//!
//! # Units
//! `d_X` is the all-pairs Dijkstra distance on the undirected mesh edge graph of X (Euclidean
//! edge lengths in f64, stored as f32 like the reference's `dist` matrices) after X is normalized
//! exactly as the pipeline does ([`crate::mesh::normalize`]: centre on the vertex mean, divide by
//! `sqrt(area * (1 + 1e-8))`). Errors are in these unit-area units; the report's
//! `mean_geodesic_error*` fields are multiplied by 100 (the papers' unit), PCK thresholds are
//! not.
//!
//! # Unreachable landmarks
//! When the target has several connected components, the matched vertex can be unreachable
//! from the truth vertex on the edge graph (`d_X` infinite). Such a landmark is scored as the
//! **largest finite geodesic distance from its truth vertex** (as if the match were as far as
//! possible on the truth vertex's own component), in the same unit-area units as every other
//! error, and counted: [`report::PairReport::unreachable_landmarks`] per pair,
//! [`report::EvalReport::unreachable_landmarks`] in total (details in [`landmark_errors`]). No
//! error, mean, PCK or AUC is ever infinite.
//!
//! # Which pairs
//! All ordered pairs of a split (below), or the pairs of a pair file in file order
//! ([`pairs`]); either may be cut to the first `limit`. The report's `pairs_from` says which.
//!
//! # Parity with the reference
//! Pair order, split membership, PCK thresholds `linspace(0, 0.20, 40)`, `AUC =
//! trapz(pck, linspace(0, 1, 40))` and the mean over the concatenation of all landmarks of all
//! pairs (self-pairs included) follow `metrics/geodist_metric.py` and `datasets/shape_dataset.py`
//! of the reference (SPEC sections 9 and 11).

pub mod dataset;
pub mod geodesic_error;
pub mod landmark_errors;
pub mod metrics;
pub mod pairs;
pub mod plot;
pub mod protocol;
pub mod report;
pub mod signals;

use std::path::{Path, PathBuf};

use thiserror::Error;

use crate::matcher::MatchError;
use crate::mesh::MeshError;
use crate::prepare::PrepareError;
use crate::spectral::SpectralError;

pub use dataset::{BenchmarkSet, Correspondence, ShapeEntry, Split};
pub use geodesic_error::{DistanceCache, DistanceRows};
pub use landmark_errors::{LandmarkErrors, landmark_errors, pair_errors};
pub use metrics::{DecileStat, auc, error_by_confidence_decile, mean, pck, pck_thresholds};
pub use pairs::{PairFileError, PairList, PairOrigin, parse_pair_file};
pub use plot::{Axes, write_line_plot, write_pck_plot};
pub use protocol::{Protocol, ProtocolError, reference_adapt_steps};
pub use report::{
    EvalReport, MatcherScores, PairReport, StageMs, UNREACHABLE_RULE, run_evaluation, run_pair_list,
};

/// Everything that can go wrong while evaluating. File-derived problems name the file (and the
/// line where there is one).
#[derive(Debug, Error)]
pub enum EvalError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{path}:{line}: {message}")]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("benchmark layout {dir}: {message}")]
    Layout { dir: PathBuf, message: String },
    #[error("{path}: {source}")]
    Mesh { path: PathBuf, source: MeshError },
    #[error("preparing {shape}: {source}")]
    Prepare { shape: String, source: PrepareError },
    #[error("matching source {source_shape} -> target {target_shape}: {error}")]
    Match {
        source_shape: String,
        target_shape: String,
        error: MatchError,
    },
    #[error("geodesic distances of {shape}: {source}")]
    Geodesic {
        shape: String,
        source: SpectralError,
    },
    #[error(transparent)]
    Pairs(#[from] PairFileError),
    #[error("invalid input: {0}")]
    InvalidInput(String),
    #[error("cancelled")]
    Cancelled,
}

impl EvalError {
    pub(crate) fn io(path: &Path, e: impl std::fmt::Display) -> Self {
        EvalError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        }
    }
}
