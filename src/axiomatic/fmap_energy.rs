//! A functional map from descriptors with descriptor commutativity and an orientation term,
//! solved exactly as one linear least-squares problem in `vec(C)`.
//!
//! `C = fmap_target_from_source: [k_t, k_s]` minimizes
//!
//! ```text
//! w_descr  ||C A - B||^2            / tau_descr    descriptor preservation
//! + w_mask   sum_ij D_ij C_ij^2       / tau_mask     spectral regularizer (resolvent mask)
//! + w_comm   sum_f ||C X_f - Y_f C||^2 / tau_comm     descriptor commutativity
//! + w_orient sum_f ||C O^s_f - O^t_f C||^2 / tau_orient orientation preservation
//! ```
//!
//! where each `tau` is the term's expected value for a random orthogonal `C` (`Taus` below, pyFM's canonical scales), so
//! unit weights balance the terms whatever the descriptors and operators.
//!
//! with `A = Phi_s^+ F_s`, `B = Phi_t^+ F_t` (spectral descriptors), `X_f = Phi^+ diag(f) Phi`
//! (multiplication by descriptor f) and `O_f = Phi^+ <n x grad f, grad .> Phi` (the operator
//! `g -> <n x grad f, grad g>`, which changes sign under orientation reversal). WKS alone cannot
//! tell a left hand from a right hand; the orientation term can, because it uses the surface
//! normal. Every term is quadratic in `C`, so the minimizer solves `H vec(C) = r` with a
//! `(k_s k_t)^2` SPD `H` built from Kronecker products: exact, deterministic, and fast for the
//! small `k` (~30) this stage uses (ZoomOut then grows the basis).

use faer::linalg::matmul::matmul;
use faer::linalg::solvers::Solve;
use faer::{Accum, Mat, MatRef, Par, Side};

use crate::fmap::resolvent_mask;
use crate::matcher::MatchError;
use crate::prepare::PreparedShape;

/// Term weights of the energy (each term is normalized to unit scale first, see module doc).
#[derive(Clone, Debug)]
pub struct OrientedFmapParams {
    /// Basis size of the initial map (both shapes).
    pub k: usize,
    /// Use every `descriptor_stride`-th WKS channel as a descriptor.
    pub descriptor_stride: usize,
    pub w_descr: f64,
    pub w_mask: f64,
    pub w_comm: f64,
    pub w_orient: f64,
    /// Resolvent mask exponent (the reference's 0.5).
    pub mask_gamma: f64,
}

impl Default for OrientedFmapParams {
    fn default() -> Self {
        Self {
            k: 30,
            descriptor_stride: 4,
            w_descr: 1.0,
            w_mask: 1e-1,
            w_comm: 1.0,
            w_orient: 1.0,
            mask_gamma: 0.5,
        }
    }
}

/// Per-shape reduced operators for [`oriented_fmap`]: `[k, p]` spectral descriptors and, per
/// descriptor, the `[k, k]` multiplication and orientation operators.
#[derive(Debug)]
pub struct ReducedOperators {
    /// The basis size and descriptor stride they were built with.
    pub k: usize,
    pub descriptor_stride: usize,
    pub spectral_descr: Mat<f64>,
    pub multiplication: Vec<Mat<f64>>,
    pub orientation: Vec<Mat<f64>>,
}

/// Heap bytes of the [`ReducedOperators`] this method will memoize in `shape` at the default
/// parameters (`k^2` per descriptor for the multiplication and orientation operators, plus the
/// `[k, n_descriptors]` spectral descriptors); 0 for a shape without gradient operators, which
/// the method refuses. The service's cache weighs shapes with it before any match ran.
pub fn memo_bytes(shape: &PreparedShape) -> u64 {
    if shape.gradients.is_none() {
        return 0;
    }
    let params = OrientedFmapParams::default();
    let k = params.k.min(shape.basis.k()) as u64;
    let nf = shape.wks.ncols().div_ceil(params.descriptor_stride.max(1)) as u64;
    8 * (k * k * 2 * nf + k * nf)
}

/// `y = G x` for a CSR `g: [n, n]` and dense `x: [n, k]`.
fn csr_times(g: &faer::sparse::SparseRowMat<usize, f64>, x: MatRef<'_, f64>) -> Mat<f64> {
    let (n, k) = (g.nrows(), x.ncols());
    let sym = g.symbolic();
    let (row_ptr, col_idx, vals) = (sym.row_ptr(), sym.col_idx(), g.val());
    let mut y = Mat::<f64>::zeros(n, k);
    for c in 0..k {
        let xc = x.col(c);
        for r in 0..n {
            let mut acc = 0.0;
            for idx in row_ptr[r]..row_ptr[r + 1] {
                acc += vals[idx] * xc[col_idx[idx]];
            }
            y[(r, c)] = acc;
        }
    }
    y
}

