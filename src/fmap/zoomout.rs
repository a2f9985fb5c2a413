//! ZoomOut (Melzi et al., "ZoomOut: Spectral Upsampling for Efficient Shape Correspondence",
//! SIGGRAPH Asia 2019): alternate "fmap -> point map" and "point map -> fmap one size larger"
//! until the target size, which makes a coarse or noisy fmap consistent with a point map at
//! every scale.

use faer::{Mat, MatRef, Par};

use super::FmapError;
use super::convert::{
    fmap_from_pointmap, source_from_target_from_fmap, target_from_source_by_pushforward,
};
use crate::cancel::CancelFlag;
use crate::spectral::eigen::Eigenbasis;

/// Parameters of [`zoomout`]. The start size is the input fmap's size.
#[derive(Clone, Copy, Debug)]
pub struct ZoomOutParams {
    /// Final (square) fmap size; at most the smaller basis size.
    pub k_end: usize,
    /// Basis functions added per iteration (>= 1).
    pub step: usize,
    /// Also return `target_from_source` (one more nearest-neighbour search at `k_end`).
    pub both_directions: bool,
    /// Parallelism of the GEMMs and the nearest-neighbour searches.
    pub par: Par,
}

impl Default for ZoomOutParams {
    fn default() -> Self {
        Self {
            k_end: 200,
            step: 5,
            both_directions: false,
            par: Par::Seq,
        }
    }
}

/// The outcome of [`zoomout`].
#[derive(Clone, Debug)]
pub struct ZoomOutResult {
    /// `[k_end, k_end]`: the fmap induced by the last point map before the final one.
    pub fmap_target_from_source: Mat<f64>,
    /// `[n_t]`: the point map of the final fmap (for each target vertex, its source vertex).
    pub source_from_target: Vec<u32>,
    /// `[n_s]` when `both_directions`: for each source vertex, the target vertex closest to its
    /// transported embedding under the final fmap (see
    /// [`super::target_from_source_by_pushforward`]).
    pub target_from_source: Option<Vec<u32>>,
    /// Number of "point map -> fmap" upsampling steps taken.
    pub iterations: usize,
}

/// Refines `fmap_target_from_source: [k0_t, k0_s]` to `[k_end, k_end]`.
///
/// `source`, `target`: the shapes' eigenbases (`evecs: [n, >= k_end]`, `evecs_t_mass:
/// [>= k_end, n]`). Sizes go `k0 = min(k0_t, k0_s)`, `k0 + step`, ... capped at `k_end`; at
/// each size the point map `source_from_target` of the current fmap is computed and the fmap
/// of the next size is `Phi_t^+[:k] Phi_s[source_from_target, :k]`. The returned point map is
/// that of the final fmap. Memory `O((n_s + n_t) k_end)` plus one nearest-neighbour block.
/// `cancel` is checked before every iteration.
pub fn zoomout(
    fmap_target_from_source: MatRef<'_, f64>,
    source: &Eigenbasis,
    target: &Eigenbasis,
    params: &ZoomOutParams,
    cancel: &CancelFlag,
) -> Result<ZoomOutResult, FmapError> {
    let (k0_t, k0_s) = fmap_target_from_source.shape();
    let k_end = params.k_end;
    if params.step == 0 {
        return Err(FmapError::InvalidParameter(
            "ZoomOut step must be >= 1".into(),
        ));
    }
    let k_avail = source.evecs.ncols().min(target.evecs.ncols());
    let k_avail = k_avail
        .min(source.evecs_t_mass.nrows())
        .min(target.evecs_t_mass.nrows());
    if k_end > k_avail {
        return Err(FmapError::InvalidParameter(format!(
            "k_end = {k_end} exceeds the basis size {k_avail}"
        )));
    }
    if k0_t.max(k0_s) > k_end || k0_t.min(k0_s) == 0 {
        return Err(FmapError::InvalidParameter(format!(
            "initial fmap is {k0_t}x{k0_s}; it must be non-empty and at most k_end = {k_end}"
        )));
    }
    if source.evecs.ncols() < k0_s || target.evecs.ncols() < k0_t {
        return Err(FmapError::ShapeMismatch(format!(
            "initial fmap {k0_t}x{k0_s} is larger than the bases ({} target, {} source)",
            target.evecs.ncols(),
            source.evecs.ncols()
        )));
    }
    let par = params.par;
    let mut fmap = fmap_target_from_source.to_owned();
    let mut k = k0_t.min(k0_s);
    let mut iterations = 0;
    let source_from_target = loop {
        if cancel.is_cancelled() {
            return Err(FmapError::Cancelled);
        }
        let map = source_from_target_from_fmap(
            fmap.as_ref(),
            source.evecs.as_ref(),
            target.evecs.as_ref(),
            par,
        )?;
        if fmap.nrows() == k_end && fmap.ncols() == k_end {
            break map;
        }
        k = (k + params.step).min(k_end);
        fmap = fmap_from_pointmap(
            &map,
            source.evecs.as_ref().subcols(0, k),
            target.evecs_t_mass.as_ref().subrows(0, k),
            par,
        )?;
        iterations += 1;
    };
    let target_from_source = if params.both_directions {
        Some(target_from_source_by_pushforward(
            fmap.as_ref(),
            source.evecs.as_ref(),
            target.evecs.as_ref(),
            par,
        )?)
    } else {
        None
    };
    Ok(ZoomOutResult {
        fmap_target_from_source: fmap,
        source_from_target,
        target_from_source,
        iterations,
    })
}
