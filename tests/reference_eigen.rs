//! Eigenbasis parity with the reference fixtures (scipy `eigsh` in float64 on the same mesh).
//! Tolerances from ../shared/reference/README.md section 3.

mod common;

use common::{fixture_mesh, read_tensor, shape_file, shared_dir};
use pdcmatch::CancelFlag;
use pdcmatch::spectral::eigen::{EigenParams, eigenbasis};
use pdcmatch::spectral::laplacian::{cotan_laplacian, lumped_mass};

#[test]
fn eigenpairs_match_reference_fixtures() {
    let Some(shared) = shared_dir("eigenpairs_match_reference_fixtures") else {
        return;
    };
    for shape in ["tr_reg_080", "tr_reg_081"] {
        let mesh = fixture_mesh(&shared, shape);
        let n = mesh.n_vertices();
        let l = cotan_laplacian(&mesh).unwrap();
        let mass = lumped_mass(&mesh);
        let basis = eigenbasis(&l, &mass, &EigenParams::default(), &CancelFlag::new()).unwrap();
        let ref_evals = read_tensor(&shape_file(&shared, shape, "evals"), "evals").f64;
        let ref_evecs = read_tensor(&shape_file(&shared, shape, "evecs"), "evecs");
        assert_eq!(ref_evecs.shape, vec![n, 200]);
        let k = 200;

        // Eigenvalues: evals[0] abs <= 1e-7, the rest relative <= 1e-5 (README), we ask 1e-6.
        assert!(
            (basis.evals[0] - ref_evals[0]).abs() <= 1e-7,
            "{shape}: evals[0]"
        );
        let worst = (1..k)
            .map(|i| ((basis.evals[i] - ref_evals[i]) / ref_evals[i]).abs())
            .fold(0.0, f64::max);
        eprintln!(
            "{shape}: max rel eigenvalue difference {worst:.2e}, max residual {:.2e}",
            basis.max_residual()
        );
        assert!(worst <= 1e-6, "{shape}: eigenvalue rel diff {worst}");

        // Eigenvectors: sign-aligned column error where the eigenvalue is isolated (relative gap
        // >= 1e-3 to both neighbours), subspace residual ||(I - V V^T M) phi_ref||_M otherwise.
        let ref_col =
            |c: usize| -> Vec<f64> { (0..n).map(|i| ref_evecs.f64[i * 200 + c]).collect() };
        let (mut worst_col, mut worst_sub) = (0.0f64, 0.0f64);
        for c in 0..k - 1 {
            let phi = ref_col(c);
            let gap_lo = if c == 0 {
                f64::INFINITY
            } else {
                (ref_evals[c] - ref_evals[c - 1]) / ref_evals[c]
            };
            let gap_hi = (ref_evals[c + 1] - ref_evals[c]) / ref_evals[c].max(1e-12);
            // Coefficients of phi_ref in our basis: V^T M phi.
            let coef: Vec<f64> = (0..k)
                .map(|q| (0..n).map(|i| basis.evecs_t_mass[(q, i)] * phi[i]).sum())
                .collect();
            let sub2: f64 = (0..n)
                .map(|i| {
                    let proj: f64 = (0..k).map(|q| basis.evecs[(i, q)] * coef[q]).sum();
                    mass[i] * (phi[i] - proj).powi(2)
                })
                .sum();
            worst_sub = worst_sub.max(sub2.sqrt());
            if gap_lo.min(gap_hi) >= 1e-3 {
                let s = coef[c].signum();
                let (mut num, mut den) = (0.0, 0.0);
                for (i, p) in phi.iter().enumerate() {
                    num += (s * basis.evecs[(i, c)] - p).powi(2);
                    den += p * p;
                }
                worst_col = worst_col.max((num / den).sqrt());
            }
        }
        eprintln!(
            "{shape}: worst sign-aligned column rel L2 {worst_col:.2e}, worst subspace residual {worst_sub:.2e}"
        );
        assert!(worst_col <= 1e-4, "{shape}: column error {worst_col}");
        assert!(worst_sub <= 1e-3, "{shape}: subspace residual {worst_sub}");
    }
}
