//! PDC EM on synthetic data (no fixtures): outlier detection (AUROC of the posteriors) and
//! deformation recovery on meshes with their own eigenbasis, plus the AUROC helper.

use faer::Mat;
use pdcmatch::pdc::{EmParams, EmStart, PdcError, norm2, pdc_em, pdc_em_from};
use pdcmatch::spectral::eigen::{EigenParams, Eigenbasis, eigenbasis};
use pdcmatch::spectral::laplacian::{cotan_laplacian, lumped_mass};
use pdcmatch::stats::auroc;
use pdcmatch::{CancelFlag, TriMesh, shapes};

/// SplitMix64: a tiny seeded generator, enough for reproducible test data.
struct Rng(u64);
impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

fn basis(mesh: &TriMesh, k: usize) -> Eigenbasis {
    let l = cotan_laplacian(mesh).unwrap();
    let mass = lumped_mass(mesh);
    let params = EigenParams {
        k,
        ..EigenParams::default()
    };
    eigenbasis(&l, &mass, &params, &CancelFlag::new()).unwrap()
}

fn positions(mesh: &TriMesh) -> Mat<f64> {
    Mat::from_fn(mesh.n_vertices(), 3, |i, j| mesh.positions[i][j])
}

/// Replaces the targets of a seeded random `fraction` of the rows by other rows' targets.
/// Returns the scrambled target and the inlier labels.
fn scramble(y: &Mat<f64>, fraction: f64, seed: u64) -> (Mat<f64>, Vec<bool>) {
    let n = y.nrows();
    let mut rng = Rng(seed);
    let mut inlier = vec![true; n];
    let mut out = y.clone();
    let mut order: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        order.swap(i, rng.below(i + 1));
    }
    for &i in &order[..(fraction * n as f64).round() as usize] {
        let mut j = rng.below(n);
        while j == i {
            j = rng.below(n);
        }
        for c in 0..3 {
            out[(i, c)] = y[(j, c)];
        }
        inlier[i] = false;
    }
    (out, inlier)
}

fn mean_dist(a: &Mat<f64>, b: &Mat<f64>, rows: &[bool]) -> f64 {
    let (mut s, mut m) = (0.0, 0usize);
    for i in 0..a.nrows() {
        if rows[i] {
            s += (0..3)
                .map(|c| (a[(i, c)] - b[(i, c)]).powi(2))
                .sum::<f64>()
                .sqrt();
            m += 1;
        }
    }
    s / m as f64
}

/// Runs the pipeline's steps (norm2, EM) on a scrambled pair and returns (AUROC, residual ratio
/// on the inliers after / before the EM, passes).
fn outlier_case(mesh: &TriMesh, target: &Mat<f64>, eb: &Eigenbasis, seed: u64) -> (f64, f64) {
    let (y_scr, inlier) = scramble(target, 0.2, seed);
    let nrm = norm2(positions(mesh).as_ref(), y_scr.as_ref()).unwrap();
    let res = pdc_em(
        nrm.x.as_ref(),
        nrm.y.as_ref(),
        eb.evecs.as_ref(),
        &eb.evals,
        &EmParams::default(),
        &CancelFlag::new(),
    )
    .unwrap();
    let auc = auroc(&res.posteriors, &inlier);
    let before = mean_dist(&nrm.x, &nrm.y, &inlier);
    let after = mean_dist(&res.deformed, &nrm.y, &inlier);
    let outlier: Vec<bool> = inlier.iter().map(|b| !b).collect();
    let p_in = mean_where(&res.posteriors, &inlier);
    let p_out = mean_where(&res.posteriors, &outlier);
    eprintln!(
        "n = {}, k = {}: {} passes ({:?}), AUROC {auc:.4}, inlier residual {before:.4e} -> \
         {after:.4e} (ratio {:.4}), mean p inliers {p_in:.3}, outliers {p_out:.3}, gamma {:.3}",
        mesh.n_vertices(),
        eb.k(),
        res.passes,
        res.stop,
        after / before,
        res.gamma
    );
    assert!(res.deformed.as_ref().is_all_finite());
    (auc, after / before)
}

fn mean_where(v: &[f64], mask: &[bool]) -> f64 {
    let sel: Vec<f64> = v
        .iter()
        .zip(mask)
        .filter(|(_, m)| **m)
        .map(|(x, _)| *x)
        .collect();
    sel.iter().sum::<f64>() / sel.len() as f64
}

/// Icosphere (2562 vertices, k = 60) displaced by a seeded combination of eigenvectors 4..16:
/// after norm2 the target is exactly `X + U W` for some W on the inliers (the sphere's
/// coordinates are themselves eigenvectors 1..3, the centring is eigenvector 0).
#[test]
fn recovers_spectral_displacement_and_flags_scrambled_matches() {
    let mesh = shapes::icosphere(4, 1.0);
    let eb = basis(&mesh, 60);
    let n = mesh.n_vertices();
    let mut rng = Rng(7);
    let mut y = positions(&mesh);
    for j in 4..16 {
        let c: Vec<f64> = (0..3).map(|_| 0.25 * (rng.uniform() - 0.5)).collect();
        for i in 0..n {
            for (d, cd) in c.iter().enumerate() {
                y[(i, d)] += cd * eb.evecs[(i, j)];
            }
        }
    }
    let (auc, ratio) = outlier_case(&mesh, &y, &eb, 11);
    assert!(auc >= 0.95, "AUROC {auc} < 0.95");
    assert!(ratio <= 1e-3, "inlier residual ratio {ratio} > 1e-3");
}

