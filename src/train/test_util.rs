//! Helpers shared by the unit tests of the training ops.

use candle_core::{DType, Device, Tensor};

/// `[rows, cols]` values uniform in `[-0.5, 0.5)` from a splitmix64 stream seeded with `seed`,
/// in `dtype`.
pub(crate) fn random(seed: u64, shape: (usize, usize), dtype: DType) -> Tensor {
    let mut state = seed;
    let data: Vec<f64> = (0..shape.0 * shape.1)
        .map(|_| {
            state = crate::features::kernels::splitmix64(state);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        })
        .collect();
    Tensor::from_vec(data, shape, &Device::Cpu)
        .and_then(|t| t.to_dtype(dtype))
        .expect("random tensor")
}

/// `|a - b| / |b|` in the Frobenius norm, computed in f64 whatever the dtype.
pub(crate) fn rel(a: &Tensor, b: &Tensor) -> f64 {
    let norm = |t: &Tensor| {
        t.to_dtype(DType::F64)
            .and_then(|t| t.sqr()?.sum_all()?.to_scalar::<f64>())
            .expect("norm")
    };
    (norm(&(a - b).expect("diff")) / norm(b)).sqrt()
}
