//! The one serialization of a match: [`MatchResponse`], written by `pdcmatch match` (JSON), the
//! service (JSON, and protobuf mapped from it field by field) and the viewer's client.
//!
//! Axis order, stated once: `target_from_source[i]` is the target vertex matched to source
//! vertex `i` (both in the caller's own vertex order). `fmap_source_from_target` is
//! `[k_source][k_target]`, row `r` = source coefficient `r`: it pulls a function `g = Phi_t b` on
//! the target back to the source, whose coefficients are `C b` (`C = Phi_s^+
//! Phi_t[target_from_source]`). `deformed_source` is in the target's own (caller) coordinates.

use serde::Serialize;
use utoipa::openapi::schema::{Array, ArrayBuilder, ObjectBuilder, SchemaType, Type};

use crate::matcher::{ComponentsMatched, MatchResult};
use crate::mesh::MeshReport;
use crate::prepare::PreparedShape;
use crate::quality::PairQuality;
use crate::timing::Timings;

/// Which optional arrays a response carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Include {
    pub map: bool,
    pub confidence: bool,
    pub fmap: bool,
    pub deformed_source: bool,
}

impl Default for Include {
    /// The map and the confidences (the large optional arrays on request only).
    fn default() -> Self {
        Self {
            map: true,
            confidence: true,
            fmap: false,
            deformed_source: false,
        }
    }
}

impl Include {
    /// Every array.
    pub fn all() -> Self {
        Self {
            map: true,
            confidence: true,
            fmap: true,
            deformed_source: true,
        }
    }
}

/// A match as the caller sees it (JSON; the protobuf `pdcmatch.v1.MatchResponse` mirrors it).
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct MatchResponse {
    /// `[n_source]`: for each source vertex, the index of its target vertex (on request:
    /// `return` has `map`; the CLI always).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_from_source: Option<Vec<u32>>,
    /// `[n_source]` in `[0, 1]`: how far to trust each source vertex's match.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub confidence: Option<Vec<f64>>,
    /// `[k_source][k_target]`: the functional map induced by the point map (see the module
    /// docs for the axis order; `return` has `fmap`, the CLI's `--full`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fmap_source_from_target: Option<Vec<Vec<f64>>>,
    /// `[n_source][3]`: the source deformed onto the target, in the target's own coordinates
    /// (`return` has `deformed_source`, the CLI's `--full`; not every method has one).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(schema_with = deformed_schema)]
    pub deformed_source: Option<Vec<[f64; 3]>>,
    /// Per-stage wall time in milliseconds: both shapes' preparation, the matcher's own stages
    /// and (in the service) `total`.
    #[schema(value_type = std::collections::BTreeMap<String, f64>)]
    pub timings_ms: Timings,
    pub method: String,
    /// The learned method's weights, `null` for weight-free methods (always present).
    #[schema(required = true)]
    pub model: Option<String>,
    /// With `model: auto`: each model run and the quality score of its map (`model` is the
    /// kept one); absent otherwise.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub model_candidates: Vec<crate::matcher::ModelCandidate>,
    /// Eigenpairs per shape.
    pub k: usize,
    pub n_source: usize,
    pub n_target: usize,
    /// The pair-level verdict: `score` in `[0, 1]` (reject matches below a threshold of your
    /// choice) and the signals it is made of.
    #[schema(required = true)]
    pub quality: Option<PairQuality>,
    /// What was done with each side's connected components: main parts matched intrinsically,
    /// other source components carried into place (see `source_report.components`).
    #[schema(required = true)]
    pub components: Option<ComponentsMatched>,
    pub source_report: MeshReport,
    pub target_report: MeshReport,
    /// Where each prepared shape came from (the service only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cache: Option<CacheReport>,
}

/// A nullable list of 3-tuples. utoipa renders serde's `[T; 3]` as an unbounded array; the
/// bounds are part of the contract (a wrong length is a 400), so they are spelled out here.
pub(crate) fn triple_list(item: ObjectBuilder, description: &str) -> Array {
    let triple = ArrayBuilder::new()
        .items(item)
        .min_items(Some(3))
        .max_items(Some(3));
    ArrayBuilder::new()
        .schema_type(
            [Type::Array, Type::Null]
                .into_iter()
                .collect::<SchemaType>(),
        )
        .items(triple)
        .description(Some(description))
        .build()
}

/// `MatchResponse.deformed_source`.
fn deformed_schema() -> Array {
    triple_list(
        ObjectBuilder::new().schema_type(Type::Number),
        "The source deformed onto the target, one `[x, y, z]` per source vertex, in the \
         target's own coordinates (`return` has `deformed_source`; not every method has one).",
    )
}

/// Where each prepared shape came from: `memory`, `disk` or `computed`.
#[derive(Clone, Debug, Serialize, utoipa::ToSchema)]
pub struct CacheReport {
    #[schema(schema_with = cache_outcome_schema)]
    pub source: &'static str,
    #[schema(schema_with = cache_outcome_schema)]
    pub target: &'static str,
}

/// The values of [`crate::store::CacheOutcome::label`].
fn cache_outcome_schema() -> utoipa::openapi::Object {
    ObjectBuilder::new()
        .schema_type(utoipa::openapi::schema::Type::String)
        .enum_values(Some(["memory", "disk", "shared", "computed"]))
        .build()
}

impl MatchResponse {
    /// The response for `result` of `source` -> `target` prepared with `k` eigenpairs, with the
    /// arrays `include` names and `timings` (the caller's: it knows what the preparation cost).
    pub fn new(
        source: &PreparedShape,
        target: &PreparedShape,
        result: MatchResult,
        include: Include,
        k: usize,
        timings: Timings,
    ) -> Self {
        let fmap = include.fmap.then(|| {
            let c = &result.fmap_source_from_target;
            (0..c.nrows())
                .map(|r| (0..c.ncols()).map(|q| c[(r, q)]).collect())
                .collect()
        });
        let deformed_source = if include.deformed_source {
            result.deformed_source.as_ref().map(|d| {
                d.iter()
                    .map(|&p| target.normalization.to_caller(p))
                    .collect()
            })
        } else {
            None
        };
        Self {
            target_from_source: include.map.then_some(result.target_from_source),
            confidence: include.confidence.then_some(result.confidence),
            fmap_source_from_target: fmap,
            deformed_source,
            timings_ms: timings,
            method: result.method,
            model: result.model,
            model_candidates: result.model_candidates,
            k,
            n_source: source.n_input_vertices(),
            n_target: target.n_input_vertices(),
            quality: result.quality,
            components: result.components,
            source_report: source.report.clone(),
            target_report: target.report.clone(),
            cache: None,
        }
    }
}
