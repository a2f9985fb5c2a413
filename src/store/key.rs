//! Content keys: blake3 over a mesh's canonical bytes (and whatever else changes the value
//! stored under the key). The one hashing of meshes in the crate: the prepared-shape caches
//! (memory and disk), mesh ids of the service, the network-feature cache, the evaluation's
//! geodesic cache and request fingerprints all build on [`ContentHasher`].
//!
//! Canonical bytes: vertex and face counts as u64 LE, positions as f64 LE, faces as u32 LE, so
//! the same mesh sent as OFF, PLY or inline JSON gets the same key.

use crate::mesh::TriMesh;
use crate::prepare::PrepareParams;

/// A blake3 digest naming stored content.
pub type ContentKey = [u8; 32];

/// A (mesh, preparation parameters) key: prepared shapes in memory and on disk, mesh ids.
pub type ShapeKey = ContentKey;

/// blake3 with the crate's canonical encodings. Start each kind of key with its own `domain`
/// string so keys of different kinds never collide.
pub struct ContentHasher(blake3::Hasher);

impl ContentHasher {
    pub fn new(domain: &str) -> Self {
        let mut h = blake3::Hasher::new();
        h.update(domain.as_bytes());
        h.update(b"\0");
        Self(h)
    }

    pub fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.0.update(b);
        self
    }

    pub fn u64(&mut self, v: u64) -> &mut Self {
        self.0.update(&v.to_le_bytes());
        self
    }

    pub fn f64s(&mut self, values: &[f64]) -> &mut Self {
        for v in values {
            self.0.update(&v.to_le_bytes());
        }
        self
    }

    /// Counts, positions `[n, 3]` and faces `[m, 3]` in the canonical encoding.
    pub fn mesh(&mut self, mesh: &TriMesh) -> &mut Self {
        self.u64(mesh.positions.len() as u64);
        self.u64(mesh.faces.len() as u64);
        for p in &mesh.positions {
            self.f64s(p);
        }
        for f in &mesh.faces {
            for i in f {
                self.0.update(&i.to_le_bytes());
            }
        }
        self
    }

    pub fn finish(&self) -> ContentKey {
        *self.0.finalize().as_bytes()
    }

    /// The first 8 bytes of the digest as a u64 (file headers that hold a 64-bit key).
    pub fn finish_u64(&self) -> u64 {
        short(&self.finish())
    }
}

/// The key of a mesh alone.
pub fn mesh_key(mesh: &TriMesh) -> ContentKey {
    ContentHasher::new("pdcmatch-mesh-v1").mesh(mesh).finish()
}

/// The content key of `mesh` prepared with `params`.
pub fn shape_key(mesh: &TriMesh, params: &PrepareParams) -> ShapeKey {
    ContentHasher::new("pdcmatch-shape-v1")
        .mesh(mesh)
        .bytes(params_fingerprint(params).as_bytes())
        .finish()
}

/// Everything in `params` that changes the prepared result (thread counts and read limits do
/// not: the kernels are deterministic across thread counts).
fn params_fingerprint(params: &PrepareParams) -> String {
    let mut eigen = params.eigen.clone();
    eigen.threads = 0;
    // The default basis size spelled out, so a change of the default changes the key.
    eigen.basis_size = Some(eigen.resolved_basis_size());
    format!(
        "{eigen:?}|kd={}|{:?}|grad={}|holes={:?}|denoise={:?}",
        params.k_descriptor, params.wks, params.gradients, params.fill_holes, params.denoise
    )
}

/// The first 8 bytes of `key`, little-endian.
pub fn short(key: &ContentKey) -> u64 {
    let mut b = [0u8; 8];
    b.copy_from_slice(&key[..8]);
    u64::from_le_bytes(b)
}

/// Lower-case hex of a key (mesh ids and disk file names).
pub fn key_hex(key: &ContentKey) -> String {
    key.iter().map(|b| format!("{b:02x}")).collect()
}

/// Parses a 64-digit hex id back into a key.
pub fn parse_key(id: &str) -> Option<ContentKey> {
    if id.len() != 64 || !id.is_ascii() {
        return None;
    }
    let mut key = [0u8; 32];
    for (i, k) in key.iter_mut().enumerate() {
        *k = u8::from_str_radix(id.get(2 * i..2 * i + 2)?, 16).ok()?;
    }
    Some(key)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes;

    #[test]
    fn key_depends_on_geometry_and_params_and_round_trips_as_hex() {
        let m = shapes::icosphere(1, 1.0);
        let p = PrepareParams::default();
        let a = shape_key(&m, &p);
        let mut q = p.clone();
        q.eigen.k = 10;
        assert_ne!(a, shape_key(&m, &q));
        let mut moved = m.clone();
        moved.positions[0][0] += 1e-12;
        assert_ne!(a, shape_key(&moved, &p));
        assert_ne!(mesh_key(&m), mesh_key(&moved));
        let mut threads = p.clone();
        threads.eigen.threads = 4;
        assert_eq!(a, shape_key(&m, &threads));
        let mut open = p.clone();
        open.fill_holes = None;
        assert_ne!(a, shape_key(&m, &open));
        let mut raw = p.clone();
        raw.denoise = None;
        assert_ne!(a, shape_key(&m, &raw));
        assert_eq!(parse_key(&key_hex(&a)), Some(a));
        assert_eq!(parse_key("zz"), None);
        assert_eq!(parse_key(&"é".repeat(32)), None);
    }

    #[test]
    fn domains_separate_keys_of_the_same_bytes() {
        let m = shapes::icosphere(0, 1.0);
        let a = ContentHasher::new("a").mesh(&m).finish();
        let b = ContentHasher::new("b").mesh(&m).finish();
        assert_ne!(a, b);
        assert_eq!(short(&a), ContentHasher::new("a").mesh(&m).finish_u64());
    }
}
