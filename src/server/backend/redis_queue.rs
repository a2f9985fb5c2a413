//! The work queue of the shared backend: a Redis stream with one consumer group, so the
//! workers of every replica take jobs from one queue and a job whose replica died is run to
//! completion by another.
//!
//! Keys, under the prefix:
//! - `jobs:stream`: one entry (`job` = id) per accepted job, added in the script that creates
//!   the job record (so no record exists without its entry), read by group `workers`;
//! - `req:{id}`: the job's request (see [`crate::server::jobspec`]), with the job's TTL.
//!
//! A replica reads new entries (`XREADGROUP`, at most as many as it has free workers), renews
//! the claim of each running one (`XCLAIM ... JUSTID`, every third of the visibility timeout),
//! writes the outcome with the conditional `FINISH` script (the first completion wins), then
//! acknowledges and deletes the entry (`XACK`, `XDEL`). Entries idle past the visibility
//! timeout (their replica died or hung) are taken over with `XAUTOCLAIM`. Every start of a job
//! increments its `attempts`; past `--job-max-attempts` the job is failed, not run again.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use redis::Value;
use redis::aio::MultiplexedConnection;

use super::StateBackend;
use super::redis::RedisBackend;
use crate::server::error::AppError;
use crate::server::jobs::{JobOutcome, JobRecord};

const GROUP: &str = "workers";

/// Creates the job (and its Idempotency-Key, `SET NX`), its request and its stream entry, or
/// returns the job id of an existing key. KEYS: job, req, stream[, idem]; ARGV: id, ttl,
/// number of job field/value arguments, the job's fields and values, the request's.
const CREATE: &str = r"
if KEYS[4] then
  local existing = redis.call('GET', KEYS[4])
  if existing then return existing end
  redis.call('SET', KEYS[4], ARGV[1], 'EX', ARGV[2])
end
local n = tonumber(ARGV[3])
redis.call('HSET', KEYS[1], unpack(ARGV, 4, 3 + n))
redis.call('EXPIRE', KEYS[1], ARGV[2])
redis.call('HSET', KEYS[2], unpack(ARGV, 4 + n))
redis.call('EXPIRE', KEYS[2], ARGV[2])
redis.call('XADD', KEYS[3], '*', 'job', ARGV[1])
return false";

/// `{code, request}`: code -1, no such job; -2, already final; else the attempt number of this
/// start, with the job's stored request (fields and values; empty when it expired). KEYS: job,
/// req.
const START: &str = r"
local s = redis.call('HGET', KEYS[1], 'state')
if not s then return {-1, {}} end
if s == 'succeeded' or s == 'failed' or s == 'cancelled' then return {-2, {}} end
return {redis.call('HINCRBY', KEYS[1], 'attempts', 1), redis.call('HGETALL', KEYS[2])}";

/// Hands a taken entry back to the queue at once (a draining replica that will not run it):
/// acknowledged and deleted, and the job added again as a new entry, which any replica takes.
/// Only while this consumer still owns the entry (else it was reclaimed: 0). ARGV[4] = 1 when
/// the job was counted as started (`attempts`) but did no work: the start is uncounted. A job
/// left `running` by an interrupted run is `queued` again. KEYS: stream, job; ARGV: entry, job
/// id, consumer, started.
const RELEASE: &str = r"
local p = redis.call('XPENDING', KEYS[1], 'workers', ARGV[1], ARGV[1], 1, ARGV[3])
if #p == 0 then return 0 end
redis.call('XACK', KEYS[1], 'workers', ARGV[1])
redis.call('XDEL', KEYS[1], ARGV[1])
local s = redis.call('HGET', KEYS[2], 'state')
if not s then return 1 end
if ARGV[4] == '1' and tonumber(redis.call('HGET', KEYS[2], 'attempts') or '0') > 0 then
  redis.call('HINCRBY', KEYS[2], 'attempts', -1)
end
if s == 'running' then redis.call('HSET', KEYS[2], 'state', 'queued', 'stage', '', 'progress', '0') end
redis.call('XADD', KEYS[1], '*', 'job', ARGV[2])
return 1";

