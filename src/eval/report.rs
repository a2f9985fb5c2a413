//! Evaluation reports (JSON via serde) and the [`run_evaluation`] driver.

use std::collections::HashMap;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use super::EvalError;
use super::dataset::{BenchmarkSet, Split, paired_landmarks};
use super::geodesic_error::{DistanceCache, DistanceRows};
use super::landmark_errors::landmark_errors;
use super::metrics::{self, DecileStat};
use super::pairs::{PairList, PairOrigin};
use crate::cancel::CancelFlag;
use crate::matcher::{MatchError, MatchResult, Matcher};
use crate::mesh::{normalize, read_mesh_file};
use crate::prepare::{PrepareError, PrepareParams, PreparedShape, prepare_bytes};
use crate::spectral::SpectralError;
use crate::timing::Timings;

/// A pair counts as bad for [`EvalReport::quality_auroc_bad_pairs`] when its mean geodesic
/// error (x100) is above this.
pub const BAD_PAIR_ERROR: f64 = 10.0;

/// A landmark counts as correct for [`EvalReport::confidence_auroc`] when its error is below this
/// (normalized units, i.e. 5 in the papers' x100 unit).
pub const CONFIDENCE_POSITIVE_ERROR: f64 = 0.05;

/// [`EvalReport::unreachable_rule`]: how a landmark whose match lies on another connected
/// component of the target is scored (see [`super::landmark_errors`]).
pub const UNREACHABLE_RULE: &str = "a landmark whose matched vertex cannot be reached from its \
     truth vertex on the target's edge graph (another connected component) is scored as the \
     largest finite geodesic distance from that truth vertex on the unit-area target";

/// Ordered `stage -> milliseconds`, serialized as a JSON object in stage order (unlike a map
/// type, it keeps the pipeline's stage order when read back).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StageMs(pub Vec<(String, f64)>);

impl StageMs {
    fn add(&mut self, stage: &str, ms: f64) {
        match self.0.iter_mut().find(|(s, _)| s == stage) {
            Some((_, v)) => *v += ms,
            None => self.0.push((stage.to_string(), ms)),
        }
    }
    fn scaled(&self, factor: f64) -> Self {
        StageMs(
            self.0
                .iter()
                .map(|(s, v)| (s.clone(), v * factor))
                .collect(),
        )
    }
    pub fn get(&self, stage: &str) -> Option<f64> {
        self.0.iter().find(|(s, _)| s == stage).map(|(_, v)| *v)
    }
}

impl From<&Timings> for StageMs {
    fn from(t: &Timings) -> Self {
        StageMs(t.0.clone())
    }
}

impl Serialize for StageMs {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            map.serialize_entry(k, v)?;
        }
        map.end()
    }
}

impl<'de> Deserialize<'de> for StageMs {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = StageMs;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a map of stage name to milliseconds")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut m: A,
            ) -> Result<StageMs, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = m.next_entry::<String, f64>()? {
                    out.push((k, v));
                }
                Ok(StageMs(out))
            }
        }
        deserializer.deserialize_map(V)
    }
}

/// One evaluated pair. The benchmark pair `(X, Y)` is matched with source = Y, target = X.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairReport {
    /// Y: the shape whose vertices are mapped.
    pub source: String,
    /// X: the shape mapped onto, on which the error is measured.
    pub target: String,
    pub n_landmarks: usize,
    /// Landmarks of this pair scored by the unreachable rule ([`UNREACHABLE_RULE`]); they are
    /// included in `n_landmarks` and in the means.
    #[serde(default)]
    pub unreachable_landmarks: usize,
    /// Mean over this pair's landmarks, x100 (papers' unit).
    pub mean_geodesic_error: f64,
    pub auc: f64,
    /// Pair-level scores the matcher reports, next to each other (see [`MatcherScores`]).
    #[serde(flatten)]
    pub scores: MatcherScores,
    /// The matcher's per-stage timings for this pair.
    pub timings_ms: StageMs,
}

