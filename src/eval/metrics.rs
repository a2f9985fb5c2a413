//! Accuracy metrics over per-landmark geodesic errors (normalized units, not x100) and quality
//! metrics of per-landmark confidences.

use std::cmp::Ordering;

/// `n` evenly spaced values from `start` to `stop` inclusive, computed as numpy's `linspace`
/// (`start + i * ((stop - start) / (n - 1))`, last value set to `stop`), so thresholds compare
/// bit-identically with the reference's.
pub fn linspace(start: f64, stop: f64, n: usize) -> Vec<f64> {
    match n {
        0 => Vec::new(),
        1 => vec![start],
        _ => {
            let step = (stop - start) / (n - 1) as f64;
            let mut v: Vec<f64> = (0..n).map(|i| i as f64 * step + start).collect();
            v[n - 1] = stop;
            v
        }
    }
}

/// The reference's PCK thresholds: `linspace(0, 0.20, 40)`, normalized units.
pub fn pck_thresholds() -> Vec<f64> {
    linspace(0.0, 0.20, 40)
}

/// Mean of `values` (0 for none). Summed in f64 in order.
pub fn mean(values: &[f64]) -> f64 {
    if values.is_empty() {
        0.0
    } else {
        values.iter().sum::<f64>() / values.len() as f64
    }
}

/// `pck[i] = #{e <= thresholds[i]} / #errors`, `[thresholds.len()]` (all 0 for no errors). A NaN
/// error counts as above every threshold (as numpy's comparison does). O((n + t) log n).
pub fn pck(errors: &[f64], thresholds: &[f64]) -> Vec<f64> {
    if errors.is_empty() {
        return vec![0.0; thresholds.len()];
    }
    let mut sorted = errors.to_vec();
    sorted.sort_unstable_by(f64::total_cmp);
    // NaNs (either sign) are excluded from every count; -NaN would otherwise sort first.
    let finite_or_inf: Vec<f64> = sorted.into_iter().filter(|e| !e.is_nan()).collect();
    thresholds
        .iter()
        .map(|&t| finite_or_inf.partition_point(|&e| e <= t) as f64 / errors.len() as f64)
        .collect()
}

/// Area under a PCK curve: `trapz(pck, linspace(0, 1, n))` (the x axis has unit length whatever
/// the thresholds are, as in the reference). 0 for fewer than two points.
pub fn auc(pck: &[f64]) -> f64 {
    let x = linspace(0.0, 1.0, pck.len());
    (1..pck.len())
        .map(|i| (x[i] - x[i - 1]) * (pck[i] + pck[i - 1]) / 2.0)
        .sum()
}

/// Area under the ROC curve of `scores` for binary `labels` (true = positive): the probability
/// that a random positive scores higher than a random negative, ties counted 1/2 (Mann-Whitney U
/// with mid-ranks). O(n log n). NaN when there are no positives or no negatives, or the lengths
/// differ.
pub fn auroc(scores: &[f64], labels: &[bool]) -> f64 {
    if scores.len() != labels.len() {
        return f64::NAN;
    }
    let n_pos = labels.iter().filter(|&&l| l).count();
    let n_neg = labels.len() - n_pos;
    if n_pos == 0 || n_neg == 0 {
        return f64::NAN;
    }
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_unstable_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    // Sum of the (1-based, mid-rank for ties) ranks of the positives.
    let mut rank_sum = 0.0;
    let mut i = 0;
    while i < order.len() {
        let mut j = i + 1;
        while j < order.len() && scores[order[j]].total_cmp(&scores[order[i]]) == Ordering::Equal {
            j += 1;
        }
        let mid_rank = (i + 1 + j) as f64 / 2.0;
        let pos_in_tie = order[i..j].iter().filter(|&&k| labels[k]).count();
        rank_sum += mid_rank * pos_in_tie as f64;
        i = j;
    }
    let (p, n) = (n_pos as f64, n_neg as f64);
    (rank_sum - p * (p + 1.0) / 2.0) / (p * n)
}

/// Errors of the landmarks in one confidence decile.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DecileStat {
    /// 0 = least confident tenth.
    pub decile: usize,
    /// Smallest and largest confidence in the group.
    pub lo: f64,
    pub hi: f64,
    /// Mean geodesic error of the group, normalized units (not x100).
    pub mean_error: f64,
    pub count: usize,
}

/// Landmarks sorted by confidence (ascending, ties by input order) and cut into ten groups of
/// equal count (`[g n / 10, (g + 1) n / 10)`); a well-calibrated confidence gives mean errors
/// that fall from decile 0 to 9. Empty groups (fewer than 10 landmarks) are left out. Inputs of
/// different lengths are truncated to the shorter.
pub fn error_by_confidence_decile(errors: &[f64], confidences: &[f64]) -> Vec<DecileStat> {
    let n = errors.len().min(confidences.len());
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| confidences[a].total_cmp(&confidences[b]));
    (0..10)
        .filter_map(|g| {
            let group = &order[g * n / 10..(g + 1) * n / 10];
            let first = *group.first()?;
            let last = *group.last()?;
            let sum: f64 = group.iter().map(|&k| errors[k]).sum();
            Some(DecileStat {
                decile: g,
                lo: confidences[first],
                hi: confidences[last],
                mean_error: sum / group.len() as f64,
                count: group.len(),
            })
        })
        .collect()
}
