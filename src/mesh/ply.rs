//! PLY reader: `ascii`, `binary_little_endian` and `binary_big_endian`.
//!
//! The `vertex` element's `x y z` (any scalar type, anywhere among its properties) and the `face`
//! element's `vertex_indices` (or `vertex_index`) list are read; every other element and property
//! is skipped, which for binary files needs each type's size (and, for lists, the count read
//! first). Polygons are fan-triangulated. Vertex order and count are the file's.
use super::parse::{Fan, Lines, ReadLimits, check_bytes, check_fits, check_limit, push_face};
use super::{MeshError, MeshFormat, ReadInfo, TriMesh};

const FMT: &str = "PLY";

/// A PLY scalar type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &[u8]) -> Option<Self> {
        Some(match name {
            b"char" | b"int8" => Scalar::I8,
            b"uchar" | b"uint8" => Scalar::U8,
            b"short" | b"int16" => Scalar::I16,
            b"ushort" | b"uint16" => Scalar::U16,
            b"int" | b"int32" => Scalar::I32,
            b"uint" | b"uint32" => Scalar::U32,
            b"float" | b"float32" => Scalar::F32,
            b"double" | b"float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    fn is_int(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }
}

#[derive(Clone, Copy, Debug)]
enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Debug)]
struct Property {
    name: Vec<u8>,
    kind: Kind,
}

#[derive(Debug)]
struct Element {
    name: Vec<u8>,
    count: u64,
    props: Vec<Property>,
    line: usize,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Encoding {
    Ascii,
    Le,
    Be,
}

struct Header {
    encoding: Encoding,
    elements: Vec<Element>,
    /// Byte offset of the first body byte.
    body: usize,
    /// Line number of `end_header` (ASCII bodies count lines from there).
    end_line: usize,
}

fn header_err(line: usize, msg: impl Into<String>) -> MeshError {
    super::parse::parse_err(FMT, line, msg)
}

fn parse_header(bytes: &[u8]) -> Result<Header, MeshError> {
    let mut lines = Lines::new(bytes);
    match lines.next() {
        Some((_, b"ply")) => {}
        _ => return Err(header_err(1, "missing \"ply\" magic line")),
    }
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    for (no, line) in lines.by_ref() {
        let mut t = super::parse::tokens(line);
        match t.next() {
            None | Some(b"comment") | Some(b"obj_info") => {}
            Some(b"format") => {
                encoding = Some(match t.next() {
                    Some(b"ascii") => Encoding::Ascii,
                    Some(b"binary_little_endian") => Encoding::Le,
                    Some(b"binary_big_endian") => Encoding::Be,
                    other => {
                        let seen = String::from_utf8_lossy(other.unwrap_or_default());
                        return Err(header_err(no, format!("unknown PLY format {seen:?}")));
                    }
                });
            }
            Some(b"element") => {
                let name = t
                    .next()
                    .ok_or_else(|| header_err(no, "element without a name"))?;
                let count = super::parse::parse_u64(FMT, no, t.next().unwrap_or_default())?;
                elements.push(Element {
                    name: name.to_vec(),
                    count,
                    props: Vec::new(),
                    line: no,
                });
            }
            Some(b"property") => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| header_err(no, "property before any element"))?;
                let ty = t.next().unwrap_or_default();
                let scalar = |tok: Option<&[u8]>| {
                    let tok = tok.unwrap_or_default();
                    Scalar::parse(tok).ok_or_else(|| {
                        let seen = String::from_utf8_lossy(tok);
                        header_err(no, format!("unknown property type {seen:?}"))
                    })
                };
                let kind = if ty == b"list" {
                    let count = scalar(t.next())?;
                    let item = scalar(t.next())?;
                    if !count.is_int() {
                        return Err(header_err(no, "list count type must be an integer type"));
                    }
                    Kind::List { count, item }
                } else {
                    Kind::Scalar(scalar(Some(ty))?)
                };
                let name = t
                    .next()
                    .ok_or_else(|| header_err(no, "property without a name"))?;
                el.props.push(Property {
                    name: name.to_vec(),
                    kind,
                });
            }
            Some(b"end_header") => {
                let encoding =
                    encoding.ok_or_else(|| header_err(no, "no format line before end_header"))?;
                return Ok(Header {
                    encoding,
                    elements,
                    body: bytes.len() - lines.remaining(),
                    end_line: no,
                });
            }
            Some(other) => {
                let seen = String::from_utf8_lossy(other);
                return Err(header_err(no, format!("unknown header keyword {seen:?}")));
            }
        }
    }
    Err(MeshError::Truncated {
        format: FMT,
        message: "header has no end_header line".into(),
    })
}

