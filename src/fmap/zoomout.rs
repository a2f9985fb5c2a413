//! ZoomOut (Melzi et al., "ZoomOut: Spectral Upsampling for Efficient Shape Correspondence",
//! SIGGRAPH Asia 2019): alternate "fmap -> point map" and "point map -> fmap one size larger"
//! until the target size, which makes a coarse or noisy fmap consistent with a point map at
//! every scale.

use faer::{Mat, MatRef, Par};

use super::FmapError;
use super::convert::{
    fmap_from_pointmap, source_from_target_from_fmap, target_from_source_by_pushforward,
};
use super::sample::{rows, sample_by_area};
use super::warm_search::{WarmSearch, warm_source_from_target};
use crate::cancel::CancelFlag;
use crate::knn::{GraphSearchParams, VertexGraph, nearest_neighbors_on_graph};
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
    /// `Some(m)`: run the intermediate iterations on `m` vertices of each shape, drawn (seeded)
    /// with probability proportional to their area (fmaps by least squares on the samples, as
    /// in the ZoomOut paper's fast variant), and only the last point maps on every target
    /// vertex (among all source vertices unless `project_sample` / `final_sample`).
    /// Each intermediate search then costs `(m / n)^2` of a full one. `m` must be at least `k_end`; `None` (or `m >= n`) is exact
    /// full-resolution ZoomOut.
    pub subsample: Option<usize>,
    /// With `subsample`: before the final point map, one full-resolution "map -> fmap"
    /// projection at `k_end` (one more full-resolution search; it denoises the sampled
    /// least-squares fmap's high frequencies). `false` takes the final map straight from the
    /// sampled fmap: one full-resolution search in all. Ignored without `subsample`.
    pub project_at_full: bool,
    /// With `project_at_full`: that search matches every target vertex among this many
    /// area-sampled source vertices (at least `k_end`) instead of all of them, so it costs
    /// `m / n_s` of a full search; the fmap is still the M-projection over all target vertices.
    /// `None` (or `m >= n_s`): all source vertices.
    pub project_sample: Option<usize>,
    /// The final `source_from_target` among this many area-sampled source vertices (at least
    /// `k_end`) instead of all of them: every target vertex still gets a match, from a
    /// search costing `m / n_s` of a full one. For callers that refine the map afterwards
    /// (the axiomatic method's PDC refinement re-matches every vertex on the full mesh).
    /// `None` (or `m >= n_s`): all. `target_from_source` (`both_directions`) is always full.
    pub final_sample: Option<usize>,
}

impl Default for ZoomOutParams {
    fn default() -> Self {
        Self {
            k_end: 200,
            step: 5,
            both_directions: false,
            par: Par::Seq,
            subsample: None,
            project_at_full: true,
            project_sample: None,
            final_sample: None,
        }
    }
}

