//! Shared service state: configuration, the matcher, the worker pool, the shape cache, the
//! state backend (meshes and jobs), and the readiness flags.

use std::ops::Deref;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use tokio::sync::Notify;

use super::backend::StateBackend;
use super::backend::redis_queue::RedisQueue;
use super::config::ServerConfig;
use super::error::AppError;
use super::models::ServedModels;
use super::pool::WorkerPool;
use crate::cancel::CancelFlag;
use crate::matcher::Matcher;
use crate::store::DiskCache;
use crate::store::ShapeCache;

/// Cheaply clonable handle to the service state.
#[derive(Clone)]
pub struct AppState(Arc<Inner>);

/// The state behind [`AppState`].
pub struct Inner {
    pub config: ServerConfig,
    /// The matcher of requests that name no model (`models.default_matcher()`).
    pub matcher: Arc<dyn Matcher>,
    /// What a request's `"model"` option may name.
    pub models: ServedModels,
    pub pool: WorkerPool,
    pub cache: ShapeCache,
    /// Uploaded meshes, jobs and idempotency keys: in memory or shared (Redis).
    pub backend: Arc<dyn StateBackend>,
    /// The shared work queue (Redis only): accepted jobs go there, and this replica's
    /// consumer takes jobs from it once ready.
    pub queue: Option<Arc<RedisQueue>>,
    /// Stops the consumer (shutdown).
    pub stop: StopSignal,
    consuming: AtomicBool,
    /// The consumer loop has ended (after a stop): no read of the queue is in flight.
    consumer_done: AtomicBool,
    /// The cancel flags of the jobs this replica accepted and has not finished.
    pub running: RunningJobs,
    /// The API keys in force (`--api-keys-file`); `None`: one anonymous tenant.
    pub auth: Option<Arc<super::auth::Auth>>,
    /// Fires once when shutdown begins (SIGTERM): whatever pulls new work (a shared queue's
    /// consumer) stops taking it; work already taken finishes.
    pub shutdown: Shutdown,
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
    /// [`AppState::self_test`] (in [`super::ready`]) passes.
    pub fn new(config: ServerConfig, matcher: Arc<dyn Matcher>) -> anyhow::Result<Self> {
        Self::with_models(config, ServedModels::single(matcher))
    }

    /// [`AppState::new`] with a choice of models per request.
    pub fn with_models(config: ServerConfig, models: ServedModels) -> anyhow::Result<Self> {
        let matcher = models.default_matcher().clone();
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
        let backends = super::backend::open(
            config.redis.as_ref(),
            config.meshes,
            config.max_finished_jobs,
        )?;
        let auth = match &config.api_keys_file {
            Some(path) => Some(Arc::new(
                super::auth::Auth::open(path)
                    .map_err(|e| anyhow::anyhow!("--api-keys-file / PDCMATCH_API_KEYS_FILE: {e}"))?
                    .with_shared_rate(backends.rate.clone()),
            )),
            None => None,
        };
        let mut cache = ShapeCache::new(
            config.cache_bytes,
            disk,
            crate::methods::shape_bytes_with_memos,
        );
        if let Some(tier) = backends.shapes {
            cache = cache.with_shared(tier);
        }
        Ok(Self(Arc::new(Inner {
            cache,
            backend: backends.state,
            queue: backends.queue,
            stop: StopSignal::default(),
            consuming: AtomicBool::new(false),
            consumer_done: AtomicBool::new(false),
            running: RunningJobs::default(),
            shutdown: Shutdown::default(),
            auth,
            pool,
            matcher,
            models,
            config,
            ready: AtomicBool::new(false),
            draining: AtomicBool::new(false),
        })))
    }

    /// Marks the server ready (after its self-test passed). Returns the shared queue when this
    /// call is the one that should start taking jobs from it (once; never after a stop; a
    /// replica that never passed its self-test takes none).
    pub(crate) fn mark_ready(&self) -> Option<Arc<RedisQueue>> {
        self.ready.store(true, Ordering::Relaxed);
        let queue = self.queue.as_ref()?;
        (!self.stop.is_stopped() && !self.consuming.swap(true, Ordering::SeqCst))
            .then(|| queue.clone())
    }

