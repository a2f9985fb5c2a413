//! `pdcmatch bench learned`: the learned method's costs on FAUST_r next to the reference's CPU
//! figures (`timings` in ../shared/reference/reference-results.json, same machine):
//! DiffusionNet forward on one prepared 5k-vertex shape, the per-pair stages, and the whole
//! pair with nothing cached (read + prepare both shapes + features + matching, no ZoomOut or
//! refinement,
//! as the reference's `end_to_end_per_pair.uncached_measured`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use candle_core::Device;
use pdcmatch::CancelFlag;
use pdcmatch::features::{DiffusionNet, InputKind, ShapeInputs};
use pdcmatch::learned::{LearnedMatcher, LearnedParams};
use pdcmatch::prepare::{PrepareParams, PreparedShape, prepare_bytes};

use super::stats::median;

fn prepare(path: &Path, params: &PrepareParams) -> anyhow::Result<PreparedShape> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let name = path.file_name().and_then(|n| n.to_str());
    Ok(prepare_bytes(&bytes, name, params, &CancelFlag::new())?)
}

/// `timings.<path>.median_s` of the reference results, in ms.
fn reference_ms(shared: &Path, path: &[&str]) -> Option<f64> {
    let text = std::fs::read_to_string(shared.join("reference/reference-results.json")).ok()?;
    let root: serde_json::Value = serde_json::from_str(&text).ok()?;
    let mut cur = root.get("timings")?;
    for p in path {
        cur = cur.get(*p)?;
    }
    Some(cur.get("median_s")?.as_f64()? * 1e3)
}

fn row(stage: &str, ours: f64, reference: Option<(&str, f64)>) {
    match reference {
        Some((name, r)) => println!(
            "{stage:<22} {ours:>10.1}   {name:>34} {r:>10.1} {:>7.2}x",
            r / ours
        ),
        None => println!("{stage:<22} {ours:>10.1}"),
    }
}

pub fn run(
    shared: &Path,
    weights: Option<PathBuf>,
    params: &PrepareParams,
    repeats: usize,
    threads: usize,
) -> anyhow::Result<()> {
    let weights =
        weights.unwrap_or_else(|| shared.join("reference/weights/pdcmatch_faust.safetensors"));
    let x_path = shared.join("data/FAUST_r/off/tr_reg_080.off");
    let y_path = shared.join("data/FAUST_r/off/tr_reg_081.off");
    let repeats = repeats.max(1);

    // 1. Forward on one prepared shape (operators and WKS given, as the reference's figure).
    let x = prepare(&x_path, params)?;
    let net = DiffusionNet::load_safetensors(&weights, &Device::Cpu)?;
    let t = Instant::now();
    let inputs = ShapeInputs::from_prepared(&x, 128, InputKind::Wks, &Device::Cpu)?;
    let to_tensors_ms = t.elapsed().as_secs_f64() * 1e3;
    let _ = net.forward(&inputs, false)?; // warm-up
    let fwd: Vec<f64> = (0..repeats)
        .map(|_| {
            let t = Instant::now();
            let out = net.forward(&inputs, false);
            (t.elapsed().as_secs_f64() * 1e3, out.is_ok())
        })
        .map(|(ms, ok)| if ok { ms } else { f64::NAN })
        .collect();

    // 2. The whole pair, nothing cached, ZoomOut and refinement off: the reference's measured
    // pair, stage for stage (the default's ZoomOut shows as `zoomout` in `match` timings).
    let matcher = LearnedMatcher::from_safetensors(
        &weights,
        LearnedParams {
            refine: false,
            zoomout_from: None,
            threads,
            feature_cache_bytes: 0,
            ..Default::default()
        },
    )?;
    let mut total = Vec::new();
    let mut stages: Vec<(String, Vec<f64>)> = Vec::new();
    for _ in 0..repeats {
        let t = Instant::now();
        let target = prepare(&x_path, params)?;
        let source = prepare(&y_path, params)?;
        let r = pdcmatch::assemble::match_inputs(&matcher, &source, &target, &CancelFlag::new())?;
        total.push(t.elapsed().as_secs_f64() * 1e3);
        for (s, ms) in &r.timings.0 {
            match stages.iter_mut().find(|(n, _)| n == s) {
                Some((_, v)) => v.push(*ms),
                None => stages.push((s.clone(), vec![*ms])),
            }
        }
    }

    println!(
        "pdcmatch learned: {} ({} vertices), weights {}, threads = {threads}, {repeats} repeats, medians",
        x_path.display(),
        x.n_vertices(),
        matcher.model()
    );
    println!(
        "{:<22} {:>10}   {:>34} {:>10} {:>8}",
        "stage", "ours ms", "reference stage", "ref ms", "speedup"
    );
    let r = |p: &[&str]| reference_ms(shared, p);
    row("inputs_to_tensors", to_tensors_ms, None);
    row(
        "dnet_forward",
        median(fwd),
        r(&["per_shape", "dnet_forward"]).map(|v| ("per_shape.dnet_forward", v)),
    );
    for (s, v) in &stages {
        let reference = match s.as_str() {
            "similarity" => {
                r(&["per_pair", "similarity_softmax"]).map(|v| ("similarity_softmax", v))
            }
            "fmap" => r(&["per_pair", "fmap"]).map(|v| ("fmap", v)),
            "pointmap" => {
                r(&["per_pair", "p2p_nearest_neighbour"]).map(|v| ("p2p_nearest_neighbour", v))
            }
            "features_source" | "features_target" => {
                r(&["per_shape", "dnet_forward"]).map(|v| ("dnet_forward (+ our to-tensor)", v))
            }
            _ => None,
        };
        row(s, median(v.clone()), reference);
    }
    row(
        "pair_uncached_total",
        median(total),
        r(&["end_to_end_per_pair", "uncached_measured"])
            .map(|v| ("end_to_end_per_pair.uncached", v)),
    );
    default_method(shared, params, repeats, threads)
}

