//! Triangle meshes: the one in-memory type, readers for every supported format, validation and
//! normalization.
//!
//! Vertex order is identity: every reader keeps the file's vertex order and count, because
//! correspondences are indices into the caller's own vertex list.

pub mod components;
pub mod denoise;
mod error;
pub mod fair;
pub mod format;
pub mod gltf;
pub mod holes;
pub mod normalize;
pub mod obj;
pub mod off;
pub mod orient;
pub mod parse;
pub mod ply;
pub mod rigid;
pub mod stl;
pub(crate) mod union_find;
pub mod validate;
pub mod vec3;
pub mod write;

pub use error::MeshError;
pub use format::{MeshFormat, ReadLimits, detect_format, read_mesh, read_mesh_file};
pub use normalize::{Normalization, normalize, try_normalize};
pub use validate::{MeshReport, validate, validate_components};
pub use write::{PlyEncoding, write_mesh};

/// A triangle mesh: f64 positions and 0-based u32 triangles.
///
/// `positions: [n_vertices]`, `faces: [n_faces]`. Invariants after [`validate`]: every index is
/// `< positions.len()`, every coordinate is finite, no face repeats an index or has zero area.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    pub positions: Vec<[f64; 3]>,
    pub faces: Vec<[u32; 3]>,
}

impl TriMesh {
    pub fn new(positions: Vec<[f64; 3]>, faces: Vec<[u32; 3]>) -> Self {
        Self { positions, faces }
    }

    pub fn n_vertices(&self) -> usize {
        self.positions.len()
    }

    pub fn n_faces(&self) -> usize {
        self.faces.len()
    }
}

/// What a reader found besides the mesh itself (kept for the [`MeshReport`]).
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ReadInfo {
    pub format: Option<MeshFormat>,
    /// Polygons with more than three corners that were fan-triangulated.
    pub polygons_triangulated: usize,
    /// STL only: corner positions merged into shared vertices (3 * triangles - vertices).
    pub vertices_merged: usize,
}
