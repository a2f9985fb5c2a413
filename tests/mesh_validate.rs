//! Validation report, normalization, and every benchmark mesh (data-backed).
mod common;

use pdcmatch::TriMesh;
use pdcmatch::mesh::{
    MeshError, MeshFormat, MeshReport, Normalization, ReadInfo, ReadLimits, normalize,
    read_mesh_file, try_normalize, validate,
};

fn check(mesh: TriMesh) -> (TriMesh, MeshReport) {
    validate(mesh, &ReadInfo::default()).unwrap_or_else(|e| panic!("validate: {e}"))
}

/// Closed tetrahedron.
fn tetra() -> TriMesh {
    TriMesh::new(
        vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
        ],
        vec![[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]],
    )
}

#[test]
fn closed_manifold() {
    let (m, r) = check(tetra());
    assert_eq!(m, tetra());
    assert!(r.is_closed_manifold);
    assert_eq!((r.boundary_edges, r.boundary_loops), (0, 0));
    assert_eq!((r.non_manifold_edges, r.non_manifold_vertices), (0, 0));
    assert_eq!(r.pinch_sites, 0);
    assert_eq!(r.connected_components, 1);
    assert_eq!(r.unreferenced_vertices, 0);
    let expect = 1.5 + 3f64.sqrt() / 2.0;
    assert!((r.total_area - expect).abs() < 1e-15);
    assert_eq!((r.bbox_min, r.bbox_max), ([0.0; 3], [1.0; 3]));
}

#[test]
fn degenerate_faces_dropped_slivers_kept() {
    let mesh = TriMesh::new(
        vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.5, 1e-6, 0.0], // sliver apex: area 5e-7, far above 1e-15 * diag^2
            [2.0, 0.0, 0.0],  // collinear with 0 and 1
            [0.0, 1.0, 0.0],
        ],
        vec![[0, 1, 2], [0, 1, 3], [0, 0, 4], [1, 4, 4], [0, 1, 4]],
    );
    let (m, r) = check(mesh.clone());
    assert_eq!(r.degenerate_faces_dropped, 3);
    assert_eq!(m.faces, vec![[0, 1, 2], [0, 1, 4]]);
    // Vertices are never removed, even the now-unreferenced 3.
    assert_eq!(m.positions, mesh.positions);
    assert_eq!(r.unreferenced_vertices, 1);
    assert_eq!(r.unreferenced_examples, vec![3]);
}

#[test]
fn isolated_vertex_boundary_and_components() {
    // Two separate triangles and an isolated vertex.
    let mesh = TriMesh::new(
        vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [5.0, 5.0, 5.0],
            [3.0, 0.0, 0.0],
            [4.0, 0.0, 0.0],
            [3.0, 1.0, 0.0],
        ],
        vec![[0, 1, 2], [4, 5, 6]],
    );
    let (_, r) = check(mesh);
    assert_eq!(r.connected_components, 2);
    assert_eq!(r.unreferenced_vertices, 1);
    assert_eq!(r.unreferenced_examples, vec![3]);
    assert_eq!(r.boundary_edges, 6);
    assert_eq!(r.boundary_loops, 2);
    assert!(!r.is_closed_manifold);
}

#[test]
fn non_manifold_edge_and_vertex() {
    // Three triangles on edge (0, 1).
    let fin = TriMesh::new(
        vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, -1.0, 0.0],
            [0.0, 0.0, 1.0],
        ],
        vec![[0, 1, 2], [1, 0, 3], [0, 1, 4]],
    );
    let (_, r) = check(fin);
    assert_eq!(r.non_manifold_edges, 1);
    assert_eq!(r.pinch_sites, 1);
    assert_eq!(r.boundary_edges, 6);
    assert!(!r.is_closed_manifold);
    // Bow-tie: two triangles sharing only vertex 0.
    let bowtie = TriMesh::new(
        vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [-1.0, 0.0, 0.0],
            [-1.0, -1.0, 0.0],
        ],
        vec![[0, 1, 2], [0, 3, 4]],
    );
    let (_, r) = check(bowtie);
    assert_eq!(r.non_manifold_vertices, 1);
    assert_eq!(r.non_manifold_edges, 0);
    assert_eq!(r.pinch_sites, 1);
    assert_eq!(r.connected_components, 1);
    assert_eq!(r.boundary_loops, 1);
}

