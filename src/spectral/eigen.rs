//! The lowest Laplace-Beltrami eigenpairs: `(L + eps I) phi = lambda M phi` by block
//! shift-invert Lanczos with thick restarts on a sparse Cholesky factor.
//!
//! With `A = L + eps I + sigma M` (SPD for `sigma > 0`) the operator
//! `C = M^{1/2} A^{-1} M^{1/2}` is symmetric with eigenvalues `theta = 1 / (lambda + sigma)`:
//! the largest `theta` are the smallest `lambda`, and `phi = M^{-1/2} y` for an eigenvector `y`
//! of `C`, so Euclidean-orthonormal `y` give M-orthonormal `phi`.
//!
//! The Krylov basis grows a block of `b` vectors at a time. Every new block is orthogonalized
//! twice against the whole basis through GEMM (classical Gram-Schmidt, twice is enough), which
//! keeps the dominant cost in BLAS-3 instead of the column-by-column Gram-Schmidt that makes
//! faer's built-in solver slow. When the basis is full, the Rayleigh-Ritz step keeps the best
//! `p` Ritz vectors plus the residual block (a thick restart, Wu & Simon 2000) and goes on.
//! Rank-deficient blocks (an invariant subspace was found) are refilled with seeded random
//! vectors, so breakdown never stops the iteration early.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par, Side};

use super::SpectralError;
use super::block_gram_schmidt::{Rng, orthonormalize_block, project_out};
use super::cholesky::SpdFactor;
use crate::cancel::CancelFlag;
use faer::sparse::{SparseColMat, Triplet};

/// Eigenpairs per shape unless a caller asks otherwise (the reference's k): the one default of
/// every command, the service and the trainer.
pub const DEFAULT_K: usize = 200;

/// Parameters of [`eigenbasis`]. Defaults reproduce the reference: k = [`DEFAULT_K`],
/// `eps = 1e-8`.
#[derive(Clone, Debug)]
pub struct EigenParams {
    /// Number of eigenpairs (lowest first).
    pub k: usize,
    /// The reference's diagonal regularization: the problem is `(L + eps I) phi = lambda M phi`.
    pub diag_eps: f64,
    /// Shift-invert pole relative to the spectrum's scale: `sigma = shift / total_mass`.
    /// Any small positive value gives the same eigenpairs; it only keeps `A` positive definite.
    pub shift: f64,
    /// Vectors added to the Krylov basis per step.
    pub block_size: usize,
    /// Krylov basis size; `None` picks `max(2k, k + 64) + 48` rounded up to a block multiple
    /// (k = 200: 448; with restarts that keep k Ritz vectors and a third of the slack, one
    /// restart is enough for most benchmark shapes, where 400 took two or three).
    pub basis_size: Option<usize>,
    /// Convergence: Ritz residual `||C y - theta y|| <= tol * theta`.
    pub tol: f64,
    /// Cap on thick restarts; exceeding it returns [`SpectralError::NotConverged`].
    pub max_restarts: usize,
    /// Seed of the random start block (deterministic results for a given seed).
    pub seed: u64,
    /// Threads for GEMM and solves (1 = sequential; 0 = rayon's global pool).
    pub threads: usize,
}

impl Default for EigenParams {
    fn default() -> Self {
        Self {
            k: DEFAULT_K,
            diag_eps: 1e-8,
            shift: 1e-2,
            block_size: 8,
            basis_size: None,
            tol: 1e-9,
            max_restarts: 60,
            seed: 0x5EED_0FE1_6E00,
            threads: 1,
        }
    }
}

impl EigenParams {
    /// The Krylov basis size asked for: `basis_size`, or the default `max(2k, k + 64) + 48`
    /// (before rounding to a block multiple and capping at the problem size).
    pub fn resolved_basis_size(&self) -> usize {
        self.basis_size
            .unwrap_or((2 * self.k).max(self.k + 64) + 48)
    }
}

/// Diagnostics of one solve.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct EigenStats {
    pub restarts: usize,
    /// Columns passed through `A^{-1}` (operator applications).
    pub operator_applies: usize,
    pub basis_size: usize,
    pub block_size: usize,
    /// Vertices with at least one incident face (the others are excluded from the problem).
    pub active_vertices: usize,
    pub breakdowns: usize,
    /// Gram-Schmidt passes over the whole basis (one per block step, two when DGKS asks).
    pub full_orthogonalization_passes: usize,
    /// Wall time in the shift-invert solves, the Gram-Schmidt passes and the Rayleigh-Ritz
    /// steps (projected eigenproblem and Ritz vectors), in milliseconds.
    pub solve_ms: f64,
    pub orthogonalize_ms: f64,
    pub rayleigh_ritz_ms: f64,
}

