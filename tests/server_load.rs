//! Overload, deadlines, disconnects and job cancellation: excess work is refused at once,
//! accepted work completes correctly, and cancelled work frees its worker.

mod support;

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use pdcmatch::server::ServerConfig;
use serde_json::{Value, json};
use support::*;

fn one_worker() -> ServerConfig {
    ServerConfig {
        workers: 1,
        queue_size: 1,
        ..config()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn excess_requests_get_503_at_once_and_accepted_ones_complete() {
    let slow = SlowMatcher::new(Duration::from_millis(400));
    let state = ready_state(one_worker(), slow.clone()).await;
    slow.arm();
    let base = serve(state).await;
    let client = reqwest::Client::new();
    let m = shape(16, 10, 0.3);
    let body = json!({"source": json_mesh(&m), "target": json_mesh(&m)});
    let mut tasks = Vec::new();
    for _ in 0..6 {
        let (c, url, b) = (client.clone(), format!("{base}/v1/match"), body.clone());
        tasks.push(tokio::spawn(async move {
            let t = Instant::now();
            let res = c.post(url).json(&b).send().await.unwrap();
            let status = res.status().as_u16();
            let retry = res.headers().get("retry-after").is_some();
            let v: Value = res.json().await.unwrap();
            (status, retry, t.elapsed(), v)
        }));
    }
    let (mut ok, mut refused) = (0, 0);
    for t in tasks {
        let (status, retry, took, v) = t.await.unwrap();
        match status {
            200 => {
                ok += 1;
                assert_eq!(
                    v["target_from_source"].as_array().unwrap().len(),
                    m.n_vertices()
                );
            }
            503 => {
                refused += 1;
                assert!(retry, "503 without Retry-After");
                assert_eq!(v["code"], "overloaded");
                assert!(took < Duration::from_millis(300), "503 took {took:?}");
            }
            s => panic!("unexpected status {s}: {v}"),
        }
    }
    // At most one running plus one queued at a time (a request that arrives before the worker
    // took the queued one is refused too); the others are refused.
    assert!(ok >= 1, "ok {ok}");
    assert_eq!(ok + refused, 6);
    assert!(refused >= 1, "nothing refused");
    assert_eq!(
        slow.started.load(Ordering::SeqCst),
        ok,
        "every accepted one ran once"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadline_disconnect_and_job_cancel_free_the_worker() {
    let slow = SlowMatcher::new(Duration::from_secs(20));
    let state = ready_state(one_worker(), slow.clone()).await;
    slow.arm();
    let base = serve(state.clone()).await;
    let client = reqwest::Client::new();
    let m = shape(16, 10, 0.3);

    // 1. Deadline: 504 at about the deadline, and the worker is free right after.
    let body =
        json!({"source": json_mesh(&m), "target": json_mesh(&m), "options": {"deadline_ms": 300}});
    let t = Instant::now();
    let res = client
        .post(format!("{base}/v1/match"))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 504);
    let v: Value = res.json().await.unwrap();
    assert_eq!(v["code"], "deadline_exceeded");
    assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
    assert!(eventually(Duration::from_secs(1), || state.pool.busy() == 0).await);
    assert_eq!(slow.cancelled.load(Ordering::SeqCst), 1);

    // 2. Client disconnect: the dropped request cancels its work.
    let body = json!({"source": json_mesh(&m), "target": json_mesh(&m)});
    let quick = reqwest::Client::builder()
        .timeout(Duration::from_millis(300))
        .build()
        .unwrap();
    assert!(
        quick
            .post(format!("{base}/v1/match"))
            .json(&body)
            .send()
            .await
            .is_err()
    );
    assert!(
        eventually(Duration::from_secs(2), || slow
            .cancelled
            .load(Ordering::SeqCst)
            == 2)
        .await
    );
    assert!(eventually(Duration::from_secs(1), || state.pool.busy() == 0).await);

    // 3. DELETE on a running job cancels it.
    let res = client
        .post(format!("{base}/v1/jobs"))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 202);
    let loc = res.headers()["location"].to_str().unwrap().to_string();
    assert!(
        eventually(Duration::from_secs(5), || slow
            .started
            .load(Ordering::SeqCst)
            == 3)
        .await
    );
    // The stage is recorded by a task beside the work: poll until it arrives.
    let url = format!("{base}{loc}");
    let v = poll_job(&client, &url, |v| v["stage"] == "match", 100, 20).await;
    assert_eq!(v["status"], "running", "{v}");
    assert_eq!(v["stage"], "match", "{v}");
    assert!(v["started_at"].is_string());
    let res = client.delete(format!("{base}{loc}")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    let last = poll_job(&client, &url, |v| v["status"] == "cancelled", 200, 10).await;
    assert_eq!(last["status"], "cancelled", "{last}");
    assert!(eventually(Duration::from_secs(1), || state.pool.busy() == 0).await);
    assert_eq!(slow.cancelled.load(Ordering::SeqCst), 3);
}

/// GETs `url` until `done` holds for the body or `tries` polls `pause_ms` apart have passed;
/// returns the last body.
async fn poll_job(
    client: &reqwest::Client,
    url: &str,
    done: impl Fn(&Value) -> bool,
    tries: usize,
    pause_ms: u64,
) -> Value {
    let mut v = Value::Null;
    for _ in 0..tries {
        v = client.get(url).send().await.unwrap().json().await.unwrap();
        if done(&v) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(pause_ms)).await;
    }
    v
}
