//! The network features' second opinion on the learned method's final map
//! ([`FeatureEvidence`]): where each source vertex's features point on their own, and how much
//! less similar its final match is than that. The spectral steps (fmap, ZoomOut, refinement)
//! overrule the features on purpose, mostly to the better; where they move a vertex far from
//! its feature-space nearest onto a much less similar point, the match is often wrong.

use faer::MatRef;

use crate::pdc::confidence::FeatureEvidence;

/// The evidence for `target_from_source` (`[n_s]`), from the L2-normalized features
/// `f_s: [n_s, d]`, `f_t: [n_t, d]` and their hard argmax `feature_target_from_source`
/// (`[n_s]`). Out-of-range indices give a gap of 0. Cost `O(n_s d)`.
pub(super) fn feature_evidence(
    f_s: MatRef<'_, f64>,
    f_t: MatRef<'_, f64>,
    feature_target_from_source: &[u32],
    target_from_source: &[u32],
) -> FeatureEvidence {
    let d = f_s.ncols().min(f_t.ncols());
    let score = |i: usize, j: u32| -> Option<f64> {
        let j = j as usize;
        (i < f_s.nrows() && j < f_t.nrows())
            .then(|| (0..d).map(|c| f_s[(i, c)] * f_t[(j, c)]).sum())
    };
    let score_gap = target_from_source
        .iter()
        .enumerate()
        .map(|(i, &j)| {
            let best = feature_target_from_source.get(i).and_then(|&a| score(i, a));
            match (best, score(i, j)) {
                (Some(b), Some(s)) => b - s,
                _ => 0.0,
            }
        })
        .collect();
    FeatureEvidence {
        feature_target_from_source: feature_target_from_source.to_vec(),
        score_gap,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use faer::Mat;

    #[test]
    fn the_gap_is_zero_on_the_argmax_and_positive_elsewhere() {
        // Three unit feature rows on each side; the argmax of source row i is target row i.
        let f = Mat::from_fn(3, 3, |i, j| if i == j { 1.0 } else { 0.0 });
        let argmax = [0, 1, 2];
        let same = feature_evidence(f.as_ref(), f.as_ref(), &argmax, &[0, 1, 2]);
        assert_eq!(same.score_gap, vec![0.0; 3]);
        let moved = feature_evidence(f.as_ref(), f.as_ref(), &argmax, &[1, 1, 7]);
        assert_eq!(moved.score_gap, vec![1.0, 0.0, 0.0], "out of range gives 0");
        assert_eq!(moved.feature_target_from_source, argmax.to_vec());
    }
}
