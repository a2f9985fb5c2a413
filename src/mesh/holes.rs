//! Filling small holes: boundary loops short against the surface get a patch of new faces, so
//! that the Laplacian, its eigenbasis and every descriptor built on it see the closed surface
//! the scan lost, not a surface with Neumann boundaries in random places.
//!
//! A scan with five 2 % holes has a spectrum far enough from the intact shape's that the high
//! eigenfunctions a functional map uses no longer correspond; filled, both shapes are
//! (approximately) the same closed surface again. The patch's vertices are appended after the
//! mesh's own, so every original index keeps its meaning; matching runs on the filled mesh and
//! the result is read back on the original vertices (`prepare` and `assemble` do that).
//!
//! **Which loops.** A loop is filled when it is simple (no vertex on two boundary loops, no
//! non-manifold edge) and its perimeter is at most `max_perimeter * sqrt(area)`: with the
//! default 1.0, a disk-like hole of up to about 8 % of the area, a limb's stump, a neck. A long
//! boundary (a face scan's rim, the cut of a half-body scan) stays open: capping it would invent
//! a surface the shape does not have.
//!
//! **The patch.** Concentric rings between the loop and its centroid: ring `r` of `R` sits at
//! `t = r / (R + 1)` of the way in, with `round(m (1 - t))` vertices (at least 3) sampled by arc
//! length along the loop, the last ring fanned to the centroid; `R` makes the radial spacing
//! about the loop's mean edge length, so the patch's triangles are about the size of the mesh's
//! own. Then the patches' vertices are faired ([`super::fair`]: thin-plate positions, the rest
//! of the mesh fixed), so a patch continues the curvature around its hole. Faces are wound
//! against the loop's own faces, so a consistently oriented mesh stays consistently oriented.
//!
//! Cost: `O(F log F)` to find the loops (one sort of the `3 F` edge records), `O(P)` per patch
//! of `P` vertices plus the fairing; nothing for a closed mesh beyond the sort.

use super::TriMesh;
use super::fair::fair;
use super::vec3::{add, dist, scale, sub, triangle_area};

/// Rings are capped here (a loop of 630 edges; longer loops get wider radial spacing).
pub const MAX_RINGS: usize = 100;

/// Which boundary loops to fill.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HoleFillParams {
    /// Largest perimeter filled, relative to `sqrt` of the mesh's area (scale-free).
    pub max_perimeter: f64,
}

impl Default for HoleFillParams {
    fn default() -> Self {
        Self { max_perimeter: 1.0 }
    }
}

/// A mesh with holes filled.
#[derive(Clone, Debug, PartialEq)]
pub struct FilledMesh {
    /// The input's vertices and faces first (same order), then the patches'.
    pub mesh: TriMesh,
    /// Vertices of the input (`mesh.positions[..n_original]`).
    pub n_original: usize,
    /// `[n_patch]`: for patch vertex `n_original + p`, the loop vertex (an input index) it was
    /// sampled from: where a match that lands on the patch is read back.
    pub loop_vertex_of_patch: Vec<u32>,
    /// Loops filled and loops left open (too long, or not simple).
    pub holes_filled: usize,
    pub loops_open: usize,
}

/// Boundary loops of `mesh`: each a cycle of vertices in the direction of its faces' boundary
/// edges, plus the count of boundary vertices on no simple loop.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BoundaryLoops {
    pub loops: Vec<Vec<u32>>,
    /// Boundary edges not on a simple loop (pinched or non-manifold neighbourhoods).
    pub non_simple_edges: usize,
}

