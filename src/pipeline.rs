//! The per-pair matcher: two prepared shapes in, a dense correspondence with per-vertex
//! confidences out. The CLI, evaluation, training and the server all call [`Matcher`].

use std::path::PathBuf;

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
    pub components: Option<crate::assemble::ComponentsMatched>,
    /// Method name (`axiomatic`, `learned`, ...) and the model identifier if weights are used.
    pub method: String,
    pub model: Option<String>,
}

/// A matching method. Implementations must check `cancel` inside long loops.
pub trait Matcher: Send + Sync {
    fn name(&self) -> &str;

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
}

/// The matching methods a caller can pick by name.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Weight-free: WKS, oriented functional map, ZoomOut, PDC refinement.
    Axiomatic,
    /// The default: DiffusionNet features (the embedded model, or `--weights`) -> the
    /// reference's inference path -> PDC confidences (refinement with `--refine`).
    #[default]
    Learned,
}

/// Why a matcher could not be built from the caller's choices.
#[derive(Debug, Error)]
pub enum MatcherError {
    #[error("method axiomatic takes no weights (got {0})")]
    UnexpectedWeights(String),
    #[error("{option} applies to the learned method only")]
    NotApplicable { option: &'static str },
    #[error(transparent)]
    Learned(#[from] crate::learned::LearnedError),
}

/// The caller's choices for [`matcher_for`]; `None` = the method's default.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MatcherOptions {
    /// PDC refinement (default: on for `axiomatic`, off for `learned`).
    pub refine: Option<bool>,
    /// ZoomOut of the network's map (`learned` only; default on,
    /// [`crate::learned::LearnedParams::zoomout_from`]). Off: the reference's exact path.
    pub zoomout: Option<bool>,
    /// Its start size (`learned` only; default 100); ignored when `zoomout` is `Some(false)`.
    pub zoomout_from: Option<usize>,
    /// Threads of the per-pair kernels (1 = sequential, 0 = all cores / the caller's pool).
    pub threads: usize,
}

/// The matcher for `method` (`weights`: the weights files of a learned method, one model or,
/// with several, an ensemble; the embedded model when empty; rejected for the weight-free
/// method).
pub fn matcher_for(
    method: Method,
    weights: &[PathBuf],
    options: &MatcherOptions,
) -> Result<Box<dyn Matcher>, MatcherError> {
    match (method, weights) {
        (Method::Axiomatic, [w, ..]) => {
            Err(MatcherError::UnexpectedWeights(w.display().to_string()))
        }
        (Method::Axiomatic, []) => {
            if options.zoomout.is_some() || options.zoomout_from.is_some() {
                // Axiomatic always runs ZoomOut: it is how its small fmap becomes a point map.
                return Err(MatcherError::NotApplicable {
                    option: "--zoomout / --no-zoomout / --zoomout-from",
                });
            }
            Ok(Box::new(axiomatic(
                options
                    .refine
                    .unwrap_or(crate::axiomatic::AxiomaticParams::default().refine),
                options.threads,
            )))
        }
        (Method::Learned, weights) => {
            let params = learned_params(options);
            let matcher = match weights {
                [] => crate::learned::LearnedMatcher::embedded(params)?,
                files => crate::learned::LearnedMatcher::from_safetensors_files(files, params)?,
            };
            Ok(Box::new(matcher))
        }
    }
}

/// The learned method with per-pair test-time adaptation ([`crate::learned::adapt`]) of one
/// model: the weights file in `weights`, or when empty the embedded model (the adaptation
/// adapts a single network; an ensemble is refused).
pub fn adapted_matcher_for(
    weights: &[PathBuf],
    options: &MatcherOptions,
    adapt: crate::learned::AdaptParams,
) -> Result<Box<dyn Matcher>, MatcherError> {
    use crate::learned::embedded::{MODEL_BYTES, MODEL_NAME, ORIGIN, model_id};
    let params = learned_params(options);
    let (bytes, origin, model): (std::sync::Arc<[u8]>, String, String) = match weights {
        [w] => {
            let (bytes, model) = crate::learned::read_weights(w)?;
            (bytes.into(), w.display().to_string(), model)
        }
        [_, _, ..] => {
            return Err(MatcherError::NotApplicable {
                option: "test-time adaptation of an ensemble (--adapt with several --weights)",
            });
        }
        [] => (
            MODEL_BYTES.into(),
            ORIGIN.to_string(),
            model_id(MODEL_NAME, MODEL_BYTES),
        ),
    };
    Ok(Box::new(crate::learned::AdaptedMatcher::new(
        bytes, &origin, &model, params, adapt,
    )?))
}

/// The learned method's defaults with the caller's choices.
fn learned_params(options: &MatcherOptions) -> crate::learned::LearnedParams {
    let mut params = crate::learned::LearnedParams {
        threads: options.threads,
        ..Default::default()
    };
    params.refine = options.refine.unwrap_or(params.refine);
    if options.refine == Some(false) {
        // An explicit --no-refine means never, not "only when the map looks bad".
        params.refine_below_quality = None;
    }
    if options.zoomout == Some(false) {
        params.zoomout_from = None;
    } else if let Some(k_start) = options.zoomout_from {
        params.zoomout_from = Some(k_start);
    }
    params.refine_params.em.threads = options.threads;
    params
}

fn axiomatic(refine: bool, threads: usize) -> crate::axiomatic::AxiomaticMatcher {
    let mut params = crate::axiomatic::AxiomaticParams {
        refine,
        threads,
        ..Default::default()
    };
    params.refine_params.em.threads = threads;
    crate::axiomatic::AxiomaticMatcher::new(params)
}

/// The default method of this build (axiomatic: needs no weights, so it cannot fail).
pub fn default_matcher() -> Box<dyn Matcher> {
    Box::new(axiomatic(true, 1))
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
    })
}
