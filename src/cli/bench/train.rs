//! `pdcmatch bench train`: seconds per training step on a FAUST_r pair (5k vertices), split
//! into the two forwards, the pair loss, backward and the optimizer, with the deformation loss
//! active (the post-warm-up cost); plus the network's own forward + backward for comparison.

use std::path::Path;
use std::time::Instant;

use candle_core::Tensor;
use pdcmatch::features::Dropout;
use pdcmatch::prepare::PrepareParams;
use pdcmatch::train::data::{LoadedShape, TrainData, prepare_cached};
use pdcmatch::train::{TrainConfig, TrainShape, Trainer};

use super::stats::median;

pub fn run(
    shared: &Path,
    repeats: usize,
    samples: &[usize],
    agreement_weights: Option<&Path>,
) -> anyhow::Result<()> {
    // As `pdcmatch train` runs: freed tensors stay in the process between steps.
    let kept = crate::cli::heap::keep_freed_memory();
    let params = PrepareParams::default();
    let mut shapes = Vec::new();
    for name in ["tr_reg_080", "tr_reg_081"] {
        let path = shared.join(format!("data/FAUST_r/off/{name}.off"));
        let p = prepare_cached(&path, &params, None)?;
        shapes.push(LoadedShape {
            set: "FAUST_r".into(),
            train: TrainShape::from_prepared(name, &p, 200, 128, candle_core::DType::F32)?,
            prepared: None,
        });
    }
    let data = TrainData {
        shapes,
        pairs: vec![(0, 1)],
        val_pairs: vec![],
        sets: vec![],
    };
    let repeats = repeats.max(1);
    println!(
        "training step on FAUST_r tr_reg_080/081 ({} / {} vertices), median of {repeats}, seconds",
        data.shapes[0].train.n_vertices(),
        data.shapes[1].train.n_vertices()
    );
    println!(
        "heap: {}",
        if kept {
            "freed memory kept between steps (glibc mallopt, as `pdcmatch train`)"
        } else {
            "allocator defaults (the glibc settings of `pdcmatch train` were not applied)"
        }
    );
    println!(
        "{:<14} {:>8} {:>9} {:>8} {:>9} {:>8} {:>10}",
        "sample", "total", "forwards", "loss", "backward", "adam", "em_passes"
    );
    // Each sample size twice: after the warm-up (deformation loss and its EM on) and during it
    // (fmap terms only; the EM is skipped, its loss would be discarded).
    for (&sample, deform) in samples.iter().flat_map(|s| [(s, true), (s, false)]) {
        let mut cfg = TrainConfig {
            middle_iters: if deform { 0 } else { u64::MAX },
            ..TrainConfig::default()
        };
        cfg.loss.sample = sample;
        let mut trainer = Trainer::new(cfg)?;
        let _ = trainer.step(&data, 0, 1)?; // untimed: first-call allocations
        let recs: Vec<_> = (0..repeats)
            .map(|_| trainer.step(&data, 0, 1))
            .collect::<Result<_, _>>()?;
        let stage = |i: usize| median(recs.iter().map(|r| r.stage_seconds[i]).collect());
        let label = match (sample, deform) {
            (0, true) => "all".to_string(),
            (0, false) => "all, warm-up".to_string(),
            (s, true) => s.to_string(),
            (s, false) => format!("{s}, warm-up"),
        };
        println!(
            "{label:<14} {:>8.3} {:>9.3} {:>8.3} {:>9.3} {:>8.3} {:>10}",
            median(recs.iter().map(|r| r.seconds).collect()),
            stage(0),
            stage(1),
            stage(2),
            stage(3),
            recs.last().map_or(0, |r| r.loss.em_passes)
        );
    }
    // The network alone: forward (train mode) and backward of a linear functional, both shapes.
    let trainer = Trainer::new(TrainConfig::default())?;
    let mut fwd = Vec::new();
    let mut total = Vec::new();
    for r in 0..repeats + 1 {
        let t = Instant::now();
        let mut loss = Tensor::new(0f32, &candle_core::Device::Cpu)?;
        for (i, s) in data.shapes.iter().enumerate() {
            let f = trainer
                .net
                .forward_dropout(&s.train.inputs, Dropout::Seeded((r * 2 + i) as u64))?;
            loss = (loss + f.sum_all()?)?;
        }
        let f_s = t.elapsed().as_secs_f64();
        let _ = loss.backward()?;
        if r > 0 {
            fwd.push(f_s);
            total.push(t.elapsed().as_secs_f64());
        }
    }
    println!(
        "network only (2 shapes, train mode): forward {:.3} s, forward + backward {:.3} s",
        median(fwd),
        median(total)
    );
    println!("(paper: 0.63 s per iteration on an RTX 3090; target here: < 1 s on 2 cores)");
    if let Some(weights) = agreement_weights {
        gradient_agreement(&data, weights, samples)?;
    }
    Ok(())
}

