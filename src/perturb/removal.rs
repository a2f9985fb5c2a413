//! Perturbations that cut surface away: `holes` (several small geodesic disks) and `partial`
//! (one large geodesic ball at an extremity, the partial-shape setting).
//!
//! Regions are grown on the mesh edge graph (Dijkstra with Euclidean edge lengths, as the
//! evaluation's distances): vertices are removed in order of graph distance from the centre,
//! every face touching a removed vertex goes with them, until the faces removed reach the wanted
//! share of the input's total area. Afterwards only the largest remaining connected component
//! (by area) is kept and unreferenced vertices are dropped. The points of every dropped vertex
//! have **no counterpart** ([`super::NO_COUNTERPART`], a `0` line in the `.vts`), and the
//! evaluation skips those landmarks.

use super::{
    NO_COUNTERPART, PerturbError, Perturbed, Rng, compact, compose, largest_component_faces,
    total_area,
};
use crate::mesh::TriMesh;
use crate::spectral::geodesic::EdgeGraph;
use crate::spectral::laplacian::face_areas;

/// `holes` parameters.
#[derive(Clone, Copy, Debug)]
pub struct HoleParams {
    /// Number of holes.
    pub count: usize,
    /// Area of each hole, as a share of the total area (the faces removed reach at least it).
    pub area_share: f64,
}

impl Default for HoleParams {
    fn default() -> Self {
        Self {
            count: 5,
            area_share: 0.02,
        }
    }
}

/// `partial` parameters.
#[derive(Clone, Copy, Debug)]
pub struct PartialParams {
    /// The ball grows until the faces removed reach this share of the total area.
    pub area_share: f64,
    /// Accepted range of the share finally removed (after keeping the largest component).
    pub min_share: f64,
    pub max_share: f64,
    /// Directions tried before giving up.
    pub tries: usize,
}

impl Default for PartialParams {
    fn default() -> Self {
        Self {
            area_share: 0.12,
            min_share: 0.10,
            max_share: 0.20,
            tries: 8,
        }
    }
}

/// Vertex -> incident faces, `[n_vertices][..]`.
fn vertex_faces(mesh: &TriMesh) -> Vec<Vec<u32>> {
    let mut out = vec![Vec::new(); mesh.n_vertices()];
    for (f, face) in mesh.faces.iter().enumerate() {
        for &v in face {
            out[v as usize].push(f as u32);
        }
    }
    out
}

/// Graph distances from `centre` (the mesh's [`EdgeGraph`]).
fn distances(
    graph: &EdgeGraph,
    centre: usize,
    kind: &'static str,
) -> Result<Vec<f64>, PerturbError> {
    graph
        .distances_from(centre)
        .map_err(|source| PerturbError::Geodesic { kind, source })
}

/// Removes vertices in order of `dist` (reachable ones only, ties by index), and with them
/// their faces, until the faces newly removed have at least `budget` area. Returns that area.
fn grow(
    dist: &[f64],
    vert_faces: &[Vec<u32>],
    areas: &[f64],
    budget: f64,
    face_removed: &mut [bool],
) -> f64 {
    let mut order: Vec<usize> = (0..dist.len()).filter(|&v| dist[v].is_finite()).collect();
    order.sort_by(|&a, &b| dist[a].total_cmp(&dist[b]).then(a.cmp(&b)));
    let mut area = 0.0;
    for v in order {
        if area >= budget {
            break;
        }
        for &f in &vert_faces[v] {
            if !face_removed[f as usize] {
                face_removed[f as usize] = true;
                area += areas[f as usize];
            }
        }
    }
    area
}

/// The kept faces' largest component, compacted: `(mesh, new_of_old, removed area share)`.
fn keep_rest(mesh: &TriMesh, face_removed: &[bool], total: f64) -> (TriMesh, Vec<u32>, f64) {
    let keep: Vec<bool> = face_removed.iter().map(|&r| !r).collect();
    let (rest, first) = compact(mesh, &keep);
    let (out, second) = compact(&rest, &largest_component_faces(&rest));
    let share = 1.0 - total_area(&out) / total;
    (out, compose(&first, &second), share)
}

/// Referenced vertices (those with a face), ascending.
fn referenced(vert_faces: &[Vec<u32>]) -> Vec<usize> {
    (0..vert_faces.len())
        .filter(|&v| !vert_faces[v].is_empty())
        .collect()
}

