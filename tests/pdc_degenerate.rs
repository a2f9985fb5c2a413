//! PDC EM on degenerate and invalid inputs, the deform loss by hand, and the EM's timing at the
//! reference size (n = 5000, k = 200).

use std::time::Instant;

use faer::Mat;
use pdcmatch::pdc::{
    DeformLossKind, EmParams, GramPrecision, PdcError, StopReason, deform_loss, norm2,
    normalize_points, pdc_em,
};
use pdcmatch::spectral::eigen::{EigenParams, Eigenbasis, eigenbasis};
use pdcmatch::spectral::laplacian::{cotan_laplacian, lumped_mass};
use pdcmatch::{CancelFlag, shapes};

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [-0.5, 0.5).
    fn centred(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    }
}

/// A 162-vertex icosphere (normalized) with a 20-eigenpair basis.
fn small_case() -> (Mat<f64>, Eigenbasis) {
    let mesh = shapes::icosphere(2, 1.0);
    let l = cotan_laplacian(&mesh).unwrap();
    let mass = lumped_mass(&mesh);
    let params = EigenParams {
        k: 20,
        ..EigenParams::default()
    };
    let eb = eigenbasis(&l, &mass, &params, &CancelFlag::new()).unwrap();
    let x = Mat::from_fn(mesh.n_vertices(), 3, |i, j| mesh.positions[i][j]);
    (normalize_points(x.as_ref()).unwrap().0, eb)
}

fn run(x: &Mat<f64>, y: &Mat<f64>, eb: &Eigenbasis) -> Result<pdcmatch::pdc::EmResult, PdcError> {
    pdc_em(
        x.as_ref(),
        y.as_ref(),
        eb.evecs.as_ref(),
        &eb.evals,
        &EmParams::default(),
        &CancelFlag::new(),
    )
}

#[test]
fn identical_inputs_stop_at_once_without_nan() {
    let (x, eb) = small_case();
    let res = run(&x, &x, &eb).unwrap();
    assert_eq!(res.passes, 0);
    assert_eq!(res.stop, StopReason::SigmaCollapsed);
    assert_eq!(res.sigma2, 0.0);
    assert!(res.posteriors.iter().all(|&p| p == 1.0));
    assert!(res.w.as_ref().is_all_finite() && res.w.norm_l2() == 0.0);
    assert_eq!(res.deformed, x);
    let l = deform_loss(
        res.deformed.as_ref(),
        x.as_ref(),
        &res.posteriors,
        DeformLossKind::Full,
        2.0,
    )
    .unwrap();
    assert_eq!(l, 0.0);
}

