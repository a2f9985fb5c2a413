//! Point map <-> functional map conversions (nearest neighbours in spectral embeddings).

use faer::{Mat, MatRef, Par};

use super::{FmapError, expect_dim};
use crate::knn::{max_inner_product, nearest_neighbors};

/// Columns `[0, k)` of `evecs`, or a shape error naming `what`.
pub(super) fn leading_cols<'a>(
    what: &str,
    evecs: MatRef<'a, f64>,
    k: usize,
) -> Result<MatRef<'a, f64>, FmapError> {
    if evecs.ncols() < k {
        return Err(FmapError::ShapeMismatch(format!(
            "{what} has {} columns but the fmap needs {k}",
            evecs.ncols()
        )));
    }
    Ok(evecs.subcols(0, k))
}

/// The source embedding pushed through the fmap: `Phi_s[:, :k_s] C^T`, `[n_s, k_t]`. Row u is
/// the target-basis coefficients of the delta at u transported by `C`, comparable to the rows of
/// `Phi_t[:, :k_t]`.
pub(super) fn pushed_embedding(
    fmap_target_from_source: MatRef<'_, f64>,
    evecs_source: MatRef<'_, f64>,
    par: Par,
) -> Result<Mat<f64>, FmapError> {
    let (k_t, k_s) = fmap_target_from_source.shape();
    let phi_s = leading_cols("evecs_source", evecs_source, k_s)?;
    let mut emb = Mat::zeros(phi_s.nrows(), k_t);
    // Row chunks of `Phi_s` times the small `C^T` ([`crate::linalg::add_ab`]): faer's parallel
    // GEMM is slower on this tall shape (docs/experiments.md, "Warm-started ZoomOut searches").
    crate::linalg::add_ab(
        emb.as_mut(),
        phi_s,
        fmap_target_from_source.transpose(),
        1.0,
        par.degree() > 1,
    );
    Ok(emb)
}

/// The point map encoded by a functional map, as the reference's `fmap2pointmap`.
///
/// `fmap_target_from_source: [k_t, k_s]`, `evecs_source: [n_s, >= k_s]`,
/// `evecs_target: [n_t, >= k_t]` (only the leading `k` columns are used). Returns
/// `source_from_target: [n_t]`, with
/// `source_from_target[v] = argmin_u ||(Phi_s C^T)[u] - Phi_t[v]||` — for each target vertex the
/// source vertex whose transported embedding is closest. With (source, target) = (X, Y) and
/// `C = Cxy`, this is the reference's `p2p` (Y -> X).
pub fn source_from_target_from_fmap(
    fmap_target_from_source: MatRef<'_, f64>,
    evecs_source: MatRef<'_, f64>,
    evecs_target: MatRef<'_, f64>,
    par: Par,
) -> Result<Vec<u32>, FmapError> {
    let k_t = fmap_target_from_source.nrows();
    let points = pushed_embedding(fmap_target_from_source, evecs_source, par)?;
    let queries = leading_cols("evecs_target", evecs_target, k_t)?;
    Ok(nearest_neighbors(queries, points.as_ref(), par)?)
}

/// The same conversion in the other direction: from `fmap_source_from_target: [k_s, k_t]`
/// (e.g. the reference's `Cyx` with X = source), `evecs_target: [n_t, >= k_t]`,
/// `evecs_source: [n_s, >= k_s]`, returns `target_from_source: [n_s]` with
/// `target_from_source[u] = argmin_v ||(Phi_t C^T)[v] - Phi_s[u]||`.
pub fn target_from_source_from_fmap(
    fmap_source_from_target: MatRef<'_, f64>,
    evecs_target: MatRef<'_, f64>,
    evecs_source: MatRef<'_, f64>,
    par: Par,
) -> Result<Vec<u32>, FmapError> {
    // Same problem with the roles of the shapes exchanged.
    source_from_target_from_fmap(fmap_source_from_target, evecs_target, evecs_source, par)
}

