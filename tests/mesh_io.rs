//! Round trips through every writer and reader, and hand-written inputs for each reader feature.
use pdcmatch::TriMesh;
use pdcmatch::mesh::write::{
    write_glb, write_gltf, write_obj, write_off, write_ply, write_stl_ascii, write_stl_binary,
};
use pdcmatch::mesh::{MeshError, MeshFormat, PlyEncoding, ReadInfo, ReadLimits, read_mesh};

fn read(bytes: &[u8], hint: Option<&str>) -> (TriMesh, ReadInfo) {
    match read_mesh(bytes, hint, &ReadLimits::default()) {
        Ok(r) => r,
        Err(e) => panic!("read failed: {e}\n{}", String::from_utf8_lossy(bytes)),
    }
}

/// Four faces on five vertices; vertex 2 is unreferenced. Coordinates need all 17 digits.
fn small() -> TriMesh {
    TriMesh::new(
        vec![
            [0.1, 0.2, 0.30000000000000004],
            [1.0 / 3.0, -2.5e-7, 1.0],
            [9.0, 9.0, 9.0],
            [-1.25, 123456.789, 0.0],
            [std::f64::consts::PI, 1e-300, -0.0],
        ],
        vec![[0, 1, 3], [1, 4, 3], [0, 3, 4], [0, 4, 1]],
    )
}

/// A 32 x 32 grid on a wavy surface: 1024 vertices, 1922 triangles.
fn grid() -> TriMesh {
    let n = 32u32;
    let mut positions = Vec::new();
    for j in 0..n {
        for i in 0..n {
            let (x, y) = (f64::from(i) / 7.0, f64::from(j) / 11.0);
            positions.push([x, y, (x * 1.3).sin() * (y * 0.7).cos() / 3.0]);
        }
    }
    let mut faces = Vec::new();
    for j in 0..n - 1 {
        for i in 0..n - 1 {
            let v = j * n + i;
            faces.push([v, v + 1, v + n]);
            faces.push([v + 1, v + n + 1, v + n]);
        }
    }
    TriMesh::new(positions, faces)
}

fn f32_rounded(m: &TriMesh) -> TriMesh {
    TriMesh::new(
        m.positions
            .iter()
            .map(|p| p.map(|x| f64::from(x as f32)))
            .collect(),
        m.faces.clone(),
    )
}

/// Exact (bitwise-equal positions, same faces) round trips: OFF, OBJ, PLY in all encodings.
#[test]
fn lossless_round_trips() {
    for mesh in [small(), grid()] {
        let cases: Vec<(&str, Vec<u8>, MeshFormat)> = vec![
            ("off", write_off(&mesh), MeshFormat::Off),
            ("obj", write_obj(&mesh), MeshFormat::Obj),
            (
                "ply ascii",
                write_ply(&mesh, PlyEncoding::Ascii, None).expect("ply"),
                MeshFormat::Ply,
            ),
            (
                "ply le",
                write_ply(&mesh, PlyEncoding::BinaryLe, None).expect("ply"),
                MeshFormat::Ply,
            ),
            (
                "ply be",
                write_ply(&mesh, PlyEncoding::BinaryBe, None).expect("ply"),
                MeshFormat::Ply,
            ),
        ];
        for (name, bytes, format) in cases {
            // No hint: detection by content alone.
            let (back, info) = read(&bytes, None);
            assert_eq!(info.format, Some(format), "{name}");
            assert_eq!(back.n_vertices(), mesh.n_vertices(), "{name}");
            for (i, (a, b)) in mesh.positions.iter().zip(&back.positions).enumerate() {
                let bits = |p: &[f64; 3]| p.map(f64::to_bits);
                assert_eq!(bits(a), bits(b), "{name}: vertex {i}");
            }
            assert_eq!(back.faces, mesh.faces, "{name}");
        }
    }
}