/// The reduced operators of `shape` for `params`: the ones memoized in the shape when they were
/// built with the same basis size and stride, else built now (and memoized if none were).
pub fn shape_operators(
    shape: &PreparedShape,
    params: &OrientedFmapParams,
) -> Result<std::sync::Arc<ReducedOperators>, MatchError> {
    let k = params.k.min(shape.basis.k());
    let stride = params.descriptor_stride.max(1);
    if let Some(ops) = shape.memo.get::<ReducedOperators>()
        && ops.k == k
        && ops.descriptor_stride == stride
    {
        return Ok(ops);
    }
    let ops = std::sync::Arc::new(reduced_operators(shape, params)?);
    // Another thread may have stored one meanwhile (the same computation); a stored one of
    // other parameters stays and this call's is used once.
    let stored = shape.memo.get_or_insert(ops.clone());
    if stored.k == k && stored.descriptor_stride == stride {
        Ok(stored)
    } else {
        Ok(ops)
    }
}

/// Builds the reduced operators of `shape` for the first `k` eigenpairs.
pub fn reduced_operators(
    shape: &PreparedShape,
    params: &OrientedFmapParams,
) -> Result<ReducedOperators, MatchError> {
    let k = params.k.min(shape.basis.k());
    let n = shape.n_vertices();
    let phi = shape.basis.evecs.as_ref().subcols(0, k);
    let phi_t_m = shape.basis.evecs_t_mass.as_ref().subrows(0, k);
    let grads = shape.gradients.as_ref().ok_or_else(|| {
        MatchError::InvalidInput(
            "the oriented fmap needs gradient operators (prepare with gradients)".into(),
        )
    })?;
    let stride = params.descriptor_stride.max(1);
    let descr_cols: Vec<usize> = (0..shape.wks.ncols()).step_by(stride).collect();
    let descr = Mat::<f64>::from_fn(n, descr_cols.len(), |r, c| shape.wks[(r, descr_cols[c])]);
    let mut spectral_descr = Mat::<f64>::zeros(k, descr.ncols());
    matmul(
        spectral_descr.as_mut(),
        Accum::Replace,
        phi_t_m,
        descr.as_ref(),
        1.0,
        Par::Seq,
    );

    // Gradients of the basis functions and of the descriptors, per vertex in its frame.
    let gx_phi = csr_times(&grads.grad_x, phi);
    let gy_phi = csr_times(&grads.grad_y, phi);
    let gx_f = csr_times(&grads.grad_x, descr.as_ref());
    let gy_f = csr_times(&grads.grad_y, descr.as_ref());

    // Per descriptor f: X_f = Phi^+ (f .* Phi) and O_f = Phi^+ <J grad f, grad Phi>, each one
    // [k, n] x [n, k] GEMM on a reused [n, k] integrand (in cache, unlike all descriptors'
    // integrands side by side, which are [n, nf k] = 38 MB at 5k vertices).
    let nf = descr.ncols();
    let mut integrand = Mat::<f64>::zeros(n, k);
    let mut multiplication = Vec::with_capacity(nf);
    let mut orientation = Vec::with_capacity(nf);
    for f in 0..nf {
        let (df, gxf, gyf) = (descr.col(f), gx_f.col(f), gy_f.col(f));
        for c in 0..k {
            let (pc, out) = (phi.col(c), integrand.col_as_slice_mut(c));
            for (r, o) in out.iter_mut().enumerate() {
                *o = df[r] * pc[r];
            }
        }
        multiplication.push(phi_t_m * integrand.as_ref());
        for c in 0..k {
            let (gxc, gyc) = (gx_phi.col_as_slice(c), gy_phi.col_as_slice(c));
            let out = integrand.col_as_slice_mut(c);
            // <J grad f, grad phi_c>, J grad f = (-gy, gx) in the frame (b_x, b_y).
            for (r, o) in out.iter_mut().enumerate() {
                *o = -gyf[r] * gxc[r] + gxf[r] * gyc[r];
            }
        }
        orientation.push(phi_t_m * integrand.as_ref());
    }
    Ok(ReducedOperators {
        k,
        descriptor_stride: stride,
        spectral_descr,
        multiplication,
        orientation,
    })
}

