//! Area-weighted vertex samples of a shape, read off its eigenbasis: ZoomOut's sampled steps
//! and its warm-started searches' global seeds draw from them.

use faer::{Mat, MatRef};

use crate::spectral::eigen::Eigenbasis;

/// The lumped vertex masses of `basis`: every column satisfies `evecs_t_mass[j, v] =
/// evecs[v, j] m_v`, so `m_v` is their least-squares ratio over the first 16 columns (0 for
/// unreferenced vertices). The eigenbasis does not carry the mass vector itself.
fn vertex_masses(basis: &Eigenbasis) -> Vec<f64> {
    // A few columns suffice (all ratios are equal); more than one guards against a vertex
    // where one eigenfunction vanishes (e.g. phi_0 on a second component).
    let k = basis.evecs.ncols().min(basis.evecs_t_mass.nrows()).min(16);
    (0..basis.evecs.nrows())
        .map(|v| {
            let (mut num, mut den) = (0.0, 0.0);
            for j in 0..k {
                let phi = basis.evecs[(v, j)];
                num += basis.evecs_t_mass[(j, v)] * phi;
                den += phi * phi;
            }
            if den > 0.0 { (num / den).max(0.0) } else { 0.0 }
        })
        .collect()
}

/// `m` distinct vertices drawn with probability proportional to their mass (seeded
/// Efraimidis-Spirakis: the `m` largest keys `ln(u) / m_v`), sorted.
pub fn sample_by_area(basis: &Eigenbasis, m: usize, seed: u64) -> Vec<usize> {
    let mass = vertex_masses(basis);
    let mut s = seed;
    let mut keys: Vec<(f64, usize)> = mass
        .iter()
        .enumerate()
        .map(|(v, &w)| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u = ((s >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
            let key = if w > 0.0 {
                u.ln() / w
            } else {
                f64::NEG_INFINITY
            };
            (key, v)
        })
        .collect();
    let m = m.min(keys.len());
    if m == 0 {
        return Vec::new();
    }
    keys.select_nth_unstable_by(m.saturating_sub(1), |a, b| b.0.total_cmp(&a.0));
    let mut idx: Vec<usize> = keys[..m].iter().map(|&(_, v)| v).collect();
    idx.sort_unstable();
    idx
}

/// The rows `idx` of `m`.
pub(super) fn rows(m: MatRef<'_, f64>, idx: &[usize]) -> Mat<f64> {
    crate::linalg::gather_rows(m, idx, m.ncols())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A basis whose `evecs_t_mass` is `evecs^T diag(mass)` for a known mass.
    fn basis_with_mass(mass: &[f64], k: usize) -> Eigenbasis {
        let n = mass.len();
        let mut s = 99u64;
        let evecs = Mat::from_fn(n, k, |_, _| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        });
        let evecs_t_mass = Mat::from_fn(k, n, |j, v| evecs[(v, j)] * mass[v]);
        Eigenbasis {
            evals: vec![0.0; k],
            evecs,
            evecs_t_mass,
            residuals: vec![0.0; k],
            stats: Default::default(),
        }
    }

    #[test]
    fn vertex_masses_are_recovered_from_the_basis() {
        let mass: Vec<f64> = (0..50).map(|v| 0.1 + (v % 7) as f64).collect();
        let got = vertex_masses(&basis_with_mass(&mass, 20));
        for (g, m) in got.iter().zip(&mass) {
            assert!((g - m).abs() <= 1e-12 * m, "{g} vs {m}");
        }
    }

    #[test]
    fn area_samples_are_distinct_sorted_seeded_and_follow_the_mass() {
        // The first 100 vertices hold 100x the mass of the other 900: they are 10/11 of the
        // area, so about 91 % of the samples should fall there.
        let mass: Vec<f64> = (0..1000)
            .map(|v| if v < 100 { 100.0 } else { 1.0 })
            .collect();
        let basis = basis_with_mass(&mass, 8);
        let a = sample_by_area(&basis, 60, 7);
        assert_eq!(a.len(), 60);
        assert!(a.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(a, sample_by_area(&basis, 60, 7));
        assert_ne!(a, sample_by_area(&basis, 60, 8));
        let heavy = a.iter().filter(|&&v| v < 100).count();
        assert!(heavy >= 45, "{heavy} of 60 samples on the heavy vertices");
        assert_eq!(
            sample_by_area(&basis, 5000, 7),
            (0..1000).collect::<Vec<_>>()
        );
        assert!(sample_by_area(&basis, 0, 7).is_empty());
    }
}
