//! `pdcmatch bench dnet`: DiffusionNet alone on one prepared FAUST_r shape (tr_reg_080, ~5k
//! vertices): the eval-mode forward, and the training step's network part (train-mode
//! forward with dropout + `backward()` to every parameter `Var`), both medians of repeats,
//! next to the reference's 0.124 s CPU forward (`timings.per_shape.dnet_forward`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use pdcmatch::CancelFlag;
use pdcmatch::features::{DiffusionNet, DiffusionNetConfig, InputKind, ShapeInputs};
use pdcmatch::prepare::{PrepareParams, prepare_bytes};

use super::stats::median;

/// Reference forward (official PyTorch, 2 threads, this machine), used if the results file is
/// missing.
const REFERENCE_FORWARD_MS: f64 = 124.0;

fn reference_forward_ms(shared: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(shared.join("reference/reference-results.json")).ok()?;
    let root: serde_json::Value = serde_json::from_str(&text).ok()?;
    let t = root.get("timings")?.get("per_shape")?.get("dnet_forward")?;
    Some(t.get("median_s")?.as_f64()? * 1e3)
}

fn time_ms(f: impl FnOnce() -> anyhow::Result<()>) -> anyhow::Result<f64> {
    let t = Instant::now();
    f()?;
    Ok(t.elapsed().as_secs_f64() * 1e3)
}

pub fn run(
    shared: &Path,
    mesh: Option<PathBuf>,
    weights: Option<PathBuf>,
    params: &PrepareParams,
    repeats: usize,
) -> anyhow::Result<()> {
    let weights =
        weights.unwrap_or_else(|| shared.join("reference/weights/pdcmatch_faust.safetensors"));
    let path = mesh.unwrap_or_else(|| shared.join("data/FAUST_r/off/tr_reg_080.off"));
    let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
    let name = path.file_name().and_then(|n| n.to_str());
    let shape = prepare_bytes(&bytes, name, params, &CancelFlag::new())?;
    let dev = Device::Cpu;
    let inputs = ShapeInputs::from_prepared(&shape, 128, InputKind::Wks, &dev)?;
    let repeats = repeats.max(1);

    // Eval: the checkpoint as plain tensors, as inference loads it.
    let net = DiffusionNet::load_safetensors(&weights, &dev)?;
    let _ = net.forward(&inputs, false)?; // warm-up (allocator, thread pool)
    let mut eval = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        eval.push(time_ms(|| Ok(net.forward(&inputs, false).map(drop)?))?);
    }

    // Train: the same weights as `Var`s in a VarMap (what a trainer holds), dropout on, a
    // fixed random linear loss so every parameter gets a gradient; under the trainer's heap
    // settings (`pdcmatch train` keeps freed memory, so a step does not fault its tensors in
    // again), which the eval rows above, like the service, run without.
    let kept = crate::cli::heap::keep_freed_memory();
    let vm = VarMap::new();
    let cfg = DiffusionNetConfig::pdcmatch(inputs.features.dims2()?.1);
    let train_net = DiffusionNet::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg)?;
    let mut vm = vm;
    vm.load(&weights)
        .with_context(|| format!("loading {} into a VarMap", weights.display()))?;
    let n = inputs.n_vertices();
    let w = Tensor::randn(0f32, 1.0, (n, cfg.out_channels), &dev)?;
    let step = || -> anyhow::Result<()> {
        let out = train_net.forward(&inputs, true)?;
        let grads = (out * &w)?.sum_all()?.backward()?;
        anyhow::ensure!(
            vm.all_vars()
                .iter()
                .all(|v| grads.get(v.as_tensor()).is_some()),
            "a parameter got no gradient"
        );
        Ok(())
    };
    step()?; // warm-up
    let (mut train_fwd, mut train_step) = (Vec::new(), Vec::new());
    for _ in 0..repeats {
        train_fwd.push(time_ms(|| {
            Ok(train_net.forward(&inputs, true).map(drop)?)
        })?);
        train_step.push(time_ms(step)?);
    }

    let reference = reference_forward_ms(shared).unwrap_or(REFERENCE_FORWARD_MS);
    let (e, tf, ts) = (median(eval), median(train_fwd), median(train_step));
    println!(
        "pdcmatch dnet: {} ({n} vertices, k_eig 128), {} rayon threads, {repeats} repeats, medians",
        path.display(),
        rayon::current_num_threads()
    );
    println!(
        "eval forward            {e:>8.1} ms   reference forward {reference:.1} ms: {:.2}x faster",
        reference / e
    );
    if !kept {
        println!("(the trainer's heap settings are not available here: glibc only)");
    }
    println!("train forward (dropout) {tf:>8.1} ms");
    println!(
        "train forward+backward  {ts:>8.1} ms   ({:.2}x the reference forward's time)",
        ts / reference
    );
    Ok(())
}
