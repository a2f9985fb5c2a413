//! `pdcmatch spectrum MESH`: prepare one shape and report what was found and computed.

use std::path::Path;

use anyhow::Context;
use pdcmatch::CancelFlag;
use pdcmatch::prepare::{PrepareParams, prepare_bytes};
use pdcmatch::timing::Timings;

pub fn run(path: &Path, k: usize, threads: usize, json: bool) -> anyhow::Result<()> {
    let mut timings = Timings::new();
    let bytes = timings
        .time("load", || std::fs::read(path))
        .with_context(|| format!("reading {}", path.display()))?;
    let mut params = PrepareParams::default();
    params.eigen.k = k;
    params.eigen.threads = threads;
    let name = path.file_name().and_then(|n| n.to_str());
    let shape = prepare_bytes(&bytes, name, &params, &CancelFlag::new())
        .with_context(|| format!("preparing {}", path.display()))?;
    timings.extend(&shape.timings);
    let total = timings.total();
    timings.add("total", total);
    let basis = &shape.basis;
    if json {
        let out = serde_json::json!({
            "mesh": path.display().to_string(),
            "n_vertices": shape.n_vertices(),
            "n_faces": shape.mesh.n_faces(),
            "report": shape.report,
            "normalization": { "centre": shape.normalization.centre, "scale": shape.normalization.scale },
            "k": basis.k(),
            "evals": basis.evals,
            "residuals": basis.residuals,
            "max_residual": basis.max_residual(),
            "eigensolver": basis.stats,
            "timings_ms": timings,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "{}: {} vertices, {} faces",
        path.display(),
        shape.n_vertices(),
        shape.mesh.n_faces()
    );
    println!("report: {}", serde_json::to_string(&shape.report)?);
    let shown: Vec<String> = basis
        .evals
        .iter()
        .take(10)
        .map(|e| format!("{e:.6}"))
        .collect();
    println!("first eigenvalues: {}", shown.join(", "));
    if let Some(last) = basis.evals.last() {
        println!("eigenvalue {}: {last:.4}", basis.k() - 1);
    }
    println!(
        "max residual: {:.2e} ({} restarts, {} operator applications, basis {} in blocks of {})",
        basis.max_residual(),
        basis.stats.restarts,
        basis.stats.operator_applies,
        basis.stats.basis_size,
        basis.stats.block_size
    );
    let stages: Vec<String> = timings
        .0
        .iter()
        .map(|(s, ms)| format!("{s} {ms:.1} ms"))
        .collect();
    println!("timings: {}", stages.join(", "));
    Ok(())
}
