//! Perturbations of the sampling: coarser (`decimate`), finer (`subdivide`), and no shared
//! vertices at all (`unweld`). The surface stays where it was.

use super::{NO_COUNTERPART, PerturbError, Perturbed};
use crate::knn::nearest_vertices;
use crate::mesh::TriMesh;
use crate::remesh::decimate::{
    DecimateParams, MEDIAN_OVER_BOUND, decimate_to_edge_length, median_edge,
};
use crate::shapes::subdivide_midpoint;

/// `decimate`: the wanted vertex count.
pub const DECIMATE_TARGET_VERTICES: usize = 1500;
/// `decimate`: the result is accepted once within this relative distance of the target.
const DECIMATE_TOLERANCE: f64 = 0.05;
/// `decimate`: most decimation runs while the edge bound is tuned.
const DECIMATE_TRIES: usize = 8;
/// `subdivide`: the wanted vertex count (FAUST_r: 5k x 4^2 = 80k).
pub const SUBDIVIDE_TARGET_VERTICES: usize = 80_000;
/// `subdivide`: most midpoint subdivisions.
const MAX_SUBDIVISIONS: usize = 4;

/// `decimate`: half-edge collapses ([`decimate_to_edge_length`], uniform target edge length)
/// down to about `target` vertices: the collapse bound starts at `median edge * sqrt(n /
/// target) / 1.6`, is rescaled by `sqrt(n_out / target)` until the target is bracketed, then
/// bisected (geometrically) until the count is within 5 % (at most 8 runs; the closest result
/// is kept). Kept vertices are input vertices, unmoved; a
/// collapsed vertex's point goes to the output vertex nearest its position. An input that
/// already has `target` vertices or fewer is copied.
pub fn decimate(mesh: &TriMesh, target: usize) -> Result<Perturbed, PerturbError> {
    let n = mesh.n_vertices();
    if n <= target {
        return Ok(Perturbed::same_vertices(
            mesh.clone(),
            format!("{n} vertices, already at most {target}: copied"),
        ));
    }
    let mut bound = median_edge(mesh) * (n as f64 / target as f64).sqrt() / MEDIAN_OVER_BOUND;
    // Bracket of bounds: `lo` left too many vertices, `hi` too few.
    let (mut lo, mut hi) = (None::<f64>, None::<f64>);
    let mut best: Option<crate::remesh::decimate::Decimated> = None;
    let off = |m: usize| (m as f64 / target as f64 - 1.0).abs();
    for _ in 0..DECIMATE_TRIES {
        let out = decimate_to_edge_length(mesh, |_| bound, &DecimateParams::default());
        let got = out.mesh.n_vertices().max(1);
        let done = off(got) <= DECIMATE_TOLERANCE;
        if got > target {
            lo = Some(bound);
        } else {
            hi = Some(bound);
        }
        if best
            .as_ref()
            .is_none_or(|b| off(got) < off(b.mesh.n_vertices()))
        {
            best = Some(out);
        }
        if done {
            break;
        }
        bound = match (lo, hi) {
            (Some(a), Some(b)) => (a * b).sqrt(),
            _ => bound * (got as f64 / target as f64).sqrt(),
        };
    }
    let Some(out) = best else {
        return Err(PerturbError::Failed {
            kind: "decimate",
            message: "no decimation run".into(),
        });
    };
    let mut new_of_old = vec![NO_COUNTERPART; n];
    for (new, &old) in out.old_from_new.iter().enumerate() {
        new_of_old[old as usize] = new as u32;
    }
    let removed: Vec<usize> = (0..n)
        .filter(|&v| new_of_old[v] == NO_COUNTERPART)
        .collect();
    let queries: Vec<[f64; 3]> = removed.iter().map(|&v| mesh.positions[v]).collect();
    let nearest =
        nearest_vertices(&queries, &out.mesh.positions).map_err(|source| PerturbError::Knn {
            kind: "decimate",
            source,
        })?;
    for (&v, &to) in removed.iter().zip(&nearest) {
        new_of_old[v] = to;
    }
    let summary = format!(
        "{n} -> {} vertices (target {target}); {} collapsed vertices' points moved to the nearest kept vertex",
        out.mesh.n_vertices(),
        removed.len()
    );
    Ok(Perturbed {
        mesh: out.mesh,
        new_of_old,
        summary,
    })
}

/// `subdivide`: midpoint subdivisions ([`subdivide_midpoint`], the surface unchanged) while
/// the mesh has fewer than `target / 2` vertices (at most 4), so a 5k-vertex body gets two
/// (80k). Input vertices keep their indices.
pub fn subdivide(mesh: &TriMesh, target: usize) -> Perturbed {
    let mut out = mesh.clone();
    let mut levels = 0;
    while out.n_vertices() < target / 2 && levels < MAX_SUBDIVISIONS {
        out = subdivide_midpoint(&out);
        levels += 1;
    }
    let n = mesh.n_vertices();
    Perturbed {
        summary: format!(
            "{levels} midpoint subdivisions: {n} -> {} vertices",
            out.n_vertices()
        ),
        new_of_old: (0..n as u32).collect(),
        mesh: out,
    }
}

/// `unweld`: a triangle soup, as an STL export writes it: face `f` gets the vertices `3f, 3f +
/// 1, 3f + 2` (copies of its corners), faces keep their order and orientation. An input
/// vertex's point goes to its first copy (the corner of the lowest face that references it);
/// an unreferenced input vertex has none. Written as OFF, no reader merges the copies again.
pub fn unweld(mesh: &TriMesh) -> Perturbed {
    let mut positions = Vec::with_capacity(3 * mesh.n_faces());
    let mut faces = Vec::with_capacity(mesh.n_faces());
    let mut new_of_old = vec![NO_COUNTERPART; mesh.n_vertices()];
    for f in &mesh.faces {
        let base = positions.len() as u32;
        for (k, &v) in f.iter().enumerate() {
            positions.push(mesh.positions[v as usize]);
            if new_of_old[v as usize] == NO_COUNTERPART {
                new_of_old[v as usize] = base + k as u32;
            }
        }
        faces.push([base, base + 1, base + 2]);
    }
    let summary = format!(
        "{} vertices -> {} unshared corners",
        mesh.n_vertices(),
        positions.len()
    );
    Perturbed {
        mesh: TriMesh::new(positions, faces),
        new_of_old,
        summary,
    }
}