fn cosine(a: &[f64], b: &[f64]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let na: f64 = a.iter().map(|x| x * x).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| x * x).sum::<f64>().sqrt();
    dot / (na * nb)
}

fn norm(g: &[f64]) -> f64 {
    g.iter().map(|x| x * x).sum::<f64>().sqrt()
}

fn difference(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}

/// How well the subsampled pair loss estimates the full one at a given network state
/// (`weights`: a model file or a training checkpoint): loss ratio and the
/// cosine between the full gradient and the subsampled ones (single draws and their mean),
/// same dropout masks, deformation loss off and on. Then the size of the deformation term's
/// own gradient (the difference of the two, the spectral part being identical) against the
/// spectral losses', at full resolution and per sample size: after the clip to norm 1 the
/// larger one sets the step's direction.
fn gradient_agreement(data: &TrainData, weights: &Path, samples: &[usize]) -> anyhow::Result<()> {
    let mut trainer = Trainer::new(TrainConfig::default())?;
    trainer.load_weights(weights)?;
    let draws = 4;
    let sampled: Vec<usize> = samples.iter().copied().filter(|&m| m > 0).collect();
    // [deform off, deform on] x (full resolution, draws per sample size).
    let mut full_grads = Vec::new();
    let mut sampled_grads: Vec<Vec<Vec<Vec<f64>>>> = Vec::new();
    for deform in [false, true] {
        let (full, g_full) = trainer.gradient_probe(data, 0, 1, 7, 0, 0, deform)?;
        println!(
            "gradient agreement with the full-resolution loss (total {:.3}, deform {:.3}, gradient norm {:.1}, {} EM passes, inliers {:.4}) at {}:",
            full.total,
            full.deform,
            norm(&g_full),
            full.em_passes,
            full.inlier_fraction,
            weights.display()
        );
        let mut per_sample = Vec::new();
        for &m in &sampled {
            let mut mean = vec![0.0; g_full.len()];
            let (mut cos, mut ratio, mut grads) = (Vec::new(), Vec::new(), Vec::new());
            for d in 0..draws {
                let (v, g) = trainer.gradient_probe(data, 0, 1, 7, m, 100 + d, deform)?;
                cos.push(cosine(&g, &g_full));
                ratio.push(v.total / full.total);
                for (acc, x) in mean.iter_mut().zip(&g) {
                    *acc += x / draws as f64;
                }
                grads.push(g);
            }
            println!(
                "  sample {m}: loss ratio {:.3} (median of {draws}), gradient cosine {:.3} (median single draw), {:.3} (mean of {draws} draws)",
                median(ratio),
                median(cos),
                cosine(&mean, &g_full)
            );
            per_sample.push(grads);
        }
        full_grads.push(g_full);
        sampled_grads.push(per_sample);
    }
    let deform_part = difference(&full_grads[1], &full_grads[0]);
    println!(
        "deformation term's gradient against the spectral losses' (norms; cosine between them):"
    );
    println!(
        "  all vertices: spectral {:.0}, deformation {:.0} ({:.2}x), cosine {:.3}",
        norm(&full_grads[0]),
        norm(&deform_part),
        norm(&deform_part) / norm(&full_grads[0]),
        cosine(&deform_part, &full_grads[0])
    );
    for (i, &m) in sampled.iter().enumerate() {
        let (mut spectral, mut part, mut cos) = (Vec::new(), Vec::new(), Vec::new());
        for (off, on) in sampled_grads[0][i].iter().zip(&sampled_grads[1][i]) {
            let d = difference(on, off);
            spectral.push(norm(off));
            part.push(norm(&d));
            cos.push(cosine(&d, off));
        }
        let (spectral, part) = (median(spectral), median(part));
        println!(
            "  sample {m} (medians of {draws} draws): spectral {spectral:.0}, deformation {part:.0} ({:.2}x), cosine {:.3}",
            part / spectral,
            median(cos)
        );
    }
    Ok(())
}
