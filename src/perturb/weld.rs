//! `topo-noise`: topological noise, as where a scan fuses a hand touching a thigh. A few vertex
//! pairs that are close in space but far apart on the surface are welded into one vertex each,
//! which adds handles (non-manifold pinch vertices) without moving the rest of the surface.
//!
//! # The rule
//! With `d` the bounding-box diagonal: a pair `(u, v)` qualifies when `|p_u - p_v| < r`
//! (`r = radius_rel * d`, 1 %) and the graph distance between them on the mesh edge graph is
//! more than `far_rel * d` (20 %, so that neighbours across a crease never qualify). The
//! qualifying pairs are taken in a seeded random order, skipping a pair that shares a vertex
//! with one already taken, up to `max_welds` (16). If none qualifies, the radius is doubled
//! once (2 %); if still none, the shape is copied unchanged (and the summary says so). A weld
//! moves `u` to the midpoint, redirects `v`'s faces to `u` and drops `v`: both points are then
//! carried by the welded vertex.

use std::collections::HashMap;

use super::{NO_COUNTERPART, PerturbError, Perturbed, Rng, bbox_diagonal, compact, compose};
use crate::mesh::TriMesh;
use crate::spectral::geodesic::EdgeGraph;

/// `topo-noise` parameters.
#[derive(Clone, Copy, Debug)]
pub struct WeldParams {
    /// Largest Euclidean distance of a welded pair, as a fraction of the diagonal.
    pub radius_rel: f64,
    /// Smallest graph distance of a welded pair, as a fraction of the diagonal.
    pub far_rel: f64,
    /// Most welds.
    pub max_welds: usize,
}

impl Default for WeldParams {
    fn default() -> Self {
        Self {
            radius_rel: 0.01,
            far_rel: 0.2,
            max_welds: 16,
        }
    }
}

/// Pairs `(u, v)`, `u < v`, of referenced vertices closer than `r` in space, not sharing an
/// edge, by a uniform grid of cell `r`; ascending.
fn close_pairs(mesh: &TriMesh, graph: &EdgeGraph, r: f64) -> Vec<(u32, u32)> {
    let cell = |p: [f64; 3]| p.map(|c| (c / r).floor() as i64);
    let mut used = vec![false; mesh.n_vertices()];
    for f in &mesh.faces {
        for &v in f {
            used[v as usize] = true;
        }
    }
    let mut grid: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
    for (v, p) in mesh.positions.iter().enumerate() {
        if used[v] {
            grid.entry(cell(*p)).or_default().push(v as u32);
        }
    }
    let mut out = Vec::new();
    for (u, p) in mesh.positions.iter().enumerate() {
        if !used[u] {
            continue;
        }
        let c = cell(*p);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(list) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) else {
                        continue;
                    };
                    for &v in list {
                        if v as usize <= u {
                            continue;
                        }
                        let q = mesh.positions[v as usize];
                        let d2: f64 = (0..3).map(|k| (p[k] - q[k]).powi(2)).sum();
                        if d2 < r * r && !graph.neighbors(u).any(|(w, _)| w == v as usize) {
                            out.push((u as u32, v));
                        }
                    }
                }
            }
        }
    }
    out.sort_unstable();
    out
}

/// The close pairs whose graph distance exceeds `far` (one bounded Dijkstra per first vertex).
fn far_pairs(
    graph: &EdgeGraph,
    close: &[(u32, u32)],
    far: f64,
) -> Result<Vec<(u32, u32)>, PerturbError> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < close.len() {
        let u = close[i].0;
        let j = i + close[i..].iter().take_while(|p| p.0 == u).count();
        let ball = graph
            .within(u as usize, far)
            .map_err(|source| PerturbError::Geodesic {
                kind: "topo-noise",
                source,
            })?;
        let mut near: Vec<u32> = ball.iter().map(|&(v, _)| v).collect();
        near.sort_unstable();
        out.extend(
            close[i..j]
                .iter()
                .filter(|p| near.binary_search(&p.1).is_err()),
        );
        i = j;
    }
    Ok(out)
}

/// `topo-noise` (the rule is in the module docs).
pub fn topo_noise(
    mesh: &TriMesh,
    rng: &mut Rng,
    params: &WeldParams,
) -> Result<Perturbed, PerturbError> {
    let graph = EdgeGraph::new(mesh).map_err(|source| PerturbError::Geodesic {
        kind: "topo-noise",
        source,
    })?;
    let diag = bbox_diagonal(&mesh.positions);
    let far = params.far_rel * diag;
    let mut chosen = Vec::new();
    let mut radius = params.radius_rel * diag;
    let mut n_candidates = 0;
    for attempt in 0..2 {
        if attempt == 1 {
            radius *= 2.0;
        }
        let mut candidates = far_pairs(&graph, &close_pairs(mesh, &graph, radius), far)?;
        n_candidates = candidates.len();
        rng.shuffle(&mut candidates);
        let mut taken = vec![false; mesh.n_vertices()];
        for (u, v) in candidates {
            if chosen.len() >= params.max_welds {
                break;
            }
            if !taken[u as usize] && !taken[v as usize] {
                taken[u as usize] = true;
                taken[v as usize] = true;
                chosen.push((u, v));
            }
        }
        if !chosen.is_empty() {
            break;
        }
    }
    if chosen.is_empty() {
        return Ok(Perturbed::same_vertices(
            mesh.clone(),
            format!(
                "no vertex pair within {radius:.4} in space and over {far:.4} apart on the surface: copied unchanged"
            ),
        ));
    }
    let mut positions = mesh.positions.clone();
    let mut merged_into: Vec<u32> = (0..mesh.n_vertices() as u32).collect();
    for &(u, v) in &chosen {
        let (pu, pv) = (mesh.positions[u as usize], mesh.positions[v as usize]);
        positions[u as usize] = std::array::from_fn(|k| 0.5 * (pu[k] + pv[k]));
        merged_into[v as usize] = u;
    }
    let faces: Vec<[u32; 3]> = mesh
        .faces
        .iter()
        .map(|f| f.map(|v| merged_into[v as usize]))
        .collect();
    let keep: Vec<bool> = faces
        .iter()
        .map(|f| f[0] != f[1] && f[1] != f[2] && f[0] != f[2])
        .collect();
    let (out, compacted) = compact(&TriMesh::new(positions, faces), &keep);
    let new_of_old = compose(&merged_into, &compacted);
    let lost = new_of_old.iter().filter(|&&v| v == NO_COUNTERPART).count();
    let summary = format!(
        "{} welds of {n_candidates} qualifying pairs (within {radius:.4}, over {far:.4} apart on the surface): {:?}; {lost} vertices without counterpart",
        chosen.len(),
        chosen
    );
    Ok(Perturbed {
        mesh: out,
        new_of_old,
        summary,
    })
}
