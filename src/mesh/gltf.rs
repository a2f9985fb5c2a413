//! glTF 2.0 reader (JSON `.gltf` and binary `.glb`).
//!
//! The document is parsed and validated by the `gltf` crate; the GLB container and every
//! accessor are read here with explicit bounds checks, so a hostile file yields an error, never a
//! panic or an out-of-bounds read. All triangle primitives (`TRIANGLES`, and `TRIANGLE_STRIP` /
//! `TRIANGLE_FAN` converted to triangles) of the default scene (else scene 0, else every root
//! node) are gathered in depth-first node order, with node transforms (matrix or TRS, composed
//! in f64) applied to positions, and concatenated: vertex order is primitive order, then
//! accessor order. Buffers come from the GLB `BIN` chunk or base64 `data:` URIs; any other URI is
//! refused with [`MeshError::ExternalUri`]. Positions are f32 in glTF (inherent to the format).
use super::parse::{ReadLimits, check_bytes, check_limit};
use super::{MeshError, MeshFormat, ReadInfo, TriMesh};
use base64::Engine as _;
use gltf::accessor::{DataType, Dimensions};
use gltf::mesh::Mode;
use std::borrow::Cow;

const FMT: &str = "glTF";

/// Column-major 4x4 matrix, `m[column][row]`, as glTF stores it.
type Mat4 = [[f64; 4]; 4];

const IDENTITY: Mat4 = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// Reads a glTF JSON document or a GLB file (told apart by the `glTF` magic).
pub fn read_gltf(bytes: &[u8], limits: &ReadLimits) -> Result<(TriMesh, ReadInfo), MeshError> {
    check_bytes(bytes, limits)?;
    let (json, bin, format) = if bytes.starts_with(b"glTF") {
        let (json, bin) = split_glb(bytes)?;
        (json, bin, MeshFormat::Glb)
    } else {
        (bytes, None, MeshFormat::Gltf)
    };
    let doc = parse_document(json)?;
    let mut buffers = Buffers {
        bin,
        cache: vec![None; doc.buffers().len()],
    };
    let mut out = Gather {
        positions: Vec::new(),
        faces: Vec::new(),
        limits,
    };
    for (node, world) in scene_nodes(&doc)? {
        let Some(mesh) = node.mesh() else { continue };
        for prim in mesh.primitives() {
            out.primitive(&prim, &world, &mut buffers)?;
        }
    }
    let info = ReadInfo {
        format: Some(format),
        ..ReadInfo::default()
    };
    Ok((TriMesh::new(out.positions, out.faces), info))
}

/// Deserializes and validates the JSON document.
///
/// gltf-json 1.4.1's validation hook for primitives indexes `accessors[POSITION]` before the
/// index itself is checked, and panics on a dangling POSITION index (found by fuzzing); those
/// indices are therefore checked here first.
fn parse_document(json: &[u8]) -> Result<gltf::Document, MeshError> {
    let root: gltf::json::Root = gltf::json::deserialize::from_slice(json)
        .map_err(|e| MeshError::Gltf(format!("invalid JSON document: {e}")))?;
    let n_accessors = root.accessors.len();
    for (m, mesh) in root.meshes.iter().enumerate() {
        for (p, prim) in mesh.primitives.iter().enumerate() {
            if let Some(bad) = prim.attributes.values().find(|i| i.value() >= n_accessors) {
                return Err(MeshError::Gltf(format!(
                    "mesh {m} primitive {p}: attribute accessor {} does not exist ({n_accessors} accessors)",
                    bad.value()
                )));
            }
        }
    }
    gltf::Document::from_json(root).map_err(|e| MeshError::Gltf(format!("invalid document: {e}")))
}

fn le_u32(bytes: &[u8], at: usize) -> Option<u32> {
    let b = bytes.get(at..at.checked_add(4)?)?;
    Some(u32::from_le_bytes([
        *b.first()?,
        *b.get(1)?,
        *b.get(2)?,
        *b.get(3)?,
    ]))
}