/// What the matcher itself says about one pair, from its [`MatchResult`], ground truth unused.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MatcherScores {
    /// Mean per-vertex confidence over the **scored source landmark vertices** (`Y.vts[l]`,
    /// one term per landmark, the same population as the errors and
    /// [`EvalReport::confidence_auroc`]); `None` when the matcher gives no confidences (or a
    /// non-finite mean).
    #[serde(default)]
    pub mean_confidence: Option<f64>,
    /// The pair-level verdict of the match ([`crate::quality`]); `None` when the score is not
    /// finite.
    #[serde(default)]
    pub quality: Option<crate::quality::PairQuality>,
    /// With `--model auto`: the model kept for this pair and each model run with its quality.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub model_candidates: Vec<crate::matcher::ModelCandidate>,
}

impl MatcherScores {
    /// The scores of `result` with `corr_source` the source landmark vertices (range-checked by
    /// the caller: `confidence` is empty or `[n_source]`).
    fn of(result: &MatchResult, corr_source: &[u32]) -> Self {
        let conf: Vec<f64> = corr_source
            .iter()
            .filter_map(|&s| result.confidence.get(s as usize).copied())
            .collect();
        MatcherScores {
            mean_confidence: (!conf.is_empty() && conf.len() == corr_source.len())
                .then(|| metrics::mean(&conf))
                .filter(|m| m.is_finite()),
            quality: result.quality.filter(|q| {
                [
                    q.score,
                    q.mean_confidence,
                    q.coverage,
                    q.orthogonality_residual,
                ]
                .iter()
                .all(|v| v.is_finite())
            }),
            model: (!result.model_candidates.is_empty())
                .then(|| result.model.clone())
                .flatten(),
            model_candidates: result.model_candidates.clone(),
        }
    }
}

/// The result of evaluating one method on one split of one set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub set: String,
    /// The split whose pairs ran; `all` when they came from a pair file (any shape of the set
    /// may be named there).
    pub split: Split,
    /// Where the pairs came from: `all ordered pairs of <split>` or `file: <path>`.
    #[serde(default)]
    pub pairs_from: String,
    pub method: String,
    pub model: Option<String>,
    /// How pairs map: documents the direction for readers of the JSON.
    pub convention: String,
    pub n_pairs: usize,
    pub n_landmark_errors: usize,
    /// Landmarks (of all pairs) scored by the unreachable rule, included in every mean.
    #[serde(default)]
    pub unreachable_landmarks: usize,
    /// [`UNREACHABLE_RULE`].
    #[serde(default)]
    pub unreachable_rule: String,
    /// Mean over all landmarks of all pairs (self-pairs included, as the reference), **x100**.
    pub mean_geodesic_error: f64,
    /// The same over pairs with source != target, x100; `None` when every pair is a self-pair.
    pub mean_geodesic_error_non_self: Option<f64>,
    /// `trapz(pck, linspace(0, 1, 40))` over all landmarks.
    pub auc: f64,
    /// Normalized units (not x100): `linspace(0, 0.20, 40)`.
    pub pck_thresholds: Vec<f64>,
    pub pck: Vec<f64>,
    /// AUROC of the per-landmark confidence (of the source landmark vertex) for "error <
    /// [`CONFIDENCE_POSITIVE_ERROR`]"; `None` when the matcher gives no confidences or every
    /// landmark falls in one class.
    pub confidence_auroc: Option<f64>,
    /// AUROC of the pair quality (low score = bad) for pairs whose mean error is above
    /// [`BAD_PAIR_ERROR`] (x100); `None` unless there are pairs on both sides.
    #[serde(default)]
    pub quality_auroc_bad_pairs: Option<f64>,
    pub confidence_positive_error: f64,
    /// Errors in normalized units (not x100) by confidence decile; empty without confidences.
    pub confidence_deciles: Vec<DecileStat>,
    /// Mean per pair: `prepare.<stage>` = preparation time of all shapes / n_pairs (each shape
    /// is prepared once), then the matcher's stages averaged over pairs.
    pub timings_ms: StageMs,
    /// Mean preparation time per prepared shape, by stage.
    pub prepare_timings_ms_per_shape: StageMs,
    pub n_shapes_prepared: usize,
    /// Wall time of preparation plus matching, divided by n_pairs (distances excluded).
    pub seconds_per_pair: f64,
    /// Wall time spent computing or loading geodesic distance rows (evaluation only).
    pub geodesic_seconds: f64,
    pub pairs: Vec<PairReport>,
}

