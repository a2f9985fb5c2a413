//! `pdcmatch eval --data DIR --set NAME`: the benchmark harness (see `pdcmatch::eval`).
//!
//! Landmarks whose match lies on another connected component of the target are scored as the
//! largest finite geodesic distance from their truth vertex and counted (see
//! `pdcmatch::eval::landmark_errors`); the `after_help` below says so in `--help`.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use pdcmatch::CancelFlag;
use pdcmatch::eval::dataset::{BenchmarkSet, Split};
use pdcmatch::eval::geodesic_error::DistanceCache;
use pdcmatch::eval::pairs::PairList;
use pdcmatch::eval::plot::write_pck_plot;
use pdcmatch::eval::protocol::Protocol;
use pdcmatch::eval::report::run_pair_list_recording;
use pdcmatch::methods::Method;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum SplitArg {
    Train,
    Test,
    All,
}

/// Shown after the options in `pdcmatch eval --help`.
const AFTER_HELP: &str = "\
Errors are geodesic distances on the target scaled to unit area (reported x100). A landmark whose \
matched vertex cannot be reached from its truth vertex on the target's edge graph (the target has \
several connected components) is scored as the largest finite geodesic distance from that truth \
vertex, as if the match were as far as possible on the truth's own component; such landmarks \
count in every mean and are counted in `unreachable_landmarks` (per pair and in total) and in \
the summary line. No error is ever infinite.";

impl SplitArg {
    pub fn split(self) -> Split {
        match self {
            SplitArg::Train => Split::Train,
            SplitArg::Test => Split::Test,
            SplitArg::All => Split::All,
        }
    }
}

#[derive(Args)]
#[command(after_help = AFTER_HELP)]
pub struct EvalArgs {
    /// Folder holding the benchmark sets, one folder per set (e.g. ../shared/data; the data is
    /// not shipped with pdcmatch).
    #[arg(long, env = "PDCMATCH_DATA")]
    data: PathBuf,
    /// Set name: a folder under --data with `off/` and `corres/` (FAUST_r, FAUST_a, SCAPE_a, ...).
    #[arg(long)]
    set: String,
    /// Which split's shapes form the ordered pairs (ignored with --pairs).
    #[arg(long, value_enum, default_value_t = SplitArg::Test)]
    split: SplitArg,
    /// Evaluate the pairs listed in this file, in file order, instead of every ordered pair of
    /// --split: one pair a line, `X Y` or `X,Y` (shape names of the set, i.e. mesh file stems
    /// under off/, any split), blank lines and `#` comments ignored. A line `X Y` is the
    /// benchmark pair (X, Y): Y is matched onto X and the error is measured on X.
    #[arg(long, conflicts_with = "split")]
    pairs: Option<PathBuf>,
    /// Matching method.
    #[arg(long, value_enum, default_value_t = Method::default())]
    method: Method,
    /// Weights (`.safetensors` model files or `pdcmatch train` checkpoints) of the `learned`
    /// method; several, comma-separated, form an ensemble (default: the embedded model).
    #[arg(long, value_delimiter = ',')]
    weights: Vec<PathBuf>,
    /// Evaluate only the first N pairs: of the (X outer, Y inner) ordered pair list, or of the
    /// --pairs file (default: all).
    #[arg(long)]
    limit: Option<usize>,
    #[command(flatten)]
    pipeline: super::PipelineFlags,
    /// Test-time adaptation (`learned` only): N Adam steps of the unsupervised losses on each
    /// pair before matching it, from the same weights every time (the paper's FAUST_a and
    /// SCAPE_a setting: 12). It adapts one network: the one `--weights` file, or without it
    /// the embedded model (several --weights are refused). About 0.9 s per step for two
    /// 5k-vertex shapes on 2 cores. Default: none (`--protocol plain`) or the protocol's.
    #[arg(long)]
    adapt: Option<usize>,
    /// `plain`: every pair matched as the service matches it. `reference`: the reference's test
    /// configuration for the set (SPEC section 8): 12 adaptation steps per pair on FAUST_a and
    /// SCAPE_a (the paper's protocol for its numbers there), 15 with the Dirichlet term on
    /// SMAL_r, none on FAUST_r and SCAPE; settings it cannot reproduce (DT4D) and unknown sets
    /// are refused.
    #[arg(long, value_enum, default_value_t = Protocol::Plain)]
    protocol: Protocol,
    /// Eigenpairs per shape.
    #[arg(long, default_value_t = pdcmatch::spectral::eigen::DEFAULT_K)]
    k: usize,
    /// Threads for the numerical kernels (0 = all cores).
    #[arg(long, default_value_t = 0, env = "PDCMATCH_THREADS")]
    threads: usize,
    /// Where Dijkstra distance rows are cached between runs.
    #[arg(
        long,
        default_value = "target/pdcmatch-cache/geodesics",
        env = "PDCMATCH_GEODESIC_CACHE"
    )]
    cache_dir: PathBuf,
    /// Write the full JSON report here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Write the per-landmark confidence signals and errors here as CSV (for fitting the
    /// confidence's weights on training pairs: scripts/fit_confidence.py).
    #[arg(long)]
    confidence_signals: Option<PathBuf>,
    /// Write a PNG of the PCK curve here.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// The reference run's results (`reference-results.json`): its PCK curve for this set is
    /// drawn next to ours and its mean error printed.
    #[arg(long)]
    reference: Option<PathBuf>,
}

