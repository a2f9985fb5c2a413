//! The per-pair matcher: two prepared shapes in, a dense correspondence with per-vertex
//! confidences out. This module is the vocabulary every method implements ([`Matcher`],
//! [`MatchResult`], [`MatchError`], the common tail [`finish_match`]); the methods themselves
//! live in [`crate::axiomatic`] and [`crate::learned`], the factory that names them in
//! [`crate::methods`], and front ends call [`crate::assemble::match_inputs`].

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

impl MatchError {
    /// The error of a functional-map stage: cancellation stays cancellation, anything else is a
    /// numerical failure of `stage`.
    pub(crate) fn from_fmap(stage: &'static str) -> impl Fn(crate::fmap::FmapError) -> Self {
        move |e| match e {
            crate::fmap::FmapError::Cancelled => MatchError::Cancelled,
            other => MatchError::Numerical {
                stage,
                message: other.to_string(),
            },
        }
    }

    /// The same for a PDC stage.
    pub(crate) fn from_pdc(stage: &'static str) -> impl Fn(crate::pdc::PdcError) -> Self {
        move |e| match e {
            crate::pdc::PdcError::Cancelled => MatchError::Cancelled,
            other => MatchError::Numerical {
                stage,
                message: other.to_string(),
            },
        }
    }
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
    /// `[k_source, k_target]`: the functional map induced by `target_from_source`: a function
    /// `g = Phi_t b` on the target pulled back to the source (`g` composed with the map) has
    /// source coefficients `C b`, with `C = Phi_s^+ Phi_t[target_from_source]`. For an
    /// evaluation pair (X, Y) with source = Y this is the reference's `Cxy`.
    pub fmap_source_from_target: Mat<f64>,
    /// `[n_source]`: the source deformed onto the target, in the target's normalized frame,
    /// when the method computes one.
    pub deformed_source: Option<Vec<[f64; 3]>>,
    pub timings: Timings,
    /// The pair-level verdict, filled in by [`crate::assemble::match_inputs`] (a method's own
    /// result has `None`).
    pub quality: Option<crate::quality::PairQuality>,
    /// What was done with each side's connected components, filled in by
    /// [`crate::assemble::match_inputs`].
    pub components: Option<ComponentsMatched>,
    /// Method name (`axiomatic`, `learned`, ...) and the model identifier if weights are used.
    pub method: String,
    pub model: Option<String>,
    /// With `model: auto`: every model that was run and the pair quality of its map, in run
    /// order (`model` is the one kept). Empty otherwise.
    pub model_candidates: Vec<ModelCandidate>,
    /// What the method's own features say about its map of the source's main part (methods with
    /// learned features; `None` otherwise), for the calibrated confidence; main-part vertex
    /// order, so not expanded to the caller's vertices with `target_from_source`.
    pub feature_evidence: Option<crate::pdc::confidence::FeatureEvidence>,
}

/// The model name that runs every shipped model per pair and keeps the best-scoring map.
pub const AUTO_MODEL: &str = "auto";

/// One model `model: auto` ran, and how its map scored.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct ModelCandidate {
    /// The model id (as `model` reports it).
    pub model: String,
    /// The pair quality score of its map, in `[0, 1]`.
    pub quality: f64,
}

impl MatchResult {
    /// The pair quality score ([`crate::quality::pair_quality`] with the default weights) of
    /// this result as a match of the main parts of `source` onto `target`: how methods that
    /// choose between maps (the quality gate, `auto`, the orientation search) compare them.
    pub fn quality_score(&self, source: &PreparedShape, target: &PreparedShape) -> f64 {
        crate::quality::pair_quality(
            source,
            target,
            &self.target_from_source,
            &self.confidence,
            self.fmap_source_from_target.as_ref(),
            &crate::quality::QualityWeights::default(),
        )
        .score
    }
}

/// A matching method. Implementations must check `cancel` inside long loops.
pub trait Matcher: Send + Sync {
    fn name(&self) -> &str;

    /// The id of the model this matcher runs (`MatchResult::model`), `None` for weight-free
    /// methods and for matchers that choose among models per pair.
    fn model_id(&self) -> Option<String> {
        None
    }

    /// The fewest eigenpairs per shape this method runs with (the learned method diffuses with
    /// `k_eig` of them).
    fn min_eigenpairs(&self) -> usize {
        1
    }

