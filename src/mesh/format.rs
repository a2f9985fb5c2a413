//! Format detection by content and the [`read_mesh`] entry point, which dispatches to the
//! readers (one file per format; what they share is in [`super::parse`]).
use super::parse::{Lines, check_bytes, contains, strip_bom, trim_start};
pub use super::parse::{MeshFormat, ReadLimits};
use super::{MeshError, ReadInfo, TriMesh};
use std::path::Path;

/// Reads a triangle mesh from `bytes`, choosing the format by content (magic bytes and header
/// shape); `name_hint` (a file name or path) only breaks ties and names the reader to use when
/// the content is not recognised.
///
/// Vertex order and count are the file's for OFF, OBJ, PLY and glTF; STL triangle soups are
/// merged by bit-identical position in first-seen order. Polygons are fan-triangulated.
///
/// The result is not validated: run [`super::validate`] before use.
pub fn read_mesh(
    bytes: &[u8],
    name_hint: Option<&str>,
    limits: &ReadLimits,
) -> Result<(TriMesh, ReadInfo), MeshError> {
    check_bytes(bytes, limits)?;
    let format = detect_format(bytes, name_hint)?;
    match format {
        MeshFormat::Off => super::off::read_off(bytes, limits),
        MeshFormat::Obj => super::obj::read_obj(bytes, limits),
        MeshFormat::Ply => super::ply::read_ply(bytes, limits),
        MeshFormat::Stl => super::stl::read_stl(bytes, limits),
        MeshFormat::Gltf | MeshFormat::Glb => super::gltf::read_gltf(bytes, limits),
    }
}

/// Reads the file at `path` with [`read_mesh`], using the path as the name hint. The file size is
/// checked against `limits.max_bytes` before it is read.
pub fn read_mesh_file(path: &Path, limits: &ReadLimits) -> Result<(TriMesh, ReadInfo), MeshError> {
    let io_err = |e: std::io::Error| MeshError::Io(format!("{}: {e}", path.display()));
    let len = std::fs::metadata(path).map_err(io_err)?.len();
    if len > limits.max_bytes as u64 {
        return Err(MeshError::LimitExceeded {
            what: "input bytes",
            value: len,
            limit: limits.max_bytes as u64,
        });
    }
    let bytes = std::fs::read(path).map_err(io_err)?;
    read_mesh(&bytes, path.to_str(), limits)
}

/// Detects the format of `bytes` by content; the extension of `name_hint` is used only when the
/// content matches nothing (so that, e.g., a truncated binary STL named `x.stl` gets the STL
/// reader's precise error instead of "unsupported format").
pub fn detect_format(bytes: &[u8], name_hint: Option<&str>) -> Result<MeshFormat, MeshError> {
    if let Some(f) = detect_by_content(bytes) {
        return Ok(f);
    }
    let hinted = name_hint
        .and_then(|n| Path::new(n).extension())
        .and_then(|e| e.to_str())
        .and_then(MeshFormat::from_extension);
    if let Some(f) = hinted {
        // Empty input is never a mesh, whatever it is called.
        if !bytes.is_empty() {
            return Ok(f);
        }
    }
    Err(MeshError::UnsupportedFormat(describe_unknown(
        bytes, name_hint,
    )))
}

fn detect_by_content(bytes: &[u8]) -> Option<MeshFormat> {
    if bytes.starts_with(b"glTF") {
        return Some(MeshFormat::Glb);
    }
    // Binary STL before any text check: its free-form 80-byte header may well start with
    // "solid". An exact length match 84 + 50 n is conclusive (an ASCII file would need n read
    // from four printable bytes, i.e. >= 0x20202020 triangles, i.e. tens of gigabytes).
    if crate::mesh::stl::is_binary_stl(bytes) {
        return Some(MeshFormat::Stl);
    }
    let text = strip_bom(bytes);
    let trimmed = trim_start(text);
    if text.starts_with(b"ply\n") || text.starts_with(b"ply\r\n") {
        return Some(MeshFormat::Ply);
    }
    if trimmed.starts_with(b"{") && contains(trimmed, b"\"asset\"") {
        return Some(MeshFormat::Gltf);
    }
    if crate::mesh::off::looks_like_off(text) {
        return Some(MeshFormat::Off);
    }
    if trimmed.starts_with(b"solid") && contains(trimmed, b"facet") {
        return Some(MeshFormat::Stl);
    }
    if looks_like_obj(text) {
        return Some(MeshFormat::Obj);
    }
    None
}

/// OBJ has no magic: accept when, within the first 64 KiB, a `v ` or `f ` statement appears and
/// every non-blank line starts with a plausible OBJ keyword or a comment.
fn looks_like_obj(text: &[u8]) -> bool {
    let head = text.get(..text.len().min(64 << 10)).unwrap_or(text);
    let mut seen_geometry = false;
    for (_, line) in Lines::new(head) {
        let line = trim_start(line);
        if line.is_empty() || line.starts_with(b"#") {
            continue;
        }
        let kw = line
            .split(|b| b.is_ascii_whitespace())
            .next()
            .unwrap_or_default();
        match kw {
            b"v" | b"f" => seen_geometry = true,
            b"vt" | b"vn" | b"vp" | b"o" | b"g" | b"s" | b"usemtl" | b"mtllib" | b"l" | b"p"
            | b"mg" | b"cstype" | b"deg" | b"curv" | b"surf" | b"parm" | b"end" => {}
            // Unknown statement: trust what came before it (this also covers a line cut at the
            // 64 KiB window).
            _ => return seen_geometry,
        }
    }
    seen_geometry
}

fn describe_unknown(bytes: &[u8], name_hint: Option<&str>) -> String {
    if bytes.is_empty() {
        return "empty input (0 bytes)".to_string();
    }
    let head: String = bytes
        .iter()
        .take(16)
        .flat_map(|&b| std::ascii::escape_default(b))
        .map(char::from)
        .collect();
    let hint = name_hint
        .map(|n| format!(", name {n:?}"))
        .unwrap_or_default();
    format!(
        "content not recognised as OFF, OBJ, PLY, STL, glTF or GLB ({} bytes starting \"{head}\"{hint})",
        bytes.len()
    )
}
