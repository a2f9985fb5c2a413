//! The pair-level verdict: one number in `[0, 1]` that says how far to trust a whole match.
//!
//! Per-vertex confidence says which matches agree with one smooth deformation; a pipeline also
//! needs to know when the map as a whole is worthless (a symmetric flip, a collapse onto part of
//! the target, a shape of another category). The score combines three signals the match already
//! has, each cheap to read off it:
//!
//! - `mean_confidence`: the mass-weighted mean of the PDC posteriors over the source main part
//!   (how much of the surface one smooth deformation explains);
//! - `coverage`: the mass share of the target main part within one edge ring of some matched
//!   vertex (a map that collapses onto a limb covers little, a near-bijection covers nearly all);
//! - `orthogonality_residual`: `||C^T C - I||_F / sqrt(k0)` of the leading `k0 x k0` block of the
//!   map's functional map `C` (a near-isometric map is near-orthogonal at low frequencies; a
//!   scrambled one has `C ~ 0`, residual ~1).
//!
//! `score = sigmoid(w0 + w1 mean_confidence + w2 coverage + w3 orthogonality_residual)`, with
//! the weights of [`QualityWeights::default`] fitted by logistic regression on training shapes
//! (see `docs/experiments.md`, "Pair quality").
//!
//! Cost: `O(n_s + n_t + nnz(L_t) + k0^3)`.

use faer::MatRef;

use crate::knn::VertexGraph;
use crate::prepare::PreparedShape;

/// Leading eigenpairs of the orthogonality residual: low frequencies are where an isometry's
/// functional map is orthogonal; high ones are noisy even for a perfect map.
pub const ORTHOGONALITY_K: usize = 30;

/// The pair-level quality of a match and the signals it is made of.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct PairQuality {
    /// In `[0, 1]`: the estimated probability that the match is good (mean geodesic error
    /// below 0.1 of the target's sqrt(area)).
    pub score: f64,
    /// Mass-weighted mean PDC posterior over the source main part, in `[0, 1]` (the posteriors
    /// the method returned, before `assemble` calibrates them into confidences).
    pub mean_confidence: f64,
    /// Mass share of the target main part within one ring of a matched vertex, in `[0, 1]`.
    pub coverage: f64,
    /// `||C^T C - I||_F / sqrt(k0)` of the leading block of the functional map, `>= 0`.
    pub orthogonality_residual: f64,
}

/// Logistic weights of [`PairQuality::score`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QualityWeights {
    pub bias: f64,
    pub mean_confidence: f64,
    pub coverage: f64,
    pub orthogonality_residual: f64,
}

impl Default for QualityWeights {
    fn default() -> Self {
        Self {
            bias: -4.0,
            mean_confidence: 5.0,
            coverage: 3.0,
            orthogonality_residual: -4.0,
        }
    }
}

impl QualityWeights {
    /// The score of three signals (non-finite signals score 0).
    pub fn score(&self, mean_confidence: f64, coverage: f64, orthogonality_residual: f64) -> f64 {
        let z = self.bias
            + self.mean_confidence * mean_confidence
            + self.coverage * coverage
            + self.orthogonality_residual * orthogonality_residual;
        if z.is_finite() {
            1.0 / (1.0 + (-z).exp())
        } else if z == f64::INFINITY {
            1.0
        } else {
            0.0
        }
    }
}

/// The quality of a match between the main parts of `source` and `target`.
///
/// `target_from_source: [n_s]` and `confidence: [n_s]` index the main parts (`n_s =
/// source.n_vertices()`, values `< target.n_vertices()`); `fmap_source_from_target: [k_s, k_t]`.
/// Out-of-range entries are ignored rather than trusted.
pub fn pair_quality(
    source: &PreparedShape,
    target: &PreparedShape,
    target_from_source: &[u32],
    confidence: &[f64],
    fmap_source_from_target: MatRef<'_, f64>,
    weights: &QualityWeights,
) -> PairQuality {
    let mean_confidence = weighted_mean(&source.mass, confidence);
    let coverage = coverage(target, target_from_source);
    let orthogonality_residual = orthogonality_residual(fmap_source_from_target, ORTHOGONALITY_K);
    PairQuality {
        score: weights.score(mean_confidence, coverage, orthogonality_residual),
        mean_confidence,
        coverage,
        orthogonality_residual,
    }
}

/// `sum m_i c_i / sum m_i` over finite entries, clamped to `[0, 1]`; 0 when the mass is 0.
fn weighted_mean(mass: &[f64], values: &[f64]) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (&m, &c) in mass.iter().zip(values) {
        if m.is_finite() && c.is_finite() {
            num += m * c;
            den += m;
        }
    }
    if den > 0.0 {
        (num / den).clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// Mass share of the target within one ring of a vertex that some source vertex matches.
fn coverage(target: &PreparedShape, target_from_source: &[u32]) -> f64 {
    let n = target.n_vertices();
    let mut hit = vec![false; n];
    for &j in target_from_source {
        if let Some(h) = hit.get_mut(j as usize) {
            *h = true;
        }
    }
    let graph = VertexGraph::new(target.laplacian.symbolic());
    let mut covered = hit.clone();
    for (v, _) in hit.iter().enumerate().filter(|&(_, &h)| h) {
        for u in graph.neighbors(v) {
            if let Some(c) = covered.get_mut(u) {
                *c = true;
            }
        }
    }
    let ones: Vec<f64> = covered.iter().map(|&c| f64::from(u8::from(c))).collect();
    weighted_mean(&target.mass, &ones)
}

/// `||C^T C - I||_F / sqrt(k0)` over the leading `k0 = min(k, k_s, k_t)` block; 1 for an empty
/// map (no evidence of orthogonality).
pub fn orthogonality_residual(c: MatRef<'_, f64>, k: usize) -> f64 {
    let k0 = k.min(c.nrows()).min(c.ncols());
    if k0 == 0 {
        return 1.0;
    }
    let block = c.submatrix(0, 0, k0, k0);
    let gram = block.transpose() * block;
    let mut sum = 0.0;
    for j in 0..k0 {
        for i in 0..k0 {
            let d = gram[(i, j)] - if i == j { 1.0 } else { 0.0 };
            sum += d * d;
        }
    }
    let r = (sum / k0 as f64).sqrt();
    if r.is_finite() { r } else { 1.0 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use faer::Mat;

    #[test]
    fn score_is_a_monotone_probability() {
        let w = QualityWeights::default();
        let good = w.score(0.9, 0.95, 0.2);
        let bad = w.score(0.3, 0.5, 0.9);
        assert!(good > 0.8 && bad < 0.05, "{good} {bad}");
        assert!(w.score(0.8, 0.9, 0.3) > w.score(0.7, 0.9, 0.3));
        assert!(w.score(0.8, 0.9, 0.3) > w.score(0.8, 0.9, 0.4));
        assert_eq!(w.score(f64::NAN, 0.5, 0.5), 0.0);
    }

    #[test]
    fn orthogonality_residual_of_identity_and_zero() {
        let eye = Mat::<f64>::identity(40, 40);
        assert!(orthogonality_residual(eye.as_ref(), 30) < 1e-12);
        let zero = Mat::<f64>::zeros(40, 40);
        assert!((orthogonality_residual(zero.as_ref(), 30) - 1.0).abs() < 1e-12);
        assert_eq!(
            orthogonality_residual(Mat::<f64>::zeros(0, 0).as_ref(), 30),
            1.0
        );
    }
}
