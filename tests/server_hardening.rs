//! What probing the service from outside found, each fixed and checked here: options checked
//! against the method before any work, small problem bodies, refusals on the header, 405
//! problems, and the listener's bounds (header and idle timeouts, a connection cap, h2c).

mod support;

use std::time::Duration;

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use pdcmatch::server::listen::ConnLimits;
use pdcmatch::server::{AppState, ServerConfig, app};
use serde_json::{Value, json};
use support::*;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tower::ServiceExt;

async fn send(
    state: &AppState,
    req: Request<Body>,
) -> (StatusCode, axum::http::HeaderMap, Vec<u8>) {
    let res = app(state.clone()).oneshot(req).await.unwrap();
    let (parts, body) = res.into_parts();
    let bytes = axum::body::to_bytes(body, usize::MAX).await.unwrap();
    (parts.status, parts.headers, bytes.to_vec())
}

fn post_json(uri: &str, v: &Value) -> Request<Body> {
    Request::post(uri)
        .header(header::CONTENT_TYPE, "application/json")
        .body(Body::from(v.to_string()))
        .unwrap()
}

fn problem(body: &[u8]) -> Value {
    serde_json::from_slice(body).unwrap_or_else(|e| {
        panic!(
            "not a JSON problem ({e}): {}",
            String::from_utf8_lossy(body)
        )
    })
}

