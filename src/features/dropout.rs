//! Dropout whose masks come from a seed, so a training step is a pure function of the
//! weights, the data and the step's seed (candle's own dropout draws from an unseedable
//! thread RNG, which would make resumed training diverge from an uninterrupted run). The masks
//! themselves are hashed per element in `kernels::DropoutMask`.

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