/// The outcome of [`zoomout`].
#[derive(Clone, Debug)]
pub struct ZoomOutResult {
    /// `[k_end, k_end]`: the fmap induced by the last point map before the final one (with
    /// `subsample` and without `project_at_full`, its least-squares fit on the samples).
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
/// that of the final fmap. With `params.subsample = Some(m)` the intermediate steps run on `m`
/// sampled vertices per shape (least-squares fmaps); then (with `project_at_full`) one
/// full-resolution point map and its M-projected fmap at `k_end`, and the final point map, on
/// all vertices.
/// Memory `O((n_s + n_t) k_end)` plus one nearest-neighbour block.
/// `cancel` is checked before every iteration.
pub fn zoomout(
    fmap_target_from_source: MatRef<'_, f64>,
    source: &Eigenbasis,
    target: &Eigenbasis,
    params: &ZoomOutParams,
    cancel: &CancelFlag,
) -> Result<ZoomOutResult, FmapError> {
    zoomout_from(
        fmap_target_from_source,
        None,
        source,
        target,
        params,
        None,
        cancel,
    )
}

/// [`zoomout`], optionally with warm-started searches ([`WarmSearch`], full-resolution steps
/// only: not with `subsample` or `final_sample`) from `initial: [n_t]`, the point map the
/// input fmap came from (the first search's start; `None`: the first search is exhaustive).
fn zoomout_from(
    fmap_target_from_source: MatRef<'_, f64>,
    initial: Option<&[u32]>,
    source: &Eigenbasis,
    target: &Eigenbasis,
    params: &ZoomOutParams,
    warm: Option<&WarmSearch<'_>>,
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
    if let Some(m) = params.final_sample.filter(|&m| m < k_end) {
        return Err(FmapError::InvalidParameter(format!(
            "final_sample = {m} must be at least k_end = {k_end}"
        )));
    }
    let par = params.par;
    let (n_s, n_t) = (source.evecs.nrows(), target.evecs.nrows());
    let sampled = params.subsample.is_some_and(|m| m < n_s || m < n_t)
        || params.final_sample.is_some_and(|m| m < n_s);
    if warm.is_some() && sampled {
        return Err(FmapError::InvalidParameter(
            "warm-started searches need full-resolution steps (no subsample or final_sample)"
                .into(),
        ));
    }
    if let Some(w) = warm
        && w.graph.n_vertices() != n_s
    {
        return Err(FmapError::ShapeMismatch(format!(
            "warm-search graph has {} vertices, the source {n_s}",
            w.graph.n_vertices()
        )));
    }
    if let Some(map) = initial {
        super::expect_dim("initial point map length (target vertices)", map.len(), n_t)?;
    }
    let mut fmap = fmap_target_from_source.to_owned();
    let iterations = match params.subsample {
        Some(m) if m < n_s || m < n_t => {
            if m < k_end {
                return Err(FmapError::InvalidParameter(format!(
                    "subsample = {m} must be at least k_end = {k_end}"
                )));
            }
            if let Some(m2) = params.project_sample.filter(|&m2| m2 < k_end) {
                return Err(FmapError::InvalidParameter(format!(
                    "project_sample = {m2} must be at least k_end = {k_end}"
                )));
            }
            // Area-proportional samples: the unweighted least squares on them then approximates
            // the M-inner product. Uniform index samples over-weight densely meshed regions,
            // which on the anisotropic FAUST_a meshes doubled the error.
            let (ss, st) = (
                sample_by_area(source, m, 0x5A3_1E5),
                sample_by_area(target, m, 0x7A9_6E7),
            );
            let phi_s = rows(source.evecs.as_ref().subcols(0, k_end), &ss);
            let phi_t = rows(target.evecs.as_ref().subcols(0, k_end), &st);
            let normal = SampledNormalEquations::new(phi_t.as_ref())?;
            let sampled = Bases {
                phi_s: phi_s.as_ref(),
                phi_t: phi_t.as_ref(),
                fit: Fit::LeastSquares(&normal),
            };
            let mut search = |f: MatRef<'_, f64>| {
                source_from_target_from_fmap(f, sampled.phi_s, sampled.phi_t, par)
            };
            let steps = upsample(&mut fmap, sampled, params, &mut search, cancel)?;
            if !params.project_at_full {
                return finish(fmap, source, target, params, steps);
            }
            // One "map -> fmap" pass at k_end on every target vertex: the sampled least-squares
            // fmap is noisy in its high frequencies, the M-projection is not. The source side
            // may be sampled: the projection only needs smooth functions pulled back, and a
            // few thousand points resolve the first k_end eigenfunctions.
            let map = source_from_target_among(
                fmap.as_ref(),
                source,
                target,
                params.project_sample.map(|m2| (m2, 0x3C6_EF37)),
                par,
            )?;
            fmap = fmap_from_pointmap(
                &map,
                source.evecs.as_ref().subcols(0, k_end),
                target.evecs_t_mass.as_ref().subrows(0, k_end),
                par,
            )?;
            steps
        }
        _ => {
            let (phi_s, phi_t) = (source.evecs.as_ref(), target.evecs.as_ref());
            let full = Bases {
                phi_s,
                phi_t,
                fit: Fit::Projection(target.evecs_t_mass.as_ref()),
            };
            let Some(w) = warm else {
                let mut search =
                    |f: MatRef<'_, f64>| source_from_target_from_fmap(f, phi_s, phi_t, par);
                let steps = upsample(&mut fmap, full, params, &mut search, cancel)?;
                return finish(fmap, source, target, params, steps);
            };
            // Each search starts from the previous one's map (the first from `initial`).
            let seeds = w
                .params
                .seed_sample
                .map(|m| sample_by_area(source, m, 0x2D5_9A1B));
            let mut previous: Option<Vec<u32>> = initial.map(<[u32]>::to_vec);
            let mut done = 0;
            let mut search = |f: MatRef<'_, f64>| {
                let map = match previous.as_deref() {
                    Some(p) if done >= w.params.exhaustive_steps => {
                        warm_source_from_target(f, phi_s, phi_t, w, p, seeds.as_deref(), par)?
                    }
                    _ => source_from_target_from_fmap(f, phi_s, phi_t, par)?,
                };
                done += 1;
                previous = Some(map.clone());
                Ok(map)
            };
            let steps = upsample(&mut fmap, full, params, &mut search, cancel)?;
            if w.params.exhaustive_final {
                steps
            } else {
                let map = search(fmap.as_ref())?;
                return assemble(fmap, map, source, target, params, steps);
            }
        }
    };
    finish(fmap, source, target, params, iterations)
}

