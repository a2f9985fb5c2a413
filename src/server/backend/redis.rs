//! The shared backend: job records, idempotency keys and uploaded meshes in Redis (or Valkey),
//! so every replica answers for every job and mesh.
//!
//! Keys, under the configured prefix (`pdcmatch:` by default):
//! - `job:{id}`: a hash (`state`, `stage`, `progress`, `created`/`started`/`finished` in ms,
//!   `cancel`, `fp`, `result` JSON, `error` JSON), expiring `--job-ttl-s` after its last write;
//! - `idem:{blake3(key)}`: the job id of an `Idempotency-Key`, set with `SET NX` semantics in
//!   the same script that creates the job, with the same TTL;
//! - `mesh:{id}`, the sorted set `meshes:expiry` and each owner's `owner:{tenant}:meshes`
//!   and `owner:{tenant}:bytes` (see `redis_meshes`).
//!
//! Every state transition is one Lua script, so it is atomic across replicas: a stage update or
//! a second completion of a job that is already final changes nothing. Every call is bounded by
//! `--redis-timeout-ms`; an unreachable Redis is `503 backend_unavailable` with `Retry-After`,
//! and the connection manager reconnects by itself once Redis is back.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use redis::aio::{ConnectionManager, ConnectionManagerConfig};
use redis::{FromRedisValue, Script};
use tokio::sync::OnceCell;

use super::{BoxFut, RedisSettings, StateBackend};
use crate::mesh::MeshReport;
use crate::server::error::{AppError, Problem};
use crate::server::jobs::{JobOutcome, JobRecord, JobResult, JobState};
use crate::server::meshes::StoredMesh;
use crate::server::time::{Timestamp, now};
use crate::store::{CanonicalMesh, ShapeKey, key_hex};

const CREATE_WITH_KEY: &str = r"
local existing = redis.call('GET', KEYS[1])
if existing then return existing end
redis.call('SET', KEYS[1], ARGV[1], 'EX', ARGV[2])
redis.call('HSET', KEYS[2], unpack(ARGV, 3))
redis.call('EXPIRE', KEYS[2], ARGV[2])
return false";

const STAGE: &str = r"
local s = redis.call('HGET', KEYS[1], 'state')
if s == 'queued' then
  redis.call('HSET', KEYS[1], 'state', 'running', 'started', ARGV[3])
  s = 'running'
end
if s == 'running' then redis.call('HSET', KEYS[1], 'stage', ARGV[1], 'progress', ARGV[2]) end
return 1";

/// Writes a job's outcome unless it is already final (1: written, 0: not). With KEYS[2] (the
/// stream) and KEYS[3] (the request), the queue entry ARGV[8] of group ARGV[7] is then
/// acknowledged and deleted with the request, whichever way: the job is final either way.
pub(super) const FINISH: &str = r"
local s = redis.call('HGET', KEYS[1], 'state')
local written = 0
if s and s ~= 'succeeded' and s ~= 'failed' and s ~= 'cancelled' then
  redis.call('HSET', KEYS[1], 'state', ARGV[1], 'finished', ARGV[2], 'stage', '')
  if ARGV[3] ~= '' then redis.call('HSET', KEYS[1], 'progress', ARGV[3]) end
  if ARGV[4] ~= '' then redis.call('HSET', KEYS[1], ARGV[4], ARGV[5]) end
  redis.call('EXPIRE', KEYS[1], ARGV[6])
  written = 1
end
if KEYS[2] then
  redis.call('XACK', KEYS[2], ARGV[7], ARGV[8])
  redis.call('XDEL', KEYS[2], ARGV[8])
  redis.call('DEL', KEYS[3])
end
return written";

const CANCEL: &str = r"
local s = redis.call('HGET', KEYS[1], 'state')
if not s then return 0 end
redis.call('HSET', KEYS[1], 'cancel', '1')
if s == 'queued' then redis.call('HSET', KEYS[1], 'state', 'cancelled', 'finished', ARGV[1]) end
return 1";

