//! The `learned` method: DiffusionNet features of both shapes -> the reference's test-time
//! inference path ([`crate::fmap::reference_pair`], SPEC section 8) -> ZoomOut of that map (isometric
//! branch; `LearnedParams::zoomout_from`, off for the reference's exact path) -> optional PDC
//! refinement -> confidences from the PDC EM.
//!
//! An *ensemble* of networks (`--weights a,b`; the embedded default is one model) concatenates the
//! members' L2-normalized features, each weighted `1 / sqrt(members)`, so the feature inner
//! products the point maps use are the members' averaged.
//!
//! Directions: `source` = the reference's Y, `target` = X, so the point map is the reference's
//! `p2p` (Y -> X) and, in the evaluation harness (source = Y, target = X), the errors are the
//! reference's. The network (f32, eval mode) runs once per shape content: its features are kept
//! across calls in a bounded cache (`LearnedParams::feature_cache_bytes`, 0 = off).

pub mod adapt;
pub mod auto;
mod evidence;
mod feature_cache;
#[cfg(test)]
mod fixed_matcher;
pub mod orient;
pub mod registry;
mod warm;

use std::path::Path;
use std::sync::Arc;

use candle_core::Device;
use faer::{Mat, Par};

use crate::cancel::CancelFlag;
use crate::features::{DiffusionNet, FeatureError, InputKind, ShapeInputs};
pub use crate::fmap::reference_pair::{
    BasisRef, Branch, PairMaps, normalized_rows, reference_pair,
};
use crate::fmap::{
    WarmSearch, WarmSearchParams, ZoomOutParams, sample_by_area, zoomout_target_from_source,
};
use crate::knn::{GraphSearchParams, VertexGraph};
use crate::matcher::{FirstLook, MatchError, MatchResult, Matcher, polish_target_from_source};
use crate::pdc::refine::{Descriptors, RefineParams, pdc_refine};
use crate::prepare::PreparedShape;
use crate::spectral::eigen::par_for;
use crate::timing::Timings;
pub use adapt::{AdaptParams, AdaptedMatcher};
use feature_cache::{FeatureCache, feature_key};
use warm::warm_searches_fit;
pub use warm::{DEFAULT_ZOOMOUT_WARM, POINTMAP_SEEDS, WARM_MAX_PINCHES};