/// ZoomOut of a point map `target_from_source: [n_s]` (a method's initial map) from `k_start`
/// eigenpairs to `params.k_end`: the roles of [`zoomout`] exchanged, so the result's
/// `source_from_target` is the refined `target_from_source` (`[n_s]`, values `< n_t`) and its
/// fmap is `[k_end, k_end]` from the target's coefficients to the source's.
/// `warm`: the searches warm-started ([`WarmSearch`], its graph the *target* mesh's, whose
/// vertices are the searched points), the first from `target_from_source` itself.
pub fn zoomout_target_from_source(
    target_from_source: &[u32],
    source: &Eigenbasis,
    target: &Eigenbasis,
    k_start: usize,
    params: &ZoomOutParams,
    warm: Option<&WarmSearch<'_>>,
    cancel: &CancelFlag,
) -> Result<ZoomOutResult, FmapError> {
    let k_avail = source.evecs_t_mass.nrows().min(target.evecs.ncols());
    if k_start == 0 || k_start > k_avail.min(params.k_end) {
        return Err(FmapError::InvalidParameter(format!(
            "ZoomOut start size {k_start} must be in 1..={} (k_end and the basis sizes)",
            k_avail.min(params.k_end)
        )));
    }
    let start = fmap_from_pointmap(
        target_from_source,
        target.evecs.as_ref().subcols(0, k_start),
        source.evecs_t_mass.as_ref().subrows(0, k_start),
        params.par,
    )?;
    let params = ZoomOutParams {
        both_directions: false,
        ..*params
    };
    zoomout_from(
        start.as_ref(),
        Some(target_from_source),
        target,
        source,
        &params,
        warm,
        cancel,
    )
}

/// [`zoomout`]'s final `source_from_target` (made among `final_sample` source vertices)
/// polished into a match among all source vertices: a local search on the source mesh
/// (`source_graph`, [`nearest_neighbors_on_graph`]: rings around the sampled match, then
/// downhill along edges) in the final search's embeddings, queries `Phi_t[:, :k_t]` and points
/// `Phi_s[:, :k_s] C^T` (`C = zo.fmap_target_from_source`). It removes the sampling's
/// quantization for a few dozen distances per vertex; a better match in another basin of the
/// distance than the sampled one's is not found. `O(n_t d)` plus `O(n_s k^2)` for the points.
pub fn polish_source_from_target(
    zo: &ZoomOutResult,
    source: &Eigenbasis,
    target: &Eigenbasis,
    source_graph: VertexGraph<'_>,
    params: &GraphSearchParams,
    par: Par,
) -> Result<Vec<u32>, FmapError> {
    let fmap = &zo.fmap_target_from_source;
    let (k_t, k_s) = fmap.shape();
    let mut points = Mat::<f64>::zeros(source.evecs.nrows(), k_t);
    faer::linalg::matmul::matmul(
        points.as_mut(),
        faer::Accum::Replace,
        source.evecs.as_ref().subcols(0, k_s),
        fmap.transpose(),
        1.0,
        par,
    );
    Ok(nearest_neighbors_on_graph(
        target.evecs.as_ref().subcols(0, k_t),
        points.as_ref(),
        source_graph,
        &zo.source_from_target,
        params,
        par,
    )?)
}

/// The final point map(s) of `fmap`: every target vertex, among all source vertices or the
/// `final_sample` ones.
fn finish(
    fmap: Mat<f64>,
    source: &Eigenbasis,
    target: &Eigenbasis,
    params: &ZoomOutParams,
    iterations: usize,
) -> Result<ZoomOutResult, FmapError> {
    let source_from_target = source_from_target_among(
        fmap.as_ref(),
        source,
        target,
        params.final_sample.map(|m| (m, 0x1B8_73D5)),
        params.par,
    )?;
    assemble(fmap, source_from_target, source, target, params, iterations)
}

/// The result of the final `fmap` and its point map `source_from_target` (and, with
/// `both_directions`, `target_from_source`).
fn assemble(
    fmap: Mat<f64>,
    source_from_target: Vec<u32>,
    source: &Eigenbasis,
    target: &Eigenbasis,
    params: &ZoomOutParams,
    iterations: usize,
) -> Result<ZoomOutResult, FmapError> {
    let par = params.par;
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

/// `source_from_target` of `fmap: [k_t, k_s]` for every target vertex, among all source
/// vertices or, with `sample = Some((m, seed))` and `m < n_s`, among `m` area-sampled ones
/// (the returned indices are the full mesh's either way).
fn source_from_target_among(
    fmap: MatRef<'_, f64>,
    source: &Eigenbasis,
    target: &Eigenbasis,
    sample: Option<(usize, u64)>,
    par: Par,
) -> Result<Vec<u32>, FmapError> {
    match sample.filter(|&(m, _)| m < source.evecs.nrows()) {
        Some((m, seed)) => {
            let picked = sample_by_area(source, m, seed);
            let phi = rows(source.evecs.as_ref().subcols(0, fmap.ncols()), &picked);
            let among =
                source_from_target_from_fmap(fmap, phi.as_ref(), target.evecs.as_ref(), par)?;
            Ok(among
                .into_iter()
                .map(|i| picked[i as usize] as u32)
                .collect())
        }
        None => {
            source_from_target_from_fmap(fmap, source.evecs.as_ref(), target.evecs.as_ref(), par)
        }
    }
}

/// The bases ZoomOut iterates on (full or sampled rows) and how a point map becomes an fmap.
#[derive(Clone, Copy)]
struct Bases<'a> {
    phi_s: MatRef<'a, f64>,
    phi_t: MatRef<'a, f64>,
    fit: Fit<'a>,
}