/// The default method as the service runs it (embedded model, defaults): a new scan against a
/// cached template (read, validate and prepare the scan, its features, matching, ZoomOut,
/// confidences; the template prepared once and its features cached) and a whole uncached match,
/// each next to the same run with the previous default, exhaustive ZoomOut searches (ratio =
/// exhaustive / default), and the scan's own preparation; the ZoomOut stage alone likewise. Scans are FAUST_r tr_reg_081, 082, ... (a new shape every repeat, so no scan
/// feature is ever cached); the template is tr_reg_080.
fn default_method(
    shared: &Path,
    params: &PrepareParams,
    repeats: usize,
    threads: usize,
) -> anyhow::Result<()> {
    let dir = shared.join("data/FAUST_r/off");
    let template_path = dir.join("tr_reg_080.off");
    let scans: Vec<PathBuf> = (0..repeats.clamp(1, 19))
        .map(|i| dir.join(format!("tr_reg_{:03}.off", 81 + i)))
        .collect();
    let default = LearnedParams {
        threads,
        ..Default::default()
    };
    // The previous default in the same run: every ZoomOut search exhaustive.
    let exhaustive = LearnedParams {
        zoomout_warm: None,
        ..default.clone()
    };
    println!();
    println!(
        "default method (embedded model), {} scans against a cached template, medians",
        scans.len()
    );
    println!(
        "{:<34} {:>10} {:>12} {:>10}",
        "row", "ms", "exhaust. ZO", "ratio"
    );
    let mut results = Vec::new();
    for learned in [&default, &exhaustive] {
        let matcher = LearnedMatcher::embedded(learned.clone())?;
        let template = prepare(&template_path, params)?;
        // Warm-up: caches the template's features, as a serving replica has them.
        pdcmatch::assemble::match_inputs(&matcher, &template, &template, &CancelFlag::new())?;
        let (mut prep, mut scan_total, mut uncached) = (Vec::new(), Vec::new(), Vec::new());
        let mut zoomout = Vec::new();
        for scan in &scans {
            let t = Instant::now();
            let s = prepare(scan, params)?;
            prep.push(t.elapsed().as_secs_f64() * 1e3);
            let r = pdcmatch::assemble::match_inputs(&matcher, &s, &template, &CancelFlag::new())?;
            scan_total.push(t.elapsed().as_secs_f64() * 1e3);
            zoomout.extend(
                r.timings
                    .0
                    .iter()
                    .filter(|(n, _)| n == "zoomout")
                    .map(|(_, ms)| *ms),
            );
        }
        let cold = LearnedMatcher::embedded(LearnedParams {
            feature_cache_bytes: 0,
            ..learned.clone()
        })?;
        for scan in &scans {
            let t = Instant::now();
            let (s, x) = (prepare(scan, params)?, prepare(&template_path, params)?);
            pdcmatch::assemble::match_inputs(&cold, &s, &x, &CancelFlag::new())?;
            uncached.push(t.elapsed().as_secs_f64() * 1e3);
        }
        results.push([
            median(prep),
            median(scan_total),
            median(uncached),
            median(zoomout),
        ]);
    }
    let names = [
        "scan_preparation",
        "scan_vs_cached_template (<= 500)",
        "match_uncached (<= 900)",
        "zoomout (scan vs template)",
    ];
    for (i, name) in names.iter().enumerate() {
        let (ours, exhaustive) = (results[0][i], results[1][i]);
        println!(
            "{name:<34} {ours:>10.1} {exhaustive:>12.1} {:>9.2}x",
            exhaustive / ours
        );
    }
    println!(
        "scan_vs_cached_template / scan_preparation: {:.2} (exhaustive ZoomOut: {:.2})",
        results[0][1] / results[0][0],
        results[1][1] / results[1][0]
    );
    Ok(())
}