#[test]
fn duplicate_faces_counted() {
    let mut m = tetra();
    m.faces.push([2, 1, 0]);
    let (_, r) = check(m);
    assert_eq!(r.duplicate_faces, 1);
    assert_eq!(r.non_manifold_edges, 3);
    assert_eq!(r.pinch_sites, 1, "one face's three edges are one site");
}

#[test]
fn pinch_sites_count_places_not_edges() {
    // A fin on a strip: a vertical sheet standing on the middle line of a flat 2 x m grid, so
    // each of the line's m edges has three faces. Subdividing the strip adds edges, not sites.
    let fin = |m: usize| {
        let mut positions = Vec::new();
        for i in 0..=m {
            let x = i as f64 / m as f64;
            // rows y = -1, 0, 1 of the floor, then the fin's top row at z = 1
            positions.extend([[x, -1.0, 0.0], [x, 0.0, 0.0], [x, 1.0, 0.0], [x, 0.0, 1.0]]);
        }
        let at = |i: usize, r: usize| (4 * i + r) as u32;
        let mut faces = Vec::new();
        for i in 0..m {
            for (r0, r1) in [(0, 1), (1, 2), (1, 3)] {
                let (a, b, c, d) = (at(i, r0), at(i + 1, r0), at(i + 1, r1), at(i, r1));
                faces.extend([[a, b, c], [a, c, d]]);
            }
        }
        TriMesh::new(positions, faces)
    };
    for m in [1, 4, 16] {
        let (_, r) = check(fin(m));
        assert_eq!(r.non_manifold_edges, m, "m = {m}");
        assert_eq!(r.pinch_sites, 1, "m = {m}");
    }
    // Two fins apart (a second copy shifted along x) are two sites.
    let one = fin(4);
    let n = one.n_vertices() as u32;
    let mut positions = one.positions.clone();
    positions.extend(one.positions.iter().map(|p| [p[0] + 3.0, p[1], p[2]]));
    let mut faces = one.faces.clone();
    faces.extend(one.faces.iter().map(|f| f.map(|v| v + n)));
    let (_, r) = check(TriMesh::new(positions, faces));
    assert_eq!((r.non_manifold_edges, r.pinch_sites), (8, 2));
}

#[test]
fn hard_errors() {
    let info = ReadInfo::default();
    assert!(matches!(
        validate(TriMesh::default(), &info),
        Err(MeshError::Empty)
    ));
    let mut m = tetra();
    m.positions[2][1] = f64::INFINITY;
    assert!(matches!(
        validate(m, &info),
        Err(MeshError::NonFinite { vertex: 2 })
    ));
    let mut m = tetra();
    m.faces[3] = [0, 3, 9];
    assert!(matches!(
        validate(m, &info),
        Err(MeshError::IndexOutOfRange {
            face: 3,
            index: 9,
            n_vertices: 4
        })
    ));
    let m = TriMesh::new(tetra().positions, vec![[0, 0, 1]]);
    assert!(matches!(
        validate(m, &info),
        Err(MeshError::NoFaces {
            dropped_degenerate: 1
        })
    ));
}

#[test]
fn report_serializes_lowercase_format() {
    let info = ReadInfo {
        format: Some(MeshFormat::Glb),
        ..ReadInfo::default()
    };
    let (_, r) = validate(tetra(), &info).expect("valid");
    let json = serde_json::to_value(&r).expect("json");
    assert_eq!(json["format"], "glb");
    assert_eq!(json["is_closed_manifold"], true);
}

fn area(m: &TriMesh) -> f64 {
    let (_, r) = check(m.clone());
    r.total_area
}