/// Parameters of [`LearnedMatcher`].
#[derive(Clone, Debug)]
pub struct LearnedParams {
    /// Inference branch; `None` = from the weights: non-isometric for xyz-input weights (the
    /// SMAL checkpoint), isometric otherwise. The DT4D checkpoint's reference setting is
    /// non-isometric too, so pass it explicitly there.
    pub branch: Option<Branch>,
    /// Network input; `None` = from the weights' first layer (3 channels: xyz, else WKS). An
    /// explicit choice that contradicts the weights is an error.
    pub input: Option<InputKind>,
    /// Eigenpairs of the functional map (the reference: 200); clipped to the basis sizes.
    pub k_fmap: usize,
    /// Eigenpairs DiffusionNet diffuses with (the reference: 128).
    pub k_eig: usize,
    /// Spectral upsampling of the network's map (isometric branch): ZoomOut from this many
    /// eigenpairs to `k_fmap` in steps of `zoomout_step`, full resolution. `None`: the
    /// reference's map as is. The reference's `Cxy` fits all 200 eigenpairs to a map whose
    /// high frequencies are noise; restarting lower and growing the basis with the map keeps
    /// the fmap consistent with a point map at every size.
    pub zoomout_from: Option<usize>,
    pub zoomout_step: usize,
    /// ZoomOut's intermediate steps on this many area-sampled vertices per shape, then one
    /// full-resolution projection at `k_fmap` ([`ZoomOutParams::subsample`]; `None`: every
    /// step at full resolution, `O(n_s n_t k)` each).
    pub zoomout_subsample: Option<usize>,
    /// ZoomOut's final point map among this many area-sampled target vertices
    /// ([`ZoomOutParams::final_sample`]), then polished on the target mesh
    /// (`zoomout_final_polish`); `None`: the exhaustive final search.
    pub zoomout_final_sample: Option<usize>,
    /// The polish of a sampled final map ([`crate::fmap::polish_source_from_target`]); `None`:
    /// the sampled matches are kept.
    pub zoomout_final_polish: Option<GraphSearchParams>,
    /// ZoomOut's full-resolution searches warm-started on the target mesh, the first from the
    /// network's map and every later one from the previous step's ([`WarmSearchParams`]):
    /// `O(n_s k)` distances per step instead of the exhaustive `O(n_s n_t k)`. `None`: every
    /// search exhaustive. Ignored when `zoomout_subsample` or `zoomout_final_sample` is set
    /// (that variant searches among samples).
    pub zoomout_warm: Option<WarmSearchParams>,
    /// Run the PDC refinement from the network's map. Off: confidences are the EM posteriors
    /// of the unrefined map (`max_rounds = 0`).
    pub refine: bool,
    /// With `refine` off: refine anyway when the unrefined map's pair quality
    /// ([`crate::quality::PairQuality::score`]) is below this, and keep whichever of the two maps
    /// scores higher. A map that quality flags (a shape missing a part, a partial flip) is where
    /// refinement repairs more than it moves; a good map is left alone, at no cost. `None`: never.
    pub refine_below_quality: Option<f64>,
    /// With the quality gate: also refine from the network's feature argmax map (before the
    /// spectral steps) and keep the best-scoring of the maps. Costs one more refinement on
    /// flagged pairs only.
    pub refine_gate_feature_map: bool,
    /// Refine every pair with a filled hole on either side ([`PreparedShape::n_patch_vertices`])
    /// and keep the refined map, as `refine` does, whatever its quality: around the patches the
    /// spectral steps can swap a region while the quality stays high, so the gate does not see
    /// it (keeping the better-quality map instead kept the swap; `docs/experiments.md`,
    /// "Robustness suite").
    pub refine_patched: bool,
    pub refine_params: RefineParams,
    /// Threads for the per-pair kernels (1 = sequential, 0 = all cores).
    pub threads: usize,
    /// Bytes of per-shape features kept across pairs (0: none; a 5k-vertex shape takes 10 MB).
    pub feature_cache_bytes: u64,
}

/// How the learned method's ZoomOut searches its point maps (`--zoomout-search`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ZoomOutSearch {
    /// [`LearnedParams::zoomout_warm`] = [`DEFAULT_ZOOMOUT_WARM`].
    Warm,
    /// Every point map against every target vertex (`zoomout_warm = None`).
    Exhaustive,
}

/// [`LearnedParams::refine_below_quality`]'s default: below the quality of nearly every
/// benchmark pair's unrefined map, above that of the maps refinement repairs (see
/// `docs/experiments.md`, "Quality-gated refinement").
pub const REFINE_BELOW_QUALITY: f64 = 0.8;

impl Default for LearnedParams {
    fn default() -> Self {
        Self {
            branch: None,
            input: None,
            k_fmap: 200,
            k_eig: 128,
            // Chosen on the held-out training shapes (FAUST_r tr_reg_075..079, SCAPE
            // mesh046..050, 25 pairs each), not on test pairs; see the model card.
            zoomout_from: Some(100),
            zoomout_step: 20,
            // Exhaustive: the sampled variant (3000 samples, final map among 2500) takes 0.7
            // of the time at 5k vertices but costs FAUST_a 2.8 % (docs/experiments.md, "Sampled
            // ZoomOut of learned maps").
            zoomout_subsample: None,
            zoomout_final_sample: None,
            zoomout_final_polish: Some(GraphSearchParams::default()),
            // Every search warm-started, one ring and a walk: on the first 20 FAUST_a test
            // pairs as accurate as the exhaustive searches, for 0.4 of the ZoomOut's time
            // (docs/experiments.md, "Warm-started ZoomOut searches").
            zoomout_warm: Some(DEFAULT_ZOOMOUT_WARM),
            // Off: on the maps of a well-trained model refinement moves more correct matches
            // than it repairs; it repairs weak maps, so the quality gate below runs it where
            // the map looks bad, and `--refine` always (docs/experiments.md, "Refinement of
            // learned maps").
            refine: false,
            refine_below_quality: Some(REFINE_BELOW_QUALITY),
            // Repairs part of what holes break; clean pairs are never gated
            // (docs/experiments.md, "Holes and partial shapes").
            refine_gate_feature_map: true,
            refine_patched: true,
            // Learned maps are mostly right: only matches the deformation cannot explain are
            // re-matched (as accurate as re-matching all, at a fraction of the
            // nearest-neighbour work).
            refine_params: RefineParams {
                rematch_below: Some(0.5),
                ..RefineParams::default()
            },
            threads: 1,
            feature_cache_bytes: 256 << 20,
        }
    }
}