    fn match_shapes(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
    ) -> Result<MatchResult, MatchError>;

    /// The match without the stages a method runs only when its own map looks poor (the
    /// learned method's quality-gated refinement), and whether that is already the full
    /// [`Matcher::match_shapes`] result. `model: auto` compares models by their first looks and
    /// finishes only the one it keeps. Default: the full match.
    fn first_look(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
    ) -> Result<FirstLook, MatchError> {
        self.match_shapes(source, target, cancel)
            .map(|result| FirstLook {
                result,
                complete: true,
            })
    }
}

/// [`Matcher::first_look`]'s result.
#[derive(Clone, Debug)]
pub struct FirstLook {
    pub result: MatchResult,
    /// `false`: [`Matcher::match_shapes`] would do more on this pair (and may return another
    /// map).
    pub complete: bool,
}

/// What was done with each side's components (vertex counts of the caller's input).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, utoipa::ToSchema)]
pub struct ComponentsMatched {
    /// Source vertices on its main part, matched intrinsically by the method.
    pub source_main_vertices: usize,
    /// Source vertices of other components, carried into place and matched in space.
    pub source_carried_vertices: usize,
    /// Source vertices of other components (islands) carried.
    pub source_carried_components: usize,
    /// Source vertices that no face uses (confidence 0).
    pub source_unreferenced_vertices: usize,
    /// Target vertices on its main part (the only ones main-part matches can land on).
    pub target_main_vertices: usize,
    /// Target vertices off its main part (reachable by carried vertices only).
    pub target_other_vertices: usize,
    /// Source vertices whose match landed on a patch of a hole of the target, read back on
    /// the hole's rim: most have no counterpart on the target (their confidence says so).
    pub matched_into_target_holes: usize,
}

/// A method's ZoomOut result with the roles exchanged (ZoomOut's source is our `target`, so
/// its `source_from_target` is our `target_from_source`), its sampled final map polished on
/// the target mesh ([`crate::fmap::polish_source_from_target`]); timed as `zoomout_polish`.
pub fn polish_target_from_source(
    zo: &crate::fmap::ZoomOutResult,
    source: &PreparedShape,
    target: &PreparedShape,
    polish: &crate::knn::GraphSearchParams,
    par: faer::Par,
    timings: &mut Timings,
) -> Result<Vec<u32>, MatchError> {
    timings
        .time("zoomout_polish", || {
            crate::fmap::polish_source_from_target(
                zo,
                &target.basis,
                &source.basis,
                crate::knn::VertexGraph::new(target.laplacian.symbolic()),
                polish,
                par,
            )
        })
        .map_err(MatchError::from_fmap("zoomout_polish"))
}

/// The result's functional map in [`finish_match`]: on the first `k` eigenpairs, its GEMM with
/// `par`.
#[derive(Clone, Copy, Debug)]
pub struct FinalFmap {
    pub k: usize,
    pub par: faer::Par,
}

/// The common tail of every method: the functional map induced by the final map (first `k`
/// eigenpairs), confidence 0 for unreferenced source vertices (they carry no surface, so their
/// match means nothing), and the [`MatchResult`].
pub fn finish_match(
    source: &PreparedShape,
    target: &PreparedShape,
    refined: crate::pdc::refine::Refined,
    FinalFmap { k, par }: FinalFmap,
    mut timings: Timings,
    method: &str,
    model: Option<String>,
) -> Result<MatchResult, MatchError> {
    let fmap = timings
        .time("fmap_final", || {
            crate::fmap::fmap_from_pointmap(
                &refined.target_from_source,
                target.basis.evecs.as_ref().subcols(0, k),
                source.basis.evecs_t_mass.as_ref().subrows(0, k),
                par,
            )
        })
        .map_err(|e| MatchError::Numerical {
            stage: "fmap_final",
            message: e.to_string(),
        })?;
    let mut confidence = refined.confidence;
    for (i, c) in confidence.iter_mut().enumerate() {
        if source.basis.evecs.row(i).iter().all(|&v| v == 0.0) {
            *c = 0.0;
        }
    }
    Ok(MatchResult {
        target_from_source: refined.target_from_source,
        confidence,
        fmap_source_from_target: fmap,
        deformed_source: Some(refined.deformed_source),
        timings,
        quality: None,
        components: None,
        method: method.into(),
        model,
        model_candidates: Vec::new(),
        feature_evidence: None,
    })
}
