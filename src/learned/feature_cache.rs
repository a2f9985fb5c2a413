//! Per-shape network features kept across pairs: a template matched against many scans, or an
//! evaluation over all ordered pairs of a set, runs DiffusionNet once per shape instead of
//! once per pair. Bounded by bytes (LRU); keyed by content, so it never returns another
//! shape's features.

use std::sync::Arc;

use faer::Mat;
use moka::sync::Cache;

use crate::prepare::PreparedShape;
use crate::store::ContentHasher;

/// blake3 over the normalized mesh, the eigenvalues (which pin the eigenbasis the network
/// diffuses with), `k_eig` and whether the shape has gradient operators (without them the
/// network cannot run, and a cached result must not hide that).
pub(crate) type FeatureKey = [u8; 32];

pub(crate) fn feature_key(shape: &PreparedShape, k_eig: usize) -> FeatureKey {
    ContentHasher::new("pdcmatch-features-v1")
        .u64(k_eig as u64)
        .bytes(&[u8::from(shape.gradients.is_some())])
        .mesh(&shape.mesh)
        .f64s(&shape.basis.evals)
        .finish()
}

/// L2-normalized features `[n, d]` by [`feature_key`], at most `max_bytes` of them.
#[derive(Clone)]
pub(crate) struct FeatureCache {
    /// `None`: caching off (`max_bytes` 0), every call computes.
    cache: Option<Cache<FeatureKey, Arc<Mat<f64>>>>,
}

impl std::fmt::Debug for FeatureCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FeatureCache")
            .field("entries", &self.cache.as_ref().map(|c| c.entry_count()))
            .finish()
    }
}

impl FeatureCache {
    pub(crate) fn new(max_bytes: u64) -> Self {
        let cache = (max_bytes > 0).then(|| {
            Cache::builder()
                .max_capacity(max_bytes)
                .weigher(|_, m: &Arc<Mat<f64>>| {
                    u32::try_from(m.nrows() * m.ncols() * 8).unwrap_or(u32::MAX)
                })
                .build()
        });
        Self { cache }
    }

    /// The cached features of `key`, or `compute`'s (cached when it succeeds).
    pub(crate) fn get_or_compute<E>(
        &self,
        key: FeatureKey,
        compute: impl FnOnce() -> Result<Mat<f64>, E>,
    ) -> Result<Arc<Mat<f64>>, E> {
        let Some(cache) = &self.cache else {
            return compute().map(Arc::new);
        };
        if let Some(hit) = cache.get(&key) {
            return Ok(hit);
        }
        let value = Arc::new(compute()?);
        cache.insert(key, value.clone());
        Ok(value)
    }
}

#[cfg(test)]
mod tests {
    use std::cell::Cell;

    use super::*;
    use crate::CancelFlag;
    use crate::mesh::ReadInfo;
    use crate::prepare::{PrepareParams, prepare_mesh};

    fn sphere(radius: f64) -> PreparedShape {
        let mut p = PrepareParams::default();
        p.eigen.k = 8;
        prepare_mesh(
            crate::shapes::icosphere(1, radius),
            &ReadInfo::default(),
            &p,
            &CancelFlag::new(),
        )
        .unwrap()
    }

    #[test]
    fn computes_once_per_key_and_not_on_errors() {
        let cache = FeatureCache::new(1 << 20);
        let calls = Cell::new(0);
        let compute = || {
            calls.set(calls.get() + 1);
            Ok::<_, ()>(Mat::from_fn(3, 2, |i, j| (i + j) as f64))
        };
        let a = cache.get_or_compute([1; 32], compute).unwrap();
        let b = cache.get_or_compute([1; 32], compute).unwrap();
        assert_eq!(calls.get(), 1);
        assert_eq!(a.as_ref(), b.as_ref());
        assert!(
            cache
                .get_or_compute([2; 32], || Err::<Mat<f64>, _>(()))
                .is_err()
        );
        cache.get_or_compute([2; 32], compute).unwrap();
        assert_eq!(calls.get(), 2);
        let off = FeatureCache::new(0);
        off.get_or_compute([1; 32], compute).unwrap();
        off.get_or_compute([1; 32], compute).unwrap();
        assert_eq!(calls.get(), 4);
    }

    #[test]
    fn key_follows_content_and_k_eig() {
        let (a, b) = (sphere(1.0), sphere(1.0));
        assert_eq!(feature_key(&a, 8), feature_key(&b, 8));
        assert_ne!(feature_key(&a, 8), feature_key(&a, 7));
        let mut moved = sphere(1.0);
        moved.mesh.positions[3][0] += 1e-9;
        assert_ne!(feature_key(&a, 8), feature_key(&moved, 8));
    }
}
