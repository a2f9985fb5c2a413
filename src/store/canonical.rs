//! The canonical form of an input mesh: parsed (any format), not yet validated, with what its
//! reader found. Content keys ([`super::key`]) and preparation start from it.

use crate::mesh::{ReadInfo, TriMesh};

/// A parsed, not yet validated mesh with what its reader found.
#[derive(Clone, Debug)]
pub struct CanonicalMesh {
    pub mesh: TriMesh,
    pub info: ReadInfo,
}
