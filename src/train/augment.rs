//! Train-time augmentation of xyz network inputs (SPEC section 7; ULRSSM's
//! `data_augmentation`, used by the reference's SMAL configuration): a random rotation about
//! the up axis (y), clipped Gaussian noise, then a random per-axis scale. Only the input
//! features change; the operators (basis, gradients, mass) stay those of the unaugmented mesh,
//! and WKS inputs are never augmented.
//!
//! Every draw comes from a seed (the trainer derives one per step and shape), so a resumed run
//! augments exactly as an uninterrupted one.

use candle_core::{DType, Device, Tensor};

use super::TrainError;
use crate::features::ShapeInputs;
use crate::features::dropout::SplitMix64;

/// The reference's augmentation parameters ([`Default`]: rotation about y by U(-90, 90)
/// degrees, noise std 0.01 clipped to +-0.05, scale U(0.9, 1.1) per axis).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct XyzAugment {
    /// Largest rotation about the y axis, degrees (the angle is U(-max, max)).
    pub rot_y_deg: f64,
    /// Standard deviation of the per-coordinate Gaussian noise.
    pub noise_std: f64,
    /// The noise is clipped to `[-noise_clip, noise_clip]`.
    pub noise_clip: f64,
    /// Per-axis scale factors are U(scale_min, scale_max).
    pub scale_min: f64,
    pub scale_max: f64,
}

impl Default for XyzAugment {
    fn default() -> Self {
        Self {
            rot_y_deg: 90.0,
            noise_std: 0.01,
            noise_clip: 0.05,
            scale_min: 0.9,
            scale_max: 1.1,
        }
    }
}

/// The random quantities of one augmentation.
#[derive(Clone, Debug, PartialEq)]
pub struct AugmentDraw {
    /// Rotation angle about y, radians.
    pub angle: f64,
    /// Per-axis scale `[sx, sy, sz]`.
    pub scale: [f64; 3],
}

impl XyzAugment {
    /// The angle and scales drawn from `seed` (the noise follows from the same stream).
    pub fn draw(&self, seed: u64) -> AugmentDraw {
        let mut rng = SplitMix64::new(seed);
        let max = self.rot_y_deg.to_radians();
        let angle = (rng.next_f64() * 2.0 - 1.0) * max;
        let mut scale = [1.0; 3];
        for s in &mut scale {
            *s = self.scale_min + rng.next_f64() * (self.scale_max - self.scale_min);
        }
        AugmentDraw { angle, scale }
    }

    /// Augments `xyz: [n, 3]` row-major in place: `v <- ((R_y v) + noise) * scale`, with
    /// `R_y = [[c, 0, s], [0, 1, 0], [-s, 0, c]]` (the reference's `verts @ R^T`, R = Rz Ry Rx
    /// with x and z angles 0). Returns what was drawn.
    pub fn apply(&self, xyz: &mut [f64], seed: u64) -> AugmentDraw {
        let draw = self.draw(seed);
        let (s, c) = draw.angle.sin_cos();
        // A second stream for the noise, so the angle and scales do not depend on `n`.
        let mut rng = SplitMix64::new(seed ^ 0xA076_1D64_78BD_642F);
        let mut noise = || {
            // Box-Muller; 1 - u keeps the logarithm's argument in (0, 1].
            let (u1, u2) = (1.0 - rng.next_f64(), rng.next_f64());
            let g = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
            (self.noise_std * g).clamp(-self.noise_clip, self.noise_clip)
        };
        for v in xyz.chunks_exact_mut(3) {
            let r = [c * v[0] + s * v[2], v[1], -s * v[0] + c * v[2]];
            for a in 0..3 {
                v[a] = (r[a] + noise()) * draw.scale[a];
            }
        }
        draw
    }
}

