//! `pdcmatch match SOURCE TARGET`: prepare both meshes, match, print or write the result.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, ValueEnum};
use faer::Mat;
use pdcmatch::CancelFlag;
use pdcmatch::matcher::MatchResult;
use pdcmatch::mesh::{PlyEncoding, TriMesh, write::write_ply};
use pdcmatch::methods::Method;
use pdcmatch::prepare::{PrepareParams, PreparedShape, prepare_bytes};
use pdcmatch::response::{Include, MatchResponse};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum OutputFormat {
    /// One JSON object: `target_from_source`, `confidence`, `timings_ms`, `quality`, the mesh
    /// reports, ... (`--full` adds the functional map and the deformed source).
    Json,
    /// The service's binary message `pdcmatch.v1.MatchResponse` (schema:
    /// proto/pdcmatch/v1/match.proto); `--full` fills its fmap and deformed source.
    Protobuf,
    /// A header line `source,target,confidence`, then one line per source vertex (0-based
    /// vertex indices, the confidence in [0, 1]).
    Csv,
}

#[derive(Args)]
pub struct MatchArgs {
    /// Source mesh: the result has one target vertex per source vertex.
    source: PathBuf,
    /// Target mesh.
    target: PathBuf,
    /// Matching method.
    #[arg(long, value_enum, default_value_t = Method::default())]
    method: Method,
    /// Weights (`.safetensors` model files or `pdcmatch train` checkpoints) of the `learned`
    /// method; several, comma-separated, form an ensemble (default: the embedded model).
    #[arg(long, value_delimiter = ',')]
    weights: Vec<PathBuf>,
    /// Eigenpairs per shape.
    #[arg(long, default_value_t = pdcmatch::spectral::eigen::DEFAULT_K, env = "PDCMATCH_K")]
    k: usize,
    #[command(flatten)]
    pipeline: super::PipelineFlags,
    /// Test-time adaptation (`learned` only): N Adam steps of the unsupervised losses on each
    /// pair before matching it, from the same weights every time (the paper's FAUST_a and
    /// SCAPE_a setting: 12). It adapts one network: the one `--weights` file, or without it
    /// the embedded model (several --weights are refused). About 0.9 s per step for two
    /// 5k-vertex shapes on 2 cores.
    #[arg(long, default_value_t = 0)]
    adapt: usize,
    /// Threads for the numerical kernels (0 = all cores).
    #[arg(long, default_value_t = 0, env = "PDCMATCH_THREADS")]
    threads: usize,
    /// Write the result here instead of standard output.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Output format.
    #[arg(long, value_enum, default_value_t = OutputFormat::Json)]
    format: OutputFormat,
    /// Include the functional map and the deformed source in the output (`json` and
    /// `protobuf`).
    #[arg(long)]
    full: bool,
    /// Write `source.ply` and `target.ply` with vertex colours transferred through the match.
    #[arg(long)]
    export_colors: Option<PathBuf>,
}

fn prepare(path: &Path, params: &PrepareParams) -> anyhow::Result<PreparedShape> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let name = path.file_name().and_then(|n| n.to_str());
    prepare_bytes(&bytes, name, params, &CancelFlag::new())
        .with_context(|| format!("preparing {}", path.display()))
}

pub fn run(args: &MatchArgs) -> anyhow::Result<()> {
    if args.full && args.format == OutputFormat::Csv {
        anyhow::bail!(
            "--full adds the functional map and the deformed source, which CSV cannot hold: use --format json or --format protobuf"
        );
    }
    let matcher = super::build_matcher(
        args.method,
        &args.weights,
        &args.pipeline.options(args.threads),
        pdcmatch::eval::protocol::Adaptation {
            steps: args.adapt,
            w_dirichlet: 0.0,
        },
    )?;
    let params = args
        .pipeline
        .prepare_params(matcher.as_ref(), args.k, args.threads)?;
    let source = prepare(&args.source, &params)?;
    let target = prepare(&args.target, &params)?;
    let result =
        pdcmatch::assemble::match_inputs(matcher.as_ref(), &source, &target, &CancelFlag::new())
            .context("matching")?;
    if let Some(dir) = &args.export_colors {
        export_colors(dir, &source, &target, &result)?;
    }
    let bytes = match args.format {
        OutputFormat::Csv => result_csv(&result).into_bytes(),
        OutputFormat::Json => {
            let response = response(&source, &target, result, args.k, args.full);
            let mut text = serde_json::to_vec(&response)?;
            text.push(b'\n');
            text
        }
        OutputFormat::Protobuf => {
            use prost::Message;
            let response = response(&source, &target, result, args.k, args.full);
            pdcmatch::server::proto::to_message(&response).encode_to_vec()
        }
    };
    match &args.out {
        Some(path) => {
            std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))?
        }
        None => {
            use std::io::Write;
            let mut out = std::io::stdout().lock();
            out.write_all(&bytes)
                .and_then(|()| out.flush())
                .context("writing the result to standard output")?
        }
    }
    Ok(())
}

