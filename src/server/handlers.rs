//! HTTP handlers of matches, jobs and health (`/v1/meshes` is in `uploads`). Each decodes its
//! request, checks what can be checked without CPU work (mesh ids, idempotency, admission), and
//! hands the rest to the worker pool. The `#[utoipa::path]` on each is its `/openapi.json` entry.

use axum::Json;
use axum::extract::{Path, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};

use super::auth::Tenant;
use super::error::{AppError, Problem, RETRY_AFTER_S};
use super::input::{self, JsonMatch, MatchMultipart, MatchRequest, MeshInput};
use super::jobs::JobView;
use super::schema::Binary;
use super::state::AppState;
use super::state_clock::StateClock;
use super::work::{MatchResponse, MatchWork, Side, run_match};
use crate::cancel::CancelFlag;

/// Looks up mesh ids, picks `k` and checks the options.
async fn resolve(
    state: &AppState,
    tenant: &Tenant,
    req: MatchRequest,
) -> Result<MatchWork, AppError> {
    if req.options.deadline_ms == Some(0) {
        return Err(AppError::bad_request(
            "options.deadline_ms = 0: give at least 1 (milliseconds), or leave it out for the \
             server's deadline",
        ));
    }
    if let Some(m) = &req.options.method
        && m != state.matcher.name()
    {
        return Err(AppError::bad_request(format!(
            "method `{m}` is not served here; this server runs `{}`",
            state.matcher.name()
        )));
    }
    let matcher = state.models.resolve(req.options.model.as_deref())?;
    let (source, target) = (
        side(state, tenant, req.source).await?,
        side(state, tenant, req.target).await?,
    );
    let stored_k = [&source, &target].into_iter().find_map(|s| match s {
        Side::Stored(m) => Some(m.k),
        Side::Input(_) => None,
    });
    let k = req.options.k.or(stored_k).unwrap_or(state.config.k);
    super::work::prepare_params(state, matcher.as_ref(), k)?;
    Ok(MatchWork {
        source,
        target,
        options: req.options,
        k,
    })
}

/// A side of a request, its mesh id looked up in the backend (among the tenant's meshes).
async fn side(state: &AppState, tenant: &Tenant, input: MeshInput) -> Result<Side, AppError> {
    match input {
        MeshInput::Id(id) => {
            let stored = match super::scope::mesh_backend_id(tenant, &id) {
                Some(backend_id) => state.backend.get_mesh(&backend_id).await?,
                None => None,
            };
            stored
                .map(Side::Stored)
                .ok_or_else(|| AppError::not_found(format!("no mesh with id {id}")))
        }
        other => Ok(Side::Input(other)),
    }
}

/// The backend id of the job `id` of `tenant`, or `not_found`.
fn job_id(tenant: &Tenant, id: &str) -> Result<String, AppError> {
    super::scope::job_backend_id(tenant, id)
        .ok_or_else(|| AppError::not_found(format!("no job with id {id}")))
}

/// A job as its tenant sees it.
fn job_view(tenant: &Tenant, job: &super::jobs::JobRecord) -> JobView {
    let mut view = job.view();
    view.id = super::scope::job_client_id(tenant, &job.id);
    view
}

