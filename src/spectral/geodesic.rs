//! Graph geodesics: Dijkstra on the undirected mesh edge graph with Euclidean edge lengths.
//!
//! This is the distance of the reference evaluation (`compute_geodesic_distmat`: scipy
//! `shortest_path(method='D', directed=False)` on the mesh edges), not a surface geodesic. The
//! result at every vertex is `min over neighbours u of fl(d(u) + w(u, v))`, which does not depend on
//! the order in which the heap settles vertices; with the same f64 edge lengths it therefore
//! equals scipy's bit for bit (checked: three rows on the 5000-vertex fixture mesh, scipy 1.17.1).

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use rayon::prelude::*;

use super::SpectralError;
use crate::cancel::CancelFlag;
use crate::mesh::TriMesh;

/// Undirected weighted graph in CSR form: vertex `v`'s neighbours are
/// `neighbors[offsets[v]..offsets[v + 1]]`, ascending, with edge lengths alongside.
#[derive(Clone, Debug, PartialEq)]
pub struct EdgeGraph {
    offsets: Vec<usize>,
    neighbors: Vec<u32>,
    lengths: Vec<f64>,
}

/// Heap entry ordered so that `BinaryHeap` (a max-heap) pops the smallest distance first.
#[derive(Clone, Copy, Debug)]
struct Entry {
    dist: f64,
    vertex: u32,
}

impl PartialEq for Entry {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other) == Ordering::Equal
    }
}
impl Eq for Entry {}
impl PartialOrd for Entry {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Entry {
    fn cmp(&self, other: &Self) -> Ordering {
        other
            .dist
            .total_cmp(&self.dist)
            .then_with(|| other.vertex.cmp(&self.vertex))
    }
}

/// Reusable per-thread buffers, so repeated sources do not reallocate.
#[derive(Default)]
struct Scratch {
    dist: Vec<f64>,
    heap: BinaryHeap<Entry>,
}

impl EdgeGraph {
    /// The unique edges of the mesh's triangles (each face contributes its three sides once a
    /// side; shared and non-manifold edges are merged), with length `|p_i - p_j|` in f64.
    /// Repeated indices inside a face add no self-loop. Unreferenced vertices are isolated.
    ///
    /// Errors: a face index `>= n_vertices`, a non-finite coordinate, more than `u32::MAX`
    /// vertices.
    pub fn new(mesh: &TriMesh) -> Result<Self, SpectralError> {
        let n = mesh.n_vertices();
        if n > u32::MAX as usize {
            return Err(SpectralError::InvalidInput("too many vertices".into()));
        }
        if mesh.positions.iter().flatten().any(|c| !c.is_finite()) {
            return Err(SpectralError::InvalidInput(
                "non-finite vertex coordinate".into(),
            ));
        }
        let mut edges: Vec<(u32, u32)> = Vec::with_capacity(mesh.n_faces() * 3);
        for (fi, f) in mesh.faces.iter().enumerate() {
            if let Some(&bad) = f.iter().find(|&&i| i as usize >= n) {
                return Err(SpectralError::InvalidInput(format!(
                    "face {fi} references vertex {bad} but the mesh has {n}"
                )));
            }
            for (a, b) in [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])] {
                if a != b {
                    edges.push((a.min(b), a.max(b)));
                }
            }
        }
        edges.sort_unstable();
        edges.dedup();
        let p = &mesh.positions;
        let triples = edges.iter().map(|&(a, b)| {
            let (pa, pb) = (p[a as usize], p[b as usize]);
            let d = [pa[0] - pb[0], pa[1] - pb[1], pa[2] - pb[2]];
            (a, b, (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt())
        });
        Self::build(n, triples.collect())
    }

