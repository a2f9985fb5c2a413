//! Edge flips towards a Delaunay triangulation, vertices fixed.
//!
//! Decimation by half-edge collapse keeps input vertices but leaves skinny triangles and
//! irregular valences (on FAUST_r decimated to FAUST_a's density, a 10th-percentile smallest
//! angle of ~26 degrees against FAUST_a's ~44). Flipping every edge whose two opposite angles
//! sum to more than pi, where the flip does not fold the surface, restores most of the quality
//! without moving a vertex, so ground truth by vertex index is untouched.
//!
//! Preconditions: a consistently oriented triangle mesh. Edges on the boundary or on more than
//! two faces are never flipped.

use std::collections::HashMap;

use crate::mesh::TriMesh;
use crate::mesh::vec3::{cross, dot, sub, unit};

/// Flip acceptance thresholds.
#[derive(Clone, Copy, Debug)]
pub struct FlipParams {
    /// A flip is refused if the two new faces' unit normals disagree by more than
    /// `acos(min_normal_dot)` (0.8: ~37 degrees) or either turns away from the old pair's mean
    /// normal: on a curved surface the quad is not flat, and flipping across a crease folds it.
    pub min_normal_dot: f64,
    /// Passes over all edges; each pass flips what is non-Delaunay at that moment.
    pub max_passes: usize,
}

impl Default for FlipParams {
    fn default() -> Self {
        Self {
            min_normal_dot: 0.8,
            max_passes: 20,
        }
    }
}

/// The angle at `at` in the triangle `(at, p, q)`.
fn angle(at: [f64; 3], p: [f64; 3], q: [f64; 3]) -> f64 {
    let (u, v) = (sub(p, at), sub(q, at));
    dot(cross(u, v), cross(u, v)).sqrt().atan2(dot(u, v))
}
fn face_normal(p: &[[f64; 3]], f: [u32; 3]) -> Option<[f64; 3]> {
    let (a, b, c) = (p[f[0] as usize], p[f[1] as usize], p[f[2] as usize]);
    unit(cross(sub(b, a), sub(c, a)))
}

fn key(a: u32, b: u32) -> (u32, u32) {
    (a.min(b), a.max(b))
}

/// The vertex of `f` that is neither `a` nor `b`.
fn opposite(f: [u32; 3], a: u32, b: u32) -> u32 {
    f.into_iter().find(|&w| w != a && w != b).unwrap_or(a)
}