/// Configuration errors of the learned method (raised before any matching).
#[derive(Debug, thiserror::Error)]
pub enum LearnedError {
    #[error("reading weights {path}: {message}")]
    Io { path: String, message: String },
    #[error(transparent)]
    Weights(#[from] FeatureError),
    #[error(
        "ensemble members must share input and output widths: {path} has {in_channels} -> {out_channels}, the first member {first_in} -> {first_out}"
    )]
    EnsembleMismatch {
        path: String,
        in_channels: usize,
        out_channels: usize,
        first_in: usize,
        first_out: usize,
    },
    #[error("an ensemble needs at least one network")]
    EmptyEnsemble,
    #[error(
        "unknown model {name:?}: the shipped models are {known} (`pdcmatch models` lists them)"
    )]
    UnknownModel { name: String, known: String },
    #[error("weights {path} take {in_channels} input channels, which does not fit {input:?} input")]
    InputMismatch {
        path: String,
        in_channels: usize,
        input: InputKind,
    },
}

/// The bytes of a weights file and its model id (the file stem and the first 12 hex digits of
/// the blake3 hash of the bytes).
pub fn read_weights(path: &Path) -> Result<(Vec<u8>, String), LearnedError> {
    let bytes = std::fs::read(path).map_err(|e| LearnedError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "weights".into());
    let model = registry::model_id(&stem, &bytes);
    Ok((bytes, model))
}

/// L2-normalized features of a pair's source and target (`[n_source, d]`, `[n_target, d]`,
/// d = 256 per ensemble member).
type PairFeatures = [Arc<Mat<f64>>; 2];

/// DiffusionNet (one network or an ensemble) + the reference inference path (+ PDC
/// refinement).
#[derive(Debug)]
pub struct LearnedMatcher {
    /// At least one; all take the same input and give features of the same width.
    nets: Vec<DiffusionNet>,
    input: InputKind,
    branch: Branch,
    model: String,
    feature_cache: FeatureCache,
    pub params: LearnedParams,
}

impl LearnedMatcher {
    /// Loads converted reference weights (`pdcmatch_<name>.safetensors`). The model id is the
    /// file stem and the first 12 hex digits of the blake3 hash of the file's bytes.
    pub fn from_safetensors(path: &Path, params: LearnedParams) -> Result<Self, LearnedError> {
        Self::from_safetensors_files(&[path.to_path_buf()], params)
    }

    /// Weights files, an ensemble when more than one (each as in [`Self::from_safetensors`]);
    /// the model id is the members' ids joined by `+`.
    pub fn from_safetensors_files(
        paths: &[std::path::PathBuf],
        params: LearnedParams,
    ) -> Result<Self, LearnedError> {
        let mut nets = Vec::with_capacity(paths.len());
        let mut ids = Vec::with_capacity(paths.len());
        for path in paths {
            let (bytes, model) = read_weights(path)?;
            nets.push(DiffusionNet::from_safetensors_bytes(
                &bytes,
                &path.display().to_string(),
                &Device::Cpu,
            )?);
            ids.push(model);
        }
        let origins: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
        Self::from_nets(nets, ids.join("+"), &origins, params)
    }

    /// From an already built network (tests, training). `origin` only labels errors.
    pub fn from_net(
        net: DiffusionNet,
        model: String,
        origin: &Path,
        params: LearnedParams,
    ) -> Result<Self, LearnedError> {
        Self::from_nets(vec![net], model, &[origin.display().to_string()], params)
    }

