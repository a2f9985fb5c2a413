//! Quotas and expiry of uploaded meshes, on the in-memory backend and on Redis: a tenant over
//! its quota of meshes or bytes gets `409 quota_exceeded` (no `Retry-After`: retrying cannot
//! help) while other tenants upload on; a delete frees a slot, and so does expiry; a use
//! pushes a mesh's expiry back.

mod common;
mod redis_support;
mod support;

use std::path::PathBuf;
use std::time::Duration;

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use pdcmatch::server::auth::key_digest;
use pdcmatch::server::backend::RedisSettings;
use pdcmatch::server::mesh_quota::MeshLimits;
use pdcmatch::server::{AppState, ServerConfig, app};
use pdcmatch::store::key_hex;
use redis::Commands;
use serde_json::Value;
use support::*;
use tower::ServiceExt;

fn two_tenants() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pdcm-quota-{}", uuid::Uuid::new_v4()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("api-keys");
    let line = |t: &str, k: &str| format!("{t} blake3:{}\n", key_hex(&key_digest(k)));
    std::fs::write(&path, line("a", "key-a") + &line("b", "key-b")).unwrap();
    path
}

/// `POST /v1/meshes` (`body` = a JSON mesh), `GET` or `DELETE`; the status, whether a
/// `Retry-After` came, and the JSON.
async fn call(
    state: &AppState,
    method: &str,
    uri: &str,
    key: Option<&str>,
    body: Option<&Value>,
) -> (StatusCode, bool, Value) {
    let mut req = Request::builder().method(method).uri(uri);
    if let Some(k) = key {
        req = req.header(header::AUTHORIZATION, format!("Bearer {k}"));
    }
    let req = match body {
        Some(b) => req
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(b.to_string())),
        None => req.body(Body::empty()),
    }
    .unwrap();
    let res = app(state.clone()).oneshot(req).await.unwrap();
    let retry = res.headers().contains_key(header::RETRY_AFTER);
    let status = res.status();
    let bytes = axum::body::to_bytes(res.into_body(), usize::MAX)
        .await
        .unwrap();
    (
        status,
        retry,
        serde_json::from_slice(&bytes).unwrap_or(Value::Null),
    )
}

async fn upload(
    state: &AppState,
    key: Option<&str>,
    bend: f64,
    n: usize,
) -> (StatusCode, bool, Value) {
    let m = json_mesh(&shape(n, n / 2, bend));
    call(state, "POST", "/v1/meshes", key, Some(&m)).await
}

/// Quotas: two meshes or 20,000 bytes per tenant (a 12x6 torus is 3,456 bytes, a 40x20 one
/// 38,400); expiry far away.
fn quota_limits() -> MeshLimits {
    MeshLimits {
        max_meshes: 100,
        tenant_max_meshes: 2,
        tenant_max_bytes: 20_000,
        ttl: Some(Duration::from_secs(600)),
    }
}

async fn quota_checks(state: &AppState) {
    let (a, b) = (Some("key-a"), Some("key-b"));
    let (s, _, m1) = upload(state, a, 0.1, 12).await;
    assert_eq!(s, StatusCode::ACCEPTED, "{m1}");
    let (s, _, _) = upload(state, a, 0.2, 12).await;
    assert_eq!(s, StatusCode::ACCEPTED);
    // A third is over A's quota: a 4xx that names the fix, not a 503 to retry.
    let (s, retry, p) = upload(state, a, 0.3, 12).await;
    assert_eq!(s, StatusCode::CONFLICT, "{p}");
    assert_eq!(p["code"], "quota_exceeded");
    let detail = p["detail"].as_str().unwrap_or("");
    assert!(
        detail.contains("tenant a") && detail.contains("--tenant-max-meshes 2"),
        "{detail}"
    );
    assert!(detail.contains("DELETE /v1/meshes/"), "{detail}");
    assert!(!retry, "a quota is not cured by retrying");
    // Re-sending a mesh A already stores is no new mesh.
    let (s, _, again) = upload(state, a, 0.1, 12).await;
    assert!(s.is_success(), "{again}");
    assert_eq!(again["mesh_id"], m1["mesh_id"]);
    // B has its own quota: the same content and a new one both fit.
    for bend in [0.1, 0.3] {
        let (s, _, v) = upload(state, b, bend, 12).await;
        assert_eq!(s, StatusCode::ACCEPTED, "{v}");
    }
    // A delete frees A's slot; B's copy of the same content stays.
    let id = m1["mesh_id"].as_str().unwrap();
    let (s, _, _) = call(state, "DELETE", &format!("/v1/meshes/{id}"), a, None).await;
    assert_eq!(s, StatusCode::NO_CONTENT);
    let (s, _, v) = upload(state, a, 0.3, 12).await;
    assert_eq!(s, StatusCode::ACCEPTED, "{v}");
    let (s, _, _) = call(state, "GET", &format!("/v1/meshes/{id}"), b, None).await;
    assert_eq!(s, StatusCode::OK);
    // Bytes: with one of its two slots free, B's large mesh is still over the byte quota.
    let (s, _, v) = call(state, "DELETE", &format!("/v1/meshes/{id}"), b, None).await;
    assert_eq!(s, StatusCode::NO_CONTENT, "{v}");
    let (s, _, p) = upload(state, b, 0.5, 40).await;
    assert_eq!(s, StatusCode::CONFLICT, "{p}");
    assert!(
        p["detail"]
            .as_str()
            .unwrap_or("")
            .contains("--tenant-max-mesh-bytes 20000"),
        "{p}"
    );
}

