//! Mesh validation: hard errors for unusable input, degenerate faces dropped, and a topology
//! report. Vertices are never removed or reordered (their indices are the caller's identity).
use super::components::{Components, LISTED_COMPONENTS, components};
use super::union_find::UnionFind;
use super::vec3::{sub, triangle_area};
use super::{MeshError, MeshFormat, ReadInfo, TriMesh};

/// How many unreferenced vertex indices the report lists.
const EXAMPLES: usize = 8;

/// Relative area threshold: a face is degenerate when `area <= 1e-15 * bbox_diagonal^2`. Chosen
/// far below any real sliver (a 1e-6 x 1 sliver on a unit mesh has area ~5e-7) and above the
/// rounding noise of a cross product of collinear f64 vectors.
pub const DEGENERATE_AREA_REL: f64 = 1e-15;

/// The validation report of a mesh. Counts refer to the mesh after degenerate faces were
/// dropped.
#[derive(Clone, Debug, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct MeshReport {
    pub n_vertices: usize,
    pub n_faces: usize,
    pub format: Option<MeshFormat>,
    /// Faces with a repeated index or zero area that were removed.
    pub degenerate_faces_dropped: usize,
    pub polygons_triangulated: usize,
    /// STL only: corners merged into shared vertices.
    pub vertices_merged: usize,
    /// Vertices no face uses (kept: they are part of the caller's indexing).
    pub unreferenced_vertices: usize,
    /// The first few unreferenced vertex indices, ascending.
    pub unreferenced_examples: Vec<usize>,
    /// Edges with exactly one incident face.
    pub boundary_edges: usize,
    /// Connected components of the boundary-edge graph.
    pub boundary_loops: usize,
    /// Edges with more than two incident faces.
    pub non_manifold_edges: usize,
    /// Vertices whose incident faces form more than one edge-connected fan (e.g. a bow-tie).
    pub non_manifold_vertices: usize,
    /// Places where the surface is pinched: clusters of non-manifold edges and vertices that
    /// share vertices. A weld of two surfaces along a strip counts once however finely it is
    /// triangulated (subdivision multiplies the edges, not the sites).
    pub pinch_sites: usize,
    /// Connected components over faces (unreferenced vertices are not counted here), after
    /// welding bitwise-equal vertices ([`super::components`]).
    pub connected_components: usize,
    /// The largest components (at most [`super::components::LISTED_COMPONENTS`]), by decreasing
    /// area; the first is the main part, matched intrinsically.
    pub components: Vec<super::components::ComponentSummary>,
    /// Components beyond those listed.
    pub components_not_listed: usize,
    /// Vertices at the bitwise-same position as an earlier vertex, welded to it for matching
    /// (they keep their own index in every result).
    pub vertices_welded: usize,
    /// Faces whose winding was reversed for matching so that orientation is consistent
    /// ([`super::orient`]); 0 for a consistently oriented mesh.
    pub faces_reoriented: usize,
    /// Boundary loops of the main part closed with a patch for matching
    /// ([`super::holes`]): short holes of a scan; long boundaries stay open.
    pub holes_filled: usize,
    /// Vertices those patches added (matched like the surface, never returned: a match that
    /// lands on a patch is read back on the hole's rim).
    pub hole_patch_vertices: usize,
    /// The main part's median dihedral angle in degrees ([`super::denoise`]): 6-12 on clean
    /// scans, above 25 on noisy ones.
    pub roughness_deg: f64,
    /// Taubin smoothing step pairs run on the main part's positions for matching (0: smooth
    /// enough as given); vertices and faces are unchanged.
    pub denoise_iterations: usize,
    /// Faces with the same vertex set as an earlier face (kept).
    pub duplicate_faces: usize,
    /// No boundary, no non-manifold edge or vertex.
    pub is_closed_manifold: bool,
    pub total_area: f64,
    pub bbox_min: [f64; 3],
    pub bbox_max: [f64; 3],
}

/// Validates a mesh read by a reader and reports its topology; see [`validate_components`].
pub fn validate(mesh: TriMesh, info: &ReadInfo) -> Result<(TriMesh, MeshReport), MeshError> {
    validate_components(mesh, info).map(|(m, r, _)| (m, r))
}

