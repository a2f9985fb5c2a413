//! The `pdcmatch` command line: `spectrum`, `match`, `eval`, `bench`, `serve`, `train`,
//! `remesh`, `perturb`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};

mod cli;

#[derive(Parser)]
#[command(
    name = "pdcmatch",
    version,
    about = "Dense non-rigid shape correspondence (PDCMatch)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Prepare one mesh and print its report, eigenvalues, residuals and stage timings.
    Spectrum(SpectrumArgs),
    /// Match two meshes: for every source vertex a target vertex and a confidence.
    Match(cli::matching::MatchArgs),
    /// Evaluate a method on a benchmark set (geodesic error, PCK, AUC, confidence AUROC).
    Eval(cli::eval::EvalArgs),
    /// Benchmarks against the reference figures in ../shared/reference.
    Bench(cli::bench::BenchArgs),
    /// Run the HTTP matching service.
    Serve(pdcmatch::server::ServeArgs),
    /// Train DiffusionNet features without supervision (PDCMatch losses).
    Train(cli::train::TrainArgs),
    /// Anisotropically remeshed copies of a set's shapes, with their ground truth.
    Remesh(cli::remesh::RemeshArgs),
    /// Perturbed copies of a set's shapes (holes, noise, clutter, ...), with their ground truth.
    Perturb(cli::perturb::PerturbArgs),
}

#[derive(Args)]
struct SpectrumArgs {
    /// Mesh file (OFF, OBJ, PLY, STL, glTF, GLB; format detected from content).
    mesh: PathBuf,
    /// Number of eigenpairs.
    #[arg(long, default_value_t = 200, env = "PDCMATCH_K")]
    k: usize,
    /// Threads for the numerical kernels (0 = all cores).
    #[arg(long, default_value_t = 0, env = "PDCMATCH_THREADS")]
    threads: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Spectrum(a) => cli::spectrum::run(&a.mesh, a.k, a.threads, a.json),
        Command::Match(a) => cli::matching::run(&a),
        Command::Eval(a) => cli::eval::run(&a),
        Command::Bench(a) => cli::bench::run(&a),
        Command::Serve(a) => cli::serve::run(&a),
        Command::Train(a) => cli::train::run(&a),
        Command::Remesh(a) => cli::remesh::run(&a),
        Command::Perturb(a) => cli::perturb::run(&a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
