//! PDC refinement at inference: alternate the probabilistic deformation EM with re-matching of
//! the deformed source to the target, and return the final posteriors as confidences.
//!
//! The paper uses the EM only as a training loss. Here it also repairs maps: the EM fits one
//! smooth deformation `T(x) = x + U W` (U: the source's low eigenvectors) to the current
//! correspondences and marks the ones it cannot explain as outliers (low posterior). Each
//! source vertex is then re-matched to the target vertex that is closest in a joint space of
//! deformed position (scaled by the EM's noise level `sigma`) and spectral embedding (the
//! current functional map's transport of the target basis), so a locally wrong match (a swapped
//! limb, a slipped region) snaps to where the deformation says it should be, while the spectral
//! part keeps the map from sliding along the surface. Callers with per-vertex descriptors (the
//! learned method's features) add them as a third part. With `rematch_below`, only the
//! matches the EM calls outliers are searched again. The map is recomputed until it is stable.
//!
//! Direction: everything maps source -> target (`target_from_source: [n_s]`).

use faer::{Mat, MatRef, Par};

use super::PdcError;
use super::norm2;
use super::{EmParams, EmResult, EmStart, pdc_em_from};
use crate::cancel::CancelFlag;
use crate::fmap::fmap_from_pointmap;
use crate::knn::nearest_neighbors_spatial;
use crate::prepare::PreparedShape;

/// Parameters of [`pdc_refine`].
#[derive(Clone, Debug)]
pub struct RefineParams {
    /// Alternations of EM and re-matching (0: only compute confidences for the input map).
    pub max_rounds: usize,
    /// Stop when fewer than this fraction of source vertices changed their match.
    pub stable_fraction: f64,
    /// Source eigenvectors spanning the deformation (`U: [n_s, k_deform]`).
    pub k_deform: usize,
    /// Size of the spectral embedding used in re-matching.
    pub k_embed: usize,
    /// Weight of the spectral term relative to the spatial one (both normalized to unit
    /// typical distance of the current matches).
    pub spectral_weight: f64,
    /// Weight of the caller's [`Descriptors`] (if given), on the same footing.
    pub descriptor_weight: f64,
    /// Re-match only source vertices whose posterior is below this; `None`: all of them.
    pub rematch_below: Option<f64>,
    /// Which EMs after the first start from the previous round's deformation, noise level and
    /// inlier weight (carried into the new normalized frame) instead of from `W = 0`.
    pub warm_start: WarmStart,
    pub em: EmParams,
}

impl Default for RefineParams {
    fn default() -> Self {
        Self {
            max_rounds: 3,
            stable_fraction: 0.005,
            k_deform: 100,
            k_embed: 60,
            spectral_weight: 1.0,
            descriptor_weight: 1.0,
            rematch_below: None,
            warm_start: WarmStart::Off,
            em: EmParams::default(),
        }
    }
}

/// See [`RefineParams::warm_start`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum WarmStart {
    /// Every EM starts from `W = 0`, as the reference's.
    #[default]
    Off,
    /// Only the final EM (the confidences; it changes no match) starts warm.
    Final,
    /// Every EM after the first starts warm.
    EveryRound,
}

/// The outcome of [`pdc_refine`].
#[derive(Clone, Debug)]
pub struct Refined {
    /// `[n_s]`: the refined map.
    pub target_from_source: Vec<u32>,
    /// `[n_s]` in `[0, 1]`: posteriors of the final EM on the refined map.
    pub confidence: Vec<f64>,
    /// `[n_s]`: the deformed source in the target's normalized frame (the frame of
    /// `target.mesh`).
    pub deformed_source: Vec<[f64; 3]>,
    /// Re-matching rounds run, and the fraction of changed matches in each.
    pub rounds: usize,
    pub changed_fraction: Vec<f64>,
    /// EM passes of the final EM.
    pub em_passes: usize,
}

/// Rotations between the matched inputs above this many degrees are removed before the EM.
pub const ALIGN_ABOVE_DEGREES: f64 = 30.0;

fn positions(mesh: &crate::mesh::TriMesh) -> Mat<f64> {
    Mat::from_fn(mesh.n_vertices(), 3, |r, c| mesh.positions[r][c])
}

