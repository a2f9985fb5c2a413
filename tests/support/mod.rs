//! Helpers for the server tests: small configs, a real server on a loopback port, test meshes
//! and a deliberately slow matcher.
#![allow(dead_code)]

pub mod routes;
pub mod schema;

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use pdcmatch::CancelFlag;
use pdcmatch::matcher::{MatchError, MatchResult, Matcher};
use pdcmatch::mesh::{MeshFormat, TriMesh, write_mesh};
use pdcmatch::prepare::PreparedShape;
use pdcmatch::server::{AppState, ServerConfig, app};
use pdcmatch::shapes;

/// Small limits: 2 workers, k = 12.
pub fn config() -> ServerConfig {
    ServerConfig {
        k: 12,
        ..ServerConfig::default()
    }
}

/// A ready state with the default matcher.
pub async fn ready_state(config: ServerConfig, matcher: Arc<dyn Matcher>) -> AppState {
    let state = AppState::new(config, matcher).expect("state");
    state.self_test().await.expect("self-test");
    state
}

/// Serves `state` on 127.0.0.1:0; returns the base URL.
pub async fn serve(state: AppState) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr: SocketAddr = listener.local_addr().unwrap();
    tokio::spawn(async move {
        axum::serve(listener, app(state)).await.unwrap();
    });
    format!("http://{addr}")
}

/// The default method, as the server runs it.
pub fn default_method() -> Arc<dyn Matcher> {
    pdcmatch::server::matcher_by_name("axiomatic").expect("axiomatic matcher")
}

/// A bent torus with `n_major * n_minor` vertices (no degenerate eigenspaces to speak of).
pub fn shape(n_major: usize, n_minor: usize, bend: f64) -> TriMesh {
    let mut t = shapes::torus(n_major, n_minor, 1.0, 0.35);
    for p in &mut t.positions {
        p[0] *= 1.0 + 0.2 * p[1].max(0.0);
    }
    shapes::bend(&t, bend)
}

pub fn off(m: &TriMesh) -> Vec<u8> {
    write_mesh(m, MeshFormat::Off)
}

pub fn ply(m: &TriMesh) -> Vec<u8> {
    write_mesh(m, MeshFormat::Ply)
}

/// `{"vertices": .., "faces": ..}`.
pub fn json_mesh(m: &TriMesh) -> serde_json::Value {
    serde_json::json!({"vertices": m.positions, "faces": m.faces})
}

pub fn part(bytes: Vec<u8>, name: &str) -> reqwest::multipart::Part {
    reqwest::multipart::Part::bytes(bytes).file_name(name.to_string())
}

pub fn form(
    src: Vec<u8>,
    src_name: &str,
    tgt: Vec<u8>,
    tgt_name: &str,
) -> reqwest::multipart::Form {
    reqwest::multipart::Form::new()
        .part("source", part(src, src_name))
        .part("target", part(tgt, tgt_name))
}

/// Once armed, sleeps `delay` in 5 ms steps checking the flag, then runs the default method.
/// Counts runs and cancellations seen while armed (unarmed, e.g. for the self-test, it is the
/// default method).
pub struct SlowMatcher {
    pub delay: Duration,
    pub armed: std::sync::atomic::AtomicBool,
    pub cancelled: AtomicUsize,
    pub started: AtomicUsize,
}

impl SlowMatcher {
    pub fn arm(&self) {
        self.armed.store(true, Ordering::SeqCst);
    }

    pub fn new(delay: Duration) -> Arc<Self> {
        Arc::new(Self {
            delay,
            armed: std::sync::atomic::AtomicBool::new(false),
            cancelled: AtomicUsize::new(0),
            started: AtomicUsize::new(0),
        })
    }
}

impl Matcher for SlowMatcher {
    fn name(&self) -> &str {
        "axiomatic"
    }

    fn match_shapes(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
    ) -> Result<MatchResult, MatchError> {
        if !self.armed.load(Ordering::SeqCst) {
            return default_method().match_shapes(source, target, cancel);
        }
        self.started.fetch_add(1, Ordering::SeqCst);
        let t = std::time::Instant::now();
        while t.elapsed() < self.delay {
            if cancel.is_cancelled() {
                self.cancelled.fetch_add(1, Ordering::SeqCst);
                return Err(MatchError::Cancelled);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        default_method().match_shapes(source, target, cancel)
    }
}

/// Polls `f` every 10 ms until it holds or `timeout` passes.
pub async fn eventually(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let t = std::time::Instant::now();
    while t.elapsed() < timeout {
        if f() {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    f()
}

/// The replica's `/metrics` page.
pub async fn metrics(client: &reqwest::Client, base: &str) -> String {
    client
        .get(format!("{base}/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap()
}

/// Sum of all series of a Prometheus metric whose line starts with `prefix`.
pub fn metric_sum(text: &str, prefix: &str) -> f64 {
    text.lines()
        .filter(|l| l.starts_with(prefix))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}