#[derive(Clone, Copy)]
enum Fit<'a> {
    /// Full rows: the M-projection through `Phi_t^T M_t: [>= k_end, n_t]`.
    Projection(MatRef<'a, f64>),
    /// Sampled rows: least squares on the samples.
    LeastSquares(&'a SampledNormalEquations),
}

/// The point map of an fmap, as ZoomOut's loop searches it (exhaustive or warm-started).
type PointMapSearch<'a> = dyn FnMut(MatRef<'_, f64>) -> Result<Vec<u32>, FmapError> + 'a;

/// The ZoomOut loop: grows `fmap` to `[k_end, k_end]`, returns the number of steps. `search`
/// is the point map of an fmap in `bases`' rows. The last point map is left to the caller
/// (it is always computed at full resolution).
fn upsample(
    fmap: &mut Mat<f64>,
    bases: Bases<'_>,
    params: &ZoomOutParams,
    search: &mut PointMapSearch<'_>,
    cancel: &CancelFlag,
) -> Result<usize, FmapError> {
    let k_end = params.k_end;
    let mut k = fmap.nrows().min(fmap.ncols());
    let mut iterations = 0;
    while fmap.nrows() != k_end || fmap.ncols() != k_end {
        if cancel.is_cancelled() {
            return Err(FmapError::Cancelled);
        }
        let map = search(fmap.as_ref())?;
        k = (k + params.step).min(k_end);
        *fmap = match bases.fit {
            Fit::Projection(pinv_t) => fmap_from_pointmap(
                &map,
                bases.phi_s.subcols(0, k),
                pinv_t.subrows(0, k),
                params.par,
            )?,
            Fit::LeastSquares(normal) => normal.solve(&map, bases.phi_s, bases.phi_t, k),
        };
        iterations += 1;
    }
    if cancel.is_cancelled() {
        return Err(FmapError::Cancelled);
    }
    Ok(iterations)
}

/// The normal equations of the sampled least-squares fmaps at every size at once: the Cholesky
/// factor `L: [k_end, k_end]` of `Phi_t^T Phi_t` (`phi_t: [m_t, k_end]`). The Gram of the
/// leading `k` columns is the leading `[k, k]` block of the Gram, and its Cholesky factor the
/// leading block of `L`, so one factorization serves every ZoomOut size.
struct SampledNormalEquations {
    chol: Mat<f64>,
}

impl SampledNormalEquations {
    fn new(phi_t: MatRef<'_, f64>) -> Result<Self, FmapError> {
        let k = phi_t.ncols();
        let gram = phi_t.transpose() * phi_t;
        let llt = gram
            .llt(faer::Side::Lower)
            .map_err(|_| FmapError::NotPositiveDefinite { row: k })?;
        Ok(Self {
            chol: llt.L().to_owned(),
        })
    }

    /// The fmap `[k, k]` minimizing `||Phi_t C - Phi_s[map]||_F` over the leading `k` columns
    /// (`phi_t: [m_t, >= k]`, `phi_s: [m_s, >= k]`, `map: [m_t]` into the source samples):
    /// `L_k L_k^T C = Phi_t^T Phi_s[map]`.
    fn solve(
        &self,
        map: &[u32],
        phi_s: MatRef<'_, f64>,
        phi_t: MatRef<'_, f64>,
        k: usize,
    ) -> Mat<f64> {
        use faer::linalg::triangular_solve as tri;
        let pulled = crate::linalg::gather_rows(phi_s, map, k);
        let mut rhs = Mat::zeros(k, k);
        faer::linalg::matmul::matmul(
            rhs.as_mut(),
            faer::Accum::Replace,
            phi_t.subcols(0, k).transpose(),
            pulled.as_ref(),
            1.0,
            Par::Seq,
        );
        let l = self.chol.as_ref().submatrix(0, 0, k, k);
        tri::solve_lower_triangular_in_place(l, rhs.as_mut(), Par::Seq);
        tri::solve_upper_triangular_in_place(l.transpose(), rhs.as_mut(), Par::Seq);
        rhs
    }
}
