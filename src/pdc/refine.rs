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
//! part keeps the map from sliding along the surface. The map is recomputed until it is stable.
//!
//! Direction: everything maps source -> target (`target_from_source: [n_s]`).

use faer::{Mat, MatRef, Par};

use super::PdcError;
use super::norm2;
use super::{EmParams, EmResult, pdc_em};
use crate::cancel::CancelFlag;
use crate::fmap::fmap_from_pointmap;
use crate::knn::nearest_neighbors;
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
            em: EmParams::default(),
        }
    }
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

fn positions(mesh: &crate::mesh::TriMesh) -> Mat<f64> {
    Mat::from_fn(mesh.n_vertices(), 3, |r, c| mesh.positions[r][c])
}

/// Runs the EM for the current map: `(result, y_transform center, y_transform scale)`.
fn em_for_map(
    source: &PreparedShape,
    target: &PreparedShape,
    target_from_source: &[u32],
    params: &RefineParams,
    cancel: &CancelFlag,
) -> Result<(EmResult, Vec<f64>, f64), PdcError> {
    let x = positions(&source.mesh);
    let y = Mat::from_fn(x.nrows(), 3, |r, c| {
        target.mesh.positions[target_from_source[r] as usize][c]
    });
    let normalized = norm2(x.as_ref(), y.as_ref())?;
    let k = params.k_deform.min(source.basis.k());
    let evecs = source.basis.evecs.as_ref().subcols(0, k);
    let result = pdc_em(
        normalized.x.as_ref(),
        normalized.y.as_ref(),
        evecs,
        &source.basis.evals[..k],
        &params.em,
        cancel,
    )?;
    Ok((
        result,
        normalized.y_transform.center.clone(),
        normalized.y_transform.scale,
    ))
}

/// Spatial + spectral features of both shapes for one re-matching round:
/// `(source [n_s, 3 + k], target [n_t, 3 + k])`.
fn joint_features(
    deformed: MatRef<'_, f64>,
    target_points: MatRef<'_, f64>,
    source_embed: MatRef<'_, f64>,
    target_embed: MatRef<'_, f64>,
    target_from_source: &[u32],
    spectral_weight: f64,
) -> (Mat<f64>, Mat<f64>) {
    let n_s = deformed.nrows();
    let k = source_embed.ncols();
    // Typical distances of the current matches set the relative scale of the two parts.
    let (mut d_sp, mut d_spec) = (0.0, 0.0);
    for i in 0..n_s {
        let j = target_from_source[i] as usize;
        d_sp += (0..3)
            .map(|c| (deformed[(i, c)] - target_points[(j, c)]).powi(2))
            .sum::<f64>();
        d_spec += (0..k)
            .map(|c| (source_embed[(i, c)] - target_embed[(j, c)]).powi(2))
            .sum::<f64>();
    }
    let s_sp = 1.0 / (d_sp / n_s as f64).sqrt().max(1e-12);
    let s_spec = spectral_weight.sqrt() / (d_spec / n_s as f64).sqrt().max(1e-12);
    let build = |pts: MatRef<'_, f64>, emb: MatRef<'_, f64>| {
        Mat::from_fn(pts.nrows(), 3 + k, |r, c| {
            if c < 3 {
                s_sp * pts[(r, c)]
            } else {
                s_spec * emb[(r, c - 3)]
            }
        })
    };
    (
        build(deformed, source_embed),
        build(target_points, target_embed),
    )
}

/// Refines `target_from_source: [n_s]` with the PDC EM (see the module doc).
pub fn pdc_refine(
    source: &PreparedShape,
    target: &PreparedShape,
    target_from_source: &[u32],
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
    let k_embed = params.k_embed.min(source.basis.k()).min(target.basis.k());
    let target_all = positions(&target.mesh);
    let source_embed = source.basis.evecs.as_ref().subcols(0, k_embed);
    let mut map = target_from_source.to_vec();
    let mut changed_fraction = Vec::new();
    for _round in 0..params.max_rounds {
        if cancel.is_cancelled() {
            return Err(PdcError::Cancelled);
        }
        let (em, center, scale) = em_for_map(source, target, &map, params, cancel)?;
        // Target vertices in the EM's normalized target frame.
        let target_n = Mat::from_fn(n_t, 3, |r, c| (target_all[(r, c)] - center[c]) / scale);
        // Target basis transported to the source: rows of Phi_t C^T with C = fmap_source_from_target.
        let fmap = fmap_from_pointmap(
            &map,
            target.basis.evecs.as_ref().subcols(0, k_embed),
            source.basis.evecs_t_mass.as_ref().subrows(0, k_embed),
            par,
        )
        .map_err(|e| PdcError::ShapeMismatch(e.to_string()))?;
        let target_embed = target.basis.evecs.as_ref().subcols(0, k_embed) * fmap.transpose();
        let (q, p) = joint_features(
            em.deformed.as_ref(),
            target_n.as_ref(),
            source_embed,
            target_embed.as_ref(),
            &map,
            params.spectral_weight,
        );
        let next = nearest_neighbors(q.as_ref(), p.as_ref(), par)
            .map_err(|e| PdcError::ShapeMismatch(e.to_string()))?;
        let changed = next.iter().zip(&map).filter(|(a, b)| a != b).count() as f64 / n_s as f64;
        changed_fraction.push(changed);
        map = next;
        if changed < params.stable_fraction {
            break;
        }
    }
    let (em, center, scale) = em_for_map(source, target, &map, params, cancel)?;
    let deformed_source = (0..n_s)
        .map(|r| [0, 1, 2].map(|c| em.deformed[(r, c)] * scale + center[c]))
        .collect();
    Ok(Refined {
        target_from_source: map,
        confidence: em.posteriors.iter().map(|p| p.clamp(0.0, 1.0)).collect(),
        deformed_source,
        rounds: changed_fraction.len(),
        changed_fraction,
        em_passes: em.passes,
    })
}
