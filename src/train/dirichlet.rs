//! The Dirichlet energy of a soft map (SPEC section 5, `l_d`): the reference's test-time
//! refinement loss for non-isometric sets (SMAL_r, TOPKIDS, DT4D inter-class), weight 5.
//!
//! For the soft map `Pxy` the positions of Y pulled back to X, `f = Pxy Y: [n_x, 3]`, should
//! vary smoothly over X: `E(f) = (1/d) sum_c f_c^T L_x f_c` (the mean over the `d = 3`
//! coordinates of each coordinate function's Dirichlet energy), with `L_x` the raw cotangent
//! stiffness matrix (`f^T L f = 1/2 sum_edges w_ij (f_i - f_j)^2`, positive semi-definite,
//! not mass-normalized: the reference's `normalize: False`). The pair term adds the same with
//! the roles exchanged. Built from the differentiable sparse product
//! ([`crate::features::SparseCsr`]), so its gradient `2/d L f` needs no op of its own.
//! Cost: `O(nnz(L) d)` forward and backward.

use candle_core::Tensor;

use crate::features::{FeatureError, SparseCsr};
use crate::prepare::PreparedShape;

/// `(1/d) sum_c f_c^T L f_c` for `f: [n, d]` and `stiffness: [n, n]`; a scalar tensor,
/// differentiable in `f`.
pub fn dirichlet_energy(f: &Tensor, stiffness: &SparseCsr) -> candle_core::Result<Tensor> {
    let (n, d) = f.dims2()?;
    if stiffness.shape() != (n, n) || d == 0 {
        candle_core::bail!(
            "Dirichlet energy: f is [{n}, {d}], the stiffness matrix {:?}",
            stiffness.shape()
        );
    }
    let lf = stiffness.matmul(f)?;
    (f * lf)?.sum_all()? / d as f64
}

/// The shape's cotangent stiffness matrix as a [`SparseCsr`] (it is symmetric, so its
/// compressed columns are its compressed rows).
pub fn stiffness_of(shape: &PreparedShape) -> Result<SparseCsr, FeatureError> {
    let l = &shape.laplacian;
    let n = l.nrows();
    let sym = l.symbolic();
    SparseCsr::from_csr(
        n,
        l.ncols(),
        sym.col_ptr().to_vec(),
        sym.row_idx().to_vec(),
        l.val().to_vec(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cancel::CancelFlag;
    use crate::mesh::{ReadInfo, TriMesh};
    use crate::prepare::{PrepareParams, prepare_mesh};
    use candle_core::{DType, Device, Var};

    /// Two triangles sharing an edge: the unit square split along (0, 2).
    fn square() -> PreparedShape {
        let mesh = TriMesh::new(
            vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [1.0, 1.0, 0.0],
                [0.0, 1.0, 0.0],
            ],
            vec![[0, 1, 2], [0, 2, 3]],
        );
        let mut params = PrepareParams::default();
        params.eigen.k = 3;
        params.k_descriptor = 3;
        params.gradients = false;
        prepare_mesh(mesh, &ReadInfo::default(), &params, &CancelFlag::new()).unwrap()
    }

    /// By hand: with `w_ij = (cot a + cot b) / 2`, each side of the square has one 45-degree
    /// opposite angle (`w = 1/2`) and the diagonal two right angles (`w = 0`), so
    /// `f^T L f = 1/2 sum_sides (f_i - f_j)^2`. The weights are scale-invariant, so the
    /// normalization of prepared meshes does not change the value.
    #[test]
    fn square_matches_the_hand_value() {
        let s = square();
        let l = stiffness_of(&s).unwrap();
        let f_vals: [f64; 8] = [1.0, 2.0, 4.0, 7.0, -1.0, 0.5, 3.0, 2.0];
        // Columns: f_a = (1, 4, -1, 3), f_b = (2, 7, 0.5, 2) at vertices 0..3.
        let f = Tensor::from_slice(&f_vals, (4, 2), &Device::Cpu).unwrap();
        let e = dirichlet_energy(&f, &l)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        let side = |c: usize| {
            let v = |i: usize| f_vals[2 * i + c];
            [(0, 1), (1, 2), (2, 3), (3, 0)]
                .iter()
                .map(|&(i, j)| (v(i) - v(j)).powi(2))
                .sum::<f64>()
                * 0.5
        };
        let want = (side(0) + side(1)) / 2.0;
        // 1e-8: the cotangent weights' denominator guard (1e-10) on a unit-area square.
        assert!((e - want).abs() < 1e-8 * want, "{e} vs {want}");
        // Constants have no energy.
        let ones = Tensor::ones((4, 3), DType::F64, &Device::Cpu).unwrap();
        let zero = dirichlet_energy(&ones, &l)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        assert!(zero.abs() < 1e-12, "{zero}");
    }

    /// The gradient against central finite differences on a bumpy torus.
    #[test]
    fn gradient_matches_finite_differences() {
        let mut params = PrepareParams::default();
        params.eigen.k = 5;
        params.k_descriptor = 5;
        params.gradients = false;
        let s = prepare_mesh(
            crate::shapes::torus(9, 6, 1.0, 0.4),
            &ReadInfo::default(),
            &params,
            &CancelFlag::new(),
        )
        .unwrap();
        let l = stiffness_of(&s).unwrap();
        let n = s.n_vertices();
        let vals: Vec<f64> = (0..n * 3)
            .map(|i| ((i as f64) * 0.37).sin() + 0.1 * i as f64 / n as f64)
            .collect();
        let var = Var::from_slice(&vals, (n, 3), &Device::Cpu).unwrap();
        let e = dirichlet_energy(var.as_tensor(), &l).unwrap();
        let grads = e.backward().unwrap();
        let g: Vec<f64> = grads
            .get(var.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let energy = |v: &[f64]| {
            let t = Tensor::from_slice(v, (n, 3), &Device::Cpu).unwrap();
            dirichlet_energy(&t, &l)
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        let h = 1e-5;
        for i in [0, 7, 3 * n / 2, 3 * n - 1] {
            let (mut up, mut down) = (vals.clone(), vals.clone());
            up[i] += h;
            down[i] -= h;
            let fd = (energy(&up) - energy(&down)) / (2.0 * h);
            assert!(
                (fd - g[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                "entry {i}: fd {fd}, grad {}",
                g[i]
            );
        }
    }
}
