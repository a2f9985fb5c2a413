//! HTTP handlers. Each decodes its request, checks what can be checked without CPU work (mesh
//! ids, idempotency, admission), and hands the rest to the worker pool.

use axum::Json;
use axum::extract::{Path, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use tokio::time::Instant;

use super::cache::shape_key;
use super::error::{AppError, RETRY_AFTER_S};
use super::input::{self, MatchRequest, MeshInput};
use super::meshes::MeshStatus;
use super::state::AppState;
use super::work::{MatchWork, Side, canonical, prepare_params, read_limits, run_match};
use crate::cancel::CancelFlag;

/// Looks up mesh ids, picks `k` and checks the options.
fn resolve(state: &AppState, req: MatchRequest) -> Result<MatchWork, AppError> {
    if let Some(m) = &req.options.method
        && m != state.matcher.name()
    {
        return Err(AppError::bad_request(format!(
            "method `{m}` is not served here; this server runs `{}`",
            state.matcher.name()
        )));
    }
    let side = |input: MeshInput| match input {
        MeshInput::Id(id) => state
            .meshes
            .get(&id)
            .map(Side::Stored)
            .ok_or_else(|| AppError::not_found(format!("no mesh with id {id}"))),
        other => Ok(Side::Input(other)),
    };
    let (source, target) = (side(req.source)?, side(req.target)?);
    let stored_k = [&source, &target].into_iter().find_map(|s| match s {
        Side::Stored(m) => Some(m.k),
        Side::Input(_) => None,
    });
    let k = req.options.k.or(stored_k).unwrap_or(state.config.k);
    if !(2..=state.config.max_k).contains(&k) {
        return Err(AppError::bad_request(format!(
            "k = {k} is outside 2..={}",
            state.config.max_k
        )));
    }
    Ok(MatchWork {
        source,
        target,
        options: req.options,
        k,
    })
}

fn deadline(state: &AppState, work: &MatchWork) -> Instant {
    let max = state.config.deadline;
    let d = work
        .options
        .deadline_ms
        .map_or(max, |ms| std::time::Duration::from_millis(ms).min(max));
    Instant::now() + d
}

/// `POST /v1/match`: a synchronous match (multipart files or JSON).
pub async fn match_sync(State(state): State<AppState>, req: Request) -> Response {
    let accept = super::proto::wants_protobuf(req.headers());
    let result = async {
        state.admit()?;
        let work = resolve(&state, input::match_request(req).await?)?;
        let until = deadline(&state, &work);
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

fn retry_after(res: &mut Response) {
    res.headers_mut()
        .insert(header::RETRY_AFTER, HeaderValue::from(RETRY_AFTER_S));
}

/// `POST /v1/jobs`: queues a match and answers 202 with its `Location`.
pub async fn create_job(
    State(state): State<AppState>,
    headers: HeaderMap,
    req: Request,
) -> Result<Response, AppError> {
    state.admit()?;
    let idem = match headers.get("idempotency-key") {
        Some(v) => Some(
            v.to_str()
                .ok()
                .filter(|s| !s.is_empty() && s.len() <= 256)
                .ok_or_else(|| AppError::bad_request("Idempotency-Key must be 1-256 ASCII chars"))?
                .to_string(),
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
    let work = resolve(&state, req)?;
    let (job, new) = state.jobs.create(fp, idem.as_deref())?;
    if new {
        let until = deadline(&state, &work);
        let (st, j) = (state.clone(), job.clone());
        let handle = state.pool.start(job.cancel.clone(), until, move |c| {
            run_match(&st, &work, c, &|stage, p| j.set_stage(stage, p))
        });
        let handle = match handle {
            Ok(h) => h,
            Err(e) => {
                state.jobs.discard(&job.id);
                return Err(e);
            }
        };
        let j = job.clone();
        tokio::spawn(async move { j.finish(handle.await) });
    }
    let status = if new {
        StatusCode::ACCEPTED
    } else {
        StatusCode::OK
    };
    let mut res = (status, Json(job.view())).into_response();
    let loc = format!("/v1/jobs/{}", job.id);
    if let Ok(v) = HeaderValue::from_str(&loc) {
        res.headers_mut().insert(header::LOCATION, v);
    }
    retry_after(&mut res);
    Ok(res)
}

/// `GET /v1/jobs/{id}`.
pub async fn get_job(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, AppError> {
    let job = state
        .jobs
        .get(&id)
        .ok_or_else(|| AppError::not_found(format!("no job with id {id}")))?;
    let view = job.view();
    let done = view.status.is_final();
    let mut res = Json(view).into_response();
    if !done {
        retry_after(&mut res);
    }
    Ok(res)
}

/// `DELETE /v1/jobs/{id}`: cancels the job (a no-op once it finished).
pub async fn cancel_job(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, AppError> {
    let job = state
        .jobs
        .get(&id)
        .ok_or_else(|| AppError::not_found(format!("no job with id {id}")))?;
    job.cancel();
    Ok(Json(job.view()).into_response())
}

#[derive(serde::Deserialize)]
pub struct UploadQuery {
    k: Option<usize>,
}

/// `POST /v1/meshes[?k=K]`: stores a mesh under its content id and prepares it in the
/// background. 202 for a new mesh, 200 when it was already known.
pub async fn upload_mesh(
    State(state): State<AppState>,
    axum::extract::Query(q): axum::extract::Query<UploadQuery>,
    req: Request,
) -> Result<Response, AppError> {
    state.admit()?;
    let k = q.k.unwrap_or(state.config.k);
    if !(2..=state.config.max_k).contains(&k) {
        return Err(AppError::bad_request(format!(
            "k = {k} is outside 2..={}",
            state.config.max_k
        )));
    }
    let input = input::upload_request(req).await?;
    let params = prepare_params(&state, k);
    let limits = read_limits(&state);
    let until = Instant::now() + state.config.deadline;
    // Parsing and hashing are CPU work: one short job on the pool.
    let (mesh, key) = state
        .pool
        .run(CancelFlag::new(), until, move |_| {
            let mesh = canonical(&input, &limits)?;
            let key = shape_key(&mesh.mesh, &params);
            Ok((mesh, key))
        })
        .await?;
    let (entry, new) = state.meshes.insert(key, mesh, k)?;
    if new {
        let (st, e) = (state.clone(), entry.clone());
        let params = prepare_params(&state, k);
        let handle = state.pool.start(CancelFlag::new(), until, move |c| {
            st.cache
                .get_or_prepare(e.key, &e.mesh, &params, c)
                .map(|(s, _)| s.report.clone())
        });
        match handle {
            Ok(h) => {
                let e = entry.clone();
                tokio::spawn(async move { e.finish(h.await) });
            }
            Err(err) => {
                state.meshes.remove(&entry.id);
                return Err(err);
            }
        }
    }
    let view = entry.view();
    let status = match (new, view.status) {
        (true, _) | (false, MeshStatus::Preparing) => StatusCode::ACCEPTED,
        _ => StatusCode::OK,
    };
    let mut res = (status, Json(view)).into_response();
    if let Ok(v) = HeaderValue::from_str(&format!("/v1/meshes/{}", entry.id)) {
        res.headers_mut().insert(header::LOCATION, v);
    }
    if status == StatusCode::ACCEPTED {
        retry_after(&mut res);
    }
    Ok(res)
}

/// `GET /v1/meshes/{id}`.
pub async fn get_mesh(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, AppError> {
    let m = state
        .meshes
        .get(&id)
        .ok_or_else(|| AppError::not_found(format!("no mesh with id {id}")))?;
    Ok(Json(m.view()).into_response())
}

/// `DELETE /v1/meshes/{id}`: forgets the mesh and drops its prepared shape from memory.
pub async fn delete_mesh(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, AppError> {
    let m = state
        .meshes
        .remove(&id)
        .ok_or_else(|| AppError::not_found(format!("no mesh with id {id}")))?;
    state.cache.invalidate(&m.key);
    Ok(StatusCode::NO_CONTENT)
}

/// Liveness: the process answers.
pub async fn live() -> StatusCode {
    StatusCode::OK
}

/// Readiness: self-test passed and not draining (503 otherwise, empty body as in OIP v2).
pub async fn ready(State(state): State<AppState>) -> Response {
    if state.is_ready() {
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