/// The lowest `k` eigenpairs of `(L + eps I) phi = lambda M phi`.
#[derive(Clone, Debug)]
pub struct Eigenbasis {
    /// `[k]`, ascending, clipped at 0.
    pub evals: Vec<f64>,
    /// `[n_vertices, k]`, M-orthonormal columns; rows of unreferenced vertices are 0.
    pub evecs: Mat<f64>,
    /// `[k, n_vertices]`: `evecs^T M`, the M-pseudo-inverse used to project functions.
    pub evecs_t_mass: Mat<f64>,
    /// `[k]`: `||(L + eps I) phi - lambda M phi||_{M^-1} / (lambda + sigma)` per eigenpair.
    pub residuals: Vec<f64>,
    pub stats: EigenStats,
}

impl Eigenbasis {
    pub fn k(&self) -> usize {
        self.evals.len()
    }

    pub fn max_residual(&self) -> f64 {
        self.residuals.iter().copied().fold(0.0, f64::max)
    }

    /// The first `k` eigenpairs as a new basis (`k <= self.k()`).
    pub fn truncated(&self, k: usize) -> Eigenbasis {
        let k = k.min(self.k());
        Eigenbasis {
            evals: self.evals[..k].to_vec(),
            evecs: self.evecs.as_ref().subcols(0, k).to_owned(),
            evecs_t_mass: self.evecs_t_mass.as_ref().subrows(0, k).to_owned(),
            residuals: self.residuals[..k].to_vec(),
            stats: self.stats.clone(),
        }
    }
}

pub(crate) fn par_for(threads: usize) -> Par {
    match threads {
        1 => Par::Seq,
        0 => Par::rayon(0),
        t => Par::rayon(t),
    }
}

/// Computes the lowest `params.k` eigenpairs of `(L + eps I) phi = lambda M phi`.
///
/// `laplacian: [n, n]` symmetric PSD (e.g. [`super::laplacian::cotan_laplacian`]),
/// `mass: [n]` positive. Vertices whose Laplacian row is empty (no incident face) are left out
/// of the problem: their rows of `evecs` are 0, because an isolated vertex carries no surface
/// and would otherwise add a spurious eigenpair localized on it.
pub fn eigenbasis(
    laplacian: &SparseColMat<usize, f64>,
    mass: &[f64],
    params: &EigenParams,
    cancel: &CancelFlag,
) -> Result<Eigenbasis, SpectralError> {
    let n = mass.len();
    if laplacian.nrows() != n || laplacian.ncols() != n {
        return Err(SpectralError::InvalidInput(format!(
            "Laplacian is {}x{} but mass has {n} entries",
            laplacian.nrows(),
            laplacian.ncols()
        )));
    }
    if let Some(i) = mass.iter().position(|&m| !(m > 0.0 && m.is_finite())) {
        return Err(SpectralError::InvalidInput(format!(
            "mass[{i}] = {} is not positive and finite",
            mass[i]
        )));
    }
    let par = par_for(params.threads);

    // Active vertices: those with a structurally nonzero Laplacian column.
    let col_ptr = laplacian.symbolic().col_ptr();
    let active: Vec<usize> = (0..n).filter(|&j| col_ptr[j + 1] > col_ptr[j]).collect();
    let n_act = active.len();
    let k = params.k;
    if k == 0 || k > n_act {
        return Err(SpectralError::TooFewVertices {
            requested: k,
            available: n_act,
        });
    }
    let mut local = vec![usize::MAX; n];
    for (li, &g) in active.iter().enumerate() {
        local[g] = li;
    }
    let mass_act: Vec<f64> = active.iter().map(|&g| mass[g]).collect();
    let total_mass: f64 = mass_act.iter().sum();
    let sigma = params.shift / total_mass;

    // A = L + eps I + sigma M on the active vertices.
    let (row_idx, vals) = (laplacian.symbolic().row_idx(), laplacian.val());
    let mut trips = Vec::with_capacity(vals.len() + n_act);
    for (lj, &j) in active.iter().enumerate() {
        for idx in col_ptr[j]..col_ptr[j + 1] {
            let li = local[row_idx[idx]];
            if li != usize::MAX {
                trips.push(Triplet::new(li, lj, vals[idx]));
            }
        }
        trips.push(Triplet::new(lj, lj, params.diag_eps + sigma * mass_act[lj]));
    }
    let a = SparseColMat::try_new_from_triplets(n_act, n_act, &trips)
        .map_err(|e| SpectralError::InvalidInput(format!("shifted operator: {e:?}")))?;
    let factor = SpdFactor::new(&a, par)?;
    let sqrt_m: Vec<f64> = mass_act.iter().map(|m| m.sqrt()).collect();

    let op = ShiftInvert {
        factor: &factor,
        sqrt_m: &sqrt_m,
        par,
    };
    let (thetas, ritz, mut stats) = lanczos(&op, k, params, cancel)?;
    stats.active_vertices = n_act;

    // phi = M^{-1/2} y, lambda = 1/theta - sigma; thetas arrive in descending order.
    let mut evals = Vec::with_capacity(k);
    let mut evecs = Mat::<f64>::zeros(n, k);
    for c in 0..k {
        evals.push((1.0 / thetas[c] - sigma).max(0.0));
        for (li, &g) in active.iter().enumerate() {
            evecs[(g, c)] = ritz[(li, c)] / sqrt_m[li];
        }
    }
    drop(ritz);
    let mut evecs_t_mass = Mat::<f64>::zeros(k, n);
    for c in 0..k {
        for (g, &m) in mass.iter().enumerate() {
            evecs_t_mass[(c, g)] = evecs[(g, c)] * m;
        }
    }
    let residuals = residuals(
        laplacian,
        mass,
        params.diag_eps,
        sigma,
        &evals,
        evecs.as_ref(),
        par,
    );
    Ok(Eigenbasis {
        evals,
        evecs,
        evecs_t_mass,
        residuals,
        stats,
    })
}