    /// From built networks, an ensemble when more than one (`origins[i]` labels member i in
    /// errors).
    pub fn from_nets(
        nets: Vec<DiffusionNet>,
        model: String,
        origins: &[String],
        params: LearnedParams,
    ) -> Result<Self, LearnedError> {
        let first = nets.first().ok_or(LearnedError::EmptyEnsemble)?.config();
        let (first_in, first_out) = (first.in_channels, first.out_channels);
        let origin = |i: usize| {
            origins
                .get(i)
                .cloned()
                .unwrap_or_else(|| format!("member {i}"))
        };
        for (i, net) in nets.iter().enumerate().skip(1) {
            let c = net.config();
            if (c.in_channels, c.out_channels) != (first_in, first_out) {
                return Err(LearnedError::EnsembleMismatch {
                    path: origin(i),
                    in_channels: c.in_channels,
                    out_channels: c.out_channels,
                    first_in,
                    first_out,
                });
            }
        }
        let in_channels = first_in;
        let auto = if in_channels == 3 {
            InputKind::Xyz
        } else {
            InputKind::Wks
        };
        let input = params.input.unwrap_or(auto);
        if input != auto {
            return Err(LearnedError::InputMismatch {
                path: origin(0),
                in_channels,
                input,
            });
        }
        let branch = params.branch.unwrap_or(match input {
            InputKind::Xyz => Branch::NonIsometric,
            InputKind::Wks => Branch::Isometric,
        });
        Ok(Self {
            nets,
            input,
            branch,
            model,
            feature_cache: FeatureCache::new(params.feature_cache_bytes),
            params,
        })
    }

    pub fn model(&self) -> &str {
        &self.model
    }

    pub fn branch(&self) -> Branch {
        self.branch
    }

    pub fn input(&self) -> InputKind {
        self.input
    }

    /// Networks whose features are concatenated (1: a single model).
    pub fn n_members(&self) -> usize {
        self.nets.len()
    }

    /// [`Self::features`] through the per-shape cache.
    fn cached_features(&self, shape: &PreparedShape) -> Result<Arc<Mat<f64>>, MatchError> {
        let key = feature_key(shape, self.params.k_eig);
        self.feature_cache
            .get_or_compute(key, || self.features(shape))
    }

    /// L2-normalized DiffusionNet features `[n, 256 * members]` of one shape: the members'
    /// L2-normalized features side by side, each scaled by `1 / sqrt(members)` so that every
    /// row keeps unit norm and inner products are the members' averaged.
    pub fn features(&self, shape: &PreparedShape) -> Result<Mat<f64>, MatchError> {
        let invalid = |e: FeatureError| MatchError::InvalidInput(format!("features: {e}"));
        let k_eig = self.params.k_eig.min(shape.basis.k());
        let inputs =
            ShapeInputs::from_prepared(shape, k_eig, self.input, &Device::Cpu).map_err(invalid)?;
        let in_channels = inputs.features.dims().get(1).copied().unwrap_or(0);
        let expected = self.nets[0].config().in_channels;
        if in_channels != expected {
            return Err(MatchError::InvalidInput(format!(
                "the shape's {:?} input has {in_channels} channels, the network takes {expected}",
                self.input
            )));
        }
        let failed = |e: candle_core::Error| MatchError::InvalidInput(format!("features: {e}"));
        let mut members = Vec::with_capacity(self.nets.len());
        for net in &self.nets {
            let f = net.forward(&inputs, false).map_err(invalid)?;
            let (n, d) = f.dims2().map_err(failed)?;
            let values = f
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(failed)?;
            if values.iter().any(|v| !v.is_finite()) {
                return Err(MatchError::Numerical {
                    stage: "features",
                    message: "non-finite network output".into(),
                });
            }
            members.push(
                normalized_rows(&values, n, d)
                    .map_err(|e| MatchError::InvalidInput(e.to_string()))?,
            );
        }
        if members.len() == 1 {
            return Ok(members.swap_remove(0));
        }
        let (n, d) = (members[0].nrows(), members[0].ncols());
        let scale = 1.0 / (members.len() as f64).sqrt();
        Ok(Mat::from_fn(n, d * members.len(), |i, j| {
            members[j / d][(i, j % d)] * scale
        }))
    }

    /// The reference path on two prepared shapes without refinement (exposed for parity
    /// tests): features, hard argmax, `Cxy`, point map. Records the stage timings in `timings`.
    pub fn pair_maps(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        timings: &mut Timings,
        cancel: &CancelFlag,
    ) -> Result<PairMaps, MatchError> {
        self.pair_maps_and_features(source, target, timings, cancel)
            .map(|(maps, _)| maps)
    }

