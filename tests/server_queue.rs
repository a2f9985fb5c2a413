//! The shared work queue and prepared-shape cache with a real Redis: a job whose replica is
//! killed (`kill -9`) mid-run is finished by another; a burst with a replica killed half-way
//! completes every accepted job; a Redis outage mid-burst is readiness false and 503 with
//! Retry-After, and after Redis restarts (append-only file) every accepted job ends; a shape
//! prepared on one replica is a shared-cache hit on another, and a damaged or foreign-format
//! entry is recomputed, never used.

mod common;
mod redis_support;
mod support;

use std::time::{Duration, Instant};

use pdcmatch::server::backend::redis_shapes::RedisShapes;
use redis::Commands;
use redis_support::*;
use serde_json::{Value, json};
use support::*;

/// Submits a job with inline meshes; returns its id (`Err`: the status and body).
async fn submit(
    client: &reqwest::Client,
    base: &str,
    body: &Value,
) -> Result<String, (u16, Value)> {
    let r = client
        .post(format!("{base}/v1/jobs"))
        .json(body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let retry = r.headers().get("retry-after").is_some();
    let v: Value = r.json().await.unwrap_or(Value::Null);
    if status == 202 {
        return Ok(v["id"].as_str().unwrap().to_string());
    }
    if status == 503 {
        assert!(retry, "503 without Retry-After: {v}");
    }
    Err((status, v))
}

fn pair(n_major: usize, n_minor: usize, bend: f64) -> Value {
    json!({
        "source": json_mesh(&shape(n_major, n_minor, 0.2)),
        "target": json_mesh(&shape(n_major, n_minor, bend)),
    })
}

/// A job big enough to still run when its replica is killed (a few seconds on one thread).
fn long_job() -> Value {
    json!({
        "source": json_mesh(&shape(90, 45, 0.2)),
        "target": json_mesh(&shape(90, 45, 0.5)),
        "options": {"k": 60},
    })
}

/// Polls every job through `base` until all are final; returns their states.
async fn wait_all(client: &reqwest::Client, base: &str, ids: &[String]) -> Vec<String> {
    let mut out = Vec::new();
    for id in ids {
        let v = poll(
            client,
            format!("{base}/v1/jobs/{id}"),
            "status",
            &["queued", "running"],
        )
        .await;
        out.push(v["status"].as_str().unwrap_or("").to_string());
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_of_a_killed_replica_is_finished_by_another() {
    let Some(redis) = Redis::start("a_job_of_a_killed_replica_is_finished_by_another") else {
        return;
    };
    let (mut a, base_a) = replica_process(&redis, 1).await;
    let client = reqwest::Client::new();
    let id = submit(&client, &base_a, &long_job())
        .await
        .expect("accepted");
    let v = poll(
        &client,
        format!("{base_a}/v1/jobs/{id}"),
        "status",
        &["queued"],
    )
    .await;
    assert_eq!(v["status"], "running", "{v}");
    a.kill9();

    let b = replica(&redis, default_method()).await;
    let t = Instant::now();
    let done = poll(
        &client,
        format!("{b}/v1/jobs/{id}"),
        "status",
        &["queued", "running"],
    )
    .await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(
        done["result"]["target_from_source"]
            .as_array()
            .map(Vec::len),
        Some(90 * 45)
    );
    eprintln!("reclaimed and finished {:?} after the kill", t.elapsed());
    let mut c = redis.client().get_connection().unwrap();
    let attempts: String = c.hget(format!("{PREFIX}job:{id}"), "attempts").unwrap();
    assert_eq!(attempts, "2", "started on A, then once more on B");
    let summary: Vec<redis::Value> = redis::cmd("XPENDING")
        .arg(format!("{PREFIX}jobs:stream"))
        .arg("workers")
        .query(&mut c)
        .unwrap();
    let pending = match summary.first() {
        Some(redis::Value::Int(n)) => *n,
        other => panic!("XPENDING summary {other:?}"),
    };
    assert_eq!(pending, 0, "the entry was acknowledged");
    let text = metrics(&client, &b).await;
    assert!(
        metric_sum(&text, "pdcmatch_jobs_reclaimed_total") >= 1.0,
        "{text}"
    );
    assert!(text.contains("pdcmatch_shared_queue_pending"));
    assert!(metric_sum(&text, "pdcmatch_backend_request_duration_seconds_count") > 0.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_started_too_often_is_failed_not_retried() {
    let Some(redis) = Redis::start("a_job_started_too_often_is_failed_not_retried") else {
        return;
    };
    let (mut a, base_a) = replica_process(&redis, 1).await;
    let client = reqwest::Client::new();
    let id = submit(&client, &base_a, &long_job())
        .await
        .expect("accepted");
    let v = poll(
        &client,
        format!("{base_a}/v1/jobs/{id}"),
        "status",
        &["queued"],
    )
    .await;
    assert_eq!(v["status"], "running", "{v}");
    a.kill9();
    // As if two more replicas had died running it: the next start is the fourth.
    let mut c = redis.client().get_connection().unwrap();
    let _: () = c.hset(format!("{PREFIX}job:{id}"), "attempts", 3).unwrap();

    let b = replica(&redis, default_method()).await;
    let done = poll(
        &client,
        format!("{b}/v1/jobs/{id}"),
        "status",
        &["queued", "running"],
    )
    .await;
    assert_eq!(done["status"], "failed", "{done}");
    let detail = done["error"]["detail"].as_str().unwrap_or("");
    assert!(
        detail.contains("started 3 times without finishing")
            && detail.contains("--job-max-attempts"),
        "{done}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_burst_with_a_replica_killed_completes_every_accepted_job() {
    let Some(redis) = Redis::start("a_burst_with_a_replica_killed_completes_every_accepted_job")
    else {
        return;
    };
    let (mut a, base_a) = replica_process(&redis, 2).await;
    let b = replica(&redis, default_method()).await;
    let client = reqwest::Client::new();
    let mut ids = Vec::new();
    for i in 0..50 {
        let base = if i % 2 == 0 { &base_a } else { &b };
        let body = pair(40, 20, 0.3 + 0.01 * i as f64);
        ids.push(submit(&client, base, &body).await.expect("accepted"));
    }
    // Kill A once a fifth of the jobs are done (it is running some of the rest).
    let t = Instant::now();
    loop {
        let mut done = 0;
        for id in &ids {
            let (_, v) = get(&client, format!("{b}/v1/jobs/{id}")).await;
            done += usize::from(v["status"] == "succeeded");
        }
        if done >= 10 {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "only {done} jobs done"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    a.kill9();
    let states = wait_all(&client, &b, &ids).await;
    let succeeded = states.iter().filter(|s| *s == "succeeded").count();
    assert_eq!(succeeded, ids.len(), "completed == accepted: {states:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_redis_outage_mid_burst_loses_no_accepted_job() {
    let Some(mut redis) = Redis::start_with("a_redis_outage_mid_burst_loses_no_accepted_job", true)
    else {
        return;
    };
    let a = replica(&redis, default_method()).await;
    let client = reqwest::Client::new();
    let mut ids = Vec::new();
    for i in 0..10 {
        ids.push(
            submit(&client, &a, &pair(40, 20, 0.3 + 0.02 * i as f64))
                .await
                .expect("accepted"),
        );
    }
    redis.kill();
    let t = Instant::now();
    let r = client
        .get(format!("{a}/health/ready"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 503);
    match submit(&client, &a, &pair(40, 20, 0.9)).await {
        Err((503, p)) => assert_eq!(p["code"], "backend_unavailable", "{p}"),
        other => panic!("a job during the outage: {other:?}"),
    }
    assert!(
        t.elapsed() < Duration::from_secs(5),
        "an outage must not hang"
    );
    tokio::time::sleep(Duration::from_secs(1)).await;

    redis.restart();
    let t = Instant::now();
    while client
        .get(format!("{a}/health/ready"))
        .send()
        .await
        .unwrap()
        .status()
        != 200
    {
        assert!(t.elapsed() < Duration::from_secs(20), "no recovery");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    for i in 0..5 {
        ids.push(
            submit(&client, &a, &pair(40, 20, 0.5 + 0.02 * i as f64))
                .await
                .expect("accepted"),
        );
    }
    // Every job accepted before or after the outage ends; none vanished (no 404).
    let states = wait_all(&client, &a, &ids).await;
    assert!(
        states.iter().all(|s| s == "succeeded"),
        "every accepted job completes: {states:?}"
    );
}

/// The `cache` report of a match of uploaded `mesh_id` against an inline mesh through `base`.
async fn cache_of(client: &reqwest::Client, base: &str, mesh_id: &str) -> Value {
    let body = json!({
        "source": {"mesh_id": mesh_id},
        "target": json_mesh(&shape(20, 10, 0.6)),
    });
    let r = client
        .post(format!("{base}/v1/match"))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    v["cache"].clone()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_shape_prepared_on_one_replica_is_a_shared_hit_and_bad_entries_are_recomputed() {
    let Some(redis) = Redis::start(
        "a_shape_prepared_on_one_replica_is_a_shared_hit_and_bad_entries_are_recomputed",
    ) else {
        return;
    };
    let client = reqwest::Client::new();
    let a = replica(&redis, default_method()).await;
    let r = client
        .post(format!("{a}/v1/meshes"))
        .header("content-type", "application/octet-stream")
        .body(off(&shape(20, 10, 0.2)))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().await.unwrap()["mesh_id"]
        .as_str()
        .unwrap()
        .to_string();
    let v = poll(
        &client,
        format!("{a}/v1/meshes/{id}"),
        "status",
        &["preparing"],
    )
    .await;
    assert_eq!(v["status"], "ready", "{v}");

    // B has never seen it: loaded from Redis, not computed.
    let b = replica(&redis, default_method()).await;
    let cache = cache_of(&client, &b, &id).await;
    assert_eq!(cache["source"], "shared");
    assert_eq!(cache["target"], "computed");

    let key = RedisShapes::entry_key(PREFIX, &pdcmatch::store::parse_key(&id).unwrap());
    let mut c = redis.client().get_connection().unwrap();
    let good: Vec<u8> = c.get(&key).unwrap();
    assert!(good.len() > 1000, "an entry of {} bytes", good.len());

    // One flipped byte in the tensor data: the checksum catches it on a fresh replica.
    let mut bad = good.clone();
    let at = bad.len() - 9;
    bad[at] ^= 0x55;
    let _: () = c.set(&key, &bad).unwrap();
    let fresh = replica(&redis, default_method()).await;
    assert_eq!(cache_of(&client, &fresh, &id).await["source"], "computed");
    let healed: Vec<u8> = c.get(&key).unwrap();
    assert!(
        healed != bad && healed.len() == good.len(),
        "the recomputed entry replaced the damaged one"
    );

    // The same bytes labelled with another format version: rejected too.
    let text = String::from_utf8_lossy(&good).into_owned();
    let at = text
        .find("pdcmatch-basis-v1")
        .expect("format tag in the header");
    let mut foreign = good.clone();
    foreign[at + "pdcmatch-basis-v".len()] = b'0';
    let _: () = c.set(&key, &foreign).unwrap();
    let other = replica(&redis, default_method()).await;
    assert_eq!(cache_of(&client, &other, &id).await["source"], "computed");

    let text = metrics(&client, &a).await;
    assert!(metric_sum(&text, "pdcmatch_shared_cache_rejected_total") >= 2.0);
    assert!(
        metric_sum(
            &text,
            "pdcmatch_shared_cache_requests_total{result=\"hit\"}"
        ) >= 1.0
    );

    // The index bounds the total: its byte count is the sum of the entries it lists.
    let members: Vec<String> = c.zrange(format!("{PREFIX}shapes:lru"), 0, -1).unwrap();
    let mut sum = 0u64;
    for m in &members {
        let n: u64 = c.strlen(m).unwrap();
        sum += n;
    }
    let total: u64 = c.get(format!("{PREFIX}shapes:bytes")).unwrap();
    assert_eq!(total, sum);
    // Only the uploaded template is shared; inline meshes (the scans) stay in each replica.
    assert_eq!(members, vec![key]);
}
