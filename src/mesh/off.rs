//! ASCII OFF reader (`OFF`, `COFF`, `NOFF`, `CNOFF`, `STOFF`...).
//!
//! Accepted: `#` comments anywhere, blank lines, the counts on the keyword line itself
//! (`OFF 8 12 0`) or on the next line, the edge count missing or ignored, extra per-vertex columns
//! (colours, normals, texture coordinates) and per-face colour columns ignored, polygons
//! fan-triangulated. Not accepted: `OFF BINARY`, 4D / n-dimensional OFF.
use super::parse::{
    Fan, Lines, ReadLimits, check_bytes, check_fits, check_limit, parse_err, parse_u64, parse_xyz,
    push_face, tokens,
};
use super::{MeshError, MeshFormat, ReadInfo, TriMesh};

const FMT: &str = "OFF";

/// What the keyword token says about the file.
enum Keyword {
    /// `[ST][C][N]OFF`: three coordinates first on every vertex line.
    Plain,
    /// A variant this reader does not handle (`4OFF`, `nOFF`), named.
    Unsupported(String),
}

fn keyword(tok: &[u8]) -> Option<Keyword> {
    let prefix = tok.strip_suffix(b"OFF")?;
    if prefix.iter().all(|b| b"STCN".contains(b)) {
        return Some(Keyword::Plain);
    }
    if prefix.iter().all(|b| b"STCN4n".contains(b)) {
        return Some(Keyword::Unsupported(
            String::from_utf8_lossy(tok).into_owned(),
        ));
    }
    None
}

/// Strips a `#` comment.
fn uncomment(line: &[u8]) -> &[u8] {
    match line.iter().position(|&b| b == b'#') {
        Some(i) => line.get(..i).unwrap_or_default(),
        None => line,
    }
}

/// True when the first non-blank, non-comment token is an OFF keyword.
pub(crate) fn looks_like_off(text: &[u8]) -> bool {
    for (_, line) in Lines::new(text) {
        if let Some(tok) = tokens(uncomment(line)).next() {
            return keyword(tok).is_some();
        }
    }
    false
}

/// Next line with at least one token (comments stripped), or `None` at end of input.
fn next_content<'a>(lines: &mut Lines<'a>) -> Option<(usize, &'a [u8])> {
    lines.find_map(|(no, line)| {
        let line = uncomment(line);
        tokens(line).next().map(|_| (no, line))
    })
}

/// Reads an ASCII OFF file. Vertex order and count are the file's; `ReadInfo` counts the
/// polygons that were fan-triangulated. Face indices are checked against the vertex count.
pub fn read_off(bytes: &[u8], limits: &ReadLimits) -> Result<(TriMesh, ReadInfo), MeshError> {
    check_bytes(bytes, limits)?;
    let text = super::parse::strip_bom(bytes);
    let mut lines = Lines::new(text);
    let (kw_line, header) = next_content(&mut lines).ok_or_else(|| MeshError::Truncated {
        format: FMT,
        message: "no OFF header".into(),
    })?;
    let mut toks = tokens(header);
    match toks.next().and_then(keyword) {
        Some(Keyword::Plain) => {}
        Some(Keyword::Unsupported(k)) => {
            return Err(parse_err(
                FMT,
                kw_line,
                format!("unsupported OFF variant {k:?}"),
            ));
        }
        None => return Err(parse_err(FMT, kw_line, "missing OFF keyword")),
    }
    let mut counts: Vec<&[u8]> = toks.collect();
    if counts.first() == Some(&&b"BINARY"[..]) {
        return Err(parse_err(FMT, kw_line, "binary OFF is not supported"));
    }
    let mut count_line = kw_line;
    if counts.is_empty() {
        let (no, line) = next_content(&mut lines).ok_or_else(|| MeshError::Truncated {
            format: FMT,
            message: format!("no vertex/face counts after the keyword on line {kw_line}"),
        })?;
        count_line = no;
        counts = tokens(line).collect();
    }
    if counts.len() < 2 {
        return Err(parse_err(
            FMT,
            count_line,
            "expected counts \"n_vertices n_faces [n_edges]\"",
        ));
    }
    let nv = parse_u64(FMT, count_line, counts.first().copied().unwrap_or_default())?;
    let nf = parse_u64(FMT, count_line, counts.get(1).copied().unwrap_or_default())?;
    // The third number (edges) is ignored: many writers put 0 or a wrong value there.
    check_limit("vertices", nv, limits.max_vertices)?;
    check_limit("faces", nf, limits.max_faces)?;
    // Shortest vertex line "0 0 0" is 5 bytes, shortest face "3 0 1 2" 7 bytes.
    check_fits(
        FMT,
        &format!("{nv} vertices and {nf} faces"),
        nv.saturating_mul(5).saturating_add(nf.saturating_mul(7)),
        lines.remaining(),
    )?;
    let nv = nv as usize;
    let nf = nf as usize;

    let mut positions = Vec::with_capacity(nv);
    for k in 0..nv {
        let (no, line) = next_content(&mut lines).ok_or_else(|| MeshError::Truncated {
            format: FMT,
            message: format!("input ends after {k} of {nv} vertices"),
        })?;
        positions.push(parse_xyz(FMT, no, &mut tokens(line))?);
    }

    let mut faces = Vec::with_capacity(nf);
    let mut info = ReadInfo {
        format: Some(MeshFormat::Off),
        ..ReadInfo::default()
    };
    for face in 0..nf {
        let (no, line) = next_content(&mut lines).ok_or_else(|| MeshError::Truncated {
            format: FMT,
            message: format!("input ends after {face} of {nf} faces"),
        })?;
        let mut toks = tokens(line);
        let n = parse_u64(FMT, no, toks.next().unwrap_or_default())?;
        if n < 3 {
            return Err(parse_err(
                FMT,
                no,
                format!("face {face} has {n} corners (need >= 3)"),
            ));
        }
        let mut fan = Fan::new();
        // Bounded by the line's tokens, never by the declared corner count.
        for tok in toks.by_ref() {
            let i = parse_u64(FMT, no, tok)?;
            if i >= nv as u64 {
                return Err(MeshError::IndexOutOfRange {
                    face,
                    index: i.min(i64::MAX as u64) as i64,
                    n_vertices: nv,
                });
            }
            if let Some(tri) = fan.push(i as u32) {
                push_face(&mut faces, tri, limits)?;
            }
            if fan.corners() as u64 == n {
                break;
            }
        }
        if (fan.corners() as u64) < n {
            return Err(parse_err(
                FMT,
                no,
                format!(
                    "face {face} declares {n} corners but lists {}",
                    fan.corners()
                ),
            ));
        }
        if n > 3 {
            info.polygons_triangulated += 1;
        }
    }
    Ok((TriMesh::new(positions, faces), info))
}
