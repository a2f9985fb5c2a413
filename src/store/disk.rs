//! The on-disk cache of prepared shapes: one safetensors file per key holding the eigenbasis
//! (the expensive part), the rest rebuilt from the mesh on load.
//!
//! Files are written to a temporary name and renamed, so a crash never leaves a half-written
//! entry under a real name; a blake3 checksum over the tensor bytes (in the metadata) catches
//! corruption and truncation, and a bad entry is deleted and recomputed. Runs on worker
//! threads only (blocking file IO is fine there).
//!
//! [`encode_entry`] and [`decode_entry`] are the one byte form of a prepared shape's entry:
//! the service's shared (Redis) tier stores the same bytes.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use faer::Mat;
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

use super::canonical::CanonicalMesh;
use super::key::{ShapeKey, key_hex};
use crate::prepare::{PrepareParams, PreparedShape};
use crate::spectral::eigen::{EigenStats, Eigenbasis};

/// The format tag in every entry's metadata; bump it whenever the stored basis changes
/// meaning (an entry of another format is rejected, never used).
pub const FORMAT: &str = "pdcmatch-basis-v1";

/// A directory of cache entries.
#[derive(Clone, Debug)]
pub struct DiskCache {
    dir: PathBuf,
}

impl DiskCache {
    /// Uses (and creates) `dir`.
    pub fn open(dir: &Path) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        Ok(Self {
            dir: dir.to_path_buf(),
        })
    }

    /// The file of `key`.
    pub fn path(&self, key: &ShapeKey) -> PathBuf {
        self.dir.join(format!("{}.safetensors", key_hex(key)))
    }

    /// Loads the entry of `key` and rebuilds the shape from `mesh`; `None` when absent or bad
    /// (a bad entry is removed so the recomputed one replaces it).
    pub fn load(
        &self,
        key: &ShapeKey,
        mesh: &CanonicalMesh,
        params: &PrepareParams,
    ) -> Option<PreparedShape> {
        let path = self.path(key);
        let bytes = std::fs::read(&path).ok()?;
        match decode_entry(&bytes, key, mesh, params) {
            Ok(shape) => Some(shape),
            Err(why) => {
                tracing::warn!(path = %path.display(), why, "corrupt disk cache entry; recomputing");
                metrics::counter!("pdcmatch_disk_cache_corrupt_total").increment(1);
                let _ = std::fs::remove_file(&path);
                None
            }
        }
    }

    /// Writes the entry of `key` atomically; failures are logged, never fatal.
    pub fn store(&self, key: &ShapeKey, shape: &PreparedShape) {
        if let Err(e) = self.try_store(key, shape) {
            tracing::warn!(error = %e, "disk cache write failed");
        }
    }

    fn try_store(&self, key: &ShapeKey, shape: &PreparedShape) -> anyhow::Result<()> {
        let data = encode_entry(key, shape)?;
        let tmp = self.dir.join(format!(
            ".{}.{}.tmp",
            key_hex(key),
            uuid::Uuid::new_v4().simple()
        ));
        std::fs::write(&tmp, &data)?;
        std::fs::rename(&tmp, self.path(key)).inspect_err(|_| {
            let _ = std::fs::remove_file(&tmp);
        })?;
        Ok(())
    }
}

/// The entry of `key`: a safetensors file holding `evals [k]`, `evecs [n, k]` and
/// `residuals [k]` (f64 LE), with the format tag, the key and a blake3 checksum over the three
/// tensors' bytes in its metadata.
pub fn encode_entry(key: &ShapeKey, shape: &PreparedShape) -> anyhow::Result<Vec<u8>> {
    let b = &shape.basis;
    let (n, k) = (b.evecs.nrows(), b.evecs.ncols());
    let evals = le_bytes(b.evals.iter().copied());
    let evecs = le_bytes((0..n).flat_map(|r| (0..k).map(move |c| b.evecs[(r, c)])));
    let residuals = le_bytes(b.residuals.iter().copied());
    let mut h = blake3::Hasher::new();
    for part in [&evals, &evecs, &residuals] {
        h.update(part);
    }
    let meta = HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        ("key".to_string(), key_hex(key)),
        ("checksum".to_string(), h.finalize().to_hex().to_string()),
    ]);
    let tensors = [
        ("evals", TensorView::new(Dtype::F64, vec![k], &evals)?),
        ("evecs", TensorView::new(Dtype::F64, vec![n, k], &evecs)?),
        (
            "residuals",
            TensorView::new(Dtype::F64, vec![k], &residuals)?,
        ),
    ];
    Ok(safetensors::serialize(tensors, Some(meta))?)
}

fn le_bytes(values: impl Iterator<Item = f64>) -> Vec<u8> {
    values.flat_map(f64::to_le_bytes).collect()
}

