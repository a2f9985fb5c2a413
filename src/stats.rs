//! Small numeric helpers shared across the crate: numpy's `linspace` and the AUROC.

/// `n` evenly spaced values from `a` to `b` inclusive, as numpy's `linspace(a, b, n)`:
/// `a + i * (b - a) / (n - 1)`, last entry exactly `b` (thresholds and energies compare
/// bit-identically with the reference's).
pub fn linspace(a: f64, b: f64, n: usize) -> Vec<f64> {
    match n {
        0 => Vec::new(),
        1 => vec![a],
        _ => {
            let step = (b - a) / (n - 1) as f64;
            let mut v: Vec<f64> = (0..n).map(|i| a + i as f64 * step).collect();
            v[n - 1] = b;
            v
        }
    }
}

/// Area under the ROC curve of `scores` for the binary labels `positives` (`true` = positive):
/// the probability that a random positive scores higher than a random negative, ties counted
/// as 0.5 (Mann-Whitney U with average ranks). `O(m log m)`.
///
/// Returns NaN when the lengths differ, when either class is empty, or when a score is NaN:
/// the AUROC is undefined there and a NaN cannot pass a `>=` threshold by accident.
pub fn auroc(scores: &[f64], positives: &[bool]) -> f64 {
    if scores.len() != positives.len() || scores.iter().any(|s| s.is_nan()) {
        return f64::NAN;
    }
    let n_pos = positives.iter().filter(|&&b| b).count();
    let n_neg = positives.len() - n_pos;
    if n_pos == 0 || n_neg == 0 {
        return f64::NAN;
    }
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    // Sum of the (1-based, tie-averaged) ranks of the positives.
    let mut rank_sum = 0.0;
    let mut start = 0;
    while start < order.len() {
        let mut end = start + 1;
        while end < order.len() && scores[order[end]] == scores[order[start]] {
            end += 1;
        }
        let avg_rank = 0.5 * ((start + 1) + end) as f64;
        let pos_in_group = order[start..end].iter().filter(|&&i| positives[i]).count();
        rank_sum += avg_rank * pos_in_group as f64;
        start = end;
    }
    let (np, nn) = (n_pos as f64, n_neg as f64);
    (rank_sum - np * (np + 1.0) / 2.0) / (np * nn)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linspace_matches_numpy_endpoints() {
        assert_eq!(linspace(1.0, 2.0, 0), Vec::<f64>::new());
        assert_eq!(linspace(1.0, 2.0, 1), vec![1.0]);
        assert_eq!(linspace(1.0, 2.0, 3), vec![1.0, 1.5, 2.0]);
        let v = linspace(-0.3, 0.7, 11);
        assert_eq!(v[10], 0.7);
    }

    #[test]
    fn auroc_ranks_ties_and_undefined_cases() {
        assert_eq!(
            auroc(&[0.1, 0.2, 0.8, 0.9], &[false, false, true, true]),
            1.0
        );
        assert_eq!(auroc(&[0.5, 0.5, 0.1], &[true, false, false]), 0.75);
        assert!(auroc(&[0.1, 0.2], &[true, true]).is_nan());
        assert!(auroc(&[f64::NAN, 0.2], &[true, false]).is_nan());
        assert!(auroc(&[0.1], &[true, false]).is_nan());
    }
}
