//! API keys and tenants (`--api-keys-file`): a missing or wrong key is 401, health and metrics
//! stay open, one tenant can neither read, match with nor delete another's mesh or job (404,
//! as for an id that does not exist), idempotency keys are per tenant, limits answer 429 with
//! `Retry-After`, and a rewritten keys file takes effect. The cross-tenant checks run on the
//! in-memory backend and on Redis.

mod common;
mod redis_support;
mod support;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use pdcmatch::matcher::Matcher;
use pdcmatch::server::auth::key_digest;
use pdcmatch::server::backend::RedisSettings;
use pdcmatch::server::{AppState, ServerConfig, app};
use pdcmatch::store::key_hex;
use serde_json::{Value, json};
use support::*;
use tower::ServiceExt;

/// A keys file in a fresh temporary directory: `(tenant, key, options)` per line.
fn keys_file(entries: &[(&str, &str, &str)]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pdcm-keys-{}", uuid::Uuid::new_v4()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("api-keys");
    write_keys(&path, entries);
    path
}

fn write_keys(path: &std::path::Path, entries: &[(&str, &str, &str)]) {
    let mut text = String::from("# tenant  digest  limits\n");
    for (tenant, key, opts) in entries {
        text.push_str(&format!(
            "{tenant} blake3:{} {opts}\n",
            key_hex(&key_digest(key))
        ));
    }
    std::fs::write(path, text).unwrap();
}

async fn call(
    state: &AppState,
    method: &str,
    uri: &str,
    key: Option<&str>,
    body: Option<&Value>,
    extra: &[(&str, &str)],
) -> (StatusCode, axum::http::HeaderMap, Value) {
    let mut req = Request::builder().method(method).uri(uri);
    if let Some(k) = key {
        req = req.header(header::AUTHORIZATION, format!("Bearer {k}"));
    }
    for (n, v) in extra {
        req = req.header(*n, *v);
    }
    let req = match body {
        Some(b) => req
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(b.to_string())),
        None => req.body(Body::empty()),
    }
    .unwrap();
    let res = app(state.clone()).oneshot(req).await.unwrap();
    let (parts, body) = res.into_parts();
    let bytes = axum::body::to_bytes(body, usize::MAX).await.unwrap();
    let v = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
    (parts.status, parts.headers, v)
}

/// Every cross-tenant access is a 404; the owner's still works.
async fn cross_tenant_checks(state: &AppState) {
    let (a, b) = (Some("key-a"), Some("key-b"));
    let m = json_mesh(&shape(12, 6, 0.2));

    // A mesh of tenant A.
    let (s, _, v) = call(state, "POST", "/v1/meshes", a, Some(&m), &[]).await;
    assert!(s.is_success(), "{s} {v}");
    let id = v["mesh_id"].as_str().unwrap().to_string();
    for (method, uri) in [
        ("GET", format!("/v1/meshes/{id}")),
        ("GET", format!("/v1/meshes/{id}/geometry")),
        ("DELETE", format!("/v1/meshes/{id}")),
    ] {
        let (s, _, v) = call(state, method, &uri, b, None, &[]).await;
        assert_eq!(s, StatusCode::NOT_FOUND, "{method} {uri} by B: {v}");
        assert_eq!(v["code"], "not_found");
    }
    let by_id = json!({"source": {"mesh_id": id}, "target": m});
    let (s, _, v) = call(state, "POST", "/v1/match", b, Some(&by_id), &[]).await;
    assert_eq!(s, StatusCode::NOT_FOUND, "match by A's id as B: {v}");
    let (s, _, v) = call(state, "POST", "/v1/jobs", b, Some(&by_id), &[]).await;
    assert_eq!(s, StatusCode::NOT_FOUND, "job on A's id as B: {v}");
    let (s, _, v) = call(state, "GET", &format!("/v1/meshes/{id}"), a, None, &[]).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["mesh_id"], id.as_str());

    // B uploads the same content: the same content id, B's own entry; B's delete leaves A's.
    let (s, _, v) = call(state, "POST", "/v1/meshes", b, Some(&m), &[]).await;
    assert!(s.is_success(), "{v}");
    assert_eq!(v["mesh_id"], id.as_str());
    let (s, _, _) = call(state, "DELETE", &format!("/v1/meshes/{id}"), b, None, &[]).await;
    assert_eq!(s, StatusCode::NO_CONTENT);
    let (s, _, _) = call(state, "GET", &format!("/v1/meshes/{id}"), a, None, &[]).await;
    assert_eq!(s, StatusCode::OK, "B's delete removed A's mesh");
    let (s, _, v) = call(state, "POST", "/v1/match", a, Some(&by_id), &[]).await;
    assert_eq!(s, StatusCode::OK, "A's match by id after B's delete: {v}");

    // A job of tenant A.
    let req = json!({"source": m, "target": m});
    let idem = [("idempotency-key", "same-key")];
    let (s, headers, v) = call(state, "POST", "/v1/jobs", a, Some(&req), &idem).await;
    assert_eq!(s, StatusCode::ACCEPTED, "{v}");
    let job = v["id"].as_str().unwrap().to_string();
    assert_eq!(
        headers[header::LOCATION],
        format!("/v1/jobs/{job}").as_str()
    );
    let backend_id = job.split('.').next().unwrap().to_string();
    for uri in [format!("/v1/jobs/{job}"), format!("/v1/jobs/{backend_id}")] {
        for method in ["GET", "DELETE"] {
            let (s, _, v) = call(state, method, &uri, b, None, &[]).await;
            assert_eq!(s, StatusCode::NOT_FOUND, "{method} {uri} by B: {v}");
        }
    }
    let (s, _, v) = call(state, "GET", &format!("/v1/jobs/{job}"), a, None, &[]).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["id"], job.as_str());
    assert_ne!(v["status"], "cancelled", "B's DELETE cancelled A's job");

    // The same Idempotency-Key and body from B is B's own, new job; from A, A's job again.
    let (s, _, v) = call(state, "POST", "/v1/jobs", b, Some(&req), &idem).await;
    assert_eq!(s, StatusCode::ACCEPTED, "B's first use of the key: {v}");
    assert_ne!(v["id"], job.as_str());
    let (s, _, v) = call(state, "POST", "/v1/jobs", a, Some(&req), &idem).await;
    assert_eq!(s, StatusCode::OK, "A's retry: {v}");
    assert_eq!(v["id"], job.as_str());
}

