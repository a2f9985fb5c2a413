//! Format detection by content and the [`read_mesh`] entry point, plus the small helpers the
//! text readers share (line iteration, number parsing, limit checks).
use super::{MeshError, ReadInfo, TriMesh};
use std::path::Path;

/// A supported mesh file format.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum MeshFormat {
    Off,
    Obj,
    Ply,
    Stl,
    Gltf,
    Glb,
}

impl MeshFormat {
    /// Lowercase name, as used in errors and reports.
    pub fn name(self) -> &'static str {
        match self {
            MeshFormat::Off => "off",
            MeshFormat::Obj => "obj",
            MeshFormat::Ply => "ply",
            MeshFormat::Stl => "stl",
            MeshFormat::Gltf => "gltf",
            MeshFormat::Glb => "glb",
        }
    }

    /// The format a file extension (without the dot, any case) names, if any.
    pub fn from_extension(ext: &str) -> Option<Self> {
        match ext.to_ascii_lowercase().as_str() {
            "off" => Some(MeshFormat::Off),
            "obj" => Some(MeshFormat::Obj),
            "ply" => Some(MeshFormat::Ply),
            "stl" => Some(MeshFormat::Stl),
            "gltf" => Some(MeshFormat::Gltf),
            "glb" => Some(MeshFormat::Glb),
            _ => None,
        }
    }
}

/// Upper bounds a reader enforces before it allocates anything sized by the input.
///
/// Header counts are checked against these limits *and* against what the remaining bytes could
/// possibly hold, so a 20-byte file cannot make a reader reserve gigabytes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ReadLimits {
    /// Most vertices a mesh may have (after STL merging: unique positions).
    pub max_vertices: usize,
    /// Most triangles a mesh may have (after fan triangulation).
    pub max_faces: usize,
    /// Largest input accepted, in bytes.
    pub max_bytes: usize,
}

impl Default for ReadLimits {
    /// 2 000 000 vertices, 4 000 000 triangles, 512 MiB: far above the benchmark meshes (~12 500
    /// vertices) yet small enough that a hostile upload cannot exhaust memory.
    fn default() -> Self {
        Self {
            max_vertices: 2_000_000,
            max_faces: 4_000_000,
            max_bytes: 512 << 20,
        }
    }
}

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

// ---------------------------------------------------------------------------------------------
// Helpers shared by the readers.

/// Fails with `LimitExceeded` when the input is larger than `limits.max_bytes`.
pub(crate) fn check_bytes(bytes: &[u8], limits: &ReadLimits) -> Result<(), MeshError> {
    check_limit("input bytes", bytes.len() as u64, limits.max_bytes)
}

/// Fails with `LimitExceeded` when `value > limit`.
pub(crate) fn check_limit(what: &'static str, value: u64, limit: usize) -> Result<(), MeshError> {
    if value > limit as u64 {
        return Err(MeshError::LimitExceeded {
            what,
            value,
            limit: limit as u64,
        });
    }
    Ok(())
}

/// Fails with `Truncated` when `what` (a description of the declared counts) needs at least
/// `need` bytes but only `remaining` are left; this is what lets a reader trust a header count
/// for `with_capacity`.
pub(crate) fn check_fits(
    format: &'static str,
    what: &str,
    need: u64,
    remaining: usize,
) -> Result<(), MeshError> {
    if need > remaining as u64 {
        return Err(MeshError::Truncated {
            format,
            message: format!(
                "header declares {what}, at least {need} bytes, but only {remaining} bytes remain"
            ),
        });
    }
    Ok(())
}

pub(crate) fn strip_bom(bytes: &[u8]) -> &[u8] {
    bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes)
}

pub(crate) fn trim_start(bytes: &[u8]) -> &[u8] {
    let n = bytes.iter().take_while(|b| b.is_ascii_whitespace()).count();
    bytes.get(n..).unwrap_or_default()
}

pub(crate) fn contains(hay: &[u8], needle: &[u8]) -> bool {
    !needle.is_empty() && hay.windows(needle.len()).any(|w| w == needle)
}

/// Whitespace-separated tokens of one line.
pub(crate) fn tokens(line: &[u8]) -> impl Iterator<Item = &[u8]> {
    line.split(|b| b.is_ascii_whitespace())
        .filter(|t| !t.is_empty())
}

/// Iterates `(1-based line number, line without its "\n" or "\r\n")`.
pub(crate) struct Lines<'a> {
    rest: &'a [u8],
    line_no: usize,
    done: bool,
}

impl<'a> Lines<'a> {
    pub(crate) fn new(bytes: &'a [u8]) -> Self {
        Self {
            rest: bytes,
            line_no: 0,
            done: bytes.is_empty(),
        }
    }

