//! Handlers of `/v1/meshes`: uploads stored under their content id and prepared in the
//! background, so pipelines can match many scans against one template without re-sending it.

use axum::Json;
use axum::extract::{Path, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use tokio::time::Instant;

use super::auth::Tenant;
use super::error::{AppError, Problem};
use super::handlers::retry_after;
use super::input::{self, JsonMesh, MeshMultipart};
use super::meshes::{MeshStatus, MeshView};
use super::schema::Binary;
use super::state::AppState;
use super::work::{canonical, prepare_params, read_limits};
use crate::cancel::CancelFlag;
use crate::store::shape_key;

#[derive(serde::Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct UploadQuery {
    /// Eigenpairs to prepare (default: the server's `--k`; at most `--max-k`).
    #[param(minimum = 2)]
    k: Option<usize>,
}

/// `POST /v1/meshes[?k=K]`: stores a mesh under its content id and prepares it in the
/// background. 202 for a new mesh, 200 when it was already known.
#[utoipa::path(
    post,
    path = "/v1/meshes",
    tag = "meshes",
    summary = "Upload a mesh (content-addressed id; prepared in the background)",
    params(UploadQuery),
    request_body(
        description = "A mesh file as the multipart part `mesh` or the raw body \
            (`application/octet-stream` or any `model/*` type), or inline JSON arrays",
        content(
            (MeshMultipart = "multipart/form-data"),
            (JsonMesh = "application/json"),
            (Binary = "application/octet-stream"),
        ),
    ),
    responses(
        (status = 202, description = "Accepted, preparing", body = MeshView, headers(
            ("Location" = String, description = "`/v1/meshes/{id}`"),
            ("Retry-After" = u64, description = "Seconds to wait before polling"),
        )),
        (status = 200, description = "Known mesh, already prepared (or failed)", body = MeshView,
            headers(("Location" = String, description = "`/v1/meshes/{id}`"))),
        (status = 400, description = "`bad_request`: malformed body, a `mesh_id` instead of \
            arrays, `k` out of range", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "`payload_too_large` or `mesh_too_large`",
            body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "`unsupported_media_type` or `unsupported_format`",
            body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "`invalid_mesh`",
            body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "`quota_exceeded`: the tenant stores as many meshes or \
            bytes as its quota allows; delete some (or let unused ones expire), then retry",
            body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "`overloaded`: queue or mesh store full, or draining; \
            `backend_unavailable`: the shared state backend (Redis) is unreachable",
            body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds to wait before retrying"))),
    ),
)]
pub async fn upload_mesh(
    State(state): State<AppState>,
    tenant: Tenant,
    axum::extract::Query(q): axum::extract::Query<UploadQuery>,
    req: Request,
) -> Result<Response, AppError> {
    state.admit()?;
    let k = q.k.unwrap_or(state.config.k);
    let params = prepare_params(&state, state.matcher.as_ref(), k)?;
    let input = input::upload_request(req).await?;
    let limits = read_limits(&state);
    let until = Instant::now() + state.config.deadline;
    let key_params = params.clone();
    // Parsing and hashing are CPU work: one short job on the pool.
    let (mesh, key) = state
        .pool
        .run(CancelFlag::new(), until, move |_| {
            let mesh = canonical(&input, &limits)?;
            let key = shape_key(&mesh.mesh, &key_params);
            Ok((mesh, key))
        })
        .await?;
    // The backend entry is the tenant's; the prepared shape is shared by content.
    let backend_key = super::scope::mesh_key(&tenant, &key);
    let (entry, new) = state
        .backend
        .insert_mesh(tenant.name(), backend_key, mesh, k)
        .await?;
    let client_id = crate::store::key_hex(&key);
    if new {
        let (st, e) = (state.clone(), entry.clone());
        let handle = state.pool.start(CancelFlag::new(), until, move |c| {
            st.cache
                .get_or_prepare_shared(key, &e.mesh, &params, c)
                .map(|(s, _)| s.report.clone())
                .map_err(AppError::from)
        });
        match handle {
            Ok(h) => {
                let (st, e) = (state.clone(), entry.clone());
                tokio::spawn(async move {
                    if let Err(err) = st.backend.finish_mesh(&e, h.await).await {
                        tracing::warn!(mesh = %e.id, detail = %err.detail, "mesh status not recorded");
                    }
                });
            }
            Err(err) => {
                let _ = state.backend.remove_mesh(&entry.id).await;
                return Err(err);
            }
        }
    }
    let mut view = entry.view();
    view.mesh_id = client_id.clone();
    let status = match (new, view.status) {
        (true, _) | (false, MeshStatus::Preparing) => StatusCode::ACCEPTED,
        _ => StatusCode::OK,
    };
    let mut res = (status, Json(view)).into_response();
    if let Ok(v) = HeaderValue::from_str(&format!("/v1/meshes/{client_id}")) {
        res.headers_mut().insert(header::LOCATION, v);
    }
    if status == StatusCode::ACCEPTED {
        retry_after(&mut res);
    }
    Ok(res)
}

