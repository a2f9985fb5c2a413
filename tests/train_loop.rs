//! The training loop on small synthetic shapes: the pair loss's gradient (deformation term
//! included) against finite differences, a few steps lower the loss, and a resumed run takes
//! exactly the steps of an uninterrupted one.

mod numeric;
use numeric::{flat, worst_central_difference};

use std::path::Path;

use candle_core::{DType, Tensor, Var};
use pdcmatch::CancelFlag;
use pdcmatch::features::{Dropout, InputKind};
use pdcmatch::mesh::ReadInfo;
use pdcmatch::prepare::{PrepareParams, prepare_mesh};
use pdcmatch::shapes;
use pdcmatch::train::data::{LoadedShape, TrainData};
use pdcmatch::train::{
    DeformMode, PairLossConfig, RunOptions, TrainConfig, TrainShape, Trainer, XyzAugment, pair_loss,
};

fn prepared(mesh: pdcmatch::TriMesh) -> pdcmatch::prepare::PreparedShape {
    prepare_mesh(
        mesh,
        &ReadInfo::default(),
        &PrepareParams::default(),
        &CancelFlag::new(),
    )
    .expect("prepare")
}

fn pair_shapes(dtype: DType) -> (TrainShape, TrainShape) {
    let a = shapes::icosphere(3, 1.0);
    let b = shapes::bend(&a, 0.6);
    let x = TrainShape::from_prepared("sphere", &prepared(a), 200, 128, dtype).unwrap();
    let y = TrainShape::from_prepared("bent", &prepared(b), 200, 128, dtype).unwrap();
    (x, y)
}

fn data() -> TrainData {
    data_of(pair_shapes(DType::F32))
}

/// The same pair with xyz network inputs `[n, 3]`.
fn data_xyz() -> TrainData {
    let a = shapes::icosphere(3, 1.0);
    let b = shapes::bend(&a, 0.6);
    let shape = |name, m| {
        TrainShape::from_prepared_input(name, &prepared(m), 200, 128, InputKind::Xyz, DType::F32)
            .unwrap()
    };
    data_of((shape("sphere", a), shape("bent", b)))
}

fn data_of((x, y): (TrainShape, TrainShape)) -> TrainData {
    TrainData {
        shapes: vec![
            LoadedShape {
                set: "synthetic".into(),
                train: x,
                prepared: None,
            },
            LoadedShape {
                set: "synthetic".into(),
                train: y,
                prepared: None,
            },
        ],
        pairs: vec![(0, 0), (0, 1), (1, 0), (1, 1)],
        val_pairs: vec![],
        sets: vec![],
    }
}

#[test]
fn pair_loss_gradient_with_deformation_matches_finite_differences() {
    let (x, y) = pair_shapes(DType::F64);
    let (nx, ny, c) = (x.n_vertices(), y.n_vertices(), 16);
    // Smooth-ish random features so the soft maps are not degenerate.
    let mut s = 11u64;
    let mut rnd = move || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 11) as f64) / ((1u64 << 53) as f64) - 0.5
    };
    let fx: Vec<f64> = (0..nx * c).map(|_| rnd()).collect();
    let fy: Vec<f64> = (0..ny * c).map(|_| rnd()).collect();
    let dev = candle_core::Device::Cpu;
    let fx = Var::from_tensor(&Tensor::from_vec(fx, (nx, c), &dev).unwrap()).unwrap();
    let fy = Tensor::from_vec(fy, (ny, c), &dev).unwrap();
    let cfg = PairLossConfig {
        k: 30,
        em_max_iter: 4,
        tau: 0.2,
        ..PairLossConfig::default()
    };
    let all = |n: usize| (0..n as u32).collect::<Vec<_>>();
    let (sx, sy) = (all(nx), all(ny));
    let loss_of = |f: &Tensor| pair_loss(f, &fy, &x, &y, &sx, &sy, &cfg, true).unwrap();
    let base = loss_of(fx.as_tensor());
    assert!(
        base.values.deform > 0.0 && base.values.em_passes == 3,
        "{:?}",
        base.values
    );
    let grads = base.total.backward().unwrap();
    let g = flat(grads.get(fx.as_tensor()).unwrap());
    let v0 = flat(fx.as_tensor());
    let probes = (0..24).map(|p| p * 3571 + 17);
    let worst = worst_central_difference(&v0, &g, probes, 1e-6, |v| {
        loss_of(&Tensor::from_vec(v, (nx, c), &dev).unwrap())
            .values
            .total
    });
    assert!(worst < 1e-5, "max rel gradient error {worst}");
}

