//! WKS parity with the reference fixtures, and WKS/HKS properties on analytic shapes.

mod common;

use std::time::Instant;

use common::{read_tensor, shape_file, shared_dir};
use faer::{Mat, Side};
use pdcmatch::shapes;
use pdcmatch::spectral::SpectralError;
use pdcmatch::spectral::descriptors::{HksParams, WksParams, hks, hks_auto, wks, wks_autoscale};
use pdcmatch::spectral::laplacian::{cotan_laplacian, lumped_mass};

/// Deterministic pseudo-random signs (splitmix64), so no rand dependency is needed.
fn random_signs(k: usize, seed: u64) -> Vec<f64> {
    let mut x = seed;
    (0..k)
        .map(|_| {
            x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = x;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            if (z ^ (z >> 31)) & 1 == 0 { 1.0 } else { -1.0 }
        })
        .collect()
}

fn flip_columns(evecs: &Mat<f64>, signs: &[f64]) -> Mat<f64> {
    Mat::from_fn(evecs.nrows(), evecs.ncols(), |i, j| {
        signs[j] * evecs[(i, j)]
    })
}

fn rel_frobenius(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    assert_eq!((a.nrows(), a.ncols()), (b.nrows(), b.ncols()));
    (a - b).norm_l2() / b.norm_l2()
}

fn max_abs_diff(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    let mut m = 0.0f64;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            m = m.max((a[(i, j)] - b[(i, j)]).abs());
        }
    }
    m
}

/// Dense generalized eigenbasis `L phi = lambda M phi` (M lumped), first `k` pairs; small meshes
/// only. Returns `(evals [k], evecs [n, k] M-orthonormal, mass [n])`.
fn dense_basis(mesh: &pdcmatch::TriMesh, k: usize) -> (Vec<f64>, Mat<f64>, Vec<f64>) {
    let l = cotan_laplacian(mesh).unwrap().to_dense();
    let m = lumped_mass(mesh);
    let n = m.len();
    let s: Vec<f64> = m.iter().map(|v| 1.0 / v.sqrt()).collect();
    let a = Mat::from_fn(n, n, |i, j| l[(i, j)] * s[i] * s[j]);
    let evd = a.self_adjoint_eigen(Side::Lower).unwrap();
    let vals: Vec<f64> = (0..k).map(|j| evd.S()[j].max(0.0)).collect();
    let u = evd.U();
    let phi = Mat::from_fn(n, k, |i, j| u[(i, j)] * s[i]);
    (vals, phi, m)
}

/// The SPEC section 2 formula as literal loops (no GEMM, no pre-divided filters).
fn wks_naive(evals: &[f64], evecs: &Mat<f64>, mass: &[f64], n_e: usize) -> Mat<f64> {
    let mut ev: Vec<f64> = evals.iter().map(|v| v.abs()).collect();
    ev.sort_by(f64::total_cmp);
    let (mut e_min, mut e_max) = (ev[1].ln(), ev[ev.len() - 1].ln());
    let sigma = 7.0 * (e_max - e_min) / n_e as f64;
    e_min += 2.0 * sigma;
    e_max -= 2.0 * sigma;
    let n = evecs.nrows();
    let mut out = Mat::<f64>::zeros(n, n_e);
    for t in 0..n_e {
        let e = e_min + (e_max - e_min) * t as f64 / (n_e - 1) as f64;
        let mut den = 0.0;
        let mut num = vec![0.0; n];
        for (k, &l) in evals.iter().enumerate() {
            if l <= 1e-5 {
                continue;
            }
            let c = (-(e - l.ln()).powi(2) / (2.0 * sigma * sigma)).exp();
            den += c;
            for (i, v) in num.iter_mut().enumerate() {
                *v += c * evecs[(i, k)].powi(2);
            }
        }
        let col: Vec<f64> = num.iter().map(|v| v / den).collect();
        let norm = col
            .iter()
            .zip(mass)
            .map(|(w, m)| m * w * w)
            .sum::<f64>()
            .sqrt();
        for i in 0..n {
            out[(i, t)] = col[i] / norm;
        }
    }
    out
}

struct FixtureShape {
    evals: Vec<f64>,
    evecs: Mat<f64>,
    mass: Vec<f64>,
    wks: Mat<f64>,
}

fn load_shape(shared: &std::path::Path, name: &str, k: usize) -> FixtureShape {
    let evals = read_tensor(&shape_file(shared, name, "evals"), "evals").f64;
    let ev = read_tensor(&shape_file(shared, name, "evecs"), "evecs");
    let (n, kk) = (ev.shape[0], ev.shape[1]);
    let evecs = Mat::from_fn(n, k, |i, j| ev.f64[i * kk + j]);
    let mass = read_tensor(&shape_file(shared, name, "mass"), "mass").f64;
    let w = read_tensor(&shape_file(shared, name, "wks"), "wks");
    let (wn, wt) = (w.shape[0], w.shape[1]);
    let wks = Mat::from_fn(wn, wt, |i, j| w.f64[i * wt + j]);
    FixtureShape {
        evals: evals[..k].to_vec(),
        evecs,
        mass,
        wks,
    }
}

