//! The CPU side of a match, run on a worker: read both meshes, fetch or prepare their shapes
//! through the cache, run the matcher, and shape the response.

use std::sync::Arc;
use std::time::Instant;

use super::error::AppError;
use super::input::{MatchOptions, MeshInput, ReturnField};
use super::meshes::StoredMesh;
use super::state::AppState;
use crate::cancel::CancelFlag;
use crate::mesh::{ReadInfo, ReadLimits, read_mesh};
use crate::prepare::{PrepareParams, PreparedShape};
pub use crate::response::{CacheReport, Include, MatchResponse};
use crate::store::{CacheOutcome, CanonicalMesh, shape_key};
use crate::timing::Timings;

/// A side whose mesh id was already looked up (so unknown ids fail before queueing).
#[derive(Clone)]
pub enum Side {
    Input(MeshInput),
    Stored(Arc<StoredMesh>),
}

/// A validated match request, ready for a worker.
#[derive(Clone)]
pub struct MatchWork {
    pub source: Side,
    pub target: Side,
    pub options: MatchOptions,
    pub k: usize,
}

/// The preparation parameters of a request with `k` eigenpairs: [`PrepareParams::for_method`]
/// of the request's `matcher`, this server's limits and options; a `k` outside `2..=max_k` or
/// below the method's minimum is the caller's error (400).
pub fn prepare_params(
    state: &AppState,
    matcher: &dyn crate::matcher::Matcher,
    k: usize,
) -> Result<PrepareParams, AppError> {
    if !(2..=state.config.max_k).contains(&k) {
        return Err(AppError::bad_request(format!(
            "k = {k} is outside 2..={} (the server's --max-k)",
            state.config.max_k
        )));
    }
    let mut p = PrepareParams::for_method(matcher, k, state.config.threads_per_worker)
        .map_err(|e| AppError::bad_request(e.to_string()))?;
    p.gradients = state.config.gradients;
    p.limits = read_limits(state);
    Ok(p)
}

/// Read limits derived from the configuration.
pub fn read_limits(state: &AppState) -> ReadLimits {
    ReadLimits {
        max_vertices: state.config.max_vertices,
        max_faces: state.config.max_vertices.saturating_mul(4),
        max_bytes: state.config.body_limit,
    }
}

/// Turns client input into a mesh (parsing files; checking limits of inline arrays).
pub fn canonical(input: &MeshInput, limits: &ReadLimits) -> Result<CanonicalMesh, AppError> {
    match input {
        MeshInput::File { bytes, name } => {
            let (mesh, info) = read_mesh(bytes, name.as_deref(), limits)?;
            Ok(CanonicalMesh { mesh, info })
        }
        MeshInput::Inline(mesh) => {
            if mesh.n_vertices() > limits.max_vertices || mesh.n_faces() > limits.max_faces {
                return Err(AppError::mesh_too_large(format!(
                    "{} vertices / {} faces exceed the limits of {} / {}",
                    mesh.n_vertices(),
                    mesh.n_faces(),
                    limits.max_vertices,
                    limits.max_faces
                )));
            }
            Ok(CanonicalMesh {
                mesh: mesh.clone(),
                info: ReadInfo::default(),
            })
        }
        MeshInput::Id(id) => Err(AppError::internal(format!("unresolved mesh id {id}"))),
    }
}

fn shape_of(
    state: &AppState,
    side: &Side,
    params: &PrepareParams,
    cancel: &CancelFlag,
) -> Result<(Arc<PreparedShape>, CacheOutcome), AppError> {
    // Uploaded meshes (templates) are reused: shared between replicas. Inline ones are not.
    let owned;
    let (mesh, reused) = match side {
        Side::Stored(s) => (&s.mesh, true),
        Side::Input(i) => {
            owned = canonical(i, &params.limits)?;
            (&owned, false)
        }
    };
    let key = shape_key(&mesh.mesh, params);
    Ok(if reused {
        state
            .cache
            .get_or_prepare_shared(key, mesh, params, cancel)?
    } else {
        state.cache.get_or_prepare(key, mesh, params, cancel)?
    })
}

/// Runs one match on the current (worker) thread. `stage` reports progress.
pub fn run_match(
    state: &AppState,
    work: &MatchWork,
    cancel: &CancelFlag,
    stage: &dyn Fn(&'static str, f64),
) -> Result<MatchResponse, AppError> {
    let started = Instant::now();
    let matcher = state.models.resolve(work.options.model.as_deref())?;
    let params = prepare_params(state, matcher.as_ref(), work.k)?;
    let mut timings = Timings::new();
    stage("prepare_source", 0.0);
    let t = Instant::now();
    let (src, src_from) = shape_of(state, &work.source, &params, cancel)?;
    timings.add("prepare_source", t.elapsed().as_secs_f64() * 1e3);
    stage("prepare_target", 1.0 / 3.0);
    let t = Instant::now();
    let (tgt, tgt_from) = shape_of(state, &work.target, &params, cancel)?;
    timings.add("prepare_target", t.elapsed().as_secs_f64() * 1e3);
    stage("match", 2.0 / 3.0);
    let result = crate::assemble::match_inputs(matcher.as_ref(), &src, &tgt, cancel)?;
    check_result(&result, src.n_input_vertices(), tgt.n_input_vertices())?;
    for (name, ms) in &result.timings.0 {
        metrics::histogram!("pdcmatch_stage_duration_seconds", "stage" => name.clone())
            .record(ms / 1e3);
    }
    timings.extend(&result.timings);
    timings.add("total", started.elapsed().as_secs_f64() * 1e3);
    let o = &work.options;
    let include = Include {
        map: o.wants(ReturnField::Map),
        confidence: o.wants(ReturnField::Confidence),
        fmap: o.wants(ReturnField::Fmap),
        deformed_source: o.wants(ReturnField::DeformedSource),
    };
    let mut response = MatchResponse::new(&src, &tgt, result, include, work.k, timings);
    response.cache = Some(CacheReport {
        source: src_from.label(),
        target: tgt_from.label(),
    });
    Ok(response)
}

/// A matcher's output must index the caller's vertices; a bad one is the service's fault.
fn check_result(
    r: &crate::matcher::MatchResult,
    n_source: usize,
    n_target: usize,
) -> Result<(), AppError> {
    let ok = r.target_from_source.len() == n_source
        && r.confidence.len() == n_source
        && r.target_from_source
            .iter()
            .all(|&j| (j as usize) < n_target)
        && r.confidence.iter().all(|c| c.is_finite())
        && r.deformed_source
            .as_ref()
            .is_none_or(|d| d.len() == n_source);
    if ok {
        Ok(())
    } else {
        Err(AppError::internal(format!(
            "matcher {} returned a malformed result",
            r.method
        )))
    }
}
