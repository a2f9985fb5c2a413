//! `pdcmatch eval --protocol reference`: the reference's per-set test configuration (12
//! test-time adaptation steps per pair on FAUST_a and SCAPE_a), recorded in the report;
//! settings it cannot reproduce and unknown sets are refused before the set is read. Runs the embedded model on a synthetic two-shape
//! set; needs nothing from ../shared.

use std::path::Path;
use std::process::{Command, Output};

use pdcmatch::mesh::TriMesh;
use pdcmatch::mesh::write::write_off;
use pdcmatch::shapes::torus;

/// A torus with a bump that breaks its symmetries (a symmetric shape's repeated eigenvalues
/// make the adaptation's regularized fmaps ill-conditioned), bent by `bend`.
fn bumped_torus(bend: f64) -> TriMesh {
    let mut t = torus(30, 14, 1.0, 0.35);
    for p in &mut t.positions {
        let (x, y) = (p[0], p[1]);
        let bump = 0.25 * (-((x - 0.9).powi(2) + (y - 0.4).powi(2)) / 0.08).exp();
        p[2] += bend * x * x + bump + 0.05 * x * y;
    }
    t
}

/// `root/<set>/off/{s0,s1}.off` (same vertex order: identity truth, no `.vts`) under every name
/// in `sets`.
fn layout(root: &Path, sets: &[&str]) {
    let (s0, s1) = (bumped_torus(0.0), bumped_torus(0.3));
    for set in sets {
        let off = root.join(set).join("off");
        std::fs::create_dir_all(&off).expect("mkdir");
        std::fs::create_dir_all(root.join(set).join("corres")).expect("mkdir");
        std::fs::write(off.join("s0.off"), write_off(&s0)).expect("off");
        std::fs::write(off.join("s1.off"), write_off(&s1)).expect("off");
    }
}

/// `pdcmatch eval` on the first two pairs of `set` (the embedded model unless `extra` names a
/// `--method`).
fn eval(root: &Path, set: &str, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pdcmatch"))
        .arg("eval")
        .arg("--data")
        .arg(root)
        .args(["--set", set, "--k", "130"])
        .args(if extra.contains(&"--method") {
            &[][..]
        } else {
            &["--method", "learned"][..]
        })
        .args(["--threads", "1", "--limit", "2"])
        .arg("--cache-dir")
        .arg(root.join("geodesics"))
        .args(extra)
        .output()
        .expect("running pdcmatch eval")
}

fn report(out: &Output, path: &Path) -> serde_json::Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(path).expect("report")).expect("json")
}

#[test]
fn reference_protocol_adapts_where_the_reference_does_and_says_so() {
    let root = std::env::temp_dir().join(format!("pdcmatch-protocol-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    layout(&root, &["FAUST_a", "SCAPE_a"]);
    let r = root.join("r.json");
    let rs = r.to_str().expect("utf-8 path");

    // FAUST_a: 12 steps per pair, in the model id and the report.
    let out = eval(
        &root,
        "FAUST_a",
        &["--protocol", "reference", "--report", rs],
    );
    let v = report(&out, &r);
    assert_eq!(v["protocol"], "reference");
    assert_eq!(v["adapt_steps"], 12);
    assert!(
        v["model"].as_str().is_some_and(|m| m.ends_with("+adapt12")),
        "{}",
        v["model"]
    );
    assert!(
        v["pairs"][1]["timings_ms"]["adapt"]
            .as_f64()
            .is_some_and(|ms| ms > 0.0)
    );

    // The same set with the default protocol does not adapt.
    let v = report(&eval(&root, "FAUST_a", &["--report", rs]), &r);
    assert_eq!(v["protocol"], "plain");
    assert_eq!(v["adapt_steps"], 0);
    assert!(v["pairs"][1]["timings_ms"]["adapt"].is_null());

    // SCAPE_a adapts 12 steps too; an explicit --adapt that agrees is accepted.
    let out = eval(
        &root,
        "SCAPE_a",
        &["--protocol", "reference", "--adapt", "12", "--report", rs],
    );
    assert_eq!(report(&out, &r)["adapt_steps"], 12);

    // Refused: a step count the protocol contradicts, SMAL_r's Dirichlet loss, unknown sets.
    for (set, extra, needle) in [
        ("FAUST_a", &["--adapt", "6"][..], "--adapt differs"),
        ("SMAL_r", &[][..], "Dirichlet"),
    ] {
        let mut args = vec!["--protocol", "reference"];
        args.extend_from_slice(extra);
        let out = eval(&root, set, &args);
        assert!(!out.status.success(), "{set} {extra:?} was accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{set}: {err}");
    }
    let out = eval(
        &root,
        "FAUST_a",
        &["--protocol", "reference", "--method", "axiomatic"],
    );
    assert!(!out.status.success(), "axiomatic was adapted");
    assert!(String::from_utf8_lossy(&out.stderr).contains("needs --method learned"));
    let out = eval(&root, "my_scans", &["--protocol", "reference"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no reference protocol"));
    std::fs::remove_dir_all(&root).ok();
}