#[test]
fn a_few_steps_lower_the_loss() {
    let data = data();
    // The fmap terms alone: the deformation loss of a random network is dominated by its
    // outlier ratio (no correspondence is an inlier yet), which is why the reference warms up.
    let cfg = TrainConfig {
        middle_iters: 1000,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(cfg.clone()).unwrap();
    let eval_loss = |t: &Trainer| {
        let (x, y) = (&data.shapes[0].train, &data.shapes[1].train);
        // Train mode with fixed masks: the quantity the steps descend, without its noise.
        let fx = t
            .net
            .forward_dropout(&x.inputs, Dropout::Seeded(1))
            .unwrap();
        let fy = t
            .net
            .forward_dropout(&y.inputs, Dropout::Seeded(2))
            .unwrap();
        let all = |n: usize| (0..n as u32).collect::<Vec<_>>();
        pair_loss(
            &fx,
            &fy,
            x,
            y,
            &all(x.n_vertices()),
            &all(y.n_vertices()),
            &cfg.loss,
            false,
        )
        .unwrap()
        .values
    };
    let before = eval_loss(&trainer);
    for _ in 0..24 {
        let p = trainer.next_pair(data.pairs.len()).unwrap();
        let (x, y) = data.pairs[p];
        let rec = trainer.step(&data, x, y).unwrap();
        assert!(rec.loss.total.is_finite());
    }
    let after = eval_loss(&trainer);
    assert!(
        after.total < 0.95 * before.total,
        "loss before {before:?}, after {after:?}"
    );
}

fn run(out: &Path, steps: u64, resume: bool) {
    run_with(out, steps, resume, None)
}

/// `xyz`: xyz inputs, with augmentation when `Some(true)`.
fn run_with(out: &Path, steps: u64, resume: bool, xyz: Option<bool>) {
    let opts = RunOptions {
        out_dir: out.to_path_buf(),
        resume,
        init: None,
        branch_from: None,
        checkpoint_every: 100,
        val_every: 0,
        val_pairs: 0,
        val_landmarks: 10,
        max_steps: Some(steps),
        max_seconds: None,
        geodesic_cache: None,
        progress: false,
    };
    let cfg = TrainConfig {
        middle_iters: 2,
        epochs: 2,
        t_max: 2,
        loss: PairLossConfig {
            sample: 300,
            ..PairLossConfig::default()
        },
        in_channels: if xyz.is_some() { 3 } else { 128 },
        augment: (xyz == Some(true)).then(XyzAugment::default),
        ..TrainConfig::default()
    };
    let data = match xyz {
        Some(_) => data_xyz(),
        None => data(),
    };
    pdcmatch::train::run_training(cfg, &data, &opts, &CancelFlag::new()).unwrap();
}

/// Log lines without their timings.
fn steps_logged(out: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join("log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            let o = v.as_object_mut().unwrap();
            o.remove("seconds");
            o.remove("stage_seconds");
            v
        })
        .collect()
}