    /// Bytes not yet returned (used to bound header counts).
    pub(crate) fn remaining(&self) -> usize {
        self.rest.len()
    }
}

impl<'a> Iterator for Lines<'a> {
    type Item = (usize, &'a [u8]);
    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        self.line_no += 1;
        let (line, rest) = match self.rest.iter().position(|&b| b == b'\n') {
            Some(i) => (
                self.rest.get(..i).unwrap_or_default(),
                self.rest.get(i + 1..).unwrap_or_default(),
            ),
            None => {
                self.done = true;
                (self.rest, &[][..])
            }
        };
        self.rest = rest;
        if rest.is_empty() {
            self.done = true;
        }
        Some((self.line_no, line.strip_suffix(b"\r").unwrap_or(line)))
    }
}

/// Builds a `Parse` error at a line.
pub(crate) fn parse_err(
    format: &'static str,
    line: usize,
    message: impl Into<String>,
) -> MeshError {
    MeshError::Parse {
        format,
        location: format!("line {line}"),
        message: message.into(),
    }
}

fn token_str<'a>(format: &'static str, line: usize, tok: &'a [u8]) -> Result<&'a str, MeshError> {
    std::str::from_utf8(tok).map_err(|_| parse_err(format, line, "token is not valid UTF-8"))
}

/// Parses a float token (Rust syntax, which also accepts `nan`/`inf`: those are reported by
/// validation, which names the vertex).
pub(crate) fn parse_f64(format: &'static str, line: usize, tok: &[u8]) -> Result<f64, MeshError> {
    let s = token_str(format, line, tok)?;
    s.parse::<f64>()
        .map_err(|_| parse_err(format, line, format!("expected a number, found {s:?}")))
}

/// Parses a signed integer token.
pub(crate) fn parse_i64(format: &'static str, line: usize, tok: &[u8]) -> Result<i64, MeshError> {
    let s = token_str(format, line, tok)?;
    s.parse::<i64>()
        .map_err(|_| parse_err(format, line, format!("expected an integer, found {s:?}")))
}

/// Parses a non-negative integer token.
pub(crate) fn parse_u64(format: &'static str, line: usize, tok: &[u8]) -> Result<u64, MeshError> {
    let s = token_str(format, line, tok)?;
    s.parse::<u64>().map_err(|_| {
        parse_err(
            format,
            line,
            format!("expected a non-negative integer, found {s:?}"),
        )
    })
}

/// Reads three coordinates from a token iterator.
pub(crate) fn parse_xyz<'a>(
    format: &'static str,
    line: usize,
    toks: &mut impl Iterator<Item = &'a [u8]>,
) -> Result<[f64; 3], MeshError> {
    let mut p = [0.0; 3];
    for c in &mut p {
        let tok = toks
            .next()
            .ok_or_else(|| parse_err(format, line, "vertex needs three coordinates"))?;
        *c = parse_f64(format, line, tok)?;
    }
    Ok(p)
}

/// Appends the fan triangulation of a polygon given corner by corner; keeps only the first and
/// previous corner, so a polygon of any length needs no allocation.
#[derive(Default)]
pub(crate) struct Fan {
    first: u32,
    prev: u32,
    corners: usize,
}

impl Fan {
    pub(crate) fn new() -> Self {
        Self::default()
    }

    /// Adds a corner; returns the triangle it closes, if any.
    pub(crate) fn push(&mut self, v: u32) -> Option<[u32; 3]> {
        let tri = match self.corners {
            0 => {
                self.first = v;
                None
            }
            1 => None,
            _ => Some([self.first, self.prev, v]),
        };
        self.prev = v;
        self.corners += 1;
        tri
    }

    pub(crate) fn corners(&self) -> usize {
        self.corners
    }
}

/// Pushes a triangle, enforcing the face limit.
pub(crate) fn push_face(
    faces: &mut Vec<[u32; 3]>,
    tri: [u32; 3],
    limits: &ReadLimits,
) -> Result<(), MeshError> {
    if faces.len() >= limits.max_faces {
        return Err(MeshError::LimitExceeded {
            what: "faces (triangles)",
            value: faces.len() as u64 + 1,
            limit: limits.max_faces as u64,
        });
    }
    faces.push(tri);
    Ok(())
}

/// Pushes a vertex, enforcing the vertex limit.
pub(crate) fn push_vertex(
    positions: &mut Vec<[f64; 3]>,
    p: [f64; 3],
    limits: &ReadLimits,
) -> Result<(), MeshError> {
    if positions.len() >= limits.max_vertices {
        return Err(MeshError::LimitExceeded {
            what: "vertices",
            value: positions.len() as u64 + 1,
            limit: limits.max_vertices as u64,
        });
    }
    positions.push(p);
    Ok(())
}