/// Validates a mesh read by a reader, reports its topology, and returns its components.
///
/// Errors: [`MeshError::Empty`] (no vertices), [`MeshError::NonFinite`] (first vertex with a NaN
/// or infinite coordinate), [`MeshError::IndexOutOfRange`] (first bad face), and
/// [`MeshError::NoFaces`] when no face survives. Degenerate faces (repeated index, or area
/// `<= DEGENERATE_AREA_REL * bbox_diagonal^2`) are dropped; all other faces keep their order, and
/// positions are returned untouched. Runs in O(F log F + n log n).
pub fn validate_components(
    mesh: TriMesh,
    info: &ReadInfo,
) -> Result<(TriMesh, MeshReport, Components), MeshError> {
    let TriMesh { positions, faces } = mesh;
    let n = positions.len();
    if n == 0 {
        return Err(MeshError::Empty);
    }
    if let Some(vertex) = positions
        .iter()
        .position(|p| !p.iter().all(|c| c.is_finite()))
    {
        return Err(MeshError::NonFinite { vertex });
    }
    for (face, f) in faces.iter().enumerate() {
        if let Some(&i) = f.iter().find(|&&i| i as usize >= n) {
            return Err(MeshError::IndexOutOfRange {
                face,
                index: i64::from(i),
                n_vertices: n,
            });
        }
    }
    let mut bbox_min = [f64::INFINITY; 3];
    let mut bbox_max = [f64::NEG_INFINITY; 3];
    for p in &positions {
        for k in 0..3 {
            bbox_min[k] = bbox_min[k].min(p[k]);
            bbox_max[k] = bbox_max[k].max(p[k]);
        }
    }
    let d = sub(bbox_max, bbox_min);
    let diag2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
    let threshold = DEGENERATE_AREA_REL * diag2;
    let pos = |i: u32| positions.get(i as usize).copied().unwrap_or_default();
    let mut total_area = 0.0;
    let before = faces.len();
    let faces: Vec<[u32; 3]> = faces
        .into_iter()
        .filter(|&[a, b, c]| {
            if a == b || b == c || a == c {
                return false;
            }
            let area = triangle_area(pos(a), pos(b), pos(c));
            if area <= threshold {
                return false;
            }
            total_area += area;
            true
        })
        .collect();
    let dropped = before - faces.len();
    if faces.is_empty() {
        return Err(MeshError::NoFaces {
            dropped_degenerate: dropped,
        });
    }
    let topo = topology(n, &faces);
    let mesh = TriMesh::new(positions, faces);
    let components = components(&mesh);
    let listed = components.summaries.len().min(LISTED_COMPONENTS);
    let report = MeshReport {
        n_vertices: n,
        n_faces: mesh.n_faces(),
        format: info.format,
        degenerate_faces_dropped: dropped,
        polygons_triangulated: info.polygons_triangulated,
        vertices_merged: info.vertices_merged,
        unreferenced_vertices: topo.unreferenced,
        unreferenced_examples: topo.unreferenced_examples,
        boundary_edges: topo.boundary_edges,
        boundary_loops: topo.boundary_loops,
        non_manifold_edges: topo.non_manifold_edges,
        non_manifold_vertices: topo.non_manifold_vertices,
        pinch_sites: topo.pinch_sites,
        connected_components: components.summaries.len(),
        components: components.summaries[..listed].to_vec(),
        components_not_listed: components.summaries.len() - listed,
        vertices_welded: components.welded,
        faces_reoriented: 0,
        holes_filled: 0,
        hole_patch_vertices: 0,
        roughness_deg: 0.0,
        denoise_iterations: 0,
        duplicate_faces: topo.duplicate_faces,
        is_closed_manifold: topo.boundary_edges == 0
            && topo.non_manifold_edges == 0
            && topo.non_manifold_vertices == 0,
        total_area,
        bbox_min,
        bbox_max,
    };
    Ok((mesh, report, components))
}

struct Topology {
    unreferenced: usize,
    unreferenced_examples: Vec<usize>,
    boundary_edges: usize,
    boundary_loops: usize,
    non_manifold_edges: usize,
    non_manifold_vertices: usize,
    pinch_sites: usize,
    duplicate_faces: usize,
}

