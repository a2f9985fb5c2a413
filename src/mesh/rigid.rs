//! Rigid motions `x -> R x + t` and their weighted least-squares fit to point pairs (Kabsch).
//! Used to carry mesh islands along a match and to take the rigid part out of a deformation.

use faer::Mat;

/// `(p, q, weight)`: a point, where it should go, and how much that pair counts.
pub type PointPair = ([f64; 3], [f64; 3], f64);

/// `x -> R x + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigidMotion {
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl RigidMotion {
    pub const IDENTITY: Self = Self {
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation: [0.0; 3],
    };

    /// The rotation's angle in degrees, in `[0, 180]` (`acos((trace R - 1) / 2)`).
    pub fn angle_degrees(&self) -> f64 {
        let r = &self.rotation;
        let c = ((r[0][0] + r[1][1] + r[2][2] - 1.0) / 2.0).clamp(-1.0, 1.0);
        c.acos().to_degrees()
    }

    pub fn apply(&self, x: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        [0, 1, 2].map(|i| r[i][0] * x[0] + r[i][1] * x[1] + r[i][2] * x[2] + self.translation[i])
    }

    /// The weighted least-squares rigid motion taking each `p` to its `q` (Kabsch: `H =
    /// sum w (p - p0)(q - q0)^T = U S V^T`, `R = V diag(1, 1, det(V U^T)) U^T`, `t = q0 - R p0`).
    /// Weights are floored at 1e-6 so that all-zero confidences still give the unweighted fit;
    /// a translation only when the SVD fails or there are fewer than three pairs.
    pub fn fit(pairs: &[PointPair]) -> Self {
        let w = |c: f64| if c.is_finite() { c.max(1e-6) } else { 1e-6 };
        let total: f64 = pairs.iter().map(|p| w(p.2)).sum();
        if pairs.is_empty() || total <= 0.0 {
            return Self::IDENTITY;
        }
        let mean = |f: &dyn Fn(&PointPair) -> [f64; 3]| {
            let mut m = [0.0; 3];
            for p in pairs {
                let v = f(p);
                for a in 0..3 {
                    m[a] += w(p.2) * v[a] / total;
                }
            }
            m
        };
        let (p0, q0) = (mean(&|p| p.0), mean(&|p| p.1));
        let translation_only = Self {
            rotation: Self::IDENTITY.rotation,
            translation: [0, 1, 2].map(|a| q0[a] - p0[a]),
        };
        if pairs.len() < 3 {
            return translation_only;
        }
        let mut h = Mat::<f64>::zeros(3, 3);
        for (p, q, c) in pairs {
            for i in 0..3 {
                for j in 0..3 {
                    h[(i, j)] += w(*c) * (p[i] - p0[i]) * (q[j] - q0[j]);
                }
            }
        }
        let Ok(svd) = h.svd() else {
            return translation_only;
        };
        let (u, v) = (svd.U(), svd.V());
        let vut = v * u.transpose();
        let det = vut[(0, 0)] * (vut[(1, 1)] * vut[(2, 2)] - vut[(1, 2)] * vut[(2, 1)])
            - vut[(0, 1)] * (vut[(1, 0)] * vut[(2, 2)] - vut[(1, 2)] * vut[(2, 0)])
            + vut[(0, 2)] * (vut[(1, 0)] * vut[(2, 1)] - vut[(1, 1)] * vut[(2, 0)]);
        let d = [1.0, 1.0, if det < 0.0 { -1.0 } else { 1.0 }];
        let mut rotation = [[0.0; 3]; 3];
        for (i, row) in rotation.iter_mut().enumerate() {
            for (j, r) in row.iter_mut().enumerate() {
                *r = (0..3).map(|k| v[(i, k)] * d[k] * u[(j, k)]).sum();
            }
        }
        if !rotation.iter().flatten().all(|r| r.is_finite()) {
            return translation_only;
        }
        let rp0 = Self {
            rotation,
            translation: [0.0; 3],
        }
        .apply(p0);
        Self {
            rotation,
            translation: [0, 1, 2].map(|a| q0[a] - rp0[a]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kabsch_recovers_a_rigid_motion() {
        let (s, c) = (0.6f64.sin(), 0.6f64.cos());
        let truth = RigidMotion {
            rotation: [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.3, -1.0, 2.0],
        };
        let pts = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.2],
            [0.0, 1.0, -0.1],
            [0.3, 0.2, 1.0],
            [-0.5, 0.4, 0.3],
        ];
        let pairs: Vec<_> = pts.iter().map(|&p| (p, truth.apply(p), 0.7)).collect();
        let fit = RigidMotion::fit(&pairs);
        assert!((fit.angle_degrees() - 0.6f64.to_degrees()).abs() < 1e-8);
        assert_eq!(RigidMotion::IDENTITY.angle_degrees(), 0.0);
        for p in pts {
            let (a, b) = (fit.apply(p), truth.apply(p));
            assert!((0..3).all(|k| (a[k] - b[k]).abs() < 1e-10), "{a:?} {b:?}");
        }
        // A reflection is never returned: mirrored targets give a proper rotation.
        let mirrored: Vec<_> = pts.iter().map(|&p| (p, [-p[0], p[1], p[2]], 1.0)).collect();
        let r = RigidMotion::fit(&mirrored).rotation;
        let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
            - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
        assert!((det - 1.0).abs() < 1e-9, "{det}");
    }

    #[test]
    fn degenerate_fits_do_not_produce_nan() {
        assert_eq!(RigidMotion::fit(&[]), RigidMotion::IDENTITY);
        let one = RigidMotion::fit(&[([1.0, 2.0, 3.0], [2.0, 2.0, 3.0], 0.0)]);
        assert_eq!(one.apply([0.0; 3]), [1.0, 0.0, 0.0]);
        let same = [([1.0, 1.0, 1.0], [0.0, 0.0, 0.0], 1.0); 5];
        let fit = RigidMotion::fit(&same);
        assert!(fit.apply([1.0, 1.0, 1.0]).iter().all(|c| c.abs() < 1e-12));
    }
}