/// `holes`: `count` holes, each a geodesic disk grown until its faces reach `area_share` of the
/// total area. Centres by farthest-point sampling in graph distance: the first a seeded random
/// referenced vertex, each next the vertex farthest from the centres so far (ties: lowest
/// index). Then the largest component is kept (see the module docs).
pub fn holes(
    mesh: &TriMesh,
    rng: &mut Rng,
    params: &HoleParams,
) -> Result<Perturbed, PerturbError> {
    let kind = "holes";
    let graph = EdgeGraph::new(mesh).map_err(|source| PerturbError::Geodesic { kind, source })?;
    let vert_faces = vertex_faces(mesh);
    let areas = face_areas(mesh);
    let total: f64 = areas.iter().sum();
    let candidates = referenced(&vert_faces);
    let mut centre = candidates[rng.below(candidates.len())];
    let mut nearest_centre = vec![f64::INFINITY; mesh.n_vertices()];
    let mut face_removed = vec![false; mesh.n_faces()];
    let mut centres = Vec::new();
    for _ in 0..params.count {
        centres.push(centre);
        let dist = distances(&graph, centre, kind)?;
        grow(
            &dist,
            &vert_faces,
            &areas,
            params.area_share * total,
            &mut face_removed,
        );
        for (m, d) in nearest_centre.iter_mut().zip(&dist) {
            *m = m.min(*d);
        }
        // Farthest point; unreachable vertices (another component) count as farthest.
        let Some(&next) = candidates.iter().max_by(|&&a, &&b| {
            nearest_centre[a]
                .total_cmp(&nearest_centre[b])
                .then(b.cmp(&a))
        }) else {
            break;
        };
        centre = next;
    }
    let (out, new_of_old, share) = keep_rest(mesh, &face_removed, total);
    let lost = new_of_old.iter().filter(|&&v| v == NO_COUNTERPART).count();
    let summary = format!(
        "{} holes at vertices {centres:?}: {:.1} % of the area removed, {lost} of {} vertices have no counterpart",
        centres.len(),
        100.0 * share,
        mesh.n_vertices()
    );
    Ok(Perturbed {
        mesh: out,
        new_of_old,
        summary,
    })
}

/// `partial`: one extremity cut away. A seeded direction `d` uniform on the sphere picks the
/// referenced vertex farthest along `d` from the vertex mean (a hand, a foot or the head on a
/// body); a geodesic ball around it grows until its faces reach `area_share` (12 %) of the
/// area, and the largest remaining component is kept. If the share finally removed falls
/// outside `[min_share, max_share]` (10-20 %), the next seeded direction is tried (at most
/// `tries`).
pub fn partial(
    mesh: &TriMesh,
    rng: &mut Rng,
    params: &PartialParams,
) -> Result<Perturbed, PerturbError> {
    let kind = "partial";
    let graph = EdgeGraph::new(mesh).map_err(|source| PerturbError::Geodesic { kind, source })?;
    let vert_faces = vertex_faces(mesh);
    let areas = face_areas(mesh);
    let total: f64 = areas.iter().sum();
    let candidates = referenced(&vert_faces);
    let mut mean = [0.0; 3];
    for &v in &candidates {
        for k in 0..3 {
            mean[k] += mesh.positions[v][k] / candidates.len() as f64;
        }
    }
    let mut shares = Vec::new();
    for attempt in 0..params.tries.max(1) {
        let d = rng.unit_vector();
        let along = |v: usize| {
            let p = mesh.positions[v];
            (0..3).map(|k| (p[k] - mean[k]) * d[k]).sum::<f64>()
        };
        let Some(&tip) = candidates
            .iter()
            .max_by(|&&a, &&b| along(a).total_cmp(&along(b)).then(b.cmp(&a)))
        else {
            break;
        };
        let dist = distances(&graph, tip, kind)?;
        let mut face_removed = vec![false; mesh.n_faces()];
        grow(
            &dist,
            &vert_faces,
            &areas,
            params.area_share * total,
            &mut face_removed,
        );
        let (out, new_of_old, share) = keep_rest(mesh, &face_removed, total);
        if (params.min_share..=params.max_share).contains(&share) {
            let lost = new_of_old.iter().filter(|&&v| v == NO_COUNTERPART).count();
            let summary = format!(
                "cut at vertex {tip} (direction {:.3}, {:.3}, {:.3}; attempt {}): {:.1} % of the area removed, {lost} of {} vertices have no counterpart",
                d[0],
                d[1],
                d[2],
                attempt + 1,
                100.0 * share,
                mesh.n_vertices()
            );
            return Ok(Perturbed {
                mesh: out,
                new_of_old,
                summary,
            });
        }
        shares.push(format!("{:.1} %", 100.0 * share));
    }
    Err(PerturbError::Failed {
        kind,
        message: format!(
            "no direction removed {}-{} % of the area (tried {}: {}); the mesh is probably not one connected surface",
            100.0 * params.min_share,
            100.0 * params.max_share,
            shares.len(),
            shares.join(", ")
        ),
    })
}