#[test]
fn all_scrambled_stays_finite() {
    let (x, eb) = small_case();
    let n = x.nrows();
    // Every target is another vertex's position (a derangement by a fixed shift).
    let y = Mat::from_fn(n, 3, |i, j| x[((i * 37 + 11) % n, j)]);
    assert!((0..n).all(|i| (i * 37 + 11) % n != i));
    let res = run(&x, &y, &eb).unwrap();
    let mean_p = res.posteriors.iter().sum::<f64>() / n as f64;
    eprintln!(
        "all scrambled: {} passes ({:?}), mean p {mean_p:.3}, gamma {:.3}, s2 {:.3e}",
        res.passes, res.stop, res.gamma, res.sigma2
    );
    assert!(res.passes >= 1);
    assert!(res.deformed.as_ref().is_all_finite() && res.sigma2.is_finite());
    assert!(res.posteriors.iter().all(|p| (1e-5..=1.0).contains(p)));
    assert!((0.05..=0.95).contains(&res.gamma));
    for t in [&res.trace.energy, &res.trace.sigma2_in, &res.trace.tecr] {
        assert!(t.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn far_outliers_underflow_to_zero_posteriors_not_nan() {
    // One target 1e6 away: e^{-r/2s2} underflows; the posterior must be the floor, not NaN.
    let (x, eb) = small_case();
    let mut y = x.clone();
    for i in 0..x.nrows() {
        y[(i, 0)] += 0.01 * (i as f64 / x.nrows() as f64);
    }
    y[(5, 2)] = 1e6;
    let res = run(&x, &y, &eb).unwrap();
    assert!(res.deformed.as_ref().is_all_finite());
    assert_eq!(res.posteriors[5], 1e-5, "far outlier posterior");
    assert!(res.trace.energy_get_p.iter().all(|e| e.is_finite()));
}

#[test]
fn invalid_inputs_are_typed_errors() {
    let (x, eb) = small_case();
    let n = x.nrows();
    let y = Mat::from_fn(n, 3, |i, j| x[(i, j)] * 1.1);
    let cancel = CancelFlag::new();
    let p = EmParams::default();
    let (u, ev) = (eb.evecs.as_ref(), &eb.evals[..]);

    let mut bad = x.clone();
    bad[(3, 1)] = f64::NAN;
    let e = pdc_em(bad.as_ref(), y.as_ref(), u, ev, &p, &cancel);
    assert!(matches!(e, Err(PdcError::NonFinite(_))), "{e:?}");
    let e = pdc_em(x.as_ref(), bad.as_ref(), u, ev, &p, &cancel);
    assert!(matches!(e, Err(PdcError::NonFinite(_))), "{e:?}");
    let mut bad_ev = ev.to_vec();
    bad_ev[2] = f64::INFINITY;
    let e = pdc_em(x.as_ref(), y.as_ref(), u, &bad_ev, &p, &cancel);
    assert!(matches!(e, Err(PdcError::NonFinite(_))), "{e:?}");

    let short = y.as_ref().subrows(0, n - 1);
    let e = pdc_em(x.as_ref(), short, u, ev, &p, &cancel);
    assert!(matches!(e, Err(PdcError::ShapeMismatch(_))), "{e:?}");
    let e = pdc_em(x.as_ref(), y.as_ref(), u, &ev[..19], &p, &cancel);
    assert!(matches!(e, Err(PdcError::ShapeMismatch(_))), "{e:?}");
    let e = pdc_em(x.as_ref(), y.as_ref(), u.subrows(0, n - 1), ev, &p, &cancel);
    assert!(matches!(e, Err(PdcError::ShapeMismatch(_))), "{e:?}");

    let bad_p = EmParams {
        gamma: 1.0,
        ..EmParams::default()
    };
    let e = pdc_em(x.as_ref(), y.as_ref(), u, ev, &bad_p, &cancel);
    assert!(matches!(e, Err(PdcError::InvalidParams(_))), "{e:?}");

    cancel.cancel();
    let e = pdc_em(x.as_ref(), y.as_ref(), u, ev, &p, &cancel);
    assert_eq!(e.unwrap_err(), PdcError::Cancelled);

    let e = norm2(x.as_ref(), Mat::<f64>::zeros(4, 3).as_ref());
    assert!(matches!(e, Err(PdcError::Degenerate(_))), "{e:?}");
    let e = deform_loss(x.as_ref(), y.as_ref(), &[1.0; 3], DeformLossKind::Full, 2.0);
    assert!(matches!(e, Err(PdcError::ShapeMismatch(_))), "{e:?}");
}

#[test]
fn duplicated_basis_column_is_solved_by_the_fallback() {
    // Two identical columns with a zero eigenvalue make U^T P U + lambda s2 K exactly singular.
    let (x, eb) = small_case();
    let n = x.nrows();
    let y = Mat::from_fn(n, 3, |i, j| x[(i, j)] + 0.05 * eb.evecs[(i, 4)]);
    let k = eb.k();
    // [U | U_0] with the constant mode unregularized in both copies.
    let u2 = Mat::from_fn(n, k + 1, |i, j| eb.evecs[(i, if j == k { 0 } else { j })]);
    let mut ev = eb.evals.clone();
    ev[0] = 0.0;
    let mut ev2 = ev.clone();
    ev2.push(0.0);
    let params = EmParams::default();
    let cancel = CancelFlag::new();
    let res = pdc_em(x.as_ref(), y.as_ref(), u2.as_ref(), &ev2, &params, &cancel)
        .expect("fallback solves the singular system");
    let plain = pdc_em(
        x.as_ref(),
        y.as_ref(),
        eb.evecs.as_ref(),
        &ev,
        &params,
        &cancel,
    )
    .unwrap();
    let diff = (&res.deformed - &plain.deformed).norm_l2() / (&plain.deformed - &x).norm_l2();
    eprintln!(
        "duplicated column: {} ridge passes of {}, U W rel diff to the plain basis {diff:.2e}",
        res.ridge_passes, res.passes
    );
    assert!(res.deformed.as_ref().is_all_finite());
    assert!(diff <= 1e-3, "deformation changed by {diff}");
}

#[test]
fn deform_loss_by_hand() {
    // Distances 3 and 0 (3-4-5 is 5), posteriors 0.5 and 1: D = 0.5 * 5 = 2.5,
    // (n - sum P) / sum P = 0.5 / 1.5.
    let a = Mat::from_fn(2, 3, |i, j| [[3.0, 4.0, 0.0], [1.0, 1.0, 1.0]][i][j]);
    let b = Mat::from_fn(2, 3, |i, j| [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]][i][j]);
    let p = [0.5, 1.0];
    let full = deform_loss(a.as_ref(), b.as_ref(), &p, DeformLossKind::Full, 2.0).unwrap();
    let nop = deform_loss(a.as_ref(), b.as_ref(), &p, DeformLossKind::NoP, 2.0).unwrap();
    let noo = deform_loss(a.as_ref(), b.as_ref(), &p, DeformLossKind::NoOutlier, 2.0).unwrap();
    assert!((full - 2.0 * 2.5 / 3.0).abs() < 1e-14, "{full}");
    assert!((nop - 5.0).abs() < 1e-14, "{nop}");
    assert!((noo - 2.0 / 3.0).abs() < 1e-14, "{noo}");
}

/// CPU time of the calling thread in ms (Linux `schedstat`), to separate our cost from the
/// time other processes on a shared machine take from us. `None` elsewhere.
fn thread_cpu_ms() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = s.split_whitespace().next()?.parse().ok()?;
    Some(ns * 1e-6)
}

/// Prints the EM's cost at the reference size; asserts only a loose bound (shared CI machine).
#[test]
fn timing_n5000_k200() {
    let (n, k) = (5000, 200);
    let mut rng = Rng(3);
    // A random basis of the right scale (M-orthonormal with mass ~ 1/n: entries ~ sqrt(n)).
    let u = Mat::from_fn(n, k, |_, _| rng.centred() * (12.0 * n as f64).sqrt() / 10.0);
    let evals: Vec<f64> = (0..k).map(|j| 0.05 * j as f64).collect();
    let x = Mat::from_fn(n, 3, |_, _| rng.centred());
    let w_true = Mat::from_fn(k, 3, |j, _| rng.centred() * 0.02 / (1.0 + j as f64));
    // Small noise keeps s2 away from the 1e-8 floor, so the loop runs all 19 passes.
    let mut y = &x + &u * &w_true + Mat::from_fn(n, 3, |_, _| 1e-2 * rng.centred());
    for i in (0..n).step_by(5) {
        for j in 0..3 {
            y[(i, j)] = rng.centred();
        }
    }
    let nrm = norm2(x.as_ref(), y.as_ref()).unwrap();
    let modes = [
        (1, GramPrecision::F64),
        (0, GramPrecision::F64),
        (1, GramPrecision::F32),
        (0, GramPrecision::F32),
    ];
    for (threads, gram_precision) in modes {
        // ecr = 0 forces all 19 passes.
        let params = EmParams {
            ecr: 0.0,
            threads,
            gram_precision,
            ..EmParams::default()
        };
        let (mut best, mut best_cpu) = (f64::INFINITY, f64::INFINITY);
        let mut passes = 0;
        for _ in 0..5 {
            let c0 = thread_cpu_ms();
            let t = Instant::now();
            let res = pdc_em(
                nrm.x.as_ref(),
                nrm.y.as_ref(),
                u.as_ref(),
                &evals,
                &params,
                &CancelFlag::new(),
            )
            .unwrap();
            best = best.min(t.elapsed().as_secs_f64() * 1e3);
            if let (Some(a), Some(b)) = (c0, thread_cpu_ms()) {
                best_cpu = best_cpu.min(b - a);
            }
            passes = res.passes;
        }
        eprintln!(
            "EM n = {n}, k = {k}, threads = {threads}, {gram_precision:?} Gram: best of 5 = {best:.1} ms for {passes} \
             passes ({:.2} ms/pass); calling thread's CPU time {best_cpu:.1} ms",
            best / passes as f64
        );
        assert_eq!(passes, 19);
        assert!(best < 5000.0, "EM took {best} ms");
    }
}
