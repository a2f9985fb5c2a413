//! Exact nearest neighbours in a joint space whose leading three coordinates are spatial, by
//! branch and bound on a 3D kd-tree over those coordinates.
//!
//! For `q, p` in `R^{3 + d}`, `|q - p|^2 >= |q_xyz - p_xyz|^2`, so a kd-tree node whose box is
//! farther (in 3D) than the best joint distance found so far cannot hold the winner. Seeded with
//! a good first guess (the current match of a map being refined), most of the tree is pruned and
//! each query scores a few dozen points instead of all of them; the answer is still the exact
//! minimizer. This is the re-matching search of [`crate::pdc::refine`], where the spatial block
//! (deformed source against target positions) is sharp and the spectral block keeps matches
//! from sliding.
//!
//! Distances are summed in coordinate order exactly as [`super::nearest_neighbors`] rescores its
//! candidates, and ties go to the lowest point index, so both searches return the same indices.

use faer::{MatRef, Par};

use super::{KnnError, check, per_query};

/// Points per leaf: below this a box test costs more than scoring the points.
const LEAF: usize = 12;

/// One node of the tree: the points `start..end` of the reordered set and their bounding box.
struct Node {
    lo: [f64; 3],
    hi: [f64; 3],
    start: u32,
    end: u32,
    /// Children (`usize::MAX` for a leaf).
    left: usize,
    right: usize,
}

/// A static 3D kd-tree over the leading coordinates of `points`, with the points' full rows
/// copied contiguously in tree order.
struct Tree {
    nodes: Vec<Node>,
    /// `[n_p * dim]` row-major, tree order.
    rows: Vec<f64>,
    /// Original index of each row of `rows`.
    index: Vec<u32>,
    /// Row of `rows` of each original index (the inverse of `index`).
    row_of: Vec<u32>,
    dim: usize,
}

impl Tree {
    fn new(points: MatRef<'_, f64>) -> Tree {
        let (n, dim) = points.shape();
        let mut order: Vec<u32> = (0..n as u32).collect();
        let mut nodes = Vec::with_capacity(2 * n.div_ceil(LEAF) + 1);
        build(points, &mut order, 0, &mut nodes);
        let mut rows = Vec::with_capacity(n * dim);
        for &i in &order {
            rows.extend((0..dim).map(|c| points[(i as usize, c)]));
        }
        let mut row_of = vec![0u32; n];
        for (r, &i) in order.iter().enumerate() {
            row_of[i as usize] = r as u32;
        }
        Tree {
            nodes,
            rows,
            index: order,
            row_of,
            dim,
        }
    }

    fn row(&self, r: usize) -> &[f64] {
        &self.rows[r * self.dim..(r + 1) * self.dim]
    }

    /// The exact nearest row to `q` (`[dim]`), starting from the bound of `seed` (an original
    /// point index) when given.
    fn nearest(&self, q: &[f64], seed: Option<u32>, stack: &mut Vec<usize>) -> u32 {
        let (mut best, mut best_index) = (f64::INFINITY, u32::MAX);
        // Two first guesses: the caller's seed and the spatially nearest point (which rescues
        // a bad seed). A NaN distance would prune nothing and never be beaten: skipped.
        let spatial = self.index[self.nearest_xyz(q, stack)];
        for s in seed.into_iter().chain([spatial]) {
            let d = full_distance(q, self.row(self.row_of[s as usize] as usize));
            if d < best || (d == best && s < best_index) {
                best = d;
                best_index = s;
            }
        }
        stack.clear();
        stack.push(0);
        while let Some(id) = stack.pop() {
            let node = &self.nodes[id];
            // Strict: a box at exactly the best distance may hold a tie with a lower index.
            if box_distance(q, node) > best {
                continue;
            }
            if node.left == usize::MAX {
                for r in node.start as usize..node.end as usize {
                    let row = self.row(r);
                    if let Some(d) = bounded_distance(q, row, best) {
                        let i = self.index[r];
                        if d < best || (d == best && i < best_index) {
                            best = d;
                            best_index = i;
                        }
                    }
                }
                continue;
            }
            self.push_children(q, node, stack);
        }
        best_index
    }