const UNLINK_KEY: &str = r"
if redis.call('GET', KEYS[1]) == ARGV[1] then redis.call('DEL', KEYS[1]) end
return 1";

const DISCARD: &str = r"
redis.call('DEL', KEYS[1])
if KEYS[2] and redis.call('GET', KEYS[2]) == ARGV[1] then redis.call('DEL', KEYS[2]) end
return 1";

/// Job records, idempotency keys and meshes in Redis.
pub struct RedisBackend {
    client: redis::Client,
    conn: OnceCell<ConnectionManager>,
    pub(super) settings: RedisSettings,
    pub(super) meshes: crate::server::mesh_quota::MeshLimits,
    pub(super) bodies: super::mesh_bodies::MeshBodies,
}

/// A Redis failure as the client sees it: 503 with `Retry-After`. The detail names the
/// operation and the error kind, never the URL (it may carry a password).
pub(super) fn unavailable(what: &str, e: &redis::RedisError) -> AppError {
    tracing::warn!(op = what, error = %e, "Redis call failed");
    metrics::counter!("pdcmatch_backend_errors_total", "op" => what.to_string()).increment(1);
    AppError::backend_unavailable(format!(
        "the state backend (Redis) failed during {what}: {:?}; retry later",
        e.kind()
    ))
}

impl RedisBackend {
    /// Parses the URL now; connects on first use (so the service starts, not ready, while
    /// Redis is still coming up).
    pub fn new(
        settings: RedisSettings,
        meshes: crate::server::mesh_quota::MeshLimits,
    ) -> anyhow::Result<Self> {
        let client = redis::Client::open(settings.url.as_str()).map_err(|e| {
            anyhow::anyhow!(
                "--redis-url / PDCMATCH_REDIS_URL is not a valid Redis URL ({:?}); expected \
                 redis://[user:password@]host:port[/db]",
                e.kind()
            )
        })?;
        Ok(Self {
            client,
            conn: OnceCell::new(),
            settings,
            meshes,
            bodies: super::mesh_bodies::MeshBodies::new(super::mesh_bodies::MAX_BYTES),
        })
    }

    /// The client, for connections of their own (the queue's blocking reads).
    pub(super) fn client(&self) -> &redis::Client {
        &self.client
    }

    pub(super) fn key(&self, kind: &str, id: &str) -> String {
        format!("{}{kind}:{id}", self.settings.prefix)
    }

    pub(super) fn idem_key(&self, key: &str) -> String {
        let h = blake3::hash(key.as_bytes());
        self.key("idem", &h.to_hex())
    }

    pub(super) fn ttl_s(&self) -> u64 {
        self.settings.job_ttl.as_secs().max(1)
    }

    async fn conn(&self) -> Result<ConnectionManager, AppError> {
        let t = self.settings.timeout;
        let c = self
            .conn
            .get_or_try_init(|| async {
                let config = ConnectionManagerConfig::new()
                    .set_connection_timeout(Some(t))
                    .set_response_timeout(Some(t))
                    .set_number_of_retries(2)
                    .set_max_delay(Duration::from_millis(500));
                ConnectionManager::new_lazy_with_config(self.client.clone(), config)
            })
            .await
            .map_err(|e| unavailable("connect", &e))?;
        Ok(c.clone())
    }

    /// The `FINISH` script's first six arguments for `outcome` of job `id`.
    pub(super) fn finish_args(
        &self,
        id: &str,
        outcome: &JobOutcome,
    ) -> Result<Vec<Vec<u8>>, AppError> {
        let state = outcome.state().label();
        let (progress, field, payload) = match outcome {
            JobOutcome::Succeeded(r) => {
                let json = serde_json::to_vec(r.as_ref()).map_err(|e| {
                    AppError::internal(format!("serializing the result of job {id}: {e}"))
                })?;
                ("1", "result", json)
            }
            JobOutcome::Failed(p) => (
                "",
                "error",
                serde_json::to_vec(p).map_err(|e| AppError::internal(e.to_string()))?,
            ),
            JobOutcome::Cancelled => ("", "", Vec::new()),
        };
        Ok(vec![
            state.into(),
            now().0.to_string().into(),
            progress.into(),
            field.into(),
            payload,
            self.ttl_s().to_string().into(),
        ])
    }