fn fro2(m: MatRef<'_, f64>) -> f64 {
    m.col_iter()
        .map(|c| c.iter().map(|v| v * v).sum::<f64>())
        .sum()
}

/// Adds `w * (X X^T (x) I - X (x) Y - X^T (x) Y^T + I (x) Y^T Y)`, the normal matrix of
/// `||C X - Y C||^2`, to `h` (`vec(C)` column-major: index `i + j k_t` for `C[i, j]`).
#[cfg(test)]
fn add_commutativity(h: &mut Mat<f64>, x: MatRef<'_, f64>, y: MatRef<'_, f64>, w: f64) {
    let (ks, kt) = (x.nrows(), y.nrows());
    let xxt = x * x.transpose();
    let yty = y.transpose() * y;
    for j1 in 0..ks {
        for j2 in 0..ks {
            let (xx, x12, x21) = (xxt[(j1, j2)], x[(j1, j2)], x[(j2, j1)]);
            for i1 in 0..kt {
                let row = i1 + j1 * kt;
                for i2 in 0..kt {
                    let mut v = -x12 * y[(i1, i2)] - x21 * y[(i2, i1)];
                    if i1 == i2 {
                        v += xx;
                    }
                    if j1 == j2 {
                        v += yty[(i1, i2)];
                    }
                    h[(row, i2 + j2 * kt)] += w * v;
                }
            }
        }
    }
}

/// Natural scales of the energy terms: the expected value of each term for a random orthogonal
/// `C`, so that unit weights balance the terms whatever the descriptors and operators
/// (the "canonical taus" of pyFM). `p_eff = (tr G)^2 / ||G||^2` with `G = A^T A` (constant mode
/// excluded) estimates how many independent descriptors there are.
struct Taus {
    descr: f64,
    comm: f64,
    orient: f64,
}

fn effective_p(a: MatRef<'_, f64>) -> f64 {
    let f = a.subrows(1, a.nrows().saturating_sub(1));
    let g = f.transpose() * f;
    let tr: f64 = (0..g.nrows()).map(|i| g[(i, i)]).sum();
    let fro = fro2(g.as_ref());
    if fro > 0.0 { tr * tr / fro } else { 1.0 }
}

fn canonical_taus(
    source: &ReducedOperators,
    target: &ReducedOperators,
    ks: usize,
    kt: usize,
) -> Taus {
    let m = ks.min(kt) as f64;
    let (k1, k2) = (ks as f64, kt as f64);
    let p_eff = (0.5
        * (effective_p(source.spectral_descr.as_ref())
            + effective_p(target.spectral_descr.as_ref())))
    .max(1e-12);
    let guard = |v: f64| if v > 0.0 && v.is_finite() { v } else { 1.0 };
    let a = source.spectral_descr.as_ref();
    let descr = guard(m * fro2(a.subrows(1, a.nrows().saturating_sub(1))) / k1 / p_eff);
    let trace = |x: &Mat<f64>| (0..x.nrows()).map(|i| x[(i, i)]).sum::<f64>();
    let comm_total: f64 = source
        .multiplication
        .iter()
        .zip(&target.multiplication)
        .map(|(x, y)| k2 * fro2(x.as_ref()) + k1 * fro2(y.as_ref()) - 2.0 * trace(x) * trace(y))
        .sum();
    let orient_total: f64 = source
        .orientation
        .iter()
        .zip(&target.orientation)
        .map(|(x, y)| k2 * fro2(x.as_ref()) + k1 * fro2(y.as_ref()))
        .sum();
    Taus {
        descr,
        comm: guard(comm_total.max(0.0) * m / (k1 * k2) / p_eff),
        orient: guard(orient_total * m / (k1 * k2) / p_eff),
    }
}

/// One family of operator pairs `(X_f, Y_f)` (`[ks, ks]`, `[kt, kt]`) and its weight.
struct OperatorFamily<'a> {
    source: &'a [Mat<f64>],
    target: &'a [Mat<f64>],
    weight: f64,
}