    /// [`Self::pair_maps`] and both shapes' L2-normalized features
    /// (`[n_source, 256]`, `[n_target, 256]`).
    fn pair_maps_and_features(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        timings: &mut Timings,
        cancel: &CancelFlag,
    ) -> Result<(PairMaps, PairFeatures), MatchError> {
        let f_s = timings.time("features_source", || self.cached_features(source))?;
        if cancel.is_cancelled() {
            return Err(MatchError::Cancelled);
        }
        let f_t = timings.time("features_target", || self.cached_features(target))?;
        if cancel.is_cancelled() {
            return Err(MatchError::Cancelled);
        }
        let par: Par = par_for(self.params.threads);
        let k = self
            .params
            .k_fmap
            .min(source.basis.k())
            .min(target.basis.k());
        // With a warm-started ZoomOut to follow, the first point map starts from the feature
        // argmax too: ZoomOut re-fits it from 100 eigenpairs anyway.
        let pointmap_search = self
            .params
            .zoomout_from
            .and(self.warm_search(source, target));
        // A second start per source vertex, its nearest among area-sampled target vertices,
        // catches the feature argmax's outliers (a local search from them stays in their basin).
        let seeds = pointmap_search
            .as_ref()
            .map(|_| sample_by_area(&target.basis, POINTMAP_SEEDS, 0x5EED_F00D));
        let maps = reference_pair(
            f_s.as_ref().as_ref(),
            f_t.as_ref().as_ref(),
            BasisRef {
                evecs: source.basis.evecs.as_ref(),
                evecs_t_mass: source.basis.evecs_t_mass.as_ref(),
            },
            BasisRef {
                evecs: target.basis.evecs.as_ref(),
                evecs_t_mass: target.basis.evecs_t_mass.as_ref(),
            },
            k,
            self.branch,
            pointmap_search.as_ref().map(|w| (w, seeds.as_deref())),
            par,
            timings,
        )
        .map_err(|e| MatchError::InvalidInput(format!("learned pair: {e}")))?;
        Ok((maps, [f_s, f_t]))
    }
}

impl Matcher for LearnedMatcher {
    fn name(&self) -> &str {
        "learned"
    }

    fn model_id(&self) -> Option<String> {
        Some(self.model.clone())
    }

    fn min_eigenpairs(&self) -> usize {
        self.params.k_eig
    }

    fn match_shapes(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
    ) -> Result<MatchResult, MatchError> {
        self.run(source, target, cancel, true)
            .map(|look| look.result)
    }

    fn first_look(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
    ) -> Result<FirstLook, MatchError> {
        self.run(source, target, cancel, false)
    }
}

