//! Prepared shapes keyed by content ([`super::key::shape_key`]): an in-memory LRU bounded by
//! bytes, optionally backed by the on-disk cache ([`super::disk`]). The same mesh sent as OFF,
//! PLY or inline JSON is prepared once, and concurrent requests for one key compute it once
//! (moka's `try_get_with`). A [`SharedTier`] (the service's Redis) may sit between memory and
//! computing, so several processes prepare a shape once between them.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use moka::sync::Cache;

use super::canonical::CanonicalMesh;
use super::disk::{DiskCache, decode_entry, encode_entry};
use super::key::ShapeKey;
use crate::cancel::CancelFlag;
use crate::prepare::{PrepareError, PrepareParams, PreparedShape, prepare_mesh};

/// Approximate heap bytes of a prepared shape as prepared (without what methods memoize in it
/// later, [`PreparedShape::memo`]: the cache's caller adds that through its weigher).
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
    }
    bytes
}

/// Where a shape came from, for metrics and tests.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CacheOutcome {
    Memory,
    Disk,
    Shared,
    Computed,
}

impl CacheOutcome {
    pub fn label(self) -> &'static str {
        match self {
            Self::Memory => "memory",
            Self::Disk => "disk",
            Self::Shared => "shared",
            Self::Computed => "computed",
        }
    }
}

/// A store of prepared-shape entries ([`encode_entry`] bytes) shared by several processes,
/// consulted after memory and disk and written after each computation. Calls block (they run
/// on worker threads) and never fail the caller: an unreachable tier is a miss, a failed write
/// is dropped.
pub trait SharedTier: Send + Sync {
    /// The entry of `key`, if stored.
    fn load(&self, key: &ShapeKey) -> Option<Vec<u8>>;
    /// Stores the entry of `key` (the tier bounds its own size).
    fn store(&self, key: &ShapeKey, entry: Vec<u8>);
    /// Drops the entry of `key`, found damaged or of another format.
    fn discard(&self, key: &ShapeKey);
}

/// The prepared-shape cache.
pub struct ShapeCache {
    mem: Cache<ShapeKey, Arc<PreparedShape>>,
    disk: Option<DiskCache>,
    shared: Option<Arc<dyn SharedTier>>,
}

/// The LRU weight of a shape in bytes: [`shape_bytes`] plus, from the caller, what its methods
/// will memoize in it (an entry is weighed once, when inserted, before any method ran on it).
pub type Weigher = fn(&PreparedShape) -> u64;

impl ShapeCache {
    /// At most `max_bytes` in memory, weighed by `weigh`; `disk` behind it.
    pub fn new(max_bytes: u64, disk: Option<DiskCache>, weigh: Weigher) -> Self {
        let mem = Cache::builder()
            .max_capacity(max_bytes)
            .weigher(move |_k: &ShapeKey, v: &Arc<PreparedShape>| {
                weigh(v).min(u32::MAX as u64) as u32
            })
            .build();
        Self {
            mem,
            disk,
            shared: None,
        }
    }

    /// Puts `tier` behind memory and disk (the two-tier service cache).
    pub fn with_shared(mut self, tier: Arc<dyn SharedTier>) -> Self {
        self.shared = Some(tier);
        self
    }

    /// The shape of `key` from the shared tier; a damaged or foreign entry is dropped there
    /// and counted (`None`: compute it).
    fn load_shared(
        &self,
        key: &ShapeKey,
        mesh: &CanonicalMesh,
        params: &PrepareParams,
    ) -> Option<PreparedShape> {
        let tier = self.shared.as_ref()?;
        let bytes = tier.load(key)?;
        match decode_entry(&bytes, key, mesh, params) {
            Ok(s) => Some(s),
            Err(why) => {
                tracing::warn!(why, "unusable shared cache entry; recomputing");
                metrics::counter!("pdcmatch_shared_cache_rejected_total").increment(1);
                tier.discard(key);
                None
            }
        }
    }

