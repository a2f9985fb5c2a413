//! Subcommand implementations of the `pdcmatch` binary.

pub mod bench;
pub mod eval;
pub mod heap;
pub mod matching;
pub mod perturb;
pub mod remesh;
pub mod serve;
pub mod spectrum;
pub mod train;

use pdcmatch::matcher::Matcher;
use pdcmatch::methods::{MatcherOptions, Method, adapted_matcher_for, matcher_for};

/// `--X` / `--no-X` (mutually exclusive) as an on/off choice; neither: the method's default.
pub fn on_off_flag(on: bool, off: bool) -> Option<bool> {
    match (on, off) {
        (true, _) => Some(true),
        (_, true) => Some(false),
        _ => None,
    }
}

/// The pipeline switches `match` and `eval` share.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct PipelineFlags {
    /// Skip the PDC refinement (confidences still come from one EM on the map). Default: on
    /// for `axiomatic`, off for `learned`.
    #[arg(long, conflicts_with = "refine")]
    no_refine: bool,
    /// Run the PDC refinement (the default for `axiomatic` only).
    #[arg(long)]
    refine: bool,
    /// `learned` only: skip the ZoomOut of the network's map, i.e. run the reference's exact
    /// test-time path (parity checks).
    #[arg(long, conflicts_with = "zoomout")]
    no_zoomout: bool,
    /// `learned` only: ZoomOut of the network's map from 100 to 200 eigenpairs (the default).
    #[arg(long)]
    zoomout: bool,
    /// `learned` only: the ZoomOut's start size (default 100; at most 200).
    #[arg(long, conflicts_with = "no_zoomout", value_parser = clap::value_parser!(u16).range(1..))]
    zoomout_from: Option<u16>,
}

impl PipelineFlags {
    pub fn options(&self, threads: usize) -> MatcherOptions {
        MatcherOptions {
            refine: on_off_flag(self.refine, self.no_refine),
            zoomout: on_off_flag(self.zoomout, self.no_zoomout),
            zoomout_from: self.zoomout_from.map(usize::from),
            threads,
        }
    }
}

/// The matcher the `match` and `eval` flags ask for: [`matcher_for`], or with `adapt > 0` the
/// learned method with that many test-time adaptation steps per pair.
pub fn build_matcher(
    method: Method,
    weights: &[std::path::PathBuf],
    options: &MatcherOptions,
    adapt: usize,
) -> anyhow::Result<Box<dyn Matcher>> {
    if adapt == 0 {
        return Ok(matcher_for(method, weights, options)?);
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
    Ok(adapted_matcher_for(weights, options, params)?)
}

#[cfg(test)]
mod tests {
    #[test]
    fn refine_flags_map_to_the_matcher_choice() {
        assert_eq!(super::on_off_flag(false, false), None);
        assert_eq!(super::on_off_flag(true, false), Some(true));
        assert_eq!(super::on_off_flag(false, true), Some(false));
    }
}
