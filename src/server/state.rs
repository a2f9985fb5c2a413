//! Shared service state: configuration, the matcher, the worker pool, caches and stores, and
//! the readiness flags.

use std::ops::Deref;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use super::config::ServerConfig;
use super::error::AppError;
use super::jobs::JobStore;
use super::meshes::MeshStore;
use super::pool::WorkerPool;
use crate::matcher::Matcher;
use crate::store::DiskCache;
use crate::store::ShapeCache;

/// Cheaply clonable handle to the service state.
#[derive(Clone)]
pub struct AppState(Arc<Inner>);

/// The state behind [`AppState`].
pub struct Inner {
    pub config: ServerConfig,
    pub matcher: Arc<dyn Matcher>,
    pub pool: WorkerPool,
    pub cache: ShapeCache,
    pub meshes: MeshStore,
    pub jobs: JobStore,
    ready: AtomicBool,
    draining: AtomicBool,
}

impl Deref for AppState {
    type Target = Inner;
    fn deref(&self) -> &Inner {
        &self.0
    }
}

impl AppState {
    /// Builds the state and starts the workers. Not ready until
    /// [`AppState::self_test`] (in [`super::work`]) passes.
    pub fn new(config: ServerConfig, matcher: Arc<dyn Matcher>) -> anyhow::Result<Self> {
        // A method that needs more eigenpairs than the server computes could match nothing.
        crate::prepare::PrepareParams::for_method(
            matcher.as_ref(),
            config.k,
            config.threads_per_worker,
        )
        .map_err(|e| anyhow::anyhow!("--k / PDCMATCH_K: {e}"))?;
        let disk = match &config.cache_dir {
            Some(dir) => Some(
                DiskCache::open(dir)
                    .map_err(|e| anyhow::anyhow!("cache dir {}: {e}", dir.display()))?,
            ),
            None => None,
        };
        let pool = WorkerPool::new(config.workers, config.threads_per_worker, config.queue_size);
        Ok(Self(Arc::new(Inner {
            cache: ShapeCache::new(
                config.cache_bytes,
                disk,
                crate::methods::shape_bytes_with_memos,
            ),
            meshes: MeshStore::new(config.max_meshes),
            jobs: JobStore::new(config.max_finished_jobs),
            pool,
            matcher,
            config,
            ready: AtomicBool::new(false),
            draining: AtomicBool::new(false),
        })))
    }

    /// Ready: the self-test passed and the server is not draining.
    /// Marks the server ready (after its self-test passed).
    pub(crate) fn mark_ready(&self) {
        self.ready.store(true, Ordering::Relaxed);
    }

    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::Relaxed) && !self.is_draining()
    }

    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::Relaxed)
    }

    /// Marks the server as shutting down: readiness goes false, new work gets 503.
    pub fn begin_drain(&self) {
        self.draining.store(true, Ordering::Relaxed);
    }

    /// Refuses new work while draining.
    pub fn admit(&self) -> Result<(), AppError> {
        if self.is_draining() {
            metrics::counter!("pdcmatch_rejected_requests_total", "reason" => "draining")
                .increment(1);
            return Err(AppError::overloaded("the server is shutting down"));
        }
        Ok(())
    }
}