/// One EM's fit and the frame it was fitted in.
struct FittedEm {
    em: EmResult,
    /// The normalized target frame: `y_n = (y - center) / scale`.
    center: Vec<f64>,
    scale: f64,
}

impl FittedEm {
    /// `[n, 3]`: the deformed source in original target units.
    fn deformed_original(&self, r: usize, c: usize) -> f64 {
        self.em.deformed[(r, c)] * self.scale + self.center[c]
    }
}

/// Runs the EM for the current map, warm-started from `previous` when given.
fn em_for_map(
    source: &PreparedShape,
    target: &PreparedShape,
    target_from_source: &[u32],
    params: &RefineParams,
    previous: Option<&FittedEm>,
    align: bool,
    cancel: &CancelFlag,
) -> Result<FittedEm, PdcError> {
    let y = Mat::from_fn(source.n_vertices(), 3, |r, c| {
        target.mesh.positions[target_from_source[r] as usize][c]
    });
    // With `align` (the final EM, whose posteriors are the confidences): a large rotation
    // between the inputs first (Kabsch on the matched pairs). A rotation is not in the span of
    // a few low-frequency eigenvectors, so the smooth deformation `x + U W` fits a rotated input
    // badly and every posterior drops. Small ones are left to the deformation, which absorbs
    // them and is not misled by the wrong matches that bias a Kabsch fit. The re-matching
    // rounds do not align: their deformed positions re-match better unaligned on inputs in one
    // frame (FAUST_r, axiomatic: 3.90 unaligned, 4.31 aligned; docs/experiments.md).
    let pairs: Vec<crate::mesh::rigid::PointPair> = source
        .mesh
        .positions
        .iter()
        .enumerate()
        .map(|(r, &p)| (p, [y[(r, 0)], y[(r, 1)], y[(r, 2)]], 1.0))
        .collect();
    let fitted = crate::mesh::rigid::RigidMotion::fit(&pairs);
    let motion = if align && fitted.angle_degrees() > ALIGN_ABOVE_DEGREES {
        fitted
    } else {
        crate::mesh::rigid::RigidMotion::IDENTITY
    };
    let aligned: Vec<[f64; 3]> = pairs.iter().map(|p| motion.apply(p.0)).collect();
    let x = Mat::from_fn(aligned.len(), 3, |r, c| aligned[r][c]);
    let normalized = norm2(x.as_ref(), y.as_ref())?;
    let (center, scale) = (
        normalized.y_transform.center.clone(),
        normalized.y_transform.scale,
    );
    let k = params.k_deform.min(source.basis.k());
    let evecs = source.basis.evecs.as_ref().subcols(0, k);
    // The previous deformation, re-expressed in this map's normalized target frame (the
    // frame moves with the matched points).
    let displacement = previous.map(|prev| {
        Mat::from_fn(x.nrows(), 3, |r, c| {
            (prev.deformed_original(r, c) - center[c]) / scale - normalized.x[(r, c)]
        })
    });
    let start = previous
        .zip(displacement.as_ref())
        .map(|(prev, disp)| EmStart {
            displacement: disp.as_ref(),
            sigma2: prev.em.sigma2 * (prev.scale / scale).powi(2),
            gamma: prev.em.gamma,
        });
    let em = pdc_em_from(
        normalized.x.as_ref(),
        normalized.y.as_ref(),
        evecs,
        &source.basis.evals[..k],
        &params.em,
        start,
        cancel,
    )?;
    Ok(FittedEm { em, center, scale })
}

/// One block of the joint re-matching space: the same quantity on both shapes
/// (`source: [n_s, d]`, `target: [n_t, d]`) and its weight.
struct Block<'a> {
    source: MatRef<'a, f64>,
    target: MatRef<'a, f64>,
    weight: f64,
}