/// The simple boundary loops of `mesh`. A boundary edge is an edge with exactly one incident
/// face; it runs the way that face runs it. Vertices with more than one outgoing boundary edge
/// (a pinch) make their loops non-simple; those are not returned.
pub fn boundary_loops(mesh: &TriMesh) -> BoundaryLoops {
    let n = mesh.positions.len();
    // (low, high, from, to) per face edge; sorted, a run of one is a boundary edge.
    let mut edges: Vec<(u32, u32, u32, u32)> = Vec::with_capacity(3 * mesh.faces.len());
    for f in &mesh.faces {
        for k in 0..3 {
            let (a, b) = (f[k], f[(k + 1) % 3]);
            edges.push((a.min(b), a.max(b), a, b));
        }
    }
    edges.sort_unstable();
    let mut next = vec![u32::MAX; n];
    let mut pinched = vec![false; n];
    let mut boundary = 0usize;
    let mut i = 0;
    while i < edges.len() {
        let mut j = i + 1;
        while j < edges.len() && edges[j].0 == edges[i].0 && edges[j].1 == edges[i].1 {
            j += 1;
        }
        if j - i == 1 {
            let (_, _, from, to) = edges[i];
            boundary += 1;
            match next.get_mut(from as usize) {
                Some(slot) if *slot == u32::MAX => *slot = to,
                Some(_) => pinched[from as usize] = true,
                None => {}
            }
        }
        i = j;
    }
    let mut visited = vec![false; n];
    let mut loops = Vec::new();
    let mut on_loops = 0usize;
    for start in 0..n {
        if next[start] == u32::MAX || visited[start] {
            continue;
        }
        let mut cycle = Vec::new();
        let mut v = start;
        let mut simple = true;
        loop {
            if visited[v] {
                simple &= v == start;
                break;
            }
            visited[v] = true;
            simple &= !pinched[v];
            cycle.push(v as u32);
            match next.get(v) {
                Some(&w) if w != u32::MAX => v = w as usize,
                _ => {
                    simple = false;
                    break;
                }
            }
        }
        if simple && cycle.len() >= 3 {
            on_loops += cycle.len();
            loops.push(cycle);
        }
    }
    BoundaryLoops {
        loops,
        non_simple_edges: boundary - on_loops,
    }
}

/// `mesh` with every simple boundary loop of perimeter at most `params.max_perimeter *
/// sqrt(area)` filled; `None` when nothing was filled (a closed mesh, or only long loops).
pub fn fill_holes(mesh: &TriMesh, params: &HoleFillParams) -> Option<FilledMesh> {
    let found = boundary_loops(mesh);
    if found.loops.is_empty() {
        return None;
    }
    let area: f64 = mesh
        .faces
        .iter()
        .map(|f| {
            triangle_area(
                mesh.positions[f[0] as usize],
                mesh.positions[f[1] as usize],
                mesh.positions[f[2] as usize],
            )
        })
        .sum();
    let limit = params.max_perimeter * area.sqrt();
    let n_original = mesh.positions.len();
    let mut out = mesh.clone();
    let mut loop_vertex_of_patch = Vec::new();
    let mut holes_filled = 0;
    let mut loops_open = usize::from(found.non_simple_edges > 0);
    for cycle in &found.loops {
        let perimeter = loop_perimeter(&mesh.positions, cycle);
        if !perimeter.is_finite() || perimeter <= 0.0 || perimeter > limit {
            loops_open += 1;
            continue;
        }
        fill_loop(&mut out, cycle, perimeter, &mut loop_vertex_of_patch);
        holes_filled += 1;
    }
    if holes_filled > 0 {
        fair(&mut out, n_original);
    }
    (holes_filled > 0).then_some(FilledMesh {
        mesh: out,
        n_original,
        loop_vertex_of_patch,
        holes_filled,
        loops_open,
    })
}

fn loop_perimeter(positions: &[[f64; 3]], cycle: &[u32]) -> f64 {
    (0..cycle.len())
        .map(|i| {
            dist(
                positions[cycle[i] as usize],
                positions[cycle[(i + 1) % cycle.len()] as usize],
            )
        })
        .sum()
}

/// Appends one patch closing `cycle` (at least 3 vertices, running the way its faces run).
fn fill_loop(mesh: &mut TriMesh, cycle: &[u32], perimeter: f64, patch_loop: &mut Vec<u32>) {
    let m = cycle.len();
    if m == 3 {
        mesh.faces.push([cycle[2], cycle[1], cycle[0]]);
        return;
    }
    let pos: Vec<[f64; 3]> = cycle.iter().map(|&v| mesh.positions[v as usize]).collect();
    // Arc-length parameter of each loop vertex in [0, 1), and the length-weighted centroid.
    let mut arc = Vec::with_capacity(m + 1);
    let mut centroid = [0.0; 3];
    let mut s = 0.0;
    for i in 0..m {
        arc.push(s / perimeter);
        let len = dist(pos[i], pos[(i + 1) % m]);
        centroid = add(centroid, scale(add(pos[i], pos[(i + 1) % m]), 0.5 * len));
        s += len;
    }
    arc.push(1.0);
    let centroid = scale(centroid, 1.0 / perimeter);
    let edge = perimeter / m as f64;
    let radius = pos.iter().map(|&p| dist(p, centroid)).sum::<f64>() / m as f64;
    let rings = ((radius / edge).round() as usize)
        .saturating_sub(1)
        .min(MAX_RINGS);
    // Ring 0 is the loop itself; each ring holds (vertex, parameter in [0, 1)).
    let mut outer: Vec<(u32, f64)> = cycle.iter().copied().zip(arc.iter().copied()).collect();
    for r in 1..=rings {
        let t = r as f64 / (rings + 1) as f64;
        let count = ((m as f64 * (1.0 - t)).round() as usize).max(3);
        let mut ring = Vec::with_capacity(count);
        for j in 0..count {
            let u = j as f64 / count as f64;
            let (p, nearest) = point_on_loop(&pos, &arc, u);
            let q = add(scale(p, 1.0 - t), scale(centroid, t));
            let v = mesh.positions.len() as u32;
            mesh.positions.push(q);
            patch_loop.push(cycle[nearest]);
            ring.push((v, u));
        }
        stitch(&mut mesh.faces, &outer, &ring);
        outer = ring;
    }
    let c = mesh.positions.len() as u32;
    mesh.positions.push(centroid);
    patch_loop.push(cycle[0]);
    for i in 0..outer.len() {
        let (a, b) = (outer[i].0, outer[(i + 1) % outer.len()].0);
        mesh.faces.push([b, a, c]);
    }
}

