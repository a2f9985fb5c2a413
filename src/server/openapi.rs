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
    modifiers(&KeyedResponses),
)]
pub struct ApiDoc;

/// Adds the answers of the API-key middleware (`super::auth`), which runs before every `/v1/`
/// handler, to each `/v1/` operation: `401 unauthorized` and `429 rate_limited`.
struct KeyedResponses;

impl utoipa::Modify for KeyedResponses {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        let problem = |description: &str, retry: bool| {
            let mut r = serde_json::json!({
                "description": description,
                "content": {"application/problem+json": {
                    "schema": {"$ref": "#/components/schemas/Problem"}}},
            });
            if retry {
                r["headers"] = serde_json::json!({"Retry-After": {
                    "description": "Seconds to wait before retrying",
                    "schema": {"type": "integer", "format": "int64", "minimum": 0}}});
            }
            serde_json::from_value::<utoipa::openapi::Response>(r).ok()
        };
        let (Some(unauthorized), Some(limited)) = (
            problem(
                "`unauthorized`: the server has API keys (`--api-keys-file`) and the request \
                 presents none or an unknown one (`Authorization: Bearer KEY` or `X-API-Key`)",
                false,
            ),
            problem(
                "`rate_limited`: the tenant is over its rate or its concurrency limit",
                true,
            ),
        ) else {
            return;
        };
        for (path, item) in doc.paths.paths.iter_mut() {
            if !super::auth::is_protected(path) {
                continue;
            }
            let ops = [
                &mut item.get,
                &mut item.put,
                &mut item.post,
                &mut item.delete,
                &mut item.patch,
            ];
            for op in ops.into_iter().flatten() {
                let responses = &mut op.responses.responses;
                responses
                    .entry("401".into())
                    .or_insert_with(|| unauthorized.clone().into());
                responses
                    .entry("429".into())
                    .or_insert_with(|| limited.clone().into());
            }
        }
    }
}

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
