//! Half-edge-collapse decimation towards a target edge-length field.
//!
//! Used to build *anisotropically remeshed* copies of held-out training shapes, so that
//! inference settings meant for FAUST_a / SCAPE_a (one part of the body meshed coarser than the
//! rest) can be chosen without touching those test sets. Vertices never move: every collapse
//! removes one endpoint of an edge and reconnects its faces to the other, so the kept vertices
//! are a subset of the input's and ground truth carries over by index.
//!
//! Preconditions: a triangle mesh; boundary and non-manifold vertices are kept fixed (never
//! removed), so the boundary and any non-manifold structure survive unchanged.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use crate::mesh::TriMesh;
use crate::mesh::vec3::{cross, dist, dot, sub};

/// Collapse acceptance thresholds.
#[derive(Clone, Copy, Debug)]
pub struct DecimateParams {
    /// A collapse is refused if any reconnected face's unit normal turns by more than
    /// `acos(min_normal_dot)` (0.5: 60 degrees), which keeps the surface from folding.
    pub min_normal_dot: f64,
    /// A collapse is refused if a reconnected face's quality `4 sqrt(3) area / sum(edge^2)`
    /// (1 for an equilateral triangle) falls below this.
    pub min_quality: f64,
    /// Sweeps over the remaining short edges: an edge refused once may become collapsible after
    /// its neighbours change.
    pub max_sweeps: usize,
}

impl Default for DecimateParams {
    fn default() -> Self {
        Self {
            min_normal_dot: 0.5,
            min_quality: 0.2,
            max_sweeps: 6,
        }
    }
}

/// A decimated mesh and where its vertices came from.
#[derive(Clone, Debug)]
pub struct Decimated {
    pub mesh: TriMesh,
    /// `[n_new]`: for each vertex of `mesh`, its index in the input.
    pub old_from_new: Vec<u32>,
}

/// An `f64` ordered by `total_cmp`, for the heap.
#[derive(Clone, Copy)]
struct Key(f64);
impl PartialEq for Key {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other).is_eq()
    }
}
impl Eq for Key {}
impl PartialOrd for Key {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Key {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0)
    }
}

/// `(unit normal, quality)` of a triangle; quality 0 for a degenerate one.
fn normal_quality(p: &[[f64; 3]], f: [u32; 3]) -> ([f64; 3], f64) {
    let (a, b, c) = (p[f[0] as usize], p[f[1] as usize], p[f[2] as usize]);
    let n = cross(sub(b, a), sub(c, a));
    let twice_area = dot(n, n).sqrt();
    let sq = dot(sub(b, a), sub(b, a)) + dot(sub(c, b), sub(c, b)) + dot(sub(a, c), sub(a, c));
    if twice_area <= 0.0 || sq <= 0.0 || !twice_area.is_finite() {
        return ([0.0; 3], 0.0);
    }
    let unit = [n[0] / twice_area, n[1] / twice_area, n[2] / twice_area];
    (unit, 2.0 * 3f64.sqrt() * twice_area / sq)
}

struct State<'a> {
    positions: &'a [[f64; 3]],
    faces: Vec<[u32; 3]>,
    face_alive: Vec<bool>,
    vert_faces: Vec<Vec<u32>>,
    vert_alive: Vec<bool>,
    fixed: Vec<bool>,
}

impl State<'_> {
    fn neighbours(&self, v: u32) -> Vec<u32> {
        let mut out: Vec<u32> = self.vert_faces[v as usize]
            .iter()
            .flat_map(|&f| self.faces[f as usize])
            .filter(|&w| w != v)
            .collect();
        out.sort_unstable();
        out.dedup();
        out
    }

    /// Removes `u` by reconnecting its faces to `v`, if that keeps the mesh a manifold without
    /// folds or slivers; returns whether it did.
    fn try_collapse(&mut self, u: u32, v: u32, params: &DecimateParams) -> bool {
        let (ui, vi) = (u as usize, v as usize);
        if !self.vert_alive[ui] || !self.vert_alive[vi] || self.fixed[ui] {
            return false;
        }
        let shared: Vec<u32> = self.vert_faces[ui]
            .iter()
            .copied()
            .filter(|&f| self.faces[f as usize].contains(&v))
            .collect();
        // u is interior and manifold, so an edge of it lies on exactly two faces.
        if shared.len() != 2 {
            return false;
        }
        // Link condition: the common neighbours of u and v are exactly the two opposite
        // vertices; any other would pinch the surface into a non-manifold edge.
        let opposite: Vec<u32> = shared
            .iter()
            .flat_map(|&f| self.faces[f as usize])
            .filter(|&w| w != u && w != v)
            .collect();
        let nv = self.neighbours(v);
        let common = self
            .neighbours(u)
            .into_iter()
            .filter(|w| nv.binary_search(w).is_ok())
            .count();
        if common != 2 || opposite.len() != 2 || opposite[0] == opposite[1] {
            return false;
        }
        for &f in &self.vert_faces[ui] {
            if shared.contains(&f) {
                continue;
            }
            let old = self.faces[f as usize];
            let new = old.map(|w| if w == u { v } else { w });
            let (n_old, _) = normal_quality(self.positions, old);
            let (n_new, q_new) = normal_quality(self.positions, new);
            if q_new < params.min_quality || dot(n_old, n_new) < params.min_normal_dot {
                return false;
            }
            // A face that already exists around v would become a duplicate (a closed
            // tetrahedron collapsing into a double-sided triangle).
            let mut sorted = new;
            sorted.sort_unstable();
            let duplicate = self.vert_faces[vi].iter().any(|&g| {
                let mut other = self.faces[g as usize];
                other.sort_unstable();
                other == sorted
            });
            if duplicate {
                return false;
            }
        }
        for &f in &shared {
            self.face_alive[f as usize] = false;
            for w in self.faces[f as usize] {
                self.vert_faces[w as usize].retain(|&g| g != f);
            }
        }
        let moved = std::mem::take(&mut self.vert_faces[ui]);
        for &f in &moved {
            for w in &mut self.faces[f as usize] {
                if *w == u {
                    *w = v;
                }
            }
        }
        self.vert_faces[vi].extend(moved);
        self.vert_alive[ui] = false;
        true
    }
}

