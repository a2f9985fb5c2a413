//! Connected components of a validated mesh and its main part.
//!
//! Real meshes come in pieces: a body with separate eyeballs and teeth, a hair or hat shell, an
//! STL export whose every triangle has its own three vertices. The spectral basis of a disjoint
//! union is the union of its parts' bases (one constant function per part, each part's own
//! spectrum interleaved), which has no counterpart on a connected shape, so pdcmatch matches
//! one part intrinsically, the **main part** (the component with the largest area), and places
//! the others in space afterwards ([`crate::assemble`]).
//!
//! Vertices with bitwise-equal positions are **welded** when that joins components (an unwelded
//! export is one surface, not a triangle soup); a duplicate vertex inside one connected surface
//! (a seam) is left as the caller made it. Welding is exact, never by distance: two vertices that
//! merely lie close (a hand touching a thigh) stay apart.
//!
//! Cost: `O(n log n + F)` time (one sort of the positions, one union-find pass), `O(n + F)`
//! memory.

use super::TriMesh;
use super::union_find::UnionFind;
use super::vec3::triangle_area;

/// Components listed one by one in a [`super::MeshReport`]; the rest are counted.
pub const LISTED_COMPONENTS: usize = 16;

/// One connected component, as the report lists it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct ComponentSummary {
    /// Distinct (welded) vertices of the component.
    pub vertices: usize,
    pub faces: usize,
    /// The component's share of the mesh's total area, in `[0, 1]`.
    pub area_share: f64,
    /// `true` for the main part, matched intrinsically; the others are carried along.
    pub main: bool,
}

/// The component structure of a mesh (indices refer to the input's vertices).
#[derive(Clone, Debug, PartialEq)]
pub struct Components {
    /// `[n]`: for each input vertex, the input vertex it is welded to (itself when it has no
    /// earlier bitwise-equal twin).
    pub weld_to: Vec<u32>,
    /// Input vertices welded to an earlier one.
    pub welded: usize,
    /// `[n]`: the component of each input vertex, components numbered by decreasing area (0 is
    /// the main part); [`UNREFERENCED`] for a vertex that no face uses.
    pub component_of: Vec<u32>,
    /// `[n_components]`, by decreasing area.
    pub summaries: Vec<ComponentSummary>,
}

/// [`Components::component_of`] of a vertex that no face uses.
pub const UNREFERENCED: u32 = u32::MAX;

impl Components {
    /// Whether the mesh is one surface with no welded vertices (the main part is the mesh).
    pub fn is_trivial(&self) -> bool {
        self.welded == 0 && self.summaries.len() <= 1
    }
}

/// Splits the faces into connected components, welding bitwise-equal vertices first when that
/// joins components (an unwelded export), and not otherwise (a seam inside one surface is kept
/// as the caller made it, so a one-surface mesh is prepared exactly as given).
///
/// Precondition: `mesh` is validated (indices in range, no degenerate face). Deterministic: ties
/// in area are broken by the smallest vertex index of the component.
pub fn components(mesh: &TriMesh) -> Components {
    let n = mesh.n_vertices();
    let identity: Vec<u32> = (0..n as u32).collect();
    let raw = split(mesh, &identity);
    let weld_to = weld(&mesh.positions);
    if weld_to == identity {
        return raw;
    }
    let welded = split(mesh, &weld_to);
    if welded.summaries.len() < raw.summaries.len() {
        welded
    } else {
        raw
    }
}

