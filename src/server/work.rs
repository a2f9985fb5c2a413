//! The CPU side of a match, run on a worker: read both meshes, fetch or prepare their shapes
//! through the cache, run the matcher, and shape the response.

use std::sync::Arc;
use std::time::Instant;

use serde::Serialize;

use super::cache::{CacheOutcome, CanonicalMesh, shape_key};
use super::error::AppError;
use super::input::{MatchOptions, MeshInput, ReturnField};
use super::meshes::StoredMesh;
use super::state::AppState;
use crate::cancel::CancelFlag;
use crate::mesh::{MeshReport, ReadInfo, ReadLimits, read_mesh};
use crate::prepare::{PrepareParams, PreparedShape};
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

/// The match result (JSON; the protobuf message `pdcmatch.v1.MatchResponse` mirrors it).
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct MatchResponse {
    /// For each source vertex, the index of its target vertex (`return` has `map`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_from_source: Option<Vec<u32>>,
    /// Per source vertex, in `[0, 1]` (`return` has `confidence`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub confidence: Option<Vec<f64>>,
    /// `[k_target][k_source]`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fmap: Option<Vec<Vec<f64>>>,
    /// The source deformed onto the target, in the target's own (caller) coordinates.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(schema_with = super::openapi::deformed_schema)]
    pub deformed_source: Option<Vec<[f64; 3]>>,
    /// Per-stage wall time: `prepare_source`, `prepare_target` (0 when cached), the matcher's
    /// own stages, and `total`.
    #[schema(value_type = std::collections::BTreeMap<String, f64>)]
    pub timings_ms: Timings,
    pub method: String,
    /// The learned method's weights, `null` for weight-free methods (always present).
    #[schema(required = true)]
    pub model: Option<String>,
    pub k: usize,
    pub n_source: usize,
    pub n_target: usize,
    /// The pair-level verdict: `score` in `[0, 1]` (reject matches below a threshold of your
    /// choice) and the signals it is made of.
    #[schema(required = true)]
    pub quality: Option<crate::quality::PairQuality>,
    /// What was done with each side's connected components: main parts matched intrinsically,
    /// other source components carried into place (see `source_report.components`).
    #[schema(required = true)]
    pub components: Option<crate::assemble::ComponentsMatched>,
    pub source_report: MeshReport,
    pub target_report: MeshReport,
    /// Where each prepared shape came from: `memory`, `disk` or `computed`.
    pub cache: CacheReport,
}

/// Where each prepared shape came from.
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct CacheReport {
    #[schema(schema_with = cache_outcome_schema)]
    pub source: &'static str,
    #[schema(schema_with = cache_outcome_schema)]
    pub target: &'static str,
}

/// The values [`outcome_label`] produces (the fields stay `&'static str` for the protobuf).
fn cache_outcome_schema() -> utoipa::openapi::Object {
    utoipa::openapi::ObjectBuilder::new()
        .schema_type(utoipa::openapi::schema::Type::String)
        .enum_values(Some(["memory", "disk", "computed"]))
        .build()
}

fn outcome_label(o: CacheOutcome) -> &'static str {
    match o {
        CacheOutcome::Memory => "memory",
        CacheOutcome::Disk => "disk",
        CacheOutcome::Computed => "computed",
    }
}

/// The preparation parameters of a request.
pub fn prepare_params(state: &AppState, k: usize) -> PrepareParams {
    let mut p = PrepareParams::default();
    p.eigen.k = k;
    p.eigen.threads = state.config.threads_per_worker;
    p.k_descriptor = k.min(p.k_descriptor);
    p.gradients = state.config.gradients;
    p.limits = read_limits(state);
    p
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
    let owned;
    let mesh = match side {
        Side::Stored(s) => &s.mesh,
        Side::Input(i) => {
            owned = canonical(i, &params.limits)?;
            &owned
        }
    };
    let key = shape_key(&mesh.mesh, params);
    state.cache.get_or_prepare(key, mesh, params, cancel)
}

/// Runs one match on the current (worker) thread. `stage` reports progress.
pub fn run_match(
    state: &AppState,
    work: &MatchWork,
    cancel: &CancelFlag,
    stage: &dyn Fn(&'static str, f64),
) -> Result<MatchResponse, AppError> {
    let started = Instant::now();
    let params = prepare_params(state, work.k);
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
    let result = crate::assemble::match_inputs(state.matcher.as_ref(), &src, &tgt, cancel)?;
    check_result(&result, src.n_input_vertices(), tgt.n_input_vertices())?;
    for (name, ms) in &result.timings.0 {
        metrics::histogram!("pdcmatch_stage_duration_seconds", "stage" => name.clone())
            .record(ms / 1e3);
    }
    timings.extend(&result.timings);
    let o = &work.options;
    let fmap = o.wants(ReturnField::Fmap).then(|| {
        let c = &result.fmap_source_from_target;
        (0..c.nrows())
            .map(|r| (0..c.ncols()).map(|j| c[(r, j)]).collect())
            .collect()
    });
    let deformed = if o.wants(ReturnField::DeformedSource) {
        result.deformed_source.as_ref().map(|d| {
            d.iter()
                .map(|&p| tgt.normalization.to_caller(p))
                .collect::<Vec<_>>()
        })
    } else {
        None
    };
    timings.add("total", started.elapsed().as_secs_f64() * 1e3);
    Ok(MatchResponse {
        target_from_source: o
            .wants(ReturnField::Map)
            .then(|| result.target_from_source.clone()),
        confidence: o
            .wants(ReturnField::Confidence)
            .then(|| result.confidence.clone()),
        fmap,
        deformed_source: deformed,
        timings_ms: timings,
        method: result.method,
        model: result.model,
        k: work.k,
        n_source: src.n_input_vertices(),
        n_target: tgt.n_input_vertices(),
        quality: result.quality,
        components: result.components,
        source_report: src.report.clone(),
        target_report: tgt.report.clone(),
        cache: CacheReport {
            source: outcome_label(src_from),
            target: outcome_label(tgt_from),
        },
    })
}

/// A matcher's output must index the caller's vertices; a bad one is the service's fault.
fn check_result(
    r: &crate::pipeline::MatchResult,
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
