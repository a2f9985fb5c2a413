//! `GET /viewer`: a match viewer in the browser. Its files (`assets/viewer/`) are embedded in
//! the binary, plain HTML, CSS and WebGL2 JavaScript with no CDN and no build step. The page
//! uploads two meshes through `POST /v1/meshes` (or takes mesh ids), reads their geometry from
//! `GET /v1/meshes/{id}/geometry`, runs `POST /v1/match` and draws both meshes side by side.

use std::sync::OnceLock;

use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};

/// The page's files: (name, content type, text).
const ASSETS: [(&str, &str, &str); 4] = [
    (
        "index.html",
        "text/html; charset=utf-8",
        include_str!("../../assets/viewer/index.html"),
    ),
    (
        "viewer.js",
        "text/javascript; charset=utf-8",
        include_str!("../../assets/viewer/viewer.js"),
    ),
    (
        "render.js",
        "text/javascript; charset=utf-8",
        include_str!("../../assets/viewer/render.js"),
    ),
    (
        "viewer.css",
        "text/css; charset=utf-8",
        include_str!("../../assets/viewer/viewer.css"),
    ),
];

/// Everything the page loads comes from this server: a CDN script or style would be refused.
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; \
    connect-src 'self'; img-src 'self' data:; base-uri 'none'; form-action 'none'; \
    frame-ancestors 'none'";

/// A strong ETag per file (blake3 of its text), computed once.
fn etags() -> &'static [String; 4] {
    static TAGS: OnceLock<[String; 4]> = OnceLock::new();
    TAGS.get_or_init(|| {
        ASSETS.map(|(_, _, text)| {
            let h = blake3::hash(text.as_bytes()).to_hex();
            format!("\"{}\"", &h.as_str()[..16])
        })
    })
}

/// Serves one embedded file: `no-cache` with an ETag, so a browser revalidates (a 304 when
/// unchanged) and never runs the scripts of an older binary.
fn asset(name: &str, headers: &HeaderMap) -> Response {
    let Some(i) = ASSETS.iter().position(|(n, _, _)| *n == name) else {
        return super::AppError::not_found(format!("no viewer file {name}")).into_response();
    };
    let (_, content_type, text) = ASSETS[i];
    let etag = &etags()[i];
    let fresh = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim() == etag || t.trim() == "*"));
    let mut res = if fresh {
        StatusCode::NOT_MODIFIED.into_response()
    } else {
        text.into_response()
    };
    let h = res.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    if let Ok(v) = HeaderValue::from_str(etag) {
        h.insert(header::ETAG, v);
    }
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    if name.ends_with(".html") {
        h.insert(
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(CSP),
        );
    }
    res
}

/// `GET /viewer`: the page.
#[utoipa::path(get, path = "/viewer", tag = "viewer", summary = "The match viewer (HTML)",
    description = "Pick or upload two meshes, run a match, and see both side by side: the \
        source coloured by position, the target through the map, the confidence as a heat map. \
        Query parameters for links and tests: `source` and `target` (mesh ids from \
        `POST /v1/meshes`) and `autorun=1` (match at once).",
    responses(
        (status = 200, description = "The page", content_type = "text/html"),
        (status = 304, description = "Unchanged since the `If-None-Match` ETag"),
    ))]
pub async fn page(headers: HeaderMap) -> Response {
    asset("index.html", &headers)
}

/// `GET /viewer/viewer.js`: the page's controller (uploads, match, colours, panel).
#[utoipa::path(get, path = "/viewer/viewer.js", tag = "viewer",
    summary = "The viewer's script (ES module)",
    responses(
        (status = 200, description = "JavaScript", content_type = "text/javascript"),
        (status = 304, description = "Unchanged since the `If-None-Match` ETag"),
    ))]
pub async fn script(headers: HeaderMap) -> Response {
    asset("viewer.js", &headers)
}

/// `GET /viewer/render.js`: the WebGL2 renderer (shading, two viewports, orbit controls).
#[utoipa::path(get, path = "/viewer/render.js", tag = "viewer",
    summary = "The viewer's WebGL2 renderer (ES module)",
    responses(
        (status = 200, description = "JavaScript", content_type = "text/javascript"),
        (status = 304, description = "Unchanged since the `If-None-Match` ETag"),
    ))]
pub async fn renderer(headers: HeaderMap) -> Response {
    asset("render.js", &headers)
}

/// `GET /viewer/viewer.css`: the page's style sheet.
#[utoipa::path(get, path = "/viewer/viewer.css", tag = "viewer",
    summary = "The viewer's style sheet",
    responses(
        (status = 200, description = "CSS", content_type = "text/css"),
        (status = 304, description = "Unchanged since the `If-None-Match` ETag"),
    ))]
pub async fn style(headers: HeaderMap) -> Response {
    asset("viewer.css", &headers)
}
