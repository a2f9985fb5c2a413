//! `pdcmatch train --data DIR --sets FAUST_r[,SCAPE] --out DIR [--epochs N] [--resume]`:
//! unsupervised PDCMatch training (see `pdcmatch::train`). Run it in the background and resume
//! it: every random choice derives from the seed and the step, so a resumed run continues
//! exactly where the checkpoint left it.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use pdcmatch::CancelFlag;
use pdcmatch::features::InputKind;
use pdcmatch::train::data::{DataSpec, load};
use pdcmatch::train::{DeformMode, RunOptions, SampleBy, TrainConfig, XyzAugment, run_training};

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum SampleByArg {
    Uniform,
    Area,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum InputArg {
    /// Wave kernel signature, 128 channels (FAUST, SCAPE).
    Wks,
    /// Normalized vertex positions, 3 channels, augmented while training (SMAL).
    Xyz,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum DeformArg {
    /// D x W (PDCMatch).
    Full,
    /// No deformation loss (ULRSSM).
    Off,
    /// W fixed to 1 (D only).
    WFixed,
    /// D fixed to 1 (W only).
    DFixed,
}

#[derive(Args)]
pub struct TrainArgs {
    /// Folder holding the benchmark sets, one folder per set (e.g. ../shared/data; the data is
    /// not shipped with pdcmatch).
    #[arg(long, env = "PDCMATCH_DATA")]
    data: PathBuf,
    /// Comma-separated training sets (their train splits), e.g. FAUST_r,SCAPE.
    #[arg(long, value_delimiter = ',', required = true)]
    sets: Vec<String>,
    /// Output folder: config, JSONL log, checkpoint, best/last weights, loss plot.
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in --out from its checkpoint.
    #[arg(long)]
    resume: bool,
    /// Start a new run from these weights (a model file or a checkpoint) instead of the seeded
    /// initialization (fresh optimizer state and schedule).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Start a new run in --out from another run's `checkpoint.safetensors` (weights, optimizer
    /// state, step and schedule) with this command's loss flags, e.g. `--deform off` from the
    /// step the deformation loss switches on: an ablation arm with the same history. Only loss
    /// settings may differ from that run's.
    #[arg(long, conflicts_with = "init")]
    branch_from: Option<PathBuf>,
    /// Network input of a fresh model: `xyz` (3 channels, the reference's SMAL model) trains
    /// with the reference's augmentation (rotation about y by U(-90, 90) degrees, noise std
    /// 0.01 clipped to 0.05, per-axis scale U(0.9, 1.1)).
    #[arg(long, value_enum, default_value_t = InputArg::Wks)]
    input: InputArg,
    /// Train xyz inputs without that augmentation.
    #[arg(long)]
    no_augment: bool,
    /// Passes over every ordered training pair.
    #[arg(long, default_value_t = 10)]
    epochs: usize,
    /// Cosine period in epochs (default: --epochs).
    #[arg(long)]
    t_max: Option<usize>,
    /// Adam learning rate at the start of the cosine schedule.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Steps before the deformation loss switches on.
    #[arg(long, default_value_t = 1000)]
    middle_iters: u64,
    /// Which deformation loss (the PDC term) to train with.
    #[arg(long, value_enum, default_value_t = DeformArg::Full)]
    deform: DeformArg,
    /// Weight of the deformation loss in the total loss, once it is on (see --middle-iters).
    #[arg(long, default_value_t = 2.0)]
    deform_weight: f64,
    /// EM pass cap (20 = at most 19 passes, as the reference; 2 = a single pass).
    #[arg(long, default_value_t = 20)]
    em_max_iter: usize,
    /// Vertices per shape for the soft maps and the EM (0 = all, as the reference).
    #[arg(long, default_value_t = 0)]
    sample: usize,
    /// How those vertices are drawn: `uniform` (each vertex equally likely, weighted by its
    /// mass) or `area` (drawn in proportion to their mass, weighted by mass over inclusion
    /// probability), which evens out meshes of uneven density.
    #[arg(long, value_enum, default_value_t = SampleByArg::Uniform)]
    sample_by: SampleByArg,
    /// Seed of the initialization, the pair order, the vertex samples and the augmentation
    /// (a run is reproducible from it; --resume continues its streams).
    #[arg(long, default_value_t = 1234)]
    seed: u64,
    /// Held-out shapes per set (the last ones of its train split) for model selection.
    #[arg(long, default_value_t = 5)]
    val_shapes: usize,
    /// Held-out shapes by name instead (comma-separated; each from a set's train split, e.g.
    /// one per species of SMAL_r); replaces --val-shapes.
    #[arg(long, value_delimiter = ',')]
    val_names: Vec<String>,
    /// Validation pairs used (spread over the held-out ordered pairs).
    #[arg(long, default_value_t = 20)]
    val_pairs: usize,
    /// Most landmarks per shape for sets matched by vertex identity (SCAPE).
    #[arg(long, default_value_t = 500)]
    val_landmarks: usize,
    /// Validate on the held-out pairs every N steps, keeping best.safetensors when the error
    /// improves (0 = never).
    #[arg(long, default_value_t = 500)]
    val_every: u64,
    /// Write checkpoint.safetensors (weights, optimizer state and step, for --resume) and the
    /// loss plot every N steps.
    #[arg(long, default_value_t = 100)]
    checkpoint_every: u64,
    /// Stop after this many steps in total, resumed steps included (a checkpoint is written;
    /// default: run every epoch).
    #[arg(long)]
    max_steps: Option<u64>,
    /// Stop after this many minutes in this process (a checkpoint is written; default: no
    /// limit).
    #[arg(long)]
    max_minutes: Option<f64>,
    /// Only the first N training shapes of each set (quick runs; default: all).
    #[arg(long)]
    limit_shapes: Option<usize>,
    /// Prepared shapes (eigenbases) and geodesic rows are cached here.
    #[arg(long, default_value = "target/pdcmatch-cache", env = "PDCMATCH_CACHE")]
    cache_dir: PathBuf,
    /// Threads for the numerical kernels: the shapes' eigensolver, the losses, the network and
    /// validation (0 = all cores).
    #[arg(long, default_value_t = 0, env = "PDCMATCH_THREADS")]
    threads: usize,
}

pub fn run(args: &TrainArgs) -> anyhow::Result<()> {
    super::heap::keep_freed_memory();
    for set in &args.sets {
        super::check_set_dir(&args.data, set, Some("PDCMATCH_DATA"))?;
    }
    if args.threads == 0 {
        return train(args);
    }
    // The training kernels run on rayon's current pool (losses, EM, validation; the network's
    // matrix products too): a pool of --threads threads bounds them all.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads)
        .thread_name(|t| format!("pdcmatch-train-{t}"))
        .build()
        .context("starting the --threads pool")?;
    pool.install(|| train(args))
}

fn train(args: &TrainArgs) -> anyhow::Result<()> {
    let mut cfg = TrainConfig {
        epochs: args.epochs,
        t_max: args.t_max.unwrap_or(args.epochs),
        middle_iters: args.middle_iters,
        seed: args.seed,
        ..TrainConfig::default()
    };
    let input = match args.input {
        InputArg::Wks => InputKind::Wks,
        InputArg::Xyz => InputKind::Xyz,
    };
    if input == InputKind::Xyz {
        cfg.in_channels = 3;
        cfg.augment = (!args.no_augment).then(XyzAugment::default);
    } else if args.no_augment {
        anyhow::bail!("--no-augment applies to --input xyz only");
    }
    cfg.adam.lr = args.lr;
    cfg.loss.deform = match args.deform {
        DeformArg::Full => DeformMode::Full,
        DeformArg::Off => DeformMode::Off,
        DeformArg::WFixed => DeformMode::WFixed,
        DeformArg::DFixed => DeformMode::DFixed,
    };
    cfg.loss.deform_weight = args.deform_weight;
    cfg.loss.em_max_iter = args.em_max_iter;
    cfg.loss.sample = args.sample;
    cfg.loss.sample_by = match args.sample_by {
        SampleByArg::Uniform => SampleBy::Uniform,
        SampleByArg::Area => SampleBy::Area,
    };
    let progress = std::io::stderr().is_terminal();
    let spec = DataSpec {
        data_dir: args.data.clone(),
        sets: args.sets.clone(),
        val_shapes: args.val_shapes,
        val_names: args.val_names.clone(),
        input,
        limit_shapes: args.limit_shapes,
        cache_dir: Some(args.cache_dir.clone()),
        k: cfg.loss.k,
        k_eig: 128,
        threads: args.threads,
    };
    let data = load(&spec, progress).context("loading training data")?;
    eprintln!(
        "{} shapes, {} training pairs per epoch, {} validation pairs available",
        data.shapes.len(),
        data.pairs.len(),
        data.val_pairs.len()
    );
    let opts = RunOptions {
        out_dir: args.out.clone(),
        resume: args.resume,
        init: args.init.clone(),
        branch_from: args.branch_from.clone(),
        checkpoint_every: args.checkpoint_every,
        val_every: args.val_every,
        val_pairs: args.val_pairs,
        val_landmarks: args.val_landmarks,
        max_steps: args.max_steps,
        max_seconds: args.max_minutes.map(|m| m * 60.0),
        geodesic_cache: Some(args.cache_dir.join("geodesics")),
        progress,
    };
    let stop = CancelFlag::new();
    stop_on_signals(&stop)?;
    let summary = run_training(cfg, &data, &opts, &stop)?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

/// SIGINT or SIGTERM (Ctrl-C, the end of a session) sets `stop`: the loop finishes its step and
/// writes a checkpoint, so an interrupted run loses nothing and `--resume` picks it up.
fn stop_on_signals(stop: &CancelFlag) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .build()
        .context("signal runtime")?;
    let stop = stop.clone();
    std::thread::spawn(move || {
        rt.block_on(async {
            use tokio::signal::unix::{SignalKind, signal};
            let (Ok(mut int), Ok(mut term)) = (
                signal(SignalKind::interrupt()),
                signal(SignalKind::terminate()),
            ) else {
                return;
            };
            tokio::select! {
                _ = int.recv() => {}
                _ = term.recv() => {}
            }
            eprintln!("signal received: stopping after this step with a checkpoint");
            stop.cancel();
        });
    });
    Ok(())
}