/// Reads a PLY file. Face indices are checked against the declared vertex count.
pub fn read_ply(bytes: &[u8], limits: &ReadLimits) -> Result<(TriMesh, ReadInfo), MeshError> {
    check_bytes(bytes, limits)?;
    let header = parse_header(bytes)?;
    let body_bytes = bytes.get(header.body..).unwrap_or_default();
    let vertex_el = header.elements.iter().position(|e| e.name == b"vertex");
    let face_el = header.elements.iter().position(|e| e.name == b"face");
    let nv = vertex_el
        .and_then(|i| header.elements.get(i))
        .map_or(0, |e| e.count);
    check_limit("vertices", nv, limits.max_vertices)?;
    if let Some(e) = face_el.and_then(|i| header.elements.get(i)) {
        check_limit("faces", e.count, limits.max_faces)?;
    }

    // Minimum bytes per element: binary = fixed sizes (+ list counts); ASCII = 2 per value
    // (digit + separator). Their sum bounds every element count by the body length, including
    // elements we only skip, so a tiny file cannot make us loop billions of times.
    let mut need: u64 = 0;
    for el in &header.elements {
        let per: u64 = el
            .props
            .iter()
            .map(|p| match (header.encoding, p.kind) {
                (Encoding::Ascii, _) => 2,
                (_, Kind::Scalar(s)) => s.size() as u64,
                (_, Kind::List { count, .. }) => count.size() as u64,
            })
            .sum();
        need = need.saturating_add(el.count.saturating_mul(per.max(1)));
    }
    // The last ASCII value may lack its separator.
    let slack = u64::from(header.encoding == Encoding::Ascii);
    check_fits(
        FMT,
        "its elements",
        need.saturating_sub(slack),
        body_bytes.len(),
    )?;

    let mut body = Body::new(header.encoding, bytes, header.body, header.end_line);
    let mut positions: Vec<[f64; 3]> = Vec::new();
    let mut faces: Vec<[u32; 3]> = Vec::new();
    let mut info = ReadInfo {
        format: Some(MeshFormat::Ply),
        ..ReadInfo::default()
    };
    for (ei, el) in header.elements.iter().enumerate() {
        if Some(ei) == vertex_el {
            read_vertices(&mut body, el, &mut positions)?;
        } else if Some(ei) == face_el {
            read_faces(&mut body, el, nv, limits, &mut faces, &mut info)?;
        } else {
            for _ in 0..el.count {
                for p in &el.props {
                    body.skip(p.kind)?;
                }
            }
        }
    }
    Ok((TriMesh::new(positions, faces), info))
}

fn read_vertices(
    body: &mut Body<'_>,
    el: &Element,
    positions: &mut Vec<[f64; 3]>,
) -> Result<(), MeshError> {
    let find = |n: &[u8]| {
        el.props
            .iter()
            .position(|p| p.name == n)
            .filter(|&i| matches!(el.props.get(i).map(|p| p.kind), Some(Kind::Scalar(_))))
    };
    let axes = [find(b"x"), find(b"y"), find(b"z")];
    if axes.iter().any(Option::is_none) {
        return Err(header_err(
            el.line,
            "vertex element needs scalar properties x, y and z",
        ));
    }
    // Checked against the limits and the body length by the caller.
    positions.reserve_exact(el.count as usize);
    for _ in 0..el.count {
        let mut p = [0.0; 3];
        for (pi, prop) in el.props.iter().enumerate() {
            match (axes.iter().position(|&a| a == Some(pi)), prop.kind) {
                (Some(axis), Kind::Scalar(s)) => {
                    if let Some(c) = p.get_mut(axis) {
                        *c = body.read_f64(s)?;
                    }
                }
                (_, kind) => body.skip(kind)?,
            }
        }
        positions.push(p);
    }
    Ok(())
}

fn read_faces(
    body: &mut Body<'_>,
    el: &Element,
    nv: u64,
    limits: &ReadLimits,
    faces: &mut Vec<[u32; 3]>,
    info: &mut ReadInfo,
) -> Result<(), MeshError> {
    let list = el
        .props
        .iter()
        .position(|p| {
            (p.name == b"vertex_indices" || p.name == b"vertex_index")
                && matches!(p.kind, Kind::List { item, .. } if item.is_int())
        })
        .ok_or_else(|| header_err(el.line, "face element needs an integer list vertex_indices"))?;
    faces.reserve(el.count as usize);
    for face in 0..el.count as usize {
        for (pi, prop) in el.props.iter().enumerate() {
            let (Kind::List { count, item }, true) = (prop.kind, pi == list) else {
                body.skip(prop.kind)?;
                continue;
            };
            let n = body.read_count(count, item)?;
            if n < 3 {
                return Err(body.err(format!("face {face} has {n} corners (need >= 3)")));
            }
            let mut fan = Fan::new();
            for _ in 0..n {
                let i = body.read_int(item)?;
                if i < 0 || i as u64 >= nv {
                    return Err(MeshError::IndexOutOfRange {
                        face,
                        index: i,
                        n_vertices: nv as usize,
                    });
                }
                if let Some(tri) = fan.push(i as u32) {
                    push_face(faces, tri, limits)?;
                }
            }
            if n > 3 {
                info.polygons_triangulated += 1;
            }
        }
    }
    Ok(())
}

/// The element data after the header, read value by value.
struct Body<'a> {
    encoding: Encoding,
    bytes: &'a [u8],
    pos: usize,
    /// Current line (ASCII only).
    line: usize,
}