/// `POST /v1/match`: a synchronous match (multipart files or JSON).
#[utoipa::path(
    post,
    path = "/v1/match",
    tag = "match",
    summary = "Match two meshes synchronously",
    description = "Multipart parts `source` and `target` (mesh files in any supported format) and \
        an optional JSON part `options`, or a JSON body whose sides are inline arrays or mesh ids \
        from `POST /v1/meshes`. With `Accept: application/x-protobuf` the result is the protobuf \
        message `pdcmatch.v1.MatchResponse` (proto/pdcmatch/v1/match.proto) instead of JSON.",
    request_body(
        description = "Two meshes and options",
        content(
            (MatchMultipart = "multipart/form-data"),
            (JsonMatch = "application/json"),
        ),
    ),
    responses(
        (status = 200, description = "The correspondence", content(
            (MatchResponse = "application/json"),
            (Binary = "application/x-protobuf"),
        )),
        (status = 400, description = "`bad_request`: malformed body, missing or unknown part or \
            field, `k` out of range, a method this server does not run",
            body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "`not_found`: an unknown `mesh_id`",
            body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "`payload_too_large` (body over the limit) or \
            `mesh_too_large` (too many vertices or faces)",
            body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "`unsupported_media_type` (request content type) or \
            `unsupported_format` (mesh file format)",
            body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "`invalid_mesh`, `invalid_input` or `numerical_failure`: \
            the mesh cannot be matched",
            body = Problem, content_type = "application/problem+json"),
        (status = 500, description = "`internal`: a fault of the service, never bad input",
            body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "`overloaded`: queue full, too many requests in flight, or \
            draining; `backend_unavailable`: the shared state backend (Redis) is unreachable",
            body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds to wait before retrying"))),
        (status = 504, description = "`deadline_exceeded`: `deadline_ms` or the server's \
            deadline passed", body = Problem, content_type = "application/problem+json"),
    ),
)]
pub async fn match_sync(State(state): State<AppState>, tenant: Tenant, req: Request) -> Response {
    let accept = super::proto::wants_protobuf(req.headers());
    let result = async {
        state.admit()?;
        let work = resolve(&state, &tenant, input::match_request(req).await?).await?;
        let until = super::jobrun::deadline(&state, &work);
        let st = state.clone();
        state
            .pool
            .run(CancelFlag::new(), until, move |c| {
                run_match(&st, &work, c, &|_, _| {})
            })
            .await
    }
    .await;
    match result {
        Ok(r) if accept => super::proto::response(&r),
        Ok(r) => Json(r).into_response(),
        Err(e) => e.into_response(),
    }
}

pub(super) fn retry_after(res: &mut Response) {
    res.headers_mut()
        .insert(header::RETRY_AFTER, HeaderValue::from(RETRY_AFTER_S));
}

/// `POST /v1/jobs`: queues a match and answers 202 with its `Location`.
#[utoipa::path(
    post,
    path = "/v1/jobs",
    tag = "jobs",
    summary = "Queue a match (same body as /v1/match; Idempotency-Key honoured)",
    params(
        ("Idempotency-Key" = Option<String>, Header,
            description = "1-256 ASCII chars: a retry with the same key and body returns the \
                existing job (200); the same key with another body is a 422"),
    ),
    request_body(
        description = "Two meshes and options, as for /v1/match",
        content(
            (MatchMultipart = "multipart/form-data"),
            (JsonMatch = "application/json"),
        ),
    ),
    responses(
        (status = 202, description = "Queued; poll the Location", body = JobView, headers(
            ("Location" = String, description = "`/v1/jobs/{id}`"),
            ("Retry-After" = u64, description = "Seconds to wait before polling"),
        )),
        (status = 200, description = "The existing job of this Idempotency-Key", body = JobView,
            headers(
                ("Location" = String, description = "`/v1/jobs/{id}`"),
                ("Retry-After" = u64, description = "Seconds to wait before polling"),
            )),
        (status = 400, description = "`bad_request`: malformed body or options, a bad \
            Idempotency-Key", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "`not_found`: an unknown `mesh_id`",
            body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "`payload_too_large` or `mesh_too_large`",
            body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "`unsupported_media_type`",
            body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "`idempotency_key_reused`: the key was used with another \
            body", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "`overloaded`: queue full, too many requests in flight, or \
            draining; `backend_unavailable`: the shared state backend (Redis) is unreachable",
            body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds to wait before retrying"))),
    ),
)]
pub async fn create_job(
    State(state): State<AppState>,
    tenant: Tenant,
    headers: HeaderMap,
    req: Request,
) -> Result<Response, AppError> {
    state.admit()?;
    let idem = match headers.get("idempotency-key") {
        Some(v) => Some(
            v.to_str()
                .ok()
                .filter(|s| !s.is_empty() && s.len() <= 256)
                .map(|k| super::scope::idempotency_key(&tenant, k))
                .ok_or_else(|| {
                    AppError::bad_request("Idempotency-Key must be 1-256 ASCII chars")
                })?,
        ),
        None => None,
    };
    let req = input::match_request(req).await?;
    let options_debug = format!("{:?}", req.options);
    let size = match (&req.source, &req.target) {
        (MeshInput::File { bytes: a, .. }, MeshInput::File { bytes: b, .. }) => a.len() + b.len(),
        _ => 0,
    };
    let fp = input::cpu_inline(size, || input::fingerprint(&req, &options_debug));
    let work = resolve(&state, &tenant, req).await?;
    // With the shared queue, any replica's workers run it; else this replica's pool.
    if let Some(queue) = &state.queue {
        let (job, new) = queue
            .submit(fp, idem.as_deref(), super::jobspec::encode(&work)?)
            .await?;
        // With the run's line, the job's whole state time (`scripts/replicas_bench.sh`).
        if let Some(clock) = StateClock::current() {
            tracing::info!(job = %job.id, new, state_ms = clock.elapsed().as_secs_f64() * 1e3, "job queued");
        }
        return Ok(job_accepted(&tenant, &job, new));
    }
    let (job, new) = state.backend.create_job(fp, idem.as_deref()).await?;
    if new {
        let cancel = CancelFlag::new();
        let handle = match super::jobrun::start(&state, &job.id, work, cancel.clone()) {
            Ok(h) => h,
            Err(e) => {
                // Best effort: a record left behind is a queued job that never runs, until
                // its TTL; the client got the 503 and retries.
                let _ = state.backend.discard_job(&job.id, idem.as_deref()).await;
                return Err(e);
            }
        };
        state.running.insert(&job.id, cancel.clone());
        tokio::spawn(super::jobrun::complete(
            state.clone(),
            job.id.clone(),
            cancel,
            handle,
        ));
    }
    Ok(job_accepted(&tenant, &job, new))
}

