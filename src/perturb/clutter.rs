//! Perturbations that add separate components near the head: `eyeballs` (two small spheres in
//! front of it) and `hat` (a shell over it). Input vertices keep their indices and positions;
//! the clutter's vertices follow them and carry no landmark.
//!
//! # The head rule
//! The shape's frame is the principal axes of its referenced vertices (eigenvectors of their
//! covariance about the vertex mean): **up** is the axis of largest variance, signed towards
//! the file's `+y` (the benchmarks' bodies are y-up), **front** the axis of smallest variance,
//! signed towards `+z`, and **side** = up x front. The **head** is the top of the shape along
//! up: the faces taken in decreasing order of their centroid's height until their area reaches
//! a share of the total ([`head_faces`]). On a standing body that is the head; in a pose whose
//! arm span exceeds its height, "up" can be the arm axis and the head a hand: the rule is
//! geometric, not semantic.

use faer::{Mat, Side};

use super::{PerturbError, Perturbed, bbox_diagonal};
use crate::mesh::TriMesh;
use crate::shapes::icosphere;
use crate::spectral::frames::vertex_normals;
use crate::spectral::laplacian::face_areas;

/// `eyeballs` parameters.
#[derive(Clone, Copy, Debug)]
pub struct EyeballParams {
    /// Sphere radius as a fraction of the bounding-box diagonal.
    pub radius_rel: f64,
    /// Icosphere subdivisions (3: 642 vertices per sphere).
    pub subdivisions: u32,
    /// Share of the area that is "the head" for placing them.
    pub head_share: f64,
}

impl Default for EyeballParams {
    fn default() -> Self {
        Self {
            radius_rel: 0.015,
            subdivisions: 3,
            head_share: 0.03,
        }
    }
}

/// `hat` parameters.
#[derive(Clone, Copy, Debug)]
pub struct HatParams {
    /// Share of the area copied into the shell.
    pub head_share: f64,
    /// Outward offset along the vertex normals, as a fraction of the bounding-box diagonal.
    pub offset_rel: f64,
}

impl Default for HatParams {
    fn default() -> Self {
        Self {
            head_share: 0.07,
            offset_rel: 0.01,
        }
    }
}

/// The head rule's frame: the referenced vertices' mean and three orthonormal axes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    pub mean: [f64; 3],
    /// Largest variance, signed towards +y.
    pub up: [f64; 3],
    /// Smallest variance, signed towards +z.
    pub front: [f64; 3],
    /// `up x front`.
    pub side: [f64; 3],
}

/// The principal frame of the head rule (module docs).
pub fn principal_frame(mesh: &TriMesh) -> Result<Frame, PerturbError> {
    let mut used = vec![false; mesh.n_vertices()];
    for f in &mesh.faces {
        for &v in f {
            used[v as usize] = true;
        }
    }
    let pts: Vec<[f64; 3]> = mesh
        .positions
        .iter()
        .zip(&used)
        .filter(|&(_, &u)| u)
        .map(|(p, _)| *p)
        .collect();
    let n = pts.len().max(1) as f64;
    let mut mean = [0.0; 3];
    for p in &pts {
        for k in 0..3 {
            mean[k] += p[k] / n;
        }
    }
    let cov = Mat::<f64>::from_fn(3, 3, |i, j| {
        pts.iter()
            .map(|p| (p[i] - mean[i]) * (p[j] - mean[j]))
            .sum::<f64>()
            / n
    });
    let evd = cov
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| PerturbError::Failed {
            kind: "head rule",
            message: format!("principal axes: {e:?}"),
        })?;
    // Ascending eigenvalues: column 2 is the axis of largest variance, column 0 the smallest.
    let axis = |c: usize| [evd.U()[(0, c)], evd.U()[(1, c)], evd.U()[(2, c)]];
    let signed = |a: [f64; 3], k: usize| if a[k] < 0.0 { a.map(|x| -x) } else { a };
    let up = signed(axis(2), 1);
    let front = signed(axis(0), 2);
    let side = [
        up[1] * front[2] - up[2] * front[1],
        up[2] * front[0] - up[0] * front[2],
        up[0] * front[1] - up[1] * front[0],
    ];
    Ok(Frame {
        mean,
        up,
        front,
        side,
    })
}

/// The head: face ids in decreasing order of centroid height along `up` (ties by id) until
/// their area reaches `share` of the total.
pub fn head_faces(mesh: &TriMesh, up: [f64; 3], share: f64) -> Vec<usize> {
    let areas = face_areas(mesh);
    let total: f64 = areas.iter().sum();
    let height = |f: usize| {
        let c = mesh.faces[f].map(|v| mesh.positions[v as usize]);
        (0..3)
            .map(|k| up[k] * (c[0][k] + c[1][k] + c[2][k]) / 3.0)
            .sum::<f64>()
    };
    let mut order: Vec<usize> = (0..mesh.n_faces()).collect();
    order.sort_by(|&a, &b| height(b).total_cmp(&height(a)).then(a.cmp(&b)));
    let mut area = 0.0;
    let mut out = Vec::new();
    for f in order {
        if area >= share * total {
            break;
        }
        area += areas[f];
        out.push(f);
    }
    out
}

