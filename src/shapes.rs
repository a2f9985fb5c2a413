//! Procedural meshes: analytic test shapes (sphere, torus, grid), a zoo of awkward meshes for
//! robustness tests, and the built-in pair the service uses for its readiness self-test.

use std::collections::HashMap;

use crate::mesh::TriMesh;

/// Icosphere of the given radius: the icosahedron with every triangle split into four
/// `subdivisions` times, vertices projected onto the sphere.
/// `n_vertices = 10 * 4^s + 2`, `n_faces = 20 * 4^s`; closed, genus 0.
pub fn icosphere(subdivisions: u32, radius: f64) -> TriMesh {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let positions: Vec<[f64; 3]> = vec![
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ];
    let faces: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    let mut mesh = TriMesh::new(positions, faces);
    for _ in 0..subdivisions {
        mesh = subdivide_midpoint(&mesh);
    }
    let TriMesh {
        mut positions,
        faces,
    } = mesh;
    for p in &mut positions {
        let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        *p = [radius * p[0] / r, radius * p[1] / r, radius * p[2] / r];
    }
    TriMesh::new(positions, faces)
}

/// Torus with major radius `big_r` and minor radius `small_r`, sampled on a regular
/// `n_major x n_minor` grid; closed, genus 1.
pub fn torus(n_major: usize, n_minor: usize, big_r: f64, small_r: f64) -> TriMesh {
    use std::f64::consts::TAU;
    let mut positions = Vec::with_capacity(n_major * n_minor);
    for i in 0..n_major {
        let u = TAU * i as f64 / n_major as f64;
        for j in 0..n_minor {
            let v = TAU * j as f64 / n_minor as f64;
            let r = big_r + small_r * v.cos();
            positions.push([r * u.cos(), r * u.sin(), small_r * v.sin()]);
        }
    }
    let idx = |i: usize, j: usize| ((i % n_major) * n_minor + (j % n_minor)) as u32;
    let mut faces = Vec::with_capacity(2 * n_major * n_minor);
    for i in 0..n_major {
        for j in 0..n_minor {
            faces.push([idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)]);
            faces.push([idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)]);
        }
    }
    TriMesh::new(positions, faces)
}

/// Flat `width x height` rectangle in the z = 0 plane, `nx x ny` vertices, alternating
/// diagonals (so the mesh has no preferred direction); one boundary loop.
pub fn grid(nx: usize, ny: usize, width: f64, height: f64) -> TriMesh {
    let mut positions = Vec::with_capacity(nx * ny);
    for j in 0..ny {
        for i in 0..nx {
            positions.push([
                width * i as f64 / (nx - 1) as f64,
                height * j as f64 / (ny - 1) as f64,
                0.0,
            ]);
        }
    }
    let idx = |i: usize, j: usize| (j * nx + i) as u32;
    let mut faces = Vec::with_capacity(2 * (nx - 1) * (ny - 1));
    for j in 0..ny - 1 {
        for i in 0..nx - 1 {
            let (a, b, c, d) = (idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1));
            if (i + j) % 2 == 0 {
                faces.push([a, b, c]);
                faces.push([a, c, d]);
            } else {
                faces.push([a, b, d]);
                faces.push([b, c, d]);
            }
        }
    }
    TriMesh::new(positions, faces)
}

/// Bends a mesh smoothly: rotates each point about the y axis by an angle proportional to its
/// x coordinate (`angle = strength * x`). An isometry-like, smooth, non-rigid deformation.
pub fn bend(mesh: &TriMesh, strength: f64) -> TriMesh {
    let positions = mesh
        .positions
        .iter()
        .map(|&[x, y, z]| {
            let a = strength * x;
            let (s, c) = a.sin_cos();
            // Bend around the axis through (0, y, 1/strength) so arc length along x is kept.
            if strength.abs() < 1e-12 {
                [x, y, z]
            } else {
                let r = 1.0 / strength - z;
                [r * s, y, 1.0 / strength - r * c]
            }
        })
        .collect();
    TriMesh::new(positions, mesh.faces.clone())
}

