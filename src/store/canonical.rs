//! The canonical form of an input mesh: parsed (any format), not yet validated, with what its
//! reader found. Content keys ([`super::key`]) and preparation start from it.
//!
//! [`CanonicalMesh::encode`] is its byte form for shared stores (the Redis state backend): a
//! magic tag, vertex and face counts as u64 LE, positions as f64 LE, faces as u32 LE (the
//! canonical bytes content keys hash), with the reader's [`ReadInfo`] stored beside it as JSON
//! and a blake3 checksum over both so a damaged entry is detected rather than matched.

use crate::mesh::{ReadInfo, TriMesh};

/// A parsed, not yet validated mesh with what its reader found.
#[derive(Clone, Debug)]
pub struct CanonicalMesh {
    pub mesh: TriMesh,
    pub info: ReadInfo,
}

const MAGIC: &[u8; 8] = b"PDCMESH1";

/// The stored form of a [`CanonicalMesh`]: the mesh bytes, the reader info (JSON) and the
/// checksum (hex) over both.
pub struct EncodedMesh {
    pub mesh: Vec<u8>,
    pub info: Vec<u8>,
    pub checksum: String,
}

fn checksum(mesh: &[u8], info: &[u8]) -> String {
    let mut h = blake3::Hasher::new();
    h.update(&(mesh.len() as u64).to_le_bytes());
    h.update(mesh);
    h.update(info);
    h.finalize().to_hex().to_string()
}

impl CanonicalMesh {
    /// The byte form (see the module docs).
    pub fn encode(&self) -> EncodedMesh {
        let m = &self.mesh;
        let mut out = Vec::with_capacity(24 + m.positions.len() * 24 + m.faces.len() * 12);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(m.positions.len() as u64).to_le_bytes());
        out.extend_from_slice(&(m.faces.len() as u64).to_le_bytes());
        for p in &m.positions {
            for c in p {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        for f in &m.faces {
            for i in f {
                out.extend_from_slice(&i.to_le_bytes());
            }
        }
        let info = serde_json::to_vec(&self.info).unwrap_or_default();
        let checksum = checksum(&out, &info);
        EncodedMesh {
            mesh: out,
            info,
            checksum,
        }
    }

    /// Parses [`Self::encode`]'s output, checking the checksum and every length.
    pub fn decode(mesh: &[u8], info: &[u8], sum: &str) -> Result<Self, String> {
        if checksum(mesh, info) != sum {
            return Err("checksum mismatch (the stored mesh is damaged)".into());
        }
        let body = mesh
            .strip_prefix(MAGIC.as_slice())
            .ok_or("not a pdcmatch mesh encoding (wrong magic)")?;
        let count = |at: usize| -> Result<usize, String> {
            let b: [u8; 8] = body
                .get(at..at + 8)
                .and_then(|s| s.try_into().ok())
                .ok_or("truncated header")?;
            usize::try_from(u64::from_le_bytes(b)).map_err(|e| e.to_string())
        };
        let (n, m) = (count(0)?, count(8)?);
        let data = &body[16..];
        let need = n
            .checked_mul(24)
            .and_then(|p| m.checked_mul(12).and_then(|f| p.checked_add(f)))
            .ok_or("counts overflow")?;
        if data.len() != need {
            return Err(format!(
                "{} bytes for {n} vertices and {m} faces (expected {need})",
                data.len()
            ));
        }
        let (pos, faces) = data.split_at(n * 24);
        let f64_at =
            |c: &[u8]| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]);
        let u32_at = |c: &[u8]| u32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        let positions = pos
            .chunks_exact(24)
            .map(|v| [f64_at(&v[0..8]), f64_at(&v[8..16]), f64_at(&v[16..24])])
            .collect();
        let faces = faces
            .chunks_exact(12)
            .map(|f| [u32_at(&f[0..4]), u32_at(&f[4..8]), u32_at(&f[8..12])])
            .collect();
        let info: ReadInfo =
            serde_json::from_slice(info).map_err(|e| format!("reader info: {e}"))?;
        Ok(Self {
            mesh: TriMesh::new(positions, faces),
            info,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encoding_round_trips_and_damage_is_detected() {
        let m = CanonicalMesh {
            mesh: crate::shapes::torus(8, 5, 1.0, 0.3),
            info: ReadInfo::default(),
        };
        let e = m.encode();
        let back = CanonicalMesh::decode(&e.mesh, &e.info, &e.checksum).unwrap();
        assert_eq!(back.mesh.positions, m.mesh.positions);
        assert_eq!(back.mesh.faces, m.mesh.faces);
        let mut bad = e.mesh.clone();
        bad[30] ^= 1;
        assert!(CanonicalMesh::decode(&bad, &e.info, &e.checksum).is_err());
        let short = &e.mesh[..e.mesh.len() - 4];
        assert!(CanonicalMesh::decode(short, &e.info, &checksum(short, &e.info)).is_err());
    }
}