/// Maps a cancellation anywhere below to [`EvalError::Cancelled`].
fn prepare_err(shape: &str, e: PrepareError) -> EvalError {
    match e {
        PrepareError::Spectral(SpectralError::Cancelled) => EvalError::Cancelled,
        source => EvalError::Prepare {
            shape: shape.to_string(),
            source,
        },
    }
}

/// Reads and prepares `name` once; later calls reuse the in-memory shape. Returns the wall ms.
fn ensure_prepared(
    set: &BenchmarkSet,
    name: &str,
    params: &PrepareParams,
    cancel: &CancelFlag,
    prepared: &mut HashMap<String, PreparedShape>,
) -> Result<f64, EvalError> {
    if prepared.contains_key(name) {
        return Ok(0.0);
    }
    let entry = set
        .shape(name)
        .ok_or_else(|| EvalError::InvalidInput(format!("{}: no shape {name}", set.name)))?;
    let t = Instant::now();
    let bytes = std::fs::read(&entry.mesh_path).map_err(|e| EvalError::io(&entry.mesh_path, e))?;
    let shape = prepare_bytes(&bytes, entry.mesh_path.to_str(), params, cancel)
        .map_err(|e| prepare_err(name, e))?;
    prepared.insert(name.to_string(), shape);
    Ok(t.elapsed().as_secs_f64() * 1e3)
}

/// A target's distance rows, its landmark vertices and how its vertices were welded.
struct TargetRows {
    rows: DistanceRows,
    /// `[n_landmarks]`: the target's landmark vertices (welded, when `weld_to` is set).
    landmarks: Vec<u32>,
    /// `[n]`: the vertex each target vertex was welded to for the distances, when welding
    /// joined components ([`crate::mesh::components::components`]); `None`: as read.
    weld_to: Option<Vec<u32>>,
}

/// Distance rows of target `name` at its landmark vertices, with those landmarks.
///
/// The distances use the mesh as read (normalized with [`normalize`]), not the prepared mesh:
/// validation drops degenerate faces, whose edges the reference's distance graph still has.
/// Bitwise-equal vertices are welded first when that joins components, exactly as `prepare`
/// does (an unwelded export, a triangle soup, is one surface), so its edge graph is that
/// surface's; landmark and matched vertices are then measured at their welded vertex.
fn target_rows(
    set: &BenchmarkSet,
    name: &str,
    params: &PrepareParams,
    cache: &DistanceCache,
    cancel: &CancelFlag,
) -> Result<TargetRows, EvalError> {
    let entry = set
        .shape(name)
        .ok_or_else(|| EvalError::InvalidInput(format!("{}: no shape {name}", set.name)))?;
    let (mesh, _) =
        read_mesh_file(&entry.mesh_path, &params.limits).map_err(|source| EvalError::Mesh {
            path: entry.mesh_path.clone(),
            source,
        })?;
    let (mut mesh, _) = normalize(&mesh);
    let mut landmarks = entry.correspondence.landmarks(mesh.n_vertices(), name)?;
    let parts = crate::mesh::components::components(&mesh);
    let weld_to = (parts.welded > 0).then_some(parts.weld_to);
    if let Some(w) = &weld_to {
        let at = |v: u32| w.get(v as usize).copied().unwrap_or(v);
        mesh.faces = mesh
            .faces
            .iter()
            .map(|f| f.map(at))
            .filter(|f| f[0] != f[1] && f[1] != f[2] && f[0] != f[2])
            .collect();
        for l in landmarks.iter_mut() {
            if *l != super::dataset::NO_COUNTERPART {
                *l = at(*l);
            }
        }
    }
    let rows = cache.rows_cancellable(name, &mesh, &landmarks, cancel)?;
    Ok(TargetRows {
        rows,
        landmarks,
        weld_to,
    })
}