/// Midpoint (1-to-4) subdivision without smoothing: the surface is unchanged, the vertex count
/// grows about fourfold. Original vertices keep their indices; new ones follow.
pub fn subdivide_midpoint(mesh: &TriMesh) -> TriMesh {
    let mut positions = mesh.positions.clone();
    let mut midpoint: HashMap<(u32, u32), u32> = HashMap::with_capacity(mesh.faces.len() * 2);
    let mut mid = |a: u32, b: u32, positions: &mut Vec<[f64; 3]>| -> u32 {
        *midpoint.entry((a.min(b), a.max(b))).or_insert_with(|| {
            let (pa, pb) = (positions[a as usize], positions[b as usize]);
            positions.push([
                0.5 * (pa[0] + pb[0]),
                0.5 * (pa[1] + pb[1]),
                0.5 * (pa[2] + pb[2]),
            ]);
            (positions.len() - 1) as u32
        })
    };
    let mut faces = Vec::with_capacity(mesh.faces.len() * 4);
    for &[a, b, c] in &mesh.faces {
        let ab = mid(a, b, &mut positions);
        let bc = mid(b, c, &mut positions);
        let ca = mid(c, a, &mut positions);
        faces.extend_from_slice(&[[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
    }
    TriMesh::new(positions, faces)
}

/// Awkward meshes every operator must survive without NaN: `(name, mesh)`.
pub fn zoo() -> Vec<(&'static str, TriMesh)> {
    let mut out = Vec::new();
    out.push(("boundary_grid", grid(12, 9, 1.0, 0.7)));

    // Three triangles sharing the edge (0, 1): a non-manifold edge, plus a closing cap.
    let mut nm = icosphere(1, 1.0);
    let n = nm.positions.len() as u32;
    let (a, b) = (nm.faces[0][0], nm.faces[0][1]);
    nm.positions.push([0.0, 0.0, 2.0]);
    nm.faces.push([a, b, n]);
    out.push(("non_manifold_edge", nm));

    let mut iso = icosphere(2, 1.0);
    iso.positions.push([3.0, 0.0, 0.0]);
    out.push(("isolated_vertex", iso));

    let mut two = icosphere(2, 1.0);
    let offset = two.positions.len() as u32;
    let other = torus(16, 8, 1.0, 0.3);
    two.positions
        .extend(other.positions.iter().map(|p| [p[0] + 4.0, p[1], p[2]]));
    two.faces
        .extend(other.faces.iter().map(|f| f.map(|i| i + offset)));
    out.push(("two_components", two));

    // A grid whose middle column is squeezed into slivers (aspect ratio ~1e6).
    let mut sliver = grid(10, 10, 1.0, 1.0);
    for p in &mut sliver.positions {
        let i = (p[0] * 9.0).round() as i64;
        if i == 5 {
            p[0] = 4.0 / 9.0 + 1e-7;
        }
    }
    out.push(("slivers", sliver));

    let tiny = scaled(&icosphere(2, 1.0), 1e-8);
    out.push(("scale_1e-8", tiny));
    let huge = scaled(&torus(20, 10, 1.0, 0.4), 1e8);
    out.push(("scale_1e8", huge));
    out
}

/// Uniformly scaled copy.
pub fn scaled(mesh: &TriMesh, s: f64) -> TriMesh {
    let positions = mesh.positions.iter().map(|p| p.map(|c| c * s)).collect();
    TriMesh::new(positions, mesh.faces.clone())
}

/// Rigidly moved copy: rotation by `angle` about the unit `axis`, then translation.
pub fn rigid(mesh: &TriMesh, axis: [f64; 3], angle: f64, translation: [f64; 3]) -> TriMesh {
    let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    let [x, y, z] = axis.map(|c| c / n);
    let (s, c) = angle.sin_cos();
    let t = 1.0 - c;
    let r = [
        [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
        [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
        [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
    ];
    let positions = mesh
        .positions
        .iter()
        .map(|p| {
            let mut q = translation;
            for (i, qi) in q.iter_mut().enumerate() {
                *qi += r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2];
            }
            q
        })
        .collect();
    TriMesh::new(positions, mesh.faces.clone())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn icosphere_counts() {
        for s in 0..4 {
            let m = icosphere(s, 1.0);
            assert_eq!(m.n_vertices(), 10 * 4usize.pow(s) + 2);
            assert_eq!(m.n_faces(), 20 * 4usize.pow(s));
        }
    }

    #[test]
    fn torus_and_grid_counts() {
        let t = torus(10, 6, 1.0, 0.3);
        assert_eq!((t.n_vertices(), t.n_faces()), (60, 120));
        let g = grid(5, 4, 1.0, 1.0);
        assert_eq!((g.n_vertices(), g.n_faces()), (20, 24));
    }
}