/// The components of `mesh` with every vertex `v` replaced by `weld_to[v]`.
fn split(mesh: &TriMesh, weld_to: &[u32]) -> Components {
    let n = mesh.n_vertices();
    let weld_to = weld_to.to_vec();
    let welded = weld_to
        .iter()
        .enumerate()
        .filter(|&(i, &w)| w as usize != i)
        .count();
    let mut sets = UnionFind::new(n);
    let mut referenced = vec![false; n];
    for f in &mesh.faces {
        let [a, b, c] = f.map(|i| weld_to.get(i as usize).copied().unwrap_or(i));
        sets.union(a, b);
        sets.union(b, c);
        for v in [a, b, c] {
            if let Some(r) = referenced.get_mut(v as usize) {
                *r = true;
            }
        }
    }
    // Per root: area, face count, smallest vertex, distinct vertex count.
    let mut root_stats: std::collections::HashMap<u32, (f64, usize, u32, usize)> =
        std::collections::HashMap::new();
    let mut total_area = 0.0;
    for f in &mesh.faces {
        let p = |k: usize| {
            mesh.positions
                .get(f[k] as usize)
                .copied()
                .unwrap_or_default()
        };
        let area = triangle_area(p(0), p(1), p(2));
        total_area += area;
        let root = sets.find(weld_to.get(f[0] as usize).copied().unwrap_or(f[0]));
        let e = root_stats.entry(root).or_insert((0.0, 0, u32::MAX, 0));
        e.0 += area;
        e.1 += 1;
    }
    for v in 0..n {
        if weld_to[v] as usize == v && referenced[v] {
            let root = sets.find(v as u32);
            if let Some(e) = root_stats.get_mut(&root) {
                e.2 = e.2.min(v as u32);
                e.3 += 1;
            }
        }
    }
    let mut order: Vec<(u32, (f64, usize, u32, usize))> = root_stats.into_iter().collect();
    order.sort_by(|a, b| b.1.0.total_cmp(&a.1.0).then(a.1.2.cmp(&b.1.2)));
    let index_of_root: std::collections::HashMap<u32, u32> = order
        .iter()
        .enumerate()
        .map(|(i, (root, _))| (*root, i as u32))
        .collect();
    let component_of = (0..n)
        .map(|v| {
            let w = weld_to[v] as usize;
            if referenced.get(w).copied().unwrap_or(false) {
                index_of_root
                    .get(&sets.find(w as u32))
                    .copied()
                    .unwrap_or(UNREFERENCED)
            } else {
                UNREFERENCED
            }
        })
        .collect();
    let summaries = order
        .iter()
        .enumerate()
        .map(|(i, (_, (area, faces, _, vertices)))| ComponentSummary {
            vertices: *vertices,
            faces: *faces,
            area_share: if total_area > 0.0 {
                area / total_area
            } else {
                0.0
            },
            main: i == 0,
        })
        .collect();
    Components {
        weld_to,
        welded,
        component_of,
        summaries,
    }
}

/// `[n]`: the first vertex with each vertex's exact position (`-0.0` and `0.0` are equal).
fn weld(positions: &[[f64; 3]]) -> Vec<u32> {
    let key = |p: &[f64; 3]| p.map(|c| if c == 0.0 { 0u64 } else { c.to_bits() });
    let mut order: Vec<u32> = (0..positions.len() as u32).collect();
    order.sort_unstable_by_key(|&i| (key(&positions[i as usize]), i));
    let mut weld_to: Vec<u32> = (0..positions.len() as u32).collect();
    for group in order.chunk_by(|&a, &b| key(&positions[a as usize]) == key(&positions[b as usize]))
    {
        if let Some(&first) = group.first() {
            for &v in group {
                weld_to[v as usize] = first;
            }
        }
    }
    weld_to
}

/// The main part of a mesh as a mesh of its own, with the vertex maps both ways.
#[derive(Clone, Debug, PartialEq)]
pub struct MainPart {
    /// The main component: its distinct vertices (in increasing input order) and faces.
    pub mesh: TriMesh,
    /// `[n_main]`: the input vertex each main vertex is (the first of a welded group).
    pub input_from_main: Vec<u32>,
    /// `[n_input]`: the main vertex of each input vertex; [`UNREFERENCED`] for the vertices of
    /// other components and unreferenced ones.
    pub main_from_input: Vec<u32>,
}