    /// Stops taking jobs from the shared queue (what is queued stays for the other replicas;
    /// jobs already taken run on). Part of [`Self::begin_drain`].
    pub fn stop_consuming(&self) {
        self.stop.stop();
    }

    /// Ready: the self-test passed and the server is not draining.
    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::Relaxed) && !self.is_draining()
    }

    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::Relaxed)
    }

    /// Marks the server as shutting down: readiness goes false, new work gets 503, no more
    /// jobs are taken from the shared queue, and [`Inner::shutdown`] fires.
    pub fn begin_drain(&self) {
        self.draining.store(true, Ordering::Relaxed);
        self.stop_consuming();
        self.shutdown.trigger();
    }

    /// Called by the consumer loop as it ends.
    pub(crate) fn consumer_stopped(&self) {
        self.consumer_done.store(true, Ordering::SeqCst);
    }

    /// No work is queued or running on this replica, every job it accepted or took from the
    /// shared queue has recorded its outcome (or was handed back), and its consumer, if it
    /// had one, has stopped reading (the drain waits for this).
    pub fn is_idle(&self) -> bool {
        let reading =
            self.consuming.load(Ordering::SeqCst) && !self.consumer_done.load(Ordering::SeqCst);
        self.pool.is_idle() && self.running.is_empty() && !reading
    }

    /// Ready and the state backend answers (`/health/ready`).
    pub async fn is_ready_now(&self) -> bool {
        if !self.is_ready() {
            return false;
        }
        match self.backend.ping().await {
            Ok(()) => true,
            Err(e) => {
                tracing::warn!(backend = self.backend.kind(), detail = %e.detail, "not ready: state backend unreachable");
                false
            }
        }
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

/// Cancel flags of the jobs this replica runs, by job id: a cancellation requested here takes
/// effect at once, one requested through another replica when the job's watcher sees it.
#[derive(Default)]
pub struct RunningJobs(std::sync::Mutex<std::collections::HashMap<String, CancelFlag>>);

impl RunningJobs {
    fn lock(&self) -> std::sync::MutexGuard<'_, std::collections::HashMap<String, CancelFlag>> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn insert(&self, id: &str, flag: CancelFlag) {
        self.lock().insert(id.to_string(), flag);
    }

    pub fn remove(&self, id: &str) {
        self.lock().remove(id);
    }

    /// No accepted job is still running or recording its outcome.
    pub fn is_empty(&self) -> bool {
        self.lock().is_empty()
    }

    /// Sets the flag of `id` if this replica runs it.
    pub fn cancel(&self, id: &str) {
        if let Some(f) = self.lock().get(id) {
            f.cancel();
        }
    }

    /// Cancels every job this replica runs (shutdown past its grace period).
    pub fn cancel_all(&self) {
        for f in self.lock().values() {
            f.cancel();
        }
    }
}

/// The one place shutdown begins, for every part of the service that must react to it.
pub struct Shutdown(tokio::sync::watch::Sender<bool>);

impl Default for Shutdown {
    fn default() -> Self {
        Self(tokio::sync::watch::Sender::new(false))
    }
}

impl Shutdown {
    /// Begins shutdown (idempotent).
    pub fn trigger(&self) {
        self.0.send_replace(true);
    }

    pub fn is_triggered(&self) -> bool {
        *self.0.borrow()
    }

    /// Resolves once shutdown has begun (at once if it already has).
    pub async fn triggered(&self) {
        let mut rx = self.0.subscribe();
        let _ = rx.wait_for(|v| *v).await;
    }
}

/// A one-way switch the consumer loop watches.
#[derive(Default)]
pub struct StopSignal {
    stopped: AtomicBool,
    notify: Notify,
}

impl StopSignal {
    pub fn stop(&self) {
        self.stopped.store(true, Ordering::SeqCst);
        self.notify.notify_waiters();
    }

    pub fn is_stopped(&self) -> bool {
        self.stopped.load(Ordering::SeqCst)
    }

    /// Resolves once [`Self::stop`] was called.
    pub async fn stopped(&self) {
        let notified = self.notify.notified();
        if self.is_stopped() {
            return;
        }
        notified.await;
    }
}
