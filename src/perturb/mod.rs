//! Perturbed copies of a shape, with its ground truth carried along: the robustness suite of
//! `pdcmatch perturb`.
//!
//! Every kind is a function `TriMesh -> Perturbed` that is deterministic for a given [`Rng`]
//! ([`Rng::for_shape`]: one stream per seed, kind and shape). A [`Perturbed`] holds the new mesh
//! and, for every input vertex, the output vertex that carries its point ([`Perturbed::new_of_old`],
//! [`NO_COUNTERPART`] where the point was cut away), which is how landmarks follow
//! ([`carry_landmarks`]).
//!
//! Lengths are relative to the input's bounding-box diagonal and areas to its total area, so
//! the parameters mean the same on a 2 m body and on a unit sphere. One concept per file:
//! - `rigid`, `scale-small`, `scale-large`, `noise`, `flip` in [`transform`];
//! - `decimate`, `subdivide`, `unweld` in [`resample`];
//! - `holes`, `partial` in [`removal`];
//! - `eyeballs`, `hat` (and the head rule they share) in [`clutter`];
//! - `topo-noise` in [`weld`].

pub mod clutter;
pub mod random;
pub mod removal;
pub mod resample;
pub mod transform;
pub mod weld;

pub use crate::eval::dataset::NO_COUNTERPART;
pub use random::Rng;

use crate::knn::KnnError;
use crate::mesh::TriMesh;
use crate::mesh::union_find::UnionFind;
use crate::spectral::SpectralError;
use crate::spectral::laplacian::face_areas;

/// A perturbation (`pdcmatch perturb --kind`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, clap::ValueEnum)]
pub enum Kind {
    /// An unchanged copy (the baseline row of the suite).
    Clean,
    /// Two small separate spheres in front of the head.
    Eyeballs,
    /// A separate shell over the head.
    Hat,
    /// Five geodesic holes of 2 % of the area each.
    Holes,
    /// One extremity (a limb, or the head) cut away: 10-20 % of the area.
    Partial,
    /// Gaussian displacement along the normals.
    Noise,
    /// Decimated to about 1,500 vertices.
    Decimate,
    /// Midpoint-subdivided to about 80,000 vertices.
    Subdivide,
    /// A random rotation and translation.
    Rigid,
    /// Scaled by 0.01 after a random rigid motion.
    ScaleSmall,
    /// Scaled by 100 after a random rigid motion.
    ScaleLarge,
    /// Half of the faces with reversed orientation.
    Flip,
    /// Every triangle with its own three vertices (a triangle soup).
    Unweld,
    /// A few Euclidean-close, geodesically far vertex pairs welded together.
    TopoNoise,
}

impl Kind {
    /// Every kind, in the suite's order.
    pub const ALL: [Kind; 14] = [
        Kind::Clean,
        Kind::Eyeballs,
        Kind::Hat,
        Kind::Holes,
        Kind::Partial,
        Kind::Noise,
        Kind::Decimate,
        Kind::Subdivide,
        Kind::Rigid,
        Kind::ScaleSmall,
        Kind::ScaleLarge,
        Kind::Flip,
        Kind::Unweld,
        Kind::TopoNoise,
    ];

    /// The command-line name (`scale-small`, `topo-noise`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Kind::Clean => "clean",
            Kind::Eyeballs => "eyeballs",
            Kind::Hat => "hat",
            Kind::Holes => "holes",
            Kind::Partial => "partial",
            Kind::Noise => "noise",
            Kind::Decimate => "decimate",
            Kind::Subdivide => "subdivide",
            Kind::Rigid => "rigid",
            Kind::ScaleSmall => "scale-small",
            Kind::ScaleLarge => "scale-large",
            Kind::Flip => "flip",
            Kind::Unweld => "unweld",
            Kind::TopoNoise => "topo-noise",
        }
    }

    /// Whether the output depends on the seed (`clean`, `decimate`, `subdivide`, `unweld`,
    /// `eyeballs` and `hat` do not).
    pub fn is_random(self) -> bool {
        matches!(
            self,
            Kind::Holes
                | Kind::Partial
                | Kind::Noise
                | Kind::Rigid
                | Kind::ScaleSmall
                | Kind::ScaleLarge
                | Kind::Flip
                | Kind::TopoNoise
        )
    }
}

