//! PCK, AUC, AUROC and confidence deciles on hand-computed examples, plus the reference's
//! `pck -> auc` relation and thresholds.
mod common;

use pdcmatch::eval::{auc, error_by_confidence_decile, mean, pck, pck_thresholds};
use pdcmatch::stats::auroc;
use pdcmatch::stats::linspace;

#[test]
fn pck_and_auc_hand_example() {
    let errors = [0.0, 0.01, 0.05, 0.3];
    assert_eq!(
        pck(&errors, &[0.0, 0.01, 0.04, 0.05, 0.2, 0.3]),
        vec![0.25, 0.5, 0.5, 0.75, 0.75, 1.0]
    );
    // Reference thresholds t_i = i * 0.2 / 39: 0.01 <= t_i from i = 2, 0.05 from i = 10, 0.3 never.
    let p = pck(&errors, &pck_thresholds());
    for (i, &v) in p.iter().enumerate() {
        let want = if i < 2 {
            0.25
        } else if i < 10 {
            0.5
        } else {
            0.75
        };
        assert_eq!(v, want, "pck[{i}]");
    }
    // Trapezoids of width 1/39: 0.25 + 0.375 + 7 * 0.5 + 0.625 + 29 * 0.75 = 26.5.
    let a = auc(&p);
    assert!((a - 26.5 / 39.0).abs() < 1e-12, "auc {a}");
    assert!((mean(&errors) - 0.09).abs() < 1e-15);
    // Constant curves.
    assert!((auc(&[1.0; 40]) - 1.0).abs() < 1e-12);
    assert_eq!(auc(&[0.0; 40]), 0.0);
    assert_eq!(pck(&[], &[0.1]), vec![0.0]);
    // NaN errors are above every threshold.
    assert_eq!(pck(&[f64::NAN, 0.0], &[1.0]), vec![0.5]);
}

#[test]
fn linspace_matches_numpy_formula() {
    let t = pck_thresholds();
    assert_eq!(t.len(), 40);
    assert_eq!(t[0], 0.0);
    assert_eq!(t[39], 0.20);
    assert_eq!(t[1], 0.2 / 39.0);
    assert_eq!(linspace(0.0, 1.0, 40)[39], 1.0);
    assert_eq!(linspace(2.0, 3.0, 1), vec![2.0]);
}

#[test]
fn reference_pck_to_auc_and_thresholds() {
    let Some(shared) = common::shared_dir("reference_pck_to_auc_and_thresholds") else {
        return;
    };
    let path = shared.join("reference/reference-results.json");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).expect("read reference-results"))
            .expect("parse");
    let ours = pck_thresholds();
    for set in ["FAUST_r", "FAUST_a", "SCAPE_a"] {
        let d = &json["datasets"][set];
        let to_vec = |v: &serde_json::Value| -> Vec<f64> {
            v.as_array()
                .expect("array")
                .iter()
                .map(|x| x.as_f64().expect("f64"))
                .collect()
        };
        let thr = to_vec(&d["pck_thresholds"]);
        let max_dt = thr
            .iter()
            .zip(&ours)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        eprintln!("{set}: max |threshold - numpy| = {max_dt:e}");
        assert_eq!(thr.len(), ours.len());
        assert!(max_dt <= 1e-17, "{set} thresholds differ by {max_dt}");
        let p = to_vec(&d["pck"]);
        let want = d["auc"].as_f64().expect("auc");
        let got = auc(&p);
        eprintln!(
            "{set}: auc(reference pck) = {got}, reference auc = {want}, diff {:e}",
            got - want
        );
        assert!((got - want).abs() < 1e-9, "{set}: {got} vs {want}");
    }
}

#[test]
fn auroc_cases() {
    assert_eq!(
        auroc(&[0.1, 0.2, 0.8, 0.9], &[false, false, true, true]),
        1.0
    );
    assert_eq!(
        auroc(&[0.1, 0.2, 0.8, 0.9], &[true, true, false, false]),
        0.0
    );
    assert_eq!(
        auroc(&[0.5; 6], &[true, false, true, false, false, true]),
        0.5
    );
    // The classic example: 3 of 4 positive-negative pairs are ordered correctly.
    assert_eq!(
        auroc(&[0.1, 0.4, 0.35, 0.8], &[false, false, true, true]),
        0.75
    );
    // One tie between a positive and a negative counts 1/2: (0.5 + 1 + 1 + 1) / 4.
    assert_eq!(
        auroc(&[0.5, 0.5, 0.2, 0.9], &[true, false, false, true]),
        0.875
    );
    assert!(auroc(&[0.1, 0.2], &[true, true]).is_nan());
    assert!(auroc(&[0.1], &[true, false]).is_nan());
}

#[test]
fn auroc_matches_quadratic_definition() {
    // Deterministic LCG data with many ties (scores on a coarse grid).
    let mut s = 12345u64;
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 33) as f64 / (1u64 << 31) as f64
    };
    let n = 500;
    let scores: Vec<f64> = (0..n).map(|_| (next() * 20.0).floor()).collect();
    let labels: Vec<bool> = scores.iter().map(|&x| next() < 0.2 + x / 30.0).collect();
    let mut num = 0.0;
    let mut den = 0.0;
    for i in 0..n {
        for j in 0..n {
            if labels[i] && !labels[j] {
                den += 1.0;
                num += if scores[i] > scores[j] {
                    1.0
                } else if scores[i] == scores[j] {
                    0.5
                } else {
                    0.0
                };
            }
        }
    }
    let got = auroc(&scores, &labels);
    assert!((got - num / den).abs() < 1e-12, "{got} vs {}", num / den);
}

#[test]
fn confidence_deciles() {
    let conf: Vec<f64> = (0..100).rev().map(|i| i as f64 / 100.0).collect();
    let err: Vec<f64> = conf.iter().map(|c| 1.0 - c).collect();
    let d = error_by_confidence_decile(&err, &conf);
    assert_eq!(d.len(), 10);
    for (g, s) in d.iter().enumerate() {
        assert_eq!(s.decile, g);
        assert_eq!(s.count, 10);
        assert!((s.lo - g as f64 / 10.0).abs() < 1e-12);
        assert!((s.hi - (10 * g + 9) as f64 / 100.0).abs() < 1e-12);
        let want = 1.0 - (10.0 * g as f64 + 4.5) / 100.0;
        assert!(
            (s.mean_error - want).abs() < 1e-12,
            "decile {g}: {}",
            s.mean_error
        );
    }
    let small = error_by_confidence_decile(&[1.0, 2.0, 3.0, 4.0, 5.0], &[0.5, 0.4, 0.3, 0.2, 0.1]);
    assert_eq!(small.iter().map(|s| s.count).sum::<usize>(), 5);
    assert_eq!(small.first().map(|s| s.mean_error), Some(5.0));
    assert!(error_by_confidence_decile(&[], &[]).is_empty());
}
