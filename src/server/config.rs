//! Service configuration: command-line flags, each also settable as a `PDCMATCH_*` environment
//! variable, with defaults sized for one small machine.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::Args;

/// Flags of `pdcmatch serve`.
#[derive(Args, Clone, Debug)]
pub struct ServeArgs {
    /// Address to listen on (`127.0.0.1:0` picks a free port; the bound address is logged and
    /// printed on stdout as `pdcmatch listening on http://ADDR`).
    #[arg(long, default_value = "127.0.0.1:8080", env = "PDCMATCH_BIND")]
    pub bind: SocketAddr,
    /// Worker threads for CPU work (0 = one per core).
    #[arg(long, default_value_t = 0, env = "PDCMATCH_WORKERS")]
    pub workers: usize,
    /// Threads each worker uses inside one job (0 = cores / workers, at least 1).
    #[arg(long, default_value_t = 0, env = "PDCMATCH_THREADS_PER_WORKER")]
    pub threads_per_worker: usize,
    /// Jobs that may wait for a worker; beyond that requests get 503 at once.
    #[arg(long, default_value_t = 16, env = "PDCMATCH_QUEUE_SIZE")]
    pub queue_size: usize,
    /// Largest request body in bytes.
    #[arg(long, default_value_t = 64 << 20, env = "PDCMATCH_BODY_LIMIT")]
    pub body_limit: usize,
    /// Most vertices per mesh (faces: four times this).
    #[arg(long, default_value_t = 200_000, env = "PDCMATCH_MAX_VERTICES")]
    pub max_vertices: usize,
    /// Default eigenpairs per shape when a request gives no `k`.
    #[arg(long, default_value_t = crate::spectral::eigen::DEFAULT_K, env = "PDCMATCH_K")]
    pub k: usize,
    /// Largest `k` a request may ask for.
    #[arg(long, default_value_t = 300, env = "PDCMATCH_MAX_K")]
    pub max_k: usize,
    /// Default and maximum deadline of one request, in milliseconds.
    #[arg(long, default_value_t = 120_000, env = "PDCMATCH_DEADLINE_MS")]
    pub deadline_ms: u64,
    /// Bytes of prepared shapes kept in memory (LRU by size), the learned method's cache of
    /// network features included (a quarter of it).
    #[arg(long, default_value_t = 1 << 30, env = "PDCMATCH_CACHE_BYTES")]
    pub cache_bytes: u64,
    /// Directory for the on-disk cache of prepared shapes (off when not given).
    #[arg(long, env = "PDCMATCH_CACHE_DIR")]
    pub cache_dir: Option<PathBuf>,
    /// Uploaded meshes kept (`POST /v1/meshes`), all tenants together; more uploads get 503
    /// until some are deleted or expire.
    #[arg(long, default_value_t = 4096, env = "PDCMATCH_MAX_MESHES")]
    pub max_meshes: usize,
    /// Uploaded meshes one tenant (or, without API keys, all callers) may keep; more uploads
    /// get 409 quota_exceeded until some are deleted or expire.
    #[arg(long, default_value_t = 1024, env = "PDCMATCH_TENANT_MAX_MESHES")]
    pub tenant_max_meshes: usize,
    /// Bytes of uploaded meshes (24 per vertex, 12 per face) one tenant may keep.
    #[arg(long, default_value_t = 1 << 30, env = "PDCMATCH_TENANT_MAX_MESH_BYTES")]
    pub tenant_max_mesh_bytes: u64,
    /// Seconds an uploaded mesh is kept after its last use (upload, read, or a match or job
    /// naming it); 0: until deleted.
    #[arg(long, default_value_t = 7 * 86_400, env = "PDCMATCH_MESH_TTL_S")]
    pub mesh_ttl_s: u64,
    /// Finished jobs kept for polling; the oldest are forgotten first.
    #[arg(long, default_value_t = 1024, env = "PDCMATCH_MAX_FINISHED_JOBS")]
    pub max_finished_jobs: usize,
    /// Requests handled at once (all routes) before new ones are shed with 503.
    #[arg(long, default_value_t = 1024, env = "PDCMATCH_MAX_INFLIGHT")]
    pub max_inflight: usize,
    /// Seconds the drain after SIGTERM may take: health and job reads are still answered
    /// (readiness false, new work 503) while in-flight work finishes; work still running then
    /// is cancelled.
    #[arg(
        long,
        default_value_t = 30,
        env = "PDCMATCH_DRAIN_TIMEOUT_S",
        alias = "shutdown-grace-s"
    )]
    pub drain_timeout_s: u64,
    /// Seconds a client has to send a request's head (request line and headers) once it has
    /// started; slower connections are closed.
    #[arg(long, default_value_t = 5, env = "PDCMATCH_HEADER_TIMEOUT_S")]
    pub header_timeout_s: u64,
    /// Seconds a keep-alive connection may idle between requests before it is closed.
    #[arg(long, default_value_t = 60, env = "PDCMATCH_IDLE_TIMEOUT_S")]
    pub idle_timeout_s: u64,
    /// Seconds a request's body may take to arrive after its head; slower bodies are answered
    /// 408 request_timeout and their connection closed.
    #[arg(long, default_value_t = 60, env = "PDCMATCH_BODY_TIMEOUT_S")]
    pub body_timeout_s: u64,
    /// Open client connections at once; more are answered 503 and closed.
    #[arg(long, default_value_t = 1024, env = "PDCMATCH_MAX_CONNECTIONS")]
    pub max_connections: usize,
    /// Matching method (`learned`: DiffusionNet features of the embedded model or `--weights`;
    /// `axiomatic`: weight-free WKS, oriented functional map, ZoomOut, PDC refinement).
    #[arg(long, default_value = "learned", env = "PDCMATCH_METHOD")]
    pub method: String,
    /// Weights (`.safetensors` model files or `pdcmatch train` checkpoints) of the `learned`
    /// method; several, comma-separated, form an ensemble (default: the embedded model).
    #[arg(long, env = "PDCMATCH_WEIGHTS", value_delimiter = ',')]
    pub weights: Vec<PathBuf>,
    /// The shipped model a request without `"model"` runs (`learned` without `--weights`;
    /// `pdcmatch models` lists them), or `auto`. Requests may name any shipped model or `auto`.
    #[arg(long, env = "PDCMATCH_MODEL", value_name = "NAME")]
    pub model: Option<String>,
    /// Redis (or Valkey) holding jobs, uploaded meshes and idempotency keys, shared by every
    /// replica (`redis://[user:password@]host:port[/db]`); without it, state is in memory.
    #[arg(long, env = "PDCMATCH_REDIS_URL", hide_env_values = true)]
    pub redis_url: Option<String>,
    /// Prefix of every Redis key (deployments sharing one Redis need different prefixes).
    #[arg(long, default_value = "pdcmatch:", env = "PDCMATCH_REDIS_PREFIX")]
    pub redis_prefix: String,
    /// Bound on each Redis call in milliseconds; slower calls answer 503 backend_unavailable.
    #[arg(long, default_value_t = 2_000, env = "PDCMATCH_REDIS_TIMEOUT_MS")]
    pub redis_timeout_ms: u64,
    /// Seconds a job record and its Idempotency-Key are kept in Redis after their last change.
    #[arg(long, default_value_t = 86_400, env = "PDCMATCH_JOB_TTL_S")]
    pub job_ttl_s: u64,
    /// API keys and their tenants (format: `docs/internals.md`, "API keys and tenants"): every
    /// `/v1/` request then needs a key, and mesh ids, jobs and idempotency keys are per tenant.
    /// Reloaded on SIGHUP and when the file changes. Without it there is one anonymous tenant.
    #[arg(long, env = "PDCMATCH_API_KEYS_FILE")]
    pub api_keys_file: Option<PathBuf>,
    /// Bytes of prepared shapes kept in Redis for all replicas (least recently used evicted
    /// first; 0: no shared cache). Only with `--redis-url`.
    #[arg(long, default_value_t = 512 << 20, env = "PDCMATCH_SHARED_CACHE_BYTES")]
    pub shared_cache_bytes: u64,
    /// Seconds after which a queued job whose replica stopped renewing its claim (it died) is
    /// taken by another replica. Only with `--redis-url`.
    #[arg(long, default_value_t = 30, env = "PDCMATCH_JOB_VISIBILITY_TIMEOUT_S")]
    pub job_visibility_timeout_s: u64,
    /// Starts of one job before it is failed as a poison pill (`job_retries_exhausted`).
    #[arg(long, default_value_t = 3, env = "PDCMATCH_JOB_MAX_ATTEMPTS")]
    pub job_max_attempts: u32,
    /// Log format: `json` (one object a line) or `text`.
    #[arg(long, default_value = "json", env = "PDCMATCH_LOG_FORMAT")]
    pub log_format: String,
}