/// Evaluates `matcher` on the ordered pairs of `split` ([`BenchmarkSet::pairs`], first `limit`):
/// [`run_pair_list`] with [`PairList::split`].
#[allow(clippy::too_many_arguments)]
pub fn run_evaluation(
    set: &BenchmarkSet,
    split: Split,
    limit: Option<usize>,
    matcher: &dyn Matcher,
    prepare_params: &PrepareParams,
    cache: &DistanceCache,
    progress: bool,
    cancel: &CancelFlag,
) -> Result<EvalReport, EvalError> {
    let pairs = PairList::split(set, split).limited(limit);
    run_pair_list(
        set,
        &pairs,
        matcher,
        prepare_params,
        cache,
        progress,
        cancel,
    )
}

/// Evaluates `matcher` on `pairs` (benchmark pairs `(X, Y)` of `set`, in list order).
///
/// For each benchmark pair `(X, Y)`: source = Y, target = X, `err_l = d_X(X.vts[l],
/// target_from_source[Y.vts[l]])`. Each shape is prepared once and kept in memory for the whole
/// run (about 10-20 MB per 5k-vertex shape with 200 eigenpairs and gradient operators, so a
/// 20-shape split holds a few hundred MB). Only the current target's distance rows are in memory
/// (100 MB for a 5k-vertex shape); split pairs arrive target-major, a pair file that changes
/// target between consecutive lines reloads the rows (from the disk cache) at every change.
/// Landmarks matched into another connected component than their truth vertex are scored by the
/// unreachable rule ([`UNREACHABLE_RULE`]) and counted. With `progress`, an indicatif bar (rate,
/// ETA) is drawn on stderr; it hides itself when stderr is not a terminal.
/// `cancel` is checked before every pair and inside preparation, distances and matching.
pub fn run_pair_list(
    set: &BenchmarkSet,
    pair_list: &PairList,
    matcher: &dyn Matcher,
    prepare_params: &PrepareParams,
    cache: &DistanceCache,
    progress: bool,
    cancel: &CancelFlag,
) -> Result<EvalReport, EvalError> {
    run_pair_list_recording(
        set,
        pair_list,
        matcher,
        prepare_params,
        cache,
        progress,
        cancel,
        None,
    )
}

