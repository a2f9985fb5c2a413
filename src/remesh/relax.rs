//! Tangential relaxation of a remeshed surface, projected back onto a reference surface.
//!
//! The smoothing step of isotropic remeshing (Botsch & Kobbelt 2004): every free vertex moves
//! half-way towards the centroid of its neighbours within its tangent plane, then onto the
//! closest point of the reference mesh (the surface before remeshing), so the shape does not
//! shrink and vertices stay on it. Together with [`super::flip`] this gives decimated meshes
//! the triangle quality of a proper remesher. Vertices move, so ground truth must be carried by
//! position afterwards (nearest vertex), as FAUST_a's own truth was.
//!
//! Preconditions: `mesh` lies on (or near) `reference`; boundary and non-manifold vertices of
//! `mesh` stay where they are.

use std::collections::HashMap;

use faer::{Mat, Par};

use crate::knn::nearest_neighbors_spatial;
use crate::mesh::TriMesh;
use crate::mesh::vec3::{add, cross, dot, scale, sub};

/// The closest point to `p` on the triangle `(a, b, c)` (Ericson, Real-Time Collision
/// Detection, 5.1.5).
pub fn closest_point_on_triangle(p: [f64; 3], a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> [f64; 3] {
    let (ab, ac, ap) = (sub(b, a), sub(c, a), sub(p, a));
    let (d1, d2) = (dot(ab, ap), dot(ac, ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    let bp = sub(p, b);
    let (d3, d4) = (dot(ab, bp), dot(ac, bp));
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return add(a, scale(ab, d1 / (d1 - d3)));
    }
    let cp = sub(p, c);
    let (d5, d6) = (dot(ab, cp), dot(ac, cp));
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return add(a, scale(ac, d2 / (d2 - d6)));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return add(b, scale(sub(c, b), (d4 - d3) / ((d4 - d3) + (d5 - d6))));
    }
    let denom = va + vb + vc;
    if denom.abs() < f64::MIN_POSITIVE || !denom.is_finite() {
        return a; // degenerate triangle
    }
    let (v, w) = (vb / denom, vc / denom);
    add(a, add(scale(ab, v), scale(ac, w)))
}

/// Projection onto a reference mesh: the closest point among the faces around the reference
/// vertex nearest to the query. Exact when the query is within about half an edge of the
/// surface, which relaxation steps are.
struct Projector<'a> {
    reference: &'a TriMesh,
    vertex_faces: Vec<Vec<u32>>,
    points: Mat<f64>,
}

impl<'a> Projector<'a> {
    fn new(reference: &'a TriMesh) -> Self {
        let mut vertex_faces = vec![Vec::new(); reference.n_vertices()];
        for (f, face) in reference.faces.iter().enumerate() {
            for &v in face {
                vertex_faces[v as usize].push(f as u32);
            }
        }
        let points = Mat::from_fn(reference.n_vertices(), 3, |i, j| reference.positions[i][j]);
        Self {
            reference,
            vertex_faces,
            points,
        }
    }

    fn project(&self, queries: &[[f64; 3]]) -> Vec<[f64; 3]> {
        let q = Mat::from_fn(queries.len(), 3, |i, j| queries[i][j]);
        let Ok(nearest) =
            nearest_neighbors_spatial(q.as_ref(), self.points.as_ref(), None, Par::Seq)
        else {
            return queries.to_vec();
        };
        let p = &self.reference.positions;
        queries
            .iter()
            .zip(nearest)
            .map(|(&x, v)| {
                let mut best = p[v as usize];
                let mut best_d = dot(sub(best, x), sub(best, x));
                for &f in &self.vertex_faces[v as usize] {
                    let [a, b, c] = self.reference.faces[f as usize];
                    let y =
                        closest_point_on_triangle(x, p[a as usize], p[b as usize], p[c as usize]);
                    let d = dot(sub(y, x), sub(y, x));
                    if d < best_d {
                        (best, best_d) = (y, d);
                    }
                }
                best
            })
            .collect()
    }
}