/// Splits a GLB container into its JSON chunk and optional BIN chunk.
fn split_glb(bytes: &[u8]) -> Result<(&[u8], Option<&[u8]>), MeshError> {
    let truncated = |message: String| MeshError::Truncated {
        format: "GLB",
        message,
    };
    let (Some(version), Some(length)) = (le_u32(bytes, 4), le_u32(bytes, 8)) else {
        return Err(truncated(format!(
            "12-byte header, input has {} bytes",
            bytes.len()
        )));
    };
    if version != 2 {
        return Err(MeshError::Gltf(format!(
            "unsupported GLB version {version}"
        )));
    }
    let length = length as usize;
    let file = bytes.get(..length).ok_or_else(|| {
        truncated(format!(
            "header says {length} bytes, input has {}",
            bytes.len()
        ))
    })?;
    let mut at = 12;
    let mut json = None;
    let mut bin = None;
    while at < file.len() {
        let (Some(len), Some(ty)) = (le_u32(file, at), file.get(at + 4..at + 8)) else {
            return Err(truncated(format!("chunk header at byte {at}")));
        };
        let start = at + 8;
        let data = start
            .checked_add(len as usize)
            .and_then(|end| file.get(start..end))
            .ok_or_else(|| truncated(format!("chunk at byte {at} declares {len} bytes")))?;
        match (ty, json.is_some()) {
            (b"JSON", false) => json = Some(data),
            (b"BIN\0", true) if bin.is_none() => bin = Some(data),
            (_, false) => {
                return Err(MeshError::Gltf(format!(
                    "first GLB chunk (byte {at}) is not JSON"
                )));
            }
            // Unknown chunks must be ignored (glTF 2.0 spec, GLB "Chunks").
            _ => {}
        }
        at = start + data.len();
    }
    let json = json.ok_or_else(|| truncated("no JSON chunk".into()))?;
    Ok((json, bin))
}

/// Buffer data, decoded on first use.
struct Buffers<'a> {
    bin: Option<&'a [u8]>,
    cache: Vec<Option<Cow<'a, [u8]>>>,
}

impl<'a> Buffers<'a> {
    fn get(&mut self, buffer: &gltf::Buffer<'_>) -> Result<&[u8], MeshError> {
        let i = buffer.index();
        let slot = self
            .cache
            .get_mut(i)
            .ok_or_else(|| MeshError::Gltf(format!("buffer {i} does not exist")))?;
        if slot.is_none() {
            let data: Cow<'a, [u8]> = match buffer.source() {
                gltf::buffer::Source::Bin => Cow::Borrowed(self.bin.ok_or_else(|| {
                    MeshError::Gltf(format!("buffer {i} refers to a missing GLB BIN chunk"))
                })?),
                gltf::buffer::Source::Uri(uri) => Cow::Owned(decode_data_uri(uri)?),
            };
            if data.len() < buffer.length() {
                return Err(MeshError::OutOfBounds {
                    format: FMT,
                    what: format!("buffer {i}"),
                    message: format!(
                        "byteLength {} but only {} bytes of data",
                        buffer.length(),
                        data.len()
                    ),
                });
            }
            *slot = Some(data);
        }
        Ok(slot.as_deref().unwrap_or_default())
    }
}

/// Decodes a `data:[mime];base64,...` URI; anything else is an external resource.
fn decode_data_uri(uri: &str) -> Result<Vec<u8>, MeshError> {
    let refused = || MeshError::ExternalUri {
        uri: uri.chars().take(200).collect(),
    };
    let rest = uri.strip_prefix("data:").ok_or_else(refused)?;
    let (meta, payload) = rest
        .split_once(',')
        .ok_or_else(|| MeshError::Gltf("data URI without a comma".into()))?;
    if !meta.ends_with(";base64") {
        return Err(MeshError::Gltf(format!(
            "data URI is not base64 ({meta:?})"
        )));
    }
    base64::engine::general_purpose::STANDARD
        .decode(payload)
        .map_err(|e| MeshError::Gltf(format!("data URI: invalid base64: {e}")))
}

/// Nodes with a world transform, depth first, from the default scene, else scene 0, else all
/// root nodes. The hierarchy must be a forest (glTF requires it); a node met twice (a cycle or a
/// shared child) is an error, which also keeps the walk finite.
fn scene_nodes(doc: &gltf::Document) -> Result<Vec<(gltf::Node<'_>, Mat4)>, MeshError> {
    let roots: Vec<gltf::Node<'_>> = match doc.default_scene().or_else(|| doc.scenes().next()) {
        Some(scene) => scene.nodes().collect(),
        None => {
            let mut is_child = vec![false; doc.nodes().len()];
            for c in doc.nodes().flat_map(|n| n.children()) {
                if let Some(f) = is_child.get_mut(c.index()) {
                    *f = true;
                }
            }
            doc.nodes()
                .filter(|n| !is_child.get(n.index()).copied().unwrap_or(false))
                .collect()
        }
    };
    let mut seen = vec![false; doc.nodes().len()];
    let mut out = Vec::new();
    let mut stack: Vec<(gltf::Node<'_>, Mat4)> =
        roots.into_iter().rev().map(|n| (n, IDENTITY)).collect();
    while let Some((node, parent)) = stack.pop() {
        match seen.get_mut(node.index()) {
            Some(s) if !*s => *s = true,
            _ => {
                return Err(MeshError::Gltf(format!(
                    "node {} appears twice in the node hierarchy",
                    node.index()
                )));
            }
        }
        let world = mul(&parent, &local_matrix(&node));
        let children: Vec<_> = node.children().collect();
        stack.extend(children.into_iter().rev().map(|c| (c, world)));
        out.push((node, world));
    }
    Ok(out)
}

