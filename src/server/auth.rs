//! API keys and tenants (`--api-keys-file`): who may call `/v1/`, as which tenant, and how
//! often.
//!
//! The keys file holds one tenant a line, the key itself never (only its blake3 digest):
//!
//! ```text
//! # tenant  key digest (printf %s "$KEY" | b3sum)          optional limits
//! acme      blake3:5b2f...64 hex digits...                   rate=20 burst=40 concurrency=4
//! lab       blake3:0c1d...
//! ```
//!
//! `rate` is requests per second (a token bucket of `burst` tokens, default `2 * rate`; with a
//! shared backend one bucket in Redis for all replicas, else one per replica), and
//! `concurrency` the requests of the tenant in flight at once on this replica; both unlimited
//! when absent. Several lines may name one tenant (key rotation). The file is read again on
//! SIGHUP and when its modification time changes; a file that no longer parses keeps the keys
//! in force and logs the line at fault (never a key or digest).
//!
//! A request to `/v1/` presents its key as `Authorization: Bearer KEY` or `X-API-Key: KEY`;
//! a missing or unknown key is `401 unauthorized`, a tenant over its limits `429
//! rate_limited` with `Retry-After`. Health, readiness, metrics, `/openapi.json` and the
//! viewer's static files stay open (probes and scrapers carry no key). Without the flag every
//! request is the anonymous tenant and nothing is checked.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant, SystemTime};

use axum::extract::{FromRequestParts, Request, State};
use axum::http::request::Parts;
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::backend::RateBuckets;
use super::error::AppError;

/// The caller a request acts for; handlers scope mesh ids, jobs and idempotency keys by it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Tenant(pub Arc<str>);

impl Tenant {
    /// Every request when no keys file is configured.
    pub fn anonymous() -> Self {
        Self(Arc::from(""))
    }

    pub fn is_anonymous(&self) -> bool {
        self.0.is_empty()
    }

    pub fn name(&self) -> &str {
        &self.0
    }
}

impl<S: Send + Sync> FromRequestParts<S> for Tenant {
    type Rejection = std::convert::Infallible;

    /// The tenant [`require_key`] authenticated, else the anonymous one.
    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        Ok(parts
            .extensions
            .get::<Tenant>()
            .cloned()
            .unwrap_or_else(Tenant::anonymous))
    }
}

/// One tenant's limits (per replica).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Limits {
    /// Requests per second (token refill rate); `None`: unlimited.
    pub rate: Option<f64>,
    /// Bucket size: the burst allowed above `rate`.
    pub burst: f64,
    /// Requests in flight at once; `None`: unlimited.
    pub concurrency: Option<usize>,
}

/// A parsed keys file: digest of a key → (tenant, limits).
#[derive(Debug, Default)]
pub struct KeyTable {
    by_digest: HashMap<[u8; 32], (Tenant, Limits)>,
}

/// Why a keys file cannot be used (the line number, never its content: it holds digests).
#[derive(Debug, thiserror::Error)]
pub enum KeysError {
    #[error("reading the API keys file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("API keys file line {line}: {what}")]
    Line { line: usize, what: String },
    #[error("the API keys file has no keys: every request would be refused")]
    Empty,
}

/// The blake3 digest of an API key, as the keys file stores it.
pub fn key_digest(key: &str) -> [u8; 32] {
    *blake3::hash(key.as_bytes()).as_bytes()
}