    /// The row nearest to `q` in the leading three coordinates alone.
    fn nearest_xyz(&self, q: &[f64], stack: &mut Vec<usize>) -> usize {
        let (mut best, mut best_row) = (f64::INFINITY, 0);
        stack.clear();
        stack.push(0);
        while let Some(id) = stack.pop() {
            let node = &self.nodes[id];
            if box_distance(q, node) >= best {
                continue;
            }
            if node.left == usize::MAX {
                for r in node.start as usize..node.end as usize {
                    let d = full_distance(&q[..3], &self.row(r)[..3]);
                    if d < best {
                        best = d;
                        best_row = r;
                    }
                }
                continue;
            }
            self.push_children(q, node, stack);
        }
        best_row
    }

    /// Pushes an inner node's children, the nearer one (in 3D) last so it is popped, and
    /// tightens the bound, first.
    fn push_children(&self, q: &[f64], node: &Node, stack: &mut Vec<usize>) {
        let (l, r) = (&self.nodes[node.left], &self.nodes[node.right]);
        if box_distance(q, l) <= box_distance(q, r) {
            stack.extend([node.right, node.left]);
        } else {
            stack.extend([node.left, node.right]);
        }
    }
}

/// Builds the subtree over `order[..]` (whose first element sits at `offset` of the whole
/// order), returns its node id.
fn build(
    points: MatRef<'_, f64>,
    order: &mut [u32],
    offset: usize,
    nodes: &mut Vec<Node>,
) -> usize {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for &i in order.iter() {
        for c in 0..3 {
            let v = points[(i as usize, c)];
            lo[c] = lo[c].min(v);
            hi[c] = hi[c].max(v);
        }
    }
    let id = nodes.len();
    nodes.push(Node {
        lo,
        hi,
        start: offset as u32,
        end: (offset + order.len()) as u32,
        left: usize::MAX,
        right: usize::MAX,
    });
    if order.len() <= LEAF {
        return id;
    }
    let axis = (0..3)
        .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
        .unwrap_or(0);
    let mid = order.len() / 2;
    order.select_nth_unstable_by(mid, |&a, &b| {
        points[(a as usize, axis)].total_cmp(&points[(b as usize, axis)])
    });
    let (left_half, right_half) = order.split_at_mut(mid);
    let left = build(points, left_half, offset, nodes);
    let right = build(points, right_half, offset + mid, nodes);
    nodes[id].left = left;
    nodes[id].right = right;
    id
}

/// Squared 3D distance from `q`'s leading coordinates to the node's box.
fn box_distance(q: &[f64], node: &Node) -> f64 {
    (0..3)
        .map(|c| {
            let t = (node.lo[c] - q[c]).max(q[c] - node.hi[c]).max(0.0);
            t * t
        })
        .sum()
}

fn full_distance(q: &[f64], p: &[f64]) -> f64 {
    q.iter()
        .zip(p)
        .map(|(a, b)| {
            let t = a - b;
            t * t
        })
        .sum()
}

/// Relative slack of the lane-parallel screen in [`bounded_distance`]: a partial sum of `m <= 2^20`
/// non-negative terms computed in any order is within `m * eps` (relative) of the exact one,
/// far below this.
const SCREEN_SLACK: f64 = 1e-9;