/// The JSON report: the harness's [`pdcmatch::eval::EvalReport`] and how the set was run.
#[derive(serde::Serialize)]
struct ProtocolReport<'a> {
    protocol: Protocol,
    /// Test-time adaptation steps per pair (0: none).
    adapt_steps: usize,
    /// Weight of the Dirichlet term in the adaptation (0: off).
    adapt_w_dirichlet: f64,
    #[serde(flatten)]
    report: &'a pdcmatch::eval::EvalReport,
}

/// `(mean error x100, pck thresholds, pck)` of a reference run.
type ReferenceCurve = (f64, Vec<f64>, Vec<f64>);

/// The reference run's curve for `set`, if present.
fn reference_curve(path: &std::path::Path, set: &str) -> anyhow::Result<Option<ReferenceCurve>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text)?;
    let Some(d) = v.get("datasets").and_then(|d| d.get(set)) else {
        return Ok(None);
    };
    let nums = |key: &str| -> Vec<f64> {
        d.get(key)
            .and_then(|a| a.as_array())
            .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
            .unwrap_or_default()
    };
    let mean = d
        .get("mean_geodesic_error_x100")
        .and_then(|m| m.as_f64())
        .unwrap_or(f64::NAN);
    Ok(Some((mean, nums("pck_thresholds"), nums("pck"))))
}

pub fn run(args: &EvalArgs) -> anyhow::Result<()> {
    // Before the set is read: a protocol that cannot run fails fast.
    let adaptation = args.protocol.adaptation(&args.set, args.adapt)?;
    let adapt_steps = adaptation.steps;
    if args.protocol == Protocol::Reference {
        if adapt_steps > 0 && args.method != Method::Learned {
            anyhow::bail!(
                "--protocol reference adapts the network on {} ({adapt_steps} steps per pair), which needs --method learned",
                args.set
            );
        }
        let dirichlet = match adaptation.w_dirichlet {
            0.0 => String::new(),
            w => format!(" with the Dirichlet term at weight {w}"),
        };
        eprintln!(
            "protocol reference for {}: {adapt_steps} test-time adaptation steps per pair{dirichlet}",
            args.set
        );
    }
    super::check_set_dir(&args.data, &args.set, Some("PDCMATCH_DATA"))?;
    let dir = args.data.join(&args.set);
    let set = BenchmarkSet::open(&dir, Some(&args.set))
        .with_context(|| format!("opening {}", dir.display()))?;
    let split = args.split.split();
    let matcher = super::build_matcher(
        args.method,
        &args.weights,
        &args.pipeline.options(args.threads),
        adaptation,
    )?;
    let params = args
        .pipeline
        .prepare_params(matcher.as_ref(), args.k, args.threads)?;
    let cache = DistanceCache::new(Some(args.cache_dir.clone()));
    let progress = std::io::stderr().is_terminal();
    let pairs = match &args.pairs {
        Some(path) => PairList::from_file(path, &set)?,
        None => PairList::split(&set, split),
    }
    .limited(args.limit);
    let mut signals_file = match &args.confidence_signals {
        Some(path) => Some(std::io::BufWriter::new(
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
        )),
        None => None,
    };
    let report = run_pair_list_recording(
        &set,
        &pairs,
        matcher.as_ref(),
        &params,
        &cache,
        progress,
        &CancelFlag::new(),
        signals_file.as_mut().map(|w| w as &mut dyn std::io::Write),
    )?;
    if let Some(mut w) = signals_file {
        use std::io::Write;
        w.flush().context("writing the confidence signals")?;
    }
    if let Some(path) = &args.report {
        let with_protocol = ProtocolReport {
            protocol: args.protocol,
            adapt_steps,
            adapt_w_dirichlet: adaptation.w_dirichlet,
            report: &report,
        };
        std::fs::write(path, serde_json::to_string_pretty(&with_protocol)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let reference = match &args.reference {
        Some(path) => reference_curve(path, &args.set)?,
        None => None,
    };
    if let Some((mean, _, _)) = &reference {
        println!(
            "reference run (learned PDCMatch weights) on {}: mean geodesic error x100 {mean:.3}",
            args.set
        );
    }
    if let Some(path) = &args.plot {
        let label = format!("{} ({})", report.method, args.set);
        let mut curves: Vec<(&str, &[f64], &[f64])> =
            vec![(label.as_str(), &report.pck_thresholds, &report.pck)];
        if let Some((_, t, p)) = &reference {
            curves.push(("pdcmatch reference (learned)", t, p));
        }
        write_pck_plot(path, &curves)?;
    }
    println!(
        "{} ({}): {} pairs, mean geodesic error x100 {:.3} (non-self {}), AUC {:.4}, confidence AUROC {}, mean quality {}, {} unreachable landmarks of {}, {:.3} s/pair",
        args.set,
        report.pairs_from,
        report.n_pairs,
        report.mean_geodesic_error,
        report
            .mean_geodesic_error_non_self
            .map_or("-".into(), |v| format!("{v:.3}")),
        report.auc,
        report
            .confidence_auroc
            .map_or("-".into(), |v| format!("{v:.3}")),
        mean_quality(&report).map_or("-".into(), |v| format!("{v:.3}")),
        report.unreachable_landmarks,
        report.n_landmark_errors,
        report.seconds_per_pair
    );
    Ok(())
}

/// The mean pair-level quality score of the pairs that have one.
fn mean_quality(report: &pdcmatch::eval::EvalReport) -> Option<f64> {
    let q: Vec<f64> = report
        .pairs
        .iter()
        .filter_map(|p| p.scores.quality.map(|q| q.score))
        .collect();
    (!q.is_empty()).then(|| q.iter().sum::<f64>() / q.len() as f64)
}