impl<'a> Body<'a> {
    fn new(encoding: Encoding, bytes: &'a [u8], pos: usize, end_line: usize) -> Self {
        Self {
            encoding,
            bytes,
            pos,
            line: end_line + 1,
        }
    }

    fn location(&self) -> String {
        match self.encoding {
            Encoding::Ascii => format!("line {}", self.line),
            _ => format!("byte {}", self.pos),
        }
    }

    fn err(&self, message: String) -> MeshError {
        MeshError::Parse {
            format: FMT,
            location: self.location(),
            message,
        }
    }

    fn truncated(&self, what: &str) -> MeshError {
        MeshError::Truncated {
            format: FMT,
            message: format!(
                "{what} at {} (input has {} bytes)",
                self.location(),
                self.bytes.len()
            ),
        }
    }

    /// Next whitespace-separated ASCII token.
    fn token(&mut self) -> Result<&'a [u8], MeshError> {
        let bytes = self.bytes;
        while let Some(&b) = bytes.get(self.pos) {
            if !b.is_ascii_whitespace() {
                break;
            }
            if b == b'\n' {
                self.line += 1;
            }
            self.pos += 1;
        }
        let start = self.pos;
        while bytes
            .get(self.pos)
            .is_some_and(|b| !b.is_ascii_whitespace())
        {
            self.pos += 1;
        }
        match bytes.get(start..self.pos) {
            Some(t) if !t.is_empty() => Ok(t),
            _ => Err(self.truncated("expected a value")),
        }
    }

    /// The next `N` raw bytes, in file order.
    fn raw<const N: usize>(&mut self) -> Result<[u8; N], MeshError> {
        let chunk = self
            .pos
            .checked_add(N)
            .and_then(|end| self.bytes.get(self.pos..end))
            .ok_or_else(|| self.truncated(&format!("expected {N} bytes")))?;
        let mut out = [0u8; N];
        out.copy_from_slice(chunk);
        self.pos += N;
        if self.encoding == Encoding::Be {
            out.reverse();
        }
        // `out` is now little-endian.
        Ok(out)
    }

    fn read_f64(&mut self, s: Scalar) -> Result<f64, MeshError> {
        if self.encoding == Encoding::Ascii {
            let line = self.line;
            let tok = self.token()?;
            return super::parse::parse_f64(FMT, line, tok);
        }
        Ok(match s {
            Scalar::F32 => f64::from(f32::from_le_bytes(self.raw::<4>()?)),
            Scalar::F64 => f64::from_le_bytes(self.raw::<8>()?),
            _ => self.read_int(s)? as f64,
        })
    }

    fn read_int(&mut self, s: Scalar) -> Result<i64, MeshError> {
        if self.encoding == Encoding::Ascii {
            let line = self.line;
            let tok = self.token()?;
            return super::parse::parse_i64(FMT, line, tok);
        }
        Ok(match s {
            Scalar::I8 => i64::from(i8::from_le_bytes(self.raw::<1>()?)),
            Scalar::U8 => i64::from(u8::from_le_bytes(self.raw::<1>()?)),
            Scalar::I16 => i64::from(i16::from_le_bytes(self.raw::<2>()?)),
            Scalar::U16 => i64::from(u16::from_le_bytes(self.raw::<2>()?)),
            Scalar::I32 => i64::from(i32::from_le_bytes(self.raw::<4>()?)),
            Scalar::U32 => i64::from(u32::from_le_bytes(self.raw::<4>()?)),
            Scalar::F32 | Scalar::F64 => {
                return Err(self.err("expected an integer type".into()));
            }
        })
    }

    /// Reads a list count and checks that `count` items of type `item` can still follow.
    fn read_count(&mut self, count: Scalar, item: Scalar) -> Result<u64, MeshError> {
        let n = self.read_int(count)?;
        let n = u64::try_from(n).map_err(|_| self.err(format!("negative list count {n}")))?;
        let min = if self.encoding == Encoding::Ascii {
            2
        } else {
            item.size() as u64
        };
        if n.saturating_mul(min) > (self.bytes.len() - self.pos.min(self.bytes.len())) as u64 + 1 {
            return Err(self.truncated(&format!("list of {n} items does not fit")));
        }
        Ok(n)
    }

    fn skip(&mut self, kind: Kind) -> Result<(), MeshError> {
        match (self.encoding, kind) {
            (Encoding::Ascii, Kind::Scalar(_)) => self.token().map(|_| ()),
            (_, Kind::Scalar(s)) => self.advance(s.size()),
            (_, Kind::List { count, item }) => {
                let n = self.read_count(count, item)?;
                if self.encoding == Encoding::Ascii {
                    for _ in 0..n {
                        self.token()?;
                    }
                    Ok(())
                } else {
                    // read_count bounded n * size by the remaining bytes.
                    self.advance(n as usize * item.size())
                }
            }
        }
    }

    fn advance(&mut self, n: usize) -> Result<(), MeshError> {
        match self.pos.checked_add(n) {
            Some(end) if end <= self.bytes.len() => {
                self.pos = end;
                Ok(())
            }
            _ => Err(self.truncated(&format!("expected {n} bytes"))),
        }
    }
}
