//! The learned method against the reference run: the fixture pair (X = tr_reg_080 = target,
//! Y = tr_reg_081 = source) with the fixture's own inputs and end to end from the raw `.off`
//! files, and a FAUST_r regression subset through the eval harness.
mod common;

use std::path::{Path, PathBuf};

use faer::{Mat, Par};
use pdcmatch::CancelFlag;
use pdcmatch::eval::dataset::{BenchmarkSet, Split};
use pdcmatch::eval::{DistanceCache, pair_errors};
use pdcmatch::learned::{
    BasisRef, Branch, LearnedMatcher, LearnedParams, normalized_rows, reference_pair,
};
use pdcmatch::prepare::{PrepareParams, PreparedShape, prepare_bytes};
use pdcmatch::timing::Timings;

fn weights(shared: &Path) -> PathBuf {
    shared.join("reference/weights/pdcmatch_faust.safetensors")
}

fn fixture_u32(shared: &Path, name: &str) -> Vec<u32> {
    let t = common::read_tensor(&common::pair_file(shared, "test_p2p"), name);
    t.i64.iter().map(|&v| v as u32).collect()
}

fn fixture_cxy(shared: &Path) -> Mat<f64> {
    let t = common::read_tensor(&common::pair_file(shared, "test_p2p"), "Cxy_test");
    assert_eq!(t.shape, vec![200, 200]);
    Mat::from_fn(200, 200, |i, j| t.f64[i * 200 + j])
}

/// `(evecs [n, 200], evecs^T M [200, n])` from the fixture.
fn fixture_basis(shared: &Path, shape: &str) -> (Mat<f64>, Mat<f64>) {
    let e = common::read_tensor(&common::shape_file(shared, shape, "evecs"), "evecs");
    let m = common::read_tensor(&common::shape_file(shared, shape, "mass"), "mass").f64;
    let (n, k) = (e.shape[0], e.shape[1]);
    let evecs = Mat::from_fn(n, k, |i, j| e.f64[i * k + j]);
    let etm = Mat::from_fn(k, n, |j, i| e.f64[i * k + j] * m[i]);
    (evecs, etm)
}

fn fixture_features(shared: &Path, shape: &str) -> Mat<f64> {
    let f = common::read_tensor(
        &common::shape_file(shared, shape, "features_pdcmatch_faust"),
        "features",
    );
    let v: Vec<f32> = f.f64.iter().map(|&x| x as f32).collect();
    normalized_rows(&v, f.shape[0], f.shape[1]).expect("features")
}

fn agreement(a: &[u32], b: &[u32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).filter(|(x, y)| x == y).count() as f64 / a.len() as f64
}

fn rel_frobenius(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            num += (a[(i, j)] - b[(i, j)]).powi(2);
            den += b[(i, j)].powi(2);
        }
    }
    (num / den).sqrt()
}

#[test]
fn fixture_inputs_reproduce_pyx_cxy_and_p2p() {
    let Some(shared) = common::shared_dir("fixture_inputs_reproduce_pyx_cxy_and_p2p") else {
        return;
    };
    let (ex, etx) = fixture_basis(&shared, "tr_reg_080");
    let (ey, ety) = fixture_basis(&shared, "tr_reg_081");
    let maps = reference_pair(
        fixture_features(&shared, "tr_reg_081").as_ref(),
        fixture_features(&shared, "tr_reg_080").as_ref(),
        BasisRef {
            evecs: ey.as_ref(),
            evecs_t_mass: ety.as_ref(),
        },
        BasisRef {
            evecs: ex.as_ref(),
            evecs_t_mass: etx.as_ref(),
        },
        200,
        Branch::Isometric,
        None,
        Par::rayon(0),
        &mut Timings::new(),
    )
    .expect("pair");
    let pyx = agreement(&maps.pyx, &fixture_u32(&shared, "pyx_hard_argmax"));
    let cxy = rel_frobenius(&maps.cxy, &fixture_cxy(&shared));
    let p2p = agreement(&maps.target_from_source, &fixture_u32(&shared, "p2p_yx"));
    eprintln!("fixture inputs: pyx agreement {pyx:.5}, Cxy rel Frobenius {cxy:.3e}, p2p {p2p:.5}");
    assert!(pyx >= 0.995, "pyx agreement {pyx}");
    assert!(cxy <= 1e-4, "Cxy rel Frobenius {cxy}");
    assert!(p2p >= 0.99, "p2p agreement {p2p}");
}

fn prepare(shared: &Path, name: &str) -> PreparedShape {
    prepare_in(shared, "FAUST_r", name)
}