#[test]
fn wks_matches_reference_fixture() {
    let Some(shared) = shared_dir("wks_matches_reference_fixture") else {
        return;
    };
    for name in ["tr_reg_080", "tr_reg_081"] {
        let s = load_shape(&shared, name, 128);
        let params = WksParams::default();
        let _ = wks(&s.evals, s.evecs.as_ref(), &s.mass, &params).unwrap(); // warm-up
        let t0 = Instant::now();
        let ours = wks(&s.evals, s.evecs.as_ref(), &s.mass, &params).unwrap();
        let dt = t0.elapsed();
        let rel = rel_frobenius(&ours, &s.wks);
        let max_abs = max_abs_diff(&ours, &s.wks);
        eprintln!(
            "WKS {name}: n={} rel Frobenius {rel:.3e} (tol 1e-5), max abs {max_abs:.3e}, {:.2} ms",
            s.evecs.nrows(),
            dt.as_secs_f64() * 1e3
        );
        assert!(rel <= 1e-5, "{name}: WKS rel Frobenius {rel:e} > 1e-5");

        let signs = random_signs(128, 7 + name.len() as u64);
        assert!(signs.iter().filter(|&&s| s < 0.0).count() > 30);
        let flipped = flip_columns(&s.evecs, &signs);
        let w2 = wks(&s.evals, flipped.as_ref(), &s.mass, &params).unwrap();
        let d = max_abs_diff(&w2, &ours);
        eprintln!("WKS {name}: sign-flip max abs change {d:.3e} (tol 1e-14)");
        assert!(d <= 1e-14);
    }
}

#[test]
fn wks_gemm_equals_literal_formula_on_icosphere() {
    let mesh = shapes::icosphere(3, 1.0);
    let (evals, evecs, mass) = dense_basis(&mesh, 60);
    let ours = wks(&evals, evecs.as_ref(), &mass, &WksParams::default()).unwrap();
    let naive = wks_naive(&evals, &evecs, &mass, 128);
    let rel = rel_frobenius(&ours, &naive);
    eprintln!("WKS vs literal loops (icosphere 642 v, k 60): rel {rel:.3e} (tol 1e-12)");
    assert!(rel <= 1e-12);
    // Every column has unit mass norm.
    for t in 0..ours.ncols() {
        let s: f64 = (0..ours.nrows())
            .map(|i| mass[i] * ours[(i, t)].powi(2))
            .sum();
        assert!((s - 1.0).abs() < 1e-12, "column {t}: mass norm^2 {s}");
    }
    let flipped = flip_columns(&evecs, &random_signs(60, 3));
    let w2 = wks(&evals, flipped.as_ref(), &mass, &WksParams::default()).unwrap();
    assert!(max_abs_diff(&w2, &ours) <= 1e-14);
}

#[test]
fn wks_autoscale_follows_spec() {
    let evals = [5e-5, 2.0, 3.0, 8.0, 20.0];
    let p = WksParams {
        n_energies: 64,
        ..WksParams::default()
    };
    let s = wks_autoscale(&evals, &p).unwrap();
    let sigma = 7.0 * (20f64.ln() - 2f64.ln()) / 64.0;
    assert!((s.sigma - sigma).abs() < 1e-15);
    assert!((s.log_energies[0] - (2f64.ln() + 2.0 * sigma)).abs() < 1e-14);
    assert!((s.log_energies[63] - (20f64.ln() - 2.0 * sigma)).abs() < 1e-14);
    // Unsorted and negative-noise input is sorted by absolute value first.
    let s2 = wks_autoscale(&[20.0, 3.0, -5e-5, 8.0, 2.0], &p).unwrap();
    assert_eq!(s, s2);
}

#[test]
fn wks_edge_cases_are_typed_errors_or_zeros() {
    let evecs = Mat::from_fn(4, 3, |i, j| ((i + 1) * (j + 2)) as f64 * 0.1);
    let mass = [0.25; 4];
    let p = WksParams::default();
    let invalid =
        |r: Result<Mat<f64>, SpectralError>| matches!(r, Err(SpectralError::InvalidInput(_)));
    // k < 2.
    let one = Mat::from_fn(4, 1, |_, _| 1.0);
    assert!(invalid(wks(&[1.0], one.as_ref(), &mass, &p)));
    // All eigenvalues at or below the threshold (autoscale range is fine, nothing kept).
    assert!(invalid(wks(&[1e-9, 2e-6, 1e-5], evecs.as_ref(), &mass, &p)));
    // Degenerate range and zero second eigenvalue.
    assert!(invalid(wks(&[0.0, 1.0, 1.0], evecs.as_ref(), &mass, &p)));
    assert!(invalid(wks(&[0.0, 0.0, 1.0], evecs.as_ref(), &mass, &p)));
    // Shape mismatches and non-finite input.
    assert!(invalid(wks(&[0.0, 1.0], evecs.as_ref(), &mass, &p)));
    assert!(invalid(wks(
        &[0.0, 1.0, 2.0],
        evecs.as_ref(),
        &mass[..3],
        &p
    )));
    assert!(invalid(wks(
        &[0.0, f64::NAN, 2.0],
        evecs.as_ref(),
        &mass,
        &p
    )));
    let zero_e = WksParams {
        n_energies: 0,
        ..WksParams::default()
    };
    assert!(invalid(wks(
        &[0.0, 1.0, 2.0],
        evecs.as_ref(),
        &mass,
        &zero_e
    )));
    // Eigenvectors that vanish everywhere: zero columns, not NaN.
    let zeros = Mat::<f64>::zeros(4, 3);
    let w = wks(&[0.0, 1.0, 2.0], zeros.as_ref(), &mass, &p).unwrap();
    assert_eq!((w.nrows(), w.ncols()), (4, 128));
    assert!((0..128).all(|t| (0..4).all(|i| w[(i, t)] == 0.0)));
    // A valid tiny case is finite.
    let w = wks(&[0.0, 1.0, 2.0], evecs.as_ref(), &mass, &p).unwrap();
    assert!((0..128).all(|t| (0..4).all(|i| w[(i, t)].is_finite())));
}

