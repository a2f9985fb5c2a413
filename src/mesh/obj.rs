//! Wavefront OBJ reader (geometry only).
//!
//! Vertex order is the order of the `v` lines and every vertex is kept, referenced or not; this is
//! why the crate does not use `tobj`, which re-indexes vertices per (position, uv, normal) triple.
//! `v x y z [w]` and `v x y z r g b` (extra columns ignored); `f` corners as `i`, `i/t`, `i//n`,
//! `i/t/n`, with negative indices relative to the vertices defined so far; polygons are
//! fan-triangulated; `\` line continuations are joined; all other statements are ignored.
use super::parse::{
    Fan, Lines, ReadLimits, check_bytes, parse_err, parse_i64, parse_xyz, push_face, push_vertex,
    tokens,
};
use super::{MeshError, MeshFormat, ReadInfo, TriMesh};

const FMT: &str = "OBJ";

/// Reads an OBJ file. Positive indices may refer to vertices defined later in the file (they are
/// checked against the final count); relative indices must refer to vertices already defined.
pub fn read_obj(bytes: &[u8], limits: &ReadLimits) -> Result<(TriMesh, ReadInfo), MeshError> {
    check_bytes(bytes, limits)?;
    let text = super::parse::strip_bom(bytes);
    let mut positions: Vec<[f64; 3]> = Vec::new();
    let mut faces: Vec<[u32; 3]> = Vec::new();
    // (file face number, first triangle, end triangle) of polygons with a forward reference,
    // checked once all vertices are known.
    let mut forward: Vec<(usize, usize, usize)> = Vec::new();
    let mut info = ReadInfo {
        format: Some(MeshFormat::Obj),
        ..ReadInfo::default()
    };
    let mut n_polygons = 0usize;
    let mut joined: Vec<u8> = Vec::new();
    let mut lines = Lines::new(text);
    while let Some((no, first)) = lines.next() {
        // Line continuation: a trailing backslash joins the next line (rare, but legal).
        let line: &[u8] = if first.ends_with(b"\\") {
            joined.clear();
            let mut cur = first;
            while let Some(body) = cur.strip_suffix(b"\\") {
                joined.extend_from_slice(body);
                joined.push(b' ');
                match lines.next() {
                    Some((_, next)) => cur = next,
                    None => {
                        cur = &[];
                        break;
                    }
                }
            }
            joined.extend_from_slice(cur);
            &joined
        } else {
            first
        };
        let line = match line.iter().position(|&b| b == b'#') {
            Some(i) => line.get(..i).unwrap_or_default(),
            None => line,
        };
        let mut toks = tokens(line);
        match toks.next() {
            Some(b"v") => {
                let p = parse_xyz(FMT, no, &mut toks)?;
                push_vertex(&mut positions, p, limits)?;
            }
            Some(b"f") => {
                let face = n_polygons;
                n_polygons += 1;
                let mut fan = Fan::new();
                let mut has_forward = false;
                let first_tri = faces.len();
                for tok in toks {
                    let idx_tok = tok.split(|&b| b == b'/').next().unwrap_or_default();
                    let v = resolve(no, face, idx_tok, positions.len())?;
                    has_forward |= v as usize >= positions.len();
                    if let Some(tri) = fan.push(v) {
                        push_face(&mut faces, tri, limits)?;
                    }
                }
                if fan.corners() < 3 {
                    return Err(parse_err(
                        FMT,
                        no,
                        format!("face has {} corners (need >= 3)", fan.corners()),
                    ));
                }
                if fan.corners() > 3 {
                    info.polygons_triangulated += 1;
                }
                if has_forward {
                    forward.push((face, first_tri, faces.len()));
                }
            }
            // vt, vn, vp, o, g, s, usemtl, mtllib, l, p, free-form geometry...: not geometry we use.
            _ => {}
        }
    }
    let n = positions.len();
    for &(face, start, end) in &forward {
        let tris = faces.get(start..end).unwrap_or_default();
        if let Some(&bad) = tris.iter().flatten().find(|&&i| i as usize >= n) {
            return Err(MeshError::IndexOutOfRange {
                face,
                // The file's own (1-based) index.
                index: i64::from(bad) + 1,
                n_vertices: n,
            });
        }
    }
    Ok((TriMesh::new(positions, faces), info))
}

/// Converts a 1-based or negative (relative) OBJ index to 0-based.
fn resolve(line: usize, face: usize, tok: &[u8], defined: usize) -> Result<u32, MeshError> {
    if tok.is_empty() {
        return Err(parse_err(FMT, line, "face corner without a vertex index"));
    }
    let i = parse_i64(FMT, line, tok)?;
    let zero_based = if i > 0 {
        i - 1
    } else if i < 0 {
        defined as i64 + i
    } else {
        return Err(parse_err(
            FMT,
            line,
            "vertex index 0 (OBJ indices are 1-based)",
        ));
    };
    if zero_based < 0 || zero_based >= i64::from(u32::MAX) {
        return Err(MeshError::IndexOutOfRange {
            face,
            index: i,
            n_vertices: defined,
        });
    }
    Ok(zero_based as u32)
}