/// The runtime subset of [`ServeArgs`] the router and workers need.
#[derive(Clone, Debug)]
pub struct ServerConfig {
    pub workers: usize,
    pub threads_per_worker: usize,
    pub queue_size: usize,
    pub body_limit: usize,
    pub max_vertices: usize,
    pub k: usize,
    pub max_k: usize,
    pub deadline: Duration,
    /// The shape cache's share of `--cache-bytes`.
    pub cache_bytes: u64,
    /// The learned method's feature cache's share (0 for other methods).
    pub feature_cache_bytes: u64,
    pub cache_dir: Option<PathBuf>,
    /// Bounds on uploaded meshes: quotas per tenant, the total, the expiry.
    pub meshes: super::mesh_quota::MeshLimits,
    pub max_finished_jobs: usize,
    pub max_inflight: usize,
    /// Prepare the tangent gradient operators (the axiomatic method's orientation term and
    /// DiffusionNet both need them).
    pub gradients: bool,
    /// The shared state backend; `None`: in memory.
    pub redis: Option<super::backend::RedisSettings>,
    /// The API keys file; `None`: no keys, one anonymous tenant.
    pub api_keys_file: Option<PathBuf>,
}

impl Default for ServerConfig {
    /// Small limits for tests and embedding: 2 workers, 4 queued, k = 20.
    fn default() -> Self {
        Self {
            workers: 2,
            threads_per_worker: 1,
            queue_size: 4,
            body_limit: 16 << 20,
            max_vertices: 50_000,
            k: 20,
            max_k: 100,
            deadline: Duration::from_secs(60),
            cache_bytes: 256 << 20,
            feature_cache_bytes: 0,
            cache_dir: None,
            meshes: super::mesh_quota::MeshLimits::unbounded(256),
            max_finished_jobs: 256,
            max_inflight: 256,
            gradients: true,
            redis: None,
            api_keys_file: None,
        }
    }
}