#[test]
fn ply_colours_are_written_and_skipped_on_read() {
    let mesh = small();
    let colors: Vec<[u8; 3]> = (0..5).map(|i| [i * 50, 255 - i, 7]).collect();
    for enc in [
        PlyEncoding::Ascii,
        PlyEncoding::BinaryLe,
        PlyEncoding::BinaryBe,
    ] {
        let bytes = write_ply(&mesh, enc, Some(&colors)).expect("ply");
        assert!(bytes.windows(18).any(|w| w == b"property uchar red"));
        let (back, _) = read(&bytes, None);
        assert_eq!(back, mesh, "{enc:?}");
    }
    let short = write_ply(&mesh, PlyEncoding::Ascii, Some(&colors[..2]));
    assert!(matches!(short, Err(MeshError::CountMismatch { .. })));
}

/// glTF/GLB store f32: positions come back as the f32 rounding of the input, same order.
#[test]
fn gltf_round_trips() {
    for mesh in [small(), grid()] {
        let expect = f32_rounded(&mesh);
        for (bytes, format) in [
            (write_gltf(&mesh), MeshFormat::Gltf),
            (write_glb(&mesh), MeshFormat::Glb),
        ] {
            let (back, info) = read(&bytes, None);
            assert_eq!(info.format, Some(format));
            assert_eq!(back, expect, "{format:?}");
        }
    }
}

/// STL is a soup: the unreferenced vertex is lost and order becomes first-seen, but each face's
/// corners keep their positions (f32 for binary, exact for ASCII) and shared corners merge.
#[test]
fn stl_round_trips() {
    for mesh in [small(), grid()] {
        let referenced: std::collections::BTreeSet<u32> =
            mesh.faces.iter().flatten().copied().collect();
        for (binary, bytes) in [
            (true, write_stl_binary(&mesh)),
            (false, write_stl_ascii(&mesh)),
        ] {
            let (back, info) = read(&bytes, None);
            assert_eq!(info.format, Some(MeshFormat::Stl));
            assert_eq!(back.n_vertices(), referenced.len(), "binary={binary}");
            assert_eq!(info.vertices_merged, 3 * mesh.n_faces() - referenced.len());
            assert_eq!(back.n_faces(), mesh.n_faces());
            let expect = if binary {
                f32_rounded(&mesh)
            } else {
                mesh.clone()
            };
            for (fa, fb) in expect.faces.iter().zip(&back.faces) {
                for k in 0..3 {
                    let pa = expect.positions[fa[k] as usize];
                    let pb = back.positions[fb[k] as usize];
                    assert_eq!(pa.map(f64::to_bits), pb.map(f64::to_bits));
                }
            }
        }
    }
}

#[test]
fn off_features() {
    let src = "# leading comment\n\nOFF 5 2 0 # counts on the keyword line\n\
               0 0 0\n1 0 0 # comment after a vertex\n\n1 1 0\n0 1 0\n5 5 5\n\
               4 0 1 2 3\n3 0 2 1 255 0 0\n";
    let (m, info) = read(src.as_bytes(), None);
    assert_eq!(info.format, Some(MeshFormat::Off));
    assert_eq!(m.n_vertices(), 5);
    assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3], [0, 2, 1]]);
    assert_eq!(info.polygons_triangulated, 1);

    let coff = "COFF\n3 1 3\n0 0 0 255 0 0 255\n1 0 0 0 255 0 255\n0 1 0 0 0 255 255\n3 0 1 2\n";
    let (m, _) = read(coff.as_bytes(), None);
    assert_eq!(m.positions[1], [1.0, 0.0, 0.0]);
    assert_eq!(m.faces, vec![[0, 1, 2]]);

    let noff = "NOFF\n3 1\n0 0 0 0 0 1\n1 0 0 0 0 1\n0 1 0 0 0 1\n3 2 1 0\n";
    let (m, _) = read(noff.as_bytes(), Some("x.off"));
    assert_eq!(m.positions[2], [0.0, 1.0, 0.0]);
    assert_eq!(m.faces, vec![[2, 1, 0]]);
}

