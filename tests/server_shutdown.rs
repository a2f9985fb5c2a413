//! The built binary as an operator runs it: `pdcmatch serve` on a free port prints its
//! address, becomes ready, and on SIGTERM finishes the in-flight request and exits 0.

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
        let m = client
            .get(format!("{base}/metrics"))
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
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
