//! `pdcmatch bench`: timings of the per-shape preparation on a benchmark mesh, printed next to
//! the reference's CPU figures (../shared/reference/reference-results.json, same machine) and,
//! with `--scipy`, next to scipy's `eigsh` measured in the same run.

mod dnet;
mod learned;
mod pair;
mod stats;
mod train;

use stats::{median, peak_rss_mib};

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use clap::{Args, ValueEnum};
use pdcmatch::CancelFlag;
use pdcmatch::mesh::{ReadInfo, ReadLimits, read_mesh};
use pdcmatch::prepare::{PrepareParams, prepare_bytes, prepare_mesh};
use pdcmatch::shapes;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum BenchKind {
    /// Whole per-shape preparation (read .. WKS) on one mesh, several repeats.
    Prepare,
    /// A large mesh made by midpoint-subdividing a benchmark mesh: time and peak memory.
    Large,
    /// The learned method: DiffusionNet forward and the whole uncached pair (FAUST_r 080/081).
    Learned,
    /// Seconds per training step (FAUST_r 080/081), by stage, for each `--sample`.
    Train,
    /// DiffusionNet alone: eval forward and train-mode forward + backward (FAUST_r 080).
    Dnet,
    /// One method's (`--method`) per-pair stages on two prepared shapes (FAUST_r 080 -> 081)
    /// at each `--levels` subdivision level: preparation, medians and peak RSS.
    Pair,
}

#[derive(Args)]
pub struct BenchArgs {
    /// What to benchmark.
    #[arg(value_enum)]
    kind: BenchKind,
    /// Mesh to prepare (default: FAUST_r tr_reg_080 under --shared); `pair`: the source.
    #[arg(long)]
    mesh: Option<PathBuf>,
    /// `pair`: the target mesh (default: FAUST_r tr_reg_081 under --shared).
    #[arg(long)]
    target_mesh: Option<PathBuf>,
    /// The shared folder with data/ and reference/.
    #[arg(long, default_value = "../shared", env = "PDCMATCH_SHARED")]
    shared: PathBuf,
    /// Eigenpairs per shape.
    #[arg(long, default_value_t = pdcmatch::spectral::eigen::DEFAULT_K)]
    k: usize,
    /// Timed runs of each measurement; the medians are reported (`prepare` and `learned` use at
    /// least one; `--scipy` adds as many interleaved scipy/pdcmatch rounds, at most nine).
    #[arg(long, default_value_t = 7)]
    repeats: usize,
    /// Threads for the numerical kernels (0 = all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Midpoint subdivisions for `large` (each multiplies the vertex count by about 4).
    #[arg(long, default_value_t = 2)]
    subdivide: u32,
    /// Eigensolver block size: vectors added to the Krylov basis per step (tuning; default 8).
    #[arg(long)]
    block_size: Option<usize>,
    /// Eigensolver Krylov basis size, in vectors (tuning; default max(2k, k + 64) + 48 rounded
    /// up to a multiple of the block size).
    #[arg(long)]
    basis_size: Option<usize>,
    /// Eigensolver convergence tolerance on the relative Ritz residual (tuning; default 1e-9).
    #[arg(long)]
    eigen_tol: Option<f64>,
    /// Also time scipy's eigsh on the same problem (needs python3 with numpy and scipy).
    #[arg(long)]
    scipy: bool,
    /// Weights for `learned` (default: reference/weights/pdcmatch_faust.safetensors under
    /// --shared).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Soft-map vertex samples for `train` (0 = all vertices), comma-separated. With
    /// `--weights`, `train` also compares the subsampled loss's gradient with the full one.
    #[arg(long, value_delimiter = ',', default_value = "2000,0")]
    sample: Vec<usize>,
    /// Subdivision levels for `pair` (0: the 5k-vertex meshes, 1: ~20k, 2: ~80k).
    #[arg(long, value_delimiter = ',', default_values_t = vec![0])]
    levels: Vec<u32>,
    /// The method `pair` times (the embedded model for `learned`).
    #[arg(long, value_enum, default_value_t = pdcmatch::methods::Method::Axiomatic)]
    method: pdcmatch::methods::Method,
}

