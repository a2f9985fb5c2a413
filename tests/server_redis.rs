//! Two replicas sharing one Redis (`--redis-url`): a mesh uploaded through one is matched by id
//! through the other, a job created on one is polled and cancelled through the other, one
//! `Idempotency-Key` through both makes one job, and a Redis outage turns readiness false and
//! requests into `503 backend_unavailable` (not a hang) until Redis is back. Every request's
//! summed Redis time is recorded per route (and per job run).
//!
//! Jobs go through the shared queue, so either replica may run one: counts are summed over
//! both. Each test starts its own `redis-server` (see `redis_support`).

mod common;
mod redis_support;
mod support;

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use redis_support::*;
use serde_json::{Value, json};
use support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_replicas_share_meshes_jobs_and_idempotency_keys() {
    let Some(redis) = Redis::start("two_replicas_share_meshes_jobs_and_idempotency_keys") else {
        return;
    };
    let (ma, mb) = (HoldMatcher::new(), HoldMatcher::new());
    let a = replica(&redis, ma.clone()).await;
    let b = replica(&redis, mb.clone()).await;
    for m in [&ma, &mb] {
        m.armed.store(true, Ordering::SeqCst);
    }
    let runs = || ma.started.load(Ordering::SeqCst) + mb.started.load(Ordering::SeqCst);
    let client = reqwest::Client::new();

    // Upload through A; B sees it, its preparation status, and matches it by id.
    let (src, tgt) = (shape(16, 8, 0.2), shape(16, 8, 0.5));
    let mut ids = Vec::new();
    for m in [&src, &tgt] {
        let r = client
            .post(format!("{a}/v1/meshes"))
            .header("content-type", "application/octet-stream")
            .body(off(m))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 202);
        let v: Value = r.json().await.unwrap();
        ids.push(v["mesh_id"].as_str().unwrap().to_string());
    }
    for id in &ids {
        let v = poll(
            &client,
            format!("{b}/v1/meshes/{id}"),
            "status",
            &["preparing"],
        )
        .await;
        assert_eq!(v["status"], "ready", "{v}");
        assert_eq!(v["n_vertices"], 128);
    }
    let (status, geo) = get(&client, format!("{b}/v1/meshes/{}/geometry", ids[0])).await;
    assert_eq!(status, 200);
    assert_eq!(geo["vertices"].as_array().map(Vec::len), Some(128));
    let body = json!({"source": {"mesh_id": ids[0]}, "target": {"mesh_id": ids[1]}});
    let r = client
        .post(format!("{b}/v1/match"))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let m: Value = r.json().await.unwrap();
    assert_eq!(m["target_from_source"].as_array().map(Vec::len), Some(128));
    assert_eq!(mb.started.load(Ordering::SeqCst), 1);

    // One Idempotency-Key through B then A: one job (run by either), polled through A.
    let send = |base: &str, body: &Value| {
        client
            .post(format!("{base}/v1/jobs"))
            .header("idempotency-key", "scan-0042")
            .json(body)
            .send()
    };
    let r = send(&b, &body).await.unwrap();
    assert_eq!(r.status(), 202);
    let job: Value = r.json().await.unwrap();
    let id = job["id"].as_str().unwrap().to_string();
    let r = send(&a, &body).await.unwrap();
    assert_eq!(
        r.status(),
        200,
        "the same key through another replica is the same job"
    );
    let again: Value = r.json().await.unwrap();
    assert_eq!(again["id"], id.as_str());
    let other = json!({"source": {"mesh_id": ids[1]}, "target": {"mesh_id": ids[0]}});
    let r = send(&a, &other).await.unwrap();
    assert_eq!(r.status(), 422);
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["code"], "idempotency_key_reused");
    let done = poll(
        &client,
        format!("{a}/v1/jobs/{id}"),
        "status",
        &["queued", "running"],
    )
    .await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(
        done["result"]["target_from_source"],
        m["target_from_source"]
    );
    assert_eq!(runs(), 2, "the job ran once");

    // Each request's and each job run's summed Redis time is one observation (both replicas
    // live in this process and share its recorder).
    let text = metrics(&client, &a).await;
    for path in ["/v1/match", "/v1/jobs", "/v1/jobs/{id}", "job run"] {
        let line = format!("pdcmatch_backend_state_seconds_count{{path=\"{path}\"}}");
        assert!(metric_sum(&text, &line) >= 1.0, "no {line} in /metrics");
    }

    // A job created on A (held until cancelled) is seen running and cancelled through B.
    for m in [&ma, &mb] {
        m.hold.store(true, Ordering::SeqCst);
    }
    let r = client
        .post(format!("{a}/v1/jobs"))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let job: Value = r.json().await.unwrap();
    let id = job["id"].as_str().unwrap().to_string();
    let v = poll(&client, format!("{b}/v1/jobs/{id}"), "status", &["queued"]).await;
    assert_eq!(v["status"], "running", "{v}");
    let t = Instant::now();
    let r = client
        .delete(format!("{b}/v1/jobs/{id}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let v = poll(&client, format!("{b}/v1/jobs/{id}"), "status", &["running"]).await;
    assert_eq!(v["status"], "cancelled", "{v}");
    assert!(
        t.elapsed() < Duration::from_secs(10),
        "cancel took {:?}",
        t.elapsed()
    );
    assert!(
        eventually(Duration::from_secs(5), || ma
            .cancelled
            .load(Ordering::SeqCst)
            + mb.cancelled.load(Ordering::SeqCst)
            == 1)
        .await
    );
    assert_eq!(runs(), 3, "the cancelled job ran once");

    // Deleting through B forgets the mesh for A too.
    let r = client
        .delete(format!("{b}/v1/meshes/{}", ids[0]))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    let (status, _) = get(&client, format!("{a}/v1/meshes/{}", ids[0])).await;
    assert_eq!(status, 404);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn redis_outage_is_503_backend_unavailable_and_recovers() {
    let Some(mut redis) = Redis::start("redis_outage_is_503_backend_unavailable_and_recovers")
    else {
        return;
    };
    let a = replica(&redis, default_method()).await;
    let client = reqwest::Client::new();
    let ready = async |client: &reqwest::Client| {
        client
            .get(format!("{a}/health/ready"))
            .send()
            .await
            .unwrap()
            .status()
            .as_u16()
    };
    assert_eq!(ready(&client).await, 200);
    let upload = async |client: &reqwest::Client| {
        client
            .post(format!("{a}/v1/meshes"))
            .header("content-type", "application/octet-stream")
            .body(off(&shape(12, 6, 0.3)))
            .send()
            .await
            .unwrap()
    };
    assert_eq!(upload(&client).await.status(), 202);

    redis.kill();
    let t = Instant::now();
    assert_eq!(ready(&client).await, 503);
    let r = client
        .get(format!("{a}/v1/jobs/0123"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 503);
    assert_eq!(r.headers()["retry-after"], "1");
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["code"], "backend_unavailable", "{p}");
    let r = upload(&client).await;
    assert_eq!(r.status(), 503);
    assert!(
        t.elapsed() < Duration::from_secs(5),
        "an outage must not hang: {:?}",
        t.elapsed()
    );
    // Inline matches need no shared state.
    let m =
        json!({"source": json_mesh(&shape(12, 6, 0.3)), "target": json_mesh(&shape(12, 6, 0.5))});
    let r = client
        .post(format!("{a}/v1/match"))
        .json(&m)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);

    redis.restart();
    let t = Instant::now();
    while ready(&client).await != 200 {
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "no recovery after Redis came back"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // The restarted Redis is empty (no persistence here): the upload is new again.
    assert_eq!(upload(&client).await.status(), 202);
    let (status, v) = get(&client, format!("{a}/v1/jobs/0123")).await;
    assert_eq!(status, 404, "{v}");
}