/// The result as the service returns it ([`MatchResponse`], also the protobuf format's
/// message): the map and confidences, and with `full` the functional map and the deformed
/// source; timings include both shapes' preparation (`source_*`, `target_*`).
fn response(
    source: &PreparedShape,
    target: &PreparedShape,
    result: MatchResult,
    k: usize,
    full: bool,
) -> MatchResponse {
    let mut timings = pdcmatch::timing::Timings::new();
    for (s, ms) in &source.timings.0 {
        timings.add(&format!("source_{s}"), *ms);
    }
    for (s, ms) in &target.timings.0 {
        timings.add(&format!("target_{s}"), *ms);
    }
    timings.extend(&result.timings);
    let include = if full {
        Include::all()
    } else {
        Include::default()
    };
    MatchResponse::new(source, target, result, include, k, timings)
}

/// `source,target,confidence`, then one line per source vertex.
fn result_csv(result: &MatchResult) -> String {
    use std::fmt::Write as _;
    let mut s = String::with_capacity(24 * result.target_from_source.len() + 32);
    s.push_str("source,target,confidence\n");
    for (i, (&j, &c)) in result
        .target_from_source
        .iter()
        .zip(&result.confidence)
        .enumerate()
    {
        let _ = writeln!(s, "{i},{j},{:?}", c as f32);
    }
    s
}

/// A smooth colour per source vertex: its normalized position mapped to RGB.
fn source_colours(mesh: &TriMesh) -> Vec<[f64; 3]> {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in &mesh.positions {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    mesh.positions
        .iter()
        .map(|p| [0, 1, 2].map(|a| (p[a] - lo[a]) / (hi[a] - lo[a]).max(1e-12)))
        .collect()
}

fn to_u8(c: [f64; 3]) -> [u8; 3] {
    c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
}

/// Writes both meshes as PLY with vertex colours: the source coloured by position, the target
/// by the colours of the source vertices matched to it (their mean), and, where no source
/// vertex lands, by the colour field transported through the functional map.
pub fn export_colors(
    dir: &Path,
    source: &PreparedShape,
    target: &PreparedShape,
    result: &MatchResult,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let src = source_colours(source.input_mesh());
    let n_t = target.n_input_vertices();
    let mut sum = vec![[0.0; 3]; n_t];
    let mut count = vec![0usize; n_t];
    for (i, &j) in result.target_from_source.iter().enumerate() {
        for a in 0..3 {
            sum[j as usize][a] += src[i][a];
        }
        count[j as usize] += 1;
    }
    // Transport for uncovered target vertices: f_t = Phi_t C^T Phi_s^+ f_s (C^T inverts an
    // orthogonal fmap).
    let c = &result.fmap_source_from_target;
    let (ks, kt) = (c.nrows(), c.ncols());
    let f_s = Mat::<f64>::from_fn(source.n_vertices(), 3, |r, a| {
        src[source.input_from_main(r)][a]
    });
    let coef_s = source.basis.evecs_t_mass.as_ref().subrows(0, ks) * f_s.as_ref();
    let coef_t = c.transpose() * coef_s.as_ref();
    let f_t = target.basis.evecs.as_ref().subcols(0, kt) * coef_t.as_ref();
    let tgt: Vec<[u8; 3]> = (0..n_t)
        .map(|j| {
            if count[j] > 0 {
                to_u8(sum[j].map(|s| s / count[j] as f64))
            } else if let Some(m) = target.main_from_input(j) {
                to_u8([f_t[(m, 0)], f_t[(m, 1)], f_t[(m, 2)]])
            } else {
                // Off the target's main part and matched by no carried vertex.
                [128; 3]
            }
        })
        .collect();
    let src_u8: Vec<[u8; 3]> = src.into_iter().map(to_u8).collect();
    let write = |name: &str, shape: &PreparedShape, colours: &[[u8; 3]]| -> anyhow::Result<()> {
        let input = shape.input_mesh();
        let caller = TriMesh::new(
            input
                .positions
                .iter()
                .map(|&p| shape.normalization.to_caller(p))
                .collect(),
            input.faces.clone(),
        );
        let bytes = write_ply(&caller, PlyEncoding::BinaryLe, Some(colours))?;
        let path = dir.join(name);
        std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))
    };
    write("source.ply", source, &src_u8)?;
    write("target.ply", target, &tgt)?;
    Ok(())
}