fn reference_per_shape(shared: &Path) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(shared.join("reference/reference-results.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v.get("timings")?.get("per_shape").cloned()
}

pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    let mesh_path = args
        .mesh
        .clone()
        .unwrap_or_else(|| args.shared.join("data/FAUST_r/off/tr_reg_080.off"));
    if args.mesh.is_none() && !mesh_path.is_file() {
        bail!(
            "{} not found (the default benchmark mesh). {}. Pass --shared DIR (or \
             PDCMATCH_SHARED=DIR) for the folder that holds data/, or --mesh FILE.",
            mesh_path.display(),
            super::DATA_SOURCE
        );
    }
    let bytes =
        std::fs::read(&mesh_path).with_context(|| format!("reading {}", mesh_path.display()))?;
    let mut params = PrepareParams::default();
    params.eigen.k = args.k;
    params.eigen.threads = args.threads;
    if let Some(b) = args.block_size {
        params.eigen.block_size = b;
    }
    params.eigen.basis_size = args.basis_size.or(params.eigen.basis_size);
    if let Some(tol) = args.eigen_tol {
        params.eigen.tol = tol;
    }
    match args.kind {
        BenchKind::Prepare => bench_prepare(args, &mesh_path, &bytes, &params),
        BenchKind::Large => bench_large(args, &bytes, &params),
        BenchKind::Learned => learned::run(
            &args.shared,
            args.weights.clone(),
            &params,
            args.repeats,
            args.threads,
        ),
        BenchKind::Train => train::run(
            &args.shared,
            args.repeats,
            &args.sample,
            args.weights.as_deref(),
        ),
        BenchKind::Pair => pair::run(
            &args.shared,
            args.method,
            (args.mesh.as_deref(), args.target_mesh.as_deref()),
            &params,
            &args.levels,
            args.repeats,
            args.threads,
        ),
        BenchKind::Dnet => dnet::run(
            &args.shared,
            args.mesh.clone(),
            args.weights.clone(),
            &params,
            args.repeats,
        ),
    }
}

fn bench_prepare(
    args: &BenchArgs,
    path: &Path,
    bytes: &[u8],
    params: &PrepareParams,
) -> anyhow::Result<()> {
    let name = path.file_name().and_then(|n| n.to_str());
    let mut stages: Vec<(String, Vec<f64>)> = Vec::new();
    let mut n = 0;
    for _ in 0..args.repeats.max(1) {
        let t = Instant::now();
        let shape = prepare_bytes(bytes, name, params, &CancelFlag::new())?;
        let total = t.elapsed().as_secs_f64() * 1e3;
        n = shape.n_vertices();
        for (s, ms) in shape
            .timings
            .0
            .iter()
            .chain(std::iter::once(&("total".to_string(), total)))
        {
            match stages.iter_mut().find(|(name, _)| name == s) {
                Some((_, v)) => v.push(*ms),
                None => stages.push((s.clone(), vec![*ms])),
            }
        }
    }
    println!(
        "pdcmatch prepare: {} ({n} vertices, k = {}, threads = {}, {} repeats, medians)",
        path.display(),
        args.k,
        args.threads,
        args.repeats
    );
    let reference = reference_per_shape(&args.shared);
    let ref_s = |key: &str| {
        reference
            .as_ref()
            .and_then(|r| r.get(key)?.get("median_s")?.as_f64())
    };
    // Reference stage names (official PyTorch/scipy code on this machine) for our stages.
    let ref_for = |stage: &str| -> Option<(&str, f64)> {
        match stage {
            "operators" => ref_s("laplacian_mass").map(|s| ("laplacian_mass", s)),
            "eigenbasis" => ref_s("eigsh_k200").map(|s| ("eigsh_k200", s)),
            "gradients" => ref_s("gradient_operators").map(|s| ("gradient_operators", s)),
            "wks" => ref_s("wks").map(|s| ("wks", s)),
            "total" => match (ref_s("compute_operators_total_k200"), ref_s("wks")) {
                (Some(a), Some(b)) => Some(("compute_operators + wks", a + b)),
                _ => None,
            },
            _ => None,
        }
    };
    println!(
        "{:<12} {:>10}   {:>28} {:>10} {:>8}",
        "stage", "ours ms", "reference stage", "ref ms", "speedup"
    );
    let mut eigen_ms = f64::NAN;
    for (stage, v) in &stages {
        let ours = median(v.clone());
        if stage == "eigenbasis" {
            eigen_ms = ours;
        }
        match ref_for(stage) {
            Some((rname, rs)) => println!(
                "{stage:<12} {ours:>10.1}   {rname:>28} {:>10.1} {:>7.1}x",
                rs * 1e3,
                rs * 1e3 / ours
            ),
            None => println!("{stage:<12} {ours:>10.1}"),
        }
    }
    if args.scipy {
        // Interleaved rounds (one eigsh, then one of our preparations), so that the machine's
        // drift, which is of the order of the difference being measured, hits both alike; the
        // figure is the median of the per-round ratios.
        let rounds = args.repeats.clamp(1, 9);
        let (mut theirs, mut ours, mut ratios, mut version) = (vec![], vec![], vec![], None);
        for _ in 0..rounds {
            let (scipy_ms, v) = scipy_eigsh_ms(path, args.k, args.threads)?;
            version.get_or_insert(v);
            let shape = prepare_bytes(bytes, name, params, &CancelFlag::new())?;
            let eigen = shape
                .timings
                .0
                .iter()
                .find(|(s, _)| s == "eigenbasis")
                .map_or(f64::NAN, |(_, ms)| *ms);
            theirs.push(scipy_ms);
            ours.push(eigen);
            ratios.push(eigen / scipy_ms);
        }
        let (lo, hi) = ratios
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(l, h), &r| (l.min(r), h.max(r)));
        println!(
            "scipy {} eigsh(k={}), {rounds} interleaved rounds: scipy {:.1} ms, pdcmatch \
             eigenbasis {:.1} ms (medians); pdcmatch / scipy = {:.2}x (median of the rounds' \
             ratios; range {lo:.2}-{hi:.2}); the block above: {eigen_ms:.1} ms",
            version.unwrap_or_default(),
            args.k,
            median(theirs),
            median(ours),
            median(ratios),
        );
    }
    Ok(())
}

