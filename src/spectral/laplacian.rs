//! Cotangent Laplacian and lumped mass, exactly as the reference (potpourri3d `cotan_laplacian`
//! with `denom_eps = 1e-10`, barycentric lumped mass with a `1e-8 * mean` floor).

use faer::sparse::{SparseColMat, Triplet};

use super::SpectralError;
use crate::mesh::TriMesh;
use crate::mesh::vec3::{cross, dot, norm, sub};

/// Denominator guard of the reference cotangent weights (no clamping of negative cotangents).
pub const COTAN_DENOM_EPS: f64 = 1e-10;
/// Relative floor added to every lumped mass entry so that no entry (an unreferenced vertex)
/// is zero: `m += MASS_FLOOR * mean(m)`.
pub const MASS_FLOOR: f64 = 1e-8;

/// Area of every face: `[n_faces]`.
pub fn face_areas(mesh: &TriMesh) -> Vec<f64> {
    let p = &mesh.positions;
    mesh.faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| p[i as usize]);
            0.5 * norm(cross(sub(b, a), sub(c, a)))
        })
        .collect()
}

/// The cotangent Laplacian `L: [n, n]`, symmetric positive semi-definite ("stiffness" sign:
/// positive diagonal, `L_ij = -w_ij` off the diagonal), not divided by mass.
///
/// For the corner `k` of a face opposite the edge `(i, j)`:
/// `w = 0.5 * dot(vi - vk, vj - vk) / (|cross(vi - vk, vj - vk)| + 1e-10)`, summed over faces.
/// `L 1 = 0` holds exactly up to rounding. Rows of unreferenced vertices are empty.
///
/// Precondition: face indices are `< n_vertices` (guaranteed by `mesh::validate`).
pub fn cotan_laplacian(mesh: &TriMesh) -> Result<SparseColMat<usize, f64>, SpectralError> {
    let n = mesh.n_vertices();
    let p = &mesh.positions;
    let mut triplets = Vec::with_capacity(mesh.n_faces() * 12);
    for f in &mesh.faces {
        for corner in 0..3 {
            let i = f[(corner + 1) % 3] as usize;
            let j = f[(corner + 2) % 3] as usize;
            let k = f[corner] as usize;
            let a = sub(p[i], p[k]);
            let b = sub(p[j], p[k]);
            let w = 0.5 * dot(a, b) / (norm(cross(a, b)) + COTAN_DENOM_EPS);
            triplets.push(Triplet::new(i, i, w));
            triplets.push(Triplet::new(j, j, w));
            triplets.push(Triplet::new(i, j, -w));
            triplets.push(Triplet::new(j, i, -w));
        }
    }
    SparseColMat::try_new_from_triplets(n, n, &triplets).map_err(|e| {
        SpectralError::InvalidInput(format!("cotan Laplacian: {e:?} (mesh not validated?)"))
    })
}

/// Lumped barycentric mass `m: [n]`: a third of the incident face areas, plus
/// `1e-8 * mean(m)` so that every entry is positive.
pub fn lumped_mass(mesh: &TriMesh) -> Vec<f64> {
    let mut mass = vec![0.0; mesh.n_vertices()];
    for (f, area) in mesh.faces.iter().zip(face_areas(mesh)) {
        for &v in f {
            mass[v as usize] += area / 3.0;
        }
    }
    if mass.is_empty() {
        return mass;
    }
    let mean = mass.iter().sum::<f64>() / mass.len() as f64;
    for m in &mut mass {
        *m += MASS_FLOOR * mean;
    }
    mass
}

/// `y = A x` for a symmetric CSC matrix (no allocation beyond `y`).
pub fn sparse_matvec(a: &SparseColMat<usize, f64>, x: &[f64], y: &mut [f64]) {
    y.iter_mut().for_each(|v| *v = 0.0);
    let sym = a.symbolic();
    let (col_ptr, row_idx) = (sym.col_ptr(), sym.row_idx());
    let vals = a.val();
    for j in 0..a.ncols() {
        let xj = x[j];
        for idx in col_ptr[j]..col_ptr[j + 1] {
            y[row_idx[idx]] += vals[idx] * xj;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes;

    #[test]
    fn constants_are_in_the_null_space_and_l_is_symmetric() {
        let mesh = shapes::torus(24, 12, 1.0, 0.35);
        let l = cotan_laplacian(&mesh).unwrap();
        let n = mesh.n_vertices();
        let mut y = vec![0.0; n];
        sparse_matvec(&l, &vec![1.0; n], &mut y);
        let diag_max = (0..n)
            .map(|i| *l.as_ref().get(i, i).unwrap_or(&0.0))
            .fold(0.0f64, f64::max);
        assert!(y.iter().all(|v| v.abs() < 1e-12 * diag_max), "L 1 != 0");
        let dense = l.to_dense();
        for i in 0..n {
            for j in 0..n {
                assert_eq!(dense[(i, j)], dense[(j, i)]);
            }
        }
    }

    #[test]
    fn mass_sums_to_area_and_is_positive_with_isolated_vertex() {
        let mut mesh = shapes::icosphere(2, 1.0);
        mesh.positions.push([5.0, 5.0, 5.0]); // unreferenced
        let area: f64 = face_areas(&mesh).iter().sum();
        let mass = lumped_mass(&mesh);
        let total: f64 = mass.iter().sum();
        assert!((total - area * (1.0 + MASS_FLOOR)).abs() < 1e-12 * area);
        assert!(mass.iter().all(|&m| m > 0.0));
    }
}