/// Concatenated, scaled blocks of both shapes: `(source [n_s, sum d], target [n_t, sum d])`.
/// Each block is scaled by `sqrt(weight)` over the RMS distance of the current matches in it,
/// so blocks of different units contribute by their weight alone.
fn joint_features(blocks: &[Block<'_>], target_from_source: &[u32]) -> (Mat<f64>, Mat<f64>) {
    let n_s = target_from_source.len();
    let n_t = blocks.first().map_or(0, |b| b.target.nrows());
    let width: usize = blocks.iter().map(|b| b.source.ncols()).sum();
    let mut q = Mat::<f64>::zeros(n_s, width);
    let mut p = Mat::<f64>::zeros(n_t, width);
    let mut col = 0;
    for b in blocks {
        let d = b.source.ncols();
        // Column by column: every column of every block is contiguous in the callers' matrices
        // (the indexed fallback only guards strided views).
        let sq: f64 = (0..d)
            .map(
                |c| match (contiguous(b.source, c), contiguous(b.target, c)) {
                    (Some(src), Some(tgt)) => src
                        .iter()
                        .zip(target_from_source)
                        .map(|(&x, &j)| (x - tgt[j as usize]).powi(2))
                        .sum::<f64>(),
                    _ => (0..n_s)
                        .map(|i| {
                            (b.source[(i, c)] - b.target[(target_from_source[i] as usize, c)])
                                .powi(2)
                        })
                        .sum::<f64>(),
                },
            )
            .sum();
        let scale = b.weight.sqrt() / (sq / n_s.max(1) as f64).sqrt().max(1e-12);
        for c in 0..d {
            scaled_copy(q.col_as_slice_mut(col + c), b.source, c, scale);
            scaled_copy(p.col_as_slice_mut(col + c), b.target, c, scale);
        }
        col += d;
    }
    (q, p)
}

/// `dst = scale * m[:, c]`.
fn scaled_copy(dst: &mut [f64], m: MatRef<'_, f64>, c: usize, scale: f64) {
    match contiguous(m, c) {
        Some(src) => {
            for (v, &x) in dst.iter_mut().zip(src) {
                *v = x * scale;
            }
        }
        None => {
            for (r, v) in dst.iter_mut().enumerate() {
                *v = m[(r, c)] * scale;
            }
        }
    }
}

/// Column `c` of `m` as a slice when it is contiguous.
fn contiguous(m: MatRef<'_, f64>, c: usize) -> Option<&[f64]> {
    m.col(c).try_as_col_major().map(|col| col.as_slice())
}

/// Per-vertex descriptors of both shapes (`source: [n_s, d]`, `target: [n_t, d]`, e.g. the
/// learned features) that join the re-matching space with weight
/// [`RefineParams::descriptor_weight`].
#[derive(Clone, Copy, Debug)]
pub struct Descriptors<'a> {
    pub source: MatRef<'a, f64>,
    pub target: MatRef<'a, f64>,
}

