//! Where the service keeps its state: uploaded meshes, job records and `Idempotency-Key`s.
//!
//! One interface, [`StateBackend`], two implementations: [`memory::MemoryBackend`], the
//! embedded default (one process, nothing to run beside it), and [`redis::RedisBackend`]
//! (`--redis-url`), which several replicas share so that any of them answers for any mesh or
//! job. Handlers talk to the trait only. Every call of the shared backend is bounded by a
//! timeout and fails with `503 backend_unavailable` (never a hang) while Redis is unreachable.
//!
//! With Redis, [`open`] also builds the work queue ([`redis_queue`]: a stream with a consumer
//! group; accepted jobs are run by whichever replica has a free worker, and a job whose
//! replica died is taken over after the visibility timeout) and the shared tier of the
//! prepared-shape cache ([`redis_shapes`]: size-bounded, versioned, checksummed entries). The
//! memory backend keeps jobs on the accepting replica's pool.
//!
//! With Redis, the tenants' rate limits are also kept there ([`RateBuckets`], one bucket per
//! tenant for the whole cluster); which tenant a request is, is `super::auth`'s business.

pub mod memory;
mod mesh_bodies;
pub mod redis;
mod redis_meshes;
pub mod redis_queue;
mod redis_rate;
pub mod redis_shapes;

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::Arc;

use super::error::AppError;
use super::jobs::{JobOutcome, JobRecord, JobState};
use super::mesh_quota::MeshLimits;
use super::meshes::StoredMesh;
use crate::mesh::MeshReport;
use crate::store::{CanonicalMesh, ShapeKey};

/// The future every backend call returns.
pub type BoxFut<'a, T> = Pin<Box<dyn Future<Output = Result<T, AppError>> + Send + 'a>>;

/// Uploaded meshes, job records and idempotency keys, in memory or shared.
pub trait StateBackend: Send + Sync + 'static {
    /// `memory` or `redis` (readiness and logs report it).
    fn kind(&self) -> &'static str;

    /// Whether other replicas may see and change this state (then a running job also watches
    /// for cancellations requested elsewhere).
    fn shared(&self) -> bool;

    /// Succeeds when the backend answers (readiness).
    fn ping(&self) -> BoxFut<'_, ()>;

    /// Stores a new mesh of `owner` (the tenant's name, empty for the anonymous one) under
    /// its id, or returns the existing entry (`false`: not new); a failed entry is replaced
    /// so a retried upload prepares again. Under the [`MeshLimits`] the backend was opened
    /// with: over the owner's quota is `quota_exceeded`, the store full `overloaded`. Storing
    /// or finding an entry pushes its expiry back.
    fn insert_mesh<'a>(
        &'a self,
        owner: &'a str,
        key: ShapeKey,
        mesh: CanonicalMesh,
        k: usize,
    ) -> BoxFut<'a, (Arc<StoredMesh>, bool)>;

    /// The entry `id` (`None`: missing or expired); a use, so its expiry is pushed back.
    fn get_mesh<'a>(&'a self, id: &'a str) -> BoxFut<'a, Option<Arc<StoredMesh>>>;

    /// Records the outcome of a mesh's preparation (no-op when it was deleted meanwhile).
    fn finish_mesh<'a>(
        &'a self,
        entry: &'a StoredMesh,
        outcome: Result<MeshReport, AppError>,
    ) -> BoxFut<'a, ()>;

    /// Forgets a mesh; returns its shape key when it existed.
    fn remove_mesh<'a>(&'a self, id: &'a str) -> BoxFut<'a, Option<ShapeKey>>;

    /// Uploaded meshes stored (metrics).
    fn mesh_count(&self) -> BoxFut<'_, usize>;

    /// Creates a queued job, or returns the job of `idempotency_key` (`false`: not new; a
    /// different body under the same key is `idempotency_key_reused`).
    fn create_job<'a>(
        &'a self,
        fingerprint: [u8; 32],
        idempotency_key: Option<&'a str>,
    ) -> BoxFut<'a, (JobRecord, bool)>;

    fn get_job<'a>(&'a self, id: &'a str) -> BoxFut<'a, Option<JobRecord>>;

    /// Progress of a queued or running job (no-op once final).
    fn set_job_stage<'a>(&'a self, id: &'a str, stage: &'a str, progress: f64) -> BoxFut<'a, ()>;

    /// Writes the outcome unless the job is already final; `true` when this call wrote it.
    fn finish_job<'a>(&'a self, id: &'a str, outcome: JobOutcome) -> BoxFut<'a, bool>;

    /// Requests cancellation; returns the job after the request (`None`: no such job).
    fn cancel_job<'a>(&'a self, id: &'a str) -> BoxFut<'a, Option<JobRecord>>;

    /// Whether cancellation of `id` was requested (a missing job counts as cancelled).
    fn cancel_requested<'a>(&'a self, id: &'a str) -> BoxFut<'a, bool>;

    /// Forgets a job whose submission was refused (and its idempotency key).
    fn discard_job<'a>(&'a self, id: &'a str, idempotency_key: Option<&'a str>) -> BoxFut<'a, ()>;

    /// Jobs per state, when the backend tracks them cheaply (metrics; `None`: not tracked).
    fn job_counts(&self) -> BoxFut<'_, Option<HashMap<JobState, usize>>>;
}

