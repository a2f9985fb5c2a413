//! `pdcmatch eval --pairs FILE` on a synthetic set whose target `two` has two connected
//! components: pairs run in file order (with `--limit`), the report says where they came from,
//! landmarks matched into the wrong component are scored by the unreachable rule (finite) and
//! counted, and a file naming an unknown shape is refused with its line. Needs nothing from
//! ../shared.

use std::path::Path;
use std::process::{Command, Output};

use pdcmatch::mesh::TriMesh;
use pdcmatch::mesh::write::write_off;
use pdcmatch::shapes::{bend, icosphere};

/// A sphere bent a little (fewer symmetries than a round one).
fn blob() -> TriMesh {
    bend(&icosphere(3, 1.0), 0.4)
}

/// `root/toy/off/{one,two}.off` and their `.vts`, returning the landmarks per half `m`.
///
/// `one` is a single blob (n vertices); `two` is that blob twice, the copy far away (2n vertices,
/// two components). Landmark `i < n` pairs `one`'s vertex `i` with `two`'s vertex `i` (first
/// component), landmark `n + i` pairs `one`'s vertex `i` again with `two`'s vertex `n + i`
/// (second component). Whatever vertex of `two` a matcher maps `one`'s vertex `i` to, it lies on
/// exactly one of the two components, so matching `one` onto `two` leaves exactly `n` of the
/// `2n` landmarks unreachable.
fn layout(root: &Path) -> usize {
    let one = blob();
    let n = one.n_vertices();
    let mut two = one.clone();
    two.positions
        .extend(one.positions.iter().map(|p| [p[0] + 6.0, p[1], p[2]]));
    two.faces
        .extend(one.faces.iter().map(|f| f.map(|i| i + n as u32)));
    let set = root.join("toy");
    std::fs::create_dir_all(set.join("off")).expect("mkdir");
    std::fs::create_dir_all(set.join("corres")).expect("mkdir");
    std::fs::write(set.join("off/one.off"), write_off(&one)).expect("off");
    std::fs::write(set.join("off/two.off"), write_off(&two)).expect("off");
    let one_vts: String = (0..2 * n).map(|k| format!("{}\n", k % n + 1)).collect();
    let two_vts: String = (0..2 * n).map(|k| format!("{}\n", k + 1)).collect();
    std::fs::write(set.join("corres/one.vts"), one_vts).expect("vts");
    std::fs::write(set.join("corres/two.vts"), two_vts).expect("vts");
    n
}

fn eval(root: &Path, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pdcmatch"))
        .arg("eval")
        .arg("--data")
        .arg(root)
        .args(["--set", "toy", "--method", "axiomatic", "--k", "30"])
        .args(["--threads", "1"])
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

fn finite(v: &serde_json::Value, what: &str) -> f64 {
    let x = v
        .as_f64()
        .unwrap_or_else(|| panic!("{what} is not a number: {v}"));
    assert!(x.is_finite(), "{what} = {x}");
    x
}

#[test]
fn pairs_file_order_and_unreachable_landmarks_in_the_report() {
    let root = std::env::temp_dir().join(format!("pdcmatch-pairs-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let n = layout(&root);
    let pairs = root.join("pairs.txt");
    // (X, Y): Y is matched onto X. Not the split's order (that starts with one,one).
    std::fs::write(
        &pairs,
        "# toy pairs\n\ntwo, one\n one\tone  # self\none two\n",
    )
    .expect("pairs");
    let r = root.join("r.json");
    let (ps, rs) = (pairs.to_str().expect("utf-8"), r.to_str().expect("utf-8"));

    let out = eval(&root, &["--pairs", ps, "--report", rs]);
    let v = report(&out, &r);
    assert_eq!(v["pairs_from"], format!("file: {ps}"));
    assert_eq!(v["n_pairs"], 3);
    let got: Vec<(String, String)> = v["pairs"]
        .as_array()
        .expect("pairs")
        .iter()
        .map(|p| {
            (
                p["target"].as_str().expect("target").to_string(),
                p["source"].as_str().expect("source").to_string(),
            )
        })
        .collect();
    let want = [("two", "one"), ("one", "one"), ("one", "two")];
    assert_eq!(
        got,
        want.map(|(x, y)| (x.to_string(), y.to_string())).to_vec()
    );

    // one -> two: exactly one landmark of each pair (i, n + i) is on the wrong component.
    let p0 = &v["pairs"][0];
    assert_eq!(p0["n_landmarks"], 2 * n);
    assert_eq!(p0["unreachable_landmarks"], n);
    // Each unreachable landmark scores the farthest distance on a unit-area half-target (a
    // sphere of area 1/2: about pi * 0.2 = 0.63), so the pair mean is above half of that.
    let e0 = finite(&p0["mean_geodesic_error"], "pair 0 error");
    assert!(e0 > 25.0 && e0 < 100.0, "{e0}");
    // Onto the connected `one`, nothing is unreachable.
    assert_eq!(v["pairs"][1]["unreachable_landmarks"], 0);
    assert_eq!(v["pairs"][2]["unreachable_landmarks"], 0);
    assert_eq!(v["unreachable_landmarks"], n);
    assert!(
        v["unreachable_rule"]
            .as_str()
            .is_some_and(|s| s.contains("largest finite geodesic distance")),
        "{}",
        v["unreachable_rule"]
    );
    for (k, p) in v["pairs"].as_array().expect("pairs").iter().enumerate() {
        finite(&p["mean_geodesic_error"], &format!("pair {k} error"));
        finite(&p["auc"], &format!("pair {k} auc"));
        let c = finite(&p["mean_confidence"], &format!("pair {k} mean_confidence"));
        assert!((0.0..=1.0 + 1e-9).contains(&c), "pair {k}: {c}");
    }
    finite(&v["mean_geodesic_error"], "mean error");
    finite(&v["mean_geodesic_error_non_self"], "non-self error");
    finite(&v["auc"], "auc");
    for d in v["confidence_deciles"].as_array().expect("deciles") {
        finite(&d["mean_error"], "decile error");
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains(&format!("{n} unreachable landmarks of {}", 6 * n)),
        "{stdout}"
    );
    assert!(
        !stdout.contains("inf") && !stdout.contains("NaN"),
        "{stdout}"
    );

    // --limit cuts the file's list; without --pairs the split's pairs are recorded as such.
    let v = report(
        &eval(&root, &["--pairs", ps, "--limit", "2", "--report", rs]),
        &r,
    );
    assert_eq!(v["n_pairs"], 2);
    assert_eq!(v["pairs"][1]["target"], "one");
    assert_eq!(v["unreachable_landmarks"], n);
    let v = report(&eval(&root, &["--limit", "1", "--report", rs]), &r);
    assert_eq!(v["pairs_from"], "all ordered pairs of test");
    assert_eq!(v["pairs"][0]["target"], "one");

    // An unknown name: refused with the line, the name and the shapes there are.
    std::fs::write(&pairs, "two one\n\n# next one is wrong\none three\n").expect("pairs");
    let out = eval(&root, &["--pairs", ps]);
    assert!(!out.status.success(), "unknown shape accepted");
    let err = String::from_utf8_lossy(&out.stderr);
    for part in [
        &format!("{ps}:4"),
        "\"three\"",
        "one, two",
        "set toy has no shape",
    ] {
        assert!(err.contains(part), "{part}: {err}");
    }
    // --pairs and an explicit --split contradict each other.
    let out = eval(&root, &["--pairs", ps, "--split", "train"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--split"));
    std::fs::remove_dir_all(&root).ok();
}