    /// Runs one command or script under the timeout.
    pub(super) async fn bounded<T, F, Fut>(&self, what: &str, f: F) -> Result<T, AppError>
    where
        F: FnOnce(ConnectionManager) -> Fut,
        Fut: Future<Output = redis::RedisResult<T>> + Send,
    {
        let t = self.settings.timeout;
        let started = std::time::Instant::now();
        let run = async {
            let c = self.conn().await?;
            f(c).await.map_err(|e| unavailable(what, &e))
        };
        let out = tokio::time::timeout(t, run).await;
        let took = started.elapsed();
        metrics::histogram!("pdcmatch_backend_request_duration_seconds", "op" => what.to_string())
            .record(took.as_secs_f64());
        crate::server::state_clock::StateClock::charge(took);
        match out {
            Ok(r) => r,
            Err(_) => {
                metrics::counter!("pdcmatch_backend_errors_total", "op" => what.to_string())
                    .increment(1);
                Err(AppError::backend_unavailable(format!(
                    "the state backend (Redis) did not answer {what} within {} ms; retry later",
                    t.as_millis()
                )))
            }
        }
    }

    pub(super) async fn script<T: FromRedisValue + Send>(
        &self,
        what: &str,
        src: &str,
        keys: &[String],
        args: &[Vec<u8>],
    ) -> Result<T, AppError> {
        let script = Script::new(src);
        self.bounded(what, |mut c| async move {
            let mut inv = script.prepare_invoke();
            for k in keys {
                inv.key(k);
            }
            for a in args {
                inv.arg(a.as_slice());
            }
            inv.invoke_async(&mut c).await
        })
        .await
    }

    pub(super) async fn hgetall(
        &self,
        what: &str,
        key: &str,
    ) -> Result<HashMap<String, Vec<u8>>, AppError> {
        self.bounded(what, |mut c| async move {
            redis::cmd("HGETALL").arg(key).query_async(&mut c).await
        })
        .await
    }

    /// Frees `key` if it still names `job` (a job that vanished before its key).
    pub(super) async fn unlink_idem(&self, key: &str, job: &str) -> Result<(), AppError> {
        let _: i64 = self
            .script(
                "create job",
                UNLINK_KEY,
                &[self.idem_key(key)],
                &[job.as_bytes().to_vec()],
            )
            .await?;
        Ok(())
    }

    async fn job(&self, id: &str) -> Result<Option<JobRecord>, AppError> {
        let h = self.hgetall("get job", &self.key("job", id)).await?;
        if h.is_empty() {
            return Ok(None);
        }
        decode_job(id, &h).map(Some)
    }

    async fn create(
        &self,
        fingerprint: [u8; 32],
        idem: Option<&str>,
    ) -> Result<(JobRecord, bool), AppError> {
        for _ in 0..3 {
            let job = JobRecord::new(fingerprint);
            let jk = self.key("job", &job.id);
            let mut args = vec![job.id.clone().into_bytes(), self.ttl_s().to_string().into()];
            args.extend(encode_job(&job));
            let Some(key) = idem else {
                let fields = args.split_off(2);
                let ttl = self.ttl_s();
                self.bounded("create job", |mut c| async move {
                    let mut p = redis::pipe();
                    p.atomic().cmd("HSET").arg(&jk);
                    for f in &fields {
                        p.arg(f.as_slice());
                    }
                    p.ignore().cmd("EXPIRE").arg(&jk).arg(ttl).ignore();
                    p.query_async::<()>(&mut c).await
                })
                .await?;
                return Ok((job, true));
            };
            let keys = [self.idem_key(key), jk];
            let existing: Option<String> = self
                .script("create job", CREATE_WITH_KEY, &keys, &args)
                .await?;
            let Some(existing) = existing else {
                return Ok((job, true));
            };
            if let Some(j) = self.job(&existing).await? {
                j.check_fingerprint(&fingerprint)?;
                return Ok((j, false));
            }
            // The key outlived its job (expired or discarded): free it and try again.
            self.unlink_idem(key, &existing).await?;
        }
        Err(AppError::backend_unavailable(
            "the Idempotency-Key kept pointing at a vanished job; retry later",
        ))
    }
}

