//! The reference's test-time pair path (`validate_single`, SPEC section 8) on plain matrices,
//! so it can be fed either our own features and eigenbases or the fixture's.
//!
//! Naming: `source` = the reference's Y (the shape whose vertices get a match), `target` = X.
//! The reference's `p2p` (Y -> X) is therefore our `target_from_source`, and its
//! `Cxy = Phi_y^+ Pyx Phi_x` is `[k_source, k_target]`.

use faer::{Mat, MatRef, Par};

use super::warm_search::{WarmSearch, warm_source_from_target};
use super::{FmapError, fmap_from_pointmap, source_from_target_from_fmap};
use crate::knn::{KnnError, max_inner_product, nearest_neighbors};
use crate::timing::Timings;

/// Which of the reference's two inference branches to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Branch {
    /// Hard feature argmax -> `Cxy = Phi_y^+ Pyx Phi_x` -> nearest neighbour in the spectral
    /// embedding (FAUST, SCAPE, FAUST+SCAPE checkpoints).
    Isometric,
    /// Nearest neighbour of L2-normalized features directly (SMAL, DT4D).
    NonIsometric,
}

/// The eigenbasis parts one shape contributes: `evecs: [n, >= k]` (M-orthonormal columns) and
/// `evecs_t_mass: [>= k, n]` (`Phi^T M`).
#[derive(Clone, Copy, Debug)]
pub struct BasisRef<'a> {
    pub evecs: MatRef<'a, f64>,
    pub evecs_t_mass: MatRef<'a, f64>,
}

/// Output of [`reference_pair`].
#[derive(Clone, Debug)]
pub struct PairMaps {
    /// `[n_source]`: hard argmax of cosine similarity, the target vertex of each source vertex
    /// (the reference's `pyx_hard_argmax`). For the non-isometric branch this is the map itself.
    pub pyx: Vec<u32>,
    /// `[k, k]`: `Phi_s^+ Pyx Phi_t` for the isometric branch (the reference's `Cxy_test`),
    /// `Phi_s^+ Phi_t[target_from_source]` for the non-isometric one.
    pub cxy: Mat<f64>,
    /// `[n_source]`: the final map (the reference's `p2p`, Y -> X).
    pub target_from_source: Vec<u32>,
}