fn f64s(t: &TensorView<'_>) -> Vec<f64> {
    t.data()
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
        .collect()
}

/// Rebuilds the shape of `key` from [`encode_entry`]'s bytes and `mesh`; an error (another
/// format or key, a checksum mismatch, truncation, a basis that does not fit the mesh) says
/// why the entry must not be used.
pub fn decode_entry(
    bytes: &[u8],
    key: &ShapeKey,
    mesh: &CanonicalMesh,
    params: &PrepareParams,
) -> Result<PreparedShape, String> {
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| e.to_string())?;
    let meta = meta.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some(FORMAT)
        || meta.get("key") != Some(&key_hex(key))
    {
        return Err("wrong format or key".into());
    }
    let st = SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
    let get = |name: &str| st.tensor(name).map_err(|e| format!("{name}: {e}"));
    let (evals, evecs, residuals) = (get("evals")?, get("evecs")?, get("residuals")?);
    let mut h = blake3::Hasher::new();
    for t in [&evals, &evecs, &residuals] {
        if t.dtype() != Dtype::F64 {
            return Err("wrong dtype".into());
        }
        h.update(t.data());
    }
    if meta.get("checksum") != Some(&h.finalize().to_hex().to_string()) {
        return Err("checksum mismatch".into());
    }
    let shape = evecs.shape().to_vec();
    let (n, k) = match shape[..] {
        // Rows are checked against the (main part's) mass when the shape is rebuilt.
        [n, k] if k == evals.shape()[0] => (n, k),
        _ => return Err("shape does not fit the mesh".into()),
    };
    let ev = f64s(&evecs);
    let basis_evecs = Mat::from_fn(n, k, |r, c| ev[r * k + c]);
    rebuild(mesh, params, f64s(&evals), basis_evecs, f64s(&residuals)).map_err(|e| e.to_string())
}

/// Runs every preparation stage with the stored eigenbasis instead of the eigensolver.
fn rebuild(
    mesh: &CanonicalMesh,
    params: &PrepareParams,
    evals: Vec<f64>,
    evecs: Mat<f64>,
    residuals: Vec<f64>,
) -> Result<PreparedShape, crate::prepare::PrepareError> {
    crate::prepare::prepare_mesh_with_basis(mesh.mesh.clone(), &mesh.info, params, |_, mass| {
        let (n, k) = (evecs.nrows(), evecs.ncols());
        if mass.len() != n {
            return Err(crate::spectral::SpectralError::InvalidInput(format!(
                "cached basis has {n} rows, the mesh {} vertices",
                mass.len()
            )));
        }
        let evecs_t_mass = Mat::from_fn(k, n, |c, g| evecs[(g, c)] * mass[g]);
        Ok(Eigenbasis {
            evals,
            evecs,
            evecs_t_mass,
            residuals,
            stats: EigenStats::default(),
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cancel::CancelFlag;
    use crate::mesh::ReadInfo;
    use crate::prepare::prepare_mesh;
    use crate::shapes;
    use crate::store::key::shape_key;

    #[test]
    fn round_trip_matches_prepare_and_corruption_is_detected() {
        let dir = std::env::temp_dir().join(format!("pdcm-disk-{}", uuid::Uuid::new_v4()));
        let disk = DiskCache::open(&dir).unwrap();
        let mesh = CanonicalMesh {
            mesh: shapes::bend(&shapes::torus(20, 10, 1.0, 0.4), 0.3),
            info: ReadInfo::default(),
        };
        let mut params = PrepareParams::default();
        params.eigen.k = 12;
        params.k_descriptor = 12;
        let key = shape_key(&mesh.mesh, &params);
        let fresh =
            prepare_mesh(mesh.mesh.clone(), &mesh.info, &params, &CancelFlag::new()).unwrap();
        assert!(disk.load(&key, &mesh, &params).is_none());
        disk.store(&key, &fresh);
        let back = disk.load(&key, &mesh, &params).expect("entry loads");
        assert_eq!(back.basis.evals, fresh.basis.evals);
        assert_eq!(back.basis.evecs_t_mass, fresh.basis.evecs_t_mass);
        assert_eq!(back.wks, fresh.wks);
        assert_eq!(back.report, fresh.report);
        // Flip one byte near the end (inside the tensor data): detected, removed, None.
        let path = disk.path(&key);
        let mut bytes = std::fs::read(&path).unwrap();
        let at = bytes.len() - 9;
        bytes[at] ^= 0x55;
        std::fs::write(&path, &bytes).unwrap();
        assert!(disk.load(&key, &mesh, &params).is_none());
        assert!(!path.exists());
        // Truncated entries too.
        disk.store(&key, &fresh);
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        assert!(disk.load(&key, &mesh, &params).is_none());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