/// `|q - p|^2` summed in coordinate order, or `None` when `p` cannot win or tie against
/// `bound`.
///
/// A sequential sum is one long chain of dependent additions; the screen instead keeps eight
/// independent lanes (vectorizable), checks their partial sum against the bound every 16
/// coordinates (partial sums of squares never decrease), and rejects only above
/// `bound * (1 + SCREEN_SLACK)`, so rounding of the reordered sum cannot reject a point whose
/// exact distance wins or ties. Survivors, a few per query, are rescored in coordinate order,
/// so the returned distance is bit-identical to [`full_distance`] and to the GEMM search's
/// rescoring.
fn bounded_distance(q: &[f64], p: &[f64], bound: f64) -> Option<f64> {
    let limit = bound * (1.0 + SCREEN_SLACK);
    let mut lanes = [0.0f64; 8];
    let (mut qc, mut pc) = (q.chunks_exact(16), p.chunks_exact(16));
    for (chunk_q, chunk_p) in (&mut qc).zip(&mut pc) {
        for half in 0..2 {
            for (j, lane) in lanes.iter_mut().enumerate() {
                let t = chunk_q[8 * half + j] - chunk_p[8 * half + j];
                *lane += t * t;
            }
        }
        if lanes.iter().sum::<f64>() > limit {
            return None;
        }
    }
    let tail: f64 = qc
        .remainder()
        .iter()
        .zip(pc.remainder())
        .map(|(a, b)| (a - b) * (a - b))
        .sum();
    if lanes.iter().sum::<f64>() + tail > limit {
        return None;
    }
    let exact = full_distance(q, p);
    (exact <= bound).then_some(exact)
}

/// For each query (row of `queries: [n_q, 3 + d]`), the index of the closest row of
/// `points: [n_p, 3 + d]` in Euclidean distance, as [`super::nearest_neighbors`] (same
/// winner, same tie rule), pruned by a kd-tree over the three leading coordinates. `seeds:
/// [n_q]` (optional) gives a first guess per query whose distance bounds the search; a good
/// guess makes it fast, a bad one only slower. Returns `[n_q]`.
///
/// Cost: `O(n_p log n_p)` to build, then per query the points within the 3D radius of the
/// best joint distance; `O(n_p (3 + d))` memory. Non-finite inputs (whose distances are not
/// ordered) are rejected by the caller's choice of search; here a NaN distance never wins and
/// a query whose every distance is NaN gets index 0.
pub fn nearest_neighbors_spatial(
    queries: MatRef<'_, f64>,
    points: MatRef<'_, f64>,
    seeds: Option<&[u32]>,
    par: Par,
) -> Result<Vec<u32>, KnnError> {
    check(queries, points)?;
    if queries.ncols() < 3 {
        return Err(KnnError::DimensionMismatch {
            queries: queries.ncols(),
            points: 3,
        });
    }
    if let Some(s) = seeds
        && s.len() != queries.nrows()
    {
        return Err(KnnError::DimensionMismatch {
            queries: queries.nrows(),
            points: s.len(),
        });
    }
    let n_p = points.nrows();
    if queries.nrows() == 0 {
        return Ok(Vec::new());
    }
    let tree = Tree::new(points);
    // [dim, n_q] column-major: each query one contiguous column.
    let queries_t = queries.transpose().to_owned();
    let solve = |stack: &mut Vec<usize>, i: usize| {
        let seed = seeds.map(|s| s[i]).filter(|&s| (s as usize) < n_p);
        let found = tree.nearest(queries_t.col_as_slice(i), seed, stack);
        if found == u32::MAX { 0 } else { found }
    };
    Ok(per_query(
        queries.nrows(),
        par,
        || Vec::with_capacity(64),
        solve,
    ))
}

/// For each query position, the index of the nearest of `points` (Euclidean;
/// [`nearest_neighbors_spatial`] on plain positions), `[queries.len()]`: how derived meshes
/// (remeshed, decimated) carry a landmark to the vertex nearest its old position.
pub fn nearest_vertices(queries: &[[f64; 3]], points: &[[f64; 3]]) -> Result<Vec<u32>, KnnError> {
    let as_mat = |p: &[[f64; 3]]| faer::Mat::from_fn(p.len(), 3, |i, j| p[i][j]);
    nearest_neighbors_spatial(
        as_mat(queries).as_ref(),
        as_mat(points).as_ref(),
        None,
        Par::Seq,
    )
}
