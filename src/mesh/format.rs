//! Format detection and the `read_mesh` entry point (to be written).
use super::{MeshError, ReadInfo, TriMesh};

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum MeshFormat {
    Off,
    Obj,
    Ply,
    Stl,
    Gltf,
    Glb,
}

#[derive(Clone, Debug)]
pub struct ReadLimits {
    pub max_vertices: usize,
    pub max_faces: usize,
}

pub fn read_mesh(
    _bytes: &[u8],
    _name_hint: Option<&str>,
    _limits: &ReadLimits,
) -> Result<(TriMesh, ReadInfo), MeshError> {
    Err(MeshError::UnsupportedFormat("not yet implemented".into()))
}

pub fn read_mesh_file(
    _path: &std::path::Path,
    _limits: &ReadLimits,
) -> Result<(TriMesh, ReadInfo), MeshError> {
    Err(MeshError::UnsupportedFormat("not yet implemented".into()))
}