/// Torus (2048 vertices, k = 80) bent by `shapes::bend`: smooth but not exactly in the basis.
#[test]
fn recovers_bend_and_flags_scrambled_matches() {
    let mesh = shapes::torus(64, 32, 1.0, 0.35);
    let eb = basis(&mesh, 80);
    let target = positions(&shapes::bend(&mesh, 0.8));
    let (auc, ratio) = outlier_case(&mesh, &target, &eb, 5);
    assert!(auc >= 0.95, "AUROC {auc} < 0.95");
    assert!(ratio <= 0.02, "inlier residual ratio {ratio} > 0.02");
}

/// A warm start at the cold EM's own fixed point converges in fewer passes to the same
/// deformation and posteriors; a start at `s2 = 0` runs no pass and keeps its displacement.
#[test]
fn warm_start_at_the_fixed_point_converges_faster_to_it() {
    let mesh = shapes::torus(64, 32, 1.0, 0.35);
    let eb = basis(&mesh, 80);
    let (y, inlier) = scramble(&positions(&shapes::bend(&mesh, 0.8)), 0.2, 5);
    let nrm = norm2(positions(&mesh).as_ref(), y.as_ref()).unwrap();
    let run = |start: Option<EmStart<'_>>| {
        pdc_em_from(
            nrm.x.as_ref(),
            nrm.y.as_ref(),
            eb.evecs.as_ref(),
            &eb.evals,
            &EmParams::default(),
            start,
            &CancelFlag::new(),
        )
    };
    let cold = run(None).unwrap();
    let displacement = &cold.deformed - &nrm.x;
    let warm = run(Some(EmStart {
        displacement: displacement.as_ref(),
        sigma2: cold.sigma2,
        gamma: cold.gamma,
    }))
    .unwrap();
    eprintln!("passes: cold {}, warm {}", cold.passes, warm.passes);
    assert!(
        warm.passes < cold.passes,
        "{} vs {}",
        warm.passes,
        cold.passes
    );
    let moved = (0..nrm.x.nrows())
        .map(|i| {
            (0..3)
                .map(|c| (warm.deformed[(i, c)] - cold.deformed[(i, c)]).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .fold(0.0, f64::max);
    // Normalized units: the shape's RMS radius is 1.
    assert!(
        moved < 1e-2,
        "warm deformation differs from cold by up to {moved}"
    );
    assert!(auroc(&warm.posteriors, &inlier) >= 0.95);

    let frozen = run(Some(EmStart {
        displacement: displacement.as_ref(),
        sigma2: 0.0,
        gamma: 0.5,
    }))
    .unwrap();
    assert_eq!(frozen.passes, 0);
    assert!((&frozen.deformed - &cold.deformed).norm_max() < 1e-12);

    let short = Mat::<f64>::zeros(nrm.x.nrows() - 1, 3);
    let bad_shape = run(Some(EmStart {
        displacement: short.as_ref(),
        sigma2: 1e-3,
        gamma: 0.9,
    }));
    assert!(
        matches!(bad_shape, Err(PdcError::ShapeMismatch(_))),
        "{bad_shape:?}"
    );
    for (sigma2, gamma) in [(-1.0, 0.9), (f64::NAN, 0.9), (1e-3, 1.0), (1e-3, 0.0)] {
        let e = run(Some(EmStart {
            displacement: displacement.as_ref(),
            sigma2,
            gamma,
        }));
        assert!(
            matches!(e, Err(PdcError::InvalidParams(_))),
            "{sigma2} {gamma}: {e:?}"
        );
    }
}

#[test]
fn auroc_known_values() {
    // Perfect, reversed, all tied, and a hand-checked mixed case (3 of 4 pairs ordered).
    assert_eq!(
        auroc(&[0.1, 0.2, 0.8, 0.9], &[false, false, true, true]),
        1.0
    );
    assert_eq!(
        auroc(&[0.9, 0.8, 0.2, 0.1], &[false, false, true, true]),
        0.0
    );
    assert_eq!(auroc(&[0.5; 4], &[false, true, false, true]), 0.5);
    assert_eq!(
        auroc(&[0.1, 0.4, 0.35, 0.8], &[false, false, true, true]),
        0.75
    );
    // One tie across classes counts one half: pairs (p=0.5 vs n=0.5) = 0.5, (0.5 vs 0.1) = 1.
    assert_eq!(auroc(&[0.5, 0.5, 0.1], &[true, false, false]), 0.75);
    assert!(auroc(&[0.1, 0.2], &[true, true]).is_nan());
    assert!(auroc(&[0.1], &[true, false]).is_nan());
    assert!(auroc(&[f64::NAN, 0.2], &[true, false]).is_nan());
}