impl LearnedMatcher {
    /// The warm-started point-map searches of this pair (ZoomOut's, and the first point map's
    /// when a ZoomOut follows), searched on the target mesh: `None` when the settings ask for
    /// exhaustive or sampled searches or the pair does not suit them ([`warm_searches_fit`]).
    fn warm_search<'a>(
        &self,
        source: &PreparedShape,
        target: &'a PreparedShape,
    ) -> Option<WarmSearch<'a>> {
        let p = &self.params;
        let sampled = p.zoomout_subsample.is_some() || p.zoomout_final_sample.is_some();
        p.zoomout_warm
            .filter(|_| !sampled && warm_searches_fit(source, target))
            .map(|params| WarmSearch {
                graph: VertexGraph::new(target.laplacian.symbolic()),
                params,
            })
    }

    /// The match, with the quality-gated refinement when `gated` (else the result says whether
    /// the gate would have left it as it is).
    fn run(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
        gated: bool,
    ) -> Result<FirstLook, MatchError> {
        let p = &self.params;
        let par = par_for(p.threads);
        let mut timings = Timings::new();
        let (maps, [f_s, f_t]) =
            self.pair_maps_and_features(source, target, &mut timings, cancel)?;
        if cancel.is_cancelled() {
            return Err(MatchError::Cancelled);
        }
        let k = maps.cxy.nrows();
        let initial = match (p.zoomout_from, self.branch) {
            (Some(k_start), Branch::Isometric) => {
                let zoomout_params = ZoomOutParams {
                    k_end: k,
                    step: p.zoomout_step,
                    both_directions: false,
                    par,
                    subsample: p.zoomout_subsample,
                    project_at_full: true,
                    project_sample: None,
                    final_sample: p.zoomout_final_sample,
                };
                // The searched points are the target's vertices.
                let warm = self.warm_search(source, target);
                let mut zo = timings
                    .time("zoomout", || {
                        zoomout_target_from_source(
                            &maps.target_from_source,
                            &source.basis,
                            &target.basis,
                            k_start.min(k),
                            &zoomout_params,
                            warm.as_ref(),
                            cancel,
                        )
                    })
                    .map_err(MatchError::from_fmap("zoomout"))?;
                if let Some(polish) = &p.zoomout_final_polish
                    && p.zoomout_final_sample
                        .is_some_and(|m| m < target.n_vertices())
                {
                    zo.source_from_target =
                        polish_target_from_source(&zo, source, target, polish, par, &mut timings)?;
                }
                zo.source_from_target
            }
            _ => maps.target_from_source,
        };
        let descriptors = Descriptors {
            source: f_s.as_ref().as_ref(),
            target: f_t.as_ref().as_ref(),
        };
        let run = |rounds: Option<usize>, timings: &mut Timings, stage: &'static str| {
            let mut refine_params = p.refine_params.clone();
            if let Some(r) = rounds {
                refine_params.max_rounds = r;
            }
            timings
                .time(stage, || {
                    pdc_refine(
                        source,
                        target,
                        &initial,
                        Some(descriptors),
                        &refine_params,
                        par,
                        cancel,
                    )
                })
                .map_err(MatchError::from_pdc(stage))
        };
        // Without refinement the EM only scores the map: its posteriors are the confidences.
        // A pair with a filled hole is always refined (see `LearnedParams::refine_patched`).
        let patched = source.n_patch_vertices() > 0 || target.n_patch_vertices() > 0;
        let refine = p.refine || (patched && p.refine_patched);
        let (rounds, stage) = if refine {
            (None, "pdc_refine")
        } else {
            (Some(0), "confidence_em")
        };
        let refined = run(rounds, &mut timings, stage)?;
        // The documented fmap of the result is the one induced by the final map; without
        // ZoomOut and refinement (and for the non-isometric branch) that differs from the
        // reference's Cxy only through p2p vs pyx, so it is recomputed rather than reused.
        let finish = |refined, timings| {
            let mut result = crate::matcher::finish_match(
                source,
                target,
                refined,
                crate::matcher::FinalFmap { k, par },
                timings,
                "learned",
                Some(self.model.clone()),
            )?;
            result.feature_evidence = Some(evidence::feature_evidence(
                f_s.as_ref().as_ref(),
                f_t.as_ref().as_ref(),
                &maps.pyx,
                &result.target_from_source,
            ));
            Ok::<_, MatchError>(result)
        };
        let result = finish(refined, timings)?;
        let complete = |result| FirstLook {
            result,
            complete: true,
        };
        let Some(threshold) = p.refine_below_quality.filter(|_| !refine) else {
            return Ok(complete(result));
        };
        let quality = |r: &MatchResult| r.quality_score(source, target);
        let before = quality(&result);
        if before >= threshold {
            return Ok(complete(result));
        }
        if !gated {
            return Ok(FirstLook {
                result,
                complete: false,
            });
        }
        let mut timings = result.timings.clone();
        let refined = run(None, &mut timings, "pdc_refine_gated")?;
        let candidate = finish(refined, timings)?;
        let mut best = if quality(&candidate) > before {
            candidate
        } else {
            let mut kept = result;
            kept.timings = candidate.timings;
            kept
        };
        // A map that quality flags may have gone wrong in the spectral steps (on a shape with
        // holes the two bases differ most); the network's own feature argmax is a second
        // start for the refinement, and the better-scoring result is kept.
        if p.refine_gate_feature_map {
            let mut timings = best.timings.clone();
            let refined = timings
                .time("pdc_refine_features", || {
                    pdc_refine(
                        source,
                        target,
                        &maps.pyx,
                        Some(descriptors),
                        &p.refine_params,
                        par,
                        cancel,
                    )
                })
                .map_err(MatchError::from_pdc("pdc_refine_features"))?;
            let alt = finish(refined, timings)?;
            if quality(&alt) > quality(&best) {
                best = alt;
            } else {
                best.timings = alt.timings;
            }
        }
        Ok(complete(best))
    }
}
