//! Dropout whose masks come from a seed, so a training step is a pure function of the
//! weights, the data and the step's seed (candle's own dropout draws from an unseedable
//! thread RNG, which would make resumed training diverge from an uninterrupted run).

use candle_core::Tensor;

/// Where a forward's dropout masks come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dropout {
    /// Eval mode: no dropout.
    Off,
    /// candle's dropout (unseeded; `forward(_, true)`).
    Unseeded,
    /// Masks drawn from this seed; each layer derives its own stream from it.
    Seeded(u64),
}

impl Dropout {
    pub fn from_train(train: bool) -> Self {
        if train {
            Dropout::Unseeded
        } else {
            Dropout::Off
        }
    }

    /// Applies dropout with probability `p` to `x`; `layer` tells the layers of one forward
    /// apart (the same seed gives every layer a different mask).
    pub fn apply(self, x: &Tensor, p: f64, layer: u64) -> candle_core::Result<Tensor> {
        match self {
            Dropout::Off => Ok(x.clone()),
            _ if p <= 0.0 => Ok(x.clone()),
            Dropout::Unseeded => candle_nn::ops::dropout(x, p as f32),
            Dropout::Seeded(seed) => {
                let mask = seeded_mask(x, p, seed, layer)?;
                x.mul(&mask)
            }
        }
    }
}

/// SplitMix64: small, fast, and good enough for Bernoulli masks.
pub(crate) struct SplitMix64(u64);

impl SplitMix64 {
    pub(crate) fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)` with 53 random bits.
    pub(crate) fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

/// `0` with probability `p`, else `1 / (1 - p)` (inverted dropout, as PyTorch), shaped like
/// `x`, in its dtype.
fn seeded_mask(x: &Tensor, p: f64, seed: u64, layer: u64) -> candle_core::Result<Tensor> {
    let mut rng = SplitMix64::new(seed ^ layer.wrapping_mul(0xD6E8_FEB8_6659_FD93));
    let keep = 1.0 / (1.0 - p);
    let values: Vec<f32> = (0..x.elem_count())
        .map(|_| if rng.next_f64() < p { 0.0 } else { keep as f32 })
        .collect();
    Tensor::from_vec(values, x.shape(), x.device())?.to_dtype(x.dtype())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn seeded_masks_repeat_and_keep_the_expectation() {
        let x = Tensor::ones((200, 100), candle_core::DType::F32, &Device::Cpu).unwrap();
        let a = Dropout::Seeded(7).apply(&x, 0.5, 1).unwrap();
        let b = Dropout::Seeded(7).apply(&x, 0.5, 1).unwrap();
        let c = Dropout::Seeded(7).apply(&x, 0.5, 2).unwrap();
        let (a, b, c): (Vec<f32>, Vec<f32>, Vec<f32>) = (
            a.flatten_all().unwrap().to_vec1().unwrap(),
            b.flatten_all().unwrap().to_vec1().unwrap(),
            c.flatten_all().unwrap().to_vec1().unwrap(),
        );
        assert_eq!(a, b);
        assert_ne!(a, c);
        let mean = a.iter().sum::<f32>() / a.len() as f32;
        assert!((mean - 1.0).abs() < 0.03, "mean {mean}");
        assert!(a.iter().all(|&v| v == 0.0 || v == 2.0));
    }
}