/// `iterations` rounds of tangential relaxation of `mesh`'s free vertices, each followed by a
/// projection onto `reference`. Deterministic (Jacobi updates).
pub fn relax_onto(mesh: &mut TriMesh, reference: &TriMesh, iterations: usize) {
    let n = mesh.n_vertices();
    let mut edge_count: HashMap<(u32, u32), u32> = HashMap::with_capacity(mesh.faces.len() * 2);
    for f in &mesh.faces {
        for k in 0..3 {
            let (a, b) = (f[k], f[(k + 1) % 3]);
            *edge_count.entry((a.min(b), a.max(b))).or_insert(0) += 1;
        }
    }
    let mut fixed = vec![false; n];
    let mut neighbours = vec![Vec::new(); n];
    for (&(a, b), &count) in &edge_count {
        if count != 2 {
            fixed[a as usize] = true;
            fixed[b as usize] = true;
        }
        neighbours[a as usize].push(b);
        neighbours[b as usize].push(a);
    }
    // The centroid's summation order must not follow the hash map's, or runs differ in the
    // last bits and, through later flips, in more.
    for nb in &mut neighbours {
        nb.sort_unstable();
    }
    let projector = Projector::new(reference);
    for _ in 0..iterations {
        let p = &mesh.positions;
        let mut normals = vec![[0.0; 3]; n];
        for f in &mesh.faces {
            let (a, b, c) = (p[f[0] as usize], p[f[1] as usize], p[f[2] as usize]);
            let area_normal = cross(sub(b, a), sub(c, a));
            for &v in f {
                normals[v as usize] = add(normals[v as usize], area_normal);
            }
        }
        let moved: Vec<[f64; 3]> = (0..n)
            .map(|v| {
                let nb = &neighbours[v];
                let len = dot(normals[v], normals[v]).sqrt();
                if fixed[v] || nb.is_empty() || len <= 0.0 {
                    return p[v];
                }
                let normal = scale(normals[v], 1.0 / len);
                let centroid = scale(
                    nb.iter().fold([0.0; 3], |s, &w| add(s, p[w as usize])),
                    1.0 / nb.len() as f64,
                );
                let step = sub(centroid, p[v]);
                let tangential = sub(step, scale(normal, dot(step, normal)));
                add(p[v], scale(tangential, 0.5))
            })
            .collect();
        let projected = projector.project(&moved);
        mesh.positions = (0..n)
            .map(|v| {
                if fixed[v] {
                    mesh.positions[v]
                } else {
                    projected[v]
                }
            })
            .collect();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::remesh::decimate::decimate_to_edge_length;
    use crate::shapes::{grid, icosphere};

    #[test]
    fn closest_point_matches_a_dense_barycentric_search() {
        let (a, b, c) = ([0.0, 0.0, 0.0], [1.0, 0.2, 0.1], [0.3, 0.9, -0.2]);
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 * 3.0 - 1.0
        };
        for _ in 0..200 {
            let p = [next(), next(), next()];
            let y = closest_point_on_triangle(p, a, b, c);
            let d = dot(sub(y, p), sub(y, p)).sqrt();
            let mut brute = f64::INFINITY;
            let steps = 200;
            for i in 0..=steps {
                for j in 0..=steps - i {
                    let (u, v) = (i as f64 / steps as f64, j as f64 / steps as f64);
                    let q = add(a, add(scale(sub(b, a), u), scale(sub(c, a), v)));
                    brute = brute.min(dot(sub(q, p), sub(q, p)).sqrt());
                }
            }
            assert!(d <= brute + 1e-12, "{d} > {brute}");
            assert!(d >= brute - 0.01, "{d} far below the search's {brute}");
        }
    }

    #[test]
    fn relaxed_vertices_stay_on_the_reference_and_improve_the_triangles() {
        let reference = icosphere(4, 1.0);
        let mut mesh = decimate_to_edge_length(&reference, |_| 0.15, &Default::default()).mesh;
        let quality = |m: &TriMesh| {
            let mut q: Vec<f64> = m
                .faces
                .iter()
                .map(|f| {
                    let [a, b, c] = f.map(|v| m.positions[v as usize]);
                    let n = cross(sub(b, a), sub(c, a));
                    let sq = dot(sub(b, a), sub(b, a))
                        + dot(sub(c, b), sub(c, b))
                        + dot(sub(a, c), sub(a, c));
                    2.0 * 3f64.sqrt() * dot(n, n).sqrt() / sq
                })
                .collect();
            q.sort_unstable_by(f64::total_cmp);
            q[q.len() / 10]
        };
        let before = quality(&mesh);
        relax_onto(&mut mesh, &reference, 3);
        assert!(
            quality(&mesh) > before + 0.02,
            "{before} -> {}",
            quality(&mesh)
        );
        // On the reference: projecting again moves nothing, and nothing left the sphere's
        // polyhedral approximation (chord sag of a level-4 icosphere < 0.003).
        let projector = Projector::new(&reference);
        let again = projector.project(&mesh.positions);
        for (p, q) in mesh.positions.iter().zip(&again) {
            assert!(dot(sub(*p, *q), sub(*p, *q)).sqrt() < 1e-12);
            let r = dot(*p, *p).sqrt();
            assert!((r - 1.0).abs() < 3e-3, "radius {r}");
        }
        for f in &mesh.faces {
            let [a, b, c] = f.map(|v| mesh.positions[v as usize]);
            assert!(
                dot(cross(sub(b, a), sub(c, a)), a) > 0.0,
                "face {f:?} inverted"
            );
        }
    }

    #[test]
    fn boundary_vertices_do_not_move() {
        let reference = grid(20, 20, 1.0, 1.0);
        let mut mesh = reference.clone();
        for (i, p) in mesh.positions.iter_mut().enumerate() {
            let (x, y) = (p[0], p[1]);
            if x > 0.0 && x < 1.0 && y > 0.0 && y < 1.0 {
                p[0] += 0.01 * ((i * 7 % 5) as f64 - 2.0) / 2.0;
            }
        }
        let start = mesh.positions.clone();
        relax_onto(&mut mesh, &reference, 2);
        for (p, q) in start.iter().zip(&mesh.positions) {
            let on_boundary = p[0] == 0.0 || p[0] == 1.0 || p[1] == 0.0 || p[1] == 1.0;
            if on_boundary {
                assert_eq!(p, q);
            }
            assert!(q[2].abs() < 1e-15, "left the plane");
        }
    }
}
