//! Orientation for xyz-input models: positions are not rotation invariant, and a model trained
//! in one frame (the SMAL model: y up, heading within +-90 degrees of the training shapes') sees
//! a rotated input as another shape.
//!
//! [`Orientation::Gated`] (the default) matches in the caller's frame and, when that map's pair
//! quality says it is poor, also in the principal frames. [`Orientation::Principal`] turns both
//! shapes into their principal frames before the network
//! sees them: the mass-weighted covariance of the positions gives three axes, ordered by
//! decreasing variance and mapped to x, y, z (for a standing quadruped: length, height, width).
//! Each axis has a sign ambiguity. The target's signs are fixed by the sign of its third moment
//! along each axis (a skewed distribution, e.g. thin legs below a heavy body, has a consistent
//! tail); the source is matched in the [`CANDIDATES`] proper rotations that flip two of its axes,
//! and the map with the highest pair quality is kept, so a wrong source sign never needs the
//! moment heuristic to hold. Rotating positions leaves everything intrinsic (the basis, the
//! operators, the tangent frames' local coordinates) as it was, so only `mesh.positions` of a
//! copy of the shape change.
//!
//! Cost: `O(n)` for the frame, then one match per candidate (the target's features are computed
//! once: its rotated copy is the same for every candidate).

use faer::Mat;

use crate::cancel::CancelFlag;
use crate::matcher::{MatchError, MatchResult, Matcher};
use crate::prepare::PreparedShape;
use crate::timing::Timings;

/// How an xyz model sees its inputs' orientation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Orientation {
    /// The caller's frame (the model's training frame is the caller's responsibility).
    AsGiven,
    /// Both shapes in their principal frames; the source's sign ambiguity resolved by quality
    /// (four matches per pair).
    Principal,
    /// As given first; when that map's quality is below [`GATE_QUALITY`] (an input in another
    /// frame than the model's), also the principal frames, keeping the best of the five maps.
    #[default]
    Gated,
}

/// [`Orientation::Gated`]'s threshold: the pair quality below which the caller's frame is
/// taken to be the wrong one (docs/experiments.md, "Orientation of xyz models").
pub const GATE_QUALITY: f64 = 0.8;

/// Sign flips of the source's principal axes tried: the identity and the three proper
/// rotations by 180 degrees about one axis.
pub const CANDIDATES: [[f64; 3]; 4] = [
    [1.0, 1.0, 1.0],
    [-1.0, -1.0, 1.0],
    [-1.0, 1.0, -1.0],
    [1.0, -1.0, -1.0],
];

/// `R: [3][3]` (rows: the principal axes in the shape's coordinates, ordered by decreasing
/// variance, each with the sign of its third moment, `det R = +1`), so `R (p - c)` is `p` in
/// the principal frame; `c` is the mass-weighted centroid.
pub fn principal_frame(positions: &[[f64; 3]], mass: &[f64]) -> ([[f64; 3]; 3], [f64; 3]) {
    let total: f64 = mass.iter().filter(|m| m.is_finite()).sum();
    let weight = |i: usize| {
        let m = mass.get(i).copied().unwrap_or(0.0);
        if m.is_finite() && total > 0.0 {
            m / total
        } else {
            0.0
        }
    };
    let mut c = [0.0; 3];
    for (i, p) in positions.iter().enumerate() {
        for a in 0..3 {
            c[a] += weight(i) * p[a];
        }
    }
    let mut cov = Mat::<f64>::zeros(3, 3);
    for (i, p) in positions.iter().enumerate() {
        let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
        for a in 0..3 {
            for b in 0..3 {
                cov[(a, b)] += weight(i) * d[a] * d[b];
            }
        }
    }
    let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let Ok(svd) = cov.svd() else {
        return (identity, c);
    };
    // Symmetric PSD: the left singular vectors are the eigenvectors, by decreasing variance.
    let u = svd.U();
    let mut r = [[0.0; 3]; 3];
    for (k, row) in r.iter_mut().enumerate() {
        let axis = [u[(0, k)], u[(1, k)], u[(2, k)]];
        let third: f64 = positions
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let t = (p[0] - c[0]) * axis[0] + (p[1] - c[1]) * axis[1] + (p[2] - c[2]) * axis[2];
                weight(i) * t * t * t
            })
            .sum();
        let s = if third < 0.0 { -1.0 } else { 1.0 };
        *row = axis.map(|v| s * v);
    }
    // A proper rotation: the third axis follows from the first two.
    r[2] = cross(r[0], r[1]);
    if !r.iter().flatten().all(|v| v.is_finite()) {
        return (identity, c);
    }
    (r, c)
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// `rows` scaled by `signs`: the frame rotated by a [`CANDIDATES`] flip.
pub fn flipped(frame: [[f64; 3]; 3], signs: [f64; 3]) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|k| frame[k].map(|v| signs[k] * v))
}