/// One timed `eigsh` of scipy on the mesh at `path` (scripts/scipy_eigsh.py, one repeat, on
/// `threads` OpenMP threads, 2 for 0): `(ms, scipy version)`.
fn scipy_eigsh_ms(path: &Path, k: usize, threads: usize) -> anyhow::Result<(f64, String)> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/scipy_eigsh.py");
    let threads = if threads == 0 { 2 } else { threads };
    let out = std::process::Command::new("python3")
        .arg(&script)
        .arg(path)
        .arg(k.to_string())
        .arg("1")
        .env("OMP_NUM_THREADS", threads.to_string())
        .output()
        .context("running python3 scripts/scipy_eigsh.py")?;
    if !out.status.success() {
        bail!(
            "scipy benchmark failed (pip install numpy scipy?): {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)?;
    let ms = v["median_s"].as_f64().unwrap_or(f64::NAN) * 1e3;
    Ok((ms, v["scipy"].as_str().unwrap_or("?").to_string()))
}

fn bench_large(args: &BenchArgs, bytes: &[u8], params: &PrepareParams) -> anyhow::Result<()> {
    let (mut mesh, _) = read_mesh(bytes, None, &ReadLimits::default())?;
    for _ in 0..args.subdivide {
        mesh = shapes::subdivide_midpoint(&mesh);
    }
    let n = mesh.n_vertices();
    let rss_before = peak_rss_mib().unwrap_or(f64::NAN);
    let t = Instant::now();
    let shape = prepare_mesh(mesh, &ReadInfo::default(), params, &CancelFlag::new())?;
    let total = t.elapsed().as_secs_f64();
    println!(
        "large mesh: {n} vertices, {} faces, k = {}: prepared in {total:.2} s, max residual {:.2e}",
        shape.mesh.n_faces(),
        args.k,
        shape.basis.max_residual()
    );
    let stages: Vec<String> = shape
        .timings
        .0
        .iter()
        .map(|(s, ms)| format!("{s} {:.2} s", ms / 1e3))
        .collect();
    println!("stages: {}", stages.join(", "));
    println!(
        "eigensolver: {}",
        serde_json::to_string(&shape.basis.stats)?
    );
    println!(
        "peak RSS: {:.0} MiB (before preparation: {rss_before:.0} MiB)",
        peak_rss_mib().unwrap_or(f64::NAN)
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    #[derive(Parser)]
    struct Wrap {
        #[command(flatten)]
        bench: super::BenchArgs,
    }

    #[test]
    fn sample_defaults_to_2000_and_all_vertices() {
        let w = Wrap::try_parse_from(["bench", "train"]).expect("parse");
        assert_eq!(w.bench.sample, vec![2000, 0]);
        let w = Wrap::try_parse_from(["bench", "train", "--sample", "500,0,100"]).expect("parse");
        assert_eq!(w.bench.sample, vec![500, 0, 100]);
    }
}
