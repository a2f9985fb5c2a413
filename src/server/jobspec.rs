//! A queued job's request as bytes, so that any replica can run a job another accepted: the
//! field/value pairs stored in `req:{id}` beside the stream entry (shared backend only).
//!
//! Fields: `k`; `options` (the [`MatchOptions`] JSON); per side `S` (`source`, `target`):
//! `S.kind` (`id`, `file` or `mesh`), `S` (the mesh id, the file's bytes as sent, or the
//! inline mesh in [`CanonicalMesh::encode`]'s form), `S.name` (a file's name), `S.info` and
//! `S.sum` (an inline mesh's reader info and checksum); `sum`: blake3 over every other field,
//! so a damaged request fails its job instead of running on wrong input.

use std::collections::HashMap;

use axum::body::Bytes;

use super::error::AppError;
use super::input::{MatchOptions, MeshInput};
use super::state::AppState;
use super::work::{MatchWork, Side};
use crate::mesh::ReadInfo;
use crate::store::CanonicalMesh;

/// The fields of `work`'s request (see the module docs).
pub fn encode(work: &MatchWork) -> Result<Vec<(String, Vec<u8>)>, AppError> {
    let options = serde_json::to_vec(&work.options)
        .map_err(|e| AppError::internal(format!("serializing the job's options: {e}")))?;
    let mut fields = vec![
        ("k".to_string(), work.k.to_string().into_bytes()),
        ("options".to_string(), options),
    ];
    for (name, side) in [("source", &work.source), ("target", &work.target)] {
        let mut put = |suffix: &str, v: Vec<u8>| fields.push((format!("{name}{suffix}"), v));
        match side {
            Side::Stored(m) => {
                put(".kind", b"id".to_vec());
                put("", m.id.clone().into_bytes());
            }
            Side::Input(MeshInput::File { bytes, name: file }) => {
                put(".kind", b"file".to_vec());
                put("", bytes.to_vec());
                put(".name", file.clone().unwrap_or_default().into_bytes());
            }
            Side::Input(MeshInput::Inline(mesh)) => {
                let enc = CanonicalMesh {
                    mesh: mesh.clone(),
                    info: ReadInfo::default(),
                }
                .encode();
                put(".kind", b"mesh".to_vec());
                put("", enc.mesh);
                put(".info", enc.info);
                put(".sum", enc.checksum.into_bytes());
            }
            Side::Input(MeshInput::Id(id)) => {
                return Err(AppError::internal(format!("unresolved mesh id {id}")));
            }
        }
    }
    let sum = checksum(fields.iter().map(|(f, v)| (f.as_str(), v.as_slice())));
    fields.push(("sum".to_string(), sum.into_bytes()));
    Ok(fields)
}

/// blake3 over `(name, length, value)` of each field, in name order.
fn checksum<'a>(fields: impl Iterator<Item = (&'a str, &'a [u8])>) -> String {
    let mut sorted: Vec<_> = fields.collect();
    sorted.sort_by_key(|(f, _)| *f);
    let mut h = blake3::Hasher::new();
    for (f, v) in sorted {
        h.update(f.as_bytes());
        h.update(&(v.len() as u64).to_le_bytes());
        h.update(v);
    }
    h.finalize().to_hex().to_string()
}

/// The work of job `id` from its stored fields; mesh ids are looked up again (a mesh deleted
/// since is the job's `not_found` failure). A damaged request is an `internal` failure.
pub async fn decode(
    state: &AppState,
    id: &str,
    fields: &HashMap<String, Vec<u8>>,
) -> Result<MatchWork, AppError> {
    let bad = |why: String| {
        AppError::internal(format!(
            "the stored request of job {id} is damaged ({why}); submit the job again"
        ))
    };
    let field = |f: &str| fields.get(f).map(Vec::as_slice);
    let text = |f: &str| field(f).and_then(|v| std::str::from_utf8(v).ok());
    let sum = text("sum").ok_or_else(|| bad("no checksum".into()))?;
    let others = fields
        .iter()
        .filter(|(f, _)| f.as_str() != "sum")
        .map(|(f, v)| (f.as_str(), v.as_slice()));
    if checksum(others) != sum {
        return Err(bad("checksum mismatch".into()));
    }
    let k = text("k")
        .and_then(|k| k.parse().ok())
        .ok_or_else(|| bad("no valid k".into()))?;
    let options: MatchOptions = serde_json::from_slice(field("options").unwrap_or_default())
        .map_err(|e| bad(format!("options: {e}")))?;
    let mut sides = Vec::with_capacity(2);
    for name in ["source", "target"] {
        let body = field(name).unwrap_or_default();
        let side = match text(&format!("{name}.kind")) {
            Some("id") => {
                let mesh_id = std::str::from_utf8(body).map_err(|e| bad(e.to_string()))?;
                let stored = state.backend.get_mesh(mesh_id).await?.ok_or_else(|| {
                    AppError::not_found(format!(
                        "the {name} mesh {mesh_id} was deleted before the job ran"
                    ))
                })?;
                Side::Stored(stored)
            }
            Some("file") => Side::Input(MeshInput::File {
                bytes: Bytes::copy_from_slice(body),
                name: text(&format!("{name}.name"))
                    .filter(|n| !n.is_empty())
                    .map(str::to_string),
            }),
            Some("mesh") => {
                let info = field(&format!("{name}.info")).unwrap_or_default();
                let sum = text(&format!("{name}.sum")).unwrap_or_default();
                let mesh = CanonicalMesh::decode(body, info, sum).map_err(&bad)?;
                Side::Input(MeshInput::Inline(mesh.mesh))
            }
            other => return Err(bad(format!("{name}: unknown kind {other:?}"))),
        };
        sides.push(side);
    }
    let target = sides.pop().ok_or_else(|| bad("no target".into()))?;
    let source = sides.pop().ok_or_else(|| bad("no source".into()))?;
    Ok(MatchWork {
        source,
        target,
        options,
        k,
    })
}