fn local_matrix(node: &gltf::Node<'_>) -> Mat4 {
    match node.transform() {
        gltf::scene::Transform::Matrix { matrix } => matrix.map(|c| c.map(f64::from)),
        gltf::scene::Transform::Decomposed {
            translation: t,
            rotation: q,
            scale: s,
        } => {
            let [x, y, z, w] = q.map(f64::from);
            let [sx, sy, sz] = s.map(f64::from);
            // Rotation matrix of the unit quaternion (x, y, z, w), columns scaled: T * R * S.
            let r = [
                [
                    1.0 - 2.0 * (y * y + z * z),
                    2.0 * (x * y + z * w),
                    2.0 * (x * z - y * w),
                ],
                [
                    2.0 * (x * y - z * w),
                    1.0 - 2.0 * (x * x + z * z),
                    2.0 * (y * z + x * w),
                ],
                [
                    2.0 * (x * z + y * w),
                    2.0 * (y * z - x * w),
                    1.0 - 2.0 * (x * x + y * y),
                ],
            ];
            let col = |c: [f64; 3], k: f64| [c[0] * k, c[1] * k, c[2] * k, 0.0];
            [
                col(r[0], sx),
                col(r[1], sy),
                col(r[2], sz),
                [f64::from(t[0]), f64::from(t[1]), f64::from(t[2]), 1.0],
            ]
        }
    }
}

fn mul(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut m = [[0.0; 4]; 4];
    for (c, col) in m.iter_mut().enumerate() {
        for (r, v) in col.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[k][r] * b[c][k]).sum();
        }
    }
    m
}

fn apply(m: &Mat4, p: [f64; 3]) -> [f64; 3] {
    let mut out = [0.0; 3];
    for (r, o) in out.iter_mut().enumerate() {
        *o = m[0][r] * p[0] + m[1][r] * p[1] + m[2][r] * p[2] + m[3][r];
    }
    out
}

struct Gather<'l> {
    positions: Vec<[f64; 3]>,
    faces: Vec<[u32; 3]>,
    limits: &'l ReadLimits,
}