impl KeyTable {
    /// Parses the file format of the module docs.
    pub fn parse(text: &str) -> Result<Self, KeysError> {
        let mut by_digest = HashMap::new();
        for (i, raw) in text.lines().enumerate() {
            let line = i + 1;
            let err = |what: &str| KeysError::Line {
                line,
                what: what.to_string(),
            };
            let content = raw.split('#').next().unwrap_or_default().trim();
            if content.is_empty() {
                continue;
            }
            let mut words = content.split_whitespace();
            let (Some(tenant), Some(digest)) = (words.next(), words.next()) else {
                return Err(err(
                    "expected `TENANT blake3:HEX [rate=R] [burst=B] [concurrency=N]`",
                ));
            };
            let tenant_ok = tenant.len() <= 64
                && tenant
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"-_.".contains(&b));
            if !tenant_ok {
                return Err(err("a tenant is 1-64 of A-Z a-z 0-9 - _ ."));
            }
            let digest = digest
                .strip_prefix("blake3:")
                .and_then(crate::store::parse_key)
                .ok_or_else(|| err("the key digest must be `blake3:` and 64 hex digits"))?;
            let mut limits = Limits::default();
            let mut burst = None;
            for opt in words {
                let (name, value) = opt
                    .split_once('=')
                    .ok_or_else(|| err("options are `name=value`"))?;
                let number = value
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite() && *v > 0.0)
                    .ok_or_else(|| err(&format!("{name} must be a positive number")))?;
                match name {
                    "rate" => limits.rate = Some(number),
                    "burst" => burst = Some(number),
                    "concurrency" => limits.concurrency = Some(number.ceil() as usize),
                    _ => return Err(err("unknown option (rate, burst, concurrency)")),
                }
            }
            limits.burst = burst
                .unwrap_or_else(|| limits.rate.map_or(0.0, |r| 2.0 * r))
                .max(1.0);
            by_digest.insert(digest, (Tenant(Arc::from(tenant)), limits));
        }
        if by_digest.is_empty() {
            return Err(KeysError::Empty);
        }
        Ok(Self { by_digest })
    }

    pub fn load(path: &Path) -> Result<Self, KeysError> {
        let text = std::fs::read_to_string(path).map_err(|source| KeysError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text)
    }

    /// The tenant of `key`, if the file lists it.
    pub fn lookup(&self, key: &str) -> Option<&(Tenant, Limits)> {
        self.by_digest.get(&key_digest(key))
    }

    pub fn len(&self) -> usize {
        self.by_digest.len()
    }

    pub fn is_empty(&self) -> bool {
        self.by_digest.is_empty()
    }
}

/// A tenant's token bucket and in-flight slots on this replica.
struct Usage {
    tokens: f64,
    refilled: Instant,
    slots: Option<(usize, Arc<Semaphore>)>,
}

/// The keys in force, reloadable, and every tenant's usage.
pub struct Auth {
    path: PathBuf,
    table: RwLock<Arc<KeyTable>>,
    loaded_mtime: Mutex<Option<SystemTime>>,
    usage: Mutex<HashMap<Arc<str>, Usage>>,
    /// The cluster-wide buckets of the rate limits (`None`: this replica's own).
    shared: Option<Arc<dyn RateBuckets>>,
}

fn mtime(path: &Path) -> Option<SystemTime> {
    std::fs::metadata(path).and_then(|m| m.modified()).ok()
}

impl Auth {
    /// Loads `path`; an unusable file is a start-up error.
    pub fn open(path: &Path) -> Result<Self, KeysError> {
        let stamp = mtime(path);
        let table = KeyTable::load(path)?;
        Ok(Self {
            path: path.to_path_buf(),
            table: RwLock::new(Arc::new(table)),
            loaded_mtime: Mutex::new(stamp),
            usage: Mutex::new(HashMap::new()),
            shared: None,
        })
    }

    /// Takes rate-limit tokens from `shared` (the whole cluster's buckets) instead of this
    /// replica's; while it fails, this replica's own buckets apply.
    pub fn with_shared_rate(mut self, shared: Option<Arc<dyn RateBuckets>>) -> Self {
        self.shared = shared;
        self
    }

