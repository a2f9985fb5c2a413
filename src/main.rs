//! The `pdcmatch` command line: `spectrum`, `match`, `eval`, `bench`, `serve`, `train`,
//! `remesh`, `perturb`, `example`, `models`.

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
    /// List the shipped models (or print one model's card).
    Models(cli::models::ModelsArgs),
    /// Write an example pair to match (a procedural creature in two poses): template.off,
    /// scan.ply.
    Example(cli::example::ExampleArgs),
}

#[derive(Args)]
struct SpectrumArgs {
    /// Mesh file (OFF, OBJ, PLY, STL, glTF, GLB; format detected from content).
    mesh: PathBuf,
    /// Number of eigenpairs.
    #[arg(long, default_value_t = pdcmatch::spectral::eigen::DEFAULT_K, env = "PDCMATCH_K")]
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
        Command::Example(a) => cli::example::run(&a),
        Command::Models(a) => cli::models::run(&a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// Every argument of every subcommand says what it is (`--help` is the only manual most
    /// users read).
    #[test]
    fn every_argument_of_every_subcommand_has_help() {
        let cli = super::Cli::command();
        cli.clone().debug_assert();
        let mut missing = Vec::new();
        for sub in cli.get_subcommands() {
            assert!(sub.get_about().is_some(), "{} has no about", sub.get_name());
            for arg in sub.get_arguments() {
                if arg.get_id() == "help" || arg.get_id() == "version" {
                    continue;
                }
                let help = arg.get_help().map(|h| h.to_string()).unwrap_or_default();
                if help.trim().is_empty() {
                    missing.push(format!("{} {}", sub.get_name(), arg.get_id()));
                }
            }
        }
        assert!(missing.is_empty(), "arguments without help: {missing:?}");
    }

    #[test]
    fn defaults_display_as_they_are_typed() {
        let cli = super::Cli::command();
        let bench = cli.find_subcommand("bench").expect("bench");
        let sample = bench
            .get_arguments()
            .find(|a| a.get_id() == "sample")
            .expect("--sample");
        let defaults: Vec<String> = sample
            .get_default_values()
            .iter()
            .map(|v| v.to_string_lossy().into_owned())
            .collect();
        assert_eq!(defaults, ["2000,0"]);
        let help = bench.clone().render_help().to_string();
        assert!(help.contains("[default: 2000,0]"), "{help}");
    }

    #[test]
    fn train_takes_threads_like_the_other_commands() {
        for sub in ["spectrum", "match", "eval", "bench", "train"] {
            let cli = super::Cli::command();
            let cmd = cli.find_subcommand(sub).expect(sub);
            assert!(
                cmd.get_arguments().any(|a| a.get_id() == "threads"),
                "{sub} has no --threads"
            );
        }
    }
}
