//! Denoising of rough scans before their operators are built.
//!
//! Noise along the normals (a depth sensor's) barely moves the vertices but turns every face:
//! the cotangent weights, the lumped mass, the normals and through them the eigenbasis, WKS and
//! DiffusionNet's tangent features all see a different surface. The roughness of a mesh is the
//! median dihedral angle over its manifold edges (the angle between the two faces' normals):
//! 6-12 degrees on clean benchmark meshes of 1.5k-6k vertices, above 35 degrees with noise of
//! 0.5 % of the bounding-box diagonal. A mesh rougher than [`DenoiseParams::min_roughness_deg`]
//! gets Taubin's lambda|mu smoothing (Taubin 1995) with uniform weights, a low-pass filter that
//! does not shrink the surface the way plain Laplacian smoothing does, until its roughness is
//! at most [`DenoiseParams::target_roughness_deg`] or [`DenoiseParams::max_iterations`] pairs
//! of steps have run. Vertices keep their index; only positions move, so every correspondence
//! still refers to the caller's vertices. Boundary vertices are filtered like the others.
//!
//! Cost: `O(E log E)` per roughness check (one sort of the edge records), `O(E)` per step.

use super::TriMesh;
use super::vec3::{cross, dot, norm, sub};

/// When and how much to smooth ([`denoise`]).
#[derive(Clone, Debug, PartialEq)]
pub struct DenoiseParams {
    /// Smooth only meshes whose median dihedral angle exceeds this (degrees).
    pub min_roughness_deg: f64,
    /// Stop once the median dihedral angle is at most this (degrees).
    pub target_roughness_deg: f64,
    /// Cap on lambda|mu step pairs.
    pub max_iterations: usize,
    /// The shrinking step `lambda > 0` and the inflating step `mu < -lambda`.
    pub lambda: f64,
    pub mu: f64,
}

impl Default for DenoiseParams {
    fn default() -> Self {
        Self {
            min_roughness_deg: 25.0,
            target_roughness_deg: 14.0,
            max_iterations: 30,
            lambda: 0.5,
            mu: -0.53,
        }
    }
}

/// The median dihedral angle of `mesh` in degrees over edges with exactly two faces; 0 when it
/// has none.
pub fn roughness_deg(mesh: &TriMesh) -> f64 {
    let p = &mesh.positions;
    let normals: Vec<[f64; 3]> = mesh
        .faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|v| p[v as usize]);
            let n = cross(sub(b, a), sub(c, a));
            let l = norm(n);
            if l > 0.0 { n.map(|x| x / l) } else { [0.0; 3] }
        })
        .collect();
    let mut edges: Vec<(u32, u32, u32)> = Vec::with_capacity(3 * mesh.faces.len());
    for (fi, f) in mesh.faces.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (f[k], f[(k + 1) % 3]);
            edges.push((a.min(b), a.max(b), fi as u32));
        }
    }
    edges.sort_unstable();
    let mut angles = Vec::with_capacity(edges.len() / 2);
    let mut i = 0;
    while i < edges.len() {
        let mut j = i + 1;
        while j < edges.len() && (edges[j].0, edges[j].1) == (edges[i].0, edges[i].1) {
            j += 1;
        }
        if j - i == 2 {
            let (na, nb) = (
                normals[edges[i].2 as usize],
                normals[edges[i + 1].2 as usize],
            );
            angles.push(dot(na, nb).clamp(-1.0, 1.0).acos().to_degrees());
        }
        i = j;
    }
    if angles.is_empty() {
        return 0.0;
    }
    let mid = angles.len() / 2;
    let (_, median, _) = angles.select_nth_unstable_by(mid, f64::total_cmp);
    *median
}

/// What [`denoise`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DenoiseReport {
    /// The median dihedral angle before and after, degrees.
    pub roughness_before_deg: f64,
    pub roughness_after_deg: f64,
    /// lambda|mu step pairs run (0: the mesh was smooth enough).
    pub iterations: usize,
}

/// Smooths `mesh` in place when it is rough (see the module docs).
pub fn denoise(mesh: &mut TriMesh, params: &DenoiseParams) -> DenoiseReport {
    let before = roughness_deg(mesh);
    let mut report = DenoiseReport {
        roughness_before_deg: before,
        roughness_after_deg: before,
        iterations: 0,
    };
    if before.is_nan() || before <= params.min_roughness_deg {
        return report;
    }
    let neighbours = vertex_neighbours(mesh);
    let mut scratch = mesh.positions.clone();
    while report.iterations < params.max_iterations {
        for step in [params.lambda, params.mu] {
            umbrella_step(&mesh.positions, &neighbours, step, &mut scratch);
            std::mem::swap(&mut mesh.positions, &mut scratch);
        }
        report.iterations += 1;
        if report.iterations.is_multiple_of(2) || report.iterations == params.max_iterations {
            report.roughness_after_deg = roughness_deg(mesh);
            if report.roughness_after_deg <= params.target_roughness_deg {
                break;
            }
        }
    }
    // The last pass was measured: the loop checks at its cap too.
    report
}