    /// A graph from explicit undirected edges `(u, v, length)`; duplicates keep the shortest
    /// length (as scipy does for `directed=False`). Self-loops are ignored.
    ///
    /// Errors: an endpoint `>= n_vertices`, a length that is negative or not finite.
    pub fn from_edges(
        n_vertices: usize,
        edges: &[(usize, usize, f64)],
    ) -> Result<Self, SpectralError> {
        if n_vertices > u32::MAX as usize {
            return Err(SpectralError::InvalidInput("too many vertices".into()));
        }
        let mut triples = Vec::with_capacity(edges.len());
        for &(u, v, w) in edges {
            if u >= n_vertices || v >= n_vertices {
                return Err(SpectralError::InvalidInput(format!(
                    "edge ({u}, {v}) out of range for {n_vertices} vertices"
                )));
            }
            if !(w.is_finite() && w >= 0.0) {
                return Err(SpectralError::InvalidInput(format!(
                    "edge ({u}, {v}) has invalid length {w}"
                )));
            }
            if u != v {
                triples.push((u.min(v) as u32, u.max(v) as u32, w));
            }
        }
        triples.sort_unstable_by(|a, b| (a.0, a.1).cmp(&(b.0, b.1)).then(a.2.total_cmp(&b.2)));
        triples.dedup_by(|later, first| (later.0, later.1) == (first.0, first.1));
        Self::build(n_vertices, triples)
    }

    /// CSR from unique sorted `(a < b, length)` pairs.
    fn build(n: usize, edges: Vec<(u32, u32, f64)>) -> Result<Self, SpectralError> {
        let mut degree = vec![0usize; n + 1];
        for &(a, b, _) in &edges {
            degree[a as usize + 1] += 1;
            degree[b as usize + 1] += 1;
        }
        for i in 0..n {
            degree[i + 1] += degree[i];
        }
        let offsets = degree;
        let mut fill = offsets.clone();
        let mut neighbors = vec![0u32; 2 * edges.len()];
        let mut lengths = vec![0.0f64; 2 * edges.len()];
        for &(a, b, w) in &edges {
            for (from, to) in [(a, b), (b, a)] {
                let slot = &mut fill[from as usize];
                neighbors[*slot] = to;
                lengths[*slot] = w;
                *slot += 1;
            }
        }
        // Edges arrive sorted by (a, b), so each row is already ascending except that the
        // smaller neighbours (from the `(b, a)` direction) and larger ones interleave: sort rows.
        for v in 0..n {
            let (s, e) = (offsets[v], offsets[v + 1]);
            let mut row: Vec<(u32, f64)> = neighbors[s..e]
                .iter()
                .copied()
                .zip(lengths[s..e].iter().copied())
                .collect();
            row.sort_unstable_by_key(|x| x.0);
            for (k, (nb, w)) in row.into_iter().enumerate() {
                neighbors[s + k] = nb;
                lengths[s + k] = w;
            }
        }
        Ok(Self {
            offsets,
            neighbors,
            lengths,
        })
    }

    pub fn n_vertices(&self) -> usize {
        self.offsets.len() - 1
    }

    /// Number of undirected edges.
    pub fn n_edges(&self) -> usize {
        self.neighbors.len() / 2
    }

    /// Neighbours of `v` with edge lengths (ascending by neighbour). Panics if `v >= n_vertices`.
    pub fn neighbors(&self, v: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let r = self.offsets[v]..self.offsets[v + 1];
        self.neighbors[r.clone()]
            .iter()
            .map(|&u| u as usize)
            .zip(self.lengths[r].iter().copied())
    }

    fn check_source(&self, source: usize) -> Result<(), SpectralError> {
        if source >= self.n_vertices() {
            return Err(SpectralError::InvalidInput(format!(
                "source {source} out of range for {} vertices",
                self.n_vertices()
            )));
        }
        Ok(())
    }

    /// Dijkstra from `source` (checked by the caller) into `s.dist`.
    fn run(&self, source: usize, s: &mut Scratch) {
        let n = self.n_vertices();
        s.dist.clear();
        s.dist.resize(n, f64::INFINITY);
        s.heap.clear();
        s.dist[source] = 0.0;
        s.heap.push(Entry {
            dist: 0.0,
            vertex: source as u32,
        });
        while let Some(Entry { dist, vertex }) = s.heap.pop() {
            let u = vertex as usize;
            // Lazy deletion: a stale entry for an already improved vertex.
            if dist > s.dist[u] {
                continue;
            }
            let (a, b) = (self.offsets[u], self.offsets[u + 1]);
            for (&v, &w) in self.neighbors[a..b].iter().zip(&self.lengths[a..b]) {
                let nd = dist + w;
                if nd < s.dist[v as usize] {
                    s.dist[v as usize] = nd;
                    s.heap.push(Entry {
                        dist: nd,
                        vertex: v,
                    });
                }
            }
        }
    }

