//! Helpers shared by the numerical tests (network, losses, training): a seeded generator,
//! flattening tensors and central-difference gradient checks.
#![allow(dead_code)]

use candle_core::{DType, Tensor};

/// Small deterministic LCG so the tests need no rand dependency.
pub struct Lcg(pub u64);

impl Lcg {
    /// Uniform in `[0, 1)`.
    pub fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64) / ((1u64 << 53) as f64)
    }

    /// `n` values uniform in `[lo, hi)`.
    pub fn vec(&mut self, n: usize, lo: f64, hi: f64) -> Vec<f64> {
        (0..n).map(|_| lo + (hi - lo) * self.next()).collect()
    }
}

/// All values of `t` as f64, row-major.
pub fn flat(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .and_then(|t| t.flatten_all()?.to_vec1())
        .expect("tensor to f64 values")
}

/// `max_i |fd_i - grad[i]| / max|grad|` over the `probes`, with central differences of step
/// `h` around `base`: `loss_at(v)` is the loss with the coordinates set to `v`.
pub fn worst_central_difference(
    base: &[f64],
    grad: &[f64],
    probes: impl IntoIterator<Item = usize>,
    h: f64,
    mut loss_at: impl FnMut(Vec<f64>) -> f64,
) -> f64 {
    assert_eq!(
        base.len(),
        grad.len(),
        "gradient and values differ in length"
    );
    let scale = grad.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-300);
    let mut worst = 0f64;
    for i in probes {
        let i = i % base.len();
        let mut moved = |d: f64| {
            let mut v = base.to_vec();
            v[i] += d;
            loss_at(v)
        };
        let fd = (moved(h) - moved(-h)) / (2.0 * h);
        worst = worst.max((fd - grad[i]).abs() / scale);
    }
    worst
}
