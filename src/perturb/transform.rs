//! Perturbations that keep every vertex and face: rigid motions and scale, normal noise, face
//! orientation flips. Vertex `i` stays vertex `i`, so landmarks carry over unchanged.

use super::{Perturbed, Rng, bbox_diagonal};
use crate::mesh::TriMesh;
use crate::spectral::frames::vertex_normals;

/// `noise`: standard deviation of the displacement along the normal, as a fraction of the
/// bounding-box diagonal (0.5 %).
pub const NOISE_SIGMA_REL: f64 = 0.005;

/// `rigid` (`scale = 1`), `scale-small` (0.01), `scale-large` (100): `p' = scale (R p + t)`
/// with `R` uniform on SO(3) and `t` a Gaussian vector with standard deviation one bounding-box
/// diagonal per axis (so the shape moves by about its own size).
pub fn rigid(mesh: &TriMesh, rng: &mut Rng, scale: f64) -> Perturbed {
    let r = rng.rotation();
    let diag = bbox_diagonal(&mesh.positions);
    let t = [rng.gaussian(), rng.gaussian(), rng.gaussian()].map(|c| c * diag);
    let positions = mesh
        .positions
        .iter()
        .map(|p| {
            let mut q = [0.0; 3];
            for i in 0..3 {
                q[i] = scale * (r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + t[i]);
            }
            q
        })
        .collect();
    let angle = ((r[0][0] + r[1][1] + r[2][2] - 1.0) / 2.0)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees();
    Perturbed::same_vertices(
        TriMesh::new(positions, mesh.faces.clone()),
        format!(
            "rotated {angle:.1} degrees, translated by ({:.3}, {:.3}, {:.3}), scaled x{scale}",
            t[0], t[1], t[2]
        ),
    )
}

/// `noise`: every vertex moves along its unit normal ([`vertex_normals`]) by `sigma_rel *
/// diagonal * N(0, 1)`, one independent sample per vertex.
pub fn normal_noise(mesh: &TriMesh, rng: &mut Rng, sigma_rel: f64) -> Perturbed {
    let sigma = sigma_rel * bbox_diagonal(&mesh.positions);
    let normals = vertex_normals(mesh);
    let positions = mesh
        .positions
        .iter()
        .zip(&normals)
        .map(|(p, n)| {
            let d = sigma * rng.gaussian();
            [p[0] + d * n[0], p[1] + d * n[1], p[2] + d * n[2]]
        })
        .collect();
    Perturbed::same_vertices(
        TriMesh::new(positions, mesh.faces.clone()),
        format!("normal displacement, sigma {sigma:.5} ({sigma_rel} of the diagonal)"),
    )
}

/// `flip`: exactly `floor(n_faces / 2)` faces, drawn without replacement (a seeded shuffle),
/// get reversed orientation (`[a, b, c] -> [a, c, b]`); positions unchanged.
pub fn flip_half(mesh: &TriMesh, rng: &mut Rng) -> Perturbed {
    let mut order: Vec<usize> = (0..mesh.n_faces()).collect();
    rng.shuffle(&mut order);
    let mut faces = mesh.faces.clone();
    let n_flip = faces.len() / 2;
    for &f in &order[..n_flip] {
        let [a, b, c] = faces[f];
        faces[f] = [a, c, b];
    }
    Perturbed::same_vertices(
        TriMesh::new(mesh.positions.clone(), faces),
        format!("{n_flip} of {} faces reversed", mesh.n_faces()),
    )
}
