//! SIGTERM with the shared queue, replicas as `pdcmatch serve` processes on one real Redis:
//! a draining replica keeps answering health (not ready) and job polls, finishes the jobs it
//! runs, leaves the queued ones (also those a waiting read returned after the drain began) to
//! the other replica, and hands back at once a job it had to cancel at the drain's end; every
//! accepted job completes exactly once.

mod common;
mod redis_support;
mod support;

use std::time::{Duration, Instant};

use pdcmatch::server::AppState;
use redis::Commands;
use redis_support::*;
use serde_json::{Value, json};
use support::*;

/// A job that runs for seconds on one thread (still running while the drain is probed).
fn long_job(bend: f64) -> Value {
    json!({
        "source": json_mesh(&shape(90, 45, 0.2)),
        "target": json_mesh(&shape(90, 45, bend)),
        "options": {"k": 60},
    })
}

/// Longer than the two-second drain of the hand-back test by a wide margin on any machine:
/// two 45,000-vertex shapes (their preparation alone takes several seconds on one thread).
fn very_long_job() -> Value {
    json!({
        "source": json_mesh(&shape(300, 150, 0.2)),
        "target": json_mesh(&shape(300, 150, 0.5)),
        "options": {"k": 100},
    })
}

fn short_job(bend: f64) -> Value {
    json!({
        "source": json_mesh(&shape(40, 20, 0.2)),
        "target": json_mesh(&shape(40, 20, bend)),
    })
}

async fn submit(client: &reqwest::Client, base: &str, body: &Value) -> String {
    let r = client
        .post(format!("{base}/v1/jobs"))
        .json(body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202, "job not accepted by {base}");
    let v: Value = r.json().await.unwrap();
    v["id"].as_str().unwrap().to_string()
}

/// A replica in this process that shares the queue but takes no jobs from it (it never
/// becomes ready, so it starts no consumer): a place to submit jobs and poll them that does
/// not compete with the replicas under test.
async fn submitter(redis: &Redis) -> String {
    serve(AppState::new(shared_config(redis), default_method()).unwrap()).await
}

/// What Redis holds about a job: `(state, attempts)`.
fn record(redis: &Redis, id: &str) -> (String, u32) {
    let mut c = redis.client().get_connection().unwrap();
    let h: std::collections::HashMap<String, String> =
        c.hgetall(format!("{PREFIX}job:{id}")).unwrap();
    let attempts = h.get("attempts").and_then(|a| a.parse().ok()).unwrap_or(0);
    (h.get("state").cloned().unwrap_or_default(), attempts)
}

/// `(entries in the stream, entries taken and not acknowledged)`.
fn queue_counts(redis: &Redis) -> (u64, i64) {
    let mut c = redis.client().get_connection().unwrap();
    let len: u64 = redis::cmd("XLEN")
        .arg(format!("{PREFIX}jobs:stream"))
        .query(&mut c)
        .unwrap();
    let summary: Vec<redis::Value> = redis::cmd("XPENDING")
        .arg(format!("{PREFIX}jobs:stream"))
        .arg("workers")
        .query(&mut c)
        .unwrap();
    let pending = match summary.first() {
        Some(redis::Value::Int(n)) => *n,
        other => panic!("XPENDING summary {other:?}"),
    };
    (len, pending)
}

/// Polls `base` until the job is `running` (it must not end first).
async fn until_running(client: &reqwest::Client, base: &str, id: &str) {
    let v = poll(
        client,
        format!("{base}/v1/jobs/{id}"),
        "status",
        &["queued"],
    )
    .await;
    assert_eq!(v["status"], "running", "{v}");
}