/// 202 with the new job (200: the existing job of an Idempotency-Key), its `Location` and a
/// `Retry-After` for polling.
fn job_accepted(tenant: &Tenant, job: &super::jobs::JobRecord, new: bool) -> Response {
    let status = if new {
        StatusCode::ACCEPTED
    } else {
        StatusCode::OK
    };
    let view = job_view(tenant, job);
    let loc = format!("/v1/jobs/{}", view.id);
    let mut res = (status, Json(view)).into_response();
    if let Ok(v) = HeaderValue::from_str(&loc) {
        res.headers_mut().insert(header::LOCATION, v);
    }
    retry_after(&mut res);
    res
}

/// `GET /v1/jobs/{id}`.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}",
    tag = "jobs",
    summary = "Job status and result",
    params(("id" = String, Path, description = "The job id from `POST /v1/jobs`")),
    responses(
        (status = 200, description = "The job (with `result` once succeeded, `error` once \
            failed)", body = JobView,
            headers(("Retry-After" = u64, description = "While the job is not finished"))),
        (status = 404, description = "`not_found`: no such job (or it was forgotten)",
            body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "`backend_unavailable`: the shared state backend (Redis) \
            is unreachable", body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds to wait before retrying"))),
    ),
)]
pub async fn get_job(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> Result<Response, AppError> {
    let job = state
        .backend
        .get_job(&job_id(&tenant, &id)?)
        .await?
        .ok_or_else(|| AppError::not_found(format!("no job with id {id}")))?;
    let view = job_view(&tenant, &job);
    let done = view.status.is_final();
    let mut res = Json(view).into_response();
    if !done {
        retry_after(&mut res);
    }
    Ok(res)
}

/// `DELETE /v1/jobs/{id}`: cancels the job (a no-op once it finished).
#[utoipa::path(
    delete,
    path = "/v1/jobs/{id}",
    tag = "jobs",
    summary = "Cancel a job",
    description = "A queued job is cancelled at once, a running one at its next check; a \
        finished job is unchanged.",
    params(("id" = String, Path, description = "The job id from `POST /v1/jobs`")),
    responses(
        (status = 200, description = "The job after the request", body = JobView),
        (status = 404, description = "`not_found`: no such job",
            body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "`backend_unavailable`: the shared state backend (Redis) \
            is unreachable", body = Problem, content_type = "application/problem+json",
            headers(("Retry-After" = u64, description = "Seconds to wait before retrying"))),
    ),
)]
pub async fn cancel_job(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> Result<Response, AppError> {
    let backend_id = job_id(&tenant, &id)?;
    let job = state
        .backend
        .cancel_job(&backend_id)
        .await?
        .ok_or_else(|| AppError::not_found(format!("no job with id {id}")))?;
    // Running here: stop it now; elsewhere its replica's watcher sees the request.
    state.running.cancel(&backend_id);
    Ok(Json(job_view(&tenant, &job)).into_response())
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/health/live", tag = "health", summary = "Liveness",
    responses((status = 200, description = "Alive")))]