/// Topology of a mesh whose indices are all `< n` (checked by the caller).
fn topology(n: usize, faces: &[[u32; 3]]) -> Topology {
    let mut referenced = vec![false; n];
    // (low, high, corner of `low` = 3 f + k, corner of `high`), one per face edge.
    let mut edges: Vec<(u32, u32, u32, u32)> = Vec::with_capacity(faces.len() * 3);
    for (f, tri) in faces.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            let (ca, cb) = ((3 * f + k) as u32, (3 * f + (k + 1) % 3) as u32);
            if let Some(r) = referenced.get_mut(a as usize) {
                *r = true;
            }
            edges.push(if a < b {
                (a, b, ca, cb)
            } else {
                (b, a, cb, ca)
            });
        }
    }
    edges.sort_unstable();
    let mut corner_sets = UnionFind::new(faces.len() * 3);
    let mut boundary_sets = UnionFind::new(n);
    let mut on_boundary = vec![false; n];
    // Clusters of pinched vertices: endpoints of non-manifold edges joined along them.
    let mut pinch_sets = UnionFind::new(n);
    let mut pinched = vec![false; n];
    let (mut boundary_edges, mut non_manifold_edges) = (0, 0);
    for group in edges.chunk_by(|x, y| (x.0, x.1) == (y.0, y.1)) {
        let Some(&(a, b, ca0, cb0)) = group.first() else {
            continue;
        };
        match group.len() {
            1 => {
                boundary_edges += 1;
                boundary_sets.union(a, b);
                for v in [a, b] {
                    if let Some(o) = on_boundary.get_mut(v as usize) {
                        *o = true;
                    }
                }
            }
            2 => {}
            _ => {
                non_manifold_edges += 1;
                pinch_sets.union(a, b);
                for v in [a, b] {
                    if let Some(p) = pinched.get_mut(v as usize) {
                        *p = true;
                    }
                }
            }
        }
        // Faces sharing an edge are neighbours in the fans of both its endpoints.
        for &(_, _, ca, cb) in group.iter().skip(1) {
            corner_sets.union(ca0, ca);
            corner_sets.union(cb0, cb);
        }
    }
    let mut vertex_fans: Vec<(u32, u32)> = faces
        .iter()
        .flatten()
        .enumerate()
        .map(|(c, &v)| (v, corner_sets.find(c as u32)))
        .collect();
    vertex_fans.sort_unstable();
    vertex_fans.dedup();
    let mut non_manifold_vertices = 0;
    for fans in vertex_fans.chunk_by(|x, y| x.0 == y.0) {
        if let (true, Some(&(v, _))) = (fans.len() > 1, fans.first()) {
            non_manifold_vertices += 1;
            if let Some(p) = pinched.get_mut(v as usize) {
                *p = true;
            }
        }
    }

    let mut loop_roots: Vec<u32> = Vec::new();
    let mut unreferenced_examples = Vec::new();
    let mut unreferenced = 0;
    for v in 0..n {
        if !referenced.get(v).copied().unwrap_or(false) {
            unreferenced += 1;
            if unreferenced_examples.len() < EXAMPLES {
                unreferenced_examples.push(v);
            }
        }
        if on_boundary.get(v).copied().unwrap_or(false) {
            loop_roots.push(boundary_sets.find(v as u32));
        }
    }
    loop_roots.sort_unstable();
    loop_roots.dedup();
    let mut pinch_roots: Vec<u32> = (0..n as u32)
        .filter(|&v| pinched.get(v as usize).copied().unwrap_or(false))
        .map(|v| pinch_sets.find(v))
        .collect();
    pinch_roots.sort_unstable();
    pinch_roots.dedup();
    let mut sorted: Vec<[u32; 3]> = faces
        .iter()
        .map(|f| {
            let mut s = *f;
            s.sort_unstable();
            s
        })
        .collect();
    sorted.sort_unstable();
    let duplicate_faces = sorted.windows(2).filter(|w| w.first() == w.get(1)).count();
    Topology {
        unreferenced,
        unreferenced_examples,
        boundary_edges,
        boundary_loops: loop_roots.len(),
        non_manifold_edges,
        non_manifold_vertices,
        pinch_sites: pinch_roots.len(),
        duplicate_faces,
    }
}