fn text(h: &HashMap<String, Vec<u8>>, f: &str) -> Option<String> {
    h.get(f)
        .and_then(|v| String::from_utf8(v.clone()).ok())
        .filter(|s| !s.is_empty())
}

fn millis(h: &HashMap<String, Vec<u8>>, f: &str) -> Option<Timestamp> {
    text(h, f).and_then(|s| s.parse().ok()).map(Timestamp)
}

pub(super) fn damaged(what: &str, id: &str, why: impl std::fmt::Display) -> AppError {
    AppError::internal(format!(
        "the stored {what} {id} is damaged ({why}); delete it and submit it again"
    ))
}

pub(super) fn encode_job(j: &JobRecord) -> Vec<Vec<u8>> {
    let opt = |t: Option<Timestamp>| t.map_or(String::new(), |t| t.0.to_string());
    [
        ("id", j.id.clone()),
        ("fp", key_hex(&j.fingerprint)),
        ("state", j.state.label().to_string()),
        ("stage", j.stage.clone().unwrap_or_default()),
        ("progress", j.progress.to_string()),
        ("created", j.created.0.to_string()),
        ("started", opt(j.started)),
        ("finished", opt(j.finished)),
        (
            "cancel",
            if j.cancel_requested { "1" } else { "0" }.to_string(),
        ),
    ]
    .into_iter()
    .flat_map(|(k, v)| [k.as_bytes().to_vec(), v.into_bytes()])
    .collect()
}

fn decode_job(id: &str, h: &HashMap<String, Vec<u8>>) -> Result<JobRecord, AppError> {
    let bad = |why: &str| damaged("job", id, why);
    let state = text(h, "state")
        .and_then(|s| JobState::from_label(&s))
        .ok_or_else(|| bad("no valid state"))?;
    let fingerprint = text(h, "fp")
        .and_then(|s| crate::store::parse_key(&s))
        .ok_or_else(|| bad("no valid fingerprint"))?;
    let result = match h.get("result").filter(|v| !v.is_empty()) {
        Some(v) => Some(JobResult::Json(Arc::new(
            serde_json::from_slice(v).map_err(|e| bad(&format!("result: {e}")))?,
        ))),
        None => None,
    };
    let error: Option<Problem> = match h.get("error").filter(|v| !v.is_empty()) {
        Some(v) => Some(serde_json::from_slice(v).map_err(|e| bad(&format!("error: {e}")))?),
        None => None,
    };
    Ok(JobRecord {
        id: id.to_string(),
        fingerprint,
        state,
        stage: text(h, "stage"),
        progress: text(h, "progress")
            .and_then(|s| s.parse().ok())
            .unwrap_or(0.0),
        created: millis(h, "created").unwrap_or(Timestamp(0)),
        started: millis(h, "started"),
        finished: millis(h, "finished"),
        cancel_requested: text(h, "cancel").as_deref() == Some("1"),
        result,
        error,
    })
}