/// `sum` over the families of `weight * sum_f` [`add_commutativity`]`(X_f, Y_f)`, at once.
/// The cross terms `sum_f w_f X_f (x) Y_f` are one GEMM of the stacked, weighted `vec(Y_f)`
/// and the stacked `vec(X_f)` (`[F, kt^2]^T x [F, ks^2]`) instead of F passes over the
/// `(ks kt)^2` matrix. Column `(j1, j2)` of that product is the `[kt, kt]` block
/// `sum_f w_f X_f[j1, j2] Y_f` of `h`, contiguous, so the assembly streams through both
/// matrices (a `[ks^2, kt^2]` layout reads them with a stride of `ks^2` doubles).
fn add_commutativity_sum(h: &mut Mat<f64>, families: &[OperatorFamily<'_>]) {
    let pairs: Vec<(&Mat<f64>, &Mat<f64>, f64)> = families
        .iter()
        .filter(|fam| fam.weight != 0.0)
        .flat_map(|fam| {
            fam.source
                .iter()
                .zip(fam.target)
                .map(move |(x, y)| (x, y, fam.weight))
        })
        .collect();
    let Some(&(x0, y0, _)) = pairs.first() else {
        return;
    };
    let (ks, kt, nf) = (x0.nrows(), y0.nrows(), pairs.len());
    let vx = Mat::<f64>::from_fn(nf, ks * ks, |f, c| pairs[f].0[(c % ks, c / ks)]);
    let vy = Mat::<f64>::from_fn(nf, kt * kt, |f, c| {
        pairs[f].2 * pairs[f].1[(c % kt, c / kt)]
    });
    // cross[(i1 + i2 kt), (j1 + j2 ks)] = sum_f w_f Y_f[i1, i2] X_f[j1, j2]
    let mut cross = Mat::<f64>::zeros(kt * kt, ks * ks);
    matmul(
        cross.as_mut(),
        Accum::Replace,
        vy.transpose(),
        vx.as_ref(),
        1.0,
        Par::Seq,
    );
    let mut sxx = Mat::<f64>::zeros(ks, ks);
    let mut syy = Mat::<f64>::zeros(kt, kt);
    for &(x, y, w) in &pairs {
        matmul(sxx.as_mut(), Accum::Add, x, x.transpose(), w, Par::Seq);
        matmul(syy.as_mut(), Accum::Add, y.transpose(), y, w, Par::Seq);
    }
    for j2 in 0..ks {
        for j1 in 0..ks {
            // X (x) Y at (i1 + j1 kt, i2 + j2 kt) is b12[i1 + i2 kt]; X^T (x) Y^T there is
            // X[j2, j1] Y[i2, i1] = b21[i2 + i1 kt].
            let b12 = cross.col_as_slice(j1 + j2 * ks);
            let b21 = cross.col_as_slice(j2 + j1 * ks);
            let s = sxx[(j1, j2)];
            for i2 in 0..kt {
                let col = h.col_as_slice_mut(i2 + j2 * kt);
                let dst = &mut col[j1 * kt..(j1 + 1) * kt];
                let b12 = &b12[i2 * kt..(i2 + 1) * kt];
                for (i1, (out, &c12)) in dst.iter_mut().zip(b12).enumerate() {
                    *out -= c12 + b21[i2 + i1 * kt];
                }
                dst[i2] += s;
                if j1 == j2 {
                    for (out, &v) in dst.iter_mut().zip(syy.col_as_slice(i2)) {
                        *out += v;
                    }
                }
            }
        }
    }
}

/// Solves for `fmap_target_from_source: [k, k]` (see the module doc for the energy).
pub fn oriented_fmap(
    source: &ReducedOperators,
    target: &ReducedOperators,
    evals_source: &[f64],
    evals_target: &[f64],
    params: &OrientedFmapParams,
) -> Result<Mat<f64>, MatchError> {
    let (ks, kt) = (source.spectral_descr.nrows(), target.spectral_descr.nrows());
    if source.spectral_descr.ncols() != target.spectral_descr.ncols() {
        return Err(MatchError::InvalidInput("descriptor counts differ".into()));
    }
    let dim = ks * kt;
    let mut h = Mat::<f64>::zeros(dim, dim);
    let mut rhs = vec![0.0; dim];

    // Descriptor preservation: (A A^T (x) I) vec(C) = vec(B A^T).
    let (a, b) = (
        source.spectral_descr.as_ref(),
        target.spectral_descr.as_ref(),
    );
    let taus = canonical_taus(source, target, ks, kt);
    let w_d = params.w_descr / taus.descr;
    let aat = a * a.transpose();
    let bat = b * a.transpose();
    for j1 in 0..ks {
        for j2 in 0..ks {
            for i in 0..kt {
                h[(i + j1 * kt, i + j2 * kt)] += w_d * aat[(j1, j2)];
            }
        }
        for i in 0..kt {
            rhs[i + j1 * kt] += w_d * bat[(i, j1)];
        }
    }

    // Spectral regularizer on the entries.
    let mask = resolvent_mask(&evals_source[..ks], &evals_target[..kt], params.mask_gamma);
    let mask_sum: f64 = (0..ks)
        .map(|j| (0..kt).map(|i| mask[(i, j)]).sum::<f64>())
        .sum();
    let tau_mask = (ks.min(kt) as f64 * mask_sum / dim as f64).max(f64::MIN_POSITIVE);
    let w_m = params.w_mask / tau_mask;
    for j in 0..ks {
        for i in 0..kt {
            h[(i + j * kt, i + j * kt)] += w_m * mask[(i, j)];
        }
    }

    add_commutativity_sum(
        &mut h,
        &[
            OperatorFamily {
                source: &source.multiplication,
                target: &target.multiplication,
                weight: params.w_comm / taus.comm,
            },
            OperatorFamily {
                source: &source.orientation,
                target: &target.orientation,
                weight: params.w_orient / taus.orient,
            },
        ],
    );
    // A tiny ridge keeps H definite when descriptors are degenerate.
    let trace: f64 = (0..dim).map(|i| h[(i, i)]).sum();
    for i in 0..dim {
        h[(i, i)] += 1e-12 * trace / dim as f64;
    }
    let llt = h.llt(Side::Lower).map_err(|e| MatchError::Numerical {
        stage: "oriented fmap",
        message: format!("normal equations not positive definite: {e:?}"),
    })?;
    let sol = llt.solve(Mat::<f64>::from_fn(dim, 1, |r, _| rhs[r]));
    Ok(Mat::<f64>::from_fn(kt, ks, |i, j| sol[(i + j * kt, 0)]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pseudo_random(r: usize, c: usize, seed: usize) -> Mat<f64> {
        Mat::from_fn(r, c, |i, j| {
            (((i * 7919 + j * 104729 + seed * 13) % 1000) as f64) / 500.0 - 1.0
        })
    }

    #[test]
    fn commutativity_normal_matrix_reproduces_the_energy() {
        let (ks, kt) = (5, 4);
        let x = pseudo_random(ks, ks, 1);
        let y = pseudo_random(kt, kt, 2);
        let c = pseudo_random(kt, ks, 3);
        let mut h = Mat::<f64>::zeros(ks * kt, ks * kt);
        add_commutativity(&mut h, x.as_ref(), y.as_ref(), 1.0);
        let v = Mat::<f64>::from_fn(ks * kt, 1, |r, _| c[(r % kt, r / kt)]);
        let quad = (v.transpose() * &h * &v)[(0, 0)];
        let direct = fro2((&c * &x - &y * &c).as_ref());
        assert!((quad - direct).abs() < 1e-10 * direct, "{quad} vs {direct}");
        let x2 = pseudo_random(ks, ks, 4);
        let y2 = pseudo_random(kt, kt, 5);
        add_commutativity(&mut h, x2.as_ref(), y2.as_ref(), 1.0);
        let mut h_sum = Mat::<f64>::zeros(ks * kt, ks * kt);
        add_commutativity_sum(
            &mut h_sum,
            &[OperatorFamily {
                source: &[x.clone(), x2],
                target: &[y.clone(), y2],
                weight: 1.0,
            }],
        );
        assert!((&h - &h_sum).norm_max() < 1e-12 * h.norm_max());

        // Two weighted families in one call equal the weighted single terms.
        let (x3, y3) = (pseudo_random(ks, ks, 6), pseudo_random(kt, kt, 7));
        let mut h_single = Mat::<f64>::zeros(ks * kt, ks * kt);
        add_commutativity(&mut h_single, x.as_ref(), y.as_ref(), 0.25);
        add_commutativity(&mut h_single, x3.as_ref(), y3.as_ref(), 3.0);
        let mut h_families = Mat::<f64>::zeros(ks * kt, ks * kt);
        add_commutativity_sum(
            &mut h_families,
            &[
                OperatorFamily {
                    source: std::slice::from_ref(&x),
                    target: std::slice::from_ref(&y),
                    weight: 0.25,
                },
                OperatorFamily {
                    source: &[],
                    target: &[],
                    weight: 7.0,
                },
                OperatorFamily {
                    source: &[x3],
                    target: &[y3],
                    weight: 3.0,
                },
            ],
        );
        assert!((&h_single - &h_families).norm_max() < 1e-12 * h_single.norm_max());
    }
}
