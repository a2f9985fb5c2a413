//! Mesh writers (round-trip tests, result export with per-vertex colours).
//!
//! Every writer keeps vertex order and count (unreferenced vertices included), except STL, which
//! has no shared vertices. Text formats write each f64 in its shortest round-trip form (`{:?}`),
//! so OFF, OBJ, ASCII PLY and ASCII STL are lossless; binary PLY writes `double`s. Binary STL and
//! glTF/GLB store f32 positions: that precision loss is inherent to those formats.
use super::{MeshError, MeshFormat, TriMesh};
use base64::Engine as _;
use std::fmt::Write as _;

/// Byte order of a PLY file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlyEncoding {
    Ascii,
    BinaryLe,
    BinaryBe,
}

/// Writes `mesh` in `format` with default options (ASCII PLY without colours, binary STL).
pub fn write_mesh(mesh: &TriMesh, format: MeshFormat) -> Vec<u8> {
    match format {
        MeshFormat::Off => write_off(mesh),
        MeshFormat::Obj => write_obj(mesh),
        // Without colours the length check cannot fail.
        MeshFormat::Ply => write_ply(mesh, PlyEncoding::Ascii, None).unwrap_or_default(),
        MeshFormat::Stl => write_stl_binary(mesh),
        MeshFormat::Gltf => write_gltf(mesh),
        MeshFormat::Glb => write_glb(mesh),
    }
}

fn xyz(s: &mut String, p: &[f64; 3]) {
    let _ = write!(s, "{:?} {:?} {:?}", p[0], p[1], p[2]);
}

/// ASCII OFF: `OFF`, `nv nf 0`, one vertex per line, faces as `3 i j k` (0-based).
pub fn write_off(mesh: &TriMesh) -> Vec<u8> {
    let mut s = format!("OFF\n{} {} 0\n", mesh.n_vertices(), mesh.n_faces());
    for p in &mesh.positions {
        xyz(&mut s, p);
        s.push('\n');
    }
    for [a, b, c] in &mesh.faces {
        let _ = writeln!(s, "3 {a} {b} {c}");
    }
    s.into_bytes()
}

/// OBJ: `v x y z` lines then `f i j k` lines (1-based).
pub fn write_obj(mesh: &TriMesh) -> Vec<u8> {
    let mut s = String::from("# pdcmatch\n");
    for p in &mesh.positions {
        s.push_str("v ");
        xyz(&mut s, p);
        s.push('\n');
    }
    for [a, b, c] in &mesh.faces {
        let _ = writeln!(s, "f {} {} {}", a + 1, b + 1, c + 1);
    }
    s.into_bytes()
}

