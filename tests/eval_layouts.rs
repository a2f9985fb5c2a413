//! Benchmark layouts: FAUST_r, FAUST_a, SCAPE, SMAL_r and synthetic directories.
mod common;

use std::path::PathBuf;

use pdcmatch::eval::dataset::{NO_COUNTERPART, paired_landmarks, read_vts, sort_names, vts_text};
use pdcmatch::eval::{BenchmarkSet, Correspondence, EvalError, Split};
use pdcmatch::mesh::write::write_off;
use pdcmatch::shapes::icosphere;

#[test]
fn faust_r_layout_matches_reference_pairs() {
    let Some(shared) = common::shared_dir("faust_r_layout_matches_reference_pairs") else {
        return;
    };
    let set = BenchmarkSet::open(&shared.join("data/FAUST_r"), None).expect("open");
    assert_eq!(set.name, "FAUST_r");
    assert_eq!(set.shapes.len(), 100);
    let test = set.split(Split::Test);
    assert_eq!(test.len(), 20);
    assert_eq!(test[0], "tr_reg_080");
    assert_eq!(test[19], "tr_reg_099");
    assert_eq!(set.split(Split::Train).len(), 80);
    let pairs = set.pairs(Split::Test, None);
    assert_eq!(pairs.len(), 400);
    assert_eq!(pairs[0], ("tr_reg_080".into(), "tr_reg_080".into()));
    assert_eq!(pairs[1], ("tr_reg_080".into(), "tr_reg_081".into()));
    assert_eq!(set.pairs(Split::Test, Some(3)), pairs[..3].to_vec());
    assert_eq!(set.pairs(Split::Test, Some(10_000)).len(), 400);
    match &set.shape("tr_reg_081").expect("shape").correspondence {
        Correspondence::Landmarks(v) => {
            assert_eq!(v.len(), 5000);
            assert!(v.iter().all(|&i| i < 5001));
        }
        c => panic!("expected landmarks, got {c:?}"),
    }
    // The whole pair list, in order, equals the reference run's.
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(shared.join("reference/reference-results.json")).expect("read"),
    )
    .expect("parse");
    for set_name in ["FAUST_r", "FAUST_a", "SCAPE_a"] {
        let set = BenchmarkSet::open(&shared.join("data").join(set_name), None).expect("open");
        let ours = set.pairs(Split::Test, None);
        let theirs: Vec<(String, String)> = json["datasets"][set_name]["pairs"]
            .as_array()
            .expect("pairs")
            .iter()
            .map(|p| {
                let s = |k: &str| p[k].as_str().expect("name").to_string();
                (s("x"), s("y"))
            })
            .collect();
        assert_eq!(ours, theirs, "{set_name} pair order");
    }
}

#[test]
fn faust_a_scape_smal_layouts() {
    let Some(shared) = common::shared_dir("faust_a_scape_smal_layouts") else {
        return;
    };
    let data = shared.join("data");
    let fa = BenchmarkSet::open(&data.join("FAUST_a"), None).expect("FAUST_a");
    assert_eq!(fa.split(Split::Test).len(), 20);
    assert!(fa.split(Split::Train).is_empty());
    let lm = fa.shapes[0]
        .correspondence
        .landmarks(u32::MAX as usize, "x")
        .expect("lm");
    assert_eq!(lm.len(), 6890);

    let sc = BenchmarkSet::open(&data.join("SCAPE"), None).expect("SCAPE");
    assert_eq!(sc.shapes.len(), 71);
    assert!(
        sc.shapes
            .iter()
            .all(|s| s.correspondence == Correspondence::Identity)
    );
    let train = sc.split(Split::Train);
    let test = sc.split(Split::Test);
    assert_eq!(train.len(), 51);
    assert_eq!(
        (train[0].as_str(), train[50].as_str()),
        ("mesh000", "mesh050")
    );
    assert_eq!(test.len(), 20);
    assert_eq!(
        (test[0].as_str(), test[19].as_str()),
        ("mesh052", "mesh071")
    );
    assert_eq!(
        Correspondence::Identity.landmarks(4, "x").expect("id"),
        vec![0, 1, 2, 3]
    );

    let sm = BenchmarkSet::open(&data.join("SMAL_r"), None).expect("SMAL_r");
    let test_txt: Vec<String> = std::fs::read_to_string(data.join("SMAL_r/test.txt"))
        .expect("read")
        .lines()
        .map(|l| l.trim().to_string())
        .filter(|l| !l.is_empty())
        .collect();
    assert_eq!(sm.split(Split::Test), test_txt, "split file order kept");
    assert_eq!(sm.split(Split::Test).len(), 17);
    assert_eq!(sm.split(Split::Train).len(), 32);
    assert_eq!(sm.pairs(Split::Test, None).len(), 289);
    let lm = sm.shapes[0]
        .correspondence
        .landmarks(u32::MAX as usize, "x")
        .expect("lm");
    assert_eq!(lm.len(), 3889);
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pdcmatch-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(d.join("off")).expect("temp dir");
    std::fs::create_dir_all(d.join("corres")).expect("temp dir");
    d
}

