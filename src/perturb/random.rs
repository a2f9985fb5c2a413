//! The seeded random stream every perturbation draws from.
//!
//! One stream per (seed, kind, shape): [`Rng::for_shape`] hashes the three with blake3, so a
//! shape's perturbation does not depend on which other shapes (or kinds) were written in the
//! same run, and the same seed always gives the same bytes. The generator is the crate's
//! SplitMix64 (as the trainer's shuffles and the seeded dropout); this module only adds the
//! distributions the perturbations need.

use crate::features::dropout::SplitMix64;

/// A seeded stream of uniform, Gaussian, direction and rotation samples.
pub struct Rng(SplitMix64);

impl Rng {
    /// A stream from a plain seed.
    pub fn new(seed: u64) -> Self {
        Self(SplitMix64::new(seed))
    }

    /// The stream of one shape under one kind: the first 8 bytes of
    /// `blake3("<seed>:<kind>:<shape>")` seed it.
    pub fn for_shape(seed: u64, kind: &str, shape: &str) -> Self {
        let h = blake3::hash(format!("{seed}:{kind}:{shape}").as_bytes());
        let mut w = [0u8; 8];
        w.copy_from_slice(&h.as_bytes()[..8]);
        Self::new(u64::from_le_bytes(w))
    }

    /// Uniform in `[0, 1)`.
    pub fn uniform(&mut self) -> f64 {
        self.0.next_f64()
    }

    /// Uniform integer in `[0, n)` (`n > 0`; 0 for `n == 0`).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            return 0;
        }
        ((self.uniform() * n as f64) as usize).min(n - 1)
    }

    /// Standard normal sample (Box-Muller on two uniforms, the first kept away from 0).
    pub fn gaussian(&mut self) -> f64 {
        let u = 1.0 - self.uniform(); // (0, 1]
        let v = self.uniform();
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }

    /// A unit vector uniform on the sphere.
    pub fn unit_vector(&mut self) -> [f64; 3] {
        let z = 2.0 * self.uniform() - 1.0;
        let phi = std::f64::consts::TAU * self.uniform();
        let r = (1.0 - z * z).max(0.0).sqrt();
        [r * phi.cos(), r * phi.sin(), z]
    }

    /// A rotation matrix uniform on SO(3) (Shoemake's uniform unit quaternion), row-major:
    /// `p' = R p` is `p'_i = sum_j R[i][j] p_j`.
    pub fn rotation(&mut self) -> [[f64; 3]; 3] {
        let (u1, u2, u3) = (self.uniform(), self.uniform(), self.uniform());
        let tau = std::f64::consts::TAU;
        let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
        let (x, y, z, w) = (
            a * (tau * u2).sin(),
            a * (tau * u2).cos(),
            b * (tau * u3).sin(),
            b * (tau * u3).cos(),
        );
        [
            [
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - z * w),
                2.0 * (x * z + y * w),
            ],
            [
                2.0 * (x * y + z * w),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - x * w),
            ],
            [
                2.0 * (x * z - y * w),
                2.0 * (y * z + x * w),
                1.0 - 2.0 * (x * x + y * y),
            ],
        ]
    }

    /// Fisher-Yates shuffle.
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i + 1);
            v.swap(i, j);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Rng;

    #[test]
    fn rotations_are_orthonormal_with_determinant_one() {
        let mut rng = Rng::new(3);
        for _ in 0..20 {
            let r = rng.rotation();
            for i in 0..3 {
                for j in 0..3 {
                    let d: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
                    assert!((d - f64::from(u8::from(i == j))).abs() < 1e-12);
                }
            }
            let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
                - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
                + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
            assert!((det - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn streams_depend_on_seed_kind_and_shape() {
        let draw = |s, k, n| Rng::for_shape(s, k, n).uniform();
        assert_eq!(draw(1, "noise", "a"), draw(1, "noise", "a"));
        assert_ne!(draw(1, "noise", "a"), draw(2, "noise", "a"));
        assert_ne!(draw(1, "noise", "a"), draw(1, "holes", "a"));
        assert_ne!(draw(1, "noise", "a"), draw(1, "noise", "b"));
        let mut rng = Rng::new(9);
        let mean = (0..20000).map(|_| rng.gaussian()).sum::<f64>() / 20000.0;
        assert!(mean.abs() < 0.05, "{mean}");
    }
}