/// `eyeballs`: two icospheres of radius `radius_rel * diagonal`, appended as separate
/// components. With `h` the area-weighted centroid of the head ([`head_faces`] at
/// `head_share`) and `e` the head's largest extent along front from `h`, the sphere centres are
/// `h + (e + 2 r) front +- 1.5 r side`: side by side, one radius clear of the face.
pub fn eyeballs(mesh: &TriMesh, params: &EyeballParams) -> Result<Perturbed, PerturbError> {
    let Frame {
        up, front, side, ..
    } = principal_frame(mesh)?;
    let head = head_faces(mesh, up, params.head_share);
    let areas = face_areas(mesh);
    let (mut h, mut area) = ([0.0; 3], 0.0);
    for &f in &head {
        for &v in &mesh.faces[f] {
            for k in 0..3 {
                h[k] += areas[f] * mesh.positions[v as usize][k] / 3.0;
            }
        }
        area += areas[f];
    }
    let h = h.map(|c| c / area.max(f64::MIN_POSITIVE));
    let extent = head
        .iter()
        .flat_map(|&f| mesh.faces[f])
        .map(|v| {
            let p = mesh.positions[v as usize];
            (0..3).map(|k| (p[k] - h[k]) * front[k]).sum::<f64>()
        })
        .fold(0.0f64, f64::max);
    let r = params.radius_rel * bbox_diagonal(&mesh.positions);
    let ball = icosphere(params.subdivisions, r);
    let mut out = mesh.clone();
    let mut centres = Vec::new();
    for s in [-1.5, 1.5] {
        let c: [f64; 3] =
            std::array::from_fn(|k| h[k] + (extent + 2.0 * r) * front[k] + s * r * side[k]);
        let base = out.positions.len() as u32;
        out.positions.extend(
            ball.positions
                .iter()
                .map(|p| [p[0] + c[0], p[1] + c[1], p[2] + c[2]]),
        );
        out.faces
            .extend(ball.faces.iter().map(|f| f.map(|v| v + base)));
        centres.push(c);
    }
    let summary = format!(
        "two spheres of radius {r:.4} ({} vertices each) at ({:.3}, {:.3}, {:.3}) and ({:.3}, {:.3}, {:.3}); up ({:.2}, {:.2}, {:.2})",
        ball.n_vertices(),
        centres[0][0],
        centres[0][1],
        centres[0][2],
        centres[1][0],
        centres[1][1],
        centres[1][2],
        up[0],
        up[1],
        up[2]
    );
    Ok(Perturbed {
        new_of_old: (0..mesh.n_vertices() as u32).collect(),
        mesh: out,
        summary,
    })
}

/// `hat`: the head's faces ([`head_faces`] at `head_share`, 7 % of the area) copied with their
/// own vertices, each moved outwards along its vertex normal ([`vertex_normals`] of the input)
/// by `offset_rel * diagonal`, appended as a separate component (an open shell).
pub fn hat(mesh: &TriMesh, params: &HatParams) -> Result<Perturbed, PerturbError> {
    let up = principal_frame(mesh)?.up;
    let head = head_faces(mesh, up, params.head_share);
    let normals = vertex_normals(mesh);
    let offset = params.offset_rel * bbox_diagonal(&mesh.positions);
    let mut out = mesh.clone();
    let mut copy_of: std::collections::HashMap<u32, u32> = std::collections::HashMap::new();
    for &f in &head {
        let face = mesh.faces[f].map(|v| {
            *copy_of.entry(v).or_insert_with(|| {
                let (p, n) = (mesh.positions[v as usize], normals[v as usize]);
                out.positions
                    .push(std::array::from_fn(|k| p[k] + offset * n[k]));
                (out.positions.len() - 1) as u32
            })
        });
        out.faces.push(face);
    }
    let areas = face_areas(mesh);
    let share = head.iter().map(|&f| areas[f]).sum::<f64>() / areas.iter().sum::<f64>();
    let summary = format!(
        "shell of {} faces, {} vertices ({:.1} % of the area) offset by {offset:.4}; up ({:.2}, {:.2}, {:.2})",
        head.len(),
        copy_of.len(),
        100.0 * share,
        up[0],
        up[1],
        up[2]
    );
    Ok(Perturbed {
        new_of_old: (0..mesh.n_vertices() as u32).collect(),
        mesh: out,
        summary,
    })
}
