//! `/openapi.json`, generated from the handlers' `#[utoipa::path]` annotations and the
//! `ToSchema` types they name, so the document cannot drift from the code the way a
//! hand-written file did. `tests/server_openapi.rs` checks it against the router. Hand-built
//! schemas of the request and response types are in [`super::schema`].

use std::sync::OnceLock;

use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use utoipa::OpenApi;

use super::error::AppError;
use super::{handlers, telemetry, uploads, viewer};

#[derive(OpenApi)]
#[openapi(
    info(
        title = "pdcmatch",
        description = "Dense non-rigid shape correspondence. Errors are \
            `application/problem+json` (RFC 9457) with a stable `code`; 503 responses carry \
            `Retry-After`; every response carries `x-request-id`.",
    ),
    paths(
        handlers::match_sync,
        uploads::upload_mesh,
        uploads::get_mesh,
        uploads::delete_mesh,
        uploads::get_geometry,
        handlers::list_models,
        handlers::create_job,
        handlers::get_job,
        handlers::cancel_job,
        handlers::live,
        handlers::ready,
        handlers::live_v2,
        handlers::ready_v2,
        telemetry::render,
        openapi,
        viewer::page,
        viewer::script,
        viewer::renderer,
        viewer::style,
    ),
    tags(
        (name = "match", description = "Synchronous matching"),
        (name = "meshes", description = "Uploaded, content-addressed meshes prepared once"),
        (name = "models", description = "The shipped models a request may name"),
        (name = "jobs", description = "Asynchronous matches: 202 + Location, poll, cancel"),
        (name = "health", description = "Liveness and readiness (also as OIP v2 aliases)"),
        (name = "meta", description = "Metrics and this document"),
        (name = "viewer", description = "The match viewer in the browser (static files)"),
    ),
)]
pub struct ApiDoc;

/// The document as JSON, built once (it depends only on the code).
fn document() -> Result<&'static str, AppError> {
    static DOC: OnceLock<Result<String, String>> = OnceLock::new();
    DOC.get_or_init(|| ApiDoc::openapi().to_json().map_err(|e| e.to_string()))
        .as_deref()
        .map_err(|e| AppError::internal(format!("OpenAPI document: {e}")))
}

/// `GET /openapi.json`: the API description.
#[utoipa::path(get, path = "/openapi.json", tag = "meta", summary = "This document",
    operation_id = "openapi",
    responses((status = 200, description = "OpenAPI 3.1, generated from the code",
        content_type = "application/json")))]
pub async fn openapi() -> Response {
    match document() {
        Ok(doc) => {
            let mut res = doc.into_response();
            res.headers_mut().insert(
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/json"),
            );
            res
        }
        Err(e) => e.into_response(),
    }
}