/// Median edge length after [`decimate_to_edge_length`] over its collapse bound: collapsing
/// every edge shorter than `h` leaves edges between `h` and about `2.5 h`, median about `1.6 h`
/// (measured on FAUST_r), so a wanted median `m` takes the bound `m / MEDIAN_OVER_BOUND`.
pub const MEDIAN_OVER_BOUND: f64 = 1.6;

/// Median edge length of `mesh` (edges counted once per face side, so interior edges twice).
pub fn median_edge(mesh: &TriMesh) -> f64 {
    median_edge_where(mesh, |_| true)
}

/// Median length of the edges whose midpoint satisfies `keep` (0 if none does).
pub fn median_edge_where(mesh: &TriMesh, keep: impl Fn([f64; 3]) -> bool) -> f64 {
    let p = &mesh.positions;
    let mut lengths: Vec<f64> = mesh
        .faces
        .iter()
        .flat_map(|f| [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])])
        .filter_map(|(a, b)| {
            let (pa, pb) = (p[a as usize], p[b as usize]);
            let mid = [
                0.5 * (pa[0] + pb[0]),
                0.5 * (pa[1] + pb[1]),
                0.5 * (pa[2] + pb[2]),
            ];
            keep(mid).then(|| dot(sub(pa, pb), sub(pa, pb)).sqrt())
        })
        .collect();
    lengths.sort_unstable_by(f64::total_cmp);
    lengths.get(lengths.len() / 2).copied().unwrap_or(0.0)
}

