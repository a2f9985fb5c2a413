//! Prepared shapes keyed by content: an in-memory LRU bounded by bytes, optionally backed by
//! an on-disk cache that survives restarts.
//!
//! The key is blake3 over the canonical mesh (positions as f64 LE, faces as u32 LE) and the
//! preparation parameters, so the same mesh sent as OFF, PLY or inline JSON is prepared once,
//! and concurrent requests for one key compute it once (moka's `try_get_with`).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use moka::sync::Cache;

use super::disk::DiskCache;
use super::error::AppError;
use crate::cancel::CancelFlag;
use crate::mesh::{ReadInfo, TriMesh};
use crate::prepare::{PrepareError, PrepareParams, PreparedShape, prepare_mesh};

/// blake3 digest identifying a (mesh, preparation parameters) pair.
pub type ShapeKey = [u8; 32];

/// A parsed, not yet validated mesh with what its reader found.
#[derive(Clone, Debug)]
pub struct CanonicalMesh {
    pub mesh: TriMesh,
    pub info: ReadInfo,
}

/// The content key of `mesh` prepared with `params`.
pub fn shape_key(mesh: &TriMesh, params: &PrepareParams) -> ShapeKey {
    let mut h = blake3::Hasher::new();
    h.update(b"pdcmatch-shape-v1\0");
    h.update(&(mesh.positions.len() as u64).to_le_bytes());
    h.update(&(mesh.faces.len() as u64).to_le_bytes());
    for p in &mesh.positions {
        for c in p {
            h.update(&c.to_le_bytes());
        }
    }
    for f in &mesh.faces {
        for i in f {
            h.update(&i.to_le_bytes());
        }
    }
    h.update(params_fingerprint(params).as_bytes());
    *h.finalize().as_bytes()
}

/// Everything in `params` that changes the prepared result (thread counts and read limits do
/// not: the kernels are deterministic across thread counts).
fn params_fingerprint(params: &PrepareParams) -> String {
    let mut eigen = params.eigen.clone();
    eigen.threads = 0;
    format!(
        "{eigen:?}|kd={}|{:?}|grad={}",
        params.k_descriptor, params.wks, params.gradients
    )
}

/// Lower-case hex of a key (mesh ids and disk file names).
pub fn key_hex(key: &ShapeKey) -> String {
    key.iter().map(|b| format!("{b:02x}")).collect()
}

/// Parses a 64-digit hex id back into a key.
pub fn parse_key(id: &str) -> Option<ShapeKey> {
    if id.len() != 64 {
        return None;
    }
    let mut key = [0u8; 32];
    for (i, k) in key.iter_mut().enumerate() {
        *k = u8::from_str_radix(id.get(2 * i..2 * i + 2)?, 16).ok()?;
    }
    Some(key)
}

/// Approximate heap bytes of a prepared shape (the LRU weight).
pub fn shape_bytes(s: &PreparedShape) -> u64 {
    let n = s.mesh.n_vertices() as u64;
    let f = s.mesh.n_faces() as u64;
    let mat = |r: usize, c: usize| (r * c * 8) as u64;
    let mut bytes = 24 * n + 12 * f + 8 * n;
    bytes += s.laplacian.compute_nnz() as u64 * 16 + 8 * n;
    bytes += mat(s.basis.evecs.nrows(), s.basis.evecs.ncols()) * 2;
    bytes += mat(s.wks.nrows(), s.wks.ncols());
    if s.frames.is_some() {
        bytes += 72 * n;
    }
    if let Some(g) = &s.gradients {
        bytes += (g.grad_x.compute_nnz() + g.grad_y.compute_nnz()) as u64 * 16;
        // The axiomatic method's operators memoized in the shape on first use (after the
        // cache weighed it), at the default parameters.
        let fmap = crate::axiomatic::fmap_energy::OrientedFmapParams::default();
        let k = fmap.k.min(s.basis.k());
        let nf = s.wks.ncols().div_ceil(fmap.descriptor_stride.max(1));
        bytes += mat(k, k) * 2 * nf as u64 + mat(k, nf);
    }
    bytes
}

/// Where a shape came from, for metrics and tests.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CacheOutcome {
    Memory,
    Disk,
    Computed,
}

