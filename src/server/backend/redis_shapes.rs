//! The shared tier of the prepared-shape cache ([`SharedTier`]) in Redis: a template prepared
//! by one replica is loaded, not recomputed, by the others.
//!
//! Keys, under the prefix:
//! - `shape:{format}:{version}:{key}`: the entry bytes of [`crate::store::disk::encode_entry`]
//!   (safetensors; format tag, shape key and blake3 checksum in its metadata). The format tag
//!   and the crate version are in the key, so a replica of another build never reads this
//!   build's entries; the metadata is checked again on load, so a damaged or foreign entry
//!   under the key is dropped and recomputed, never used;
//! - `shapes:lru`: a sorted set of entry keys by last use (ms), and `shapes:bytes`: the bytes
//!   of all entries. Each store evicts least recently used entries until the total is under
//!   `--shared-cache-bytes`, in the same script. Redis's own `maxmemory` is no bound here: the
//!   Redis is shared with jobs and meshes, whose eviction would lose accepted work.
//!
//! The scripts touch the entry keys they find in `shapes:lru`, so this tier needs a single
//! Redis (or a Valkey/Redis primary), not Redis Cluster.

use std::sync::Arc;

use super::redis::RedisBackend;
use crate::store::disk::FORMAT;
use crate::store::{ShapeKey, SharedTier, key_hex};

/// Stores ARGV[1] under KEYS[1] (last use ARGV[2] ms), then evicts the least recently used
/// entries while the total exceeds ARGV[3] bytes; returns the number evicted.
const STORE: &str = r"
local old = redis.call('STRLEN', KEYS[1])
redis.call('SET', KEYS[1], ARGV[1])
redis.call('ZADD', KEYS[2], ARGV[2], KEYS[1])
local total = redis.call('INCRBY', KEYS[3], string.len(ARGV[1]) - old)
local evicted = 0
while total > tonumber(ARGV[3]) do
  local oldest = redis.call('ZRANGE', KEYS[2], 0, 0)
  if #oldest == 0 then
    redis.call('SET', KEYS[3], 0)
    break
  end
  local n = redis.call('STRLEN', oldest[1])
  redis.call('DEL', oldest[1])
  redis.call('ZREM', KEYS[2], oldest[1])
  total = redis.call('DECRBY', KEYS[3], n)
  evicted = evicted + 1
end
return evicted";

/// The entry, its last use set to ARGV[1]; an entry evicted behind the index's back (a
/// `FLUSHDB`, `maxmemory`) is dropped from it.
const LOAD: &str = r"
local v = redis.call('GET', KEYS[1])
if v then
  redis.call('ZADD', KEYS[2], 'XX', ARGV[1], KEYS[1])
elseif redis.call('ZREM', KEYS[2], KEYS[1]) == 1 then
  redis.call('SET', KEYS[3], 0)
end
return v";

const DISCARD: &str = r"
local n = redis.call('STRLEN', KEYS[1])
redis.call('DEL', KEYS[1])
if redis.call('ZREM', KEYS[2], KEYS[1]) == 1 then redis.call('DECRBY', KEYS[3], n) end
return 1";

/// The Redis tier, called from worker threads (blocking on the service's runtime).
pub struct RedisShapes {
    backend: Arc<RedisBackend>,
    rt: tokio::runtime::Handle,
    max_bytes: u64,
}

impl RedisShapes {
    /// A tier of at most `max_bytes` in `backend`'s Redis; `rt` must be a multi-threaded
    /// runtime (the workers block on it).
    pub fn new(backend: Arc<RedisBackend>, rt: tokio::runtime::Handle, max_bytes: u64) -> Self {
        Self {
            backend,
            rt,
            max_bytes,
        }
    }

    /// `[entry key, lru index, byte total]` of `key`.
    fn keys(&self, key: &ShapeKey) -> [String; 3] {
        let p = &self.backend.settings.prefix;
        [
            Self::entry_key(p, key),
            format!("{p}shapes:lru"),
            format!("{p}shapes:bytes"),
        ]
    }

    /// The Redis key of `key`'s entry (tests corrupt it on purpose).
    pub fn entry_key(prefix: &str, key: &ShapeKey) -> String {
        format!(
            "{prefix}shape:{FORMAT}:{}:{}",
            env!("CARGO_PKG_VERSION"),
            key_hex(key)
        )
    }

    fn outcome(result: &'static str) {
        metrics::counter!("pdcmatch_shared_cache_requests_total", "result" => result).increment(1);
    }
}

fn now_ms() -> Vec<u8> {
    crate::server::time::now().0.to_string().into_bytes()
}

impl SharedTier for RedisShapes {
    fn load(&self, key: &ShapeKey) -> Option<Vec<u8>> {
        let keys = self.keys(key);
        let got: Result<Option<Vec<u8>>, _> =
            self.rt.block_on(
                self.backend
                    .script("shared cache load", LOAD, &keys, &[now_ms()]),
            );
        match got {
            Ok(Some(v)) => {
                Self::outcome("hit");
                Some(v)
            }
            Ok(None) => {
                Self::outcome("miss");
                None
            }
            Err(_) => {
                Self::outcome("error");
                None
            }
        }
    }

    fn store(&self, key: &ShapeKey, entry: Vec<u8>) {
        if entry.len() as u64 > self.max_bytes {
            return;
        }
        let keys = self.keys(key);
        let args = [entry, now_ms(), self.max_bytes.to_string().into_bytes()];
        let evicted: Result<i64, _> =
            self.rt.block_on(
                self.backend
                    .script("shared cache store", STORE, &keys, &args),
            );
        if let Ok(n) = evicted
            && n > 0
        {
            metrics::counter!("pdcmatch_shared_cache_evictions_total").increment(n as u64);
        }
    }

    fn discard(&self, key: &ShapeKey) {
        let keys = self.keys(key);
        let _: Result<i64, _> =
            self.rt.block_on(
                self.backend
                    .script("shared cache discard", DISCARD, &keys, &[]),
            );
    }
}
