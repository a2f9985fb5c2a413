//! Block orthogonalization for the Krylov eigensolver ([`super::eigen`]): a new block
//! against the basis (classical Gram-Schmidt, twice when DGKS asks), then within itself
//! (Cholesky QR twice, column-wise Gram-Schmidt where the block is ill-conditioned or
//! rank-deficient). Everything but the breakdown path is BLAS-3.

use faer::{Mat, MatMut, MatRef, Par};

use crate::linalg::{add_ab, at_b};

/// Deterministic Gaussian samples (SplitMix64 + Box-Muller), so a seed fixes the result.
pub(super) struct Rng(pub(super) u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    pub(super) fn gaussian(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

fn col_norm(x: MatRef<'_, f64>, c: usize) -> f64 {
    x.col(c).iter().map(|v| v * v).sum::<f64>().sqrt()
}

/// Orthogonalizes the columns of `w: [n, b]` against the orthonormal `basis: [n, j]` and
/// returns the coefficients `h: [j, b]` such that `w_in = basis h + w_out`.
///
/// Classical Gram-Schmidt with a second pass when any column lost more than `1/sqrt(2)` of
/// its norm in the first (the DGKS criterion: one pass is then not enough to reach
/// orthogonality to working precision, two always are).
pub(super) fn project_out(
    basis: MatRef<'_, f64>,
    mut w: MatMut<'_, f64>,
    par: Par,
) -> (Mat<f64>, usize) {
    let (j, b) = (basis.ncols(), w.ncols());
    let mut h = Mat::<f64>::zeros(j, b);
    if j == 0 {
        return (h, 0);
    }
    let parallel = !matches!(par, Par::Seq);
    let norms_before: Vec<f64> = (0..b).map(|c| col_norm(w.as_ref(), c)).collect();
    h.copy_from(at_b(basis, w.as_ref(), parallel));
    add_ab(w.as_mut(), basis, h.as_ref(), -1.0, parallel);
    let needs_second =
        (0..b).any(|c| col_norm(w.as_ref(), c) < std::f64::consts::FRAC_1_SQRT_2 * norms_before[c]);
    if needs_second {
        let h2 = at_b(basis, w.as_ref(), parallel);
        add_ab(w.as_mut(), basis, h2.as_ref(), -1.0, parallel);
        for c in 0..b {
            for r in 0..j {
                h[(r, c)] += h2[(r, c)];
            }
        }
    }
    (h, 1 + usize::from(needs_second))
}

/// Orthonormalizes `w: [n, b]` in place (it is already orthogonal to `basis`), returning the
/// upper-triangular `R: [b, b]` with `w_in = w_out R`.
///
/// Well-conditioned blocks (every step but a breakdown) take two Cholesky-QR passes: the
/// `b x b` Gram matrix by one GEMM, its Cholesky factor `R1`, `w <- w R1^{-1}`, and again;
/// `R = R2 R1`. Two passes reach working-precision orthogonality for condition numbers up to
/// `u^{-1/2}` (Yamamoto et al. 2015); the first pass is only accepted when its pivots show a
/// condition number far below that. Otherwise, and for rank-deficient blocks, column-wise
/// Gram-Schmidt ([`orthonormalize_block_columns`]). Cost: `4 n b^2` flops in GEMMs.
pub(super) fn orthonormalize_block(
    basis: MatRef<'_, f64>,
    mut w: MatMut<'_, f64>,
    rng: &mut Rng,
    breakdowns: &mut usize,
    par: Par,
) -> Mat<f64> {
    let parallel = !matches!(par, Par::Seq);
    if let Some(r1) = cholesky_qr_pass(w.as_mut(), parallel, 1e-5)
        && let Some(r2) = cholesky_qr_pass(w.as_mut(), parallel, 0.5)
    {
        let b = r1.nrows();
        return Mat::from_fn(b, b, |r, c| (r..=c).map(|q| r2[(r, q)] * r1[(q, c)]).sum());
    }
    orthonormalize_block_columns(basis, w, rng, breakdowns, par)
}

/// One Cholesky-QR pass on `w: [n, b]`: `G = w^T w = R^T R`, `w <- w R^{-1}`; returns `R`.
/// `None` (and `w` untouched) when a pivot is below `min_pivot_ratio` times the largest
/// column norm, i.e. the block is too ill-conditioned for the Gram matrix to be trusted.
fn cholesky_qr_pass(
    mut w: MatMut<'_, f64>,
    parallel: bool,
    min_pivot_ratio: f64,
) -> Option<Mat<f64>> {
    let b = w.ncols();
    let g = at_b(w.as_ref(), w.as_ref(), parallel);
    let scale = (0..b).map(|c| g[(c, c)]).fold(0.0, f64::max).sqrt();
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    // Upper-triangular R with R^T R = G (column by column).
    let mut r = Mat::<f64>::zeros(b, b);
    for c in 0..b {
        for q in 0..=c {
            let dot: f64 = (0..q).map(|t| r[(t, q)] * r[(t, c)]).sum();
            let v = g[(q, c)] - dot;
            if q == c {
                if v.is_nan() || v <= 0.0 || v.sqrt() < min_pivot_ratio * scale {
                    return None;
                }
                r[(c, c)] = v.sqrt();
            } else {
                r[(q, c)] = v / r[(q, q)];
            }
        }
    }
    // R^{-1}, upper triangular, by back substitution on the identity.
    let mut r_inv = Mat::<f64>::zeros(b, b);
    for c in 0..b {
        r_inv[(c, c)] = 1.0 / r[(c, c)];
        for q in (0..c).rev() {
            let s: f64 = (q + 1..=c).map(|t| r[(q, t)] * r_inv[(t, c)]).sum();
            r_inv[(q, c)] = -s / r[(q, q)];
        }
    }
    let mut out = Mat::<f64>::zeros(w.nrows(), b);
    add_ab(out.as_mut(), w.as_ref(), r_inv.as_ref(), 1.0, parallel);
    w.copy_from(out.as_ref());
    Some(r)
}

/// Column-wise Gram-Schmidt (two passes per column) of `w: [n, b]`, already orthogonal to
/// `basis`, returning `R: [b, b]` with `w_in = w_out R`. A column that is numerically dependent
/// (breakdown: the Krylov space hit an invariant subspace) is replaced by a random unit vector
/// orthogonal to everything, with a zero column in `R`.
fn orthonormalize_block_columns(
    basis: MatRef<'_, f64>,
    mut w: MatMut<'_, f64>,
    rng: &mut Rng,
    breakdowns: &mut usize,
    par: Par,
) -> Mat<f64> {
    let (n, b) = (w.nrows(), w.ncols());
    let mut r = Mat::<f64>::zeros(b, b);
    let scale = (0..b)
        .map(|c| col_norm(w.as_ref(), c))
        .fold(0.0, f64::max)
        .max(f64::MIN_POSITIVE);
    for c in 0..b {
        for _pass in 0..2 {
            for q in 0..c {
                let d: f64 = (0..n).map(|i| w[(i, q)] * w[(i, c)]).sum();
                r[(q, c)] += d;
                for i in 0..n {
                    let wq = w[(i, q)];
                    w[(i, c)] -= d * wq;
                }
            }
        }
        let nrm = col_norm(w.as_ref(), c);
        if nrm > 1e-10 * scale {
            r[(c, c)] = nrm;
            for i in 0..n {
                w[(i, c)] /= nrm;
            }
        } else {
            *breakdowns += 1;
            for q in 0..c {
                r[(q, c)] = 0.0;
            }
            let mut fresh = Mat::<f64>::from_fn(n, 1, |_, _| rng.gaussian());
            project_out(basis, fresh.as_mut(), par);
            project_out(basis, fresh.as_mut(), par);
            project_out(w.as_ref().subcols(0, c), fresh.as_mut(), par);
            let f = col_norm(fresh.as_ref(), 0);
            for i in 0..n {
                w[(i, c)] = fresh[(i, 0)] / f;
            }
        }
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_abs_offset_from_identity(w: MatRef<'_, f64>) -> f64 {
        let g = w.transpose() * w;
        let mut worst = 0.0f64;
        for c in 0..g.ncols() {
            for r in 0..g.nrows() {
                let d = g[(r, c)] - if r == c { 1.0 } else { 0.0 };
                worst = worst.max(d.abs());
            }
        }
        worst
    }

    fn max_abs_diff(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
        let mut worst = 0.0f64;
        for c in 0..a.ncols() {
            for r in 0..a.nrows() {
                worst = worst.max((a[(r, c)] - b[(r, c)]).abs());
            }
        }
        worst
    }

    #[test]
    fn cholesky_qr_orthonormalizes_and_reconstructs_a_well_conditioned_block() {
        let mut rng = Rng(7);
        // Columns of very different norms and a strong correlation between two of them.
        let mut w = Mat::<f64>::from_fn(3000, 8, |_, c| rng.gaussian() * (1.0 + c as f64 * 10.0));
        for r in 0..3000 {
            w[(r, 1)] += 3.0 * w[(r, 0)];
        }
        let w_in = w.clone();
        let mut breakdowns = 0;
        let empty = Mat::<f64>::zeros(3000, 0);
        let r = orthonormalize_block(
            empty.as_ref(),
            w.as_mut(),
            &mut rng,
            &mut breakdowns,
            Par::Seq,
        );
        assert_eq!(breakdowns, 0);
        assert!(max_abs_offset_from_identity(w.as_ref()) < 1e-13);
        let rebuilt = &w * &r;
        assert!(max_abs_diff(rebuilt.as_ref(), w_in.as_ref()) < 1e-10 * 80.0);
        for c in 0..8 {
            for q in c + 1..8 {
                assert_eq!(r[(q, c)], 0.0, "R is upper triangular");
            }
        }
    }

    #[test]
    fn a_rank_deficient_block_falls_back_and_is_refilled_orthogonally() {
        let mut rng = Rng(11);
        let basis_raw = Mat::<f64>::from_fn(500, 4, |_, _| rng.gaussian());
        let mut basis = basis_raw.clone();
        let mut b0 = 0;
        let empty = Mat::<f64>::zeros(500, 0);
        orthonormalize_block(empty.as_ref(), basis.as_mut(), &mut rng, &mut b0, Par::Seq);
        // Column 2 is a copy of column 0: the Gram matrix is singular.
        let mut w = Mat::<f64>::from_fn(500, 4, |_, _| rng.gaussian());
        for r in 0..500 {
            w[(r, 2)] = w[(r, 0)];
        }
        project_out(basis.as_ref(), w.as_mut(), Par::Seq);
        project_out(basis.as_ref(), w.as_mut(), Par::Seq);
        let mut breakdowns = 0;
        let r = orthonormalize_block(
            basis.as_ref(),
            w.as_mut(),
            &mut rng,
            &mut breakdowns,
            Par::Seq,
        );
        assert_eq!(breakdowns, 1);
        assert_eq!(r[(2, 2)], 0.0);
        assert!(max_abs_offset_from_identity(w.as_ref()) < 1e-12);
        let cross = basis.transpose() * &w;
        assert!(max_abs_diff(cross.as_ref(), Mat::<f64>::zeros(4, 4).as_ref()) < 1e-12);
    }
}