fn tenants_config(keys: PathBuf) -> ServerConfig {
    ServerConfig {
        api_keys_file: Some(keys),
        ..config()
    }
}

fn two_tenants() -> PathBuf {
    keys_file(&[("a", "key-a", ""), ("b", "key-b", "")])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keys_are_required_and_tenants_are_isolated_in_memory() {
    let state = ready_state(tenants_config(two_tenants()), default_method()).await;
    // No key, a wrong key, a malformed header: 401 problems naming the fix.
    for (key, extra) in [
        (None, vec![]),
        (Some("nope"), vec![]),
        (None, vec![("authorization", "Basic a2V5LWE=")]),
    ] {
        let (s, headers, v) = call(&state, "GET", "/v1/jobs/x", key, None, &extra).await;
        assert_eq!(s, StatusCode::UNAUTHORIZED, "{v}");
        assert_eq!(v["code"], "unauthorized");
        assert!(headers.contains_key(header::WWW_AUTHENTICATE));
        assert!(!v.to_string().contains("key-a"));
    }
    // X-API-Key works as well as Bearer.
    let (s, _, _) = call(
        &state,
        "GET",
        "/v1/jobs/x",
        None,
        None,
        &[("x-api-key", "key-a")],
    )
    .await;
    assert_eq!(s, StatusCode::NOT_FOUND);
    // Probes and scrapers carry no key.
    for path in [
        "/health/live",
        "/health/ready",
        "/v2/health/ready",
        "/metrics",
        "/openapi.json",
    ] {
        let (s, _, _) = call(&state, "GET", path, None, None, &[]).await;
        assert_eq!(s, StatusCode::OK, "{path}");
    }
    cross_tenant_checks(&state).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tenants_are_isolated_on_redis() {
    let Some(redis) = redis_support::Redis::start("tenants_are_isolated_on_redis") else {
        return;
    };
    let config = ServerConfig {
        redis: Some(RedisSettings {
            prefix: "pdcmatch-tenants:".into(),
            timeout: Duration::from_millis(500),
            job_ttl: Duration::from_secs(600),
            ..RedisSettings::new(redis.url())
        }),
        ..tenants_config(two_tenants())
    };
    let state = ready_state(config, default_method()).await;
    cross_tenant_checks(&state).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn limits_answer_429_and_a_rewritten_file_takes_effect() {
    let slow = SlowMatcher::new(Duration::from_secs(3));
    let keys = keys_file(&[
        ("burst", "key-r", "rate=0.01 burst=2"),
        ("single", "key-c", "concurrency=1"),
    ]);
    let state = ready_state(
        tenants_config(keys.clone()),
        slow.clone() as Arc<dyn Matcher>,
    )
    .await;
    // Rate: two requests of burst, then 429 with a Retry-After.
    for _ in 0..2 {
        let (s, _, _) = call(&state, "GET", "/v1/jobs/x", Some("key-r"), None, &[]).await;
        assert_eq!(s, StatusCode::NOT_FOUND);
    }
    let (s, headers, v) = call(&state, "GET", "/v1/jobs/x", Some("key-r"), None, &[]).await;
    assert_eq!(s, StatusCode::TOO_MANY_REQUESTS, "{v}");
    assert_eq!(v["code"], "rate_limited");
    let wait: u64 = headers[header::RETRY_AFTER]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    assert!(wait >= 1);
    // The other tenant is not affected.
    let (s, _, _) = call(&state, "GET", "/v1/jobs/x", Some("key-c"), None, &[]).await;
    assert_eq!(s, StatusCode::NOT_FOUND);

    // Concurrency 1: while one match runs, a second request of the tenant is 429.
    slow.arm();
    let m = json_mesh(&shape(12, 6, 0.2));
    let req = json!({"source": m, "target": m});
    let st = state.clone();
    let first = tokio::spawn(async move {
        call(&st, "POST", "/v1/match", Some("key-c"), Some(&req), &[])
            .await
            .0
    });
    assert!(
        eventually(Duration::from_secs(20), || slow
            .started
            .load(std::sync::atomic::Ordering::SeqCst)
            > 0)
        .await,
        "the first match never started"
    );
    let (s, headers, v) = call(&state, "GET", "/v1/jobs/x", Some("key-c"), None, &[]).await;
    assert_eq!(s, StatusCode::TOO_MANY_REQUESTS, "{v}");
    assert!(headers.contains_key(header::RETRY_AFTER));
    assert_eq!(first.await.unwrap(), StatusCode::OK);
    let (s, _, _) = call(&state, "GET", "/v1/jobs/x", Some("key-c"), None, &[]).await;
    assert_eq!(s, StatusCode::NOT_FOUND, "the slot was not given back");

    // Rotation: a rewritten file replaces the keys in force.
    write_keys(&keys, &[("single", "key-new", "")]);
    let auth = state.auth.as_ref().expect("keys configured");
    assert_eq!(auth.reload().unwrap(), 1);
    let (s, _, _) = call(&state, "GET", "/v1/jobs/x", Some("key-c"), None, &[]).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    let (s, _, _) = call(&state, "GET", "/v1/jobs/x", Some("key-new"), None, &[]).await;
    assert_eq!(s, StatusCode::NOT_FOUND);
    // A broken file keeps the keys in force.
    std::fs::write(&keys, "single blake3:nothex\n").unwrap();
    assert!(auth.reload().is_err());
    let (s, _, _) = call(&state, "GET", "/v1/jobs/x", Some("key-new"), None, &[]).await;
    assert_eq!(s, StatusCode::NOT_FOUND);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_keys_file_nothing_is_checked() {
    let state = ready_state(config(), default_method()).await;
    let (s, _, _) = call(&state, "GET", "/v1/jobs/x", None, None, &[]).await;
    assert_eq!(s, StatusCode::NOT_FOUND);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn on_redis_a_tenants_rate_is_shared_by_the_replicas() {
    let Some(redis) =
        redis_support::Redis::start("on_redis_a_tenants_rate_is_shared_by_the_replicas")
    else {
        return;
    };
    // Three requests, then one per 1000 s: for the cluster, not for each replica.
    let keys = keys_file(&[("a", "key-a", "rate=0.001 burst=3")]);
    let replica = || {
        let config = ServerConfig {
            redis: Some(RedisSettings {
                prefix: "pdcmatch-rate:".into(),
                timeout: Duration::from_millis(500),
                ..RedisSettings::new(redis.url())
            }),
            ..tenants_config(keys.clone())
        };
        ready_state(config, default_method())
    };
    let (a, b) = (replica().await, replica().await);
    let mut admitted = 0;
    for i in 0..8 {
        let state = if i % 2 == 0 { &a } else { &b };
        let (s, headers, v) = call(state, "GET", "/v1/models", Some("key-a"), None, &[]).await;
        match s {
            StatusCode::OK => admitted += 1,
            StatusCode::TOO_MANY_REQUESTS => {
                assert_eq!(v["code"], "rate_limited", "{v}");
                assert!(headers.contains_key(header::RETRY_AFTER));
            }
            other => panic!("{other}: {v}"),
        }
    }
    assert_eq!(
        admitted, 3,
        "two replicas gave the tenant its burst once, not twice"
    );
}
