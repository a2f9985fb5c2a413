//! `pdcmatch remesh` end to end on a procedural set: the written set opens as a benchmark set,
//! every landmark stays on (or within one coarse edge of) its original point, and the coarse
//! side is coarser. Needs nothing from ../shared.

use std::path::Path;
use std::process::Command;

use pdcmatch::eval::dataset::{BenchmarkSet, Correspondence, Split};
use pdcmatch::mesh::format::{ReadLimits, read_mesh_file};
use pdcmatch::mesh::write::write_off;
use pdcmatch::shapes::icosphere;

fn remesh(data: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_pdcmatch"))
        .arg("remesh")
        .arg("--data")
        .arg(data)
        .args(["--set", "balls", "--shapes", "ball", "--out"])
        .arg(out)
        .args(extra)
        .output()
        .expect("running pdcmatch remesh")
}

#[test]
fn remesh_writes_an_anisotropic_set_whose_truth_follows_the_kept_vertices() {
    let dir = std::env::temp_dir().join(format!("pdcmatch-remesh-{}", std::process::id()));
    let set_dir = dir.join("balls");
    std::fs::create_dir_all(set_dir.join("off")).unwrap();
    std::fs::create_dir_all(set_dir.join("corres")).unwrap();
    let ball = icosphere(4, 1.0);
    std::fs::write(set_dir.join("off/ball.off"), write_off(&ball)).unwrap();
    // Landmarks: every third vertex, 1-based.
    let landmarks: Vec<u32> = (0..ball.n_vertices() as u32).step_by(3).collect();
    let vts: String = landmarks.iter().map(|v| format!("{}\n", v + 1)).collect();
    std::fs::write(set_dir.join("corres/ball.vts"), vts).unwrap();

    let out_dir = dir.join("balls_aniso");
    // Decimation only (no relaxation), so kept landmarks stay exactly where they were.
    let out = remesh(
        &dir,
        &out_dir,
        &["--dense", "1.0", "--coarse", "2.0", "--relax", "0"],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("ball: 2562 ->"), "{stdout}");

    let set = BenchmarkSet::open(&out_dir, None).unwrap();
    assert_eq!(set.split(Split::All), vec!["ball".to_string()]);
    let entry = set.shape("ball").unwrap();
    let (mesh, _) = read_mesh_file(&entry.mesh_path, &ReadLimits::default()).unwrap();
    let Correspondence::Landmarks(new_landmarks) = &entry.correspondence else {
        panic!("the remeshed set must carry landmarks");
    };
    assert_eq!(new_landmarks.len(), landmarks.len());
    let dist = |a: [f64; 3], b: [f64; 3]| {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    };
    // The input's median edge on a level-4 icosphere is about 0.08; the coarse side's edges
    // are at most a few of them, so no landmark may move further than 0.25.
    let mut exact = 0;
    for (&old, &new) in landmarks.iter().zip(new_landmarks) {
        let d = dist(ball.positions[old as usize], mesh.positions[new as usize]);
        assert!(d < 0.25, "landmark on vertex {old} moved {d}");
        if d == 0.0 {
            exact += 1;
        }
    }
    // The dense side (target 1.0 x the input's median edge after midpoint subdivision) keeps
    // most input vertices, so many landmarks land exactly.
    assert!(
        exact * 4 > landmarks.len(),
        "{exact} of {} exact",
        landmarks.len()
    );

    let edges_where = |keep: &dyn Fn(f64) -> bool| {
        let mut l: Vec<f64> = mesh
            .faces
            .iter()
            .flat_map(|f| [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])])
            .map(|(a, b)| (mesh.positions[a as usize], mesh.positions[b as usize]))
            .filter(|(a, b)| keep(0.5 * (a[0] + b[0])))
            .map(|(a, b)| dist(a, b))
            .collect();
        l.sort_unstable_by(f64::total_cmp);
        l[l.len() / 2]
    };
    // --split 0.6: the coarse side starts at x ~ 0.2 on the unit sphere.
    let dense = edges_where(&|x| x < -0.2);
    let coarse = edges_where(&|x| x > 0.6);
    assert!(coarse > 1.6 * dense, "dense {dense}, coarse {coarse}");

    // With relaxation (the default) vertices move along the surface but stay on it, and the
    // truth still lands within a coarse edge.
    let relaxed = remesh(&dir, &dir.join("relaxed"), &[]);
    assert!(
        relaxed.status.success(),
        "{}",
        String::from_utf8_lossy(&relaxed.stderr)
    );
    assert!(String::from_utf8_lossy(&relaxed.stdout).contains("Delaunay flips"));
    let set = BenchmarkSet::open(&dir.join("relaxed"), None).unwrap();
    let entry = set.shape("ball").unwrap();
    let (mesh, _) = read_mesh_file(&entry.mesh_path, &ReadLimits::default()).unwrap();
    for p in &mesh.positions {
        let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        assert!(
            (r - 1.0).abs() < 3e-3,
            "vertex left the surface: radius {r}"
        );
    }
    let Correspondence::Landmarks(relaxed_landmarks) = &entry.correspondence else {
        panic!("the remeshed set must carry landmarks");
    };
    for (&old, &new) in landmarks.iter().zip(relaxed_landmarks) {
        let d = dist(ball.positions[old as usize], mesh.positions[new as usize]);
        assert!(d < 0.25, "landmark on vertex {old} moved {d}");
    }

    // Random directions are seeded: the same seed writes the same mesh.
    let again = |seed: &str, to: &str| {
        let o = remesh(
            &dir,
            &dir.join(to),
            &["--direction", "random", "--seed", seed],
        );
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::read(dir.join(to).join("off/ball.off")).unwrap()
    };
    assert_eq!(again("7", "r1"), again("7", "r2"));
    assert_ne!(again("7", "r1"), again("8", "r3"));

    // Bad arguments are refused with a reason, not a panic.
    let bad = remesh(&dir, &dir.join("bad"), &["--direction", "w"]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--direction"));
    let huge = remesh(&dir, &dir.join("bad"), &["--subdivide", "9"]);
    assert_eq!(huge.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&huge.stderr).contains("over the limit"));
    let missing = Command::new(env!("CARGO_BIN_EXE_pdcmatch"))
        .args(["remesh", "--set", "balls", "--shapes", "nope", "--data"])
        .arg(&dir)
        .arg("--out")
        .arg(dir.join("bad"))
        .output()
        .unwrap();
    assert_eq!(missing.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&missing.stderr).contains("no shape nope"));
    let _ = std::fs::remove_dir_all(&dir);
}