impl StateBackend for RedisBackend {
    fn kind(&self) -> &'static str {
        "redis"
    }

    fn shared(&self) -> bool {
        true
    }

    fn ping(&self) -> BoxFut<'_, ()> {
        Box::pin(self.bounded("ping", |mut c| async move {
            redis::cmd("PING").query_async::<()>(&mut c).await
        }))
    }

    fn insert_mesh<'a>(
        &'a self,
        owner: &'a str,
        key: ShapeKey,
        mesh: CanonicalMesh,
        k: usize,
    ) -> BoxFut<'a, (Arc<StoredMesh>, bool)> {
        Box::pin(self.insert_mesh_impl(owner, key, mesh, k))
    }

    fn get_mesh<'a>(&'a self, id: &'a str) -> BoxFut<'a, Option<Arc<StoredMesh>>> {
        Box::pin(self.get_mesh_impl(id))
    }

    fn finish_mesh<'a>(
        &'a self,
        entry: &'a StoredMesh,
        outcome: Result<MeshReport, AppError>,
    ) -> BoxFut<'a, ()> {
        Box::pin(self.finish_mesh_impl(entry, outcome))
    }

    fn remove_mesh<'a>(&'a self, id: &'a str) -> BoxFut<'a, Option<ShapeKey>> {
        Box::pin(self.remove_mesh_impl(id))
    }

    fn mesh_count(&self) -> BoxFut<'_, usize> {
        Box::pin(self.mesh_count_impl())
    }

    fn create_job<'a>(
        &'a self,
        fingerprint: [u8; 32],
        idempotency_key: Option<&'a str>,
    ) -> BoxFut<'a, (JobRecord, bool)> {
        Box::pin(self.create(fingerprint, idempotency_key))
    }

    fn get_job<'a>(&'a self, id: &'a str) -> BoxFut<'a, Option<JobRecord>> {
        Box::pin(self.job(id))
    }

    fn set_job_stage<'a>(&'a self, id: &'a str, stage: &'a str, progress: f64) -> BoxFut<'a, ()> {
        Box::pin(async move {
            let args: [Vec<u8>; 3] = [
                stage.into(),
                progress.to_string().into(),
                now().0.to_string().into(),
            ];
            let _: i64 = self
                .script("job stage", STAGE, &[self.key("job", id)], &args)
                .await?;
            Ok(())
        })
    }

    fn finish_job<'a>(&'a self, id: &'a str, outcome: JobOutcome) -> BoxFut<'a, bool> {
        Box::pin(async move {
            let args = self.finish_args(id, &outcome)?;
            let written: i64 = self
                .script("finish job", FINISH, &[self.key("job", id)], &args)
                .await?;
            Ok(written == 1)
        })
    }

    fn cancel_job<'a>(&'a self, id: &'a str) -> BoxFut<'a, Option<JobRecord>> {
        Box::pin(async move {
            let args = [now().0.to_string().into_bytes()];
            let found: i64 = self
                .script("cancel job", CANCEL, &[self.key("job", id)], &args)
                .await?;
            if found == 0 {
                return Ok(None);
            }
            self.job(id).await
        })
    }

    fn cancel_requested<'a>(&'a self, id: &'a str) -> BoxFut<'a, bool> {
        Box::pin(async move {
            let key = self.key("job", id);
            let v: Option<String> = self
                .bounded("job cancel flag", |mut c| async move {
                    redis::cmd("HGET")
                        .arg(&key)
                        .arg("cancel")
                        .query_async(&mut c)
                        .await
                })
                .await?;
            Ok(v.is_none_or(|v| v == "1"))
        })
    }

    fn discard_job<'a>(&'a self, id: &'a str, key: Option<&'a str>) -> BoxFut<'a, ()> {
        Box::pin(async move {
            let mut keys = vec![self.key("job", id)];
            keys.extend(key.map(|k| self.idem_key(k)));
            let _: i64 = self
                .script("discard job", DISCARD, &keys, &[id.as_bytes().to_vec()])
                .await?;
            Ok(())
        })
    }

    fn job_counts(&self) -> BoxFut<'_, Option<HashMap<JobState, usize>>> {
        // Counting would scan every key of every replica; not at each scrape.
        Box::pin(std::future::ready(Ok(None)))
    }
}
