//! Where prepared shapes and meshes are kept: one content key ([`key`]), the canonical input
//! mesh ([`canonical`]), an in-memory LRU of prepared shapes bounded by bytes ([`memory`]) and
//! the on-disk eigenbasis cache that survives restarts ([`disk`]), and the interface of a tier
//! shared between processes ([`SharedTier`]). Used by the service, the
//! trainer and the evaluation; below every method, so any of them may use it.

pub mod canonical;
pub mod disk;
pub mod key;
pub mod memory;

pub use canonical::CanonicalMesh;
pub use disk::DiskCache;
pub use key::{ContentHasher, ContentKey, ShapeKey, key_hex, mesh_key, parse_key, shape_key};
pub use memory::{CacheOutcome, ShapeCache, SharedTier, shape_bytes};