/// `C = M^{1/2} A^{-1} M^{1/2}` applied to a block.
struct ShiftInvert<'a> {
    factor: &'a SpdFactor,
    sqrt_m: &'a [f64],
    par: Par,
}

impl ShiftInvert<'_> {
    fn n(&self) -> usize {
        self.sqrt_m.len()
    }

    fn apply_in_place(&self, mut x: MatMut<'_, f64>) {
        let scale = |x: &mut MatMut<'_, f64>| {
            for c in 0..x.ncols() {
                for (r, s) in self.sqrt_m.iter().enumerate() {
                    x[(r, c)] *= s;
                }
            }
        };
        scale(&mut x);
        self.factor.solve_in_place(x.as_mut(), self.par);
        scale(&mut x);
    }
}

/// Block thick-restart Lanczos for the `k` largest eigenvalues of the SPD operator `op`.
/// Returns `(theta [k] descending, y [n, k], stats)`.
fn lanczos(
    op: &ShiftInvert<'_>,
    k: usize,
    params: &EigenParams,
    cancel: &CancelFlag,
) -> Result<(Vec<f64>, Mat<f64>, EigenStats), SpectralError> {
    let n = op.n();
    let par = op.par;
    let b = params.block_size.clamp(1, n.max(1));
    let want_m = params.resolved_basis_size();
    // The basis needs room for k Ritz vectors, one block of slack and the residual block.
    let mut m = want_m.max(k + 2 * b).div_ceil(b) * b;
    if m + b > n {
        m = (n / b).saturating_sub(1) * b;
    }
    if m < k + b || m == 0 {
        // Tiny problem: a dense solve is exact and cheap.
        return dense_fallback(op, k);
    }
    let mut stats = EigenStats {
        basis_size: m,
        block_size: b,
        ..Default::default()
    };
    let mut rng = Rng(params.seed);
    let mut v = Mat::<f64>::zeros(n, m + b);
    let mut h = Mat::<f64>::zeros(m + b, m + b);

    // Start block: seeded Gaussian, orthonormalized.
    let mut start = Mat::<f64>::from_fn(n, b, |_, _| rng.gaussian());
    orthonormalize_block(
        v.as_ref().subcols(0, 0),
        start.as_mut(),
        &mut rng,
        &mut stats.breakdowns,
        par,
    );
    v.as_mut().subcols_mut(0, b).copy_from(start.as_ref());

    let mut j = 0; // columns [0, j) have their operator image in the decomposition
    let mut restart_col = 0; // first block after the last restart couples to all kept vectors
    for restart in 0..=params.max_restarts {
        while j < m {
            if cancel.is_cancelled() {
                return Err(SpectralError::Cancelled);
            }
            let t0 = std::time::Instant::now();
            let mut w = v.as_ref().subcols(j, b).to_owned();
            op.apply_in_place(w.as_mut());
            stats.operator_applies += b;
            let t1 = std::time::Instant::now();
            stats.solve_ms += (t1 - t0).as_secs_f64() * 1e3;
            // In exact arithmetic C Q only has components along the last two blocks, except
            // right after a (thick) restart, where it couples to every kept Ritz vector. So the
            // large components are removed against those few columns first; the full pass that
            // follows then only removes rounding-level drift and one pass suffices (DGKS).
            let local_start = if j == restart_col { 0 } else { j - b };
            let mut coef = Mat::<f64>::zeros(j + b, b);
            if local_start > 0 {
                let (local, _) = project_out(
                    v.as_ref().subcols(local_start, j + b - local_start),
                    w.as_mut(),
                    par,
                );
                coef.as_mut()
                    .subrows_mut(local_start, j + b - local_start)
                    .copy_from(local.as_ref());
            }
            let (full, passes) = project_out(v.as_ref().subcols(0, j + b), w.as_mut(), par);
            stats.full_orthogonalization_passes += passes;
            for c in 0..b {
                for r in 0..j + b {
                    coef[(r, c)] += full[(r, c)];
                }
            }
            for c in 0..b {
                for r in 0..j + b {
                    h[(r, j + c)] = coef[(r, c)];
                    h[(j + c, r)] = coef[(r, c)];
                }
            }
            let r_block = orthonormalize_block(
                v.as_ref().subcols(0, j + b),
                w.as_mut(),
                &mut rng,
                &mut stats.breakdowns,
                par,
            );
            v.as_mut().subcols_mut(j + b, b).copy_from(w.as_ref());
            stats.orthogonalize_ms += t1.elapsed().as_secs_f64() * 1e3;
            for c in 0..b {
                for r in 0..b {
                    h[(j + b + r, j + c)] = r_block[(r, c)];
                    h[(j + c, j + b + r)] = r_block[(r, c)];
                }
            }
            j += b;
        }

        // Rayleigh-Ritz on the m x m projection (symmetrized against rounding).
        let t_rr = std::time::Instant::now();
        let hm = Mat::<f64>::from_fn(m, m, |r, c| 0.5 * (h[(r, c)] + h[(c, r)]));
        let evd = hm
            .self_adjoint_eigen(Side::Lower)
            .map_err(|e| SpectralError::Factorization(format!("projected eigenproblem: {e:?}")))?;
        // faer sorts ascending; we want the largest theta first.
        let order: Vec<usize> = (0..m).rev().collect();
        let thetas: Vec<f64> = order.iter().map(|&i| evd.S()[i]).collect();
        let s = Mat::<f64>::from_fn(m, m, |r, c| evd.U()[(r, order[c])]);
        // Residual of Ritz pair i: || B s_i[m-b..m] || with B = h[m..m+b, m-b..m].
        let res_of = |i: usize| -> f64 {
            (0..b)
                .map(|r| {
                    (0..b)
                        .map(|c| h[(m + r, m - b + c)] * s[(m - b + c, i)])
                        .sum::<f64>()
                        .powi(2)
                })
                .sum::<f64>()
                .sqrt()
        };
        let converged = (0..k)
            .take_while(|&i| res_of(i) <= params.tol * thetas[i].abs())
            .count();
        stats.restarts = restart;
        if converged >= k {
            let y = ritz_vectors(v.as_ref().subcols(0, m), s.as_ref().subcols(0, k), par);
            stats.rayleigh_ritz_ms += t_rr.elapsed().as_secs_f64() * 1e3;
            return Ok((thetas[..k].to_vec(), y, stats));
        }
        if restart == params.max_restarts {
            return Err(SpectralError::NotConverged {
                converged,
                requested: k,
                iterations: restart,
            });
        }

        // Thick restart: keep p Ritz vectors (p = m - multiple of b, at least k + 1 slack): the
        // k wanted and a third of the rest, so a cycle adds about two thirds of the slack.
        let keep_target = (k + (m - k) / 3).max(converged + b).min(m - b);
        let p = m - (m - keep_target).div_ceil(b) * b;
        let coupling = Mat::<f64>::from_fn(b, p, |r, c| {
            (0..b)
                .map(|q| h[(m + r, m - b + q)] * s[(m - b + q, c)])
                .sum::<f64>()
        });
        let kept = ritz_vectors(v.as_ref().subcols(0, m), s.as_ref().subcols(0, p), par);
        v.as_mut().subcols_mut(0, p).copy_from(kept.as_ref());
        drop(kept);
        let residual_block = v.as_ref().subcols(m, b).to_owned();
        v.as_mut()
            .subcols_mut(p, b)
            .copy_from(residual_block.as_ref());
        h.fill(0.0);
        for c in 0..p {
            h[(c, c)] = thetas[c];
            for r in 0..b {
                h[(p + r, c)] = coupling[(r, c)];
                h[(c, p + r)] = coupling[(r, c)];
            }
        }
        j = p;
        restart_col = p;
        stats.rayleigh_ritz_ms += t_rr.elapsed().as_secs_f64() * 1e3;
    }
    unreachable!("the loop returns on its last iteration")
}

