//! `model: auto`: match a pair with every shipped model and keep the map whose pair quality
//! ([`crate::quality::pair_quality`]) is highest.
//!
//! The models share the pair's preparation (eigenbasis, operators: a [`PreparedShape`] does not
//! depend on the model), so `auto` costs one preparation plus each model's forward and pair work,
//! less than running the models one after another as separate requests. With
//! [`AutoParams::accept_above`] the members run in order and the first map scoring at least that
//! is kept without running the rest (the default model first: a human pair never pays for the
//! animal model when the human model's map is convincing).
//!
//! Models are compared by their first looks ([`Matcher::first_look`]: the learned method
//! without its quality-gated refinement, which on the wrong model's map is the most expensive
//! stage of all and is wasted there); only the model kept runs its full match, and only when
//! its first look was not already that.

use std::sync::Arc;

use crate::cancel::CancelFlag;
use crate::matcher::{FirstLook, MatchError, MatchResult, Matcher, ModelCandidate};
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
        let mut best: Option<(f64, FirstLook, usize)> = None;
        let mut candidates = Vec::with_capacity(self.members.len());
        let mut timings = crate::timing::Timings::new();
        for (index, member) in self.members.iter().enumerate() {
            let look = member.first_look(source, target, cancel)?;
            let result = &look.result;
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
            let better = best
                .as_ref()
                .is_none_or(|(b, _, _)| score > *b || b.is_nan());
            if better {
                best = Some((score, look, index));
            }
            if self.params.accept_above.is_some_and(|a| score >= a) {
                break;
            }
        }
        let (_, look, index) =
            best.ok_or_else(|| MatchError::InvalidInput("no model ran".into()))?;
        let mut result = if look.complete {
            look.result
        } else {
            // The kept model's full match (its gated stages), timed under "finish/".
            let full = self.members[index].match_shapes(source, target, cancel)?;
            for (stage, ms) in &full.timings.0 {
                timings.add(&format!("finish/{stage}"), *ms);
            }
            full
        };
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

    /// A model whose first look is incomplete: the full match runs only if auto keeps it.
    struct Staged {
        inner: Arc<Fixed>,
        looks: std::sync::atomic::AtomicUsize,
        full: std::sync::atomic::AtomicUsize,
    }

    impl Matcher for Staged {
        fn name(&self) -> &str {
            "learned"
        }

        fn match_shapes(
            &self,
            source: &PreparedShape,
            target: &PreparedShape,
            cancel: &CancelFlag,
        ) -> Result<MatchResult, MatchError> {
            self.full.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            let mut r = self.inner.match_shapes(source, target, cancel)?;
            r.timings.add("gated", 1.0);
            Ok(r)
        }

        fn first_look(
            &self,
            source: &PreparedShape,
            target: &PreparedShape,
            cancel: &CancelFlag,
        ) -> Result<FirstLook, MatchError> {
            self.looks.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            Ok(FirstLook {
                result: self.inner.match_shapes(source, target, cancel)?,
                complete: false,
            })
        }
    }

    #[test]
    fn only_the_kept_model_runs_its_full_match() {
        use std::sync::atomic::Ordering::SeqCst;
        let s = shape();
        let staged = |identity| {
            Arc::new(Staged {
                inner: Fixed::new(if identity { "good" } else { "bad" }, identity),
                looks: Default::default(),
                full: Default::default(),
            })
        };
        let (good, bad) = (staged(true), staged(false));
        let members: Vec<Arc<dyn Matcher>> = vec![bad.clone(), good.clone()];
        let auto = AutoMatcher::new(members, AutoParams { accept_above: None }).unwrap();
        let r = auto.match_shapes(&s, &s, &CancelFlag::new()).unwrap();
        assert_eq!(r.model.as_deref(), Some("good-000000000000"));
        assert_eq!((good.looks.load(SeqCst), good.full.load(SeqCst)), (1, 1));
        assert_eq!((bad.looks.load(SeqCst), bad.full.load(SeqCst)), (1, 0));
        assert!(r.timings.get("finish/gated").is_some());
        // A complete first look is kept as it is: one run.
        let fixed = Fixed::new("good", true);
        let auto = AutoMatcher::new(vec![fixed.clone()], AutoParams::default()).unwrap();
        auto.match_shapes(&s, &s, &CancelFlag::new()).unwrap();
        assert_eq!(fixed.runs.load(SeqCst), 1);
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
