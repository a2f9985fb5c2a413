//! `pdcmatch perturb` end to end on a procedural set: the written sets open as benchmark sets
//! with the source's split, output is byte-identical for a seed, identity truth gets a `.vts`,
//! and cut-away landmarks are written as `0`. Needs nothing from ../shared.

use std::path::Path;
use std::process::Command;

use pdcmatch::eval::dataset::{BenchmarkSet, Correspondence, NO_COUNTERPART, Split};
use pdcmatch::mesh::format::{ReadLimits, read_mesh_file};
use pdcmatch::mesh::write::write_off;
use pdcmatch::shapes::icosphere;

fn perturb(data: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_pdcmatch"))
        .arg("perturb")
        .arg("--data")
        .arg(data)
        .args(["--set", "blobs", "--out"])
        .arg(out)
        .args(extra)
        .output()
        .expect("running pdcmatch perturb")
}

/// Three stretched spheres: `blob1`, `blob2` in train.txt, `blob3` in test.txt; `blob1` and
/// `blob3` have every other vertex as landmarks, `blob2` has no .vts (identity truth).
fn source_set(dir: &Path) -> Vec<[f64; 3]> {
    let set = dir.join("blobs");
    std::fs::create_dir_all(set.join("off")).unwrap();
    std::fs::create_dir_all(set.join("corres")).unwrap();
    let mut ball = icosphere(3, 1.0);
    for p in &mut ball.positions {
        p[1] *= 2.0;
    }
    for name in ["blob1", "blob2", "blob3"] {
        std::fs::write(set.join(format!("off/{name}.off")), write_off(&ball)).unwrap();
    }
    let vts: String = (0..ball.n_vertices())
        .step_by(2)
        .map(|v| format!("{}\n", v + 1))
        .collect();
    std::fs::write(set.join("corres/blob1.vts"), &vts).unwrap();
    std::fs::write(set.join("corres/blob3.vts"), &vts).unwrap();
    std::fs::write(set.join("train.txt"), "blob2\nblob1\n").unwrap();
    std::fs::write(set.join("test.txt"), "blob3\n").unwrap();
    ball.positions
}

fn ok(out: &std::process::Output) -> String {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn perturb_writes_sets_that_eval_reads_with_the_source_split_and_truth() {
    let dir = std::env::temp_dir().join(format!("pdcmatch-perturb-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let positions = source_set(&dir);
    let out_a = dir.join("a");
    let stdout = ok(&perturb(
        &dir,
        &out_a,
        &["--kind", "holes,rigid", "--split", "all", "--seed", "5"],
    ));
    assert!(stdout.contains("holes/blob2:"), "{stdout}");

    for kind in ["holes", "rigid"] {
        let set = BenchmarkSet::open(&out_a.join(format!("blobs_{kind}")), None).unwrap();
        assert_eq!(set.split(Split::Train), ["blob2", "blob1"]);
        assert_eq!(set.split(Split::Test), ["blob3"]);
        for name in ["blob1", "blob2", "blob3"] {
            let entry = set.shape(name).unwrap();
            let (mesh, _) = read_mesh_file(&entry.mesh_path, &ReadLimits::default()).unwrap();
            let Correspondence::Landmarks(lm) = &entry.correspondence else {
                panic!("{kind}/{name}: every written shape has a .vts");
            };
            // Identity truth becomes one landmark per input vertex.
            let expected = if name == "blob2" {
                positions.len()
            } else {
                positions.len().div_ceil(2)
            };
            assert_eq!(lm.len(), expected, "{kind}/{name}");
            let missing = lm.iter().filter(|&&v| v == NO_COUNTERPART).count();
            if kind == "holes" {
                assert!(missing > 0, "{name}: holes cut landmarks away");
                // A kept landmark's vertex is where the input vertex was.
                let step = if name == "blob2" { 1 } else { 2 };
                for (k, &v) in lm.iter().enumerate() {
                    if v != NO_COUNTERPART {
                        assert_eq!(mesh.positions[v as usize], positions[k * step]);
                    }
                }
            } else {
                assert_eq!(missing, 0);
            }
        }
    }
    let text = std::fs::read_to_string(out_a.join("blobs_holes/corres/blob1.vts")).unwrap();
    assert!(text.lines().any(|l| l == "0"));

    // Same seed: byte-identical; another seed: different; rerunning replaces the old set.
    let out_b = dir.join("b");
    ok(&perturb(
        &dir,
        &out_b,
        &["--kind", "holes", "--split", "all", "--seed", "5"],
    ));
    ok(&perturb(
        &dir,
        &out_b,
        &["--kind", "holes", "--split", "all", "--seed", "5"],
    ));
    for f in [
        "off/blob1.off",
        "corres/blob1.vts",
        "off/blob2.off",
        "test.txt",
    ] {
        let a = std::fs::read(out_a.join("blobs_holes").join(f)).unwrap();
        let b = std::fs::read(out_b.join("blobs_holes").join(f)).unwrap();
        assert_eq!(a, b, "{f}");
    }
    let out_c = dir.join("c");
    ok(&perturb(
        &dir,
        &out_c,
        &["--kind", "holes", "--split", "all", "--seed", "6"],
    ));
    assert_ne!(
        std::fs::read(out_a.join("blobs_holes/off/blob1.off")).unwrap(),
        std::fs::read(out_c.join("blobs_holes/off/blob1.off")).unwrap()
    );

    // Default split (test) with a limit: only blob3, listed in test.txt.
    let out_d = dir.join("d");
    ok(&perturb(&dir, &out_d, &["--kind", "clean", "--limit", "1"]));
    let set = BenchmarkSet::open(&out_d.join("blobs_clean"), None).unwrap();
    assert_eq!(set.split(Split::All), ["blob3"]);
    assert_eq!(set.split(Split::Test), ["blob3"]);
    assert!(set.split(Split::Train).is_empty());

    // A directory perturb did not write is refused, with what to do.
    let foreign = dir.join("e").join("blobs_clean");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("notes.txt"), "mine").unwrap();
    let out = perturb(&dir, &dir.join("e"), &["--kind", "clean"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not written by pdcmatch perturb"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
