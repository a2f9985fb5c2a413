//! The reference normalization: centre on the vertex mean, scale to unit total area.
//!
//! `centre` = plain mean of *all* vertex positions (unreferenced ones included, as the reference
//! does); `scale = sqrt(total_area * (1 + 1e-8))`, which equals `sqrt(sum_i m_i)` for the
//! reference's lumped mass `m_i = area_i / 3 + 1e-8 * mean_j(area_j / 3)`. The area is computed in
//! f64 on the centred positions. Normalized positions are `(p - centre) / scale`.
use super::vec3::triangle_area;
use super::{MeshError, TriMesh};

/// The similarity that maps caller coordinates to normalized ones.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Normalization {
    pub centre: [f64; 3],
    /// Always finite and > 0.
    pub scale: f64,
}

impl Normalization {
    /// The identity (centre 0, scale 1).
    pub const IDENTITY: Self = Self {
        centre: [0.0; 3],
        scale: 1.0,
    };

    /// Normalized -> caller coordinates: `p * scale + centre`.
    pub fn to_caller(&self, p: [f64; 3]) -> [f64; 3] {
        [
            p[0] * self.scale + self.centre[0],
            p[1] * self.scale + self.centre[1],
            p[2] * self.scale + self.centre[2],
        ]
    }

    /// Caller -> normalized coordinates: `(p - centre) / scale`.
    pub fn from_caller(&self, p: [f64; 3]) -> [f64; 3] {
        [
            (p[0] - self.centre[0]) / self.scale,
            (p[1] - self.centre[1]) / self.scale,
            (p[2] - self.centre[2]) / self.scale,
        ]
    }

    /// Applies [`Self::from_caller`] to every position (faces are kept).
    pub fn apply(&self, mesh: &TriMesh) -> TriMesh {
        TriMesh::new(
            mesh.positions
                .iter()
                .map(|&p| self.from_caller(p))
                .collect(),
            mesh.faces.clone(),
        )
    }
}

/// Centre and unit-area scale of `mesh`; `ZeroArea` when the area is zero or not finite.
///
/// Precondition: face indices are in range (as after [`super::validate`]); faces with an index
/// out of range are ignored for the area rather than panicking.
pub fn try_normalization(mesh: &TriMesh) -> Result<Normalization, MeshError> {
    let centre = mean(&mesh.positions);
    let centred = |i: u32| {
        mesh.positions
            .get(i as usize)
            .map(|p| [p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]])
    };
    let mut area = 0.0;
    for &[a, b, c] in &mesh.faces {
        if let (Some(a), Some(b), Some(c)) = (centred(a), centred(b), centred(c)) {
            area += triangle_area(a, b, c);
        }
    }
    let scale = (area * (1.0 + 1e-8)).sqrt();
    if !(scale.is_finite() && scale > 0.0) {
        return Err(MeshError::ZeroArea { area });
    }
    Ok(Normalization { centre, scale })
}

/// Normalizes `mesh` (see the module docs). Faces are unchanged, vertex order kept.
pub fn try_normalize(mesh: &TriMesh) -> Result<(TriMesh, Normalization), MeshError> {
    let norm = try_normalization(mesh)?;
    Ok((norm.apply(mesh), norm))
}

/// Like [`try_normalize`], but a mesh with zero or non-finite area (impossible after
/// [`super::validate`], which keeps only faces of positive area) gets scale 1: it is only
/// centred. Use [`try_normalize`] to treat that as an error.
pub fn normalize(mesh: &TriMesh) -> (TriMesh, Normalization) {
    let norm = try_normalization(mesh).unwrap_or_else(|_| Normalization {
        centre: mean(&mesh.positions),
        scale: 1.0,
    });
    (norm.apply(mesh), norm)
}

/// Plain mean (summed in order, then divided), `[0; 3]` for no positions.
fn mean(positions: &[[f64; 3]]) -> [f64; 3] {
    let mut c = [0.0; 3];
    for p in positions {
        for k in 0..3 {
            c[k] += p[k];
        }
    }
    if !positions.is_empty() {
        c = c.map(|x| x / positions.len() as f64);
    }
    c
}
