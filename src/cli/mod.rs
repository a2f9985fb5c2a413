//! Subcommand implementations of the `pdcmatch` binary.

pub mod bench;
pub mod eval;
pub mod example;
pub mod heap;
pub mod matching;
pub mod models;
pub mod perturb;
pub mod remesh;
pub mod serve;
pub mod spectrum;
pub mod train;

use std::path::Path;

use pdcmatch::learned::registry::ModelChoice;
use pdcmatch::matcher::Matcher;
use pdcmatch::methods::{MatcherOptions, Method, adapted_matcher_for, matcher_for};

/// Where the benchmark data comes from: the end of every error about a missing data folder or
/// set.
pub const DATA_SOURCE: &str = "The benchmark sets (FAUST_r, FAUST_a, SCAPE, SCAPE_a, SMAL_r) come \
from the shared research data folder and are not redistributed with pdcmatch; they are expected \
at ../shared/data, one folder per set with off/ (meshes) and corres/ (ground truth)";

/// Checks that `data/set` is a benchmark set (it has `off/`); otherwise the error says what is
/// missing, where the data comes from and how to point at it (`--data`, or `env` when the
/// flag has one).
pub fn check_set_dir(data: &Path, set: &str, env: Option<&str>) -> anyhow::Result<()> {
    let dir = data.join(set);
    if dir.join("off").is_dir() {
        return Ok(());
    }
    let what = if !data.is_dir() {
        format!("data folder {} not found", data.display())
    } else if !dir.is_dir() {
        let mut sets: Vec<String> = std::fs::read_dir(data)
            .map(|entries| {
                entries
                    .filter_map(Result::ok)
                    .filter(|e| e.path().join("off").is_dir())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .collect()
            })
            .unwrap_or_default();
        sets.sort();
        let found = match sets.is_empty() {
            true => "no sets there".to_string(),
            false => format!("sets there: {}", sets.join(", ")),
        };
        format!("set {set} not found in {} ({found})", data.display())
    } else {
        format!("{} has no off/ folder of meshes", dir.display())
    };
    let flag = match env {
        Some(var) => format!("--data DIR (or {var}=DIR)"),
        None => "--data DIR".to_string(),
    };
    anyhow::bail!(
        "{what}. {DATA_SOURCE}. Pass {flag} to point at the folder that holds the sets. Without \
         the data, `pdcmatch example --out examples/` writes a pair to try `pdcmatch match` on."
    )
}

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
    /// `learned` only: how the ZoomOut's point maps are searched: `warm` (the default) from the
    /// previous step's map by a local search on the target mesh, or `exhaustive` against every
    /// target vertex at every step (the previous default, about 2.5x the ZoomOut's time).
    #[arg(long, value_enum, conflicts_with = "no_zoomout")]
    zoomout_search: Option<pdcmatch::learned::ZoomOutSearch>,
    /// `learned` only: the shipped model to run (`pdcmatch models` lists them), or `auto`: run
    /// each and keep the map with the higher pair quality. Default: pdcmatch_faust_scape.
    /// Not with --weights.
    #[arg(long, value_name = "NAME", value_parser = parse_model)]
    model: Option<ModelChoice>,
    /// `learned` with an xyz model (pdcmatch_smal): `as-given` feeds positions in the caller's
    /// frame (the model expects y up); `principal` matches in both shapes' principal frames,
    /// trying four source orientations and keeping the best-scoring map; `gated` (the default)
    /// as given, and the principal frames too when that map's quality is below 0.8.
    #[arg(long, value_enum)]
    orientation: Option<pdcmatch::learned::orient::Orientation>,
    /// Match every boundary as it is. By default, boundary loops of the main part shorter than
    /// sqrt(its area) (holes, a stump) are closed with a patch for matching; the result never
    /// points into a patch.
    #[arg(long)]
    keep_holes: bool,
}

/// `--model`: a shipped model's name or `auto`.
fn parse_model(name: &str) -> Result<ModelChoice, String> {
    name.parse()
        .map_err(|e: pdcmatch::learned::LearnedError| e.to_string())
}

impl PipelineFlags {
    /// The preparation for `matcher` with `k` eigenpairs, as these flags ask.
    pub fn prepare_params(
        &self,
        matcher: &dyn pdcmatch::matcher::Matcher,
        k: usize,
        threads: usize,
    ) -> Result<pdcmatch::prepare::PrepareParams, pdcmatch::methods::MatcherError> {
        let mut params = pdcmatch::prepare::PrepareParams::for_method(matcher, k, threads)?;
        if self.keep_holes {
            params.fill_holes = None;
        }
        Ok(params)
    }

    pub fn options(&self, threads: usize) -> MatcherOptions {
        MatcherOptions {
            refine: on_off_flag(self.refine, self.no_refine),
            zoomout: on_off_flag(self.zoomout, self.no_zoomout),
            zoomout_from: self.zoomout_from.map(usize::from),
            zoomout_search: self.zoomout_search,
            threads,
            feature_cache_bytes: None,
            model: self.model.unwrap_or_default(),
            orientation: self.orientation,
        }
    }
}

/// The matcher the `match` and `eval` flags ask for: [`matcher_for`], or with
/// `adaptation.steps > 0` the learned method with that test-time adaptation per pair.
pub fn build_matcher(
    method: Method,
    weights: &[std::path::PathBuf],
    options: &MatcherOptions,
    adaptation: pdcmatch::eval::protocol::Adaptation,
) -> anyhow::Result<Box<dyn Matcher>> {
    if adaptation.steps == 0 {
        return Ok(matcher_for(method, weights, options)?);
    }
    if method != Method::Learned {
        anyhow::bail!(
            "--adapt needs --method learned (the axiomatic method has no weights to adapt)"
        );
    }
    let params = pdcmatch::learned::AdaptParams {
        steps: adaptation.steps,
        w_dirichlet: adaptation.w_dirichlet,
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

    #[test]
    fn a_missing_set_says_where_the_data_comes_from() {
        let root = std::env::temp_dir().join(format!("pdcmatch-data-hint-{}", std::process::id()));
        std::fs::create_dir_all(root.join("FAUST_r/off")).unwrap();
        let missing_dir =
            super::check_set_dir(&root.join("nope"), "FAUST_r", Some("PDCMATCH_DATA"))
                .unwrap_err()
                .to_string();
        assert!(
            missing_dir.contains("data folder") && missing_dir.contains("nope"),
            "{missing_dir}"
        );
        assert!(
            missing_dir.contains("../shared/data")
                && missing_dir.contains("--data DIR (or PDCMATCH_DATA=DIR)"),
            "{missing_dir}"
        );
        let missing_set = super::check_set_dir(&root, "SCAPE", None)
            .unwrap_err()
            .to_string();
        assert!(
            missing_set.contains("set SCAPE not found")
                && missing_set.contains("sets there: FAUST_r"),
            "{missing_set}"
        );
        assert!(super::check_set_dir(&root, "FAUST_r", None).is_ok());
        std::fs::remove_dir_all(&root).ok();
    }
}