#[test]
fn obj_features() {
    let src = "mtllib a.mtl\no thing\nv 0 0 0\nv 1 0 0 1.0\nv 1 1 0 0.5 0.5 0.5\nv 0 1 0\n\
               v 7 7 7\nvt 0 0\nvn 0 0 1\ng grp\nusemtl m\ns 1\n\
               f 1/1/1 2/1/1 3/1/1\nf -4//1 -2//1 -1//1\nf 1/1 3/1 4/1 2/1\nl 1 2\np 3\n";
    let (m, info) = read(src.as_bytes(), None);
    assert_eq!(info.format, Some(MeshFormat::Obj));
    // Vertex order = v lines; the unreferenced 7 7 7 is kept at index 4.
    assert_eq!(m.n_vertices(), 5);
    assert_eq!(m.positions[4], [7.0, 7.0, 7.0]);
    assert_eq!(m.positions[2], [1.0, 1.0, 0.0]);
    assert_eq!(m.faces, vec![[0, 1, 2], [1, 3, 4], [0, 2, 3], [0, 3, 1]]);
    assert_eq!(info.polygons_triangulated, 1);
}

fn ply_binary(be: bool) -> Vec<u8> {
    let enc = if be {
        "binary_big_endian"
    } else {
        "binary_little_endian"
    };
    let header = format!(
        "ply\nformat {enc} 1.0\ncomment extra properties everywhere\n\
         element vertex 4\nproperty uchar red\nproperty double z\nproperty float nx\n\
         property list uchar float junk\nproperty double x\nproperty short y\n\
         element edge 1\nproperty int vertex1\nproperty int vertex2\n\
         element face 2\nproperty int flags\nproperty list ushort uint vertex_index\n\
         property list uchar float texcoord\nend_header\n"
    );
    let mut out = header.into_bytes();
    let put = |b: &mut Vec<u8>, le: &[u8], bev: &[u8]| b.extend(if be { bev } else { le });
    macro_rules! val {
        ($b:expr, $x:expr) => {
            put($b, &$x.to_le_bytes(), &$x.to_be_bytes())
        };
    }
    let verts = [
        (0.0f64, 0i16, 0.5f64),
        (1.0, 0, 0.25),
        (1.0, 1, 0.0),
        (0.0, 1, -1.0),
    ];
    for (x, y, z) in verts {
        out.push(9); // red
        val!(&mut out, z);
        val!(&mut out, 0.5f32); // nx
        out.push(2); // junk list of 2 floats
        val!(&mut out, 1.0f32);
        val!(&mut out, 2.0f32);
        val!(&mut out, x);
        val!(&mut out, y);
    }
    val!(&mut out, 0i32);
    val!(&mut out, 1i32);
    // Face 0: quad; face 1: triangle.
    for idx in [&[0u32, 1, 2, 3][..], &[3, 2, 1]] {
        val!(&mut out, -1i32);
        val!(&mut out, idx.len() as u16);
        for &i in idx {
            val!(&mut out, i);
        }
        out.push(1);
        val!(&mut out, 0.5f32);
    }
    out
}

#[test]
fn ply_features() {
    for be in [false, true] {
        let (m, info) = read(&ply_binary(be), None);
        assert_eq!(info.format, Some(MeshFormat::Ply));
        assert_eq!(
            m.positions,
            vec![
                [0.0, 0.0, 0.5],
                [1.0, 0.0, 0.25],
                [1.0, 1.0, 0.0],
                [0.0, 1.0, -1.0]
            ],
            "be={be}"
        );
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3], [3, 2, 1]]);
        assert_eq!(info.polygons_triangulated, 1);
    }
    let ascii = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float y\nproperty float x\n\
                 property int z\nproperty list uchar int extra\nelement face 1\n\
                 property list uchar int vertex_indices\nend_header\n\
                 0 1 2 0\n1 0 2 2 7 7\n0 0 3 1 5\n3 0 1 2\n";
    let (m, _) = read(ascii.as_bytes(), None);
    assert_eq!(
        m.positions,
        vec![[1.0, 0.0, 2.0], [0.0, 1.0, 2.0], [0.0, 0.0, 3.0]]
    );
    assert_eq!(m.faces, vec![[0, 1, 2]]);
}

