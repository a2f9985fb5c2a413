//! The methods a caller can name and the one factory that builds them: [`Method`], the
//! caller's [`MatcherOptions`], [`matcher_for`], and [`PrepareParams::for_method`], the
//! per-shape preparation every front end (CLI, evaluation, service) derives from its method.

use std::path::PathBuf;

use thiserror::Error;

use std::sync::Arc;

use crate::learned::LearnedMatcher;
use crate::learned::orient::{Orientation, PrincipalFrames};
use crate::learned::registry::{MODELS, ModelChoice};
use crate::matcher::Matcher;
use crate::prepare::{PrepareParams, PreparedShape};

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
    #[error("--model names a shipped model and --weights a file: give one of them (got both)")]
    ModelAndWeights,
    #[error(
        "method {method} needs at least {needed} eigenpairs per shape, got k = {k}: raise k \
         (--k, PDCMATCH_K or the request's k)"
    )]
    TooFewEigenpairs {
        method: String,
        needed: usize,
        k: usize,
    },
    #[error(transparent)]
    Learned(#[from] crate::learned::LearnedError),
}

impl PrepareParams {
    /// What to prepare per shape for `matcher` with `k` eigenpairs (`threads`: the
    /// eigensolver's). The one derivation every front end uses: `k_descriptor` (WKS, the
    /// network's spectral diffusion) is clamped to `k`, and a `k` below the method's
    /// [`Matcher::min_eigenpairs`] is refused.
    pub fn for_method(
        matcher: &dyn Matcher,
        k: usize,
        threads: usize,
    ) -> Result<Self, MatcherError> {
        let needed = matcher.min_eigenpairs().max(1);
        if k < needed {
            return Err(MatcherError::TooFewEigenpairs {
                method: matcher.name().to_string(),
                needed,
                k,
            });
        }
        let mut p = PrepareParams::default();
        p.eigen.k = k;
        p.eigen.threads = threads;
        p.k_descriptor = p.k_descriptor.min(k);
        Ok(p)
    }
}

/// The LRU weight of a prepared shape: its own bytes and what the methods memoize in it on
/// first use ([`crate::store::memory::Weigher`]).
pub fn shape_bytes_with_memos(shape: &PreparedShape) -> u64 {
    crate::store::shape_bytes(shape) + crate::axiomatic::fmap_energy::memo_bytes(shape)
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
    /// How its point maps are searched (`learned` only; default
    /// [`crate::learned::ZoomOutSearch::Warm`]).
    pub zoomout_search: Option<crate::learned::ZoomOutSearch>,
    /// Threads of the per-pair kernels (1 = sequential, 0 = all cores / the caller's pool).
    pub threads: usize,
    /// Bytes of per-shape network features the learned method keeps across pairs (`None`:
    /// [`crate::learned::LearnedParams::feature_cache_bytes`]); the service carves it out of
    /// `--cache-bytes` so one flag bounds both caches.
    pub feature_cache_bytes: Option<u64>,
    /// Which shipped model the learned method runs (`--model`; not with `--weights`).
    pub model: ModelChoice,
    /// How xyz-input models see the inputs' orientation (`--orientation`; WKS models are
    /// intrinsic and ignore it). `None`: [`Orientation::Gated`].
    pub orientation: Option<Orientation>,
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
            if options.model != ModelChoice::Default {
                return Err(MatcherError::NotApplicable {
                    option: "--model (the axiomatic method has no model)",
                });
            }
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
            let orient = |m: LearnedMatcher| oriented(m, options.orientation);
            Ok(match (weights, options.model) {
                ([], ModelChoice::Default) => orient(LearnedMatcher::embedded(params)?),
                ([], ModelChoice::Named(m)) => orient(LearnedMatcher::registered(m, params)?),
                ([], ModelChoice::Auto) => {
                    let members = MODELS
                        .iter()
                        .map(|m| {
                            LearnedMatcher::registered(m, params.clone())
                                .map(|m| Arc::from(orient(m)))
                        })
                        .collect::<Result<Vec<Arc<dyn Matcher>>, _>>()?;
                    Box::new(crate::learned::auto::AutoMatcher::new(
                        members,
                        crate::learned::auto::AutoParams::default(),
                    )?)
                }
                (files, ModelChoice::Default) => {
                    orient(LearnedMatcher::from_safetensors_files(files, params)?)
                }
                (_, _) => return Err(MatcherError::ModelAndWeights),
            })
        }
    }
}

/// `matcher`, in the principal frames of both shapes when it takes xyz input and
/// `orientation` asks for it.
fn oriented(matcher: LearnedMatcher, orientation: Option<Orientation>) -> Box<dyn Matcher> {
    use crate::learned::orient::GATE_QUALITY;
    match (matcher.input(), orientation.unwrap_or_default()) {
        (crate::features::InputKind::Wks, _) | (_, Orientation::AsGiven) => Box::new(matcher),
        (_, Orientation::Principal) => Box::new(PrincipalFrames::new(Arc::new(matcher), None)),
        (_, Orientation::Gated) => {
            Box::new(PrincipalFrames::new(Arc::new(matcher), Some(GATE_QUALITY)))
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
    use crate::learned::registry::{RegisteredModel, default_model};
    let params = learned_params(options);
    let shipped = |m: &RegisteredModel| (m.bytes.into(), m.origin(), m.id());
    let (bytes, origin, model): (std::sync::Arc<[u8]>, String, String) = match weights {
        [_, ..] if options.model != ModelChoice::Default => {
            return Err(MatcherError::ModelAndWeights);
        }
        [w] => {
            let (bytes, model) = crate::learned::read_weights(w)?;
            (bytes.into(), w.display().to_string(), model)
        }
        [_, _, ..] => {
            return Err(MatcherError::NotApplicable {
                option: "test-time adaptation of an ensemble (--adapt with several --weights)",
            });
        }
        [] => match options.model {
            ModelChoice::Default => shipped(default_model()),
            ModelChoice::Named(m) => shipped(m),
            ModelChoice::Auto => {
                return Err(MatcherError::NotApplicable {
                    option: "test-time adaptation with --model auto (adapt one named model)",
                });
            }
        },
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
    if options.zoomout_search == Some(crate::learned::ZoomOutSearch::Exhaustive) {
        params.zoomout_warm = None;
    }
    params.refine_params.em.threads = options.threads;
    if let Some(bytes) = options.feature_cache_bytes {
        params.feature_cache_bytes = bytes;
    }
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