/// Why a shape could not be perturbed.
#[derive(Debug, thiserror::Error)]
pub enum PerturbError {
    #[error(
        "{kind}: the input has {n_vertices} vertices and {n_faces} faces, which is not a surface to perturb (it needs at least 4 vertices and 1 face)"
    )]
    TooSmall {
        kind: &'static str,
        n_vertices: usize,
        n_faces: usize,
    },
    #[error(
        "{kind}: vertex {vertex} has a non-finite coordinate; repair the mesh before perturbing it"
    )]
    NonFinite { kind: &'static str, vertex: usize },
    #[error("{kind}: face {face} references vertex {index} but the mesh has {n_vertices} vertices")]
    IndexOutOfRange {
        kind: &'static str,
        face: usize,
        index: u32,
        n_vertices: usize,
    },
    #[error("{kind}: the input has zero total area, so area shares are undefined")]
    ZeroArea { kind: &'static str },
    #[error("{kind}: graph distances: {source}")]
    Geodesic {
        kind: &'static str,
        source: SpectralError,
    },
    #[error("{kind}: nearest-vertex search: {source}")]
    Knn {
        kind: &'static str,
        source: KnnError,
    },
    #[error("{kind}: {message}")]
    Failed { kind: &'static str, message: String },
}

/// A perturbed mesh and where the input's points went.
#[derive(Clone, Debug, PartialEq)]
pub struct Perturbed {
    pub mesh: TriMesh,
    /// `[n_input_vertices]`: the output vertex that carries each input vertex's point, or
    /// [`NO_COUNTERPART`] where it was cut away (or was unreferenced in the input and dropped).
    pub new_of_old: Vec<u32>,
    /// One line on what was done (sizes, shares, counts), for the log and the manifest.
    pub summary: String,
}

impl Perturbed {
    /// The input unchanged in topology: vertex `i` stays vertex `i`.
    pub(crate) fn same_vertices(mesh: TriMesh, summary: String) -> Self {
        let new_of_old = (0..mesh.n_vertices() as u32).collect();
        Self {
            mesh,
            new_of_old,
            summary,
        }
    }
}

/// Applies `kind` to `mesh`, drawing from `rng`.
///
/// Errors: an input that is not a surface (under 4 vertices or no face, a non-finite
/// coordinate, a face index out of range, zero area), or a kind that cannot reach its target
/// (named in the message).
pub fn perturb(kind: Kind, mesh: &TriMesh, rng: &mut Rng) -> Result<Perturbed, PerturbError> {
    check_input(kind.name(), mesh)?;
    match kind {
        Kind::Clean => Ok(Perturbed::same_vertices(mesh.clone(), "copy".into())),
        Kind::Eyeballs => clutter::eyeballs(mesh, &clutter::EyeballParams::default()),
        Kind::Hat => clutter::hat(mesh, &clutter::HatParams::default()),
        Kind::Holes => removal::holes(mesh, rng, &removal::HoleParams::default()),
        Kind::Partial => removal::partial(mesh, rng, &removal::PartialParams::default()),
        Kind::Noise => Ok(transform::normal_noise(
            mesh,
            rng,
            transform::NOISE_SIGMA_REL,
        )),
        Kind::Decimate => resample::decimate(mesh, resample::DECIMATE_TARGET_VERTICES),
        Kind::Subdivide => Ok(resample::subdivide(
            mesh,
            resample::SUBDIVIDE_TARGET_VERTICES,
        )),
        Kind::Rigid => Ok(transform::rigid(mesh, rng, 1.0)),
        Kind::ScaleSmall => Ok(transform::rigid(mesh, rng, 0.01)),
        Kind::ScaleLarge => Ok(transform::rigid(mesh, rng, 100.0)),
        Kind::Flip => Ok(transform::flip_half(mesh, rng)),
        Kind::Unweld => Ok(resample::unweld(mesh)),
        Kind::TopoNoise => weld::topo_noise(mesh, rng, &weld::WeldParams::default()),
    }
}

/// The landmarks `[n_landmarks]` (input vertex ids, [`NO_COUNTERPART`] allowed) on the
/// perturbed mesh: `new_of_old[l]`, [`NO_COUNTERPART`] for a cut-away point or an id outside
/// the map.
pub fn carry_landmarks(landmarks: &[u32], new_of_old: &[u32]) -> Vec<u32> {
    landmarks
        .iter()
        .map(|&l| {
            new_of_old
                .get(l as usize)
                .copied()
                .unwrap_or(NO_COUNTERPART)
        })
        .collect()
}

fn check_input(kind: &'static str, mesh: &TriMesh) -> Result<(), PerturbError> {
    let n = mesh.n_vertices();
    if n < 4 || mesh.faces.is_empty() {
        return Err(PerturbError::TooSmall {
            kind,
            n_vertices: n,
            n_faces: mesh.n_faces(),
        });
    }
    if let Some(vertex) = mesh
        .positions
        .iter()
        .position(|p| !p.iter().all(|c| c.is_finite()))
    {
        return Err(PerturbError::NonFinite { kind, vertex });
    }
    for (face, f) in mesh.faces.iter().enumerate() {
        if let Some(&index) = f.iter().find(|&&i| i as usize >= n) {
            return Err(PerturbError::IndexOutOfRange {
                kind,
                face,
                index,
                n_vertices: n,
            });
        }
    }
    if total_area(mesh) <= 0.0 {
        return Err(PerturbError::ZeroArea { kind });
    }
    Ok(())
}

/// Length of the diagonal of the axis-aligned bounding box of `positions`.
pub fn bbox_diagonal(positions: &[[f64; 3]]) -> f64 {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in positions {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (0..3).map(|k| (hi[k] - lo[k]).powi(2)).sum::<f64>().sqrt()
}

/// Total surface area (sum of the face areas).
pub fn total_area(mesh: &TriMesh) -> f64 {
    face_areas(mesh).iter().sum()
}

/// The faces of `mesh` with `keep_face[f]`, then only the vertices they reference (in input
/// order): `(mesh, new_of_old)` with [`NO_COUNTERPART`] for every dropped vertex.
pub(crate) fn compact(mesh: &TriMesh, keep_face: &[bool]) -> (TriMesh, Vec<u32>) {
    let faces: Vec<[u32; 3]> = mesh
        .faces
        .iter()
        .zip(keep_face)
        .filter(|&(_, &k)| k)
        .map(|(f, _)| *f)
        .collect();
    let mut used = vec![false; mesh.n_vertices()];
    for f in &faces {
        for &v in f {
            used[v as usize] = true;
        }
    }
    let mut new_of_old = vec![NO_COUNTERPART; mesh.n_vertices()];
    let mut positions = Vec::new();
    for (v, &u) in used.iter().enumerate() {
        if u {
            new_of_old[v] = positions.len() as u32;
            positions.push(mesh.positions[v]);
        }
    }
    let faces = faces
        .iter()
        .map(|f| f.map(|v| new_of_old[v as usize]))
        .collect();
    (TriMesh::new(positions, faces), new_of_old)
}

/// `[n_faces]`: whether each face belongs to the connected component (through shared
/// vertices) of largest area; ties go to the component of the lowest face.
pub(crate) fn largest_component_faces(mesh: &TriMesh) -> Vec<bool> {
    let mut uf = UnionFind::new(mesh.n_vertices());
    for f in &mesh.faces {
        uf.union(f[0], f[1]);
        uf.union(f[1], f[2]);
    }
    let areas = face_areas(mesh);
    let mut area_of: std::collections::HashMap<u32, f64> = std::collections::HashMap::new();
    let mut first_face: std::collections::HashMap<u32, usize> = std::collections::HashMap::new();
    let roots: Vec<u32> = mesh.faces.iter().map(|f| uf.find(f[0])).collect();
    for (fi, &r) in roots.iter().enumerate() {
        *area_of.entry(r).or_insert(0.0) += areas[fi];
        first_face.entry(r).or_insert(fi);
    }
    let best = area_of
        .iter()
        .max_by(|a, b| {
            a.1.total_cmp(b.1)
                .then_with(|| first_face[b.0].cmp(&first_face[a.0]))
        })
        .map(|(&r, _)| r);
    roots.iter().map(|&r| Some(r) == best).collect()
}

/// `old -> mid -> new` for two successive vertex maps.
pub(crate) fn compose(first: &[u32], second: &[u32]) -> Vec<u32> {
    first
        .iter()
        .map(|&m| second.get(m as usize).copied().unwrap_or(NO_COUNTERPART))
        .collect()
}

#[cfg(test)]
mod tests;
