//! Shared service state: configuration, the matcher, the worker pool, caches and stores, and
//! the readiness flags.

use std::ops::Deref;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use tokio::time::Instant;

use super::cache::ShapeCache;
use super::config::ServerConfig;
use super::disk::DiskCache;
use super::error::AppError;
use super::input::{MatchOptions, MeshInput};
use super::jobs::JobStore;
use super::meshes::MeshStore;
use super::pool::WorkerPool;
use super::work::{MatchWork, Side, run_match};
use crate::cancel::CancelFlag;
use crate::mesh::TriMesh;
use crate::pipeline::Matcher;
use crate::shapes;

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
    /// Builds the state and starts the workers. Not ready until [`AppState::self_test`] passes.
    pub fn new(config: ServerConfig, matcher: Arc<dyn Matcher>) -> anyhow::Result<Self> {
        // A method that needs more eigenpairs than the server computes could match nothing.
        if config.k < matcher.min_eigenpairs() {
            anyhow::bail!(
                "method {} needs k >= {} eigenpairs per shape, the server computes k = {}",
                matcher.name(),
                matcher.min_eigenpairs(),
                config.k
            );
        }
        let disk = match &config.cache_dir {
            Some(dir) => Some(
                DiskCache::open(dir)
                    .map_err(|e| anyhow::anyhow!("cache dir {}: {e}", dir.display()))?,
            ),
            None => None,
        };
        let pool = WorkerPool::new(config.workers, config.threads_per_worker, config.queue_size);
        Ok(Self(Arc::new(Inner {
            cache: ShapeCache::new(config.cache_bytes, disk),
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

    /// Runs the configured matcher on a built-in pair (a bent torus against itself, bent
    /// further) through the whole worker path, and marks the server ready when the result is
    /// well formed. (Accuracy is measured by `pdcmatch eval`; here only the
    /// shape of the result is checked.)
    pub async fn self_test(&self) -> Result<(), AppError> {
        let base = shapes::torus(24, 12, 1.0, 0.4);
        let inline = |m: TriMesh| Side::Input(MeshInput::Inline(m));
        let work = MatchWork {
            source: inline(shapes::bend(&base, 0.3)),
            target: inline(shapes::bend(&base, 0.6)),
            options: MatchOptions::default(),
            k: self.config.k.min(30.max(self.matcher.min_eigenpairs())),
        };
        let state = self.clone();
        let deadline = Instant::now() + self.config.deadline;
        let res = self
            .pool
            .run(CancelFlag::new(), deadline, move |c| {
                run_match(&state, &work, c, &|_, _| {})
            })
            .await?;
        if res.n_source != 288 || res.target_from_source.as_ref().map(Vec::len) != Some(288) {
            return Err(AppError::internal(
                "self-test produced a wrong-sized result",
            ));
        }
        self.ready.store(true, Ordering::Relaxed);
        tracing::info!(method = %res.method, ms = res.timings_ms.get("total"), "self-test passed; ready");
        Ok(())
    }
}