/// One stream entry: its id and the job it carries.
#[derive(Clone, Debug)]
pub struct Entry {
    pub entry: String,
    pub job: String,
}

/// What a replica may do with a job it took from the stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Start {
    /// The record is gone (expired, or lost with Redis's data): acknowledge and drop.
    Gone,
    /// Already final (e.g. cancelled while queued): acknowledge and drop.
    Final,
    /// Run it; this is start number `n` (1 the first time).
    Attempt(u32),
}

/// The queue of one replica (its consumer name is unique per process).
pub struct RedisQueue {
    backend: Arc<RedisBackend>,
    consumer: String,
    /// A connection of its own for blocking reads (they would stall the shared one).
    blocking: tokio::sync::Mutex<Option<MultiplexedConnection>>,
}

/// How long one blocking read waits for new entries.
pub const READ_BLOCK: Duration = Duration::from_millis(1000);

impl RedisQueue {
    pub fn new(backend: Arc<RedisBackend>) -> Self {
        Self {
            backend,
            consumer: format!("replica-{}", uuid::Uuid::new_v4().simple()),
            blocking: tokio::sync::Mutex::new(None),
        }
    }

    pub fn settings(&self) -> &super::RedisSettings {
        &self.backend.settings
    }

    fn stream(&self) -> String {
        format!("{}jobs:stream", self.backend.settings.prefix)
    }

    fn req_key(&self, id: &str) -> String {
        self.backend.key("req", id)
    }

    /// Creates a queued job for `request` (field/value pairs, see `jobspec`), or returns the
    /// job of `idempotency_key` (`false`: not new).
    pub async fn submit(
        &self,
        fingerprint: [u8; 32],
        idempotency_key: Option<&str>,
        request: Vec<(String, Vec<u8>)>,
    ) -> Result<(JobRecord, bool), AppError> {
        for _ in 0..3 {
            let job = JobRecord::new(fingerprint);
            let fields = super::redis::encode_job(&job);
            let mut keys = vec![
                self.backend.key("job", &job.id),
                self.req_key(&job.id),
                self.stream(),
            ];
            keys.extend(idempotency_key.map(|k| self.backend.idem_key(k)));
            let mut args = vec![
                job.id.clone().into_bytes(),
                self.backend.ttl_s().to_string().into_bytes(),
                fields.len().to_string().into_bytes(),
            ];
            args.extend(fields);
            for (f, v) in &request {
                args.push(f.clone().into_bytes());
                args.push(v.clone());
            }
            let existing: Option<String> = self
                .backend
                .script("queue job", CREATE, &keys, &args)
                .await?;
            let Some(existing) = existing else {
                return Ok((job, true));
            };
            if let Some(j) = self.backend.get_job(&existing).await? {
                j.check_fingerprint(&fingerprint)?;
                return Ok((j, false));
            }
            // The key outlived its job: free it and try again.
            self.backend
                .unlink_idem(idempotency_key.unwrap_or_default(), &existing)
                .await?;
        }
        Err(AppError::backend_unavailable(
            "the Idempotency-Key kept pointing at a vanished job; retry later",
        ))
    }

    /// Creates the stream and its group if missing (after a Redis that lost its data, too).
    pub async fn ensure_group(&self) -> Result<(), AppError> {
        let stream = self.stream();
        self.backend
            .bounded("queue group", |mut c| async move {
                let r = redis::cmd("XGROUP")
                    .arg("CREATE")
                    .arg(&stream)
                    .arg(GROUP)
                    .arg("0")
                    .arg("MKSTREAM")
                    .query_async::<()>(&mut c)
                    .await;
                match r {
                    Err(e) if e.code() == Some("BUSYGROUP") => Ok(()),
                    r => r,
                }
            })
            .await
    }

