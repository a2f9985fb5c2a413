//! Accuracy metrics over per-landmark geodesic errors (normalized units, not x100) and quality
//! metrics of per-landmark confidences.

use crate::stats::linspace;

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