/// Flips non-Delaunay interior edges in place until none is left or `max_passes` is reached;
/// returns the number of flips. Vertex positions and count never change. Deterministic (edges
/// visited in sorted order).
pub fn flip_to_delaunay(mesh: &mut TriMesh, params: &FlipParams) -> usize {
    let p = mesh.positions.clone();
    let faces = &mut mesh.faces;
    let mut edge_faces: HashMap<(u32, u32), Vec<u32>> = HashMap::with_capacity(faces.len() * 2);
    for (fi, f) in faces.iter().enumerate() {
        for k in 0..3 {
            edge_faces
                .entry(key(f[k], f[(k + 1) % 3]))
                .or_default()
                .push(fi as u32);
        }
    }
    let mut flips = 0;
    for _ in 0..params.max_passes {
        let mut edges: Vec<(u32, u32)> = edge_faces
            .iter()
            .filter(|(_, fs)| fs.len() == 2)
            .map(|(&e, _)| e)
            .collect();
        edges.sort_unstable();
        let mut flipped_this_pass = 0;
        for (a, b) in edges {
            let Some(fs) = edge_faces.get(&(a, b)) else {
                continue;
            };
            if fs.len() != 2 {
                continue;
            }
            let (f1, f2) = (fs[0] as usize, fs[1] as usize);
            // Orient: f1 holds the directed edge a -> b, f2 holds b -> a.
            let has =
                |f: [u32; 3], x: u32, y: u32| (0..3).any(|k| f[k] == x && f[(k + 1) % 3] == y);
            let (f1, f2) = if has(faces[f1], a, b) && has(faces[f2], b, a) {
                (f1, f2)
            } else if has(faces[f2], a, b) && has(faces[f1], b, a) {
                (f2, f1)
            } else {
                continue; // inconsistent orientation: leave it
            };
            let c = opposite(faces[f1], a, b);
            let d = opposite(faces[f2], a, b);
            if c == d || edge_faces.contains_key(&key(c, d)) {
                continue;
            }
            let (pa, pb, pc, pd) = (p[a as usize], p[b as usize], p[c as usize], p[d as usize]);
            if angle(pc, pa, pb) + angle(pd, pa, pb) <= std::f64::consts::PI + 1e-9 {
                continue;
            }
            let new1 = [c, a, d];
            let new2 = [d, b, c];
            let (Some(n1), Some(n2), Some(o1), Some(o2)) = (
                face_normal(&p, new1),
                face_normal(&p, new2),
                face_normal(&p, faces[f1]),
                face_normal(&p, faces[f2]),
            ) else {
                continue;
            };
            let mean = [o1[0] + o2[0], o1[1] + o2[1], o1[2] + o2[2]];
            if dot(n1, n2) < params.min_normal_dot || dot(n1, mean) <= 0.0 || dot(n2, mean) <= 0.0 {
                continue;
            }
            faces[f1] = new1;
            faces[f2] = new2;
            edge_faces.remove(&(a, b));
            edge_faces.insert(key(c, d), vec![f1 as u32, f2 as u32]);
            for (e, from, to) in [(key(a, d), f2, f1), (key(b, c), f1, f2)] {
                if let Some(list) = edge_faces.get_mut(&e) {
                    for f in list.iter_mut() {
                        if *f == from as u32 {
                            *f = to as u32;
                        }
                    }
                }
            }
            flipped_this_pass += 1;
        }
        flips += flipped_this_pass;
        if flipped_this_pass == 0 {
            break;
        }
    }
    flips
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::remesh::decimate::decimate_to_edge_length;
    use crate::shapes::{grid, icosphere};

    fn interior_edges_delaunay(mesh: &TriMesh) -> bool {
        let mut by_edge: HashMap<(u32, u32), Vec<u32>> = HashMap::new();
        for f in &mesh.faces {
            for k in 0..3 {
                by_edge
                    .entry(key(f[k], f[(k + 1) % 3]))
                    .or_default()
                    .push(f[(k + 2) % 3]);
            }
        }
        let p = &mesh.positions;
        by_edge
            .iter()
            .filter(|(_, o)| o.len() == 2)
            .all(|(&(a, b), o)| {
                let (pa, pb) = (p[a as usize], p[b as usize]);
                angle(p[o[0] as usize], pa, pb) + angle(p[o[1] as usize], pa, pb)
                    <= std::f64::consts::PI + 1e-9
            })
    }

    fn smallest_angles(mesh: &TriMesh) -> Vec<f64> {
        let p = &mesh.positions;
        let mut out: Vec<f64> = mesh
            .faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|v| p[v as usize]);
                angle(a, b, c).min(angle(b, c, a)).min(angle(c, a, b))
            })
            .collect();
        out.sort_unstable_by(f64::total_cmp);
        out
    }

    #[test]
    fn a_sheared_grid_gets_its_short_diagonals() {
        // Parallelogram cells: the short diagonal b-d is the Delaunay one, and the grid uses the
        // long one a-c in every cell with i + j even (61 of 121).
        let mut mesh = grid(12, 12, 1.0, 1.0);
        for p in &mut mesh.positions {
            p[0] += 0.8 * p[1];
        }
        let before = mesh.clone();
        assert!(!interior_edges_delaunay(&mesh));
        let flips = flip_to_delaunay(&mut mesh, &FlipParams::default());
        assert_eq!(flips, 61);
        assert!(interior_edges_delaunay(&mesh));
        assert_eq!(mesh.positions, before.positions);
        assert_eq!(mesh.faces.len(), before.faces.len());
        // Orientation kept: every face still points up (+z).
        for f in &mesh.faces {
            assert!(face_normal(&mesh.positions, *f).is_some_and(|n| n[2] > 0.99));
        }
        // Already Delaunay: nothing more to do.
        assert_eq!(flip_to_delaunay(&mut mesh, &FlipParams::default()), 0);
    }

    #[test]
    fn flips_raise_the_smallest_angles_of_a_decimated_sphere_without_folding_it() {
        let sphere = icosphere(4, 1.0);
        let mut mesh = decimate_to_edge_length(&sphere, |_| 0.15, &Default::default()).mesh;
        let before = smallest_angles(&mesh);
        let flips = flip_to_delaunay(&mut mesh, &FlipParams::default());
        assert!(flips > 0);
        let after = smallest_angles(&mesh);
        let p10 = |a: &[f64]| a[a.len() / 10];
        assert!(
            p10(&after) > p10(&before) + 0.05,
            "{} -> {}",
            p10(&before),
            p10(&after)
        );
        for f in &mesh.faces {
            let n = face_normal(&mesh.positions, *f).unwrap_or([0.0; 3]);
            let c = mesh.positions[f[0] as usize];
            assert!(dot(n, c) > 0.5, "face {f:?} folded");
        }
        // Still a closed surface: every edge on two faces.
        let mut count: HashMap<(u32, u32), usize> = HashMap::new();
        for f in &mesh.faces {
            for k in 0..3 {
                *count.entry(key(f[k], f[(k + 1) % 3])).or_default() += 1;
            }
        }
        assert!(count.values().all(|&c| c == 2));
    }
}
