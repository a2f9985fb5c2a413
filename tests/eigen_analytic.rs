//! The eigensolver against analytic spectra and invariances.

use pdcmatch::CancelFlag;
use pdcmatch::mesh::TriMesh;
use pdcmatch::shapes;
use pdcmatch::spectral::eigen::{EigenParams, Eigenbasis, eigenbasis};
use pdcmatch::spectral::laplacian::{cotan_laplacian, face_areas, lumped_mass};

fn solve(mesh: &TriMesh, k: usize) -> Eigenbasis {
    let l = cotan_laplacian(mesh).unwrap();
    let m = lumped_mass(mesh);
    let params = EigenParams {
        k,
        ..Default::default()
    };
    eigenbasis(&l, &m, &params, &CancelFlag::new()).unwrap()
}

fn unit_area(mesh: &TriMesh) -> TriMesh {
    let area: f64 = face_areas(mesh).iter().sum();
    shapes::scaled(mesh, 1.0 / area.sqrt())
}

#[test]
fn unit_area_sphere_spectrum_approaches_4pi_l_l_plus_1() {
    // Eigenvalues of the unit-area sphere: 4 pi l (l + 1) with multiplicity 2l + 1.
    let mut prev_err = f64::INFINITY;
    // Measured: max relative error 4.1e-2 (642 vertices), 1.1e-2 (2562); residuals ~1e-9.
    for (subdiv, bound) in [(3, 0.05), (4, 0.015)] {
        let mesh = unit_area(&shapes::icosphere(subdiv, 1.0));
        let basis = solve(&mesh, 36); // l = 0..5
        let mut expected = Vec::new();
        for l in 0..6usize {
            for _ in 0..(2 * l + 1) {
                expected.push(4.0 * std::f64::consts::PI * (l * (l + 1)) as f64);
            }
        }
        let err = basis
            .evals
            .iter()
            .zip(&expected)
            .skip(1)
            .map(|(a, e)| ((a - e) / e).abs())
            .fold(0.0, f64::max);
        eprintln!(
            "subdiv {subdiv}: max rel eigenvalue error {err:.3e}, max residual {:.2e}",
            basis.max_residual()
        );
        // lambda_0 is the 1e-8 diagonal regularization seen through the mass: ~1e-8 n / area.
        let n = mesh.n_vertices() as f64;
        assert!(basis.evals[0] < 2e-8 * n, "lambda_0 = {}", basis.evals[0]);
        assert!(err < bound, "subdiv {subdiv}: relative error {err}");
        assert!(err < prev_err, "error must decrease with refinement");
        assert!(basis.max_residual() < 1e-7);
        prev_err = err;
    }
}

#[test]
fn evecs_are_mass_orthonormal_and_evecs_t_mass_is_consistent() {
    let mesh = unit_area(&shapes::torus(60, 24, 1.0, 0.4));
    let basis = solve(&mesh, 100);
    let m = lumped_mass(&mesh);
    let k = basis.k();
    let mut max_dev: f64 = 0.0;
    for a in 0..k {
        for b in 0..k {
            let g: f64 = (0..m.len())
                .map(|i| basis.evecs[(i, a)] * m[i] * basis.evecs[(i, b)])
                .sum();
            max_dev = max_dev.max((g - if a == b { 1.0 } else { 0.0 }).abs());
            let alt: f64 = (0..m.len())
                .map(|i| basis.evecs_t_mass[(a, i)] * basis.evecs[(i, b)])
                .sum();
            assert!((alt - g).abs() < 1e-12);
        }
    }
    assert!(max_dev < 1e-10, "max |Phi^T M Phi - I| = {max_dev}");
    assert!(basis.evals.windows(2).all(|w| w[0] <= w[1]));
    assert!(basis.max_residual() < 1e-7, "{}", basis.max_residual());
}

#[test]
fn flat_rectangle_has_the_neumann_spectrum() {
    // Neumann eigenvalues of a W x H rectangle: pi^2 (a^2 / W^2 + b^2 / H^2), a, b >= 0.
    let (w, h) = (1.0, 0.6);
    let mesh = shapes::grid(61, 37, w, h);
    let basis = solve(&mesh, 12);
    let mut expected: Vec<f64> = (0..8)
        .flat_map(|a| (0..8).map(move |b| (a as f64, b as f64)))
        .map(|(a, b)| std::f64::consts::PI.powi(2) * (a * a / (w * w) + b * b / (h * h)))
        .collect();
    expected.sort_by(f64::total_cmp);
    for i in 1..12 {
        let rel = (basis.evals[i] - expected[i]).abs() / expected[i];
        assert!(
            rel < 0.01,
            "eigenvalue {i}: {} vs {} (rel {rel:.3e})",
            basis.evals[i],
            expected[i]
        );
    }
}

