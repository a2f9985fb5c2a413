//! `pdcmatch eval --data DIR --set NAME`: the benchmark harness (see `pdcmatch::eval`).

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use pdcmatch::CancelFlag;
use pdcmatch::eval::dataset::{BenchmarkSet, Split};
use pdcmatch::eval::geodesic_error::DistanceCache;
use pdcmatch::eval::plot::write_pck_plot;
use pdcmatch::eval::report::run_evaluation;
use pdcmatch::pipeline::{Method, matcher_for};
use pdcmatch::prepare::PrepareParams;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum SplitArg {
    Train,
    Test,
    All,
}

#[derive(Args)]
pub struct EvalArgs {
    /// Folder holding the sets (e.g. ../shared/data).
    #[arg(long, env = "PDCMATCH_DATA")]
    data: PathBuf,
    /// Set name: a folder under --data with `off/` and `corres/` (FAUST_r, FAUST_a, SCAPE_a, ...).
    #[arg(long)]
    set: String,
    #[arg(long, value_enum, default_value_t = SplitArg::Test)]
    split: SplitArg,
    #[arg(long, value_enum, default_value_t = Method::Axiomatic)]
    method: Method,
    /// Weights (`.safetensors`) of the `learned` method (required there).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Evaluate only the first N pairs of the (X outer, Y inner) ordered pair list.
    #[arg(long)]
    limit: Option<usize>,
    /// Skip the PDC refinement.
    #[arg(long)]
    no_refine: bool,
    #[arg(long, default_value_t = 200)]
    k: usize,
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
    /// Write a PNG of the PCK curve here.
    #[arg(long)]
    plot: Option<PathBuf>,
}

pub fn run(args: &EvalArgs) -> anyhow::Result<()> {
    let dir = args.data.join(&args.set);
    let set = BenchmarkSet::open(&dir, Some(&args.set))
        .with_context(|| format!("opening {}", dir.display()))?;
    let split = match args.split {
        SplitArg::Train => Split::Train,
        SplitArg::Test => Split::Test,
        SplitArg::All => Split::All,
    };
    let mut params = PrepareParams::default();
    params.eigen.k = args.k;
    params.eigen.threads = args.threads;
    let matcher = matcher_for(
        args.method,
        args.weights.as_deref(),
        !args.no_refine,
        args.threads,
    )?;
    let cache = DistanceCache::new(Some(args.cache_dir.clone()));
    let progress = std::io::stderr().is_terminal();
    let report = run_evaluation(
        &set,
        split,
        args.limit,
        matcher.as_ref(),
        &params,
        &cache,
        progress,
        &CancelFlag::new(),
    )?;
    if let Some(path) = &args.report {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &args.plot {
        let label = format!("{} ({})", report.method, args.set);
        write_pck_plot(
            path,
            &[(label.as_str(), &report.pck_thresholds, &report.pck)],
        )?;
    }
    println!(
        "{} {:?}: {} pairs, mean geodesic error x100 {:.3} (non-self {}), AUC {:.4}, confidence AUROC {}, {:.3} s/pair",
        args.set,
        split,
        report.n_pairs,
        report.mean_geodesic_error,
        report
            .mean_geodesic_error_non_self
            .map_or("-".into(), |v| format!("{v:.3}")),
        report.auc,
        report
            .confidence_auroc
            .map_or("-".into(), |v| format!("{v:.3}")),
        report.seconds_per_pair
    );
    Ok(())
}