/// Token buckets shared by every replica (the tenants' rate limits, cluster-wide).
pub trait RateBuckets: Send + Sync + 'static {
    /// Takes one token from `tenant`'s bucket (refilled at `rate` per second up to `burst`):
    /// 0 when taken, else the seconds until one is there.
    fn take<'a>(&'a self, tenant: &'a str, rate: f64, burst: f64) -> BoxFut<'a, u64>;
}

/// Settings of the shared backend.
#[derive(Clone)]
pub struct RedisSettings {
    /// `redis://[user:password@]host:port[/db]` (never logged: it may hold a password).
    pub url: String,
    /// Prefix of every key, so several deployments can share one Redis.
    pub prefix: String,
    /// Bound on each Redis call.
    pub timeout: std::time::Duration,
    /// Lifetime of job records and idempotency keys.
    pub job_ttl: std::time::Duration,
    /// Bytes of prepared shapes kept in Redis for every replica (0: no shared cache).
    pub shape_cache_bytes: u64,
    /// A queued job taken by a replica that stops renewing its claim for this long is taken
    /// again by another replica.
    pub visibility_timeout: std::time::Duration,
    /// Times a job may be started before it is failed as a poison pill.
    pub max_attempts: u32,
}

impl RedisSettings {
    /// The defaults of `pdcmatch serve` for `url`.
    pub fn new(url: impl Into<String>) -> Self {
        Self {
            url: url.into(),
            prefix: "pdcmatch:".into(),
            timeout: std::time::Duration::from_secs(2),
            job_ttl: std::time::Duration::from_secs(86_400),
            shape_cache_bytes: 512 << 20,
            visibility_timeout: std::time::Duration::from_secs(30),
            max_attempts: 3,
        }
    }
}

/// Debug without the URL (it may hold a password).
impl std::fmt::Debug for RedisSettings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RedisSettings")
            .field("url", &"<redacted>")
            .field("prefix", &self.prefix)
            .field("timeout", &self.timeout)
            .field("job_ttl", &self.job_ttl)
            .field("shape_cache_bytes", &self.shape_cache_bytes)
            .field("visibility_timeout", &self.visibility_timeout)
            .field("max_attempts", &self.max_attempts)
            .finish()
    }
}

/// What [`open`] built: the state backend, and with Redis the work queue and the shared tier
/// of the prepared-shape cache.
pub struct Backends {
    pub state: Arc<dyn StateBackend>,
    /// `None`: jobs run on the replica that accepted them (the in-process pool).
    pub queue: Option<Arc<redis_queue::RedisQueue>>,
    /// `None`: prepared shapes are cached per process only.
    pub shapes: Option<Arc<dyn crate::store::SharedTier>>,
    /// `None`: each replica keeps its own rate-limit buckets.
    pub rate: Option<Arc<dyn RateBuckets>>,
}

/// The shared backend when `redis` is set, else the in-memory one; `meshes` bounds the
/// stored uploads, `max_finished_jobs` the in-memory job records. The shared cache tier needs
/// a multi-threaded tokio runtime to block on (without one it is off).
pub fn open(
    redis: Option<&RedisSettings>,
    meshes: MeshLimits,
    max_finished_jobs: usize,
) -> anyhow::Result<Backends> {
    let Some(r) = redis else {
        return Ok(Backends {
            state: Arc::new(memory::MemoryBackend::new(meshes, max_finished_jobs)),
            queue: None,
            shapes: None,
            rate: None,
        });
    };
    let backend = Arc::new(redis::RedisBackend::new(r.clone(), meshes)?);
    let runtime = tokio::runtime::Handle::try_current()
        .ok()
        .filter(|h| h.runtime_flavor() == tokio::runtime::RuntimeFlavor::MultiThread);
    let shapes = match runtime {
        Some(rt) if r.shape_cache_bytes > 0 => Some(Arc::new(redis_shapes::RedisShapes::new(
            backend.clone(),
            rt,
            r.shape_cache_bytes,
        ))
            as Arc<dyn crate::store::SharedTier>),
        _ => None,
    };
    Ok(Backends {
        queue: Some(Arc::new(redis_queue::RedisQueue::new(backend.clone()))),
        rate: Some(backend.clone() as Arc<dyn RateBuckets>),
        state: backend,
        shapes,
    })
}