#[test]
fn spectrum_is_invariant_to_rigid_motion_and_scales_as_inverse_area() {
    let mesh = shapes::torus(40, 16, 1.0, 0.3);
    let base = solve(&mesh, 30);
    let moved = solve(
        &shapes::rigid(&mesh, [1.0, 2.0, 0.5], 0.7, [3.0, -1.0, 2.0]),
        30,
    );
    let s = 2.5;
    let scaled = solve(&shapes::scaled(&mesh, s), 30);
    // The reference's `L + 1e-8 I` term is not scale-invariant: it shifts eigenvalues by about
    // 1e-8 n / area, i.e. ~1e-7 relative here; rigid motions change nothing beyond rounding.
    for i in 1..30 {
        let e = base.evals[i];
        assert!((moved.evals[i] - e).abs() <= 1e-9 * e, "rigid: {i}");
        assert!(
            (scaled.evals[i] * s * s - e).abs() <= 1e-6 * e,
            "scale: {i}"
        );
    }
}

#[test]
fn same_seed_gives_bit_identical_results() {
    let mesh = shapes::icosphere(3, 1.0);
    let a = solve(&mesh, 40);
    let b = solve(&mesh, 40);
    assert_eq!(a.evals, b.evals);
    assert_eq!(a.evecs, b.evecs);
}

#[test]
fn isolated_vertices_get_zero_rows_and_do_not_add_eigenpairs() {
    let mesh = shapes::icosphere(3, 1.0);
    let reference = solve(&mesh, 20);
    let mut with_iso = mesh.clone();
    with_iso.positions.push([4.0, 0.0, 0.0]);
    let basis = solve(&with_iso, 20);
    let last = with_iso.n_vertices() - 1;
    assert!((0..20).all(|c| basis.evecs[(last, c)] == 0.0));
    for i in 1..20 {
        // The extra vertex changes the mean mass (the 1e-8 floor), nothing else.
        let rel = (basis.evals[i] - reference.evals[i]).abs() / reference.evals[i];
        assert!(rel < 1e-6, "{i}: {rel}");
    }
}

#[test]
fn several_components_give_one_zero_eigenvalue_each() {
    let zoo = shapes::zoo();
    let (_, two) = zoo
        .iter()
        .find(|(name, _)| *name == "two_components")
        .unwrap();
    let basis = solve(two, 10);
    assert!(
        basis.evals[0] < 1e-4 && basis.evals[1] < 1e-4,
        "{:?}",
        &basis.evals[..3]
    );
    assert!(basis.evals[2] > 1e-2, "{:?}", &basis.evals[..3]);
}

#[test]
fn every_zoo_mesh_gets_a_finite_basis() {
    for (name, mesh) in shapes::zoo() {
        let k = 10.min(mesh.n_vertices() - 1);
        let basis = solve(&mesh, k);
        assert!(basis.evals.iter().all(|e| e.is_finite()), "{name}");
        assert!(
            basis
                .evecs
                .col_iter()
                .all(|c| c.iter().all(|v| v.is_finite())),
            "{name}"
        );
        // Slivers (aspect 1e7) make the M^{-1}-weighted residual rounding-dominated on their
        // tiny-mass vertices; everything else converges to ~1e-8.
        let bound = if name == "slivers" { 1e-2 } else { 1e-6 };
        assert!(
            basis.max_residual() < bound,
            "{name}: residual {}",
            basis.max_residual()
        );
    }
}

#[test]
fn cancellation_stops_the_solver() {
    let mesh = shapes::icosphere(4, 1.0);
    let l = cotan_laplacian(&mesh).unwrap();
    let m = lumped_mass(&mesh);
    let cancel = CancelFlag::new();
    cancel.cancel();
    let params = EigenParams {
        k: 50,
        ..Default::default()
    };
    let err = eigenbasis(&l, &m, &params, &cancel).unwrap_err();
    assert_eq!(err, pdcmatch::spectral::SpectralError::Cancelled);
}

#[test]
fn too_many_eigenpairs_is_a_typed_error() {
    let mesh = shapes::icosphere(0, 1.0);
    let l = cotan_laplacian(&mesh).unwrap();
    let m = lumped_mass(&mesh);
    let params = EigenParams {
        k: 13,
        ..Default::default()
    };
    assert!(matches!(
        eigenbasis(&l, &m, &params, &CancelFlag::new()),
        Err(pdcmatch::spectral::SpectralError::TooFewVertices {
            requested: 13,
            available: 12
        })
    ));
}