    /// The vertices within graph distance `radius` of `source`, as `(vertex, distance)` in
    /// ascending order of distance (ties by vertex), `source` first: Dijkstra stopped at
    /// `radius`, with memory and time proportional to the ball, not the mesh. Errors if
    /// `source >= n_vertices`.
    pub fn within(&self, source: usize, radius: f64) -> Result<Vec<(u32, f64)>, SpectralError> {
        self.check_source(source)?;
        let mut dist: std::collections::HashMap<u32, f64> = std::collections::HashMap::new();
        let mut heap = BinaryHeap::new();
        let mut settled = Vec::new();
        dist.insert(source as u32, 0.0);
        heap.push(Entry {
            dist: 0.0,
            vertex: source as u32,
        });
        while let Some(Entry { dist: d, vertex }) = heap.pop() {
            if dist.get(&vertex).is_some_and(|&best| d > best) {
                continue;
            }
            settled.push((vertex, d));
            let u = vertex as usize;
            let (a, b) = (self.offsets[u], self.offsets[u + 1]);
            for (&v, &w) in self.neighbors[a..b].iter().zip(&self.lengths[a..b]) {
                let nd = d + w;
                if nd <= radius && dist.get(&v).is_none_or(|&best| nd < best) {
                    dist.insert(v, nd);
                    heap.push(Entry {
                        dist: nd,
                        vertex: v,
                    });
                }
            }
        }
        Ok(settled)
    }

    /// Shortest-path distances from `source` to every vertex, `[n_vertices]`; unreachable
    /// vertices get `f64::INFINITY`. Errors if `source >= n_vertices`.
    pub fn distances_from(&self, source: usize) -> Result<Vec<f64>, SpectralError> {
        self.check_source(source)?;
        let mut s = Scratch::default();
        self.run(source, &mut s);
        Ok(s.dist)
    }

    /// One distance row per source, `[sources.len()][n_vertices]`, in the order given,
    /// computed in parallel (rayon). Deterministic: each row equals [`Self::distances_from`].
    pub fn distances_from_many(&self, sources: &[usize]) -> Result<Vec<Vec<f64>>, SpectralError> {
        for &s in sources {
            self.check_source(s)?;
        }
        Ok(sources
            .par_iter()
            .map_init(Scratch::default, |s, &src| {
                self.run(src, s);
                s.dist.clone()
            })
            .collect())
    }

    /// The full distance matrix, row-major `[n_vertices * n_vertices]` f32 (row `i` = distances
    /// from `i`), as stored by the evaluation caches. Memory: `4 n^2` bytes (100 MB at 5k).
    ///
    /// `cancel` is checked before every row; a cancelled run returns
    /// [`SpectralError::Cancelled`]. Errors if `n^2` overflows `usize`.
    pub fn all_pairs_row_major_f32(&self, cancel: &CancelFlag) -> Result<Vec<f32>, SpectralError> {
        let n = self.n_vertices();
        let len = n
            .checked_mul(n)
            .ok_or_else(|| SpectralError::InvalidInput("distance matrix too large".into()))?;
        let mut out = vec![0.0f32; len];
        if n == 0 {
            return Ok(out);
        }
        out.par_chunks_mut(n)
            .enumerate()
            .try_for_each_init(Scratch::default, |s, (i, row)| {
                if cancel.is_cancelled() {
                    return Err(SpectralError::Cancelled);
                }
                self.run(i, s);
                for (o, &d) in row.iter_mut().zip(&s.dist) {
                    *o = d as f32;
                }
                Ok(())
            })?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::EdgeGraph;
    use crate::shapes::icosphere;

    #[test]
    fn within_is_the_full_dijkstra_cut_at_the_radius() {
        let graph = EdgeGraph::new(&icosphere(3, 1.0)).expect("graph");
        let full = graph.distances_from(5).expect("row");
        let ball = graph.within(5, 0.8).expect("ball");
        assert_eq!(ball[0], (5, 0.0));
        assert!(ball.windows(2).all(|w| w[0].1 <= w[1].1));
        let mut expected: Vec<u32> = (0..full.len() as u32)
            .filter(|&v| full[v as usize] <= 0.8)
            .collect();
        let mut got: Vec<u32> = ball.iter().map(|&(v, _)| v).collect();
        got.sort_unstable();
        expected.sort_unstable();
        assert_eq!(got, expected);
        assert!(ball.iter().all(|&(v, d)| d == full[v as usize]));
        assert!(graph.within(10_000, 1.0).is_err());
    }
}
