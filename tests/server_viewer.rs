//! The viewer's routes in the router (no browser; `tests/viewer_browser.rs` drives a real one):
//! the page and every file it loads are served from the binary with their content types,
//! `no-cache` + ETag (304 on a match), nothing loaded from another origin, and
//! `GET /v1/meshes/{id}/geometry` returns the uploaded mesh exactly, in the vertex order a match
//! indexes.

mod support;

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use pdcmatch::server::{AppState, app};
use serde_json::{Value, json};
use support::*;
use tower::ServiceExt;

async fn call(
    state: &AppState,
    method: &str,
    uri: &str,
    headers: &[(header::HeaderName, &str)],
    body: Vec<u8>,
) -> axum::response::Response<Vec<u8>> {
    let mut req = Request::builder().method(method).uri(uri);
    for (k, v) in headers {
        req = req.header(k, *v);
    }
    let res = app(state.clone())
        .oneshot(req.body(Body::from(body)).unwrap())
        .await
        .unwrap();
    let (parts, body) = res.into_parts();
    let bytes = axum::body::to_bytes(body, usize::MAX).await.unwrap();
    axum::response::Response::from_parts(parts, bytes.to_vec())
}

fn header_of(res: &axum::response::Response<Vec<u8>>, name: header::HeaderName) -> &str {
    res.headers()
        .get(&name)
        .and_then(|v| v.to_str().ok())
        .unwrap_or_else(|| panic!("no {name} header"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn page_and_its_files_are_served_from_the_binary() {
    let state = ready_state(config(), default_method()).await;
    let page = call(&state, "GET", "/viewer", &[], Vec::new()).await;
    assert_eq!(page.status(), StatusCode::OK);
    assert_eq!(
        header_of(&page, header::CONTENT_TYPE),
        "text/html; charset=utf-8"
    );
    assert!(
        header_of(&page, header::CONTENT_SECURITY_POLICY).contains("script-src 'self'"),
        "the page must not be allowed to load scripts from elsewhere"
    );
    let html = String::from_utf8(page.body().clone()).unwrap();
    assert!(html.contains("id=\"view\"") && html.contains("id=\"run\""));

    let files = [
        ("/viewer/viewer.js", "text/javascript; charset=utf-8"),
        ("/viewer/render.js", "text/javascript; charset=utf-8"),
        ("/viewer/viewer.css", "text/css; charset=utf-8"),
    ];
    let mut texts = vec![html.clone()];
    for (uri, content_type) in files {
        let res = call(&state, "GET", uri, &[], Vec::new()).await;
        assert_eq!(res.status(), StatusCode::OK, "{uri}");
        assert_eq!(header_of(&res, header::CONTENT_TYPE), content_type, "{uri}");
        assert_eq!(header_of(&res, header::CACHE_CONTROL), "no-cache", "{uri}");
        assert_eq!(header_of(&res, header::X_CONTENT_TYPE_OPTIONS), "nosniff");
        let text = String::from_utf8(res.body().clone()).unwrap();
        assert!(!text.is_empty(), "{uri}");
        texts.push(text);
    }
    // The page and the scripts reference exactly these files (relative to /viewer).
    assert!(
        html.contains("src=\"viewer/viewer.js\"") && html.contains("href=\"viewer/viewer.css\"")
    );
    assert!(texts[1].contains("from './render.js'"));
    // No CDN or any other origin: nothing in the files names a URL with a scheme.
    for (text, uri) in texts
        .iter()
        .zip(["/viewer", files[0].0, files[1].0, files[2].0])
    {
        for scheme in ["http://", "https://", "//cdn"] {
            assert!(!text.contains(scheme), "{uri} mentions {scheme}");
        }
    }

    // Revalidation: the ETag answers 304 without a body; another tag gets the file.
    let etag = header_of(&page, header::ETAG).to_string();
    let again = call(
        &state,
        "GET",
        "/viewer",
        &[(header::IF_NONE_MATCH, etag.as_str())],
        Vec::new(),
    )
    .await;
    assert_eq!(again.status(), StatusCode::NOT_MODIFIED);
    assert!(again.body().is_empty());
    let stale = call(
        &state,
        "GET",
        "/viewer",
        &[(header::IF_NONE_MATCH, "\"0000\"")],
        Vec::new(),
    )
    .await;
    assert_eq!(stale.status(), StatusCode::OK);
}

async fn upload(state: &AppState, mesh: &pdcmatch::mesh::TriMesh) -> String {
    let res = call(
        state,
        "POST",
        "/v1/meshes",
        &[(header::CONTENT_TYPE, "application/json")],
        serde_json::to_vec(&json_mesh(mesh)).unwrap(),
    )
    .await;
    assert!(res.status().is_success(), "{}", res.status());
    let v: Value = serde_json::from_slice(res.body()).unwrap();
    v["mesh_id"].as_str().unwrap().to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn geometry_returns_the_uploaded_mesh_in_the_order_matches_index() {
    let state = ready_state(config(), default_method()).await;
    let (src, tgt) = (shape(20, 10, 0.3), shape(18, 11, 0.6));
    let (src_id, tgt_id) = (upload(&state, &src).await, upload(&state, &tgt).await);

    let res = call(
        &state,
        "GET",
        &format!("/v1/meshes/{src_id}/geometry"),
        &[],
        Vec::new(),
    )
    .await;
    assert_eq!(res.status(), StatusCode::OK);
    assert_eq!(header_of(&res, header::CONTENT_TYPE), "application/json");
    let g: Value = serde_json::from_slice(res.body()).unwrap();
    assert_eq!(g["mesh_id"], src_id.as_str());
    assert_eq!(g["vertices"], json!(src.positions), "positions differ");
    assert_eq!(g["faces"], json!(src.faces), "faces differ");

    // A match of the two ids indexes these vertices.
    let body = json!({"source": {"mesh_id": src_id}, "target": {"mesh_id": tgt_id}});
    let res = call(
        &state,
        "POST",
        "/v1/match",
        &[(header::CONTENT_TYPE, "application/json")],
        serde_json::to_vec(&body).unwrap(),
    )
    .await;
    assert_eq!(
        res.status(),
        StatusCode::OK,
        "{}",
        String::from_utf8_lossy(res.body())
    );
    let m: Value = serde_json::from_slice(res.body()).unwrap();
    assert_eq!(
        m["target_from_source"].as_array().map(Vec::len),
        Some(src.n_vertices())
    );
    assert_eq!(m["n_target"], tgt.n_vertices());

    // Unknown ids are a problem that names the id.
    let res = call(&state, "GET", "/v1/meshes/nope/geometry", &[], Vec::new()).await;
    assert_eq!(res.status(), StatusCode::NOT_FOUND);
    assert_eq!(
        header_of(&res, header::CONTENT_TYPE),
        "application/problem+json"
    );
    let p: Value = serde_json::from_slice(res.body()).unwrap();
    assert_eq!(p["code"], "not_found");
    assert!(p["detail"].as_str().unwrap_or("").contains("nope"), "{p}");
    // Deleted meshes are gone from /geometry too.
    let res = call(
        &state,
        "DELETE",
        &format!("/v1/meshes/{tgt_id}"),
        &[],
        Vec::new(),
    )
    .await;
    assert_eq!(res.status(), StatusCode::NO_CONTENT);
    let res = call(
        &state,
        "GET",
        &format!("/v1/meshes/{tgt_id}/geometry"),
        &[],
        Vec::new(),
    )
    .await;
    assert_eq!(res.status(), StatusCode::NOT_FOUND);
}
