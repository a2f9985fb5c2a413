//! `pdcmatch bench pair`: one method's per-pair work on two prepared shapes (axiomatic:
//! oriented fmap, ZoomOut, PDC refinement; learned: features, similarity argmax, fmap, point
//! map, ZoomOut, confidences), medians per stage, at several resolutions (each midpoint
//! subdivision multiplies the vertex count by about 4), with the peak RSS growth. Preparation
//! is timed once per shape and resolution and printed apart from the pair; the learned
//! method's feature cache is off, so every pair computes both shapes' features.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use pdcmatch::CancelFlag;
use pdcmatch::mesh::{ReadInfo, ReadLimits, read_mesh};
use pdcmatch::methods::{MatcherOptions, Method, matcher_for};
use pdcmatch::prepare::{PrepareParams, PreparedShape, prepare_mesh};
use pdcmatch::shapes;

use super::stats::{median, peak_rss_mib};

/// The mesh at `path` subdivided `subdivide` times, prepared; and the preparation's ms
/// (validation .. WKS, after the subdivision).
fn prepare(
    path: &Path,
    subdivide: u32,
    params: &PrepareParams,
) -> anyhow::Result<(PreparedShape, f64)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (mut mesh, _) = read_mesh(&bytes, path.to_str(), &ReadLimits::default())?;
    for _ in 0..subdivide {
        mesh = shapes::subdivide_midpoint(&mesh);
    }
    let t = Instant::now();
    let shape = prepare_mesh(mesh, &ReadInfo::default(), params, &CancelFlag::new())?;
    Ok((shape, t.elapsed().as_secs_f64() * 1e3))
}

/// Runs the bench: `method` on `source_path -> target_path` (default FAUST_r 080 -> 081 under
/// `shared`) at each level of `subdivisions`, `repeats` pairs each (at least 1; levels above 0
/// run once), `threads` for the pair kernels (0 = all cores).
pub fn run(
    shared: &Path,
    method: Method,
    meshes: (Option<&Path>, Option<&Path>),
    params: &PrepareParams,
    subdivisions: &[u32],
    repeats: usize,
    threads: usize,
) -> anyhow::Result<()> {
    let source_path = meshes.0.map_or_else(
        || shared.join("data/FAUST_r/off/tr_reg_080.off"),
        Path::to_path_buf,
    );
    let target_path = meshes.1.map_or_else(
        || shared.join("data/FAUST_r/off/tr_reg_081.off"),
        Path::to_path_buf,
    );
    // The same construction as `match`, `eval` and the server (EM threads included).
    let matcher = matcher_for(
        method,
        &[],
        &MatcherOptions {
            threads,
            feature_cache_bytes: Some(0),
            ..Default::default()
        },
    )?;
    println!(
        "{} pair {} -> {}, {threads} thread(s) (0 = all), medians in ms",
        matcher.name(),
        source_path.display(),
        target_path.display()
    );
    for &level in subdivisions {
        let (source, source_ms) = prepare(&source_path, level, params)?;
        let (target, target_ms) = prepare(&target_path, level, params)?;
        let rss_before = peak_rss_mib().unwrap_or(f64::NAN);
        let runs = if level == 0 { repeats.max(1) } else { 1 };
        let mut stages: Vec<(String, Vec<f64>)> = Vec::new();
        let mut totals = Vec::with_capacity(runs);
        for _ in 0..runs {
            let t = Instant::now();
            let result = pdcmatch::assemble::match_inputs(
                matcher.as_ref(),
                &source,
                &target,
                &CancelFlag::new(),
            )?;
            totals.push(t.elapsed().as_secs_f64() * 1e3);
            for (stage, ms) in &result.timings.0 {
                match stages.iter_mut().find(|(s, _)| s == stage) {
                    Some((_, v)) => v.push(*ms),
                    None => stages.push((stage.clone(), vec![*ms])),
                }
            }
        }
        let per_stage: Vec<String> = stages
            .into_iter()
            .map(|(s, v)| format!("{s} {:.1}", median(v)))
            .collect();
        println!(
            "{} -> {} vertices: preparation {source_ms:.1} / {target_ms:.1} ms; pair {:.1} ms ({} run(s)); {}; peak RSS {:.0} MiB ({:.0} MiB before the pair)",
            source.mesh.n_vertices(),
            target.mesh.n_vertices(),
            median(totals),
            runs,
            per_stage.join(", "),
            peak_rss_mib().unwrap_or(f64::NAN),
            rss_before,
        );
    }
    Ok(())
}