/// Compressed vertex adjacency over the faces' edges: `(offsets [n + 1], neighbours)`,
/// each neighbour once.
fn vertex_neighbours(mesh: &TriMesh) -> (Vec<usize>, Vec<u32>) {
    let n = mesh.positions.len();
    let mut pairs: Vec<(u32, u32)> = Vec::with_capacity(6 * mesh.faces.len());
    for f in &mesh.faces {
        for k in 0..3 {
            let (a, b) = (f[k], f[(k + 1) % 3]);
            pairs.push((a, b));
            pairs.push((b, a));
        }
    }
    pairs.sort_unstable();
    pairs.dedup();
    let mut offsets = vec![0usize; n + 1];
    for &(a, _) in &pairs {
        offsets[a as usize + 1] += 1;
    }
    for v in 0..n {
        offsets[v + 1] += offsets[v];
    }
    (offsets, pairs.into_iter().map(|(_, b)| b).collect())
}

/// `out[v] = x[v] + step (mean of x over v's neighbours - x[v])`; isolated vertices stay.
fn umbrella_step(
    x: &[[f64; 3]],
    (offsets, neighbours): &(Vec<usize>, Vec<u32>),
    step: f64,
    out: &mut [[f64; 3]],
) {
    for (v, o) in out.iter_mut().enumerate() {
        let ring = &neighbours[offsets[v]..offsets[v + 1]];
        if ring.is_empty() {
            *o = x[v];
            continue;
        }
        let mut mean = [0.0; 3];
        for &u in ring {
            for d in 0..3 {
                mean[d] += x[u as usize][d];
            }
        }
        let inv = 1.0 / ring.len() as f64;
        for d in 0..3 {
            o[d] = x[v][d] + step * (mean[d] * inv - x[v][d]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes;

    /// A sphere with deterministic noise along the radius (the normals), `amplitude` relative.
    fn noisy_sphere(amplitude: f64) -> TriMesh {
        let mut mesh = shapes::icosphere(4, 1.0);
        let mut state = 0x1234_5678_u64;
        for p in &mut mesh.positions {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u = (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
            let r = 1.0 + amplitude * u;
            *p = p.map(|x| x * r);
        }
        mesh
    }

    fn radius_spread(mesh: &TriMesh) -> (f64, f64) {
        let r: Vec<f64> = mesh.positions.iter().map(|&p| norm(p)).collect();
        let mean = r.iter().sum::<f64>() / r.len() as f64;
        let var = r.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / r.len() as f64;
        (mean, var.sqrt())
    }

    #[test]
    fn a_clean_mesh_is_left_exactly_as_it_is() {
        let mut mesh = shapes::icosphere(3, 1.0);
        let before = mesh.clone();
        let report = denoise(&mut mesh, &DenoiseParams::default());
        assert_eq!(report.iterations, 0);
        assert_eq!(mesh, before);
        assert!(report.roughness_before_deg < 15.0, "{report:?}");
    }

    #[test]
    fn normal_noise_is_removed_without_shrinking_the_surface() {
        let mut mesh = noisy_sphere(0.15);
        let faces = mesh.faces.clone();
        let (_, spread_before) = radius_spread(&mesh);
        let report = denoise(&mut mesh, &DenoiseParams::default());
        assert!(report.roughness_before_deg > 25.0, "{report:?}");
        assert!(report.iterations > 0);
        assert!(
            report.roughness_after_deg <= DenoiseParams::default().target_roughness_deg,
            "{report:?}"
        );
        let (mean_after, spread_after) = radius_spread(&mesh);
        assert!(
            spread_after < 0.6 * spread_before,
            "{spread_before} -> {spread_after}"
        );
        // Taubin's mu step undoes the shrinking of the lambda step: the radius stays near 1.
        assert!((mean_after - 1.0).abs() < 0.02, "mean radius {mean_after}");
        assert_eq!(mesh.faces, faces, "connectivity and vertex order unchanged");
    }

    #[test]
    fn roughness_of_a_flat_grid_is_zero_and_of_an_empty_mesh_zero() {
        let grid = shapes::grid(6, 6, 1.0, 1.0);
        assert!(roughness_deg(&grid) < 1e-6);
        assert_eq!(roughness_deg(&TriMesh::default()), 0.0);
    }
}
