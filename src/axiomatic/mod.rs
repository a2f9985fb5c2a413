//! The default, weight-free method `axiomatic`: WKS descriptors -> an orientation-aware
//! functional map at small k -> ZoomOut to a large basis -> PDC refinement -> confidences.
//!
//! All stages map source -> target. Internally the functional maps are
//! `fmap_source_from_target` (they pull target functions back to the source), because that is
//! the direction whose point map is `target_from_source`.

pub mod fmap_energy;

use faer::Par;

use crate::cancel::CancelFlag;
use crate::fmap::{ZoomOutParams, zoomout};
use crate::knn::GraphSearchParams;
use crate::matcher::{MatchError, MatchResult, Matcher, polish_target_from_source};
use crate::pdc::GramPrecision;
use crate::pdc::refine::{RefineParams, WarmStart, pdc_refine};
use crate::prepare::PreparedShape;
use crate::spectral::eigen::par_for;
use crate::timing::Timings;
use fmap_energy::{OrientedFmapParams, oriented_fmap, shape_operators};

/// Parameters of [`AxiomaticMatcher`].
#[derive(Clone, Debug)]
pub struct AxiomaticParams {
    pub fmap: OrientedFmapParams,
    /// ZoomOut from `fmap.k` to `zoomout_k_end` in steps of `zoomout_step`.
    pub zoomout_k_end: usize,
    pub zoomout_step: usize,
    /// Intermediate ZoomOut steps on this many area-sampled vertices per shape (None: all).
    pub zoomout_subsample: Option<usize>,
    /// ZoomOut's extra full-resolution projection after the sampled steps (see
    /// [`ZoomOutParams::project_at_full`]). Off by default: it helps anisotropic meshes for one
    /// more full-resolution search, which the pair's time budget does not have
    /// (docs/experiments.md, "Axiomatic ZoomOut").
    pub zoomout_project_at_full: bool,
    /// With `zoomout_project_at_full`: that projection's search against this many area-sampled
    /// source vertices (see [`ZoomOutParams::project_sample`]; None: all).
    pub zoomout_project_sample: Option<usize>,
    /// ZoomOut's final point map among this many area-sampled target vertices (see
    /// [`ZoomOutParams::final_sample`]; None: all), then polished on the full target mesh
    /// (`zoomout_final_polish`). The exhaustive search costs `O(n_s n_t k_end)`; among `m`
    /// samples it is `O(n_s m k_end)` plus the polish, linear in the target's size
    /// (accuracy against the exhaustive search: docs/experiments.md, "Axiomatic ZoomOut").
    pub zoomout_final_sample: Option<usize>,
    /// With `zoomout_final_sample` below the target's vertex count: each match among the
    /// samples is polished into a match among all target vertices by a local search on the
    /// target mesh in ZoomOut's final embedding ([`crate::knn::nearest_neighbors_on_graph`]:
    /// two rings, then downhill along edges), which removes the sampling's quantization for a
    /// few dozen distances per vertex. It cannot recover exact winners in another basin of the
    /// distance than the best sample's. `None`: the sampled matches are kept.
    pub zoomout_final_polish: Option<GraphSearchParams>,
    /// PDC refinement (and confidences). With `refine = false` the confidences still come from
    /// one EM on the ZoomOut map.
    pub refine: bool,
    pub refine_params: RefineParams,
    /// Threads for the per-pair kernels (1 = sequential, 0 = all cores).
    pub threads: usize,
}

impl Default for AxiomaticParams {
    fn default() -> Self {
        Self {
            fmap: OrientedFmapParams::default(),
            zoomout_k_end: 120,
            zoomout_step: 5,
            zoomout_subsample: Some(1000),
            zoomout_project_at_full: false,
            zoomout_project_sample: None,
            zoomout_final_sample: Some(1200),
            zoomout_final_polish: Some(GraphSearchParams::default()),
            refine: true,
            refine_params: axiomatic_refine_params(),
            threads: 1,
        }
    }
}

/// The refinement settings of `axiomatic`: [`RefineParams::default`] with three changes for
/// speed: the f32 block Gram, a warm-started final EM, and every EM capped at `max_iter` 7
/// (6 passes instead of up to 19), about half the refinement time; the measurements behind
/// them are in docs/experiments.md ("Axiomatic refinement").
pub fn axiomatic_refine_params() -> RefineParams {
    let mut params = RefineParams {
        warm_start: WarmStart::Final,
        ..RefineParams::default()
    };
    params.em.max_iter = 7;
    params.em.gram_precision = GramPrecision::F32;
    params
}

/// WKS + oriented functional map + ZoomOut + PDC refinement.
#[derive(Clone, Debug, Default)]
pub struct AxiomaticMatcher {
    pub params: AxiomaticParams,
}

impl AxiomaticMatcher {
    pub fn new(params: AxiomaticParams) -> Self {
        Self { params }
    }
}

impl Matcher for AxiomaticMatcher {
    fn name(&self) -> &str {
        "axiomatic"
    }

    fn match_shapes(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
    ) -> Result<MatchResult, MatchError> {
        let p = &self.params;
        let par: Par = par_for(p.threads);
        let mut timings = Timings::new();

        // 1. Oriented fmap at small k, pulling target functions back to the source.
        let (ops_s, ops_t) = timings.time("fmap_operators", || {
            Ok::<_, MatchError>((
                shape_operators(source, &p.fmap)?,
                shape_operators(target, &p.fmap)?,
            ))
        })?;
        let fmap0 = timings.time("fmap_solve", || {
            oriented_fmap(
                &ops_t,
                &ops_s,
                &target.basis.evals,
                &source.basis.evals,
                &p.fmap,
            )
        })?;
        if cancel.is_cancelled() {
            return Err(MatchError::Cancelled);
        }

        // 2. ZoomOut. With the shapes' roles exchanged, its "source_from_target" is our
        //    target_from_source.
        let k_end = p.zoomout_k_end.min(source.basis.k()).min(target.basis.k());
        let zo = timings.time("zoomout", || {
            zoomout(
                fmap0.as_ref(),
                &target.basis,
                &source.basis,
                &ZoomOutParams {
                    k_end,
                    step: p.zoomout_step,
                    both_directions: false,
                    par,
                    subsample: p.zoomout_subsample,
                    project_at_full: p.zoomout_project_at_full,
                    project_sample: p.zoomout_project_sample,
                    final_sample: p.zoomout_final_sample,
                },
                cancel,
            )
        });
        let mut zo = zo.map_err(MatchError::from_fmap("zoomout"))?;
        if let Some(polish) = &p.zoomout_final_polish
            && p.zoomout_final_sample
                .is_some_and(|m| m < target.n_vertices())
        {
            zo.source_from_target =
                polish_target_from_source(&zo, source, target, polish, par, &mut timings)?;
        }

        // 3. PDC refinement (0 rounds = confidences only).
        let mut refine_params = p.refine_params.clone();
        if !p.refine {
            refine_params.max_rounds = 0;
        }
        let refined = timings
            .time("pdc_refine", || {
                pdc_refine(
                    source,
                    target,
                    &zo.source_from_target,
                    None,
                    &refine_params,
                    par,
                    cancel,
                )
            })
            .map_err(MatchError::from_pdc("pdc_refine"))?;

        crate::matcher::finish_match(
            source,
            target,
            refined,
            crate::matcher::FinalFmap { k: k_end, par },
            timings,
            "axiomatic",
            None,
        )
    }
}