/// The tetrahedron request of docs/internals.md ("More requests"), as written there.
fn tetrahedron_request() -> Value {
    let doc =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/internals.md")).unwrap();
    let start = doc
        .find("curl -fsS localhost:8080/v1/match -H 'content-type: application/json' -d '{")
        .expect("the inline example in docs/internals.md");
    let body = &doc[start..];
    let body = &body[body.find("-d '").unwrap() + 4..];
    let body = &body[..body.find("}'").unwrap() + 1];
    serde_json::from_str(body)
        .unwrap_or_else(|e| panic!("the documented body is not JSON ({e}): {body}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn documented_tetrahedron_matches_with_the_axiomatic_method() {
    let state = ready_state(config(), default_method()).await;
    let (status, _, body) = send(&state, post_json("/v1/match", &tetrahedron_request())).await;
    assert_eq!(status, StatusCode::OK, "{}", String::from_utf8_lossy(&body));
    let v: Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(v["target_from_source"].as_array().map(Vec::len), Some(4));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn k_below_the_learned_minimum_is_refused_before_any_work() {
    let learned = pdcmatch::server::matcher_by_name("learned").unwrap();
    let needed = learned.min_eigenpairs();
    let config = ServerConfig {
        k: needed,
        max_k: needed + 10,
        workers: 1,
        ..ServerConfig::default()
    };
    // Not self-tested: a refusal must not need the pool at all.
    let state = AppState::new(config, learned).unwrap();
    let (status, _, body) = send(&state, post_json("/v1/match", &tetrahedron_request())).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    let p = problem(&body);
    assert_eq!(p["code"], "bad_request");
    let detail = p["detail"].as_str().unwrap();
    assert!(detail.contains(&format!("at least {needed}")), "{detail}");
    // The same for an upload's `?k=` and for a job.
    let mesh = json_mesh(&shape(12, 6, 0.2));
    let (status, _, _) = send(&state, post_json("/v1/meshes?k=3", &mesh)).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    let (status, _, _) = send(&state, post_json("/v1/jobs", &tetrahedron_request())).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert!(state.pool.is_idle());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn small_problems_for_bad_options_bodies_and_methods() {
    let state = ready_state(config(), default_method()).await;
    let m = json_mesh(&shape(12, 6, 0.2));

    // deadline_ms: 0 is the caller's mistake, not a timeout.
    let req = json!({"source": m, "target": m, "options": {"deadline_ms": 0}});
    let (status, _, body) = send(&state, post_json("/v1/match", &req)).await;
    assert_eq!(
        status,
        StatusCode::BAD_REQUEST,
        "{}",
        String::from_utf8_lossy(&body)
    );
    assert!(
        problem(&body)["detail"]
            .as_str()
            .unwrap()
            .contains("deadline_ms")
    );

    // Echoed client input is capped: a 10 KB unknown field name.
    let long = "x".repeat(10_000);
    let req = json!({"source": m, "target": m, "options": {long.clone(): 1}});
    let (status, headers, body) = send(&state, post_json("/v1/match", &req)).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert_eq!(headers[header::CONTENT_TYPE], "application/problem+json");
    assert!(body.len() < 1024, "{} byte problem", body.len());

    // A declared Content-Length over the limit is refused on the header (nothing is read:
    // the body here is empty).
    let req = Request::post("/v1/match")
        .header(header::CONTENT_TYPE, "multipart/form-data; boundary=x")
        .header(header::CONTENT_LENGTH, (200u64 << 20).to_string())
        .body(Body::empty())
        .unwrap();
    let (status, _, body) = send(&state, req).await;
    assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE);
    assert_eq!(problem(&body)["code"], "payload_too_large");

    // 405 with a problem body and the Allow header.
    let req = Request::put("/v1/jobs").body(Body::empty()).unwrap();
    let (status, headers, body) = send(&state, req).await;
    assert_eq!(status, StatusCode::METHOD_NOT_ALLOWED);
    assert_eq!(headers[header::CONTENT_TYPE], "application/problem+json");
    assert!(headers.contains_key(header::ALLOW), "{headers:?}");
    assert_eq!(problem(&body)["code"], "method_not_allowed");
}

/// Serves `state` through the production accept loop with `limits`; returns the address.
async fn listen(state: AppState, limits: ConnLimits) -> std::net::SocketAddr {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(pdcmatch::server::listen::serve(
        listener,
        app(state),
        limits,
        std::future::pending(),
        Duration::from_secs(1),
    ));
    addr
}

/// Reads until the peer closes (`true`) or `within` passes (`false`).
async fn closed_within(s: &mut TcpStream, within: Duration) -> (bool, Vec<u8>) {
    let mut got = Vec::new();
    let r = tokio::time::timeout(within, async {
        let mut buf = [0u8; 4096];
        loop {
            match s.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(n) => got.extend_from_slice(&buf[..n]),
            }
        }
    })
    .await;
    (r.is_ok(), got)
}

fn limits() -> ConnLimits {
    ConnLimits {
        header_timeout: Duration::from_millis(500),
        idle_timeout: Duration::from_secs(1),
        body_timeout: Duration::from_millis(700),
        max_connections: 3,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dribbled_request_head_is_cut_off() {
    let state = AppState::new(config(), default_method()).unwrap();
    let addr = listen(state, limits()).await;
    let mut s = TcpStream::connect(addr).await.unwrap();
    // One byte every 100 ms: the head would take 3 s, the header timeout is 0.5 s.
    let head = b"GET /health/live HTTP/1.1\r\nhost: x\r\n\r\n";
    let mut cut = false;
    for b in head {
        if s.write_all(&[*b]).await.is_err() {
            cut = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
        // A closed socket shows as EOF on a non-blocking peek.
        let mut probe = [0u8; 1];
        if let Ok(Ok(0)) = tokio::time::timeout(Duration::from_millis(1), s.peek(&mut probe)).await
        {
            cut = true;
            break;
        }
    }
    assert!(cut, "the server waited for the whole dribbled head");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_trickled_body_is_answered_408_and_the_connection_closed() {
    let state = AppState::new(config(), default_method()).unwrap();
    let addr = listen(state, limits()).await;
    let mut s = TcpStream::connect(addr).await.unwrap();
    // The head at once, then one byte of the 1000-byte body every 100 ms (100 s in all; the
    // body timeout is 0.7 s).
    s.write_all(
        b"POST /v1/meshes HTTP/1.1\r\nhost: x\r\ncontent-type: application/octet-stream\r\n\
          content-length: 1000\r\n\r\n",
    )
    .await
    .unwrap();
    let mut got = Vec::new();
    let mut closed = false;
    for _ in 0..1000 {
        if s.write_all(b"O").await.is_err() {
            closed = true;
            break;
        }
        let mut buf = [0u8; 4096];
        match tokio::time::timeout(Duration::from_millis(100), s.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => {
                closed = true;
                break;
            }
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
            Err(_) => {}
        }
    }
    assert!(closed, "the server waited for the whole trickled body");
    // The 408 comes before the close; a reset for the unread rest may discard it here.
    let text = String::from_utf8_lossy(&got);
    eprintln!(
        "trickled body: {} bytes of answer before the close",
        got.len()
    );
    if !text.is_empty() {
        assert!(text.starts_with("HTTP/1.1 408"), "{text}");
        assert!(text.contains("\"code\":\"request_timeout\""), "{text}");
        assert!(text.contains("--body-timeout-s"), "{text}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_keep_alive_is_closed_and_connections_are_capped() {
    let state = AppState::new(config(), default_method()).unwrap();
    let addr = listen(state, limits()).await;
    // A served request, then silence: closed after the idle timeout (1 s; bound 10 s).
    let mut s = TcpStream::connect(addr).await.unwrap();
    s.write_all(b"GET /health/live HTTP/1.1\r\nhost: x\r\n\r\n")
        .await
        .unwrap();
    let (closed, got) = closed_within(&mut s, Duration::from_secs(10)).await;
    assert!(closed, "an idle keep-alive connection stayed open");
    assert!(
        got.starts_with(b"HTTP/1.1 200"),
        "{}",
        String::from_utf8_lossy(&got)
    );

    // Three idle connections hold every slot; the fourth is answered 503 and closed.
    let mut held = Vec::new();
    for _ in 0..3 {
        held.push(TcpStream::connect(addr).await.unwrap());
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let mut extra = TcpStream::connect(addr).await.unwrap();
    let (closed, got) = closed_within(&mut extra, Duration::from_secs(5)).await;
    assert!(closed);
    let text = String::from_utf8_lossy(&got);
    assert!(text.starts_with("HTTP/1.1 503"), "{text}");
    assert!(text.contains("retry-after: 1"), "{text}");
    assert!(text.contains("\"code\":\"overloaded\""), "{text}");
    drop(held);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn h2c_prior_knowledge_is_served() {
    let state = AppState::new(config(), default_method()).unwrap();
    let addr = listen(state, ConnLimits::default()).await;
    let mut s = TcpStream::connect(addr).await.unwrap();
    // The client preface and an empty SETTINGS frame.
    s.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n")
        .await
        .unwrap();
    s.write_all(&[0, 0, 0, 0x4, 0, 0, 0, 0, 0]).await.unwrap();
    let mut frame = [0u8; 9];
    tokio::time::timeout(Duration::from_secs(5), s.read_exact(&mut frame))
        .await
        .expect("no answer to the HTTP/2 preface")
        .expect("connection closed on the HTTP/2 preface");
    // The server's preface is a SETTINGS frame (type 4) on stream 0.
    assert_eq!(frame[3], 0x4, "frame {frame:?}");
    assert_eq!(&frame[5..9], &[0, 0, 0, 0]);
}