/// Errors of the pair path: mismatched dimensions.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PairError {
    #[error(transparent)]
    Knn(#[from] KnnError),
    #[error(transparent)]
    Fmap(#[from] FmapError),
    #[error("{0}")]
    Shape(String),
}

/// Rows scaled to unit L2 norm, `f / max(|f|, 1e-12)` (torch's `F.normalize`, as the reference's
/// `Similarity`). `features` is `[n, d]` row-major.
pub fn normalized_rows(features: &[f32], n: usize, d: usize) -> Result<Mat<f64>, PairError> {
    if features.len() != n * d {
        return Err(PairError::Shape(format!(
            "{} feature values for {n} x {d}",
            features.len()
        )));
    }
    let inv: Vec<f64> = features
        .chunks_exact(d.max(1))
        .map(|row| {
            let s: f64 = row.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
            1.0 / s.sqrt().max(1e-12)
        })
        .collect();
    Ok(Mat::from_fn(n, d, |i, j| {
        f64::from(features[i * d + j]) * inv[i]
    }))
}

/// The reference's test-time path. `feat_source: [n_s, d]`, `feat_target: [n_t, d]` must be
/// L2-normalized rows ([`normalized_rows`]); `k` eigenpairs of each basis are used
/// (the reference: 200). Stage times go to `timings` (`similarity`, `fmap`, `pointmap`).
///
/// `pointmap_search`: `None` searches the isometric branch's point map among all target
/// vertices (the reference's exact path); `Some((search, seeds))` (a search on the target mesh
/// and sorted target vertices) starts local searches at the feature argmax `pyx` and at each
/// source vertex's nearest seed instead, `O(n_s (m + s) k)` for `m` seeds and `s` scored
/// neighbours rather than `O(n_s n_t k)`, for callers that refine the map further (ZoomOut).
#[allow(clippy::too_many_arguments)]
pub fn reference_pair(
    feat_source: MatRef<'_, f64>,
    feat_target: MatRef<'_, f64>,
    source: BasisRef<'_>,
    target: BasisRef<'_>,
    k: usize,
    branch: Branch,
    pointmap_search: Option<(&WarmSearch<'_>, Option<&[usize]>)>,
    par: Par,
    timings: &mut Timings,
) -> Result<PairMaps, PairError> {
    let (n_s, n_t) = (feat_source.nrows(), feat_target.nrows());
    check_basis("source", source, n_s, k)?;
    check_basis("target", target, n_t, k)?;
    let phi_t = target.evecs.subcols(0, k);
    let phi_s = source.evecs.subcols(0, k);
    let phi_s_plus = source.evecs_t_mass.subrows(0, k);
    match branch {
        Branch::Isometric => {
            // Hard Similarity(F_y, F_x): row argmax of Fy_n Fx_n^T, by blocked GEMM.
            let pyx = timings.time("similarity", || {
                max_inner_product(feat_source, feat_target, par)
            })?;
            // Cxy = Phi_y^+ (Pyx Phi_x) = Phi_y^+ Phi_x[pyx], [k_s, k_t].
            let cxy = timings.time("fmap", || fmap_from_pointmap(&pyx, phi_t, phi_s_plus, par))?;
            // p2p[v] = argmin_u ||(Phi_x Cxy^T)[u] - Phi_y[v]||: the fmap2pointmap of Cxy with
            // the target playing the reference's "source" side of the conversion.
            let target_from_source = timings.time("pointmap", || match pointmap_search {
                None => source_from_target_from_fmap(cxy.as_ref(), phi_t, phi_s, par),
                Some((warm, seeds)) => {
                    warm_source_from_target(cxy.as_ref(), phi_t, phi_s, warm, &pyx, seeds, par)
                }
            })?;
            Ok(PairMaps {
                pyx,
                cxy,
                target_from_source,
            })
        }
        Branch::NonIsometric => {
            // argmin_u ||Fx_n[u] - Fy_n[v]|| (Euclidean, as the reference: differs from the
            // cosine argmax only for zero feature rows).
            let map = timings.time("similarity", || {
                nearest_neighbors(feat_source, feat_target, par)
            })?;
            let cxy = timings.time("fmap", || fmap_from_pointmap(&map, phi_t, phi_s_plus, par))?;
            Ok(PairMaps {
                pyx: map.clone(),
                cxy,
                target_from_source: map,
            })
        }
    }
}

fn check_basis(what: &str, b: BasisRef<'_>, n: usize, k: usize) -> Result<(), PairError> {
    let ok = b.evecs.nrows() == n
        && b.evecs.ncols() >= k
        && b.evecs_t_mass.ncols() == n
        && b.evecs_t_mass.nrows() >= k;
    if ok && k > 0 {
        Ok(())
    } else {
        Err(PairError::Shape(format!(
            "{what}: basis {:?} / {:?} for {n} vertices and k = {k}",
            b.evecs.shape(),
            b.evecs_t_mass.shape()
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn basis(n: usize, k: usize) -> (Mat<f64>, Mat<f64>) {
        // Orthonormal (unit mass) cosine basis on a path.
        let e = Mat::from_fn(n, k, |i, j| {
            let x = (i as f64 + 0.5) / n as f64;
            if j == 0 {
                (1.0 / n as f64).sqrt()
            } else {
                (2.0 / n as f64).sqrt() * (std::f64::consts::PI * j as f64 * x).cos()
            }
        });
        let et = e.transpose().to_owned();
        (e, et)
    }

    #[test]
    fn identical_features_give_identity_in_both_branches() {
        let (n, d, k) = (40, 6, 8);
        let raw: Vec<f32> = (0..n * d)
            .map(|t| ((t * 7919 % 101) as f32 / 50.0) - 1.0)
            .collect();
        let f = normalized_rows(&raw, n, d).expect("features");
        let (e, et) = basis(n, k);
        let b = BasisRef {
            evecs: e.as_ref(),
            evecs_t_mass: et.as_ref(),
        };
        for branch in [Branch::Isometric, Branch::NonIsometric] {
            let m = reference_pair(
                f.as_ref(),
                f.as_ref(),
                b,
                b,
                k,
                branch,
                None,
                Par::Seq,
                &mut Timings::new(),
            )
            .expect("pair");
            let id: Vec<u32> = (0..n as u32).collect();
            assert_eq!(m.pyx, id, "{branch:?}");
            // Identity map: Cxy = Phi^+ Phi = I.
            for i in 0..k {
                for j in 0..k {
                    let want = if i == j { 1.0 } else { 0.0 };
                    assert!((m.cxy[(i, j)] - want).abs() < 1e-9, "{branch:?} C[{i},{j}]");
                }
            }
        }
    }

    #[test]
    fn warm_started_point_map_finds_the_exhaustive_one_from_a_scrambled_argmax() {
        use crate::fmap::WarmSearchParams;
        use crate::knn::{GraphSearchParams, VertexGraph};
        use faer::sparse::{SparseColMat, Triplet};
        // A path of n vertices, its cosine basis, features whose argmax is the identity except
        // for a few far outliers: the local searches from the outliers alone stay wrong, the
        // seeded second start fixes them, as the exhaustive search does.
        let (n, d, k) = (60, 5, 10);
        let (e, et) = basis(n, k);
        let b = BasisRef {
            evecs: e.as_ref(),
            evecs_t_mass: et.as_ref(),
        };
        let raw: Vec<f32> = (0..n * d)
            .map(|t| ((t * 7919 % 101) as f32 / 50.0) - 1.0)
            .collect();
        let f_t = normalized_rows(&raw, n, d).expect("features");
        let mut f_s = f_t.clone();
        for (a, z) in [(3, 50), (20, 55), (41, 7)] {
            for j in 0..d {
                f_s[(a, j)] = f_t[(z, j)];
            }
        }
        let trips: Vec<Triplet<usize, usize, f64>> = (0..n - 1)
            .flat_map(|i| [Triplet::new(i, i + 1, 1.0), Triplet::new(i + 1, i, 1.0)])
            .collect();
        let pattern = SparseColMat::try_new_from_triplets(n, n, &trips).expect("path");
        let warm = WarmSearch {
            graph: VertexGraph::new(pattern.symbolic()),
            params: WarmSearchParams {
                exhaustive_steps: 0,
                descent: GraphSearchParams::default(),
                seed_sample: None,
                exhaustive_final: false,
            },
        };
        let seeds: Vec<usize> = (0..n).step_by(6).collect();
        let run = |search: Option<(&WarmSearch<'_>, Option<&[usize]>)>| {
            reference_pair(
                f_s.as_ref(),
                f_t.as_ref(),
                b,
                b,
                k,
                Branch::Isometric,
                search,
                Par::Seq,
                &mut Timings::new(),
            )
            .expect("pair")
        };
        let exhaustive = run(None);
        let warm_seeded = run(Some((&warm, Some(&seeds))));
        assert_eq!(exhaustive.pyx, warm_seeded.pyx);
        assert_eq!(
            exhaustive.target_from_source,
            warm_seeded.target_from_source
        );
    }

    #[test]
    fn shape_errors_are_typed() {
        assert!(normalized_rows(&[1.0; 5], 2, 3).is_err());
        let (e, et) = basis(10, 4);
        let b = BasisRef {
            evecs: e.as_ref(),
            evecs_t_mass: et.as_ref(),
        };
        let f = Mat::<f64>::zeros(10, 3);
        let r = reference_pair(
            f.as_ref(),
            f.as_ref(),
            b,
            b,
            5,
            Branch::Isometric,
            None,
            Par::Seq,
            &mut Timings::new(),
        );
        assert!(matches!(r, Err(PairError::Shape(_))));
        let g = Mat::<f64>::zeros(10, 2);
        let r = reference_pair(
            f.as_ref(),
            g.as_ref(),
            b,
            b,
            4,
            Branch::Isometric,
            None,
            Par::Seq,
            &mut Timings::new(),
        );
        assert!(matches!(r, Err(PairError::Knn(_))));
    }
}