/// [`run_pair_list`] that also writes one CSV line per scored landmark to `signals_out`:
/// `source,target,landmark,error,<the confidence signals>` (header first;
/// [`crate::pdc::confidence::SIGNAL_NAMES`], error in normalized units), the data the
/// confidence weights are fitted on (`scripts/fit_confidence.py`). Landmarks off the source's
/// main part have no signals and are not written.
#[allow(clippy::too_many_arguments)]
pub fn run_pair_list_recording(
    set: &BenchmarkSet,
    pair_list: &PairList,
    matcher: &dyn Matcher,
    prepare_params: &PrepareParams,
    cache: &DistanceCache,
    progress: bool,
    cancel: &CancelFlag,
    mut signals_out: Option<&mut dyn std::io::Write>,
) -> Result<EvalReport, EvalError> {
    if let Some(out) = signals_out.as_mut() {
        super::signals::write_header(*out)?;
    }
    let pairs = &pair_list.pairs;
    let split = match &pair_list.origin {
        PairOrigin::Split(s) => *s,
        PairOrigin::File(_) => Split::All,
    };
    if pairs.is_empty() {
        return Err(EvalError::InvalidInput(format!(
            "{}: {} gives no pairs (empty split or --limit 0)",
            set.name, pair_list.origin
        )));
    }
    let bar = if progress {
        ProgressBar::new(pairs.len() as u64)
    } else {
        ProgressBar::hidden()
    };
    if let Ok(style) =
        ProgressStyle::with_template("{msg:24} [{bar:30}] {pos}/{len} {per_sec} ETA {eta}")
    {
        bar.set_style(style.progress_chars("=> "));
    }

    let mut prepared: HashMap<String, PreparedShape> = HashMap::new();
    let mut current: Option<(String, TargetRows)> = None;
    let (mut all_err, mut all_conf) = (Vec::new(), Vec::new());
    let mut has_conf = true;
    let (mut non_self_sum, mut non_self_n) = (0.0, 0usize);
    let mut unreachable_total = 0;
    let mut match_stage_sum = StageMs::default();
    let mut work_ms = 0.0;
    let mut geodesic_s = 0.0;
    let mut pair_reports = Vec::with_capacity(pairs.len());
    let mut method = matcher.name().to_string();
    let mut model = None;

    for (x, y) in pairs {
        if cancel.is_cancelled() {
            return Err(EvalError::Cancelled);
        }
        let (target, source) = (x.as_str(), y.as_str());
        bar.set_message(format!("{source} -> {target}"));
        if current.as_ref().is_none_or(|c| c.0 != target) {
            // Free the previous target's rows before loading the next (100 MB each at 5k).
            drop(current.take());
            let t = Instant::now();
            let rows = target_rows(set, target, prepare_params, cache, cancel)?;
            geodesic_s += t.elapsed().as_secs_f64();
            current = Some((target.to_string(), rows));
        }
        let Some((
            _,
            TargetRows {
                rows,
                landmarks: corr_target,
                weld_to,
            },
        )) = current.as_ref()
        else {
            return Err(EvalError::InvalidInput("internal: no target rows".into()));
        };
        work_ms += ensure_prepared(set, target, prepare_params, cancel, &mut prepared)?;
        work_ms += ensure_prepared(set, source, prepare_params, cancel, &mut prepared)?;
        let (src_shape, tgt_shape) = (&prepared[source], &prepared[target]);

        let t = Instant::now();
        let (result, signals) =
            crate::assemble::match_inputs_with_signals(matcher, src_shape, tgt_shape, cancel)
                .map_err(|error| match error {
                    MatchError::Cancelled => EvalError::Cancelled,
                    error => EvalError::Match {
                        source_shape: source.to_string(),
                        target_shape: target.to_string(),
                        error,
                    },
                })?;
        work_ms += t.elapsed().as_secs_f64() * 1e3;
        let n_src = src_shape.n_input_vertices();
        if result.target_from_source.len() != n_src {
            return Err(EvalError::InvalidInput(format!(
                "{source} -> {target}: the map has {} entries, the source has {n_src} vertices",
                result.target_from_source.len()
            )));
        }
        method = result.method.clone();
        model = match result.model_candidates.is_empty() {
            true => result.model.clone(),
            // `auto`: the model is chosen per pair (in each pair's report).
            false => Some(crate::matcher::AUTO_MODEL.to_string()),
        };

        let entry = set
            .shape(source)
            .ok_or_else(|| EvalError::InvalidInput(format!("no shape {source}")))?;
        let corr_source = entry.correspondence.landmarks(n_src, source)?;
        // Landmarks cut away on either shape (`0` in a .vts) have no error to measure.
        let (corr_target, corr_source) = paired_landmarks(corr_target, &corr_source)?;
        let welded_map: Option<Vec<u32>> = weld_to.as_ref().map(|w| {
            result
                .target_from_source
                .iter()
                .map(|&j| w.get(j as usize).copied().unwrap_or(j))
                .collect()
        });
        let map = welded_map.as_deref().unwrap_or(&result.target_from_source);
        let scored = landmark_errors(rows, &corr_target, &corr_source, map)?;
        let errors = scored.errors;
        if let Some(out) = signals_out.as_mut() {
            super::signals::write_rows(
                *out,
                source,
                target,
                src_shape,
                &corr_source,
                &errors,
                &signals,
            )?;
        }
        unreachable_total += scored.unreachable;
        match result.confidence.len() {
            0 => has_conf = false,
            n if n == n_src => {
                all_conf.extend(corr_source.iter().map(|&s| result.confidence[s as usize]))
            }
            n => {
                return Err(EvalError::InvalidInput(format!(
                    "{source} -> {target}: {n} confidences for {n_src} source vertices"
                )));
            }
        }
        let pair_mean = metrics::mean(&errors);
        if source != target {
            non_self_sum += errors.iter().sum::<f64>();
            non_self_n += errors.len();
        }
        let stages = StageMs::from(&result.timings);
        for (s, v) in &stages.0 {
            match_stage_sum.add(s, *v);
        }
        pair_reports.push(PairReport {
            source: source.to_string(),
            target: target.to_string(),
            n_landmarks: errors.len(),
            unreachable_landmarks: scored.unreachable,
            mean_geodesic_error: 100.0 * pair_mean,
            auc: metrics::auc(&metrics::pck(&errors, &metrics::pck_thresholds())),
            scores: MatcherScores::of(&result, &corr_source),
            timings_ms: stages,
        });
        all_err.extend(errors);
        bar.inc(1);
    }
    bar.finish_and_clear();

    let n_pairs = pairs.len();
    let mut prep_total = StageMs::default();
    for shape in prepared.values() {
        for (s, v) in &shape.timings.0 {
            prep_total.add(s, *v);
        }
    }
    let mut timings_ms = StageMs::default();
    for (s, v) in &prep_total.0 {
        timings_ms.add(&format!("prepare.{s}"), v / n_pairs as f64);
    }
    timings_ms
        .0
        .extend(match_stage_sum.scaled(1.0 / n_pairs as f64).0);
    let thresholds = metrics::pck_thresholds();
    let pck = metrics::pck(&all_err, &thresholds);
    let (confidence_auroc, confidence_deciles) = if has_conf && !all_conf.is_empty() {
        let labels: Vec<bool> = all_err
            .iter()
            .map(|&e| e < CONFIDENCE_POSITIVE_ERROR)
            .collect();
        let a = crate::stats::auroc(&all_conf, &labels);
        (
            a.is_finite().then_some(a),
            metrics::error_by_confidence_decile(&all_err, &all_conf),
        )
    } else {
        (None, Vec::new())
    };
    let quality_auroc_bad_pairs = {
        let scored: Vec<(f64, bool)> = pair_reports
            .iter()
            .filter_map(|p| {
                let q = p.scores.quality?;
                Some((-q.score, p.mean_geodesic_error > BAD_PAIR_ERROR))
            })
            .collect();
        let (scores, bad): (Vec<f64>, Vec<bool>) = scored.into_iter().unzip();
        let a = crate::stats::auroc(&scores, &bad);
        a.is_finite().then_some(a)
    };
    Ok(EvalReport {
        set: set.name.clone(),
        split,
        pairs_from: pair_list.origin.to_string(),
        method,
        model,
        convention: "benchmark pair (X, Y): source = Y is matched onto target = X; \
                     err_l = d_X(X.vts[l], target_from_source[Y.vts[l]]) on the unit-area X; \
                     mean errors x100, pck thresholds and decile errors in normalized units"
            .into(),
        n_pairs,
        n_landmark_errors: all_err.len(),
        unreachable_landmarks: unreachable_total,
        unreachable_rule: UNREACHABLE_RULE.into(),
        mean_geodesic_error: 100.0 * metrics::mean(&all_err),
        mean_geodesic_error_non_self: (non_self_n > 0)
            .then(|| 100.0 * non_self_sum / non_self_n as f64),
        auc: metrics::auc(&pck),
        pck_thresholds: thresholds,
        pck,
        confidence_auroc,
        quality_auroc_bad_pairs,
        confidence_positive_error: CONFIDENCE_POSITIVE_ERROR,
        confidence_deciles,
        timings_ms,
        prepare_timings_ms_per_shape: prep_total.scaled(1.0 / prepared.len().max(1) as f64),
        n_shapes_prepared: prepared.len(),
        seconds_per_pair: work_ms / 1e3 / n_pairs as f64,
        geodesic_seconds: geodesic_s,
        pairs: pair_reports,
    })
}
