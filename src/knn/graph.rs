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
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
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
    nearest_neighbors_on_graph_from(queries, points, graph, &[start], params, par)
}

/// [`nearest_neighbors_on_graph`] from several starts per query (`starts[i]: [n_q]`, at least
/// one list): the local search runs from each start and the closest of the results wins (ties:
/// the earliest start list). With one list it is exactly [`nearest_neighbors_on_graph`]; each
/// further list adds its own rings and walk per query.
pub fn nearest_neighbors_on_graph_from(
    queries: MatRef<'_, f64>,
    points: MatRef<'_, f64>,
    graph: VertexGraph<'_>,
    starts: &[&[u32]],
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
    if starts.is_empty() {
        return Err(KnnError::StartCount {
            starts: 0,
            queries: n_q,
        });
    }
    for start in starts {
        if start.len() != n_q {
            return Err(KnnError::StartCount {
                starts: start.len(),
                queries: n_q,
            });
        }
        if let Some((position, &value)) =
            start.iter().enumerate().find(|&(_, &s)| s as usize >= n_p)
        {
            return Err(KnnError::StartOutOfRange {
                position,
                value,
                n: n_p,
            });
        }
    }
    // [d, n] column-major: every row one contiguous slice.
    let points_t = points.transpose().to_owned();
    let queries_t = queries.transpose().to_owned();
    let solve = |visited: &mut Vec<usize>, q: usize| {
        let query = queries_t.col_as_slice(q);
        let dist = |p: usize| squared_distance(query, points_t.col_as_slice(p));
        let mut winner = (f64::INFINITY, 0usize);
        for (i, start) in starts.iter().enumerate() {
            let s = start[q];
            // A start equal to an earlier list's descends the same way.
            if starts[..i].iter().any(|earlier| earlier[q] == s) {
                continue;
            }
            let found = local_search(s as usize, dist, graph, params, visited);
            // The first start's result stands unless a later one is strictly closer (also
            // when distances are NaN).
            if i == 0 || found.0 < winner.0 {
                winner = found;
            }
        }
        winner.1 as u32
    };
    Ok(per_query(n_q, par, || Vec::with_capacity(64), solve))
}

