//! Validation during training: the reference's test-time path (no refinement; the isometric
//! branch for WKS models, the non-isometric one for xyz models, as the reference tests SMAL)
//! on held-out training shapes, scored by mean geodesic error x 100.

use std::collections::HashMap;

use faer::Par;

use super::TrainError;
use super::data::TrainData;
use crate::eval::dataset::{Correspondence, paired_landmarks};
use crate::eval::geodesic_error::{DistanceCache, DistanceRows, pair_errors};
use crate::features::DiffusionNet;
use crate::fmap::reference_pair::{BasisRef, Branch, normalized_rows, reference_pair};
use crate::timing::Timings;

/// Ground truth of one validation shape: landmark vertices and their distance rows.
struct Truth {
    landmarks: Vec<u32>,
    rows: DistanceRows,
}

/// Validation state: distance rows are computed once per shape (and cached on disk).
pub struct Validator {
    truth: HashMap<usize, Truth>,
    pairs: Vec<(usize, usize)>,
    branch: Branch,
}

/// The test-time branch validation uses for a network with `in_channels` inputs: the
/// non-isometric one (nearest neighbours of the features) for xyz (3), as the reference's SMAL
/// and DT4D tests, else the isometric one (as `pdcmatch match` picks by default).
pub fn validation_branch(in_channels: usize) -> Branch {
    match in_channels {
        3 => Branch::NonIsometric,
        _ => Branch::Isometric,
    }
}

impl Validator {
    /// Up to `max_pairs` of `data.val_pairs` (spread evenly); landmarks of identity-matched
    /// sets (SCAPE: every vertex) thinned to at most `max_landmarks` per shape; pairs are
    /// matched with `branch`.
    pub fn new(
        data: &TrainData,
        max_pairs: usize,
        max_landmarks: usize,
        cache: &DistanceCache,
        branch: Branch,
    ) -> Result<Self, TrainError> {
        let all = &data.val_pairs;
        let take = max_pairs.min(all.len());
        let pairs: Vec<(usize, usize)> = (0..take).map(|i| all[i * all.len() / take]).collect();
        let mut truth = HashMap::new();
        for &(x, y) in &pairs {
            for s in [x, y] {
                if truth.contains_key(&s) {
                    continue;
                }
                let shape = &data.shapes[s];
                let prepared = shape.prepared.as_ref().ok_or_else(|| TrainError::Data {
                    what: shape.train.name.clone(),
                    message: "validation shape was loaded without its prepared data".into(),
                })?;
                let set = data
                    .sets
                    .iter()
                    .find(|b| b.name == shape.set)
                    .and_then(|b| b.shape(&shape.train.name))
                    .ok_or_else(|| TrainError::Data {
                        what: shape.train.name.clone(),
                        message: "not found in its set".into(),
                    })?;
                let n = prepared.n_vertices();
                let landmarks = match &set.correspondence {
                    Correspondence::Identity => {
                        let stride = n.div_ceil(max_landmarks.max(1));
                        (0..n as u32).step_by(stride.max(1)).collect()
                    }
                    c => c
                        .landmarks(n, &shape.train.name)
                        .map_err(|e| TrainError::Data {
                            what: shape.train.name.clone(),
                            message: e.to_string(),
                        })?,
                };
                let rows = cache
                    .rows(&shape.train.name, &prepared.mesh, &landmarks)
                    .map_err(|e| TrainError::Data {
                        what: shape.train.name.clone(),
                        message: e.to_string(),
                    })?;
                truth.insert(s, Truth { landmarks, rows });
            }
        }
        Ok(Self {
            truth,
            pairs,
            branch,
        })
    }

    pub fn n_pairs(&self) -> usize {
        self.pairs.len()
    }

    /// Mean geodesic error x 100 over every landmark of every validation pair (the reference's
    /// pooled mean), with the network in eval mode.
    pub fn evaluate(&self, net: &DiffusionNet, data: &TrainData) -> Result<f64, TrainError> {
        let net_err = |e: String| TrainError::Data {
            what: "validation".into(),
            message: e,
        };
        let mut features = HashMap::new();
        for &s in self.truth.keys() {
            let f = net
                .forward(&data.shapes[s].train.inputs, false)
                .map_err(|e| net_err(e.to_string()))?;
            let (n, d) = f.dims2().map_err(|e| net_err(e.to_string()))?;
            let v: Vec<f32> = f
                .flatten_all()
                .and_then(|t| t.to_vec1())
                .map_err(|e| net_err(e.to_string()))?;
            features.insert(
                s,
                normalized_rows(&v, n, d).map_err(|e| net_err(e.to_string()))?,
            );
        }
        let (mut sum, mut count) = (0.0, 0usize);
        for &(x, y) in &self.pairs {
            // The harness convention: source = Y is matched onto target = X, error on X.
            let (px, py) = match (&data.shapes[x].prepared, &data.shapes[y].prepared) {
                (Some(a), Some(b)) => (a, b),
                _ => return Err(net_err("validation shape without prepared data".into())),
            };
            let k = data.shapes[x].train.evals.len();
            let maps = reference_pair(
                features[&y].as_ref(),
                features[&x].as_ref(),
                BasisRef {
                    evecs: py.basis.evecs.as_ref(),
                    evecs_t_mass: py.basis.evecs_t_mass.as_ref(),
                },
                BasisRef {
                    evecs: px.basis.evecs.as_ref(),
                    evecs_t_mass: px.basis.evecs_t_mass.as_ref(),
                },
                k,
                self.branch,
                None,
                Par::rayon(0),
                &mut Timings::new(),
            )
            .map_err(|e| net_err(e.to_string()))?;
            let (tx, ty) = (&self.truth[&x], &self.truth[&y]);
            // Landmarks cut away on either shape (`0` in a .vts) have no error to measure.
            let (lx, ly) = paired_landmarks(&tx.landmarks, &ty.landmarks)
                .map_err(|e| net_err(e.to_string()))?;
            let errs = pair_errors(&tx.rows, &lx, &ly, &maps.target_from_source)
                .map_err(|e| net_err(e.to_string()))?;
            sum += errs.iter().sum::<f64>();
            count += errs.len();
        }
        if count == 0 {
            return Err(net_err("no validation landmarks".into()));
        }
        Ok(100.0 * sum / count as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn xyz_models_validate_on_the_non_isometric_branch() {
        assert_eq!(validation_branch(3), Branch::NonIsometric);
        assert_eq!(validation_branch(128), Branch::Isometric);
    }
}