fn prepare_in(shared: &Path, set: &str, name: &str) -> PreparedShape {
    let path = shared.join(format!("data/{set}/off/{name}.off"));
    let bytes = std::fs::read(&path).expect("read mesh");
    prepare_bytes(
        &bytes,
        Some(name),
        &PrepareParams::default(),
        &CancelFlag::new(),
    )
    .expect("prepare")
}

/// The mean geodesic error x100 of a map `target_from_source` from `set`'s tr_reg_081
/// (`source`) to its tr_reg_080 (`target`), against the set's ground truth.
fn error_081_to_080(
    shared: &Path,
    set: &str,
    source: &PreparedShape,
    target: &PreparedShape,
) -> impl Fn(&[u32]) -> f64 {
    let set = BenchmarkSet::open(&shared.join("data").join(set), None).expect("open set");
    let lm = |name: &str, n: usize| {
        set.shape(name)
            .expect("shape")
            .correspondence
            .landmarks(n, name)
            .expect("landmarks")
    };
    let corr_t = lm("tr_reg_080", target.n_vertices());
    let corr_s = lm("tr_reg_081", source.n_vertices());
    let rows = DistanceCache::new(None)
        .rows("tr_reg_080", &target.mesh, &corr_t)
        .expect("rows");
    move |map: &[u32]| {
        let err = pair_errors(&rows, &corr_t, &corr_s, map).expect("errors");
        100.0 * err.iter().sum::<f64>() / err.len() as f64
    }
}

/// Sign-invariant comparison of two fmaps whose bases differ by per-column signs: rel
/// Frobenius of `|C|` over the leading `k x k` block (clusters of near-equal eigenvalues in
/// the high end may rotate, so the block is where the comparison is meaningful).
fn abs_rel_frobenius(a: &Mat<f64>, b: &Mat<f64>, k: usize) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for i in 0..k {
        for j in 0..k {
            num += (a[(i, j)].abs() - b[(i, j)].abs()).powi(2);
            den += b[(i, j)].powi(2);
        }
    }
    (num / den).sqrt()
}

#[test]
fn end_to_end_from_raw_off_matches_the_fixture() {
    let Some(shared) = common::shared_dir("end_to_end_from_raw_off_matches_the_fixture") else {
        return;
    };
    let (target, source) = (
        prepare(&shared, "tr_reg_080"),
        prepare(&shared, "tr_reg_081"),
    );
    let matcher = LearnedMatcher::from_safetensors(
        &weights(&shared),
        LearnedParams {
            refine: false,
            // The reference's exact path: no ZoomOut of its map.
            zoomout_from: None,
            threads: 0,
            ..Default::default()
        },
    )
    .expect("weights");
    assert_eq!(matcher.branch(), Branch::Isometric);
    let maps = matcher
        .pair_maps(&source, &target, &mut Timings::new(), &CancelFlag::new())
        .expect("pair");
    let pyx = agreement(&maps.pyx, &fixture_u32(&shared, "pyx_hard_argmax"));
    let p2p = agreement(&maps.target_from_source, &fixture_u32(&shared, "p2p_yx"));
    let reference_c = fixture_cxy(&shared);
    let c20 = abs_rel_frobenius(&maps.cxy, &reference_c, 20);
    let c100 = abs_rel_frobenius(&maps.cxy, &reference_c, 100);

    let mean100 = error_081_to_080(&shared, "FAUST_r", &source, &target)(&maps.target_from_source);
    // The MatchResult path (ZoomOut and refinement off) must give the same map.
    let result =
        pdcmatch::matcher::Matcher::match_shapes(&matcher, &source, &target, &CancelFlag::new())
            .expect("match");
    eprintln!(
        "raw .off: pyx agreement {pyx:.5}, p2p {p2p:.5}, |Cxy| rel Frobenius {c20:.3e} (20x20) \
         {c100:.3e} (100x100), geo err x100 {mean100:.5} (reference 1.09152), model {}",
        matcher.model()
    );
    assert_eq!(result.target_from_source, maps.target_from_source);
    assert_eq!(result.confidence.len(), source.n_vertices());
    assert!(result.confidence.iter().all(|c| (0.0..=1.0).contains(c)));
    assert!(pyx >= 0.995, "pyx agreement {pyx}");
    assert!(p2p >= 0.99, "p2p agreement {p2p}");
    assert!(c20 <= 1e-3, "|Cxy| 20x20 rel Frobenius {c20}");
    assert!((mean100 - 1.09152).abs() <= 0.01, "geo err x100 {mean100}");
}

