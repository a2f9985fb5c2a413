//! Decoding match and upload requests: `multipart/form-data` (mesh files) or `application/json`
//! (inline arrays or mesh ids), with every client mistake mapped to a 4xx problem.

use axum::body::Bytes;
use axum::extract::{FromRequest, Multipart, Request};
use axum::http::{StatusCode, header};
use serde::Deserialize;

use super::error::AppError;
use crate::mesh::TriMesh;

/// One side of a match, as the client sent it.
#[derive(Clone, Debug)]
pub enum MeshInput {
    /// A mesh file in any supported format (sniffed from content; the name breaks ties).
    File { bytes: Bytes, name: Option<String> },
    /// Inline arrays.
    Inline(TriMesh),
    /// A mesh uploaded earlier with `POST /v1/meshes`.
    Id(String),
}

/// What a match response carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, serde::Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ReturnField {
    Map,
    Confidence,
    Fmap,
    DeformedSource,
}

/// Per-request options (all optional; unknown fields are a 400). Serialized into a queued
/// job's request (shared backend), read back by the replica that runs it.
#[derive(Clone, Debug, Default, Deserialize, serde::Serialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({"return": ["map", "confidence", "fmap"], "deadline_ms": 30000}))]
pub struct MatchOptions {
    /// Method name; must equal the server's method when given.
    pub method: Option<String>,
    /// The model of the learned method: a shipped model's name (`GET /v1/models`), or `auto`
    /// (run each model, keep the map with the higher pair quality). Default: the server's
    /// `--model`.
    #[schema(example = "pdcmatch_smal")]
    pub model: Option<String>,
    /// Eigenpairs per shape (the functional map is `k x k`); default: the mesh id's `k`, else
    /// the server's `--k`; at most `--max-k`.
    #[schema(minimum = 2)]
    pub k: Option<usize>,
    /// Refinement on/off. Accepted for forward compatibility: the `Matcher` trait takes no
    /// options yet, so the method's own default applies.
    pub refine: Option<bool>,
    /// Subset of `map`, `confidence`, `fmap`, `deformed_source` (default: map + confidence).
    #[serde(rename = "return")]
    pub fields: Option<Vec<ReturnField>>,
    /// Deadline in milliseconds (capped at the server's maximum).
    #[schema(minimum = 1)]
    pub deadline_ms: Option<u64>,
}

impl MatchOptions {
    pub fn wants(&self, f: ReturnField) -> bool {
        match &self.fields {
            Some(v) => v.contains(&f),
            None => matches!(f, ReturnField::Map | ReturnField::Confidence),
        }
    }
}

/// A decoded match request.
#[derive(Clone, Debug)]
pub struct MatchRequest {
    pub source: MeshInput,
    pub target: MeshInput,
    pub options: MatchOptions,
}

/// A JSON mesh: inline `vertices` and `faces`, or the `mesh_id` of an upload (not both).
#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({
    "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
    "faces": [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]
}))]
pub struct JsonMesh {
    #[schema(schema_with = super::schema::vertices_schema)]
    vertices: Option<Vec<[f64; 3]>>,
    #[schema(schema_with = super::schema::faces_schema)]
    faces: Option<Vec<[u32; 3]>>,
    /// The id returned by `POST /v1/meshes`.
    mesh_id: Option<String>,
}

/// A JSON match request.
#[derive(Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JsonMatch {
    source: JsonMesh,
    target: JsonMesh,
    #[serde(default)]
    options: MatchOptions,
}

// A schema only: [`match_request`] reads the parts.
/// A multipart match request: mesh files `source` and `target`, optional JSON `options`.
#[derive(utoipa::ToSchema)]
pub struct MatchMultipart {
    /// The source mesh file (OFF, OBJ, PLY, STL, glTF/GLB; sniffed from content, the file
    /// name breaks ties).
    #[schema(value_type = String, format = Binary)]
    pub source: Vec<u8>,
    /// The target mesh file.
    #[schema(value_type = String, format = Binary)]
    pub target: Vec<u8>,
    /// A JSON part (`type=application/json`).
    pub options: Option<MatchOptions>,
}

// A schema only: [`upload_request`] reads the part.
/// A multipart mesh upload: one part `mesh`.
#[derive(utoipa::ToSchema)]
pub struct MeshMultipart {
    /// The mesh file.
    #[schema(value_type = String, format = Binary)]
    pub mesh: Vec<u8>,
}

impl JsonMesh {
    fn into_input(self, side: &str) -> Result<MeshInput, AppError> {
        match (self.vertices, self.faces, self.mesh_id) {
            (Some(v), Some(f), None) => Ok(MeshInput::Inline(TriMesh::new(v, f))),
            (None, None, Some(id)) => Ok(MeshInput::Id(id)),
            _ => Err(AppError::bad_request(format!(
                "{side}: give either `vertices` and `faces`, or `mesh_id`"
            ))),
        }
    }
}

/// The media type of a request, lower-cased, without parameters.
fn media_type(req: &Request) -> String {
    req.headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(';').next())
        .map(|v| v.trim().to_ascii_lowercase())
        .unwrap_or_default()
}

/// Reads the whole body under the router's body limit.
pub async fn body_bytes(req: Request) -> Result<Bytes, AppError> {
    Bytes::from_request(req, &()).await.map_err(|e| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            AppError::payload_too_large("request body exceeds the server's body limit")
        } else {
            AppError::bad_request(format!("could not read the request body: {e}"))
        }
    })
}