/// PLY with `double x y z`, optional `uchar red green blue` per vertex, and faces as
/// `list uchar int vertex_indices`. `colors`, when given, must have one entry per vertex
/// (else `CountMismatch`).
pub fn write_ply(
    mesh: &TriMesh,
    encoding: PlyEncoding,
    colors: Option<&[[u8; 3]]>,
) -> Result<Vec<u8>, MeshError> {
    if let Some(c) = colors
        && c.len() != mesh.n_vertices()
    {
        return Err(MeshError::CountMismatch {
            what: "vertex colours",
            declared: mesh.n_vertices() as u64,
            found: c.len() as u64,
        });
    }
    let format = match encoding {
        PlyEncoding::Ascii => "ascii",
        PlyEncoding::BinaryLe => "binary_little_endian",
        PlyEncoding::BinaryBe => "binary_big_endian",
    };
    let mut h = format!(
        "ply\nformat {format} 1.0\ncomment pdcmatch\nelement vertex {}\n\
         property double x\nproperty double y\nproperty double z\n",
        mesh.n_vertices()
    );
    if colors.is_some() {
        h.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    let _ = write!(
        h,
        "element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.n_faces()
    );
    let color = |i: usize| colors.and_then(|c| c.get(i)).copied();
    if encoding == PlyEncoding::Ascii {
        for (i, p) in mesh.positions.iter().enumerate() {
            xyz(&mut h, p);
            if let Some([r, g, b]) = color(i) {
                let _ = write!(h, " {r} {g} {b}");
            }
            h.push('\n');
        }
        for [a, b, c] in &mesh.faces {
            let _ = writeln!(h, "3 {a} {b} {c}");
        }
        return Ok(h.into_bytes());
    }
    let be = encoding == PlyEncoding::BinaryBe;
    let mut out = h.into_bytes();
    out.reserve(mesh.n_vertices() * 27 + mesh.n_faces() * 13);
    for (i, p) in mesh.positions.iter().enumerate() {
        for c in p {
            out.extend(if be { c.to_be_bytes() } else { c.to_le_bytes() });
        }
        if let Some(rgb) = color(i) {
            out.extend(rgb);
        }
    }
    for f in &mesh.faces {
        out.push(3);
        for &i in f {
            // Indices < 2^31 for any mesh within the read limits; `int` is what readers expect.
            let i = i as i32;
            out.extend(if be { i.to_be_bytes() } else { i.to_le_bytes() });
        }
    }
    Ok(out)
}

fn corner(mesh: &TriMesh, i: u32) -> [f64; 3] {
    mesh.positions.get(i as usize).copied().unwrap_or_default()
}

/// Unit normal of a triangle (zero for a degenerate one).
fn normal(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> [f64; 3] {
    let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
    let n = [
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ];
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    if len > 0.0 {
        n.map(|x| x / len)
    } else {
        [0.0; 3]
    }
}

/// Binary STL (f32 positions; one 50-byte record per face; unreferenced vertices are lost).
/// The header does not start with "solid".
pub fn write_stl_binary(mesh: &TriMesh) -> Vec<u8> {
    let mut out = b"pdcmatch binary STL".to_vec();
    out.resize(80, 0);
    out.extend((mesh.n_faces() as u32).to_le_bytes());
    for &[a, b, c] in &mesh.faces {
        let (pa, pb, pc) = (corner(mesh, a), corner(mesh, b), corner(mesh, c));
        for v in [normal(pa, pb, pc), pa, pb, pc] {
            for x in v {
                out.extend((x as f32).to_le_bytes());
            }
        }
        out.extend([0, 0]);
    }
    out
}

/// ASCII STL with shortest round-trip f64 coordinates (lossless).
pub fn write_stl_ascii(mesh: &TriMesh) -> Vec<u8> {
    let mut s = String::from("solid pdcmatch\n");
    for &[a, b, c] in &mesh.faces {
        let (pa, pb, pc) = (corner(mesh, a), corner(mesh, b), corner(mesh, c));
        s.push_str("  facet normal ");
        xyz(&mut s, &normal(pa, pb, pc));
        s.push_str("\n    outer loop\n");
        for p in [pa, pb, pc] {
            s.push_str("      vertex ");
            xyz(&mut s, &p);
            s.push('\n');
        }
        s.push_str("    endloop\n  endfacet\n");
    }
    s.push_str("endsolid pdcmatch\n");
    s.into_bytes()
}

/// The glTF JSON document and its single buffer (f32 VEC3 positions, then u32 indices).
/// With `uri` the buffer is embedded as a base64 data URI, else it is the GLB BIN chunk.
fn gltf_parts(mesh: &TriMesh, embed: bool) -> (serde_json::Value, Vec<u8>) {
    let nv = mesh.n_vertices();
    let nf = mesh.n_faces();
    let mut bin = Vec::with_capacity(12 * (nv + nf));
    let mut min = [f32::INFINITY; 3];
    let mut max = [f32::NEG_INFINITY; 3];
    for p in &mesh.positions {
        for k in 0..3 {
            let x = p[k] as f32;
            min[k] = min[k].min(x);
            max[k] = max[k].max(x);
            bin.extend(x.to_le_bytes());
        }
    }
    for f in &mesh.faces {
        for i in f {
            bin.extend(i.to_le_bytes());
        }
    }
    let mut buffer = serde_json::json!({ "byteLength": bin.len() });
    if embed {
        let b64 = base64::engine::general_purpose::STANDARD.encode(&bin);
        buffer["uri"] = format!("data:application/octet-stream;base64,{b64}").into();
    }
    let mut doc = serde_json::json!({
        "asset": { "version": "2.0", "generator": "pdcmatch" },
        "buffers": [buffer],
    });
    if nv == 0 {
        return (doc, bin);
    }
    let mut primitive = serde_json::json!({ "attributes": { "POSITION": 0 }, "mode": 4 });
    let mut views = vec![serde_json::json!({
        "buffer": 0, "byteOffset": 0, "byteLength": 12 * nv, "target": 34962
    })];
    let mut accessors = vec![serde_json::json!({
        "bufferView": 0, "componentType": 5126, "count": nv, "type": "VEC3",
        "min": min, "max": max
    })];
    if nf > 0 {
        views.push(serde_json::json!({
            "buffer": 0, "byteOffset": 12 * nv, "byteLength": 12 * nf, "target": 34963
        }));
        accessors.push(serde_json::json!({
            "bufferView": 1, "componentType": 5125, "count": 3 * nf, "type": "SCALAR"
        }));
        primitive["indices"] = 1.into();
    } else {
        // No faces: keep the vertices as a point primitive (readers skip it).
        primitive["mode"] = 0.into();
    }
    doc["scene"] = 0.into();
    doc["scenes"] = serde_json::json!([{ "nodes": [0] }]);
    doc["nodes"] = serde_json::json!([{ "mesh": 0 }]);
    doc["meshes"] = serde_json::json!([{ "primitives": [primitive] }]);
    doc["bufferViews"] = views.into();
    doc["accessors"] = accessors.into();
    (doc, bin)
}

/// glTF 2.0 JSON with the buffer embedded as a base64 data URI (f32 positions, u32 indices).
pub fn write_gltf(mesh: &TriMesh) -> Vec<u8> {
    let (doc, _) = gltf_parts(mesh, true);
    doc.to_string().into_bytes()
}

/// Binary glTF (GLB): JSON chunk padded with spaces, BIN chunk padded with zeros.
pub fn write_glb(mesh: &TriMesh) -> Vec<u8> {
    let (doc, mut bin) = gltf_parts(mesh, false);
    let mut json = doc.to_string().into_bytes();
    while json.len() % 4 != 0 {
        json.push(b' ');
    }
    while bin.len() % 4 != 0 {
        bin.push(0);
    }
    let total = 12 + 8 + json.len() + 8 + bin.len();
    let mut out = Vec::with_capacity(total);
    out.extend(b"glTF");
    out.extend(2u32.to_le_bytes());
    out.extend((total as u32).to_le_bytes());
    out.extend((json.len() as u32).to_le_bytes());
    out.extend(b"JSON");
    out.extend(json);
    out.extend((bin.len() as u32).to_le_bytes());
    out.extend(b"BIN\0");
    out.extend(bin);
    out
}