    fn store_shared(&self, key: &ShapeKey, shape: &PreparedShape) {
        if let Some(tier) = &self.shared {
            match encode_entry(key, shape) {
                Ok(bytes) => tier.store(key, bytes),
                Err(e) => tracing::warn!(error = %e, "shared cache entry not encoded"),
            }
        }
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
    /// Concurrent callers with the same key wait for one computation. The shared tier is not
    /// consulted: a one-off input (a scan matched once) is not worth a round trip of its
    /// basis to Redis and would evict the shapes that are reused.
    pub fn get_or_prepare(
        &self,
        key: ShapeKey,
        mesh: &CanonicalMesh,
        params: &PrepareParams,
        cancel: &CancelFlag,
    ) -> Result<(Arc<PreparedShape>, CacheOutcome), PrepareError> {
        self.lookup(key, mesh, params, cancel, false)
    }

    /// [`Self::get_or_prepare`] for a shape that is reused (an uploaded template): also
    /// looked up in the shared tier, after memory and disk, and written there once computed.
    pub fn get_or_prepare_shared(
        &self,
        key: ShapeKey,
        mesh: &CanonicalMesh,
        params: &PrepareParams,
        cancel: &CancelFlag,
    ) -> Result<(Arc<PreparedShape>, CacheOutcome), PrepareError> {
        self.lookup(key, mesh, params, cancel, true)
    }

    fn lookup(
        &self,
        key: ShapeKey,
        mesh: &CanonicalMesh,
        params: &PrepareParams,
        cancel: &CancelFlag,
        shared: bool,
    ) -> Result<(Arc<PreparedShape>, CacheOutcome), PrepareError> {
        if let Some(s) = self.mem.get(&key) {
            record(CacheOutcome::Memory, &s);
            return Ok((s, CacheOutcome::Memory));
        }
        loop {
            let from_disk = AtomicBool::new(false);
            let from_shared = AtomicBool::new(false);
            let ran = AtomicBool::new(false);
            let got = self.mem.try_get_with(key, || {
                ran.store(true, Ordering::Relaxed);
                if let Some(disk) = &self.disk
                    && let Some(s) = disk.load(&key, mesh, params)
                {
                    from_disk.store(true, Ordering::Relaxed);
                    return Ok(Arc::new(s));
                }
                if shared && let Some(s) = self.load_shared(&key, mesh, params) {
                    from_shared.store(true, Ordering::Relaxed);
                    if let Some(disk) = &self.disk {
                        disk.store(&key, &s);
                    }
                    return Ok(Arc::new(s));
                }
                let s = prepare_mesh(mesh.mesh.clone(), &mesh.info, params, cancel)?;
                if let Some(disk) = &self.disk {
                    disk.store(&key, &s);
                }
                if shared {
                    self.store_shared(&key, &s);
                }
                Ok::<_, PrepareError>(Arc::new(s))
            });
            match got {
                Ok(s) => {
                    let outcome = if !ran.load(Ordering::Relaxed) {
                        CacheOutcome::Memory
                    } else if from_disk.into_inner() {
                        CacheOutcome::Disk
                    } else if from_shared.into_inner() {
                        CacheOutcome::Shared
                    } else {
                        CacheOutcome::Computed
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
                Err(e) => return Err((*e).clone()),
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
    use crate::mesh::ReadInfo;
    use crate::shapes;
    use crate::store::key::shape_key;
    use std::collections::HashMap;
    use std::sync::Mutex;

    /// A shared tier in a map, as two processes would see one Redis.
    #[derive(Default)]
    struct MapTier(Mutex<HashMap<ShapeKey, Vec<u8>>>);

    impl SharedTier for MapTier {
        fn load(&self, key: &ShapeKey) -> Option<Vec<u8>> {
            self.0.lock().unwrap().get(key).cloned()
        }
        fn store(&self, key: &ShapeKey, entry: Vec<u8>) {
            self.0.lock().unwrap().insert(*key, entry);
        }
        fn discard(&self, key: &ShapeKey) {
            self.0.lock().unwrap().remove(key);
        }
    }

    #[test]
    fn the_shared_tier_serves_reused_shapes_and_rejects_damaged_entries() {
        let tier = Arc::new(MapTier::default());
        let cache = || ShapeCache::new(1 << 30, None, shape_bytes).with_shared(tier.clone());
        let mesh = CanonicalMesh {
            mesh: shapes::bend(&shapes::torus(20, 10, 1.0, 0.4), 0.3),
            info: ReadInfo::default(),
        };
        let mut params = PrepareParams::default();
        params.eigen.k = 12;
        params.k_descriptor = 12;
        let key = shape_key(&mesh.mesh, &params);
        let c = CancelFlag::new();
        // A one-off shape stays local.
        let (_, from) = cache().get_or_prepare(key, &mesh, &params, &c).unwrap();
        assert_eq!(from, CacheOutcome::Computed);
        assert!(tier.load(&key).is_none());
        // A reused one is written, then served to another process.
        let (first, from) = cache()
            .get_or_prepare_shared(key, &mesh, &params, &c)
            .unwrap();
        assert_eq!(from, CacheOutcome::Computed);
        let (second, from) = cache()
            .get_or_prepare_shared(key, &mesh, &params, &c)
            .unwrap();
        assert_eq!(from, CacheOutcome::Shared);
        assert_eq!(first.basis.evals, second.basis.evals);
        // A flipped byte: rejected, dropped, recomputed and written again.
        let mut bad = tier.load(&key).unwrap();
        let at = bad.len() - 9;
        bad[at] ^= 0x55;
        tier.store(&key, bad.clone());
        let (_, from) = cache()
            .get_or_prepare_shared(key, &mesh, &params, &c)
            .unwrap();
        assert_eq!(from, CacheOutcome::Computed);
        assert!(tier.load(&key).is_some_and(|e| e != bad));
    }
}