#[test]
fn resume_continues_bit_for_bit() {
    let root = std::env::temp_dir().join(format!("pdcmatch-resume-{}", std::process::id()));
    let (straight, split) = (root.join("straight"), root.join("split"));
    let _ = std::fs::remove_dir_all(&root);
    // 6 steps cross the epoch boundary (4 pairs per epoch) and the deformation warm-up.
    run(&straight, 6, false);
    run(&split, 3, false);
    run(&split, 6, true);
    let (a, b) = (steps_logged(&straight), steps_logged(&split));
    assert_eq!(a.len(), 6);
    assert_eq!(a, b, "logs differ");
    // Compare tensors, not file bytes: the metadata header's key order is not stable.
    let dev = candle_core::Device::Cpu;
    let wa = candle_core::safetensors::load(straight.join("last.safetensors"), &dev).unwrap();
    let wb = candle_core::safetensors::load(split.join("last.safetensors"), &dev).unwrap();
    assert_eq!(wa.len(), 40);
    for (name, t) in &wa {
        let (a, b): (Vec<f32>, Vec<f32>) = (
            t.flatten_all().unwrap().to_vec1().unwrap(),
            wb[name].flatten_all().unwrap().to_vec1().unwrap(),
        );
        assert!(a == b, "{name} differs after resume");
    }
    assert!(a[5]["loss"]["deform"].as_f64().unwrap() > 0.0);
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn augmented_xyz_training_resumes_bit_for_bit() {
    let root = std::env::temp_dir().join(format!("pdcmatch-xyz-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (straight, split, plain) = (
        root.join("straight"),
        root.join("split"),
        root.join("plain"),
    );
    run_with(&straight, 4, false, Some(true));
    run_with(&split, 2, false, Some(true));
    run_with(&split, 4, true, Some(true));
    run_with(&plain, 1, false, Some(false));
    let (a, b, c) = (
        steps_logged(&straight),
        steps_logged(&split),
        steps_logged(&plain),
    );
    assert_eq!(a.len(), 4);
    assert_eq!(a, b, "logs differ");
    // Same weights, pair and dropout masks at step 1: only the augmentation differs.
    assert_eq!(a[0]["x"], c[0]["x"]);
    assert_ne!(a[0]["loss"]["total"], c[0]["loss"]["total"]);
    let cfg = std::fs::read_to_string(straight.join("config.json")).unwrap();
    assert!(
        cfg.contains("\"in_channels\":3") && cfg.contains("\"augment\""),
        "{cfg}"
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn init_loads_every_parameter_of_a_checkpoint_and_rejects_partial_files() {
    let root = std::env::temp_dir().join(format!("pdcmatch-init-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    run(&root, 2, false);
    let ckpt = root.join("checkpoint.safetensors");
    let saved = candle_core::safetensors::load(&ckpt, &candle_core::Device::Cpu).unwrap();
    let mut fresh = Trainer::new(TrainConfig::default()).unwrap();
    fresh.load_weights(&ckpt).unwrap();
    for (name, var) in &fresh.vars {
        let want = saved[&format!("param.{name}")].flatten_all().unwrap();
        let got = var.as_tensor().flatten_all().unwrap();
        let diff = (want - got).unwrap().abs().unwrap().max(0).unwrap();
        assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0, "{name}");
    }
    // The network loads the same checkpoint directly (`eval --weights <checkpoint>`), with the
    // same parameters as the run's model file of that step.
    let dev = candle_core::Device::Cpu;
    let from_ckpt = pdcmatch::features::DiffusionNet::load_safetensors(&ckpt, &dev).unwrap();
    let from_model =
        pdcmatch::features::DiffusionNet::load_safetensors(&root.join("last.safetensors"), &dev)
            .unwrap();
    let times = |n: &pdcmatch::features::DiffusionNet| -> Vec<Vec<f32>> {
        n.diffusion_times()
            .iter()
            .map(|t| t.flatten_all().unwrap().to_vec1().unwrap())
            .collect()
    };
    assert_eq!(times(&from_ckpt), times(&from_model));
    // A file without the network's tensors is a typed error, not a partial load.
    let partial = root.join("partial.safetensors");
    let one =
        candle_core::Tensor::zeros(3, candle_core::DType::F32, &candle_core::Device::Cpu).unwrap();
    candle_core::safetensors::save(
        &std::collections::HashMap::from([("x".to_string(), one)]),
        &partial,
    )
    .unwrap();
    assert!(matches!(
        fresh.load_weights(&partial),
        Err(pdcmatch::train::TrainError::Checkpoint { .. })
    ));
    let _ = std::fs::remove_dir_all(&root);
}

/// A branch continues another run's checkpoint with other loss settings: the same history up
/// to the branch step, then the new loss (here the deformation loss switched off), and other
/// changes (the seed) are refused.
#[test]
fn a_branch_keeps_the_history_and_changes_only_the_loss() {
    let root = std::env::temp_dir().join(format!("pdcmatch-branch-{}", std::process::id()));
    let (base, arm, bad) = (root.join("base"), root.join("arm"), root.join("bad"));
    let _ = std::fs::remove_dir_all(&root);
    run(&base, 3, false);
    let cfg = |deform, seed| TrainConfig {
        middle_iters: 2,
        epochs: 2,
        t_max: 2,
        seed,
        loss: PairLossConfig {
            sample: 300,
            deform,
            ..PairLossConfig::default()
        },
        in_channels: 128,
        ..TrainConfig::default()
    };
    let opts = |out: &Path| RunOptions {
        out_dir: out.to_path_buf(),
        resume: false,
        init: None,
        branch_from: Some(base.join("checkpoint.safetensors")),
        checkpoint_every: 100,
        val_every: 0,
        val_pairs: 0,
        val_landmarks: 10,
        max_steps: Some(5),
        max_seconds: None,
        geodesic_cache: None,
        progress: false,
    };
    let data = data();
    let seed = TrainConfig::default().seed;
    pdcmatch::train::run_training(
        cfg(DeformMode::Off, seed),
        &data,
        &opts(&arm),
        &CancelFlag::new(),
    )
    .unwrap();
    let (parent, child) = (steps_logged(&base), steps_logged(&arm));
    assert_eq!(child.len(), 5);
    assert_eq!(
        parent[..3],
        child[..3],
        "the branch starts from the parent's history"
    );
    for rec in &child[3..] {
        assert_eq!(rec["loss"]["deform"], 0.0, "{rec}");
    }
    assert!(parent[2]["step"] == 3 && child[3]["step"] == 4);
    let err = pdcmatch::train::run_training(
        cfg(DeformMode::Off, seed + 1),
        &data,
        &opts(&bad),
        &CancelFlag::new(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("loss settings only"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}