/// The stored mesh `id` of `tenant`, or `not_found`.
async fn stored_mesh(
    state: &AppState,
    tenant: &Tenant,
    id: &str,
) -> Result<std::sync::Arc<super::meshes::StoredMesh>, AppError> {
    let stored = match super::scope::mesh_backend_id(tenant, id) {
        Some(backend_id) => state.backend.get_mesh(&backend_id).await?,
        None => None,
    };
    stored.ok_or_else(|| AppError::not_found(format!("no mesh with id {id}")))
}

/// `GET /v1/meshes/{id}`.
#[utoipa::path(
    get,
    path = "/v1/meshes/{id}",
    tag = "meshes",
    summary = "Mesh status",
    params(("id" = String, Path, description = "The mesh id from `POST /v1/meshes`")),
    responses(
        (status = 200, description = "The mesh (with `report` once ready)", body = MeshView),
        (status = 404, description = "`not_found`: no such mesh",
            body = Problem, content_type = "application/problem+json"),
    ),
)]
pub async fn get_mesh(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> Result<Response, AppError> {
    let m = stored_mesh(&state, &tenant, &id).await?;
    let mut view = m.view();
    view.mesh_id = id;
    Ok(Json(view).into_response())
}

/// The positions and faces of an uploaded mesh, in the vertex order matches index.
#[derive(serde::Serialize, utoipa::ToSchema)]
#[schema(as = MeshGeometry)]
pub struct MeshGeometry {
    pub mesh_id: String,
    /// Vertex positions `[x, y, z]` in the uploaded file's units and order: vertex `i` here is
    /// vertex `i` of `target_from_source` and `confidence`.
    #[schema(schema_with = super::schema::vertices_schema)]
    pub vertices: Vec<[f64; 3]>,
    /// Triangles as 0-based vertex indices `[a, b, c]` (polygons as the reader triangulated
    /// them).
    #[schema(schema_with = super::schema::faces_schema)]
    pub faces: Vec<[u32; 3]>,
}

/// `GET /v1/meshes/{id}/geometry`: what a client needs to draw the mesh (the viewer uses it).
#[utoipa::path(
    get,
    path = "/v1/meshes/{id}/geometry",
    tag = "meshes",
    summary = "Mesh positions and faces (as parsed, in the order matches index)",
    params(("id" = String, Path, description = "The mesh id from `POST /v1/meshes`")),
    responses(
        (status = 200, description = "The parsed mesh", body = MeshGeometry),
        (status = 404, description = "`not_found`: no such mesh",
            body = Problem, content_type = "application/problem+json"),
    ),
)]
pub async fn get_geometry(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> Result<Response, AppError> {
    let m = stored_mesh(&state, &tenant, &id).await?;
    let mesh = &m.mesh.mesh;
    // About 60 bytes a vertex: serialize off the async threads when large.
    let body = input::cpu_inline(mesh.n_vertices() * 60, || {
        serde_json::to_vec(&MeshGeometry {
            mesh_id: id.clone(),
            vertices: mesh.positions.clone(),
            faces: mesh.faces.clone(),
        })
    })
    .map_err(|e| AppError::internal(format!("serializing the geometry of {id}: {e}")))?;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        body,
    )
        .into_response())
}

/// `DELETE /v1/meshes/{id}`: forgets the mesh and drops its prepared shape from memory.
#[utoipa::path(
    delete,
    path = "/v1/meshes/{id}",
    tag = "meshes",
    summary = "Forget a mesh",
    params(("id" = String, Path, description = "The mesh id from `POST /v1/meshes`")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 404, description = "`not_found`: no such mesh",
            body = Problem, content_type = "application/problem+json"),
    ),
)]
pub async fn delete_mesh(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> Result<StatusCode, AppError> {
    let removed = match super::scope::mesh_backend_id(&tenant, &id) {
        Some(backend_id) => state.backend.remove_mesh(&backend_id).await?,
        None => None,
    };
    let key = removed.ok_or_else(|| AppError::not_found(format!("no mesh with id {id}")))?;
    // Without tenants the backend key is the content key; with them, the id is.
    let content = super::scope::mesh_content_key(&id).unwrap_or(key);
    state.cache.invalidate(&content);
    Ok(StatusCode::NO_CONTENT)
}
