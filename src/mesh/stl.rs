//! STL reader (binary and ASCII).
//!
//! STL stores a triangle soup: every triangle repeats its corner positions. Corners with
//! bit-identical coordinates are merged into one shared vertex, in first-seen order, and
//! `ReadInfo::vertices_merged` reports `corners - unique vertices`. (Bit-identical means `0.0`
//! and `-0.0` stay distinct; nothing is merged by tolerance.) Normals are ignored.
use super::parse::{ReadLimits, check_bytes, check_limit, parse_err, parse_f64, push_face};
use super::{MeshError, MeshFormat, ReadInfo, TriMesh};
use std::collections::HashMap;

const FMT: &str = "STL";

/// Binary STL: 80-byte header, u32 little-endian triangle count, then 50 bytes per triangle.
const HEADER: usize = 84;
const RECORD: usize = 50;

/// True when `bytes` has exactly the length a binary STL with its declared count must have
/// (the only reliable test, since the free-form header may start with "solid").
pub(crate) fn is_binary_stl(bytes: &[u8]) -> bool {
    declared_triangles(bytes).is_some_and(|n| {
        (n as u64)
            .checked_mul(RECORD as u64)
            .and_then(|b| b.checked_add(HEADER as u64))
            == Some(bytes.len() as u64)
    })
}

fn declared_triangles(bytes: &[u8]) -> Option<u32> {
    let c = bytes.get(80..84)?;
    Some(u32::from_le_bytes([
        *c.first()?,
        *c.get(1)?,
        *c.get(2)?,
        *c.get(3)?,
    ]))
}

/// Reads a binary or ASCII STL. Binary is chosen when the length matches the declared count
/// exactly, or when the file does not start with `solid`; otherwise ASCII.
pub fn read_stl(bytes: &[u8], limits: &ReadLimits) -> Result<(TriMesh, ReadInfo), MeshError> {
    check_bytes(bytes, limits)?;
    let text = super::parse::trim_start(super::parse::strip_bom(bytes));
    if is_binary_stl(bytes) || !text.starts_with(b"solid") {
        read_binary(bytes, limits)
    } else {
        read_ascii(bytes, limits)
    }
}

/// Merges corners by exact bit pattern.
struct Merger {
    positions: Vec<[f64; 3]>,
    index: HashMap<[u64; 3], u32>,
    corners: usize,
}

impl Merger {
    fn with_capacity(n: usize) -> Self {
        Self {
            positions: Vec::with_capacity(n),
            index: HashMap::with_capacity(n),
            corners: 0,
        }
    }

    fn add(&mut self, p: [f64; 3], limits: &ReadLimits) -> Result<u32, MeshError> {
        self.corners += 1;
        let key = p.map(f64::to_bits);
        if let Some(&i) = self.index.get(&key) {
            return Ok(i);
        }
        let i = self.positions.len();
        check_limit("vertices", i as u64 + 1, limits.max_vertices)?;
        self.positions.push(p);
        self.index.insert(key, i as u32);
        Ok(i as u32)
    }

    fn finish(self, faces: Vec<[u32; 3]>, polygons: usize) -> (TriMesh, ReadInfo) {
        let info = ReadInfo {
            format: Some(MeshFormat::Stl),
            polygons_triangulated: polygons,
            vertices_merged: self.corners - self.positions.len(),
        };
        (TriMesh::new(self.positions, faces), info)
    }
}

fn read_binary(bytes: &[u8], limits: &ReadLimits) -> Result<(TriMesh, ReadInfo), MeshError> {
    let n = declared_triangles(bytes).ok_or_else(|| MeshError::Truncated {
        format: FMT,
        message: format!(
            "binary STL needs an {HEADER}-byte header, input has {} bytes",
            bytes.len()
        ),
    })?;
    check_limit("faces", u64::from(n), limits.max_faces)?;
    let need = HEADER as u64 + u64::from(n) * RECORD as u64;
    if (bytes.len() as u64) < need {
        return Err(MeshError::Truncated {
            format: FMT,
            message: format!(
                "header declares {n} triangles ({need} bytes) but input has {} bytes",
                bytes.len()
            ),
        });
    }
    // Trailing bytes after the last record are tolerated (some exporters pad); detection by
    // content alone requires the exact length, see `is_binary_stl`.
    let n = n as usize;
    let mut merger = Merger::with_capacity(n.saturating_mul(3) / 6 + 1);
    let mut faces = Vec::with_capacity(n);
    let body = bytes.get(HEADER..).unwrap_or_default();
    for rec in body.chunks_exact(RECORD).take(n) {
        let mut tri = [0u32; 3];
        // Bytes 0..12 are the facet normal; corners at 12, 24, 36; 48..50 attribute count.
        for (k, t) in tri.iter_mut().enumerate() {
            let mut p = [0.0f64; 3];
            for (c, x) in p.iter_mut().enumerate() {
                let o = 12 + 12 * k + 4 * c;
                let b = rec.get(o..o + 4).unwrap_or(&[0; 4]);
                let mut raw = [0u8; 4];
                raw.copy_from_slice(b);
                *x = f64::from(f32::from_le_bytes(raw));
            }
            *t = merger.add(p, limits)?;
        }
        push_face(&mut faces, tri, limits)?;
    }
    Ok(merger.finish(faces, 0))
}

fn read_ascii(bytes: &[u8], limits: &ReadLimits) -> Result<(TriMesh, ReadInfo), MeshError> {
    let mut merger = Merger::with_capacity(0);
    let mut faces = Vec::new();
    let mut polygons = 0;
    // Corners of the current facet: (first, previous, count) for fan triangulation.
    let mut fan = super::parse::Fan::new();
    let mut in_facet = false;
    let mut facet_line = 0;
    for (no, line) in super::parse::Lines::new(bytes) {
        let mut toks = super::parse::tokens(line);
        match toks.next() {
            Some(b"facet") => {
                if in_facet {
                    return Err(parse_err(
                        FMT,
                        no,
                        "facet inside a facet (missing endfacet)",
                    ));
                }
                in_facet = true;
                facet_line = no;
                fan = super::parse::Fan::new();
            }
            Some(b"vertex") => {
                if !in_facet {
                    return Err(parse_err(FMT, no, "vertex outside a facet"));
                }
                let mut p = [0.0; 3];
                for c in &mut p {
                    let tok = toks
                        .next()
                        .ok_or_else(|| parse_err(FMT, no, "vertex needs three coordinates"))?;
                    *c = parse_f64(FMT, no, tok)?;
                }
                let v = merger.add(p, limits)?;
                if let Some(tri) = fan.push(v) {
                    push_face(&mut faces, tri, limits)?;
                }
            }
            Some(b"endfacet") => {
                if !in_facet {
                    return Err(parse_err(FMT, no, "endfacet without facet"));
                }
                if fan.corners() < 3 {
                    return Err(parse_err(
                        FMT,
                        no,
                        format!("facet has {} vertices (need >= 3)", fan.corners()),
                    ));
                }
                if fan.corners() > 3 {
                    polygons += 1;
                }
                in_facet = false;
            }
            // solid, outer loop, endloop, endsolid, blank lines: structure only.
            _ => {}
        }
    }
    if in_facet {
        return Err(MeshError::Truncated {
            format: FMT,
            message: format!("facet opened on line {facet_line} has no endfacet"),
        });
    }
    Ok(merger.finish(faces, polygons))
}