impl CacheOutcome {
    fn label(self) -> &'static str {
        match self {
            Self::Memory => "memory",
            Self::Disk => "disk",
            Self::Computed => "computed",
        }
    }
}

/// The prepared-shape cache.
pub struct ShapeCache {
    mem: Cache<ShapeKey, Arc<PreparedShape>>,
    disk: Option<DiskCache>,
}

impl ShapeCache {
    pub fn new(max_bytes: u64, disk: Option<DiskCache>) -> Self {
        let mem = Cache::builder()
            .max_capacity(max_bytes)
            .weigher(|_k: &ShapeKey, v: &Arc<PreparedShape>| {
                shape_bytes(v).min(u32::MAX as u64) as u32
            })
            .build();
        Self { mem, disk }
    }

    /// The cached shape, if in memory (no computation).
    pub fn peek(&self, key: &ShapeKey) -> Option<Arc<PreparedShape>> {
        self.mem.get(key)
    }

    pub fn invalidate(&self, key: &ShapeKey) {
        self.mem.invalidate(key);
    }

    /// Bytes and entries held in memory.
    pub fn usage(&self) -> (u64, u64) {
        self.mem.run_pending_tasks();
        (self.mem.weighted_size(), self.mem.entry_count())
    }

    /// Returns the prepared shape for `key`, from memory, from disk, or by preparing `mesh`.
    /// Concurrent callers with the same key wait for one computation.
    pub fn get_or_prepare(
        &self,
        key: ShapeKey,
        mesh: &CanonicalMesh,
        params: &PrepareParams,
        cancel: &CancelFlag,
    ) -> Result<(Arc<PreparedShape>, CacheOutcome), AppError> {
        if let Some(s) = self.mem.get(&key) {
            record(CacheOutcome::Memory, &s);
            return Ok((s, CacheOutcome::Memory));
        }
        loop {
            let from_disk = AtomicBool::new(false);
            let ran = AtomicBool::new(false);
            let got = self.mem.try_get_with(key, || {
                ran.store(true, Ordering::Relaxed);
                if let Some(disk) = &self.disk
                    && let Some(s) = disk.load(&key, mesh, params)
                {
                    from_disk.store(true, Ordering::Relaxed);
                    return Ok(Arc::new(s));
                }
                let s = prepare_mesh(mesh.mesh.clone(), &mesh.info, params, cancel)?;
                if let Some(disk) = &self.disk {
                    disk.store(&key, &s);
                }
                Ok::<_, PrepareError>(Arc::new(s))
            });
            match got {
                Ok(s) => {
                    let outcome = match (ran.load(Ordering::Relaxed), from_disk.into_inner()) {
                        (false, _) => CacheOutcome::Memory,
                        (true, true) => CacheOutcome::Disk,
                        (true, false) => CacheOutcome::Computed,
                    };
                    record(outcome, &s);
                    return Ok((s, outcome));
                }
                // Another request computing the same key was cancelled; ours was not, so retry.
                Err(e)
                    if !ran.load(Ordering::Relaxed)
                        && !cancel.is_cancelled()
                        && matches!(
                            *e,
                            PrepareError::Spectral(crate::spectral::SpectralError::Cancelled)
                        ) => {}
                Err(e) => return Err(AppError::from((*e).clone())),
            }
        }
    }
}

fn record(outcome: CacheOutcome, shape: &PreparedShape) {
    let name = match outcome {
        CacheOutcome::Computed => "pdcmatch_cache_misses_total",
        _ => "pdcmatch_cache_hits_total",
    };
    metrics::counter!(name, "tier" => outcome.label()).increment(1);
    if outcome != CacheOutcome::Memory {
        for (stage, ms) in &shape.timings.0 {
            metrics::histogram!("pdcmatch_prepare_stage_duration_seconds", "stage" => stage.clone())
                .record(ms / 1e3);
        }
    }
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
        let mut threads = p.clone();
        threads.eigen.threads = 4;
        assert_eq!(a, shape_key(&m, &threads));
        assert_eq!(parse_key(&key_hex(&a)), Some(a));
        assert_eq!(parse_key("zz"), None);
    }
}
