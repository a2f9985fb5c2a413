//! Consistent face orientation: flips faces so that every manifold edge is traversed once in
//! each direction, as exports with mixed winding (and meshes stitched from flipped pieces) are
//! not.
//!
//! The Laplacian and the mass do not depend on winding, but vertex normals do (a face that
//! points inwards cancels its neighbours' normal), and through them the tangent frames of
//! DiffusionNet's gradient features and the axiomatic method's orientation term.
//!
//! Per edge-connected set of faces, a breadth-first walk over manifold edges (exactly two
//! faces) gives each face its winding relative to the first; non-manifold edges do not
//! propagate, and on a non-orientable surface the first assignment wins. A set that is already
//! consistent is left exactly as it is. An inconsistent set takes, among its two consistent
//! windings, the one with positive signed volume when it is closed (outward normals), else the
//! one that agrees with the larger area of the input's own winding.
//!
//! Cost: `O(F log F)` (one sort of the `3 F` edge records), `O(F)` memory.

use super::TriMesh;
use super::vec3::triangle_area;

/// Flips faces of `mesh` in place (reversing their winding) so that orientation is consistent;
/// returns how many were flipped. Faces keep their vertices and their order in the list.
pub fn orient_consistently(mesh: &mut TriMesh) -> usize {
    let n_faces = mesh.faces.len();
    // (low, high, face, forward: the face runs low -> high).
    let mut edges: Vec<(u32, u32, u32, bool)> = Vec::with_capacity(3 * n_faces);
    for (f, tri) in mesh.faces.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            edges.push((a.min(b), a.max(b), f as u32, a < b));
        }
    }
    edges.sort_unstable();
    // adjacency[f]: (neighbour, same_direction) over manifold edges; same_direction = both
    // faces run the edge the same way, so one of them must flip relative to the other.
    let mut adjacency: Vec<Vec<(u32, bool)>> = vec![Vec::new(); n_faces];
    let mut closed_edge = vec![true; n_faces];
    for group in edges.chunk_by(|x, y| (x.0, x.1) == (y.0, y.1)) {
        match group {
            [(_, _, f, df), (_, _, g, dg)] if f != g => {
                let same = df == dg;
                adjacency[*f as usize].push((*g, same));
                adjacency[*g as usize].push((*f, same));
            }
            [(_, _, f, _)] => closed_edge[*f as usize] = false,
            _ => {}
        }
    }
    let mut flip: Vec<Option<bool>> = vec![None; n_faces];
    let mut flipped = 0;
    for seed in 0..n_faces {
        if flip[seed].is_some() {
            continue;
        }
        flip[seed] = Some(false);
        let mut members = vec![seed];
        let mut consistent = true;
        let mut next = 0;
        while next < members.len() {
            let f = members[next];
            next += 1;
            let mine = flip[f].unwrap_or(false);
            for &(g, same) in &adjacency[f] {
                let want = mine ^ same;
                match flip[g as usize] {
                    None => {
                        flip[g as usize] = Some(want);
                        members.push(g as usize);
                    }
                    Some(have) if have != want => consistent = false,
                    Some(_) => {}
                }
            }
        }
        let needs = members.iter().any(|&f| flip[f] == Some(true));
        if consistent && !needs {
            continue;
        }
        let invert = choose_inverted(mesh, &members, &flip, &closed_edge);
        for &f in &members {
            if flip[f].unwrap_or(false) != invert {
                let t = &mut mesh.faces[f];
                t.swap(1, 2);
                flipped += 1;
            }
        }
    }
    flipped
}

/// Whether the set `members` should take the winding opposite to `flip` (see the module doc).
fn choose_inverted(
    mesh: &TriMesh,
    members: &[usize],
    flip: &[Option<bool>],
    closed_edge: &[bool],
) -> bool {
    let p = |i: u32| mesh.positions.get(i as usize).copied().unwrap_or_default();
    let closed = members.iter().all(|&f| closed_edge[f]);
    if closed {
        // Signed volume of the set with `flip` applied: sum a . (b x c) / 6.
        let mut volume = 0.0;
        for &f in members {
            let [a, b, c] = mesh.faces[f].map(p);
            let cross = [
                b[1] * c[2] - b[2] * c[1],
                b[2] * c[0] - b[0] * c[2],
                b[0] * c[1] - b[1] * c[0],
            ];
            let v = a[0] * cross[0] + a[1] * cross[1] + a[2] * cross[2];
            volume += if flip[f].unwrap_or(false) { -v } else { v };
        }
        return volume < 0.0;
    }
    let (mut kept, mut total) = (0.0, 0.0);
    for &f in members {
        let [a, b, c] = mesh.faces[f].map(p);
        let area = triangle_area(a, b, c);
        total += area;
        if !flip[f].unwrap_or(false) {
            kept += area;
        }
    }
    kept < 0.5 * total
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::{grid, icosphere};

    fn flip_every_other(m: &TriMesh) -> TriMesh {
        let mut out = m.clone();
        for (f, t) in out.faces.iter_mut().enumerate() {
            if f % 2 == 1 {
                t.swap(1, 2);
            }
        }
        out
    }

    #[test]
    fn a_consistent_mesh_is_untouched() {
        for m in [icosphere(2, 1.0), grid(6, 5, 1.0, 1.0)] {
            let mut copy = m.clone();
            assert_eq!(orient_consistently(&mut copy), 0);
            assert_eq!(copy, m);
        }
        // Consistently inward is consistent too: left as given.
        let mut inward = icosphere(1, 1.0);
        for t in &mut inward.faces {
            t.swap(1, 2);
        }
        let before = inward.clone();
        assert_eq!(orient_consistently(&mut inward), 0);
        assert_eq!(inward, before);
    }

    #[test]
    fn mixed_winding_is_repaired_outwards_on_a_closed_surface() {
        let sphere = icosphere(2, 1.0);
        let mut mixed = flip_every_other(&sphere);
        let n = orient_consistently(&mut mixed);
        assert_eq!(n, sphere.n_faces() / 2);
        assert_eq!(mixed, sphere, "outward winding restored exactly");
    }

    #[test]
    fn mixed_winding_on_an_open_surface_follows_the_majority() {
        let g = grid(8, 7, 1.0, 1.0);
        let mut mixed = g.clone();
        for (f, t) in mixed.faces.iter_mut().enumerate() {
            if f % 3 == 0 {
                t.swap(1, 2);
            }
        }
        orient_consistently(&mut mixed);
        assert_eq!(mixed, g);
    }

    #[test]
    fn non_manifold_edges_do_not_panic() {
        let mut m = TriMesh::new(
            vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, -1.0, 0.0],
                [0.0, 0.0, 1.0],
            ],
            vec![[0, 1, 2], [1, 0, 3], [0, 1, 4]],
        );
        orient_consistently(&mut m);
        assert_eq!(m.faces.len(), 3);
    }
}
