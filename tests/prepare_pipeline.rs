//! The whole per-shape preparation: invariances, awkward meshes, the `spectrum` CLI.

use pdcmatch::CancelFlag;
use pdcmatch::mesh::{MeshFormat, ReadInfo, TriMesh, write_mesh};
use pdcmatch::prepare::{PrepareParams, PreparedShape, prepare_bytes, prepare_mesh};
use pdcmatch::shapes;

fn params(k: usize) -> PrepareParams {
    let mut p = PrepareParams::default();
    p.eigen.k = k;
    p.k_descriptor = k.min(128);
    p
}

fn prepare(mesh: TriMesh, k: usize) -> PreparedShape {
    prepare_mesh(mesh, &ReadInfo::default(), &params(k), &CancelFlag::new()).unwrap()
}

/// A shape without symmetries (so no degenerate eigenspaces): a bent, squashed torus.
fn asymmetric_shape() -> TriMesh {
    let mut t = shapes::torus(48, 20, 1.0, 0.35);
    for p in &mut t.positions {
        p[0] *= 1.0 + 0.2 * p[1].max(0.0);
        p[2] += 0.1 * p[0] * p[0];
    }
    shapes::bend(&t, 0.4)
}

#[test]
fn preparation_is_invariant_to_rigid_motion_and_uniform_scale() {
    let mesh = asymmetric_shape();
    let base = prepare(mesh.clone(), 60);
    let moved = shapes::rigid(
        &shapes::scaled(&mesh, 37.5),
        [0.3, -1.0, 0.2],
        2.1,
        [10.0, -4.0, 7.0],
    );
    let other = prepare(moved, 60);
    // After normalization the two meshes differ by a rotation only (rounding aside).
    let area_ratio = other.report.total_area / base.report.total_area;
    assert!((area_ratio - 37.5f64.powi(2)).abs() < 1e-9 * area_ratio);
    for i in 1..60 {
        let rel = (other.basis.evals[i] - base.basis.evals[i]).abs() / base.basis.evals[i];
        assert!(rel < 1e-8, "eval {i}: rel {rel:e}");
    }
    let (n, t) = (base.wks.nrows(), base.wks.ncols());
    let mut num = 0.0;
    let mut den = 0.0;
    for c in 0..t {
        for r in 0..n {
            num += (other.wks[(r, c)] - base.wks[(r, c)]).powi(2);
            den += base.wks[(r, c)].powi(2);
        }
    }
    let rel = (num / den).sqrt();
    assert!(rel < 1e-7, "WKS rel Frobenius {rel:e}");
    // The transform maps normalized positions back to the caller's.
    let p = other.normalization.to_caller(other.mesh.positions[17]);
    let q = shapes::rigid(
        &shapes::scaled(&mesh, 37.5),
        [0.3, -1.0, 0.2],
        2.1,
        [10.0, -4.0, 7.0],
    )
    .positions[17];
    assert!(
        (0..3).all(|a| (p[a] - q[a]).abs() < 1e-9 * 40.0),
        "{p:?} vs {q:?}"
    );
}

#[test]
fn every_zoo_mesh_prepares_without_nan() {
    for (name, mesh) in shapes::zoo() {
        let k = 10.min(mesh.n_vertices() - 2);
        let shape = prepare(mesh, k);
        assert!(
            shape.basis.evals.iter().all(|e| e.is_finite()),
            "{name}: evals"
        );
        assert!(
            shape
                .wks
                .col_iter()
                .all(|c| c.iter().all(|v| v.is_finite())),
            "{name}: WKS"
        );
        assert!(shape.mass.iter().all(|&m| m > 0.0), "{name}: mass");
        let g = shape.gradients.as_ref().unwrap();
        assert!(
            g.grad_x
                .val()
                .iter()
                .chain(g.grad_y.val())
                .all(|v| v.is_finite()),
            "{name}: grad"
        );
        let total: f64 = shape.mass.iter().sum();
        assert!(
            (total - 1.0).abs() < 1e-6,
            "{name}: normalized area {total}"
        );
    }
}

#[test]
fn prepare_bytes_reads_every_format_and_reports_stage_timings() {
    let mesh = asymmetric_shape();
    for format in [
        MeshFormat::Off,
        MeshFormat::Obj,
        MeshFormat::Ply,
        MeshFormat::Glb,
    ] {
        let bytes = write_mesh(&mesh, format);
        let shape = prepare_bytes(&bytes, None, &params(20), &CancelFlag::new()).unwrap();
        assert_eq!(shape.n_vertices(), mesh.n_vertices(), "{format:?}");
        for stage in [
            "read",
            "validate",
            "normalize",
            "operators",
            "eigenbasis",
            "gradients",
            "wks",
        ] {
            assert!(
                shape.timings.get(stage).is_some(),
                "{format:?}: no timing for {stage}"
            );
        }
    }
}

#[test]
fn bad_input_is_a_typed_error_not_a_panic() {
    let err = prepare_bytes(
        b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n",
        Some("x.off"),
        &params(2),
        &CancelFlag::new(),
    )
    .unwrap_err();
    assert!(
        matches!(err, pdcmatch::prepare::PrepareError::Mesh(_)),
        "{err:?}"
    );
    let tiny = shapes::icosphere(0, 1.0);
    let err = prepare(tiny.clone(), 5); // fine
    assert_eq!(err.basis.k(), 5);
    let res = prepare_mesh(tiny, &ReadInfo::default(), &params(50), &CancelFlag::new());
    assert!(
        matches!(res, Err(pdcmatch::prepare::PrepareError::Spectral(_))),
        "{res:?}"
    );
}

#[test]
fn spectrum_cli_prints_the_documented_json() {
    let dir = std::env::temp_dir().join(format!("pdcmatch-spectrum-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("shape.off");
    std::fs::write(&path, write_mesh(&asymmetric_shape(), MeshFormat::Off)).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_pdcmatch"))
        .args(["spectrum", path.to_str().unwrap(), "--k", "30", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["n_vertices"], 960);
    assert_eq!(v["n_faces"], 1920);
    assert_eq!(v["evals"].as_array().unwrap().len(), 30);
    assert!(v["max_residual"].as_f64().unwrap() < 1e-6);
    for stage in ["read", "eigenbasis", "wks", "total"] {
        assert!(
            v["timings_ms"][stage].as_f64().is_some(),
            "timings_ms.{stage}"
        );
    }
    assert_eq!(v["report"]["connected_components"], 1);
    // A missing file is a clean error with a non-zero exit code.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_pdcmatch"))
        .args(["spectrum", dir.join("missing.off").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.off"));
    std::fs::remove_dir_all(&dir).ok();
}
