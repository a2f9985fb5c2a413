//! Helpers of the tests with a real Redis: a `redis-server` of the test's own (free loopback
//! port, temporary directory, optional append-only persistence), replicas in this process or
//! as `pdcmatch serve` child processes, and polling.
//!
//! Without `redis-server` on the PATH a test prints a `SKIP` line and returns, unless
//! `PDCMATCH_REQUIRE_REDIS=1` (set by `.ci/run`).
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use pdcmatch::CancelFlag;
use pdcmatch::matcher::{MatchError, MatchResult, Matcher};
use pdcmatch::prepare::PreparedShape;
use pdcmatch::server::ServerConfig;
use pdcmatch::server::backend::RedisSettings;
use serde_json::Value;

use crate::common;
use crate::support::{config, default_method, ready_state, serve};

/// Key prefix of every test replica.
pub const PREFIX: &str = "pdcmatch-test:";

/// A `redis-server` of this test, killed on drop.
pub struct Redis {
    child: Option<Child>,
    pub port: u16,
    dir: std::path::PathBuf,
    /// Append-only file, fsync'd at every write: a restart keeps everything acknowledged.
    persistent: bool,
}

impl Redis {
    /// Starts one without persistence (see [`Self::start_with`]).
    pub fn start(test: &str) -> Option<Self> {
        Self::start_with(test, false)
    }

