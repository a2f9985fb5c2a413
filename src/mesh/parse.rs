//! What the mesh readers share: the format names and read limits, limit checks, line and token
//! iteration, number parsing, and fan triangulation of polygons.
use super::MeshError;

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
