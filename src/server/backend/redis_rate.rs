//! The cluster-wide token bucket of each tenant's rate limit (`rate=`/`burst=` in the API keys
//! file): one hash `rate:{tenant}` (`tokens`, `ts` in ms on Redis's clock) taken from by one
//! script per request, so N replicas give a tenant its rate once, not N times. The concurrency
//! limit stays per replica (it counts requests in flight in this process).

use super::redis::RedisBackend;
use super::{BoxFut, RateBuckets};
use crate::server::error::AppError;

/// KEYS: the bucket. ARGV: rate (tokens per second), burst. Returns 0 when a token was taken,
/// else the seconds until one is there (at least 1). The bucket expires once it would be full.
const TAKE: &str = r"
local t = redis.call('TIME')
local now = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
local rate = tonumber(ARGV[1])
local burst = tonumber(ARGV[2])
local h = redis.call('HMGET', KEYS[1], 'tokens', 'ts')
local tokens = tonumber(h[1]) or burst
local ts = tonumber(h[2]) or now
tokens = math.min(burst, tokens + math.max(0, now - ts) / 1000 * rate)
local wait = 0
if tokens < 1 then
  wait = math.max(1, math.ceil((1 - tokens) / rate))
else
  tokens = tokens - 1
end
redis.call('HSET', KEYS[1], 'tokens', string.format('%.6f', tokens), 'ts', string.format('%d', now))
redis.call('PEXPIRE', KEYS[1], math.ceil(burst / rate * 1000) + 1000)
return wait";

impl RateBuckets for RedisBackend {
    fn take<'a>(&'a self, tenant: &'a str, rate: f64, burst: f64) -> BoxFut<'a, u64> {
        Box::pin(async move {
            let args = [
                format!("{rate}").into_bytes(),
                format!("{burst}").into_bytes(),
            ];
            let wait: i64 = self
                .script("rate limit", TAKE, &[self.key("rate", tenant)], &args)
                .await?;
            u64::try_from(wait)
                .map_err(|_| AppError::internal(format!("rate script answered {wait}")))
        })
    }
}