/// Rings around `start`, then the downhill walk: `(squared distance, point)` of the result.
/// `visited` is scratch (it ends with `start` first).
fn local_search(
    start: usize,
    dist: impl Fn(usize) -> f64,
    graph: VertexGraph<'_>,
    params: &GraphSearchParams,
    visited: &mut Vec<usize>,
) -> (f64, usize) {
    let mut best = start;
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
    (best_d, best)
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

#[cfg(test)]
mod tests {
    use super::*;
    use faer::Mat;
    use faer::sparse::SymbolicSparseColMat;

    /// The `nx x ny` grid graph (4-neighbours, diagonal included as a Laplacian's would be).
    fn grid_pattern(nx: usize, ny: usize) -> SymbolicSparseColMat<usize> {
        let n = nx * ny;
        let (mut col_ptr, mut row_idx) = (vec![0], Vec::new());
        for v in 0..n {
            let (i, j) = (v % nx, v / nx);
            let mut rows = vec![v];
            if i > 0 {
                rows.push(v - 1);
            }
            if i + 1 < nx {
                rows.push(v + 1);
            }
            if j > 0 {
                rows.push(v - nx);
            }
            if j + 1 < ny {
                rows.push(v + nx);
            }
            rows.sort_unstable();
            row_idx.extend(rows);
            col_ptr.push(row_idx.len());
        }
        SymbolicSparseColMat::new_checked(n, n, col_ptr, None, row_idx)
    }

    /// Seeded uniform values in `[0, 1)`.
    fn uniform(n: usize, seed: u64) -> Vec<f64> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (s >> 11) as f64 / (1u64 << 53) as f64
            })
            .collect()
    }

    #[test]
    fn a_convex_distance_on_the_graph_is_descended_to_the_exhaustive_answer() {
        // Grid vertices at their own coordinates: the distance to any query is unimodal along
        // the grid's monotone paths, so the walk from any start reaches the exact nearest
        // vertex when it may take enough moves (at most nx + ny).
        let (nx, ny) = (30, 20);
        let pattern = grid_pattern(nx, ny);
        let graph = VertexGraph::new(pattern.as_ref());
        let points = Mat::from_fn(nx * ny, 2, |v, c| [(v % nx) as f64, (v / nx) as f64][c]);
        let (u, w) = (uniform(200, 1), uniform(200, 2));
        let queries = Mat::from_fn(200, 2, |q, c| {
            [u[q] * (nx - 1) as f64, w[q] * (ny - 1) as f64][c]
        });
        let start: Vec<u32> = uniform(200, 3)
            .iter()
            .map(|x| (x * (nx * ny) as f64) as u32)
            .collect();
        let params = GraphSearchParams {
            rings: 0,
            max_moves: nx + ny,
        };
        let exhaustive = crate::knn::nearest_neighbors(queries.as_ref(), points.as_ref(), Par::Seq)
            .expect("exhaustive");
        for par in [Par::Seq, Par::rayon(2)] {
            let got = nearest_neighbors_on_graph(
                queries.as_ref(),
                points.as_ref(),
                graph,
                &start,
                &params,
                par,
            )
            .expect("descent");
            assert_eq!(got, exhaustive);
        }
    }

    #[test]
    fn several_starts_keep_the_closest_of_the_single_start_searches() {
        // Random points on the grid graph: the distance has many local minima, so single-start
        // searches disagree and the multi-start one must pick the closest of them per query.
        let (nx, ny, d) = (25, 25, 6);
        let pattern = grid_pattern(nx, ny);
        let graph = VertexGraph::new(pattern.as_ref());
        let n = nx * ny;
        let pv = uniform(n * d, 4);
        let points = Mat::from_fn(n, d, |v, c| pv[v * d + c]);
        let qv = uniform(100 * d, 5);
        let queries = Mat::from_fn(100, d, |q, c| qv[q * d + c]);
        let start = |seed| -> Vec<u32> {
            uniform(100, seed)
                .iter()
                .map(|x| (x * n as f64) as u32)
                .collect()
        };
        let (a, b) = (start(6), start(7));
        let params = GraphSearchParams::default();
        let one = |s: &[u32]| {
            nearest_neighbors_on_graph(
                queries.as_ref(),
                points.as_ref(),
                graph,
                s,
                &params,
                Par::Seq,
            )
            .expect("search")
        };
        let (ra, rb) = (one(&a), one(&b));
        assert_ne!(ra, rb, "the test needs disagreeing starts");
        let both = nearest_neighbors_on_graph_from(
            queries.as_ref(),
            points.as_ref(),
            graph,
            &[&a, &b],
            &params,
            Par::rayon(2),
        )
        .expect("search");
        let dist = |q: usize, p: u32| {
            (0..d)
                .map(|c| (queries[(q, c)] - points[(p as usize, c)]).powi(2))
                .sum::<f64>()
        };
        for q in 0..100 {
            let want = if dist(q, rb[q]) < dist(q, ra[q]) {
                rb[q]
            } else {
                ra[q]
            };
            assert_eq!(both[q], want, "query {q}");
        }
        // One start list is the single-start search; no list is an error.
        assert_eq!(
            nearest_neighbors_on_graph_from(
                queries.as_ref(),
                points.as_ref(),
                graph,
                &[&a],
                &params,
                Par::Seq
            )
            .expect("search"),
            ra
        );
        assert!(
            nearest_neighbors_on_graph_from(
                queries.as_ref(),
                points.as_ref(),
                graph,
                &[],
                &params,
                Par::Seq
            )
            .is_err()
        );
    }
}