/// `basis s` for `basis: [n, m]`, `s: [m, p]`, computed in row blocks to bound the scratch.
fn ritz_vectors(basis: MatRef<'_, f64>, s: MatRef<'_, f64>, par: Par) -> Mat<f64> {
    let (n, p) = (basis.nrows(), s.ncols());
    let mut out = Mat::<f64>::zeros(n, p);
    const ROWS: usize = 4096;
    let mut r0 = 0;
    while r0 < n {
        let rows = ROWS.min(n - r0);
        matmul(
            out.as_mut().subrows_mut(r0, rows),
            Accum::Replace,
            basis.subrows(r0, rows),
            s,
            1.0,
            par,
        );
        r0 += rows;
    }
    out
}

/// Exact dense solve for problems too small for a Krylov basis (a few hundred vertices).
fn dense_fallback(
    op: &ShiftInvert<'_>,
    k: usize,
) -> Result<(Vec<f64>, Mat<f64>, EigenStats), SpectralError> {
    let n = op.n();
    let mut c = Mat::<f64>::identity(n, n);
    op.apply_in_place(c.as_mut());
    let sym = Mat::<f64>::from_fn(n, n, |r, q| 0.5 * (c[(r, q)] + c[(q, r)]));
    let evd = sym
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| SpectralError::Factorization(format!("dense eigenproblem: {e:?}")))?;
    let thetas = (0..k).map(|i| evd.S()[n - 1 - i]).collect();
    let y = Mat::<f64>::from_fn(n, k, |r, i| evd.U()[(r, n - 1 - i)]);
    let stats = EigenStats {
        operator_applies: n,
        ..Default::default()
    };
    Ok((thetas, y, stats))
}

