//! The bodies of the meshes a replica has read from or stored in Redis, by id.
//!
//! An id is the hash of its mesh body, so a body once verified never changes: a replica that
//! holds it reads only a known mesh's status and report from Redis (a template that every
//! request names is then a few hundred bytes per read, not its whole mesh). Whether the mesh
//! still exists is always Redis's answer; this only saves the transfer and the checksum.

use std::sync::Arc;

use crate::server::mesh_quota::mesh_bytes;
use crate::store::CanonicalMesh;

/// What each replica keeps (about 250 meshes of 5k vertices).
pub(super) const MAX_BYTES: u64 = 64 << 20;

/// Bounded by bytes; an entry costs what [`mesh_bytes`] counts.
pub(super) struct MeshBodies(moka::sync::Cache<String, Arc<CanonicalMesh>>);

impl MeshBodies {
    pub(super) fn new(max_bytes: u64) -> Self {
        Self(
            moka::sync::Cache::builder()
                .weigher(|_: &String, m: &Arc<CanonicalMesh>| {
                    u32::try_from(mesh_bytes(m)).unwrap_or(u32::MAX)
                })
                .max_capacity(max_bytes)
                .build(),
        )
    }

    /// The body of mesh `id`, if this replica holds it.
    pub(super) fn get(&self, id: &str) -> Option<Arc<CanonicalMesh>> {
        self.0.get(id)
    }

    /// Keeps the (verified) body of mesh `id`.
    pub(super) fn insert(&self, id: &str, mesh: &CanonicalMesh) {
        self.0.insert(id.to_string(), Arc::new(mesh.clone()));
    }
}
