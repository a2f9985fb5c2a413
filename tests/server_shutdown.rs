//! The built binary as an operator runs it: `pdcmatch serve` on a free port prints its
//! address, becomes ready, and on SIGTERM finishes the in-flight request and exits 0; while it
//! drains it still answers health (not ready) and job polls, and refuses new work.

mod support;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_drains_in_flight_work_and_exits_zero() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_pdcmatch"))
        .args([
            "serve",
            "--bind",
            "127.0.0.1:0",
            "--workers",
            "1",
            "--k",
            "80",
            "--method",
            "axiomatic",
        ])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn pdcmatch serve");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let base = line
        .trim()
        .strip_prefix("pdcmatch listening on ")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_string();
    let client = reqwest::Client::new();
    let t = Instant::now();
    loop {
        let r = client.get(format!("{base}/health/ready")).send().await;
        if r.is_ok_and(|r| r.status() == 200) {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(60), "never ready");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    // Work that takes a while: two ~5000-vertex shapes with k = 80.
    let (a, b) = (off(&shape(100, 50, 0.3)), off(&shape(100, 50, 0.6)));
    let c = client.clone();
    let url = format!("{base}/v1/match");
    let inflight = tokio::spawn(async move {
        let t = Instant::now();
        let res = c
            .post(url)
            .multipart(form(a, "a.off", b, "b.off"))
            .send()
            .await
            .unwrap();
        (res.status().as_u16(), t.elapsed())
    });
    let t = Instant::now();
    loop {
        let m = metrics(&client, &base).await;
        if metric_sum(&m, "pdcmatch_busy_workers") >= 1.0 {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(20), "work never started");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let sent = Instant::now();
    let kill = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let (status, took) = inflight.await.unwrap();
    assert_eq!(status, 200, "in-flight request was not drained");
    let exit = tokio::task::spawn_blocking(move || child.wait().unwrap())
        .await
        .unwrap();
    assert!(exit.success(), "exit status {exit:?}");
    eprintln!(
        "in-flight request took {took:?}; exit {:?} after SIGTERM",
        sent.elapsed()
    );
    // The listener is gone.
    assert!(
        client
            .get(format!("{base}/health/live"))
            .send()
            .await
            .is_err()
    );
}

/// Starts `pdcmatch serve` (axiomatic, one worker) and waits until it is ready.
async fn start_ready(extra: &[&str]) -> (std::process::Child, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_pdcmatch"))
        .args([
            "serve",
            "--bind",
            "127.0.0.1:0",
            "--workers",
            "1",
            "--k",
            "80",
        ])
        .args(["--method", "axiomatic"])
        .args(extra)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn pdcmatch serve");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let base = line
        .trim()
        .strip_prefix("pdcmatch listening on ")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_string();
    let client = reqwest::Client::new();
    let t = Instant::now();
    loop {
        let r = client.get(format!("{base}/health/ready")).send().await;
        if r.is_ok_and(|r| r.status() == 200) {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(60), "never ready");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    (child, base)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn draining_answers_health_and_job_polls_and_refuses_new_work() {
    let (mut child, base) = start_ready(&["--drain-timeout-s", "60"]).await;
    let client = reqwest::Client::new();
    let (a, b) = (off(&shape(100, 50, 0.3)), off(&shape(100, 50, 0.6)));
    let res = client
        .post(format!("{base}/v1/jobs"))
        .multipart(form(a, "a.off", b, "b.off"))
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 202);
    let job = format!("{base}{}", res.headers()["location"].to_str().unwrap());
    let kill = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());

    // Not ready, but alive and answering.
    let t = Instant::now();
    loop {
        let r = client
            .get(format!("{base}/health/ready"))
            .send()
            .await
            .unwrap();
        if r.status() == 503 {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "readiness stayed true"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let live = client
        .get(format!("{base}/health/live"))
        .send()
        .await
        .unwrap();
    assert_eq!(live.status(), 200);
    let m = json_mesh(&shape(12, 6, 0.2));
    let refused = client
        .post(format!("{base}/v1/match"))
        .json(&serde_json::json!({"source": m, "target": m}))
        .send()
        .await
        .unwrap();
    assert_eq!(refused.status(), 503);
    assert!(refused.headers().contains_key("retry-after"));
    let p: serde_json::Value = refused.json().await.unwrap();
    assert_eq!(p["code"], "overloaded");
    assert!(p["detail"].as_str().unwrap().contains("shutting down"));

    // The accepted job finishes and its result can be collected before the process exits.
    let t = Instant::now();
    let status = loop {
        let v: serde_json::Value = client.get(&job).send().await.unwrap().json().await.unwrap();
        let s = v["status"].as_str().unwrap_or_default().to_string();
        if s != "queued" && s != "running" {
            assert!(v["result"]["target_from_source"].is_array() || s != "succeeded");
            break s;
        }
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the job never finished"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(status, "succeeded");
    let exit = tokio::task::spawn_blocking(move || child.wait().unwrap())
        .await
        .unwrap();
    assert!(exit.success(), "exit status {exit:?}");
}