#[test]
fn hks_sign_invariant_symmetric_on_sphere_and_decreasing() {
    let mesh = shapes::icosphere(3, 1.0);
    // k = 49 is exactly the spherical-harmonic shells l = 0..6, over which sum phi^2 is constant.
    let (evals, evecs, mass) = dense_basis(&mesh, 49);
    let gap = evals[49 - 1] / evals[49 - 2];
    assert!(gap < 1.05, "shell l = 6 should end at k = 49 (ratio {gap})");
    let times = HksParams::default().times(&evals).unwrap();
    assert_eq!(times.len(), 16);
    assert!(times.windows(2).all(|w| w[0] < w[1]));
    let lam_max = evals[48];
    assert!((times[0] - 4.0 * std::f64::consts::LN_10 / lam_max).abs() < 1e-12 * times[0]);

    let h = hks(&evals, evecs.as_ref(), None, &times).unwrap();
    let mut worst = 0.0f64;
    for t in 0..h.ncols() {
        let col: Vec<f64> = (0..h.nrows()).map(|i| h[(i, t)]).collect();
        let mean = col.iter().sum::<f64>() / col.len() as f64;
        let spread = col.iter().map(|v| (v - mean).abs()).fold(0.0, f64::max) / mean;
        worst = worst.max(spread);
    }
    eprintln!(
        "HKS icosphere(3): max relative deviation from the column mean {worst:.3e} (tol 1e-2)"
    );
    assert!(worst <= 1e-2);
    for i in 0..h.nrows() {
        for t in 1..h.ncols() {
            assert!(
                h[(i, t)] < h[(i, t - 1)],
                "HKS not decreasing at vertex {i}, t {t}"
            );
        }
    }
    let flipped = flip_columns(&evecs, &random_signs(49, 11));
    let h2 = hks(&evals, flipped.as_ref(), None, &times).unwrap();
    assert!(max_abs_diff(&h2, &h) <= 1e-14);

    // Scalings: heat-trace-scaled columns integrate to 1; mass-normalized have unit mass norm.
    let scaled = hks_auto(
        &evals,
        evecs.as_ref(),
        None,
        &HksParams {
            heat_trace_scaled: true,
            ..HksParams::default()
        },
    )
    .unwrap();
    for t in 0..scaled.ncols() {
        let integral: f64 = (0..scaled.nrows()).map(|i| mass[i] * scaled[(i, t)]).sum();
        assert!(
            (integral - 1.0).abs() < 1e-10,
            "scaled HKS integral {integral}"
        );
    }
    let normed = hks(&evals, evecs.as_ref(), Some(&mass), &times).unwrap();
    for t in 0..normed.ncols() {
        let s: f64 = (0..normed.nrows())
            .map(|i| mass[i] * normed[(i, t)].powi(2))
            .sum();
        assert!((s - 1.0).abs() < 1e-12);
    }
    let needs_mass = HksParams {
        mass_normalize: true,
        ..HksParams::default()
    };
    assert!(hks_auto(&evals, evecs.as_ref(), None, &needs_mass).is_err());
    assert!(hks(&evals, evecs.as_ref(), None, &[-1.0]).is_err());
    assert!(HksParams::default().times(&[1.0]).is_err());
}

#[test]
fn hks_is_not_constant_on_a_torus() {
    // Guards the sphere test against a descriptor that is constant everywhere: on a torus the
    // inner and outer equators differ.
    let mesh = shapes::torus(24, 12, 1.0, 0.4);
    let (evals, evecs, _) = dense_basis(&mesh, 40);
    let times = HksParams::default().times(&evals).unwrap();
    let h = hks(&evals, evecs.as_ref(), None, &times).unwrap();
    let (outer, inner) = (0, 6); // j = 0: outer equator, j = n_minor / 2: inner
    let rel = (h[(inner, 0)] - h[(outer, 0)]).abs() / h[(outer, 0)];
    assert!(
        rel > 1e-2,
        "torus HKS inner/outer relative difference {rel}"
    );
}
