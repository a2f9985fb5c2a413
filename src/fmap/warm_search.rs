//! Warm-started point maps for ZoomOut's full-resolution steps.
//!
//! Every ZoomOut step turns an fmap `C: [k, k]` into the point map `argmin_u |(Phi_s C^T)[u] -
//! Phi_t[v]|` for each target vertex `v`. Exhaustively that is an `n_t x n_s x k` GEMM per step
//! (`knn::nearest_neighbors`), the bulk of a learned pair's ZoomOut. Consecutive steps differ by
//! `step` more eigenpairs and a slightly different fmap, so most matches move by a few edges
//! or not at all: a local search on the source mesh from the previous step's match
//! ([`crate::knn::nearest_neighbors_on_graph_from`]) finds them for a few dozen `O(k)`
//! distances per vertex. A match that jumps to another basin of the distance is found only
//! through a second start: the exact nearest among `seed_sample` area-sampled source vertices
//! (a search costing `seed_sample / n_s` of an exhaustive one), descended in the same way.
//! Neither start certifies the global minimum; the leading `exhaustive_steps` searches, where
//! the maps move most, stay exhaustive.

use faer::{MatRef, Par};

use super::FmapError;
use super::convert::{leading_cols, pushed_embedding};
use crate::knn::{
    GraphSearchParams, VertexGraph, nearest_neighbors, nearest_neighbors_on_graph_from,
};

/// How ZoomOut's full-resolution point maps are searched after the first ones.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WarmSearchParams {
    /// Leading searches that stay exhaustive (0: even the first search starts from the input
    /// point map, when there is one).
    pub exhaustive_steps: usize,
    /// The local search from each start.
    pub descent: GraphSearchParams,
    /// A second start per vertex: its exact nearest among this many area-sampled source
    /// vertices. `None`: the previous match only.
    pub seed_sample: Option<usize>,
    /// The final point map (at `k_end`) exhaustive rather than warm-started.
    pub exhaustive_final: bool,
}

/// [`WarmSearchParams`] on a source mesh.
#[derive(Clone, Copy, Debug)]
pub struct WarmSearch<'a> {
    /// The source mesh's vertex graph (the points of every search are its vertices).
    pub graph: VertexGraph<'a>,
    pub params: WarmSearchParams,
}

/// `source_from_target: [n_t]` of `fmap: [k_t, k_s]` by local searches on `warm.graph` from
/// `previous: [n_t]` and, with `seeds` (sorted source vertices), from each vertex's exact
/// nearest seed. `evecs_source: [n_s, >= k_s]`, `evecs_target: [n_t, >= k_t]`.
/// Cost `O(n_s k_s k_t)` for the pushed embedding, `O(n_t m k_t)` for `m` seeds and
/// `O(n_t k_t)` per scored neighbour; memory `O((n_s + n_t) k_t)`.
pub(super) fn warm_source_from_target(
    fmap: MatRef<'_, f64>,
    evecs_source: MatRef<'_, f64>,
    evecs_target: MatRef<'_, f64>,
    warm: &WarmSearch<'_>,
    previous: &[u32],
    seeds: Option<&[usize]>,
    par: Par,
) -> Result<Vec<u32>, FmapError> {
    let k_t = fmap.nrows();
    let points = pushed_embedding(fmap, evecs_source, par)?;
    let queries = leading_cols("evecs_target", evecs_target, k_t)?;
    let seeded: Option<Vec<u32>> = match seeds {
        Some(seeds) if seeds.len() < points.nrows() => {
            let among = crate::linalg::gather_rows(points.as_ref(), seeds, k_t);
            let nearest = nearest_neighbors(queries, among.as_ref(), par)?;
            Some(nearest.iter().map(|&i| seeds[i as usize] as u32).collect())
        }
        // Every source vertex a seed: the seeded start is the exact answer.
        Some(_) => Some(nearest_neighbors(queries, points.as_ref(), par)?),
        None => None,
    };
    let mut starts: Vec<&[u32]> = vec![previous];
    if let Some(s) = &seeded {
        starts.push(s);
    }
    Ok(nearest_neighbors_on_graph_from(
        queries,
        points.as_ref(),
        warm.graph,
        &starts,
        &warm.params.descent,
        par,
    )?)
}
