//! DiffusionNet and the sparse custom op: backward against central finite differences (in
//! f64, so the check is tight), the custom op against a dense matmul, dropout behaviour,
//! fresh initialization.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use pdcmatch::CancelFlag;
use pdcmatch::features::{
    DiffusionNet, DiffusionNetConfig, Dropout, InputKind, ShapeInputs, SparseCsr,
};
use pdcmatch::mesh::ReadInfo;
use pdcmatch::prepare::{PrepareParams, prepare_mesh};
use pdcmatch::shapes;

mod numeric;
use numeric::{Lcg, flat, worst_central_difference};

fn random_csr(rng: &mut Lcg, n_rows: usize, n_cols: usize, per_row: usize) -> SparseCsr {
    let (mut rows, mut cols, mut vals) = (vec![], vec![], vec![]);
    for r in 0..n_rows {
        for _ in 0..per_row {
            rows.push(r);
            cols.push((rng.next() * n_cols as f64) as usize % n_cols);
            vals.push(rng.next() * 2.0 - 1.0);
        }
    }
    SparseCsr::from_coo(n_rows, n_cols, &rows, &cols, &vals).unwrap()
}

/// Every parameter from the seeded `rng` (uniform in +-1/sqrt(fan_in) for matrices, as
/// PyTorch's default, +-0.1 for vectors): the VarMap's own init is unseeded, and a fresh
/// random network per run occasionally put a ReLU input within the finite-difference step
/// of its kink (1 failure in ~7 runs).
fn seed_parameters(vm: &VarMap, cfg: &DiffusionNetConfig, rng: &mut Lcg) {
    let dev = Device::Cpu;
    let data = vm.data().lock().unwrap();
    for (name, shape) in cfg.parameter_shapes() {
        let n: usize = shape.iter().product();
        let bound = match shape.as_slice() {
            [_, fan_in] => 1.0 / (*fan_in as f64).sqrt(),
            _ => 0.1,
        };
        data[&name]
            .set(&Tensor::from_vec(rng.vec(n, -bound, bound), shape.as_slice(), &dev).unwrap())
            .unwrap();
    }
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

#[test]
fn sparse_op_matches_dense_forward_and_backward() {
    let dev = Device::Cpu;
    let mut rng = Lcg(7);
    // Large enough to take the parallel path (rows * c >= 2^15), with duplicate entries.
    for (n_rows, n_cols, c) in [(13, 9, 3), (700, 650, 64)] {
        let g = random_csr(&mut rng, n_rows, n_cols, 5);
        let dense = g.to_dense(DType::F64, &dev).unwrap();
        let x = Var::from_vec(rng.vec(n_cols * c, -1.0, 1.0), (n_cols, c), &dev).unwrap();
        let w = Tensor::from_vec(rng.vec(n_rows * c, -1.0, 1.0), (n_rows, c), &dev).unwrap();
        let y = g.matmul(x.as_tensor()).unwrap();
        let y_dense = dense.matmul(x.as_tensor()).unwrap();
        let fwd = max_abs_diff(&y, &y_dense);
        assert!(fwd < 1e-12, "forward vs dense: {fwd:e}");
        let grads = (y * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gx = grads.get(x.as_tensor()).unwrap();
        let gx_dense = dense.t().unwrap().matmul(&w).unwrap();
        let bwd = max_abs_diff(gx, &gx_dense);
        assert!(bwd < 1e-12, "backward vs dense G^T w: {bwd:e}");
        // f32 and a transposed (non-contiguous) input.
        let xt = x
            .as_tensor()
            .t()
            .unwrap()
            .contiguous()
            .unwrap()
            .t()
            .unwrap();
        let y32 = g.matmul(&xt.to_dtype(DType::F32).unwrap()).unwrap();
        let d32 = max_abs_diff(&y32.to_dtype(DType::F64).unwrap(), &y_dense);
        assert!(d32 < 1e-5, "f32 forward vs dense: {d32:e}");
        // The transpose view is the dense transpose.
        let gt = g.t().to_dense(DType::F64, &dev).unwrap();
        assert!(max_abs_diff(&gt, &dense.t().unwrap()) == 0.0);
    }
}

#[test]
fn sparse_op_gradient_matches_finite_differences() {
    let dev = Device::Cpu;
    let mut rng = Lcg(11);
    let g = random_csr(&mut rng, 10, 8, 3);
    let x0 = rng.vec(8 * 2, -1.0, 1.0);
    let w = Tensor::from_vec(rng.vec(10 * 2, -1.0, 1.0), (10, 2), &dev).unwrap();
    // A nonlinear loss so the check is not trivially linear: sum(w * tanh(G x)).
    let loss = |x: &Tensor| {
        g.matmul(x)
            .unwrap()
            .tanh()
            .unwrap()
            .mul(&w)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    let x = Var::from_vec(x0.clone(), (8, 2), &dev).unwrap();
    let grads = loss(x.as_tensor()).backward().unwrap();
    let gx = flat(grads.get(x.as_tensor()).unwrap());
    let h = 1e-6;
    let mut worst = 0f64;
    for i in 0..x0.len() {
        let eval = |d: f64| {
            let mut v = x0.clone();
            v[i] += d;
            loss(&Tensor::from_vec(v, (8, 2), &dev).unwrap())
                .to_scalar::<f64>()
                .unwrap()
        };
        let fd = (eval(h) - eval(-h)) / (2.0 * h);
        worst = worst.max((fd - gx[i]).abs() / (gx[i].abs().max(1e-3)));
    }
    assert!(worst < 1e-6, "custom op FD rel err {worst:e}");
    println!("sparse op FD: worst rel err {worst:.2e} (tol 1e-6, f64)");
}

#[test]
fn sparse_from_coo_rejects_bad_input() {
    assert!(SparseCsr::from_coo(3, 3, &[0, 3], &[0, 0], &[1.0, 1.0]).is_err());
    assert!(SparseCsr::from_coo(3, 3, &[0, 1], &[0, 5], &[1.0, 1.0]).is_err());
    assert!(SparseCsr::from_coo(3, 3, &[0], &[0, 1], &[1.0]).is_err());
    assert!(SparseCsr::from_coo(3, 3, &[0], &[0], &[f64::NAN]).is_err());
    let g = SparseCsr::from_coo(3, 4, &[0], &[1], &[2.0]).unwrap();
    let x = Tensor::zeros((3, 2), DType::F32, &Device::Cpu).unwrap();
    assert!(g.matmul(&x).is_err(), "shape mismatch must error");
}

/// A small prepared mesh (torus, 96 vertices, k = 20) and a tiny network in f64.
fn small_setup(dtype: DType) -> (ShapeInputs, DiffusionNetConfig) {
    let mesh = shapes::bend(&shapes::torus(12, 8, 1.0, 0.4), 0.3);
    let mut p = PrepareParams::default();
    p.eigen.k = 20;
    p.k_descriptor = 20;
    let shape = prepare_mesh(mesh, &ReadInfo::default(), &p, &CancelFlag::new()).unwrap();
    let inputs =
        ShapeInputs::from_prepared_with_dtype(&shape, 20, InputKind::Xyz, &Device::Cpu, dtype)
            .unwrap();
    let cfg = DiffusionNetConfig {
        in_channels: 3,
        width: 6,
        out_channels: 5,
        n_blocks: 2,
        mlp_hidden: vec![7],
        dropout: 0.5,
        k_eig: 20,
    };
    (inputs, cfg)
}

#[test]
fn network_gradients_match_finite_differences_f64() {
    let dev = Device::Cpu;
    let (inputs, cfg) = small_setup(DType::F64);
    let vm = VarMap::new();
    let net = DiffusionNet::new(VarBuilder::from_varmap(&vm, DType::F64, &dev), &cfg).unwrap();
    let mut rng = Lcg(3);
    seed_parameters(&vm, &cfg, &mut rng);
    {
        // Diffusion times start at 0 (clamped to 1e-8: almost no diffusion); move them into
        // the range the trained models use so the check exercises the decay term.
        let data = vm.data().lock().unwrap();
        for b in 0..cfg.n_blocks {
            let v = &data[&format!("blocks.{b}.diffusion.diffusion_time")];
            v.set(&Tensor::from_vec(rng.vec(cfg.width, 0.005, 0.1), cfg.width, &dev).unwrap())
                .unwrap();
        }
    }
    let n = inputs.n_vertices();
    let x0: Vec<f64> = inputs.features.flatten_all().unwrap().to_vec1().unwrap();
    let x = Var::from_vec(x0.clone(), (n, 3), &dev).unwrap();
    let w = Tensor::from_vec(
        rng.vec(n * cfg.out_channels, -1.0, 1.0),
        (n, cfg.out_channels),
        &dev,
    )
    .unwrap();
    let loss = |x: &Tensor| {
        let f = net.forward_features(x, &inputs, false).unwrap();
        (f * &w).unwrap().sum_all().unwrap()
    };
    let grads = loss(x.as_tensor()).backward().unwrap();
    let h = 1e-6;
    let mut report = vec![];
    let names = [
        "first_linear.weight",
        "blocks.0.diffusion.diffusion_time",
        "blocks.1.diffusion.diffusion_time",
        "blocks.1.gradient_features.A_re.weight",
        "blocks.0.gradient_features.A_im.weight",
        "blocks.0.mlp.miniMLP_linear_000.weight",
        "blocks.1.mlp.miniMLP_linear_001.bias",
        "last_linear.weight",
    ];
    let data = vm.data().lock().unwrap();
    assert_eq!(data.len(), cfg.parameter_shapes().len());
    for name in names {
        let var = &data[name];
        let g: Vec<f64> = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no grad for {name}"))
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let p0 = var.as_tensor().copy().unwrap();
        let flat: Vec<f64> = p0.flatten_all().unwrap().to_vec1().unwrap();
        let scale = g.iter().fold(0f64, |m, v| m.max(v.abs()));
        assert!(scale > 0.0, "{name}: zero gradient");
        let mut worst = 0f64;
        for s in 0..6 {
            let i = (s * 7919 + 13) % flat.len();
            let eval = |d: f64| {
                let mut v = flat.clone();
                v[i] += d;
                var.set(&Tensor::from_vec(v, p0.shape(), &dev).unwrap())
                    .unwrap();
                loss(x.as_tensor()).to_scalar::<f64>().unwrap()
            };
            let fd = (eval(h) - eval(-h)) / (2.0 * h);
            var.set(&p0).unwrap();
            worst = worst.max((fd - g[i]).abs() / scale);
        }
        report.push((name.to_string(), worst));
    }
    // The input features.
    let gx = flat(grads.get(x.as_tensor()).unwrap());
    let worst = worst_central_difference(&x0, &gx, (0..8).map(|s| s * 37 + 5), h, |v| {
        loss(&Tensor::from_vec(v, (n, 3), &dev).unwrap())
            .to_scalar::<f64>()
            .unwrap()
    });
    report.push(("input xyz".into(), worst));
    for (name, err) in &report {
        println!("gradcheck {name}: max |fd - grad| / max|grad| = {err:.2e}");
    }
    // f64 central differences with h = 1e-6: truncation ~h^2, rounding ~1e-16/h; 1e-6 leaves
    // two orders of margin while a wrong or missing term shows up at O(1).
    for (name, err) in report {
        assert!(err < 1e-6, "{name}: gradient rel err {err:e}");
    }
}

#[test]
fn clamped_diffusion_time_gets_straight_through_gradient() {
    // t = 0 (the fresh init) is clamped to 1e-8 in the forward; the gradient still reaches t.
    let dev = Device::Cpu;
    let (inputs, cfg) = small_setup(DType::F64);
    let vm = VarMap::new();
    let net = DiffusionNet::new(VarBuilder::from_varmap(&vm, DType::F64, &dev), &cfg).unwrap();
    let loss = net
        .forward(&inputs, false)
        .unwrap()
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap();
    let grads = loss.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let t = data["blocks.0.diffusion.diffusion_time"].as_tensor();
    let t_vals: Vec<f64> = t.to_vec1().unwrap();
    assert!(
        t_vals.iter().all(|&v| v == 0.0),
        "diffusion_time init must be 0"
    );
    let g: Vec<f64> = grads.get(t).unwrap().to_vec1().unwrap();
    assert!(
        g.iter().any(|v| v.abs() > 0.0),
        "no gradient through the clamp: {g:?}"
    );
}

#[test]
fn fresh_init_follows_pytorch_linear_default() {
    let dev = Device::Cpu;
    let cfg = DiffusionNetConfig::default();
    let vm = VarMap::new();
    let _net = DiffusionNet::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg).unwrap();
    assert_eq!(cfg.n_parameters(), 510_336);
    let data = vm.data().lock().unwrap();
    assert_eq!(data.len(), 40);
    let w: Vec<f32> = data["blocks.0.mlp.miniMLP_linear_000.weight"]
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let bound = 1.0 / (384f32).sqrt();
    let max = w.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(
        max <= bound && max > 0.95 * bound,
        "max |w| {max} vs bound {bound}"
    );
    // Uniform on [-b, b] has variance b^2 / 3.
    let var = w.iter().map(|v| v * v).sum::<f32>() / w.len() as f32;
    assert!(
        (var / (bound * bound / 3.0) - 1.0).abs() < 0.05,
        "variance {var}"
    );
}

#[test]
fn dropout_only_in_train_mode() {
    let dev = Device::Cpu;
    let (inputs, cfg) = small_setup(DType::F32);
    let vm = VarMap::new();
    let net = DiffusionNet::new(VarBuilder::from_varmap(&vm, DType::F32, &dev), &cfg).unwrap();
    let a = net.forward(&inputs, false).unwrap();
    let b = net.forward(&inputs, false).unwrap();
    assert_eq!(max_abs_diff(&a, &b), 0.0, "eval mode must be deterministic");
    let t1 = net.forward(&inputs, true).unwrap();
    let t2 = net.forward(&inputs, true).unwrap();
    assert!(
        max_abs_diff(&a, &t1) > 1e-4,
        "train mode must apply dropout"
    );
    assert!(
        max_abs_diff(&t1, &t2) > 1e-4,
        "dropout masks must differ between calls"
    );
    // Train-mode outputs still carry gradients to the first layer.
    let g = t1.sum_all().unwrap().backward().unwrap();
    let data = vm.data().lock().unwrap();
    assert!(g.get(data["first_linear.weight"].as_tensor()).is_some());
}

/// Every parameter of the fused block and linear ops (weights, biases, diffusion times,
/// A_re/A_im of both blocks), in train mode with a fixed dropout seed so that the masks are the
/// same on every finite-difference evaluation: this checks the dropout backward too.
#[test]
fn fused_ops_gradients_match_finite_differences_train_mode_f64() {
    let dev = Device::Cpu;
    let (inputs, cfg) = small_setup(DType::F64);
    let vm = VarMap::new();
    let net = DiffusionNet::new(VarBuilder::from_varmap(&vm, DType::F64, &dev), &cfg).unwrap();
    let mut rng = Lcg(5);
    seed_parameters(&vm, &cfg, &mut rng);
    {
        let data = vm.data().lock().unwrap();
        for b in 0..cfg.n_blocks {
            let v = &data[&format!("blocks.{b}.diffusion.diffusion_time")];
            v.set(&Tensor::from_vec(rng.vec(cfg.width, 0.005, 0.1), cfg.width, &dev).unwrap())
                .unwrap();
        }
    }
    let n = inputs.n_vertices();
    let x0: Vec<f64> = inputs.features.flatten_all().unwrap().to_vec1().unwrap();
    let x = Var::from_vec(x0.clone(), (n, 3), &dev).unwrap();
    let w = Tensor::from_vec(
        rng.vec(n * cfg.out_channels, -1.0, 1.0),
        (n, cfg.out_channels),
        &dev,
    )
    .unwrap();
    let seed = 1234;
    let loss = |x: &Tensor| {
        let f = net
            .forward_features_dropout(x, &inputs, Dropout::Seeded(seed))
            .unwrap();
        (f * &w).unwrap().sum_all().unwrap()
    };
    // Same seed, same masks; another seed, other masks.
    let a = net
        .forward_features_dropout(x.as_tensor(), &inputs, Dropout::Seeded(seed))
        .unwrap();
    let b = net
        .forward_features_dropout(x.as_tensor(), &inputs, Dropout::Seeded(seed))
        .unwrap();
    let c = net
        .forward_features_dropout(x.as_tensor(), &inputs, Dropout::Seeded(seed + 1))
        .unwrap();
    assert_eq!(
        max_abs_diff(&a, &b),
        0.0,
        "seeded dropout must be reproducible"
    );
    assert!(
        max_abs_diff(&a, &c) > 1e-6,
        "another seed must change the masks"
    );
    let grads = loss(x.as_tensor()).backward().unwrap();
    let h = 1e-6;
    let data = vm.data().lock().unwrap();
    let mut report = vec![];
    for (name, _) in cfg.parameter_shapes() {
        let var = &data[&name];
        let g: Vec<f64> = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no grad for {name}"))
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let p0 = var.as_tensor().copy().unwrap();
        let flat: Vec<f64> = p0.flatten_all().unwrap().to_vec1().unwrap();
        let scale = g.iter().fold(0f64, |m, v| m.max(v.abs()));
        assert!(scale > 0.0, "{name}: zero gradient");
        let mut worst = 0f64;
        for s in 0..5 {
            let i = (s * 7919 + 3) % flat.len();
            let eval = |d: f64| {
                let mut v = flat.clone();
                v[i] += d;
                var.set(&Tensor::from_vec(v, p0.shape(), &dev).unwrap())
                    .unwrap();
                loss(x.as_tensor()).to_scalar::<f64>().unwrap()
            };
            let fd = (eval(h) - eval(-h)) / (2.0 * h);
            var.set(&p0).unwrap();
            worst = worst.max((fd - g[i]).abs() / scale);
        }
        report.push((name, worst));
    }
    let gx = flat(grads.get(x.as_tensor()).unwrap());
    let worst = worst_central_difference(&x0, &gx, (0..8).map(|s| s * 41 + 7), h, |v| {
        loss(&Tensor::from_vec(v, (n, 3), &dev).unwrap())
            .to_scalar::<f64>()
            .unwrap()
    });
    report.push(("input xyz".into(), worst));
    for (name, err) in &report {
        println!("train-mode gradcheck {name}: max |fd - grad| / max|grad| = {err:.2e}");
    }
    for (name, err) in report {
        assert!(err < 1e-6, "{name}: gradient rel err {err:e}");
    }
}
