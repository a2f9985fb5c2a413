//! DiffusionNet's per-vertex tangent gradient operators (`build_grad` in the reference), as
//! two real sparse matrices.

use faer::sparse::{SparseColMat, SparseRowMat, SymbolicSparseRowMat};

use super::SpectralError;
use super::frames::Frame;
use crate::mesh::TriMesh;
use crate::mesh::vec3::{dot, sub};

/// Tikhonov term of the reference least-squares fit: `(A^T A + 1e-5 I)^{-1} A^T R`.
///
/// It is absolute (in squared mesh units), so the operators are exactly `1/s`-homogeneous
/// under scaling only if this is scaled by `s^2` as well. It is not small on unit-area
/// meshes: on FAUST (5k vertices, mean edge ~0.02) doubling it changes gradX by 13 % (rel.
/// Frobenius). Kept as in the reference because the trained networks expect that operator.
pub const GRAD_REGULARIZATION: f64 = 1e-5;

/// Real and imaginary parts of DiffusionNet's complex gradient operator.
///
/// `grad_x, grad_y: [n_vertices, n_vertices]`, CSR. Row `i` has the columns of vertex `i`
/// and its neighbours in the Laplacian pattern (sorted, diagonal always present). For a
/// scalar field `f: [n]`, `(grad_x f)_i + 1j (grad_y f)_i` is the least-squares gradient of
/// `f` at `i` in the tangent basis `(basisX_i, basisY_i)` of [`super::frames::tangent_frames`].
#[derive(Clone, Debug)]
pub struct GradientOperators {
    pub grad_x: SparseRowMat<usize, f64>,
    pub grad_y: SparseRowMat<usize, f64>,
}

/// [`gradient_operators_with_eps`] with the reference regularization `1e-5`.
///
/// Shapes and preconditions: `frames: [n_vertices]` (from `tangent_frames(mesh)`),
/// `laplacian: [n_vertices, n_vertices]` (any matrix whose off-diagonal stored pattern
/// defines the neighbourhoods, normally `cotan_laplacian(mesh)`). Stored entries that are
/// numerically zero still count as edges, as in the reference (it reads the COO pattern).
pub fn gradient_operators(
    mesh: &TriMesh,
    frames: &[Frame],
    laplacian: &SparseColMat<usize, f64>,
) -> Result<GradientOperators, SpectralError> {
    gradient_operators_with_eps(mesh, frames, laplacian, GRAD_REGULARIZATION)
}

/// The reference `build_grad` with a chosen regularization `eps`.
///
/// For vertex `i` with neighbours `j_1..j_m`: `e_r = (dot(v_jr - v_i, bX_i), dot(v_jr - v_i,
/// bY_i))`, `G = sum_r e_r e_r^T + eps I_2`, and the weight of column `j_r` is `G^{-1} e_r`
/// (the `r+1`-th column of `G^{-1} A^T R`); the diagonal gets minus their sum. Row `i` stores
/// the first component in `grad_x` and the second in `grad_y`. A vertex without neighbours
/// gets an all-zero row (diagonal entry 0). Rows where `G` is singular (`eps = 0` and
/// collinear neighbours) are zero as well, never NaN.
///
/// Errors: `InvalidInput` when the shapes of `mesh`, `frames` and `laplacian` disagree.
pub fn gradient_operators_with_eps(
    mesh: &TriMesh,
    frames: &[Frame],
    laplacian: &SparseColMat<usize, f64>,
    eps: f64,
) -> Result<GradientOperators, SpectralError> {
    let n = mesh.n_vertices();
    if frames.len() != n || laplacian.nrows() != n || laplacian.ncols() != n {
        return Err(SpectralError::InvalidInput(format!(
            "gradient operators: {n} vertices, {} frames, Laplacian {}x{}",
            frames.len(),
            laplacian.nrows(),
            laplacian.ncols()
        )));
    }
    let (row_ptr, col_idx) = row_pattern_with_diagonal(laplacian);
    let p = &mesh.positions;
    let mut val_x = vec![0.0; col_idx.len()];
    let mut val_y = vec![0.0; col_idx.len()];
    for i in 0..n {
        let range = row_ptr[i]..row_ptr[i + 1];
        let cols = &col_idx[range.clone()];
        let [bx, by, _] = frames[i];
        let pi = p[i];
        let tangent = |j: usize| {
            let d = sub(p[j], pi);
            (dot(d, bx), dot(d, by))
        };
        // A^T A of the edge vectors, accumulated without storing A.
        let (mut gxx, mut gxy, mut gyy) = (0.0, 0.0, 0.0);
        for &j in cols.iter().filter(|&&j| j != i) {
            let (ex, ey) = tangent(j);
            gxx += ex * ex;
            gxy += ex * ey;
            gyy += ey * ey;
        }
        gxx += eps;
        gyy += eps;
        let det = gxx * gyy - gxy * gxy;
        if !(det.is_finite() && det.abs() > f64::MIN_POSITIVE) {
            continue;
        }
        let inv = 1.0 / det;
        let (ixx, ixy, iyy) = (gyy * inv, -gxy * inv, gxx * inv);
        let (vx, vy) = (&mut val_x[range.clone()], &mut val_y[range]);
        let (mut sum_x, mut sum_y, mut diag) = (0.0, 0.0, None);
        for (k, &j) in cols.iter().enumerate() {
            if j == i {
                diag = Some(k);
                continue;
            }
            let (ex, ey) = tangent(j);
            let (wx, wy) = (ixx * ex + ixy * ey, ixy * ex + iyy * ey);
            vx[k] = wx;
            vy[k] = wy;
            sum_x += wx;
            sum_y += wy;
        }
        if let Some(k) = diag {
            vx[k] = -sum_x;
            vy[k] = -sum_y;
        }
    }
    let symbolic = |row_ptr: Vec<usize>, col_idx: Vec<usize>| {
        // Built sorted and in range above; `new_checked` re-verifies in O(nnz).
        SymbolicSparseRowMat::new_checked(n, n, row_ptr, None, col_idx)
    };
    let sym_x = symbolic(row_ptr.clone(), col_idx.clone());
    let sym_y = symbolic(row_ptr, col_idx);
    Ok(GradientOperators {
        grad_x: SparseRowMat::new(sym_x, val_x),
        grad_y: SparseRowMat::new(sym_y, val_y),
    })
}