/// The point at arc parameter `u` in [0, 1) on the closed polyline `pos` (parameters `arc`,
/// `[m + 1]`, ending in 1), and the index of the loop vertex nearest to it in parameter.
fn point_on_loop(pos: &[[f64; 3]], arc: &[f64], u: f64) -> ([f64; 3], usize) {
    let m = pos.len();
    // The segment [arc[i], arc[i + 1]) holding u (arc is increasing).
    let i = arc[..m].partition_point(|&a| a <= u).saturating_sub(1);
    let span = (arc[i + 1] - arc[i]).max(f64::MIN_POSITIVE);
    let w = ((u - arc[i]) / span).clamp(0.0, 1.0);
    let (a, b) = (pos[i], pos[(i + 1) % m]);
    let nearest = if w < 0.5 { i } else { (i + 1) % m };
    (add(a, scale(sub(b, a), w)), nearest)
}

/// Triangulates the band between two closed rings with increasing parameters, both starting at
/// parameter 0. `outer`'s edges run the way the faces already outside it run them, so its band
/// faces take them reversed; `inner`'s edges are left running the same way as `outer`'s.
fn stitch(faces: &mut Vec<[u32; 3]>, outer: &[(u32, f64)], inner: &[(u32, f64)]) {
    let (a, b) = (outer.len(), inner.len());
    let next_param = |ring: &[(u32, f64)], i: usize| {
        if i + 1 < ring.len() {
            ring[i + 1].1
        } else {
            1.0
        }
    };
    let (mut i, mut j) = (0, 0);
    while i < a || j < b {
        let advance_outer = j == b || (i < a && next_param(outer, i) <= next_param(inner, j));
        if advance_outer {
            faces.push([outer[(i + 1) % a].0, outer[i].0, inner[j % b].0]);
            i += 1;
        } else {
            faces.push([inner[j].0, inner[(j + 1) % b].0, outer[i % a].0]);
            j += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes;

    /// Every undirected edge: (faces using it, directed uses a -> b with a < b, reverse uses).
    fn edge_uses(mesh: &TriMesh) -> std::collections::HashMap<(u32, u32), (usize, usize)> {
        let mut uses = std::collections::HashMap::new();
        for f in &mesh.faces {
            for k in 0..3 {
                let (a, b) = (f[k], f[(k + 1) % 3]);
                let e = uses.entry((a.min(b), a.max(b))).or_insert((0, 0));
                if a < b { e.0 += 1 } else { e.1 += 1 }
            }
        }
        uses
    }

    fn assert_closed_and_oriented(mesh: &TriMesh) {
        for (edge, (fwd, back)) in edge_uses(mesh) {
            assert_eq!(
                (fwd, back),
                (1, 1),
                "edge {edge:?} is not shared by two opposite faces"
            );
        }
    }

    fn area(mesh: &TriMesh) -> f64 {
        mesh.faces
            .iter()
            .map(|f| {
                triangle_area(
                    mesh.positions[f[0] as usize],
                    mesh.positions[f[1] as usize],
                    mesh.positions[f[2] as usize],
                )
            })
            .sum()
    }

    /// `mesh` without the faces touching vertex `v`'s `rings`-ring neighbourhood.
    fn punch(mesh: &TriMesh, v: u32, rings: usize) -> TriMesh {
        let mut inside = std::collections::HashSet::from([v]);
        for _ in 0..rings {
            let grow: Vec<u32> = mesh
                .faces
                .iter()
                .filter(|f| f.iter().any(|x| inside.contains(x)))
                .flatten()
                .copied()
                .collect();
            inside.extend(grow);
        }
        let faces = mesh
            .faces
            .iter()
            .filter(|f| !f.iter().any(|x| inside.contains(x)))
            .copied()
            .collect();
        TriMesh::new(mesh.positions.clone(), faces)
    }

    #[test]
    fn closed_mesh_is_left_alone() {
        let sphere = shapes::icosphere(2, 1.0);
        assert!(boundary_loops(&sphere).loops.is_empty());
        assert_eq!(fill_holes(&sphere, &HoleFillParams::default()), None);
    }

    #[test]
    fn punched_sphere_is_closed_again_with_its_area_and_orientation() {
        let sphere = shapes::icosphere(4, 1.0);
        let holed = punch(&sphere, 0, 3);
        let loops = boundary_loops(&holed);
        assert_eq!(loops.loops.len(), 1);
        assert_eq!(loops.non_simple_edges, 0);
        let filled = fill_holes(&holed, &HoleFillParams::default()).expect("one hole to fill");
        assert_eq!(filled.holes_filled, 1);
        assert_eq!(filled.loops_open, 0);
        assert_eq!(filled.n_original, holed.n_vertices());
        assert_eq!(
            filled.mesh.positions[..filled.n_original],
            holed.positions[..]
        );
        assert_eq!(
            filled.loop_vertex_of_patch.len(),
            filled.mesh.n_vertices() - filled.n_original
        );
        assert_closed_and_oriented(&filled.mesh);
        // The patch is a membrane over the hole: between the hole's flat disk and the cap.
        let (full, before, after) = (area(&sphere), area(&holed), area(&filled.mesh));
        assert!(
            after > before && after <= full * 1.0001,
            "{before} {after} {full}"
        );
        assert!(
            after > before + 0.8 * (full - before),
            "{before} {after} {full}"
        );
        // Patch triangles are about the mesh's own size: none is a sliver spanning the hole.
        let mean = before / holed.faces.len() as f64;
        for f in &filled.mesh.faces[holed.faces.len()..] {
            let a = triangle_area(
                filled.mesh.positions[f[0] as usize],
                filled.mesh.positions[f[1] as usize],
                filled.mesh.positions[f[2] as usize],
            );
            assert!(
                a > 1e-3 * mean && a < 20.0 * mean,
                "patch face area {a} vs mean {mean}"
            );
        }
    }

    #[test]
    fn several_holes_and_a_triangle_hole() {
        let sphere = shapes::icosphere(4, 1.0);
        let mut holed = punch(&sphere, 0, 2);
        holed = punch(&holed, 5, 2);
        // A single-face hole far from both: the face whose first corner is farthest from them.
        let (p0, p5) = (sphere.positions[0], sphere.positions[5]);
        let gap = |f: &[u32; 3]| {
            let p = holed.positions[f[0] as usize];
            dist(p, p0).min(dist(p, p5))
        };
        let far = (0..holed.faces.len())
            .max_by(|&a, &b| gap(&holed.faces[a]).total_cmp(&gap(&holed.faces[b])))
            .expect("faces left");
        holed.faces.remove(far);
        let loops = boundary_loops(&holed);
        assert_eq!(loops.loops.len(), 3);
        let filled = fill_holes(&holed, &HoleFillParams::default()).expect("holes to fill");
        assert_eq!(filled.holes_filled, 3);
        assert_closed_and_oriented(&filled.mesh);
    }

    #[test]
    fn long_boundaries_stay_open() {
        // A hemisphere-sized cut: the rim is longer than sqrt(area) allows.
        let sphere = shapes::icosphere(3, 1.0);
        let faces: Vec<[u32; 3]> = sphere
            .faces
            .iter()
            .filter(|f| f.iter().all(|&v| sphere.positions[v as usize][2] > -0.2))
            .copied()
            .collect();
        let open = TriMesh::new(sphere.positions.clone(), faces);
        assert_eq!(boundary_loops(&open).loops.len(), 1);
        assert_eq!(fill_holes(&open, &HoleFillParams::default()), None);
        let generous = HoleFillParams {
            max_perimeter: 10.0,
        };
        let filled = fill_holes(&open, &generous).expect("filled when allowed");
        assert_closed_and_oriented(&filled.mesh);
    }

    #[test]
    fn pinched_loops_are_not_filled() {
        // Two triangles sharing one vertex (a bow tie): each boundary runs through the pinch.
        let mesh = TriMesh::new(
            vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [-1.0, 0.0, 0.0],
                [0.0, -1.0, 0.0],
            ],
            vec![[0, 1, 2], [0, 3, 4]],
        );
        let loops = boundary_loops(&mesh);
        assert!(loops.loops.is_empty());
        assert_eq!(loops.non_simple_edges, 6);
        assert_eq!(
            fill_holes(
                &mesh,
                &HoleFillParams {
                    max_perimeter: 100.0
                }
            ),
            None
        );
    }
}