    /// Starts one on a free port, or `None` (after a `SKIP` line) when there is no
    /// `redis-server` and `PDCMATCH_REQUIRE_REDIS` is not 1.
    pub fn start_with(test: &str, persistent: bool) -> Option<Self> {
        let found = Command::new("redis-server")
            .arg("--version")
            .stdout(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if !found {
            if std::env::var("PDCMATCH_REQUIRE_REDIS").as_deref() == Ok("1") {
                panic!("{test}: PDCMATCH_REQUIRE_REDIS=1 but redis-server is not on the PATH");
            }
            common::skip(
                test,
                "redis-server not found (apt-get install -y redis-server)",
            );
            return None;
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map(|a| a.port())
            .expect("free port");
        let dir = std::env::temp_dir().join(format!("pdcm-redis-{}", uuid::Uuid::new_v4()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut r = Self {
            child: None,
            port,
            dir,
            persistent,
        };
        r.restart();
        Some(r)
    }

    pub fn url(&self) -> String {
        format!("redis://127.0.0.1:{}/0", self.port)
    }

    pub fn restart(&mut self) {
        let aof: &[&str] = if self.persistent {
            &["--appendonly", "yes", "--appendfsync", "always"]
        } else {
            &["--appendonly", "no"]
        };
        let child = Command::new("redis-server")
            .args(["--port", &self.port.to_string(), "--bind", "127.0.0.1"])
            .args(["--save", ""])
            .args(aof)
            .arg("--dir")
            .arg(&self.dir)
            .stdout(Stdio::null())
            .spawn()
            .expect("spawn redis-server");
        self.child = Some(child);
        let t = Instant::now();
        while self.client().get_connection().is_err() {
            assert!(
                t.elapsed() < Duration::from_secs(10),
                "redis-server did not start"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// SIGKILL: nothing is flushed beyond what the append-only file already holds.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// A synchronous client, for looking at (and damaging) what the replicas stored.
    pub fn client(&self) -> redis::Client {
        redis::Client::open(self.url()).expect("redis url")
    }
}

impl Drop for Redis {
    fn drop(&mut self) {
        self.kill();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// The test config (2 workers, k = 12) on `redis`, claims visible again after 2 s.
pub fn shared_config(redis: &Redis) -> ServerConfig {
    ServerConfig {
        redis: Some(RedisSettings {
            prefix: PREFIX.into(),
            timeout: Duration::from_millis(500),
            job_ttl: Duration::from_secs(600),
            visibility_timeout: Duration::from_secs(2),
            ..RedisSettings::new(redis.url())
        }),
        ..config()
    }
}

/// A replica in this process; returns its base URL.
pub async fn replica(redis: &Redis, matcher: Arc<dyn Matcher>) -> String {
    serve(ready_state(shared_config(redis), matcher).await).await
}

/// A `pdcmatch serve` child process, killed (SIGKILL) on drop.
pub struct ChildReplica(Child);

impl ChildReplica {
    /// `kill -9`: no drain, no goodbye to Redis.
    pub fn kill9(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }

    /// `kill -TERM`: the replica drains.
    pub fn sigterm(&self) {
        let sent = Command::new("kill")
            .args(["-TERM", &self.0.id().to_string()])
            .status()
            .expect("run kill");
        assert!(sent.success(), "kill -TERM failed");
    }

    /// Waits for the process to exit (polling; panics after `within`).
    pub async fn wait_exit(&mut self, within: Duration) -> std::process::ExitStatus {
        let t = Instant::now();
        loop {
            if let Some(status) = self.0.try_wait().expect("wait for pdcmatch serve") {
                return status;
            }
            assert!(
                t.elapsed() < within,
                "the replica did not exit within {within:?}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

impl Drop for ChildReplica {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// `pdcmatch serve` as a child process (the axiomatic method, `workers` workers, k = 12) on
/// `redis`; returns it and its base URL once ready.
pub async fn replica_process(redis: &Redis, workers: usize) -> (ChildReplica, String) {
    replica_process_with(redis, workers, &[]).await
}

/// [`replica_process`] with `extra` flags.
pub async fn replica_process_with(
    redis: &Redis,
    workers: usize,
    extra: &[&str],
) -> (ChildReplica, String) {
    let child = Command::new(env!("CARGO_BIN_EXE_pdcmatch"))
        .args(["serve", "--bind", "127.0.0.1:0", "--method", "axiomatic"])
        .args([
            "--workers",
            &workers.to_string(),
            "--threads-per-worker",
            "1",
        ])
        .args([
            "--k",
            "12",
            "--redis-url",
            &redis.url(),
            "--redis-prefix",
            PREFIX,
        ])
        .args([
            "--redis-timeout-ms",
            "500",
            "--job-visibility-timeout-s",
            "2",
        ])
        .args(extra)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn pdcmatch serve");
    let mut child = ChildReplica(child);
    let mut line = String::new();
    BufReader::new(child.0.stdout.take().unwrap())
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
            return (child, base);
        }
        assert!(t.elapsed() < Duration::from_secs(60), "{base} never ready");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

pub async fn get(client: &reqwest::Client, url: String) -> (u16, Value) {
    let r = client.get(url).send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

/// Polls `GET url` until `field` is not one of `pending`.
pub async fn poll(client: &reqwest::Client, url: String, field: &str, pending: &[&str]) -> Value {
    let t = Instant::now();
    loop {
        let (status, v) = get(client, url.clone()).await;
        assert_eq!(status, 200, "{url}: {v}");
        if !pending.contains(&v[field].as_str().unwrap_or("")) {
            return v;
        }
        assert!(t.elapsed() < Duration::from_secs(120), "{url} stuck at {v}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// The default method, counting the runs made while armed; while `hold` is set, a run waits
/// (up to 60 s) for its cancellation instead.
#[derive(Default)]
pub struct HoldMatcher {
    pub armed: AtomicBool,
    pub hold: AtomicBool,
    pub started: AtomicUsize,
    pub cancelled: AtomicUsize,
}

impl HoldMatcher {
    pub fn new() -> Arc<Self> {
        Arc::new(Self::default())
    }
}

impl Matcher for HoldMatcher {
    fn name(&self) -> &str {
        "axiomatic"
    }

    fn match_shapes(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
    ) -> Result<MatchResult, MatchError> {
        if self.armed.load(Ordering::SeqCst) {
            self.started.fetch_add(1, Ordering::SeqCst);
        }
        let t = Instant::now();
        while self.hold.load(Ordering::SeqCst) && t.elapsed() < Duration::from_secs(60) {
            if cancel.is_cancelled() {
                self.cancelled.fetch_add(1, Ordering::SeqCst);
                return Err(MatchError::Cancelled);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        default_method().match_shapes(source, target, cancel)
    }
}