    fn table(&self) -> Arc<KeyTable> {
        self.table.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Reads the file again; on error the keys in force stay and the error is returned.
    pub fn reload(&self) -> Result<usize, KeysError> {
        let stamp = mtime(&self.path);
        let table = KeyTable::load(&self.path)?;
        let n = table.len();
        *self.table.write().unwrap_or_else(|p| p.into_inner()) = Arc::new(table);
        *self.loaded_mtime.lock().unwrap_or_else(|p| p.into_inner()) = stamp;
        Ok(n)
    }

    /// Reloads when the file's modification time differs from the loaded one.
    pub fn reload_if_changed(&self) {
        let now = mtime(&self.path);
        let loaded = *self.loaded_mtime.lock().unwrap_or_else(|p| p.into_inner());
        if now.is_some() && now != loaded {
            self.log_reload("modified");
        }
    }

    fn log_reload(&self, why: &str) {
        match self.reload() {
            Ok(n) => tracing::info!(keys = n, why, "API keys reloaded"),
            Err(e) => {
                tracing::error!(error = %e, why, "API keys not reloaded; the previous keys stay in force")
            }
        }
    }

    /// Watches the file (every `every`) and SIGHUP, reloading on either, until the process
    /// ends.
    pub fn spawn_watcher(self: &Arc<Self>, every: Duration) {
        let auth = self.clone();
        tokio::spawn(async move {
            #[cfg(unix)]
            let mut hup =
                tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()).ok();
            let mut tick = tokio::time::interval(every);
            loop {
                #[cfg(unix)]
                let hangup = async {
                    match hup.as_mut() {
                        Some(s) => {
                            s.recv().await;
                        }
                        None => std::future::pending::<()>().await,
                    }
                };
                #[cfg(not(unix))]
                let hangup = std::future::pending::<()>();
                tokio::select! {
                    _ = hangup => auth.log_reload("SIGHUP"),
                    _ = tick.tick() => auth.reload_if_changed(),
                }
            }
        });
    }

    /// Charges one request to `tenant` against its rate (unless `rate_taken`: the shared
    /// bucket did) and concurrency limits.
    fn admit(&self, tenant: &Tenant, limits: &Limits, rate_taken: bool) -> Admission {
        let mut usage = self.usage.lock().unwrap_or_else(|p| p.into_inner());
        let u = usage.entry(tenant.0.clone()).or_insert_with(|| Usage {
            tokens: limits.burst,
            refilled: Instant::now(),
            slots: None,
        });
        if let Some(rate) = limits.rate.filter(|_| !rate_taken) {
            let now = Instant::now();
            let dt = now.duration_since(u.refilled).as_secs_f64();
            u.tokens = (u.tokens + dt * rate).min(limits.burst);
            u.refilled = now;
            if u.tokens < 1.0 {
                let wait = ((1.0 - u.tokens) / rate).ceil().max(1.0) as u64;
                return Admission::RateLimited(wait);
            }
            u.tokens -= 1.0;
        }
        let Some(max) = limits.concurrency else {
            return Admission::Admitted(None);
        };
        // A reload may change the limit: a new semaphore from then on.
        if u.slots.as_ref().is_none_or(|(n, _)| *n != max) {
            u.slots = Some((max, Arc::new(Semaphore::new(max))));
        }
        let sem = u.slots.as_ref().map(|(_, s)| s.clone());
        match sem.map(Semaphore::try_acquire_owned) {
            Some(Ok(p)) => Admission::Admitted(Some(p)),
            _ => Admission::TooManyInFlight(max),
        }
    }
}

enum Admission {
    /// Go ahead, holding this slot (if the tenant has a concurrency limit) until the response.
    Admitted(Option<OwnedSemaphorePermit>),
    RateLimited(u64),
    TooManyInFlight(usize),
}

/// The key a request presents (`Authorization: Bearer` or `X-API-Key`).
fn presented_key(req: &Request) -> Option<&str> {
    let h = req.headers();
    if let Some(v) = h.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()) {
        let (scheme, rest) = v.trim().split_once(' ')?;
        return scheme.eq_ignore_ascii_case("bearer").then(|| rest.trim());
    }
    h.get("x-api-key")
        .and_then(|v| v.to_str().ok())
        .map(str::trim)
}

/// Whether `path` needs a key (the API); health, metrics, the spec and the viewer do not.
pub fn is_protected(path: &str) -> bool {
    path.starts_with("/v1/") || path == "/v1"
}