/// A copy of `shape` with its positions `R (p - c)` (everything intrinsic unchanged).
pub fn rotated_copy(shape: &PreparedShape, r: [[f64; 3]; 3], c: [f64; 3]) -> PreparedShape {
    let mut copy = shape.clone();
    for p in &mut copy.mesh.positions {
        let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
        *p = [0, 1, 2].map(|k| r[k][0] * d[0] + r[k][1] * d[1] + r[k][2] * d[2]);
    }
    copy
}

/// `R^T q + c`: a point of the principal frame back in the shape's coordinates.
pub fn unrotate(r: [[f64; 3]; 3], c: [f64; 3], q: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|a| r[0][a] * q[0] + r[1][a] * q[1] + r[2][a] * q[2] + c[a])
}

/// An xyz model's matcher with both shapes in their principal frames
/// ([`Orientation::Principal`]), or only when the caller's frame scores below `gate`
/// ([`Orientation::Gated`]).
pub struct PrincipalFrames {
    inner: std::sync::Arc<dyn Matcher>,
    gate: Option<f64>,
}

impl PrincipalFrames {
    /// `gate`: match as given first and keep that map when its quality is at least this;
    /// `None`: principal frames only.
    pub fn new(inner: std::sync::Arc<dyn Matcher>, gate: Option<f64>) -> Self {
        Self { inner, gate }
    }
}

impl Matcher for PrincipalFrames {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn model_id(&self) -> Option<String> {
        self.inner.model_id()
    }

    fn min_eigenpairs(&self) -> usize {
        self.inner.min_eigenpairs()
    }

    fn match_shapes(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
    ) -> Result<MatchResult, MatchError> {
        let score = |s: &PreparedShape, t: &PreparedShape, r: &MatchResult| r.quality_score(s, t);
        let mut timings = Timings::new();
        let mut as_given = None;
        if let Some(gate) = self.gate {
            let result = self.inner.match_shapes(source, target, cancel)?;
            let q = score(source, target, &result);
            if q >= gate {
                return Ok(result);
            }
            for (stage, ms) in &result.timings.0 {
                timings.add(&format!("as_given/{stage}"), *ms);
            }
            as_given = Some((q, result));
        }
        let t0 = std::time::Instant::now();
        let (r_t, c_t) = principal_frame(&target.mesh.positions, &target.mass);
        let (r_s, c_s) = principal_frame(&source.mesh.positions, &source.mass);
        let target_rotated = rotated_copy(target, r_t, c_t);
        timings.add("principal_frames", t0.elapsed().as_secs_f64() * 1e3);
        let mut best: Option<(f64, MatchResult)> = None;
        for (i, signs) in CANDIDATES.iter().enumerate() {
            let source_rotated = rotated_copy(source, flipped(r_s, *signs), c_s);
            let result = self
                .inner
                .match_shapes(&source_rotated, &target_rotated, cancel)?;
            let score = score(&source_rotated, &target_rotated, &result);
            for (stage, ms) in &result.timings.0 {
                timings.add(&format!("frame{i}/{stage}"), *ms);
            }
            if best.as_ref().is_none_or(|(b, _)| score > *b || b.is_nan()) {
                best = Some((score, result));
            }
        }
        let (q, mut result) =
            best.ok_or_else(|| MatchError::InvalidInput("no orientation was tried".into()))?;
        // The deformation was fitted in the target's principal frame: back to its own.
        if let Some(d) = result.deformed_source.as_mut() {
            for p in d.iter_mut() {
                *p = unrotate(r_t, c_t, *p);
            }
        }
        if let Some((q_given, given)) = as_given
            && q_given >= q
        {
            result = given;
        }
        result.timings = timings;
        Ok(result)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A skewed, anisotropic cloud: a stretched torus with a bump on one side.
    fn cloud() -> (Vec<[f64; 3]>, Vec<f64>) {
        let t = crate::shapes::torus(30, 12, 1.0, 0.3);
        let p: Vec<[f64; 3]> = t
            .positions
            .iter()
            .map(|p| {
                let bump = if p[0] > 0.5 { 0.4 * p[0] } else { 0.0 };
                [
                    2.0 * p[0] + 0.3 * p[0] * p[0],
                    1.2 * p[1] + bump,
                    0.5 * p[2],
                ]
            })
            .collect();
        let m = (0..p.len()).map(|i| 1.0 + 0.1 * (i % 3) as f64).collect();
        (p, m)
    }

    fn rotate(r: [[f64; 3]; 3], p: [f64; 3], t: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|k| r[k][0] * p[0] + r[k][1] * p[1] + r[k][2] * p[2] + t[k])
    }