/// Collapses edges, shortest relative to the target first, until every remaining edge
/// `(a, b)` is at least `target_edge(midpoint)` long or cannot be collapsed.
///
/// Of an edge's endpoints the one with the larger index is removed when allowed, so vertices
/// listed first survive preferentially ([`crate::shapes::subdivide_midpoint`] lists the
/// original vertices first). `target_edge` must be positive where it matters; non-positive or
/// NaN targets leave their edges alone. Deterministic: no randomness, ties broken by index.
///
/// Cost: `O(E log E)` per sweep, `O(V + F)` memory.
pub fn decimate_to_edge_length(
    mesh: &TriMesh,
    target_edge: impl Fn([f64; 3]) -> f64,
    params: &DecimateParams,
) -> Decimated {
    let n = mesh.n_vertices();
    let p = &mesh.positions[..];
    let mut vert_faces = vec![Vec::new(); n];
    for (f, face) in mesh.faces.iter().enumerate() {
        for &w in face {
            vert_faces[w as usize].push(f as u32);
        }
    }
    // A vertex is fixed unless every edge around it has exactly two faces.
    let mut edge_faces: std::collections::HashMap<(u32, u32), u32> =
        std::collections::HashMap::with_capacity(mesh.faces.len() * 2);
    for face in &mesh.faces {
        for k in 0..3 {
            let (a, b) = (face[k], face[(k + 1) % 3]);
            *edge_faces.entry((a.min(b), a.max(b))).or_insert(0) += 1;
        }
    }
    let mut fixed = vec![false; n];
    for (&(a, b), &count) in &edge_faces {
        if count != 2 {
            fixed[a as usize] = true;
            fixed[b as usize] = true;
        }
    }
    for (v, faces) in vert_faces.iter().enumerate() {
        if faces.is_empty() {
            fixed[v] = true;
        }
    }
    let mut state = State {
        positions: p,
        faces: mesh.faces.clone(),
        face_alive: vec![true; mesh.faces.len()],
        vert_faces,
        vert_alive: vec![true; n],
        fixed,
    };
    let ratio = |a: u32, b: u32| {
        let (pa, pb) = (p[a as usize], p[b as usize]);
        let mid = [
            0.5 * (pa[0] + pb[0]),
            0.5 * (pa[1] + pb[1]),
            0.5 * (pa[2] + pb[2]),
        ];
        let h = target_edge(mid);
        if h > 0.0 { dist(pa, pb) / h } else { f64::NAN }
    };
    let mut heap: BinaryHeap<Reverse<(Key, u32, u32)>> = BinaryHeap::new();
    let push = |heap: &mut BinaryHeap<Reverse<(Key, u32, u32)>>, a: u32, b: u32| {
        let r = ratio(a, b);
        if r < 1.0 {
            heap.push(Reverse((Key(r), a.min(b), a.max(b))));
        }
    };
    for _ in 0..params.max_sweeps {
        for v in 0..n as u32 {
            if state.vert_alive[v as usize] {
                for w in state.neighbours(v) {
                    if w > v {
                        push(&mut heap, v, w);
                    }
                }
            }
        }
        let mut collapsed = 0usize;
        while let Some(Reverse((_, a, b))) = heap.pop() {
            // Prefer removing the later-listed endpoint.
            let done = state.try_collapse(b, a, params) || state.try_collapse(a, b, params);
            if done {
                collapsed += 1;
                let kept = if state.vert_alive[a as usize] { a } else { b };
                for w in state.neighbours(kept) {
                    push(&mut heap, kept, w);
                }
            }
        }
        if collapsed == 0 {
            break;
        }
    }
    let mut new_from_old = vec![u32::MAX; n];
    let mut old_from_new = Vec::new();
    for v in 0..n {
        if state.vert_alive[v] && !state.vert_faces[v].is_empty() {
            new_from_old[v] = old_from_new.len() as u32;
            old_from_new.push(v as u32);
        }
    }
    let positions = old_from_new.iter().map(|&v| p[v as usize]).collect();
    let faces = state
        .faces
        .iter()
        .zip(&state.face_alive)
        .filter(|(_, alive)| **alive)
        .map(|(f, _)| f.map(|w| new_from_old[w as usize]))
        .collect();
    Decimated {
        mesh: TriMesh::new(positions, faces),
        old_from_new,
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;
    use crate::shapes::{grid, icosphere, subdivide_midpoint, torus, zoo};

    /// Directed-edge counts: in a closed, consistently oriented manifold every directed edge
    /// appears once and its reverse once.
    fn directed_edges(mesh: &TriMesh) -> HashMap<(u32, u32), usize> {
        let mut out = HashMap::new();
        for f in &mesh.faces {
            for k in 0..3 {
                *out.entry((f[k], f[(k + 1) % 3])).or_insert(0) += 1;
            }
        }
        out
    }

    fn assert_closed_oriented_manifold(mesh: &TriMesh) {
        let edges = directed_edges(mesh);
        for (&(a, b), &count) in &edges {
            assert_eq!(count, 1, "directed edge {a}->{b} used {count} times");
            assert_eq!(
                edges.get(&(b, a)),
                Some(&1),
                "edge {a}-{b} is not shared by two faces"
            );
        }
        for f in &mesh.faces {
            assert!(
                f[0] != f[1] && f[1] != f[2] && f[0] != f[2],
                "degenerate face {f:?}"
            );
        }
    }

    fn euler(mesh: &TriMesh) -> i64 {
        let e = directed_edges(mesh).len() / 2;
        mesh.n_vertices() as i64 - e as i64 + mesh.n_faces() as i64
    }

    fn median_length(mesh: &TriMesh, keep: impl Fn([f64; 3]) -> bool) -> f64 {
        let mut l: Vec<f64> = directed_edges(mesh)
            .keys()
            .filter(|(a, b)| a < b)
            .filter_map(|&(a, b)| {
                let (pa, pb) = (mesh.positions[a as usize], mesh.positions[b as usize]);
                let mid = [
                    (pa[0] + pb[0]) / 2.0,
                    (pa[1] + pb[1]) / 2.0,
                    (pa[2] + pb[2]) / 2.0,
                ];
                keep(mid).then(|| dist(pa, pb))
            })
            .collect();
        l.sort_unstable_by(f64::total_cmp);
        l[l.len() / 2]
    }

    #[test]
    fn uniform_target_keeps_a_closed_oriented_manifold_of_the_same_genus() {
        for (mesh, chi) in [(icosphere(4, 1.0), 2), (torus(60, 24, 1.0, 0.35), 0)] {
            let input_edge = median_length(&mesh, |_| true);
            let out = decimate_to_edge_length(&mesh, |_| 2.0 * input_edge, &Default::default());
            assert_closed_oriented_manifold(&out.mesh);
            assert_eq!(euler(&out.mesh), chi);
            assert!(
                out.mesh.n_vertices() * 3 < mesh.n_vertices(),
                "{} -> {} vertices",
                mesh.n_vertices(),
                out.mesh.n_vertices()
            );
            // Kept vertices are input vertices, in input order.
            assert!(out.old_from_new.windows(2).all(|w| w[0] < w[1]));
            for (new, &old) in out.old_from_new.iter().enumerate() {
                assert_eq!(out.mesh.positions[new], mesh.positions[old as usize]);
            }
            // The bound is a lower bound on what was collapsed: the median edge ends above it.
            let edge = median_length(&out.mesh, |_| true);
            assert!(edge > 2.0 * input_edge && edge < 5.0 * input_edge, "{edge}");
        }
    }

    #[test]
    fn faces_stay_outward_on_a_sphere() {
        let mesh = icosphere(4, 1.0);
        let out = decimate_to_edge_length(&mesh, |_| 0.2, &Default::default());
        for f in &out.mesh.faces {
            let (n, q) = normal_quality(&out.mesh.positions, *f);
            let c = f.map(|v| out.mesh.positions[v as usize]);
            let centroid = [
                (c[0][0] + c[1][0] + c[2][0]) / 3.0,
                (c[0][1] + c[1][1] + c[2][1]) / 3.0,
                (c[0][2] + c[1][2] + c[2][2]) / 3.0,
            ];
            assert!(
                dot(n, centroid) > 0.5 * dot(centroid, centroid).sqrt(),
                "{f:?}"
            );
            assert!(q >= DecimateParams::default().min_quality, "quality {q}");
        }
    }

    #[test]
    fn a_ramped_target_gives_a_coarse_side_and_a_dense_side() {
        // The FAUST_a-like case: edges twice as long on one side of the plane x = 0.
        let mesh = subdivide_midpoint(&icosphere(4, 1.0));
        let h = median_length(&mesh, |_| true);
        let out = decimate_to_edge_length(
            &mesh,
            |p| if p[0] > 0.0 { 4.0 * h } else { 2.0 * h },
            &Default::default(),
        );
        assert_closed_oriented_manifold(&out.mesh);
        let dense = median_length(&out.mesh, |p| p[0] < -0.2);
        let coarse = median_length(&out.mesh, |p| p[0] > 0.2);
        assert!(
            coarse / dense > 1.6 && coarse / dense < 2.5,
            "{dense} {coarse}"
        );
    }

    #[test]
    fn boundary_vertices_are_kept() {
        let mesh = grid(30, 20, 1.0, 0.7);
        let boundary = |m: &TriMesh| -> Vec<[f64; 3]> {
            let e = directed_edges(m);
            let mut out: Vec<[f64; 3]> = e
                .keys()
                .filter(|(a, b)| !e.contains_key(&(*b, *a)))
                .map(|&(a, _)| m.positions[a as usize])
                .collect();
            out.sort_by(|p, q| p.partial_cmp(q).unwrap_or(std::cmp::Ordering::Equal));
            out
        };
        let out = decimate_to_edge_length(&mesh, |_| 0.1, &Default::default());
        assert!(out.mesh.n_vertices() < mesh.n_vertices() / 2);
        assert_eq!(boundary(&out.mesh), boundary(&mesh));
    }

    #[test]
    fn zero_or_nan_targets_change_nothing_and_awkward_meshes_survive() {
        let mesh = icosphere(2, 1.0);
        for h in [0.0, f64::NAN, -1.0] {
            let out = decimate_to_edge_length(&mesh, |_| h, &Default::default());
            assert_eq!(out.mesh.faces, mesh.faces);
        }
        for (name, mesh) in zoo() {
            let out = decimate_to_edge_length(&mesh, |_| 0.5, &Default::default());
            let n = out.mesh.n_vertices() as u32;
            assert!(
                out.mesh.faces.iter().flatten().all(|&v| v < n),
                "{name}: face index out of range"
            );
            // Never two faces on the same three vertices unless the input had them.
            let mut seen = std::collections::HashSet::new();
            let input_dups = mesh.faces.len()
                - mesh
                    .faces
                    .iter()
                    .map(|f| {
                        let mut s = *f;
                        s.sort_unstable();
                        s
                    })
                    .collect::<std::collections::HashSet<_>>()
                    .len();
            let dups = out
                .mesh
                .faces
                .iter()
                .filter(|f| {
                    let mut s = **f;
                    s.sort_unstable();
                    !seen.insert(s)
                })
                .count();
            assert!(dups <= input_dups, "{name}: {dups} duplicate faces");
        }
    }
}
