//! `app()` driven with `tower::ServiceExt::oneshot` (no socket): health and readiness, request
//! ids, compression, metrics, the OpenAPI document.

mod support;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use pdcmatch::server::{AppState, app};
use support::*;
use tower::ServiceExt;

async fn get(state: &AppState, uri: &str, headers: &[(&str, &str)]) -> axum::response::Response {
    let mut req = Request::get(uri);
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    app(state.clone())
        .oneshot(req.body(Body::empty()).unwrap())
        .await
        .unwrap()
}

async fn body(res: axum::response::Response) -> Vec<u8> {
    axum::body::to_bytes(res.into_body(), usize::MAX)
        .await
        .unwrap()
        .to_vec()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn readiness_follows_self_test_and_draining() {
    let state = AppState::new(config(), default_method()).unwrap();
    for p in ["/health/live", "/v2/health/live"] {
        assert_eq!(get(&state, p, &[]).await.status(), StatusCode::OK);
    }
    for p in ["/health/ready", "/v2/health/ready"] {
        assert_eq!(
            get(&state, p, &[]).await.status(),
            StatusCode::SERVICE_UNAVAILABLE
        );
    }
    state.self_test().await.unwrap();
    for p in ["/health/ready", "/v2/health/ready"] {
        assert_eq!(get(&state, p, &[]).await.status(), StatusCode::OK);
    }
    state.begin_drain();
    assert_eq!(
        get(&state, "/health/ready", &[]).await.status(),
        StatusCode::SERVICE_UNAVAILABLE
    );
    assert_eq!(
        get(&state, "/health/live", &[]).await.status(),
        StatusCode::OK
    );
    // New work is refused while draining.
    let req = Request::post("/v1/match")
        .header("content-type", "application/json")
        .body(Body::from("{}"))
        .unwrap();
    let res = app(state.clone()).oneshot(req).await.unwrap();
    assert_eq!(res.status(), StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(res.headers()["retry-after"], "1");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn request_ids_compression_metrics_and_openapi() {
    let state = ready_state(config(), default_method()).await;
    // x-request-id: echoed when given, generated otherwise.
    let res = get(&state, "/health/live", &[("x-request-id", "abc-42")]).await;
    assert_eq!(res.headers()["x-request-id"], "abc-42");
    let res = get(&state, "/health/live", &[]).await;
    assert!(res.headers()["x-request-id"].to_str().unwrap().len() >= 16);

    // The OpenAPI document lists only routes that exist (and is compressed on request).
    let res = get(&state, "/openapi.json", &[("accept-encoding", "gzip")]).await;
    assert_eq!(res.status(), StatusCode::OK);
    assert_eq!(res.headers()["content-encoding"], "gzip");
    let res = get(&state, "/openapi.json", &[]).await;
    let doc: serde_json::Value = serde_json::from_slice(&body(res).await).unwrap();
    let paths = doc["paths"].as_object().unwrap();
    assert!(paths.len() >= 11);
    for (path, ops) in paths {
        let uri = path.replace("{id}", "0");
        for method in ops
            .as_object()
            .unwrap()
            .keys()
            .filter(|m| *m != "parameters")
        {
            let req = Request::builder()
                .method(method.to_uppercase().as_str())
                .uri(&uri)
                .body(Body::empty())
                .unwrap();
            let res = app(state.clone()).oneshot(req).await.unwrap();
            let ok = res.status() != StatusCode::METHOD_NOT_ALLOWED;
            let routed = if res.status() == StatusCode::NOT_FOUND {
                // Unknown ids give a problem naming the id, not "no such route".
                let b = String::from_utf8(body(res).await).unwrap();
                !b.contains("no such route")
            } else {
                true
            };
            assert!(ok && routed, "{method} {path} is not routed");
        }
    }

    // Metrics in the Prometheus format, with build info and per-route counters.
    let text = String::from_utf8(body(get(&state, "/metrics", &[]).await).await).unwrap();
    for name in [
        "pdcmatch_build_info{",
        "pdcmatch_http_requests_total{",
        "pdcmatch_http_request_duration_seconds_bucket{",
        "pdcmatch_queue_depth",
        "pdcmatch_busy_workers",
        "pdcmatch_cache_bytes",
        "pdcmatch_jobs{",
        "pdcmatch_stage_duration_seconds_bucket{",
    ] {
        assert!(text.contains(name), "missing {name}");
    }
}