fn stl_record(out: &mut Vec<u8>, tri: [[f32; 3]; 3]) {
    for x in [0.0f32, 0.0, 1.0] {
        out.extend(x.to_le_bytes());
    }
    for p in tri {
        for x in p {
            out.extend(x.to_le_bytes());
        }
    }
    out.extend([0, 0]);
}

#[test]
fn stl_binary_with_solid_header() {
    // The classic trap: a binary STL whose header starts with "solid".
    let mut bytes = b"solid exported by a CAD tool".to_vec();
    bytes.resize(80, b' ');
    bytes.extend(2u32.to_le_bytes());
    stl_record(
        &mut bytes,
        [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
    );
    stl_record(
        &mut bytes,
        [[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]],
    );
    let (m, info) = read(&bytes, None);
    assert_eq!(info.format, Some(MeshFormat::Stl));
    assert_eq!(m.n_vertices(), 4);
    assert_eq!(info.vertices_merged, 2);
    assert_eq!(m.faces, vec![[0, 1, 2], [1, 3, 2]]);
    assert_eq!(m.positions[3], [1.0, 1.0, 0.0]);
}

#[test]
fn stl_ascii() {
    let src = "solid part\n facet normal 0 0 1\n  outer loop\n   vertex 0 0 0\n   vertex 1 0 0\n\
               vertex 0 1 0\n  endloop\n endfacet\n facet normal 0 0 1\n  outer loop\n\
               vertex 1 0 0\n   vertex 1 1 0\n   vertex 0 1 0\n  endloop\n endfacet\nendsolid part\n";
    let (m, info) = read(src.as_bytes(), None);
    assert_eq!(info.format, Some(MeshFormat::Stl));
    assert_eq!(m.n_vertices(), 4);
    assert_eq!(info.vertices_merged, 2);
    assert_eq!(m.faces, vec![[0, 1, 2], [1, 3, 2]]);
}

fn b64(bytes: &[u8]) -> String {
    use base64::Engine as _;
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// Two primitives (indexed triangles and a non-indexed strip) on a node hierarchy with TRS and
/// matrix transforms; buffer as a data URI.
fn transformed_gltf() -> String {
    let mut buf = Vec::new();
    for x in [
        0.0f32, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0,
    ] {
        buf.extend(x.to_le_bytes());
    }
    for i in [0u16, 1, 2, 0] {
        buf.extend(i.to_le_bytes());
    }
    let uri = format!("data:application/octet-stream;base64,{}", b64(&buf));
    // Root: translate (10, 0, 0) and scale 2; child: rotate 90 deg about z; a second root with
    // a column-major matrix translating by (0, 0, 5).
    let s = std::f64::consts::FRAC_1_SQRT_2;
    format!(
        r#"{{"asset":{{"version":"2.0"}},"scene":0,"scenes":[{{"nodes":[0,2]}}],
        "nodes":[{{"translation":[10,0,0],"scale":[2,2,2],"children":[1],"mesh":0}},
                 {{"rotation":[0,0,{s},{s}],"mesh":1}},
                 {{"matrix":[1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,5,1],"mesh":1}},
                 {{"mesh":0}}],
        "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}},"indices":1}}]}},
                  {{"primitives":[{{"attributes":{{"POSITION":0}},"mode":5}}]}}],
        "buffers":[{{"byteLength":{len},"uri":"{uri}"}}],
        "bufferViews":[{{"buffer":0,"byteOffset":0,"byteLength":48}},
                       {{"buffer":0,"byteOffset":48,"byteLength":6}}],
        "accessors":[{{"bufferView":0,"componentType":5126,"count":4,"type":"VEC3",
                       "min":[0,0,0],"max":[1,1,0]}},
                     {{"bufferView":1,"componentType":5123,"count":3,"type":"SCALAR"}}]}}"#,
        len = buf.len()
    )
}