/// Parses JSON, off the async threads when the body is large (see [`cpu_inline`]).
pub fn parse_json<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, AppError> {
    cpu_inline(bytes.len(), || serde_json::from_slice(bytes))
        .map_err(|e| AppError::bad_request(format!("invalid JSON: {e}")))
}

/// Runs short CPU work (JSON decoding, hashing) from async code. Large inputs on a
/// multi-threaded runtime go through `block_in_place`, so other tasks move off this thread.
pub fn cpu_inline<T>(bytes: usize, f: impl FnOnce() -> T) -> T {
    use tokio::runtime::{Handle, RuntimeFlavor};
    let multi =
        Handle::try_current().is_ok_and(|h| h.runtime_flavor() == RuntimeFlavor::MultiThread);
    if bytes > (256 << 10) && multi {
        tokio::task::block_in_place(f)
    } else {
        f()
    }
}

fn multipart_error(e: axum::extract::multipart::MultipartError) -> AppError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        AppError::payload_too_large("request body exceeds the server's body limit")
    } else {
        AppError::bad_request(format!("malformed multipart body: {e}"))
    }
}

/// Decodes `POST /v1/match` and `POST /v1/jobs` bodies.
pub async fn match_request(req: Request) -> Result<MatchRequest, AppError> {
    match media_type(&req).as_str() {
        "multipart/form-data" => {
            let mut mp = Multipart::from_request(req, &())
                .await
                .map_err(|e| AppError::bad_request(format!("malformed multipart body: {e}")))?;
            let (mut source, mut target, mut options) = (None, None, MatchOptions::default());
            while let Some(field) = mp.next_field().await.map_err(multipart_error)? {
                let name = field.name().unwrap_or_default().to_string();
                let file = field.file_name().map(str::to_string);
                let bytes = field.bytes().await.map_err(multipart_error)?;
                match name.as_str() {
                    "source" => source = Some(MeshInput::File { bytes, name: file }),
                    "target" => target = Some(MeshInput::File { bytes, name: file }),
                    "options" => options = parse_json(&bytes)?,
                    other => {
                        return Err(AppError::bad_request(format!(
                            "unknown multipart part `{other}` (expected source, target, options)"
                        )));
                    }
                }
            }
            let missing = |p: &str| AppError::bad_request(format!("missing multipart part `{p}`"));
            Ok(MatchRequest {
                source: source.ok_or_else(|| missing("source"))?,
                target: target.ok_or_else(|| missing("target"))?,
                options,
            })
        }
        "application/json" => {
            let bytes = body_bytes(req).await?;
            let j: JsonMatch = parse_json(&bytes)?;
            Ok(MatchRequest {
                source: j.source.into_input("source")?,
                target: j.target.into_input("target")?,
                options: j.options,
            })
        }
        other => Err(unsupported(
            other,
            "multipart/form-data or application/json",
        )),
    }
}

fn unsupported(got: &str, want: &str) -> AppError {
    let got = if got.is_empty() { "none" } else { got };
    AppError::unsupported_media_type(format!("content type {got}; expected {want}"))
}

/// Decodes `POST /v1/meshes`: a multipart part `mesh`, inline JSON `{vertices, faces}`, or the
/// raw file as `application/octet-stream` (or any `model/*` type).
pub async fn upload_request(req: Request) -> Result<MeshInput, AppError> {
    let media = media_type(&req);
    match media.as_str() {
        "multipart/form-data" => {
            let mut mp = Multipart::from_request(req, &())
                .await
                .map_err(|e| AppError::bad_request(format!("malformed multipart body: {e}")))?;
            let mut mesh = None;
            while let Some(field) = mp.next_field().await.map_err(multipart_error)? {
                if field.name() != Some("mesh") {
                    let n = field.name().unwrap_or_default().to_string();
                    return Err(AppError::bad_request(format!(
                        "unknown multipart part `{n}` (expected mesh)"
                    )));
                }
                let name = field.file_name().map(str::to_string);
                let bytes = field.bytes().await.map_err(multipart_error)?;
                mesh = Some(MeshInput::File { bytes, name });
            }
            mesh.ok_or_else(|| AppError::bad_request("missing multipart part `mesh`"))
        }
        "application/json" => {
            let bytes = body_bytes(req).await?;
            let j: JsonMesh = parse_json(&bytes)?;
            match j.into_input("mesh")? {
                MeshInput::Id(_) => Err(AppError::bad_request(
                    "upload inline `vertices` and `faces`, not a mesh_id",
                )),
                m => Ok(m),
            }
        }
        m if m == "application/octet-stream" || m.starts_with("model/") => {
            let bytes = body_bytes(req).await?;
            Ok(MeshInput::File { bytes, name: None })
        }
        other => Err(unsupported(
            other,
            "multipart/form-data, application/json or application/octet-stream",
        )),
    }
}

/// blake3 over a decoded request (for `Idempotency-Key`): independent of multipart boundaries
/// and JSON whitespace.
pub fn fingerprint(req: &MatchRequest, options_json: &str) -> [u8; 32] {
    let mut h = crate::store::ContentHasher::new("pdcmatch-request-v1");
    for side in [&req.source, &req.target] {
        match side {
            MeshInput::File { bytes, .. } => {
                h.bytes(b"file").u64(bytes.len() as u64).bytes(bytes);
            }
            MeshInput::Inline(m) => {
                h.bytes(b"inline").mesh(m);
            }
            MeshInput::Id(id) => {
                h.bytes(b"id").u64(id.len() as u64).bytes(id.as_bytes());
            }
        }
    }
    h.bytes(options_json.as_bytes());
    h.finish()
}