/// The network inputs of one shape in a training step: with `aug`, the positions `[n, 3]`
/// rotated, jittered and scaled from `seed` (operators untouched); without, `inputs` itself
/// (a cheap clone: the tensors share storage).
pub fn augmented_inputs(
    aug: Option<&XyzAugment>,
    inputs: &ShapeInputs,
    seed: u64,
) -> Result<ShapeInputs, TrainError> {
    let Some(aug) = aug else {
        return Ok(inputs.clone());
    };
    let f = &inputs.features;
    let (n, c) = f.dims2()?;
    if c != 3 {
        return Err(TrainError::Config(format!(
            "xyz augmentation on {c} input channels"
        )));
    }
    let mut xyz: Vec<f64> = f.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
    aug.apply(&mut xyz, seed);
    let t = Tensor::from_vec(xyz, (n, 3), &Device::Cpu)?.to_dtype(f.dtype())?;
    Ok(inputs.clone().with_features(t)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn points() -> Vec<f64> {
        vec![
            0.3, -0.2, 0.1, -0.5, 0.4, 0.25, 0.0, 0.1, -0.6, 0.2, 0.0, 0.0,
        ]
    }

    #[test]
    fn without_noise_and_scale_it_is_the_seeded_rotation_about_y() {
        let aug = XyzAugment {
            noise_std: 0.0,
            scale_min: 1.0,
            scale_max: 1.0,
            ..XyzAugment::default()
        };
        let p = points();
        let mut q = p.clone();
        let draw = aug.apply(&mut q, 77);
        assert!(draw.angle.abs() <= std::f64::consts::FRAC_PI_2);
        assert!(draw.angle.abs() > 1e-3, "{}", draw.angle);
        for (a, b) in p.chunks_exact(3).zip(q.chunks_exact(3)) {
            // y untouched, distance to the y axis kept, the angle in the x-z plane is
            // the drawn one: (x', z') = (c x + s z, -s x + c z) is a turn by -angle.
            assert!((a[1] - b[1]).abs() < 1e-12);
            let (ra, rb) = (a[0].hypot(a[2]), b[0].hypot(b[2]));
            assert!((ra - rb).abs() < 1e-12);
            if ra > 1e-9 {
                let turn = a[2].atan2(a[0]) - b[2].atan2(b[0]);
                let wrapped = (turn - draw.angle + std::f64::consts::PI)
                    .rem_euclid(std::f64::consts::TAU)
                    - std::f64::consts::PI;
                assert!(wrapped.abs() < 1e-9, "turn {turn} angle {}", draw.angle);
            }
        }
        // The same seed gives the same angle, another seed another one.
        assert_eq!(aug.draw(77), draw);
        assert_ne!(aug.draw(78).angle, draw.angle);
    }

    #[test]
    fn angles_cover_the_range_and_scales_stay_in_bounds() {
        let aug = XyzAugment::default();
        let draws: Vec<AugmentDraw> = (0..2000).map(|s| aug.draw(s)).collect();
        let max = draws.iter().map(|d| d.angle).fold(f64::MIN, f64::max);
        let min = draws.iter().map(|d| d.angle).fold(f64::MAX, f64::min);
        let half = std::f64::consts::FRAC_PI_2;
        assert!(max <= half && max > 0.95 * half, "{max}");
        assert!(min >= -half && min < -0.95 * half, "{min}");
        for d in &draws {
            assert!(
                d.scale.iter().all(|s| (0.9..=1.1).contains(s)),
                "{:?}",
                d.scale
            );
        }
        // The three axes are scaled independently.
        assert!(draws.iter().any(|d| (d.scale[0] - d.scale[2]).abs() > 0.05));
    }

    #[test]
    fn noise_is_clipped_and_has_the_stated_spread() {
        let aug = XyzAugment {
            rot_y_deg: 0.0,
            scale_min: 1.0,
            scale_max: 1.0,
            noise_std: 0.03,
            noise_clip: 0.05,
        };
        let mut q = vec![0.0; 3 * 20_000];
        aug.apply(&mut q, 5);
        assert!(q.iter().all(|x| x.abs() <= 0.05 + 1e-15));
        assert!(q.iter().any(|x| x.abs() > 0.049));
        let inside: Vec<f64> = q.iter().copied().filter(|x| x.abs() < 0.03).collect();
        // About 68 % of N(0, 0.03) lies within one std.
        let share = inside.len() as f64 / q.len() as f64;
        assert!((share - 0.683).abs() < 0.02, "{share}");
        let mean = q.iter().sum::<f64>() / q.len() as f64;
        assert!(mean.abs() < 1e-3, "{mean}");
    }

    #[test]
    fn scaling_is_per_axis_after_the_rotation() {
        let aug = XyzAugment {
            rot_y_deg: 0.0,
            noise_std: 0.0,
            ..XyzAugment::default()
        };
        let mut q = vec![1.0, 2.0, 3.0];
        let d = aug.apply(&mut q, 11);
        for a in 0..3 {
            assert!((q[a] - (a as f64 + 1.0) * d.scale[a]).abs() < 1e-12);
        }
    }

    #[test]
    fn step_inputs_change_only_the_features() {
        use crate::features::SparseCsr;
        use crate::features::inputs::InputParts;
        let p = points();
        let n = p.len() / 3;
        let eye =
            SparseCsr::from_csr(n, n, (0..=n).collect(), (0..n).collect(), vec![1.0; n]).unwrap();
        let inputs = ShapeInputs::new(
            InputParts {
                evals: &[0.0, 1.0],
                evecs: &vec![0.5; 2 * n],
                mass: &vec![0.25; n],
                grad_x: eye.clone(),
                grad_y: eye,
                features: &p,
                in_channels: 3,
            },
            &Device::Cpu,
        )
        .unwrap();
        let aug = XyzAugment::default();
        let same = augmented_inputs(None, &inputs, 3).unwrap();
        let got: Vec<f32> = same.features.flatten_all().unwrap().to_vec1().unwrap();
        assert!(
            got.iter()
                .zip(&p)
                .all(|(a, b)| (*a as f64 - b).abs() < 1e-7)
        );
        let out = augmented_inputs(Some(&aug), &inputs, 3).unwrap();
        let mut want = p.clone();
        aug.apply(&mut want, 3);
        let got: Vec<f32> = out.features.flatten_all().unwrap().to_vec1().unwrap();
        assert!(
            got.iter()
                .zip(&want)
                .all(|(a, b)| (*a as f64 - b).abs() < 1e-6)
        );
        assert!(
            got.iter()
                .zip(&p)
                .any(|(a, b)| (*a as f64 - b).abs() > 1e-3)
        );
        let mass: Vec<f32> = out.mass.to_vec1().unwrap();
        assert_eq!(mass, vec![0.25; n]);
        // WKS-sized inputs are refused.
        let wide = inputs
            .with_features(Tensor::zeros((n, 4), DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        assert!(augmented_inputs(Some(&aug), &wide, 3).is_err());
    }

    #[test]
    fn configs_without_augmentation_serialize_as_before() {
        use crate::train::{TrainConfig, Trainer};
        // A committed run's configuration must re-serialize byte for byte (resume compares).
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/runs/faust_scape_ulrssm/config.json"
        );
        let saved = std::fs::read_to_string(path).unwrap();
        let cfg: TrainConfig = serde_json::from_str(&saved).unwrap();
        assert_eq!(cfg.augment, None);
        assert_eq!(serde_json::to_string(&cfg).unwrap(), saved.trim_end());
        let xyz = TrainConfig {
            in_channels: 3,
            augment: Some(XyzAugment::default()),
            ..TrainConfig::default()
        };
        let json = serde_json::to_string(&xyz).unwrap();
        assert!(json.contains("\"rot_y_deg\":90.0"), "{json}");
        assert_eq!(serde_json::from_str::<TrainConfig>(&json).unwrap(), xyz);
        // Augmenting WKS inputs is refused.
        let wks = TrainConfig {
            augment: Some(XyzAugment::default()),
            ..TrainConfig::default()
        };
        assert!(Trainer::new(wks).is_err());
    }
}