impl Gather<'_> {
    fn primitive(
        &mut self,
        prim: &gltf::Primitive<'_>,
        world: &Mat4,
        buffers: &mut Buffers<'_>,
    ) -> Result<(), MeshError> {
        let mode = prim.mode();
        if !matches!(
            mode,
            Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan
        ) {
            return Ok(()); // points and lines carry no surface
        }
        let Some(pos) = prim.get(&gltf::Semantic::Positions) else {
            return Err(MeshError::Gltf(format!(
                "primitive {} has no POSITION attribute",
                prim.index()
            )));
        };
        if pos.data_type() != DataType::F32 || pos.dimensions() != Dimensions::Vec3 {
            return Err(MeshError::Gltf(format!(
                "accessor {}: POSITION must be float VEC3",
                pos.index()
            )));
        }
        let n = pos.count();
        let base = self.positions.len();
        check_limit("vertices", (base + n) as u64, self.limits.max_vertices)?;
        let mut corners: Vec<u32> = Vec::new();
        if let Some(idx) = prim.indices() {
            if idx.dimensions() != Dimensions::Scalar
                || !matches!(
                    idx.data_type(),
                    DataType::U8 | DataType::U16 | DataType::U32
                )
            {
                return Err(MeshError::Gltf(format!(
                    "accessor {}: indices must be unsigned scalar",
                    idx.index()
                )));
            }
            // A triangle needs at least one index each, so this bounds the corner list too.
            check_limit(
                "index count",
                idx.count() as u64,
                self.limits.max_faces.saturating_mul(3),
            )?;
            for_each_element(&idx, buffers, |b| {
                let i = match b {
                    [a] => u32::from(*a),
                    [a, b] => u32::from(u16::from_le_bytes([*a, *b])),
                    [a, b, c, d] => u32::from_le_bytes([*a, *b, *c, *d]),
                    _ => u32::MAX,
                };
                corners.push(i);
            })?;
            if let Some(&bad) = corners.iter().find(|&&i| i as usize >= n) {
                return Err(MeshError::OutOfBounds {
                    format: FMT,
                    what: format!("accessor {}", idx.index()),
                    message: format!("index {bad} but POSITION has {n} elements"),
                });
            }
        } else {
            check_limit(
                "index count",
                n as u64,
                self.limits.max_faces.saturating_mul(3),
            )?;
            corners.extend(0..n as u32);
        }
        // No reserve from `n`: for_each_element checks the accessor against its bytes first, and
        // amortized growth then allocates only what the data really holds.
        let positions = &mut self.positions;
        for_each_element(&pos, buffers, |b| {
            let mut p = [0.0; 3];
            for (c, chunk) in p.iter_mut().zip(b.chunks_exact(4)) {
                let raw = <[u8; 4]>::try_from(chunk).unwrap_or_default();
                *c = f64::from(f32::from_le_bytes(raw));
            }
            positions.push(apply(world, p));
        })?;
        let base = u32::try_from(base).map_err(|_| MeshError::LimitExceeded {
            what: "vertices",
            value: base as u64,
            limit: u32::MAX as u64,
        })?;
        let tri = |a: usize, b: usize, c: usize| -> Option<[u32; 3]> {
            let at = |i: usize| corners.get(i)?.checked_add(base);
            Some([at(a)?, at(b)?, at(c)?])
        };
        let m = corners.len();
        let n_tris = match mode {
            Mode::Triangles => m / 3,
            _ => m.saturating_sub(2),
        };
        check_limit(
            "faces",
            (self.faces.len() + n_tris) as u64,
            self.limits.max_faces,
        )?;
        for t in 0..n_tris {
            // Strip and fan orders from the glTF 2.0 spec, section 3.7.2.1 (Topology Types).
            let f = match mode {
                Mode::Triangles => tri(3 * t, 3 * t + 1, 3 * t + 2),
                Mode::TriangleStrip => tri(t, t + 1 + t % 2, t + 2 - t % 2),
                _ => tri(t + 1, t + 2, 0),
            };
            self.faces.extend(f);
        }
        Ok(())
    }
}

/// Calls `f` with the bytes of each element of `acc` (little-endian, `acc.size()` bytes), after
/// checking that the accessor lies inside its buffer view and the view inside its buffer.
/// Accessors without a buffer view (all zeros, meant for sparse data) and sparse accessors are
/// refused: neither is useful for a mesh, and a bare count would be unbounded by the input.
fn for_each_element(
    acc: &gltf::Accessor<'_>,
    buffers: &mut Buffers<'_>,
    mut f: impl FnMut(&[u8]),
) -> Result<(), MeshError> {
    let oob = |message: String| MeshError::OutOfBounds {
        format: FMT,
        what: format!("accessor {}", acc.index()),
        message,
    };
    if acc.sparse().is_some() {
        return Err(MeshError::Gltf(format!(
            "accessor {}: sparse accessors are not supported",
            acc.index()
        )));
    }
    let size = acc.size();
    let count = acc.count();
    let Some(view) = acc.view() else {
        return Err(MeshError::Gltf(format!(
            "accessor {} has no bufferView",
            acc.index()
        )));
    };
    let data = buffers.get(&view.buffer())?;
    let view_bytes = view
        .offset()
        .checked_add(view.length())
        .and_then(|end| data.get(view.offset()..end))
        .ok_or_else(|| {
            oob(format!(
                "buffer view {} (offset {}, length {}) exceeds its buffer ({} bytes)",
                view.index(),
                view.offset(),
                view.length(),
                data.len()
            ))
        })?;
    let stride = view.stride().unwrap_or(size);
    if stride < size {
        return Err(oob(format!("byteStride {stride} < element size {size}")));
    }
    if count == 0 {
        return Ok(());
    }
    let end = (count - 1)
        .checked_mul(stride)
        .and_then(|x| x.checked_add(acc.offset()))
        .and_then(|x| x.checked_add(size))
        .filter(|&e| e <= view_bytes.len())
        .ok_or_else(|| {
            oob(format!(
                "offset {} + {count} elements of {size} bytes (stride {stride}) exceed buffer view {} ({} bytes)",
                acc.offset(),
                view.index(),
                view_bytes.len()
            ))
        })?;
    let span = view_bytes.get(acc.offset()..end).unwrap_or_default();
    for k in 0..count {
        if let Some(el) = span.get(k * stride..k * stride + size) {
            f(el);
        }
    }
    Ok(())
}