/// `target_from_source: [n_s]` from `fmap_target_from_source: [k_t, k_s]` without a second
/// fmap: `target_from_source[u] = argmin_v ||(Phi_s C^T)[u] - Phi_t[v]||`, the same two
/// embeddings as [`source_from_target_from_fmap`] with queries and points exchanged.
/// For a (near-)orthogonal C of an isometry this agrees with inverting the map; for a
/// non-bijective C it lands each source vertex where its transported embedding lies.
pub fn target_from_source_by_pushforward(
    fmap_target_from_source: MatRef<'_, f64>,
    evecs_source: MatRef<'_, f64>,
    evecs_target: MatRef<'_, f64>,
    par: Par,
) -> Result<Vec<u32>, FmapError> {
    let k_t = fmap_target_from_source.nrows();
    let queries = pushed_embedding(fmap_target_from_source, evecs_source, par)?;
    let points = leading_cols("evecs_target", evecs_target, k_t)?;
    Ok(nearest_neighbors(queries.as_ref(), points, par)?)
}

/// The functional map induced by a point map: `Phi_t^+ Phi_s[source_from_target]`.
///
/// `source_from_target: [n_t]` (for each target vertex, its source vertex),
/// `evecs_source: [n_s, k_s]`, `evecs_t_mass_target: [k_t, n_t]` (`Phi_t^T M_t`; pass
/// `subrows(0, k_t)` / `subcols(0, k_s)` to truncate). Returns `fmap_target_from_source:
/// [k_t, k_s]`: a function `f = Phi_s a` pulled back by the map is `f[source_from_target]`,
/// whose target coefficients are `C a`. This is the reference's `Cxy = Phi_y^+ Pyx Phi_x` for a
/// hard `Pyx` with X = source. Cost `O(n_t k_s (1 + k_t))`, memory `O(n_t k_s)`.
pub fn fmap_from_pointmap(
    source_from_target: &[u32],
    evecs_source: MatRef<'_, f64>,
    evecs_t_mass_target: MatRef<'_, f64>,
    par: Par,
) -> Result<Mat<f64>, FmapError> {
    let (n_s, k_s) = evecs_source.shape();
    let n_t = evecs_t_mass_target.ncols();
    expect_dim(
        "source_from_target length (target vertices)",
        source_from_target.len(),
        n_t,
    )?;
    if let Some((position, &value)) = source_from_target
        .iter()
        .enumerate()
        .find(|&(_, &u)| u as usize >= n_s)
    {
        return Err(FmapError::IndexOutOfRange {
            position,
            value,
            n: n_s,
        });
    }
    // Phi_s[source_from_target] [n_t, k_s]: the source basis pulled back to the target.
    let pulled = crate::linalg::gather_rows(evecs_source, source_from_target, k_s);
    // `(M_t Phi_t)^T pulled` summed over fixed row chunks ([`crate::linalg::at_b`]): a `[k, n]
    // x [n, k]` product with a long reduction, where faer's parallel GEMM is slower than these
    // sequential chunk products (docs/experiments.md, "Warm-started ZoomOut searches").
    Ok(crate::linalg::at_b(
        evecs_t_mass_target.transpose(),
        pulled.as_ref(),
        par.degree() > 1,
    ))
}

/// The hard map of maximal feature similarity: for each target vertex, the source vertex whose
/// feature has the largest cosine similarity (the reference's hard `Similarity(F_y, F_x)`,
/// `pyx_hard_argmax`, with X = source).
///
/// `feat_target: [n_t, d]`, `feat_source: [n_s, d]`; rows are L2-normalized as
/// `f / max(|f|, 1e-12)` (torch's `F.normalize`), then the argmax of inner products is taken
/// (ties: lowest index). Returns `source_from_target: [n_t]`.
pub fn source_from_target_by_features(
    feat_target: MatRef<'_, f64>,
    feat_source: MatRef<'_, f64>,
    par: Par,
) -> Result<Vec<u32>, FmapError> {
    expect_dim(
        "feature dimension (columns of feat_source)",
        feat_source.ncols(),
        feat_target.ncols(),
    )?;
    let (t, s) = (normalize_rows(feat_target), normalize_rows(feat_source));
    Ok(max_inner_product(t.as_ref(), s.as_ref(), par)?)
}

/// Rows scaled to unit L2 norm, `f / max(|f|, 1e-12)`.
fn normalize_rows(m: MatRef<'_, f64>) -> Mat<f64> {
    let inv: Vec<f64> = (0..m.nrows())
        .map(|i| {
            let n = (0..m.ncols())
                .map(|j| m[(i, j)] * m[(i, j)])
                .sum::<f64>()
                .sqrt();
            1.0 / n.max(1e-12)
        })
        .collect();
    Mat::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)] * inv[i])
}