/// Residual of each eigenpair in the shift-invert scale:
/// `||(L + eps I) phi - lambda M phi||_{M^{-1}} / (lambda + sigma)`. Scale-invariant, and
/// well defined for `lambda ~ 0` (a plain relative residual is not). Columns are independent,
/// so they run in parallel unless `par` is sequential (same values either way).
fn residuals(
    laplacian: &SparseColMat<usize, f64>,
    mass: &[f64],
    diag_eps: f64,
    sigma: f64,
    evals: &[f64],
    evecs: MatRef<'_, f64>,
    par: Par,
) -> Vec<f64> {
    use rayon::prelude::*;
    let n = mass.len();
    let residual = |c: usize| {
        let phi: Vec<f64> = evecs.col(c).iter().copied().collect();
        let mut lphi = vec![0.0; n];
        super::laplacian::sparse_matvec(laplacian, &phi, &mut lphi);
        let r2: f64 = (0..n)
            .map(|i| {
                let r = lphi[i] + diag_eps * phi[i] - evals[c] * mass[i] * phi[i];
                r * r / mass[i]
            })
            .sum();
        r2.sqrt() / (evals[c] + sigma)
    };
    if matches!(par, Par::Seq) {
        (0..evals.len()).map(residual).collect()
    } else {
        (0..evals.len()).into_par_iter().map(residual).collect()
    }
}