/// Waits until `GET /health/ready` on `base` answers 503 (the drain began).
async fn until_not_ready(client: &reqwest::Client, base: &str) {
    let t = Instant::now();
    loop {
        let r = client
            .get(format!("{base}/health/ready"))
            .send()
            .await
            .expect("a draining replica still answers readiness");
        if r.status() == 503 {
            return;
        }
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "readiness stayed true"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_draining_replica_finishes_its_jobs_and_leaves_the_queue_to_the_others() {
    let Some(redis) =
        Redis::start("a_draining_replica_finishes_its_jobs_and_leaves_the_queue_to_the_others")
    else {
        return;
    };
    let client = reqwest::Client::new();
    let (mut a, base_a) = replica_process_with(&redis, 2, &["--drain-timeout-s", "120"]).await;
    let side = submitter(&redis).await;

    // A's two workers run one long job each; three more wait in the queue.
    let running = vec![
        submit(&client, &base_a, &long_job(0.5)).await,
        submit(&client, &base_a, &long_job(0.6)).await,
    ];
    for id in &running {
        until_running(&client, &base_a, id).await;
    }
    let mut queued = Vec::new();
    for i in 0..3 {
        queued.push(submit(&client, &base_a, &short_job(0.3 + 0.05 * i as f64)).await);
    }

    a.sigterm();
    until_not_ready(&client, &base_a).await;
    // Draining: alive, answering job polls, refusing new work with a retryable 503.
    let (live, _) = get(&client, format!("{base_a}/health/live")).await;
    assert_eq!(live, 200);
    let (status, v) = get(&client, format!("{base_a}/v1/jobs/{}", running[0])).await;
    assert_eq!(status, 200, "{v}");
    assert_eq!(v["status"], "running", "{v}");
    let r = client
        .post(format!("{base_a}/v1/jobs"))
        .json(&short_job(0.9))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 503);
    assert!(r.headers().contains_key("retry-after"));
    assert_eq!(r.json::<Value>().await.unwrap()["code"], "overloaded");

    // A finishes what it runs, and starts nothing else.
    for id in &running {
        let v = poll(
            &client,
            format!("{side}/v1/jobs/{id}"),
            "status",
            &["queued", "running"],
        )
        .await;
        assert_eq!(v["status"], "succeeded", "{v}");
    }
    let exit = a.wait_exit(Duration::from_secs(60)).await;
    assert!(exit.success(), "exit status {exit:?}");
    for id in &queued {
        assert_eq!(
            record(&redis, id),
            ("queued".to_string(), 0),
            "job {id} was taken by the draining replica"
        );
    }
    assert_eq!(
        queue_counts(&redis),
        (queued.len() as u64, 0),
        "the queued jobs wait in the stream, none held by the replica that left"
    );

    // The other replica runs the rest; every job completes once.
    let (_b, base_b) = replica_process(&redis, 2).await;
    for id in &queued {
        let v = poll(
            &client,
            format!("{base_b}/v1/jobs/{id}"),
            "status",
            &["queued", "running"],
        )
        .await;
        assert_eq!(v["status"], "succeeded", "{v}");
    }
    for id in running.iter().chain(&queued) {
        assert_eq!(
            record(&redis, id),
            ("succeeded".to_string(), 1),
            "job {id}: started exactly once"
        );
    }
    assert_eq!(queue_counts(&redis), (0, 0), "every entry acknowledged");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_cancelled_at_the_end_of_a_drain_is_handed_back_at_once() {
    let Some(redis) = Redis::start("a_job_cancelled_at_the_end_of_a_drain_is_handed_back_at_once")
    else {
        return;
    };
    let client = reqwest::Client::new();
    // A two-second drain: the very long job cannot finish within it. A's second worker is
    // free, so its consumer has a read of the queue waiting when the drain begins.
    let (mut a, base_a) = replica_process_with(&redis, 2, &["--drain-timeout-s", "2"]).await;
    let side = submitter(&redis).await;
    let long = submit(&client, &base_a, &very_long_job()).await;
    until_running(&client, &base_a, &long).await;
    a.sigterm();
    until_not_ready(&client, &base_a).await;
    // Arrives while that read may still be waiting: A must hand it back, not run it.
    let late = submit(&client, &side, &short_job(0.4)).await;
    let exit = a.wait_exit(Duration::from_secs(30)).await;
    assert!(exit.success(), "exit status {exit:?}");

    // Both queued and in the stream for anyone, none held until the visibility timeout.
    assert_eq!(record(&redis, &long), ("queued".to_string(), 1));
    assert_eq!(record(&redis, &late), ("queued".to_string(), 0));
    assert_eq!(queue_counts(&redis), (2, 0));

    let (_b, base_b) = replica_process(&redis, 2).await;
    for id in [&long, &late] {
        let v = poll(
            &client,
            format!("{base_b}/v1/jobs/{id}"),
            "status",
            &["queued", "running"],
        )
        .await;
        assert_eq!(v["status"], "succeeded", "{v}");
    }
    assert_eq!(
        record(&redis, &long),
        ("succeeded".to_string(), 2),
        "run on A (interrupted by the drain), then once on B"
    );
    assert_eq!(record(&redis, &late), ("succeeded".to_string(), 1));
    assert_eq!(queue_counts(&redis), (0, 0));
}
