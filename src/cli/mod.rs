//! Subcommand implementations of the `pdcmatch` binary.

pub mod bench;
pub mod bench_dnet;
pub mod bench_learned;
pub mod bench_pair;
pub mod bench_train;
pub mod eval;
pub mod matching;
pub mod serve;
pub mod spectrum;
pub mod train;

use pdcmatch::pipeline::{Matcher, Method, adapted_matcher_for, matcher_for};

/// `--refine` / `--no-refine` (mutually exclusive) as the matcher's refinement choice; neither:
/// the method's default.
pub fn refine_flag(refine: bool, no_refine: bool) -> Option<bool> {
    match (refine, no_refine) {
        (true, _) => Some(true),
        (_, true) => Some(false),
        _ => None,
    }
}

/// The matcher the `match` and `eval` flags ask for: [`matcher_for`], or with `adapt > 0` the
/// learned method with that many test-time adaptation steps per pair.
pub fn build_matcher(
    method: Method,
    weights: Option<&std::path::Path>,
    refine: Option<bool>,
    threads: usize,
    adapt: usize,
) -> anyhow::Result<Box<dyn Matcher>> {
    if adapt == 0 {
        return Ok(matcher_for(method, weights, refine, threads)?);
    }
    if method != Method::Learned {
        anyhow::bail!(
            "--adapt needs --method learned (the axiomatic method has no weights to adapt)"
        );
    }
    let params = pdcmatch::learned::AdaptParams {
        steps: adapt,
        ..Default::default()
    };
    Ok(adapted_matcher_for(weights, refine, threads, params)?)
}

#[cfg(test)]
mod tests {
    #[test]
    fn refine_flags_map_to_the_matcher_choice() {
        assert_eq!(super::refine_flag(false, false), None);
        assert_eq!(super::refine_flag(true, false), Some(true));
        assert_eq!(super::refine_flag(false, true), Some(false));
    }
}