/// Extracts component 0 of `components` from `mesh` (faces that welding made degenerate, i.e.
/// with a repeated vertex, are dropped).
pub fn main_part(mesh: &TriMesh, components: &Components) -> MainPart {
    let n = mesh.n_vertices();
    let mut main_from_input = vec![UNREFERENCED; n];
    let mut input_from_main = Vec::new();
    for v in 0..n {
        if components.weld_to[v] as usize == v && components.component_of[v] == 0 {
            main_from_input[v] = input_from_main.len() as u32;
            input_from_main.push(v as u32);
        }
    }
    for v in 0..n {
        let w = components.weld_to[v] as usize;
        if w != v {
            main_from_input[v] = main_from_input[w];
        }
    }
    let positions = input_from_main
        .iter()
        .map(|&v| mesh.positions[v as usize])
        .collect();
    let faces = mesh
        .faces
        .iter()
        .filter_map(|f| {
            let m = f.map(|i| {
                main_from_input
                    .get(i as usize)
                    .copied()
                    .unwrap_or(UNREFERENCED)
            });
            let distinct = m[0] != m[1] && m[1] != m[2] && m[0] != m[2];
            (distinct && m.iter().all(|&i| i != UNREFERENCED)).then_some(m)
        })
        .collect();
    MainPart {
        mesh: TriMesh::new(positions, faces),
        input_from_main,
        main_from_input,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::icosphere;

    /// `a` and a copy of `b` shifted by `dx`, as one mesh.
    fn union(a: &TriMesh, b: &TriMesh, scale: f64, dx: f64) -> TriMesh {
        let mut m = a.clone();
        let off = m.positions.len() as u32;
        m.positions.extend(
            b.positions
                .iter()
                .map(|p| [p[0] * scale + dx, p[1] * scale, p[2] * scale]),
        );
        m.faces.extend(b.faces.iter().map(|f| f.map(|i| i + off)));
        m
    }

    #[test]
    fn one_surface_is_trivial() {
        let s = icosphere(2, 1.0);
        let c = components(&s);
        assert!(c.is_trivial());
        assert_eq!(c.summaries.len(), 1);
        assert!((c.summaries[0].area_share - 1.0).abs() < 1e-12);
        let main = main_part(&s, &c);
        assert_eq!(main.mesh, s);
    }

    #[test]
    fn islands_are_ranked_by_area_and_split_off() {
        let body = icosphere(3, 1.0);
        let eye = icosphere(1, 0.1);
        // Small island first in vertex order: the ranking must not depend on order.
        let m = union(&union(&eye, &body, 1.0, 0.0), &eye, 1.0, 3.0);
        let c = components(&m);
        assert_eq!(c.summaries.len(), 3);
        assert!(c.summaries[0].main && !c.summaries[1].main);
        assert_eq!(c.summaries[0].vertices, body.n_vertices());
        let shares: f64 = c.summaries.iter().map(|s| s.area_share).sum();
        assert!((shares - 1.0).abs() < 1e-12);
        assert!(c.summaries[0].area_share > 0.95);
        let main = main_part(&m, &c);
        assert_eq!(main.mesh.n_vertices(), body.n_vertices());
        assert_eq!(main.mesh.n_faces(), body.n_faces());
        let first_body = eye.n_vertices();
        assert_eq!(main.input_from_main[0] as usize, first_body);
        assert_eq!(main.main_from_input[0], UNREFERENCED);
        assert_eq!(main.main_from_input[first_body], 0);
        for (m_idx, &v) in main.input_from_main.iter().enumerate() {
            assert_eq!(main.main_from_input[v as usize] as usize, m_idx);
        }
    }

    #[test]
    fn unwelded_copy_welds_back_to_one_surface() {
        let s = icosphere(2, 1.0);
        let positions: Vec<[f64; 3]> = s
            .faces
            .iter()
            .flat_map(|f| f.map(|i| s.positions[i as usize]))
            .collect();
        let faces = (0..s.n_faces() as u32)
            .map(|f| [3 * f, 3 * f + 1, 3 * f + 2])
            .collect();
        let soup = TriMesh::new(positions, faces);
        let c = components(&soup);
        assert_eq!(c.summaries.len(), 1);
        assert_eq!(c.welded, 3 * s.n_faces() - s.n_vertices());
        assert_eq!(c.summaries[0].vertices, s.n_vertices());
        let main = main_part(&soup, &c);
        assert_eq!(main.mesh.n_vertices(), s.n_vertices());
        assert_eq!(main.mesh.n_faces(), s.n_faces());
        // Every soup corner maps to a main vertex at its own position.
        for (v, &m) in main.main_from_input.iter().enumerate() {
            assert_eq!(main.mesh.positions[m as usize], soup.positions[v]);
        }
    }

    #[test]
    fn a_seam_inside_one_surface_is_not_welded() {
        let mut s = icosphere(2, 1.0);
        let twin = s.positions.len() as u32;
        s.positions.push(s.positions[0]);
        let f = s.faces.iter().position(|f| f.contains(&0)).unwrap();
        for i in s.faces[f].iter_mut().filter(|i| **i == 0) {
            *i = twin;
        }
        let c = components(&s);
        assert!(c.is_trivial(), "{:?}", c.summaries);
        assert_eq!(c.welded, 0);
    }

    #[test]
    fn single_triangle_islands_and_unreferenced_vertices() {
        let mut m = icosphere(1, 1.0);
        let base = m.positions.len() as u32;
        for t in 0..50u32 {
            let x = 10.0 + f64::from(t);
            m.positions
                .extend([[x, 0.0, 0.0], [x + 0.1, 0.0, 0.0], [x, 0.1, 0.0]]);
            m.faces
                .push([base + 3 * t, base + 3 * t + 1, base + 3 * t + 2]);
        }
        m.positions.push([0.0, 0.0, 50.0]);
        let c = components(&m);
        assert_eq!(c.summaries.len(), 51);
        assert_eq!(*c.component_of.last().unwrap(), UNREFERENCED);
        assert!(
            c.summaries[1..]
                .iter()
                .all(|s| s.faces == 1 && s.vertices == 3)
        );
        let main = main_part(&m, &c);
        assert_eq!(main.mesh.n_vertices(), 42);
    }
}