/// Middleware: authenticates `/v1/` requests against the keys in force, applies the tenant's
/// limits and records the [`Tenant`] for the handlers.
pub async fn require_key(
    State(auth): State<Option<Arc<Auth>>>,
    mut req: Request,
    next: Next,
) -> Response {
    let Some(auth) = auth.filter(|_| is_protected(req.uri().path())) else {
        return next.run(req).await;
    };
    let table = auth.table();
    let found = presented_key(&req).and_then(|k| table.lookup(k)).cloned();
    let Some((tenant, limits)) = found else {
        metrics::counter!("pdcmatch_rejected_requests_total", "reason" => "unauthorized")
            .increment(1);
        let why = if presented_key(&req).is_some() {
            "the API key is not valid"
        } else {
            "no API key: send `Authorization: Bearer KEY` or `X-API-Key: KEY`"
        };
        let mut res = AppError::new(StatusCode::UNAUTHORIZED, "unauthorized", why).into_response();
        res.headers_mut().insert(
            header::WWW_AUTHENTICATE,
            HeaderValue::from_static("Bearer realm=\"pdcmatch\""),
        );
        return res;
    };
    let rate_taken = match (&auth.shared, limits.rate) {
        (Some(buckets), Some(rate)) => {
            match buckets.take(tenant.name(), rate, limits.burst).await {
                Ok(0) => true,
                Ok(wait) => return over_rate(&tenant, &limits, wait),
                Err(e) => {
                    tracing::warn!(detail = %e.detail, "shared rate limit unavailable; this replica's bucket applies");
                    false
                }
            }
        }
        _ => false,
    };
    let permit = match auth.admit(&tenant, &limits, rate_taken) {
        Admission::Admitted(p) => p,
        Admission::RateLimited(wait) => return over_rate(&tenant, &limits, wait),
        Admission::TooManyInFlight(max) => {
            return too_many(
                &tenant,
                "concurrency",
                1,
                format!(
                    "tenant {} already has {max} requests in flight (its concurrency limit); retry \
             when one finishes",
                    tenant.name()
                ),
            );
        }
    };
    req.extensions_mut().insert(tenant);
    let res = next.run(req).await;
    drop(permit);
    res
}

fn over_rate(tenant: &Tenant, limits: &Limits, wait: u64) -> Response {
    let detail = format!(
        "tenant {} is over its rate of {} requests per second; retry after {wait} s",
        tenant.name(),
        limits.rate.unwrap_or_default()
    );
    too_many(tenant, "rate", wait, detail)
}

fn too_many(tenant: &Tenant, limit: &'static str, wait: u64, detail: String) -> Response {
    metrics::counter!("pdcmatch_rejected_requests_total", "reason" => "tenant_limit").increment(1);
    tracing::debug!(tenant = tenant.name(), limit, "tenant over its limit");
    let mut res =
        AppError::new(StatusCode::TOO_MANY_REQUESTS, "rate_limited", detail).into_response();
    res.headers_mut()
        .insert(header::RETRY_AFTER, HeaderValue::from(wait));
    res
}

#[cfg(test)]
mod tests {
    use super::*;

    fn digest_line(tenant: &str, key: &str, opts: &str) -> String {
        format!(
            "{tenant} blake3:{} {opts}\n",
            crate::store::key_hex(&key_digest(key))
        )
    }

    #[test]
    fn parses_keys_and_limits_and_refuses_bad_lines() {
        let text = format!(
            "# comment\n\n{}{}",
            digest_line("acme", "k1", "rate=2 concurrency=3"),
            digest_line("lab", "k2", "")
        );
        let t = KeyTable::parse(&text).unwrap();
        let (tenant, limits) = t.lookup("k1").unwrap();
        assert_eq!(tenant.name(), "acme");
        assert_eq!(limits.rate, Some(2.0));
        assert_eq!(limits.burst, 4.0);
        assert_eq!(limits.concurrency, Some(3));
        assert_eq!(t.lookup("k2").unwrap().1.rate, None);
        assert!(t.lookup("k3").is_none());
        for bad in [
            "acme",
            "acme sha256:00",
            "a/b blake3:00",
            &digest_line("x", "k", "fast=1"),
        ] {
            let e = KeyTable::parse(bad).unwrap_err().to_string();
            assert!(e.contains("line 1"), "{e}");
        }
        assert!(matches!(KeyTable::parse("# none\n"), Err(KeysError::Empty)));
    }
}