/// Refines `target_from_source: [n_s]` with the PDC EM (see the module doc).
pub fn pdc_refine(
    source: &PreparedShape,
    target: &PreparedShape,
    target_from_source: &[u32],
    descriptors: Option<Descriptors<'_>>,
    params: &RefineParams,
    par: Par,
    cancel: &CancelFlag,
) -> Result<Refined, PdcError> {
    let (n_s, n_t) = (source.n_vertices(), target.n_vertices());
    if target_from_source.len() != n_s {
        return Err(PdcError::ShapeMismatch(format!(
            "map has {} entries, the source {n_s} vertices",
            target_from_source.len()
        )));
    }
    if let Some(&bad) = target_from_source.iter().find(|&&j| j as usize >= n_t) {
        return Err(PdcError::ShapeMismatch(format!(
            "map entry {bad} >= {n_t} target vertices"
        )));
    }
    if let Some(d) = &descriptors
        && (d.source.nrows() != n_s
            || d.target.nrows() != n_t
            || d.source.ncols() != d.target.ncols())
    {
        return Err(PdcError::ShapeMismatch(format!(
            "descriptors [{}, {}] and [{}, {}] for {n_s} and {n_t} vertices",
            d.source.nrows(),
            d.source.ncols(),
            d.target.nrows(),
            d.target.ncols()
        )));
    }
    let k_embed = params.k_embed.min(source.basis.k()).min(target.basis.k());
    let target_all = positions(&target.mesh);
    let source_embed = source.basis.evecs.as_ref().subcols(0, k_embed);
    let mut map = target_from_source.to_vec();
    let mut changed_fraction = Vec::new();
    let mut previous: Option<FittedEm> = None;
    for _round in 0..params.max_rounds {
        if cancel.is_cancelled() {
            return Err(PdcError::Cancelled);
        }
        let warm = previous
            .as_ref()
            .filter(|_| params.warm_start == WarmStart::EveryRound);
        let fitted = em_for_map(source, target, &map, params, warm, false, cancel)?;
        let (em, center, scale) = (&fitted.em, &fitted.center, fitted.scale);
        // Target vertices in the EM's normalized target frame.
        let target_n = Mat::from_fn(n_t, 3, |r, c| (target_all[(r, c)] - center[c]) / scale);
        let mut blocks = vec![Block {
            source: em.deformed.as_ref(),
            target: target_n.as_ref(),
            weight: 1.0,
        }];
        // Target basis transported to the source: rows of Phi_t C^T with C = fmap_source_from_target.
        let target_embed;
        if params.spectral_weight > 0.0 && k_embed > 0 {
            let fmap = fmap_from_pointmap(
                &map,
                target.basis.evecs.as_ref().subcols(0, k_embed),
                source.basis.evecs_t_mass.as_ref().subrows(0, k_embed),
                par,
            )
            .map_err(|e| PdcError::ShapeMismatch(e.to_string()))?;
            let mut embed = Mat::<f64>::zeros(n_t, k_embed);
            faer::linalg::matmul::matmul(
                embed.as_mut(),
                faer::Accum::Replace,
                target.basis.evecs.as_ref().subcols(0, k_embed),
                fmap.transpose(),
                1.0,
                par,
            );
            target_embed = embed;
            blocks.push(Block {
                source: source_embed,
                target: target_embed.as_ref(),
                weight: params.spectral_weight,
            });
        }
        if let Some(d) = &descriptors
            && params.descriptor_weight > 0.0
        {
            blocks.push(Block {
                source: d.source,
                target: d.target,
                weight: params.descriptor_weight,
            });
        }
        let (q, p) = joint_features(&blocks, &map);
        // Only the queried rows are searched: with `rematch_below`, matches the deformation
        // explains keep their target and cost nothing.
        let queried: Vec<usize> = match params.rematch_below {
            Some(threshold) => (0..n_s).filter(|&i| em.posteriors[i] < threshold).collect(),
            None => (0..n_s).collect(),
        };
        let mut next = map.clone();
        if !queried.is_empty() {
            let q_rows = crate::linalg::gather_rows(q.as_ref(), &queried, q.ncols());
            // The spatial block leads the joint space, so the current matches bound a 3D
            // kd-tree search: exact, and a few dozen distances per query instead of n_t.
            let seeds: Vec<u32> = queried.iter().map(|&i| map[i]).collect();
            let found = nearest_neighbors_spatial(q_rows.as_ref(), p.as_ref(), Some(&seeds), par)
                .map_err(|e| PdcError::ShapeMismatch(e.to_string()))?;
            for (&i, j) in queried.iter().zip(found) {
                next[i] = j;
            }
        }
        let changed = next.iter().zip(&map).filter(|(a, b)| a != b).count() as f64 / n_s as f64;
        changed_fraction.push(changed);
        map = next;
        previous = Some(fitted);
        if changed < params.stable_fraction {
            break;
        }
    }
    let warm = previous
        .as_ref()
        .filter(|_| params.warm_start != WarmStart::Off);
    let fitted = em_for_map(source, target, &map, params, warm, true, cancel)?;
    let deformed_source = (0..n_s)
        .map(|r| [0, 1, 2].map(|c| fitted.deformed_original(r, c)))
        .collect();
    let em = fitted.em;
    Ok(Refined {
        target_from_source: map,
        confidence: em.posteriors.iter().map(|p| p.clamp(0.0, 1.0)).collect(),
        deformed_source,
        rounds: changed_fraction.len(),
        changed_fraction,
        em_passes: em.passes,
    })
}