/// Row-major pattern of `a` (its transpose's CSC) with every diagonal entry present and the
/// columns of each row sorted and unique: `(row_ptr [n+1], col_idx [nnz'])`.
fn row_pattern_with_diagonal(a: &SparseColMat<usize, f64>) -> (Vec<usize>, Vec<usize>) {
    let n = a.nrows();
    let sym = a.symbolic();
    let (col_ptr, row_idx) = (sym.col_ptr(), sym.row_idx());
    let mut count = vec![1usize; n]; // the diagonal
    for j in 0..a.ncols() {
        for &i in &row_idx[col_ptr[j]..col_ptr[j + 1]] {
            if i != j {
                count[i] += 1;
            }
        }
    }
    let mut row_ptr = Vec::with_capacity(n + 1);
    row_ptr.push(0);
    for c in &count {
        row_ptr.push(row_ptr[row_ptr.len() - 1] + c);
    }
    let mut next: Vec<usize> = row_ptr[..n].to_vec();
    let mut col_idx = vec![0usize; row_ptr[n]];
    // Scanning columns in increasing order fills every row sorted; row j's diagonal goes in
    // when column j is reached, after its entries from columns < j.
    for j in 0..a.ncols() {
        col_idx[next[j]] = j;
        next[j] += 1;
        for &i in &row_idx[col_ptr[j]..col_ptr[j + 1]] {
            if i != j {
                col_idx[next[i]] = j;
                next[i] += 1;
            }
        }
    }
    (row_ptr, col_idx)
}

#[cfg(test)]
mod tests {
    use super::*;
    use faer::sparse::Triplet;

    #[test]
    fn row_pattern_transposes_and_inserts_missing_diagonals() {
        // Structurally asymmetric, no stored diagonal at all: rows must come out sorted with
        // the diagonal added, and taken from rows (not columns) of the input.
        let trips = [(0, 2), (1, 0), (2, 0), (2, 1), (3, 1)].map(|(r, c)| Triplet::new(r, c, 1.0));
        let a = SparseColMat::<usize, f64>::try_new_from_triplets(4, 4, &trips).unwrap();
        let (row_ptr, col_idx) = row_pattern_with_diagonal(&a);
        let rows: Vec<&[usize]> = (0..4)
            .map(|i| &col_idx[row_ptr[i]..row_ptr[i + 1]])
            .collect();
        assert_eq!(rows, [&[0, 2][..], &[0, 1], &[0, 1, 2], &[1, 3]]);
    }
}