/// Expiry: one mesh per caller, forgotten 1 s after its last use.
fn expiry_limits() -> MeshLimits {
    MeshLimits {
        max_meshes: 100,
        tenant_max_meshes: 1,
        tenant_max_bytes: u64::MAX,
        ttl: Some(Duration::from_secs(1)),
    }
}

/// Returns the id of the mesh left stored.
async fn expiry_checks(state: &AppState) -> String {
    let (s, _, first) = upload(state, None, 0.1, 12).await;
    assert_eq!(s, StatusCode::ACCEPTED, "{first}");
    let (s, _, p) = upload(state, None, 0.2, 12).await;
    assert_eq!(s, StatusCode::CONFLICT, "{p}");
    assert!(
        p["detail"]
            .as_str()
            .unwrap_or("")
            .contains("expire (after 1 s)"),
        "{p}"
    );
    // Untouched for longer than its TTL: gone, and its slot with it.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let id = first["mesh_id"].as_str().unwrap();
    let (s, _, _) = call(state, "GET", &format!("/v1/meshes/{id}"), None, None).await;
    assert_eq!(s, StatusCode::NOT_FOUND, "an unused mesh expires");
    let (s, _, second) = upload(state, None, 0.2, 12).await;
    assert_eq!(s, StatusCode::ACCEPTED, "{second}");
    second["mesh_id"].as_str().unwrap().to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn quotas_and_expiry_in_memory() {
    let quota = ServerConfig {
        api_keys_file: Some(two_tenants()),
        meshes: quota_limits(),
        ..config()
    };
    quota_checks(&ready_state(quota, default_method()).await).await;
    let expiry = ServerConfig {
        meshes: expiry_limits(),
        ..config()
    };
    expiry_checks(&ready_state(expiry, default_method()).await).await;
}

fn on_redis(redis: &redis_support::Redis, prefix: &str, config: ServerConfig) -> ServerConfig {
    ServerConfig {
        redis: Some(RedisSettings {
            prefix: prefix.into(),
            timeout: Duration::from_millis(500),
            job_ttl: Duration::from_secs(600),
            ..RedisSettings::new(redis.url())
        }),
        ..config
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn quotas_and_expiry_on_redis() {
    let Some(redis) = redis_support::Redis::start("quotas_and_expiry_on_redis") else {
        return;
    };
    let quota = ServerConfig {
        api_keys_file: Some(two_tenants()),
        meshes: quota_limits(),
        ..config()
    };
    let state = ready_state(on_redis(&redis, "pdcm-quota:", quota), default_method()).await;
    quota_checks(&state).await;

    let expiry = ServerConfig {
        meshes: expiry_limits(),
        ..config()
    };
    let state = ready_state(on_redis(&redis, "pdcm-expiry:", expiry), default_method()).await;
    let id = expiry_checks(&state).await;
    // A use gives the whole TTL (1 s) again: a longer expiry set by hand is cut back to it.
    let mut c = redis.client().get_connection().unwrap();
    let key = format!("pdcm-expiry:mesh:{id}");
    let _: () = c.pexpire(&key, 100_000).unwrap();
    let (s, _, _) = call(&state, "GET", &format!("/v1/meshes/{id}"), None, None).await;
    assert_eq!(s, StatusCode::OK);
    let left: i64 = c.pttl(&key).unwrap();
    assert!((1..=1000).contains(&left), "PTTL {left} after a use");
    // The expired mesh left the index that bounds the store.
    let listed: Vec<String> = c.zrange("pdcm-expiry:meshes:expiry", 0, -1).unwrap();
    assert_eq!(listed, vec![id]);
}
