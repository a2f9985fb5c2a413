//! `model: auto`: match a pair with every shipped model and keep the map whose pair quality
//! ([`crate::quality::pair_quality`]) is highest.
//!
//! The models share the pair's preparation (eigenbasis, operators: a [`PreparedShape`] does not
//! depend on the model), so `auto` costs one preparation plus each model's forward and pair work,
//! less than running the models one after another as separate requests. With
//! [`AutoParams::accept_above`] the members run in order and the first map scoring at least that
//! is kept without running the rest (the default model first: a human pair never pays for the
//! animal model when the human model's map is convincing).

use std::sync::Arc;

use crate::cancel::CancelFlag;
use crate::matcher::{MatchError, MatchResult, Matcher, ModelCandidate};
use crate::prepare::PreparedShape;

use super::LearnedError;

/// Parameters of [`AutoMatcher`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AutoParams {
    /// Keep the first member's map whose quality score is at least this, without running the
    /// members after it; `None`: run every member.
    pub accept_above: Option<f64>,
}

/// [`AutoParams::accept_above`]'s default: above the quality of nearly every wrong-model map
/// (docs/experiments.md, "Model choice by quality").
pub const ACCEPT_ABOVE: f64 = 0.9;

impl Default for AutoParams {
    fn default() -> Self {
        Self {
            accept_above: Some(ACCEPT_ABOVE),
        }
    }
}

/// Runs its members in order and keeps the best-scoring map; reports every member it ran in
/// [`MatchResult::model_candidates`].
pub struct AutoMatcher {
    members: Vec<Arc<dyn Matcher>>,
    params: AutoParams,
}

impl AutoMatcher {
    /// `members`: at least one, the preferred first (ties keep the earlier member). They may be
    /// shared with other users of the same models (the service's named models).
    pub fn new(members: Vec<Arc<dyn Matcher>>, params: AutoParams) -> Result<Self, LearnedError> {
        if members.is_empty() {
            return Err(LearnedError::EmptyEnsemble);
        }
        Ok(Self { members, params })
    }
}

impl Matcher for AutoMatcher {
    fn name(&self) -> &str {
        self.members.first().map_or("learned", |m| m.name())
    }

    fn min_eigenpairs(&self) -> usize {
        self.members
            .iter()
            .map(|m| m.min_eigenpairs())
            .max()
            .unwrap_or(1)
    }

    fn match_shapes(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
    ) -> Result<MatchResult, MatchError> {
        let mut best: Option<(f64, MatchResult)> = None;
        let mut candidates = Vec::with_capacity(self.members.len());
        let mut timings = crate::timing::Timings::new();
        for member in &self.members {
            let result = member.match_shapes(source, target, cancel)?;
            let score = result.quality_score(source, target);
            let model = result.model.clone().unwrap_or_else(|| member.name().into());
            // Stages per member, under the model's name without its hash.
            let name = model.rsplit_once('-').map_or(model.as_str(), |(n, _)| n);
            for (stage, ms) in &result.timings.0 {
                timings.add(&format!("{name}/{stage}"), *ms);
            }
            candidates.push(ModelCandidate {
                model,
                quality: score,
            });
            // NaN never wins; a tie keeps the earlier (preferred) member.
            let better = best.as_ref().is_none_or(|(b, _)| score > *b || b.is_nan());
            if better {
                best = Some((score, result));
            }
            if self.params.accept_above.is_some_and(|a| score >= a) {
                break;
            }
        }
        let (_, mut result) =
            best.ok_or_else(|| MatchError::InvalidInput("no model ran".into()))?;
        result.timings = timings;
        result.model_candidates = candidates;
        Ok(result)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::ReadInfo;
    use crate::prepare::{PrepareParams, prepare_mesh};

    use crate::learned::fixed_matcher::FixedMap as Fixed;

    fn shape() -> PreparedShape {
        let mut params = PrepareParams::default();
        params.eigen.k = 40;
        params.k_descriptor = 40;
        let mesh = crate::shapes::torus(24, 12, 1.0, 0.35);
        prepare_mesh(mesh, &ReadInfo::default(), &params, &CancelFlag::new()).unwrap()
    }

    #[test]
    fn auto_keeps_the_map_with_the_higher_quality_in_either_order() {
        let s = shape();
        for good_first in [false, true] {
            let (good, bad) = (Fixed::new("good", true), Fixed::new("bad", false));
            let members: Vec<Arc<dyn Matcher>> = match good_first {
                true => vec![good.clone(), bad.clone()],
                false => vec![bad.clone(), good.clone()],
            };
            let auto = AutoMatcher::new(members, AutoParams { accept_above: None }).unwrap();
            let r = auto.match_shapes(&s, &s, &CancelFlag::new()).unwrap();
            assert_eq!(r.model.as_deref(), Some("good-000000000000"));
            assert_eq!(r.target_from_source[5], 5);
            assert_eq!(r.model_candidates.len(), 2);
            let (qg, qb) = match good_first {
                true => (r.model_candidates[0].quality, r.model_candidates[1].quality),
                false => (r.model_candidates[1].quality, r.model_candidates[0].quality),
            };
            assert!(qg > 0.9 && qb < 0.5, "good {qg}, bad {qb}");
            // Both members' stages are timed, under their model names.
            assert!(r.timings.get("good/fixed").is_some() && r.timings.get("bad/fixed").is_some());
        }
    }

    #[test]
    fn a_convincing_first_map_skips_the_other_models() {
        let s = shape();
        let (good, bad) = (Fixed::new("good", true), Fixed::new("bad", false));
        let auto =
            AutoMatcher::new(vec![good.clone(), bad.clone()], AutoParams::default()).unwrap();
        let r = auto.match_shapes(&s, &s, &CancelFlag::new()).unwrap();
        assert_eq!(r.model_candidates.len(), 1);
        assert_eq!(bad.runs.load(std::sync::atomic::Ordering::SeqCst), 0);
        // A poor first map does not stop the search.
        let (good, bad) = (Fixed::new("good", true), Fixed::new("bad", false));
        let auto =
            AutoMatcher::new(vec![bad.clone(), good.clone()], AutoParams::default()).unwrap();
        let r = auto.match_shapes(&s, &s, &CancelFlag::new()).unwrap();
        assert_eq!(r.model_candidates.len(), 2);
        assert_eq!(r.model.as_deref(), Some("good-000000000000"));
        assert!(AutoMatcher::new(Vec::new(), AutoParams::default()).is_err());
    }
}