/// `eval` on the first 20 FAUST_r test pairs (X = tr_reg_080, every Y): each pair's mean
/// error x100 within 0.05 of the reference run's. One target keeps the Dijkstra cost to one
/// shape; the 20 sources are every test shape.
#[test]
fn faust_r_subset_matches_reference_run() {
    let Some(shared) = common::shared_dir("faust_r_subset_matches_reference_run") else {
        return;
    };
    let text = std::fs::read_to_string(shared.join("reference/reference-results.json"))
        .expect("reference results");
    let v: serde_json::Value = serde_json::from_str(&text).expect("json");
    let reference = v["datasets"]["FAUST_r"]["pairs"]
        .as_array()
        .expect("pairs")
        .clone();
    let set = BenchmarkSet::open(&shared.join("data/FAUST_r"), None).expect("open FAUST_r");
    let matcher = pdcmatch::methods::matcher_for(
        pdcmatch::methods::Method::Learned,
        &[weights(&shared)],
        &pdcmatch::methods::MatcherOptions {
            refine: Some(false),
            zoomout: Some(false),
            threads: 0,
            ..Default::default()
        },
    )
    .expect("matcher");
    let report = pdcmatch::eval::report::run_evaluation(
        &set,
        Split::Test,
        Some(20),
        matcher.as_ref(),
        &PrepareParams::default(),
        &DistanceCache::new(None),
        false,
        &CancelFlag::new(),
    )
    .expect("eval");
    let mut max_dev: f64 = 0.0;
    let mut worst = String::new();
    for (p, r) in report.pairs.iter().zip(&reference) {
        assert_eq!(r["x"].as_str(), Some(p.target.as_str()), "pair order");
        assert_eq!(r["y"].as_str(), Some(p.source.as_str()), "pair order");
        let want = 100.0 * r["mean_err"].as_f64().expect("mean_err");
        let dev = (p.mean_geodesic_error - want).abs();
        eprintln!(
            "{} -> {}: {:.4} vs reference {want:.4} (|diff| {dev:.4})",
            p.source, p.target, p.mean_geodesic_error
        );
        if dev > max_dev {
            max_dev = dev;
            worst = format!("{} -> {}", p.source, p.target);
        }
    }
    eprintln!(
        "FAUST_r first 20 pairs, no refinement: mean x100 {:.4}, max |diff| to reference {max_dev:.4} ({worst})",
        report.mean_geodesic_error
    );
    assert_eq!(report.pairs.len(), 20);
    assert!(max_dev <= 0.05, "max deviation {max_dev} at {worst}");
}

/// The default (warm-started) ZoomOut searches against exhaustive ones on a FAUST_a pair (the
/// anisotropic remeshing, where sampled ZoomOut variants lost accuracy): the local searches may
/// keep a match the exhaustive search would move to another basin, so the maps may differ, but
/// on nearly no vertex and without a loss of accuracy.
#[test]
fn warm_zoomout_searches_agree_with_exhaustive_ones_on_a_faust_a_pair() {
    let Some(shared) = common::shared_dir("warm_zoomout_searches_agree_with_exhaustive_ones")
    else {
        return;
    };
    let (target, source) = (
        prepare_in(&shared, "FAUST_a", "tr_reg_080"),
        prepare_in(&shared, "FAUST_a", "tr_reg_081"),
    );
    let run = |params: LearnedParams| {
        let matcher = LearnedMatcher::embedded(LearnedParams {
            threads: 0,
            feature_cache_bytes: 0,
            ..params
        })
        .expect("embedded model");
        pdcmatch::matcher::Matcher::match_shapes(&matcher, &source, &target, &CancelFlag::new())
            .expect("match")
            .target_from_source
    };
    let warm = run(LearnedParams::default());
    let exhaustive = run(LearnedParams {
        zoomout_warm: None,
        ..Default::default()
    });
    let mean100 = error_081_to_080(&shared, "FAUST_a", &source, &target);
    let (e_warm, e_exhaustive) = (mean100(&warm), mean100(&exhaustive));
    let agree = agreement(&warm, &exhaustive);
    eprintln!(
        "FAUST_a 081 -> 080: warm searches agree on {:.2} % of vertices; error x100 {e_warm:.4} \
         (exhaustive {e_exhaustive:.4})",
        100.0 * agree
    );
    assert!(agree >= 0.95, "agreement {agree}");
    assert!(
        e_warm <= 1.02 * e_exhaustive + 0.01,
        "error {e_warm} vs {e_exhaustive}"
    );
}
