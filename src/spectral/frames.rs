//! Vertex normals and tangent frames, as DiffusionNet's `compute_operators` builds them
//! (reference spec section 1, "Tangent frames").

use crate::mesh::TriMesh;
use crate::mesh::vec3::{cross, dot, norm, scale, sub};

/// Guard of the reference's `normalize` (`x / (|x| + eps)`), used for the tangent basis.
pub const NORMALIZE_EPS: f64 = 1e-12;
/// `basisX = e_x` while `|n . e_x| < FRAME_SWITCH`, else `e_y`. Vertices whose normal lies
/// within float noise of this value may legally get either (rotated) frame.
pub const FRAME_SWITCH: f64 = 0.9;
/// Normal used when a vertex has no incident face with a nonzero area.
pub const FALLBACK_NORMAL: [f64; 3] = [0.0, 0.0, 1.0];

/// One tangent frame: rows `[basisX, basisY, normal]`, orthonormal and right-handed.
pub type Frame = [[f64; 3]; 3];

#[inline]
fn add_assign(a: &mut [f64; 3], b: [f64; 3]) {
    a[0] += b[0];
    a[1] += b[1];
    a[2] += b[2];
}

/// Unit vertex normals `[n_vertices]` of `[f64; 3]`: the normalized sum of the **unit**
/// normals `cross(v1 - v0, v2 - v0)` of the incident faces (unit-weighted, not area-weighted).
///
/// Differences from the reference, all deterministic:
/// - face normals are divided by `|cross|` exactly instead of `|cross| + 1e-12`; the reference's
///   guard is invisible at unit-area scale (< 3e-9 relative on FAUST) but would turn into area
///   weighting on tiny meshes (`shapes::zoo()` has a 1e-8-scaled sphere), so we skip it;
///   zero-area faces contribute nothing;
/// - where the unit-normal sum vanishes (`|sum| <= 1e-12`, e.g. two opposite faces), the
///   area-weighted sum is used, then the first incident face with a nonzero area;
/// - a vertex with no usable face (isolated, or only degenerate faces) gets
///   [`FALLBACK_NORMAL`] (`e_z`) instead of the reference's random position wiggle.
///
/// Every returned normal is finite and unit to ~1e-15. Precondition: face indices are
/// `< n_vertices` (`mesh::validate`); out-of-range faces are ignored rather than panicking.
pub fn vertex_normals(mesh: &TriMesh) -> Vec<[f64; 3]> {
    let n = mesh.n_vertices();
    let p = &mesh.positions;
    let mut unit_sum = vec![[0.0; 3]; n];
    let mut area_sum = vec![[0.0; 3]; n];
    let mut first = vec![None::<[f64; 3]>; n];
    for f in &mesh.faces {
        let [a, b, c] = f.map(|i| i as usize);
        if a >= n || b >= n || c >= n {
            continue;
        }
        let raw = cross(sub(p[b], p[a]), sub(p[c], p[a]));
        let len = norm(raw);
        if !(len > 0.0 && len.is_finite()) {
            continue;
        }
        let unit = scale(raw, 1.0 / len);
        for v in [a, b, c] {
            add_assign(&mut unit_sum[v], unit);
            add_assign(&mut area_sum[v], raw);
            first[v].get_or_insert(unit);
        }
    }
    (0..n)
        .map(|v| {
            let s = norm(unit_sum[v]);
            if s > 1e-12 {
                return scale(unit_sum[v], 1.0 / s);
            }
            let s = norm(area_sum[v]);
            if s > 0.0 && s.is_finite() {
                let cand = scale(area_sum[v], 1.0 / s);
                if cand.iter().all(|c| c.is_finite()) {
                    return cand;
                }
            }
            first[v].unwrap_or(FALLBACK_NORMAL)
        })
        .collect()
}

/// Tangent frame of one unit normal: `basisX = e_x` if `|n . e_x| < 0.9` else `e_y`, with its
/// normal component removed and normalized (`x / (|x| + 1e-12)`), `basisY = n x basisX`.
pub fn frame_from_normal(n: [f64; 3]) -> Frame {
    let axis = if n[0].abs() < FRAME_SWITCH {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let proj = sub(axis, scale(n, dot(axis, n)));
    let bx = scale(proj, 1.0 / (norm(proj) + NORMALIZE_EPS));
    let by = cross(n, bx);
    [bx, by, n]
}

/// Tangent frames `[n_vertices]` of rows `(basisX, basisY, normal)` (the reference's
/// `frames[V, 3, 3]`), from [`vertex_normals`]. Always finite and orthonormal.
pub fn tangent_frames(mesh: &TriMesh) -> Vec<Frame> {
    vertex_normals(mesh)
        .into_iter()
        .map(frame_from_normal)
        .collect()
}

/// `true` where the frame choice is ambiguous: `| |n . e_x| - 0.9 | <= tol`. Parity tests use
/// it to excuse vertices that a float32 reference may have put on the other side of the switch.
pub fn near_frame_switch(normal: [f64; 3], tol: f64) -> bool {
    (normal[0].abs() - FRAME_SWITCH).abs() <= tol
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes;

    #[test]
    fn fallbacks_are_unit_and_finite() {
        // Isolated vertex, and a vertex whose two faces are exact opposites.
        let mut mesh = TriMesh::new(
            vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [7.0, 7.0, 7.0],
            ],
            vec![[0, 1, 2], [0, 2, 1]],
        );
        mesh.faces.push([0, 1, 9]); // out of range: ignored, no panic
        let normals = vertex_normals(&mesh);
        assert_eq!(normals[3], FALLBACK_NORMAL);
        for nrm in &normals {
            assert!(nrm.iter().all(|c| c.is_finite()));
            assert!((norm(*nrm) - 1.0).abs() < 1e-14, "{nrm:?}");
        }
        // The cancelling pair falls back to its first face: +e_z here.
        assert!((normals[0][2] - 1.0).abs() < 1e-14);
    }

    #[test]
    fn frames_are_right_handed_orthonormal_on_a_torus() {
        let mesh = shapes::torus(20, 10, 1.0, 0.4);
        for f in tangent_frames(&mesh) {
            for (a, row_a) in f.iter().enumerate() {
                for (b, row_b) in f.iter().enumerate() {
                    let want = if a == b { 1.0 } else { 0.0 };
                    assert!((dot(*row_a, *row_b) - want).abs() < 1e-11);
                }
            }
            let c = cross(f[0], f[1]);
            assert!(norm(sub(c, f[2])) < 1e-11);
        }
    }

    #[test]
    fn switch_picks_e_y_for_normals_along_x() {
        let f = frame_from_normal([1.0, 0.0, 0.0]);
        assert!(norm(sub(f[0], [0.0, 1.0, 0.0])) < 1e-11);
        let f = frame_from_normal([0.0, 0.0, 1.0]);
        assert!(norm(sub(f[0], [1.0, 0.0, 0.0])) < 1e-11);
    }
}