#[test]
fn synthetic_layouts_and_errors() {
    let dir = temp_dir("eval-layout");
    let mesh = icosphere(1, 1.0);
    for name in ["b10", "b2", "b1"] {
        std::fs::write(dir.join(format!("off/{name}.off")), write_off(&mesh)).expect("write");
    }
    std::fs::write(dir.join("off/notes.txt"), "not a mesh").expect("write");
    std::fs::write(dir.join("corres/b1.vts"), "1\n42\n\n7\n").expect("write");
    let set = BenchmarkSet::open(&dir, Some("mine")).expect("open");
    let names: Vec<&str> = set.shapes.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["b1", "b2", "b10"], "sorted by trailing number");
    assert_eq!(set.split(Split::Test).len(), 3, "unknown set: all test");
    assert_eq!(
        set.shape("b1").expect("b1").correspondence,
        Correspondence::Landmarks(vec![0, 41, 6])
    );
    assert_eq!(
        set.shape("b2").expect("b2").correspondence,
        Correspondence::Identity
    );
    let err = set
        .shape("b1")
        .expect("b1")
        .correspondence
        .landmarks(40, "b1")
        .expect_err("range");
    assert!(err.to_string().contains("line 2"), "{err}");

    // Split files override built-in splits and keep file order.
    std::fs::write(dir.join("test.txt"), "b10\nb1\n").expect("write");
    let set = BenchmarkSet::open(&dir, Some("FAUST_r")).expect("open with split file");
    assert_eq!(set.split(Split::Test), ["b10", "b1"]);
    assert!(set.split(Split::Train).is_empty());
    assert_eq!(
        set.pairs(Split::Test, None),
        [("b10", "b10"), ("b10", "b1"), ("b1", "b10"), ("b1", "b1")]
            .map(|(a, b)| (a.to_string(), b.to_string()))
    );
    std::fs::write(dir.join("test.txt"), "b10\nmissing\n").expect("write");
    assert!(matches!(
        BenchmarkSet::open(&dir, None),
        Err(EvalError::Layout { .. })
    ));
    std::fs::remove_file(dir.join("test.txt")).expect("rm");
    // FAUST_r without split files insists on 100 shapes, as the reference does.
    assert!(matches!(
        BenchmarkSet::open(&dir, Some("FAUST_r")),
        Err(EvalError::Layout { .. })
    ));

    // Malformed .vts: file and line are named.
    std::fs::write(dir.join("corres/b2.vts"), "3\nx7\n").expect("write");
    let e = BenchmarkSet::open(&dir, None)
        .expect_err("bad vts")
        .to_string();
    assert!(e.contains("b2.vts:2"), "{e}");
    std::fs::write(dir.join("corres/b2.vts"), "3\n-1\n").expect("write");
    let e = read_vts(&dir.join("corres/b2.vts"))
        .expect_err("negative ids are invalid")
        .to_string();
    assert!(e.contains(":2:"), "{e}");
    // 0: no counterpart on this shape; it round-trips through vts_text, and a pair keeps only
    // the landmarks present on both sides.
    std::fs::write(dir.join("corres/b2.vts"), "3\n0\n1\n").expect("write");
    let lm = read_vts(&dir.join("corres/b2.vts")).expect("0 is accepted");
    assert_eq!(lm, vec![2, NO_COUNTERPART, 0]);
    assert_eq!(vts_text(&lm), "3\n0\n1\n");
    assert_eq!(
        Correspondence::Landmarks(lm.clone())
            .landmarks(3, "b2")
            .expect("in range"),
        lm
    );
    assert_eq!(
        paired_landmarks(&[5, 6, NO_COUNTERPART], &lm).expect("same length"),
        (vec![5], vec![2])
    );
    assert!(paired_landmarks(&[1], &lm).is_err());

    // Empty off/ and missing off/.
    let empty = temp_dir("eval-layout-empty");
    assert!(BenchmarkSet::open(&empty, None).is_err());
    assert!(BenchmarkSet::open(&empty.join("nope"), None).is_err());
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&empty);
}

#[test]
fn sorting_rules() {
    let mut v: Vec<String> = ["tr_reg_10", "tr_reg_9", "tr_reg_100"]
        .map(String::from)
        .to_vec();
    sort_names(&mut v);
    assert_eq!(v, ["tr_reg_9", "tr_reg_10", "tr_reg_100"]);
    // One name without a trailing number: lexicographic for all (as the reference's fallback).
    let mut v: Vec<String> = ["cat_2", "dog", "cat_10"].map(String::from).to_vec();
    sort_names(&mut v);
    assert_eq!(v, ["cat_10", "cat_2", "dog"]);
}