    #[test]
    fn the_principal_frame_is_invariant_to_rigid_motions() {
        let (p, m) = cloud();
        let (r, c) = principal_frame(&p, &m);
        let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
            - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
        assert!((det - 1.0).abs() < 1e-12, "det {det}");
        let canon = |p: &[[f64; 3]], r: [[f64; 3]; 3], c: [f64; 3]| -> Vec<[f64; 3]> {
            p.iter()
                .map(|q| rotate(r, [q[0] - c[0], q[1] - c[1], q[2] - c[2]], [0.0; 3]))
                .collect()
        };
        let a = canon(&p, r, c);
        // Variances decrease along x, y, z.
        let var = |k: usize| a.iter().zip(&m).map(|(q, w)| w * q[k] * q[k]).sum::<f64>();
        assert!(var(0) > var(1) && var(1) > var(2));
        // A rotated, moved copy has the same principal coordinates.
        let (ca, sa, cb, sb) = (0.3f64.cos(), 0.3f64.sin(), 1.1f64.cos(), 1.1f64.sin());
        let rz = [[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]];
        let rx = [[1.0, 0.0, 0.0], [0.0, cb, -sb], [0.0, sb, cb]];
        let moved: Vec<[f64; 3]> = p
            .iter()
            .map(|q| rotate(rx, rotate(rz, *q, [0.0; 3]), [3.0, -1.0, 0.5]))
            .collect();
        let (r2, c2) = principal_frame(&moved, &m);
        let b = canon(&moved, r2, c2);
        let worst = a
            .iter()
            .zip(&b)
            .flat_map(|(x, y)| (0..3).map(move |k| (x[k] - y[k]).abs()))
            .fold(0.0, f64::max);
        assert!(worst < 1e-9, "{worst}");
        // unrotate inverts the frame.
        let back = unrotate(r2, c2, b[7]);
        assert!((0..3).all(|k| (back[k] - moved[7][k]).abs() < 1e-12));
        // Every candidate flip is a proper rotation.
        for s in CANDIDATES {
            assert_eq!(s.iter().product::<f64>(), 1.0);
        }
    }

    use crate::learned::fixed_matcher::FixedMap;

    #[test]
    fn the_gate_keeps_a_good_map_in_the_given_frame_and_searches_otherwise() {
        let mut params = crate::prepare::PrepareParams::default();
        params.eigen.k = 30;
        params.k_descriptor = 30;
        let shape = crate::prepare::prepare_mesh(
            crate::shapes::torus(20, 10, 1.0, 0.35),
            &crate::mesh::ReadInfo::default(),
            &params,
            &CancelFlag::new(),
        )
        .unwrap();
        for (good, calls) in [(true, 1), (false, 1 + CANDIDATES.len())] {
            let inner = FixedMap::new("m", good);
            let gated = PrincipalFrames::new(inner.clone(), Some(GATE_QUALITY));
            let r = gated
                .match_shapes(&shape, &shape, &CancelFlag::new())
                .unwrap();
            assert_eq!(inner.runs.load(std::sync::atomic::Ordering::SeqCst), calls);
            assert_eq!(r.target_from_source.len(), shape.n_vertices());
            // A deformation fitted in the principal frame comes back in the target's own.
            let d = r.deformed_source.unwrap();
            let worst = d
                .iter()
                .zip(&shape.mesh.positions)
                .flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs()))
                .fold(0.0, f64::max);
            if good {
                assert!(worst < 1e-12, "{worst}");
            }
        }
    }

    #[test]
    fn degenerate_clouds_give_a_finite_frame() {
        for (p, m) in [
            (vec![[1.0, 2.0, 3.0]; 4], vec![1.0; 4]),
            (vec![[0.0; 3]; 3], vec![0.0; 3]),
            (Vec::new(), Vec::new()),
        ] {
            let (r, c) = principal_frame(&p, &m);
            assert!(r.iter().flatten().chain(c.iter()).all(|v| v.is_finite()));
        }
    }
}
