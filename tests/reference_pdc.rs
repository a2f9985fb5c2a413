//! PDC EM parity with the reference fixture `pair_tr_reg_080_tr_reg_081/gcpd_em` (official
//! float32 `GCPD_initial` on FAUST 080 -> 081). Tolerances: ../shared/reference/README.md
//! section 3 (same passes; `U W` rel Frobenius <= 1e-3; `W` rel <= 1e-3 with the fixture's own
//! evecs; P mean abs <= 1e-4, max abs <= 0.05; traces rel <= 1e-3; l_deform rel <= 1e-3).

mod common;

use std::path::Path;
use std::time::Instant;

use common::{pair_file, read_tensor, shape_file, shared_dir};
use faer::Mat;
use pdcmatch::CancelFlag;
use pdcmatch::pdc::{DeformLossKind, EmParams, GramPrecision, deform_loss, norm2, pdc_em};

fn mat(path: &Path, name: &str) -> Mat<f64> {
    let t = read_tensor(path, name);
    let (r, c) = (t.shape[0], t.shape[1]);
    Mat::from_fn(r, c, |i, j| t.f64[i * c + j])
}

fn rel_fro(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    assert_eq!(a.shape(), b.shape());
    let (mut num, mut den) = (0.0, 0.0);
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            num += (a[(i, j)] - b[(i, j)]).powi(2);
            den += b[(i, j)].powi(2);
        }
    }
    (num / den).sqrt()
}

fn max_rel(ours: &[f64], reference: &[f64]) -> f64 {
    assert_eq!(ours.len(), reference.len());
    ours.iter()
        .zip(reference)
        .map(|(a, b)| ((a - b) / b).abs())
        .fold(0.0, f64::max)
}

#[test]
fn em_matches_reference_fixture() {
    check_fixture(GramPrecision::F64);
}

#[test]
fn em_with_f32_gram_matches_reference_fixture() {
    check_fixture(GramPrecision::F32);
}

fn check_fixture(gram_precision: GramPrecision) {
    let Some(shared) = shared_dir("em_matches_reference_fixture") else {
        return;
    };
    let em_file = pair_file(&shared, "gcpd_em");
    let x = mat(&em_file, "X_n");
    let y = mat(&em_file, "Y_n");
    let u = mat(&shape_file(&shared, "tr_reg_080", "evecs"), "evecs");
    let evals = read_tensor(&shape_file(&shared, "tr_reg_080", "evals"), "evals").f64;
    assert_eq!(u.shape(), (5000, 200));

    // Sequential (the default): on the shared 2-core machine rayon's split was slower.
    let params = EmParams {
        gram_precision,
        ..EmParams::default()
    };
    let t0 = Instant::now();
    let res = pdc_em(
        x.as_ref(),
        y.as_ref(),
        u.as_ref(),
        &evals,
        &params,
        &CancelFlag::new(),
    )
    .expect("EM on the fixture");
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    eprintln!(
        "fixture EM, {gram_precision:?} Gram: {} passes in {ms:.1} ms ({:?}, {} ridge passes)",
        res.passes, res.stop, res.ridge_passes
    );

    let n_passes = read_tensor(&em_file, "n_passes").i64[0] as usize;
    assert_eq!(res.passes, n_passes, "pass count");

    // U W = deform_x - X_n.
    let deform_x = mat(&em_file, "deform_x");
    let uw_ref = Mat::from_fn(5000, 3, |i, j| deform_x[(i, j)] - x[(i, j)]);
    let uw = Mat::from_fn(5000, 3, |i, j| res.deformed[(i, j)] - x[(i, j)]);
    let e_uw = rel_fro(&uw, &uw_ref);
    let e_w = rel_fro(&res.w, &mat(&em_file, "W"));

    let p_ref = read_tensor(&em_file, "P").f64;
    let p_diff: Vec<f64> = res
        .posteriors
        .iter()
        .zip(&p_ref)
        .map(|(a, b)| (a - b).abs())
        .collect();
    let p_mean = p_diff.iter().sum::<f64>() / p_diff.len() as f64;
    let p_max = p_diff.iter().copied().fold(0.0, f64::max);

    let traces = [
        ("trace_sigma2_in", &res.trace.sigma2_in),
        ("trace_gamma_in", &res.trace.gamma_in),
        ("trace_E_getP", &res.trace.energy_get_p),
        ("trace_sumP_unclamped", &res.trace.sum_p_unclamped),
    ];
    let trace_errs: Vec<(&str, f64)> = traces
        .iter()
        .map(|(name, ours)| (*name, max_rel(ours, &read_tensor(&em_file, name).f64)))
        .collect();

    let l_ref = read_tensor(&pair_file(&shared, "losses"), "l_deform_full_w2").f64[0];
    let l = deform_loss(
        res.deformed.as_ref(),
        y.as_ref(),
        &res.posteriors,
        DeformLossKind::Full,
        2.0,
    )
    .unwrap();
    let e_l = ((l - l_ref) / l_ref).abs();

    eprintln!("U W rel Frobenius {e_uw:.3e} (tol 1e-3); W rel Frobenius {e_w:.3e} (tol 1e-3)");
    eprintln!("P mean abs {p_mean:.3e} (tol 1e-4), max abs {p_max:.3e} (tol 0.05)");
    for (name, err) in &trace_errs {
        eprintln!("{name}: max rel {err:.3e} (tol 1e-3)");
    }
    eprintln!("l_deform_full_w2 {l:.6} vs {l_ref:.6}: rel {e_l:.3e} (tol 1e-3)");
    assert!(e_uw <= 1e-3, "U W rel {e_uw}");
    assert!(e_w <= 1e-3, "W rel {e_w}");
    assert!(p_mean <= 1e-4, "P mean abs {p_mean}");
    assert!(p_max <= 0.05, "P max abs {p_max}");
    for (name, err) in &trace_errs {
        assert!(*err <= 1e-3, "{name} rel {err}");
    }
    assert!(e_l <= 1e-3, "l_deform rel {e_l}");
}

/// `norm2(verts_x, Pxy verts_y)` reproduces the fixture's EM inputs (float32 round-off only).
#[test]
fn norm2_matches_reference_inputs() {
    let Some(shared) = shared_dir("norm2_matches_reference_inputs") else {
        return;
    };
    let vx = mat(&shape_file(&shared, "tr_reg_080", "verts"), "verts");
    let pulled = mat(&pair_file(&shared, "soft_pxy"), "pxy_verts_y");
    let em_file = pair_file(&shared, "gcpd_em");
    let nrm = norm2(vx.as_ref(), pulled.as_ref()).unwrap();
    for (ours, name) in [(&nrm.x, "X_n"), (&nrm.y, "Y_n")] {
        let reference = mat(&em_file, name);
        let mut worst = 0.0f64;
        for j in 0..3 {
            for i in 0..reference.nrows() {
                worst = worst.max((ours[(i, j)] - reference[(i, j)]).abs());
            }
        }
        eprintln!("norm2 {name}: max abs {worst:.3e} (tol 1e-5)");
        assert!(worst <= 1e-5, "{name} max abs {worst}");
    }
    // The transforms invert exactly.
    let back = nrm.x_transform.invert(nrm.x.as_ref());
    let err = rel_fro(&back, &vx);
    assert!(err <= 1e-12, "inverse transform rel {err}");
}