#[test]
fn normalization() {
    let mut m = tetra();
    for p in &mut m.positions {
        *p = [p[0] * 3.0 + 100.0, p[1] * 0.5 - 7.0, p[2] * 2.0 + 1e3];
    }
    m.positions.push([50.0, 50.0, 50.0]); // unreferenced: still part of the mean
    let (n, norm) = normalize(&m);
    let mean: Vec<f64> = (0..3)
        .map(|k| n.positions.iter().map(|p| p[k]).sum::<f64>() / n.n_vertices() as f64)
        .collect();
    assert!(mean.iter().all(|c| c.abs() < 1e-12), "{mean:?}");
    // Lumped mass sums to 1: area * (1 + 1e-8) == 1.
    let a = area(&n);
    assert!((a * (1.0 + 1e-8) - 1.0).abs() < 1e-12, "{a}");
    assert_eq!(n.faces, m.faces);
    for p in &m.positions {
        let back = norm.to_caller(norm.from_caller(*p));
        for k in 0..3 {
            assert!(
                (back[k] - p[k]).abs() <= 1e-12 * p[k].abs().max(1.0),
                "{back:?} {p:?}"
            );
        }
    }
    // Zero area: typed error, or identity scale with `normalize`.
    let flat = TriMesh::new(vec![[1.0, 1.0, 1.0]; 3], vec![[0, 1, 2]]);
    assert!(matches!(
        try_normalize(&flat),
        Err(MeshError::ZeroArea { .. })
    ));
    let (_, norm) = normalize(&flat);
    assert_eq!(
        norm,
        Normalization {
            centre: [1.0; 3],
            scale: 1.0
        }
    );
}

/// The reference (open3d reads at f32 precision, then normalizes in f64) reports the scale of
/// tr_reg_080 as 0.8181892965198352 and stores `float32(normalized)` as the fixture verts.
#[test]
fn normalization_matches_reference_fixture() {
    let Some(shared) = common::shared_dir("normalization_matches_reference_fixture") else {
        return;
    };
    let path = shared.join("data/FAUST_r/off/tr_reg_080.off");
    let (raw, info) = read_mesh_file(&path, &ReadLimits::default()).expect("read");
    let (raw, _) = validate(raw, &info).expect("valid");
    let as_f32 = TriMesh::new(
        raw.positions
            .iter()
            .map(|p| p.map(|x| f64::from(x as f32)))
            .collect(),
        raw.faces.clone(),
    );
    let (n, norm) = normalize(&as_f32);
    assert!(
        (norm.scale - 0.8181892965198352).abs() < 1e-12,
        "scale {}",
        norm.scale
    );
    let fixture = common::fixture_mesh(&shared, "tr_reg_080");
    assert_eq!(fixture.faces, n.faces);
    let worst = fixture
        .positions
        .iter()
        .zip(&n.positions)
        .flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs()))
        .fold(0.0, f64::max);
    // f32 rounding of values of magnitude < 2.
    assert!(worst < 2e-7, "max |fixture - ours| = {worst}");
}

/// Every benchmark mesh parses and validates with the header's vertex count.
#[test]
fn every_benchmark_mesh() {
    let Some(shared) = common::shared_dir("every_benchmark_mesh") else {
        return;
    };
    let mut n = 0;
    let mut sets = std::fs::read_dir(shared.join("data"))
        .expect("data dir")
        .filter_map(|e| e.ok().map(|e| e.path().join("off")))
        .filter(|p| p.is_dir())
        .collect::<Vec<_>>();
    sets.sort();
    for dir in sets {
        for entry in std::fs::read_dir(&dir).expect("off dir") {
            let path = entry.expect("entry").path();
            if path.extension().and_then(|e| e.to_str()) != Some("off") {
                continue;
            }
            let text = std::fs::read_to_string(&path).expect("read");
            let header: Vec<usize> = text
                .lines()
                .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
                .nth(1)
                .expect("counts line")
                .split_whitespace()
                .map(|t| t.parse().expect("count"))
                .collect();
            let (mesh, info) = read_mesh_file(&path, &ReadLimits::default())
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert_eq!(info.format, Some(MeshFormat::Off));
            assert_eq!(mesh.n_vertices(), header[0], "{}", path.display());
            assert_eq!(mesh.n_faces(), header[1], "{}", path.display());
            let (_, report) =
                validate(mesh, &info).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert_eq!(report.n_vertices, header[0]);
            assert!(report.total_area > 0.0);
            n += 1;
        }
    }
    assert!(n >= 260, "only {n} benchmark meshes found");
}