pub async fn live() -> StatusCode {
    StatusCode::OK
}

/// The Open Inference Protocol v2 alias of [`live`] (its own function so the alias path is
/// documented too).
#[utoipa::path(get, path = "/v2/health/live", tag = "health",
    summary = "Liveness (Open Inference Protocol alias)",
    responses((status = 200, description = "Alive")))]
pub async fn live_v2() -> StatusCode {
    live().await
}

/// Readiness: self-test passed and not draining (503 otherwise, empty body as in OIP v2).
#[utoipa::path(get, path = "/health/ready", tag = "health",
    summary = "Readiness (self-test passed, not draining, state backend reachable)",
    responses(
        (status = 200, description = "Ready"),
        (status = 503, description = "Not ready (self-test pending or failed, draining, or the \
            state backend unreachable); empty body", headers(("Retry-After" = u64, description = "Seconds to wait"))),
    ))]
pub async fn ready(state: State<AppState>) -> Response {
    readiness(&state).await
}

/// The Open Inference Protocol v2 alias of [`ready`].
#[utoipa::path(get, path = "/v2/health/ready", tag = "health",
    summary = "Readiness (Open Inference Protocol alias)",
    responses(
        (status = 200, description = "Ready"),
        (status = 503, description = "Not ready; empty body",
            headers(("Retry-After" = u64, description = "Seconds to wait"))),
    ))]
pub async fn ready_v2(state: State<AppState>) -> Response {
    readiness(&state).await
}

async fn readiness(state: &AppState) -> Response {
    if state.is_ready_now().await {
        StatusCode::OK.into_response()
    } else {
        let mut res = StatusCode::SERVICE_UNAVAILABLE.into_response();
        retry_after(&mut res);
        res
    }
}

/// Unknown routes.
pub async fn fallback() -> AppError {
    AppError::not_found("no such route")
}

/// A known route with a method it does not serve (axum adds the `Allow` header).
pub async fn method_not_allowed(method: axum::http::Method, uri: axum::http::Uri) -> AppError {
    AppError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        format!(
            "{method} is not served on {}; see /openapi.json for its methods",
            uri.path()
        ),
    )
}

/// Refuses a body whose declared `Content-Length` exceeds the body limit before reading any
/// of it (413).
pub async fn refuse_oversized(
    State(limit): State<usize>,
    req: Request,
    next: axum::middleware::Next,
) -> Response {
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    match declared {
        Some(n) if n > limit as u64 => AppError::payload_too_large(format!(
            "Content-Length {n} exceeds the server's body limit of {limit} bytes \
             (--body-limit); send a smaller mesh or raise the limit"
        ))
        .into_response(),
        _ => next.run(req).await,
    }
}

/// The models this server serves.
#[utoipa::path(get, path = "/v1/models", tag = "models",
    responses((status = 200, description = "The models a request's `model` option may name", body = super::models::ModelList)))]
pub async fn list_models(State(state): State<AppState>) -> Json<super::models::ModelList> {
    let served = &state.models;
    Json(if served.per_request() {
        super::models::ModelList {
            default: served.default_name().map(str::to_string),
            ..super::models::model_list()
        }
    } else {
        super::models::ModelList {
            models: Vec::new(),
            default: served.default_name().map(str::to_string),
            auto: false,
        }
    })
}
