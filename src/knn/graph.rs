//! Nearest neighbours restricted to a mesh neighbourhood: polish a match found among sampled
//! points into a match among all of them.
//!
//! A search among `m` of the `n_p` points costs `m / n_p` of an exhaustive one but quantizes every
//! answer to the samples. When the points are the vertices of a mesh and the embedding is smooth
//! on it (a truncated spectral embedding is), the exact nearest vertex lies within a ring or two
//! of the nearest sample, so scoring the rings around the sampled answer and then walking
//! downhill along edges recovers it for a few dozen distances per query. This is a local search:
//! it returns a vertex at least as close as its start and a local minimum of the distance over
//! the graph, not a certified global minimum.

use faer::sparse::SymbolicSparseColMatRef;
use faer::{MatRef, Par};

use super::{KnnError, check, per_query};

/// Vertex adjacency read off a symmetric sparsity pattern (e.g. a mesh Laplacian): the rows of
/// column `v` are the neighbours of `v` (`v` itself, the diagonal, is skipped).
#[derive(Clone, Copy, Debug)]
pub struct VertexGraph<'a> {
    pattern: SymbolicSparseColMatRef<'a, usize>,
}

impl<'a> VertexGraph<'a> {
    /// `pattern: [n, n]`, symmetric.
    pub fn new(pattern: SymbolicSparseColMatRef<'a, usize>) -> Self {
        Self { pattern }
    }

    pub fn n_vertices(&self) -> usize {
        self.pattern.ncols()
    }

    /// The neighbours of `v` (not `v` itself).
    pub fn neighbors(&self, v: usize) -> impl Iterator<Item = usize> + '_ {
        self.pattern
            .row_idx_of_col_raw(v)
            .iter()
            .copied()
            .filter(move |&u| u != v)
    }
}

/// Parameters of [`nearest_neighbors_on_graph`].
#[derive(Clone, Copy, Debug)]
pub struct GraphSearchParams {
    /// Rings around the start scored exhaustively (0: only the walk).
    pub rings: usize,
    /// Downhill moves along edges after the rings, at most.
    pub max_moves: usize,
}

impl Default for GraphSearchParams {
    fn default() -> Self {
        Self {
            rings: 2,
            max_moves: 16,
        }
    }
}

/// For each query (row of `queries: [n_q, d]`), a point (row of `points: [n_p, d]`, the vertices
/// of `graph`) at least as close as `start[q]` in Euclidean distance: the closest within
/// `params.rings` rings of the start, then steepest descent over 1-rings until no neighbour is
/// closer or `params.max_moves` is reached. Ties keep the current point. Returns `[n_q]`.
///
/// Cost per query: the ring sizes plus `~degree` distances per move, each `O(d)`; memory
/// `O((n_q + n_p) d)` for row-major copies.
pub fn nearest_neighbors_on_graph(
    queries: MatRef<'_, f64>,
    points: MatRef<'_, f64>,
    graph: VertexGraph<'_>,
    start: &[u32],
    params: &GraphSearchParams,
    par: Par,
) -> Result<Vec<u32>, KnnError> {
    check(queries, points)?;
    let (n_q, n_p) = (queries.nrows(), points.nrows());
    if graph.n_vertices() != n_p {
        return Err(KnnError::GraphMismatch {
            graph: graph.n_vertices(),
            points: n_p,
        });
    }
    if start.len() != n_q {
        return Err(KnnError::StartCount {
            starts: start.len(),
            queries: n_q,
        });
    }
    if let Some((position, &value)) = start.iter().enumerate().find(|&(_, &s)| s as usize >= n_p) {
        return Err(KnnError::StartOutOfRange {
            position,
            value,
            n: n_p,
        });
    }
    // [d, n] column-major: every row one contiguous slice.
    let points_t = points.transpose().to_owned();
    let queries_t = queries.transpose().to_owned();
    let solve = |visited: &mut Vec<usize>, q: usize| {
        let query = queries_t.col_as_slice(q);
        let dist = |p: usize| squared_distance(query, points_t.col_as_slice(p));
        let mut best = start[q] as usize;
        let mut best_d = dist(best);
        visited.clear();
        visited.push(best);
        // Rings: breadth-first from the start, every vertex scored once.
        let mut frontier = 0..1;
        for _ in 0..params.rings {
            let end = visited.len();
            for i in frontier.clone() {
                for u in graph.neighbors(visited[i]) {
                    if !visited.contains(&u) {
                        visited.push(u);
                        let d = dist(u);
                        if d < best_d {
                            (best, best_d) = (u, d);
                        }
                    }
                }
            }
            frontier = end..visited.len();
        }
        // Walk: move to the closest neighbour while it is strictly closer.
        for _ in 0..params.max_moves {
            let mut next = (best, best_d);
            for u in graph.neighbors(best) {
                let d = dist(u);
                if d < next.1 {
                    next = (u, d);
                }
            }
            if next.0 == best {
                break;
            }
            (best, best_d) = next;
        }
        best as u32
    };
    Ok(per_query(n_q, par, || Vec::with_capacity(64), solve))
}

/// `|a - b|^2` in eight independent lanes: a single running sum is one chain of dependent
/// additions, which the compiler may not reorder and so cannot vectorize.
fn squared_distance(a: &[f64], b: &[f64]) -> f64 {
    let mut lanes = [0.0f64; 8];
    let (mut a8, mut b8) = (a.chunks_exact(8), b.chunks_exact(8));
    for (ca, cb) in (&mut a8).zip(&mut b8) {
        for l in 0..8 {
            let t = ca[l] - cb[l];
            lanes[l] += t * t;
        }
    }
    let tail: f64 = a8
        .remainder()
        .iter()
        .zip(b8.remainder())
        .map(|(x, y)| (x - y) * (x - y))
        .sum();
    lanes.iter().sum::<f64>() + tail
}