    /// Up to `count` new entries, waiting up to [`READ_BLOCK`] for one.
    pub async fn read_new(&self, count: usize) -> Result<Vec<Entry>, AppError> {
        let timeout = self.backend.settings.timeout;
        let mut slot = self.blocking.lock().await;
        if slot.is_none() {
            let config = redis::AsyncConnectionConfig::new()
                .set_connection_timeout(Some(timeout))
                .set_response_timeout(Some(READ_BLOCK + timeout));
            let c = tokio::time::timeout(
                timeout,
                self.backend
                    .client()
                    .get_multiplexed_async_connection_with_config(&config),
            )
            .await
            .map_err(|_| AppError::backend_unavailable("the queue could not connect to Redis"))?
            .map_err(|e| super::redis::unavailable("queue connect", &e))?;
            *slot = Some(c);
        }
        let Some(conn) = slot.as_mut() else {
            return Ok(Vec::new());
        };
        let started = std::time::Instant::now();
        let r: redis::RedisResult<Value> = redis::cmd("XREADGROUP")
            .arg("GROUP")
            .arg(GROUP)
            .arg(&self.consumer)
            .arg("COUNT")
            .arg(count.max(1))
            .arg("BLOCK")
            .arg(READ_BLOCK.as_millis() as u64)
            .arg("STREAMS")
            .arg(self.stream())
            .arg(">")
            .query_async(conn)
            .await;
        metrics::histogram!("pdcmatch_backend_request_duration_seconds", "op" => "queue read")
            .record(started.elapsed().as_secs_f64());
        match r {
            Ok(v) => Ok(match v {
                Value::Array(streams) => streams
                    .iter()
                    .filter_map(|s| match s {
                        Value::Array(pair) => pair.get(1).map(entries),
                        _ => None,
                    })
                    .flatten()
                    .collect(),
                _ => Vec::new(),
            }),
            Err(e) => {
                // A NOGROUP (Redis lost its data) or a broken connection: reconnect and
                // recreate the group on the next read.
                *slot = None;
                Err(super::redis::unavailable("queue read", &e))
            }
        }
    }

    /// Up to `count` entries whose claim was not renewed within the visibility timeout.
    pub async fn reclaim(&self, count: usize) -> Result<Vec<Entry>, AppError> {
        let (stream, consumer) = (self.stream(), self.consumer.clone());
        let idle = self.backend.settings.visibility_timeout.as_millis() as u64;
        let v: Value = self
            .backend
            .bounded("queue reclaim", |mut c| async move {
                redis::cmd("XAUTOCLAIM")
                    .arg(&stream)
                    .arg(GROUP)
                    .arg(&consumer)
                    .arg(idle)
                    .arg("0-0")
                    .arg("COUNT")
                    .arg(count.max(1))
                    .query_async(&mut c)
                    .await
            })
            .await?;
        let got = match &v {
            Value::Array(parts) => parts.get(1).map(entries).unwrap_or_default(),
            _ => Vec::new(),
        };
        if !got.is_empty() {
            metrics::counter!("pdcmatch_jobs_reclaimed_total").increment(got.len() as u64);
        }
        Ok(got)
    }

    /// Counts a start of the job (see [`Start`]) and, for an attempt, returns its stored
    /// request (`None`: expired or lost), in one round trip.
    pub async fn start(
        &self,
        job: &str,
    ) -> Result<(Start, Option<HashMap<String, Vec<u8>>>), AppError> {
        let keys = [self.backend.key("job", job), self.req_key(job)];
        let (n, request): (i64, HashMap<String, Vec<u8>>) = self
            .backend
            .script("queue start", START, &keys, &[])
            .await?;
        let start = match n {
            -1 => Start::Gone,
            -2 => Start::Final,
            n => Start::Attempt(u32::try_from(n).unwrap_or(u32::MAX)),
        };
        Ok((start, (!request.is_empty()).then_some(request)))
    }

    /// Renews this replica's claim of a running entry (resets its idle time).
    pub async fn touch(&self, entry: &str) -> Result<(), AppError> {
        let (stream, consumer) = (self.stream(), self.consumer.clone());
        self.backend
            .bounded("queue heartbeat", |mut c| async move {
                redis::cmd("XCLAIM")
                    .arg(&stream)
                    .arg(GROUP)
                    .arg(&consumer)
                    .arg(0)
                    .arg(entry)
                    .arg("JUSTID")
                    .query_async::<()>(&mut c)
                    .await
            })
            .await
    }

