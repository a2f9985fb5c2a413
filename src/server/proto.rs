//! Protobuf responses (`Accept: application/x-protobuf`), schema `proto/pdcmatch/v1/match.proto`.

use axum::http::{HeaderMap, HeaderValue, header};
use axum::response::{IntoResponse, Response};
use prost::Message;

use crate::response::MatchResponse;

/// Generated from `proto/pdcmatch/v1/match.proto` by `build.rs`.
#[allow(missing_docs, clippy::all)]
pub mod pb {
    include!(concat!(env!("OUT_DIR"), "/pdcmatch.v1.rs"));
}

/// The protobuf media type.
pub const PROTOBUF: &str = "application/x-protobuf";

/// True when the client asks for protobuf.
pub fn wants_protobuf(headers: &HeaderMap) -> bool {
    headers
        .get_all(header::ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|v| v.split(',').any(|t| t.trim().starts_with(PROTOBUF)))
}

/// The protobuf message of a response.
pub fn to_message(r: &MatchResponse) -> pb::MatchResponse {
    let (rows, cols, fmap) = match &r.fmap_source_from_target {
        Some(m) => (
            m.len() as u32,
            m.first().map_or(0, Vec::len) as u32,
            m.iter().flatten().copied().collect(),
        ),
        None => (0, 0, Vec::new()),
    };
    pb::MatchResponse {
        target_from_source: r.target_from_source.clone().unwrap_or_default(),
        confidence: r.confidence.clone().unwrap_or_default(),
        fmap_rows: rows,
        fmap_cols: cols,
        fmap,
        deformed_source: r
            .deformed_source
            .iter()
            .flatten()
            .flat_map(|p| p.iter().copied())
            .collect(),
        timings_ms: r
            .timings_ms
            .0
            .iter()
            .map(|(stage, ms)| pb::StageTiming {
                stage: stage.clone(),
                ms: *ms,
            })
            .collect(),
        method: r.method.clone(),
        model: r.model.clone(),
        k: r.k as u32,
        n_source: r.n_source as u32,
        n_target: r.n_target as u32,
        source_report_json: serde_json::to_string(&r.source_report).unwrap_or_default(),
        target_report_json: serde_json::to_string(&r.target_report).unwrap_or_default(),
        cache_source: r.cache.as_ref().map_or("", |c| c.source).to_string(),
        cache_target: r.cache.as_ref().map_or("", |c| c.target).to_string(),
        quality: r.quality.map_or(0.0, |q| q.score),
        quality_mean_confidence: r.quality.map_or(0.0, |q| q.mean_confidence),
        quality_coverage: r.quality.map_or(0.0, |q| q.coverage),
        quality_orthogonality_residual: r.quality.map_or(0.0, |q| q.orthogonality_residual),
        components_json: r
            .components
            .as_ref()
            .and_then(|c| serde_json::to_string(c).ok())
            .unwrap_or_default(),
        model_candidates: r
            .model_candidates
            .iter()
            .map(|c| pb::ModelCandidate {
                model: c.model.clone(),
                quality: c.quality,
            })
            .collect(),
    }
}

/// A protobuf HTTP response.
pub fn response(r: &MatchResponse) -> Response {
    let mut res = to_message(r).encode_to_vec().into_response();
    res.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROTOBUF));
    res
}