#[test]
fn gltf_node_transforms_and_data_uri() {
    let (m, info) = read(transformed_gltf().as_bytes(), None);
    assert_eq!(info.format, Some(MeshFormat::Gltf));
    // Node 0 (4 vertices), node 1 (child, 4), node 2 (4); node 3 is not in the scene.
    assert_eq!(m.n_vertices(), 12);
    let close = |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6);
    // Node 0: p * 2 + (10, 0, 0).
    assert!(
        close(m.positions[1], [12.0, 0.0, 0.0]),
        "{:?}",
        m.positions[1]
    );
    // Node 1: parent * rot90z: (1,0,0) -> (0,1,0) -> (10, 2, 0).
    assert!(
        close(m.positions[5], [10.0, 2.0, 0.0]),
        "{:?}",
        m.positions[5]
    );
    // Node 2: matrix translation z + 5.
    assert!(
        close(m.positions[11], [1.0, 1.0, 5.0]),
        "{:?}",
        m.positions[11]
    );
    // Indexed triangle, then two strip triangles per strip primitive (offset by 4 and 8).
    assert_eq!(
        m.faces,
        vec![[0, 1, 2], [4, 5, 6], [5, 7, 6], [8, 9, 10], [9, 11, 10]]
    );
}

#[test]
fn gltf_external_uri_refused() {
    let doc = transformed_gltf();
    let start = doc.find("data:").expect("uri");
    let end = start + doc[start..].find('"').expect("end");
    let external = format!("{}{}{}", &doc[..start], "mesh.bin", &doc[end..]);
    let got = read_mesh(external.as_bytes(), None, &ReadLimits::default());
    assert!(
        matches!(&got, Err(MeshError::ExternalUri { uri }) if uri == "mesh.bin"),
        "{got:?}"
    );
}

#[test]
fn limits_are_enforced() {
    let limits = ReadLimits {
        max_vertices: 100,
        max_faces: 100,
        ..ReadLimits::default()
    };
    let mesh = grid();
    for bytes in [
        write_off(&mesh),
        write_obj(&mesh),
        write_ply(&mesh, PlyEncoding::BinaryLe, None).expect("ply"),
        write_stl_binary(&mesh),
        write_stl_ascii(&mesh),
        write_glb(&mesh),
    ] {
        let got = read_mesh(&bytes, None, &limits);
        assert!(
            matches!(got, Err(MeshError::LimitExceeded { .. })),
            "{got:?}"
        );
    }
}

#[test]
fn detection_uses_hint_only_as_fallback() {
    // Content wins over a misleading name.
    let (_, info) = read(&write_off(&small()), Some("mesh.obj"));
    assert_eq!(info.format, Some(MeshFormat::Off));
    // Unrecognised content with a known extension goes to that reader for a precise error.
    let got = read_mesh(b"\x01\x02\x03", Some("x.stl"), &ReadLimits::default());
    assert!(
        matches!(got, Err(MeshError::Truncated { format: "STL", .. })),
        "{got:?}"
    );
    let got = read_mesh(b"\x01\x02\x03", None, &ReadLimits::default());
    assert!(
        matches!(got, Err(MeshError::UnsupportedFormat(_))),
        "{got:?}"
    );
}

/// The hand-made fuzz seeds (`fuzz/seeds/`, copied into a run's corpus) are valid meshes, so the
/// fuzzer starts from real structure. `fuzz/corpus/` holds what the fuzzer found (mostly invalid).
#[test]
fn fuzz_seeds_parse_and_validate() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/read_mesh");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).expect("seed dir") {
        let path = entry.expect("entry").path();
        let bytes = std::fs::read(&path).expect("read");
        let (mesh, info) = read(&bytes, None);
        pdcmatch::mesh::validate(mesh, &info).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        n += 1;
    }
    assert!(n >= 10, "only {n} seeds");
}