    /// Hands a taken entry back for any replica to take now (see [`RELEASE`]); `started`: its
    /// start was counted but the job did no work. `false`: the entry was no longer this
    /// replica's (another took it over).
    pub async fn release(&self, entry: &Entry, started: bool) -> Result<bool, AppError> {
        let keys = [self.stream(), self.backend.key("job", &entry.job)];
        let args = [
            entry.entry.clone().into_bytes(),
            entry.job.clone().into_bytes(),
            self.consumer.clone().into_bytes(),
            if started {
                b"1".to_vec()
            } else {
                b"0".to_vec()
            },
        ];
        let n: i64 = self
            .backend
            .script("queue release", RELEASE, &keys, &args)
            .await?;
        Ok(n == 1)
    }

    /// Writes the outcome of a taken entry's job (unless it is already final: `false`) and
    /// acknowledges and deletes the entry and its request, in one round trip.
    pub async fn finish(&self, entry: &Entry, outcome: &JobOutcome) -> Result<bool, AppError> {
        let mut args = self.backend.finish_args(&entry.job, outcome)?;
        args.push(GROUP.into());
        args.push(entry.entry.clone().into_bytes());
        let keys = [
            self.backend.key("job", &entry.job),
            self.stream(),
            self.req_key(&entry.job),
        ];
        let written: i64 = self
            .backend
            .script("finish job", super::redis::FINISH, &keys, &args)
            .await?;
        Ok(written == 1)
    }

    /// Acknowledges and deletes a handled entry and its request.
    pub async fn ack(&self, entry: &Entry) -> Result<(), AppError> {
        let (stream, req) = (self.stream(), self.req_key(&entry.job));
        self.backend
            .bounded("queue ack", |mut c| async move {
                redis::pipe()
                    .atomic()
                    .cmd("XACK")
                    .arg(&stream)
                    .arg(GROUP)
                    .arg(&entry.entry)
                    .ignore()
                    .cmd("XDEL")
                    .arg(&stream)
                    .arg(&entry.entry)
                    .ignore()
                    .cmd("DEL")
                    .arg(&req)
                    .ignore()
                    .query_async::<()>(&mut c)
                    .await
            })
            .await
    }

    /// `(waiting, pending)`: entries not yet taken by any replica, and taken but not yet
    /// acknowledged (running, or held by a replica that died).
    pub async fn stats(&self) -> Result<(u64, u64), AppError> {
        let stream = self.stream();
        let (len, pending): (u64, Value) = self
            .backend
            .bounded("queue stats", |mut c| async move {
                redis::pipe()
                    .cmd("XLEN")
                    .arg(&stream)
                    .cmd("XPENDING")
                    .arg(&stream)
                    .arg(GROUP)
                    .query_async(&mut c)
                    .await
            })
            .await?;
        let pending = match pending {
            Value::Array(v) => match v.first() {
                Some(Value::Int(n)) => u64::try_from(*n).unwrap_or(0),
                _ => 0,
            },
            _ => 0,
        };
        Ok((len.saturating_sub(pending), pending))
    }
}

/// The entries of an `XREADGROUP`/`XAUTOCLAIM` reply: `[[id, [field, value, ...]], ...]`
/// (an entry deleted meanwhile has no fields and is skipped).
fn entries(v: &Value) -> Vec<Entry> {
    let bytes = |v: &Value| match v {
        Value::BulkString(b) => String::from_utf8(b.clone()).ok(),
        Value::SimpleString(s) => Some(s.clone()),
        _ => None,
    };
    let Value::Array(items) = v else {
        return Vec::new();
    };
    items
        .iter()
        .filter_map(|item| {
            let Value::Array(pair) = item else {
                return None;
            };
            let entry = bytes(pair.first()?)?;
            let Value::Array(fields) = pair.get(1)? else {
                return None;
            };
            let job = fields
                .chunks_exact(2)
                .find(|kv| bytes(&kv[0]).as_deref() == Some("job"))
                .and_then(|kv| bytes(&kv[1]))?;
            Some(Entry { entry, job })
        })
        .collect()
}