impl ServeArgs {
    /// The connection bounds of the listener.
    pub fn conn_limits(&self) -> super::listen::ConnLimits {
        super::listen::ConnLimits {
            header_timeout: Duration::from_secs(self.header_timeout_s.max(1)),
            idle_timeout: Duration::from_secs(self.idle_timeout_s.max(1)),
            body_timeout: Duration::from_secs(self.body_timeout_s.max(1)),
            max_connections: self.max_connections.max(1),
        }
    }

    /// Resolves the `0 = automatic` values against the machine's core count.
    pub fn to_config(&self) -> ServerConfig {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let workers = if self.workers == 0 {
            cores
        } else {
            self.workers
        };
        let threads_per_worker = if self.threads_per_worker == 0 {
            (cores / workers).max(1)
        } else {
            self.threads_per_worker
        };
        // One flag bounds both caches: the learned method's features get a quarter.
        let learned =
            parse_method(&self.method).is_ok_and(|m| m == crate::methods::Method::Learned);
        let feature_cache_bytes = if learned { self.cache_bytes / 4 } else { 0 };
        ServerConfig {
            workers,
            threads_per_worker,
            queue_size: self.queue_size,
            body_limit: self.body_limit,
            max_vertices: self.max_vertices,
            k: self.k,
            max_k: self.max_k.max(self.k),
            deadline: Duration::from_millis(self.deadline_ms.max(1)),
            cache_bytes: self.cache_bytes - feature_cache_bytes,
            feature_cache_bytes,
            cache_dir: self.cache_dir.clone(),
            meshes: super::mesh_quota::MeshLimits {
                max_meshes: self.max_meshes,
                tenant_max_meshes: self.tenant_max_meshes.max(1),
                tenant_max_bytes: self.tenant_max_mesh_bytes.max(1),
                ttl: (self.mesh_ttl_s > 0).then(|| Duration::from_secs(self.mesh_ttl_s)),
            },
            max_finished_jobs: self.max_finished_jobs,
            max_inflight: self.max_inflight.max(1),
            gradients: true,
            redis: self
                .redis_url
                .as_ref()
                .map(|url| super::backend::RedisSettings {
                    url: url.clone(),
                    prefix: self.redis_prefix.clone(),
                    timeout: Duration::from_millis(self.redis_timeout_ms.max(1)),
                    job_ttl: Duration::from_secs(self.job_ttl_s.max(1)),
                    shape_cache_bytes: self.shared_cache_bytes,
                    visibility_timeout: Duration::from_secs(self.job_visibility_timeout_s.max(1)),
                    max_attempts: self.job_max_attempts.max(1),
                }),
            api_keys_file: self.api_keys_file.clone(),
        }
    }
}

/// The method named by `--method`.
pub fn parse_method(name: &str) -> anyhow::Result<crate::methods::Method> {
    use clap::ValueEnum;
    crate::methods::Method::from_str(name, true)
        .map_err(|e| anyhow::anyhow!("unknown --method {name:?}: {e}"))
}
