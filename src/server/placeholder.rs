//! `wks-nn`: a deliberately simple, honest [`Matcher`] so the service runs end to end before the
//! real method lands: each source vertex is matched to the target vertex with the nearest WKS
//! descriptor. It is not PDCMatch and is not accurate on symmetric shapes; the service does not
//! depend on it (any `Arc<dyn Matcher>` plugs in).

use std::time::Instant;

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};

use crate::cancel::CancelFlag;
use crate::pipeline::{MatchError, MatchResult, Matcher};
use crate::prepare::PreparedShape;
use crate::timing::Timings;

/// Source rows scored against all targets per block (bounds memory at `BLOCK * n_target`).
const BLOCK: usize = 256;

/// Nearest neighbour in WKS space; confidence from the ratio of the two nearest distances.
#[derive(Clone, Debug, Default)]
pub struct WksNearestNeighbour;

impl Matcher for WksNearestNeighbour {
    fn name(&self) -> &str {
        "wks-nn"
    }

    fn match_shapes(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
    ) -> Result<MatchResult, MatchError> {
        let (s, t) = (&source.wks, &target.wks);
        if s.ncols() != t.ncols() || t.nrows() == 0 {
            return Err(MatchError::InvalidInput(format!(
                "descriptor widths differ ({} vs {}) or the target is empty",
                s.ncols(),
                t.ncols()
            )));
        }
        let mut timings = Timings::new();
        let started = Instant::now();
        let t_norm: Vec<f64> = (0..t.nrows())
            .map(|j| (0..t.ncols()).map(|c| t[(j, c)] * t[(j, c)]).sum())
            .collect();
        let mut map = Vec::with_capacity(s.nrows());
        let mut confidence = Vec::with_capacity(s.nrows());
        let mut scores = Mat::<f64>::zeros(BLOCK.min(s.nrows()), t.nrows());
        for r0 in (0..s.nrows()).step_by(BLOCK) {
            if cancel.is_cancelled() {
                return Err(MatchError::Cancelled);
            }
            let rows = BLOCK.min(s.nrows() - r0);
            // scores = S T^T; squared distance = |s|^2 - 2 s.t + |t|^2.
            let lhs = s.as_ref().subrows(r0, rows);
            matmul(
                scores.as_mut().subrows_mut(0, rows),
                Accum::Replace,
                lhs,
                t.as_ref().transpose(),
                1.0,
                Par::Seq,
            );
            for i in 0..rows {
                let (mut best, mut second, mut arg) = (f64::INFINITY, f64::INFINITY, 0usize);
                for j in 0..t.nrows() {
                    let d = t_norm[j] - 2.0 * scores[(i, j)];
                    if d < best {
                        (second, best, arg) = (best, d, j);
                    } else if d < second {
                        second = d;
                    }
                }
                let s_norm: f64 = (0..s.ncols()).map(|c| lhs[(i, c)] * lhs[(i, c)]).sum();
                let d1 = (best + s_norm).max(0.0).sqrt();
                let d2 = (second + s_norm).max(0.0).sqrt();
                let c = if d2 > 0.0 && d2.is_finite() {
                    1.0 - d1 / d2
                } else {
                    0.0
                };
                map.push(arg as u32);
                confidence.push(if c.is_finite() {
                    c.clamp(0.0, 1.0)
                } else {
                    0.0
                });
            }
        }
        timings.add("p2p", started.elapsed().as_secs_f64() * 1e3);
        let fmap = timings.time("fmap", || pullback_fmap(source, target, &map));
        Ok(MatchResult {
            target_from_source: map,
            confidence,
            fmap_target_from_source: fmap,
            deformed_source: None,
            timings,
            method: self.name().to_string(),
            model: None,
        })
    }
}

/// `[k_t, k_s]`: the transpose of the pull-back map `Phi_s^+ Pi Phi_t` of the point map
/// (`Pi[i, map[i]] = 1`), which equals the source-to-target map for an isometry.
fn pullback_fmap(source: &PreparedShape, target: &PreparedShape, map: &[u32]) -> Mat<f64> {
    let phi_t = &target.basis.evecs;
    let proj_s = &source.basis.evecs_t_mass;
    let (ks, kt) = (proj_s.nrows(), phi_t.ncols());
    let gathered = Mat::<f64>::from_fn(map.len(), kt, |i, c| phi_t[(map[i] as usize, c)]);
    let mut c = Mat::<f64>::zeros(ks, kt);
    matmul(
        c.as_mut(),
        Accum::Replace,
        proj_s.as_ref(),
        gathered.as_ref(),
        1.0,
        Par::Seq,
    );
    c.transpose().to_owned()
}
