//! DiffusionNet against the reference PyTorch forward (fixtures in ../shared): per-layer
//! parity on the fixture operators, end to end from the raw .off, checkpoint loading, timing.

mod common;
mod numeric;

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use common::{read_coo, read_tensor, shape_file, shared_dir};
use numeric::flat;
use pdcmatch::CancelFlag;
use pdcmatch::features::inputs::InputParts;
use pdcmatch::features::{
    DiffusionNet, DiffusionNetConfig, FeatureError, InputKind, ShapeInputs, SparseCsr,
};
use pdcmatch::mesh::ReadInfo;
use pdcmatch::prepare::{PrepareParams, prepare_bytes, prepare_mesh};

const K_EIG: usize = 128;

fn weights(shared: &Path, name: &str) -> PathBuf {
    shared.join(format!("reference/weights/pdcmatch_{name}.safetensors"))
}

fn coo_op(shared: &Path, shape: &str, file: &str) -> SparseCsr {
    let c = read_coo(&shape_file(shared, shape, file));
    SparseCsr::from_coo(c.n_rows, c.n_cols, &c.rows, &c.cols, &c.vals).unwrap()
}

/// Network inputs built only from the fixture files (the reference's own operators).
fn fixture_inputs(shared: &Path, shape: &str) -> ShapeInputs {
    let evals = read_tensor(&shape_file(shared, shape, "evals"), "evals").f64;
    let evecs = read_tensor(&shape_file(shared, shape, "evecs"), "evecs");
    let (n, k_all) = (evecs.shape[0], evecs.shape[1]);
    let evecs128: Vec<f64> = (0..n)
        .flat_map(|i| evecs.f64[i * k_all..i * k_all + K_EIG].to_vec())
        .collect();
    let mass = read_tensor(&shape_file(shared, shape, "mass"), "mass").f64;
    let wks = read_tensor(&shape_file(shared, shape, "wks"), "wks");
    ShapeInputs::new(
        InputParts {
            evals: &evals[..K_EIG],
            evecs: &evecs128,
            mass: &mass,
            grad_x: coo_op(shared, shape, "gradX"),
            grad_y: coo_op(shared, shape, "gradY"),
            features: &wks.f64,
            in_channels: wks.shape[1],
        },
        &Device::Cpu,
    )
    .unwrap()
}

fn rel_frobenius(ours: &[f64], reference: &[f64]) -> f64 {
    assert_eq!(ours.len(), reference.len());
    let num: f64 = ours
        .iter()
        .zip(reference)
        .map(|(a, b)| (a - b).powi(2))
        .sum();
    let den: f64 = reference.iter().map(|b| b * b).sum();
    (num / den).sqrt()
}

/// Smallest per-row cosine similarity between two row-major `[n, c]` matrices.
fn min_row_cosine(ours: &[f64], reference: &[f64], c: usize) -> f64 {
    ours.chunks(c)
        .zip(reference.chunks(c))
        .map(|(a, b)| {
            let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            let na = a.iter().map(|x| x * x).sum::<f64>().sqrt();
            let nb = b.iter().map(|x| x * x).sum::<f64>().sqrt();
            dot / (na * nb)
        })
        .fold(1.0, f64::min)
}

fn check_features(shared: &Path, shape: &str, ours: &Tensor, tol: f64) -> (f64, f64) {
    let reference = read_tensor(
        &shape_file(shared, shape, "features_pdcmatch_faust"),
        "features",
    );
    assert_eq!(ours.dims(), reference.shape.as_slice());
    let o = flat(ours);
    let rel = rel_frobenius(&o, &reference.f64);
    let cos = min_row_cosine(&o, &reference.f64, 256);
    println!(
        "{shape} features: rel Frobenius {rel:.3e} (tol {tol:e}), min per-vertex cosine {cos:.8}"
    );
    assert!(
        rel <= tol,
        "{shape}: features rel Frobenius {rel:e} > {tol:e}"
    );
    (rel, cos)
}

#[test]
fn parity_on_fixture_operators_with_intermediates() {
    let Some(shared) = shared_dir("parity_on_fixture_operators_with_intermediates") else {
        return;
    };
    let net = DiffusionNet::load_safetensors(&weights(&shared, "faust"), &Device::Cpu).unwrap();
    let inputs = fixture_inputs(&shared, "tr_reg_080");
    let (features, im) = net.forward_with_intermediates(&inputs, false).unwrap();
    let file = shape_file(&shared, "tr_reg_080", "dnet_intermediates_pdcmatch_faust");
    let mut checks: Vec<(String, &Tensor)> = vec![
        ("first_linear_out".into(), &im.first_linear_out),
        ("block0_diffused".into(), &im.block0_diffused),
        ("block0_gradX_diffused".into(), &im.block0_grad_x_diffused),
        ("block0_gradY_diffused".into(), &im.block0_grad_y_diffused),
        (
            "block0_gradient_features".into(),
            &im.block0_gradient_features,
        ),
    ];
    for (b, t) in im.block_out.iter().enumerate() {
        checks.push((format!("block{b}_out"), t));
    }
    assert_eq!(checks.len(), 9);
    for (name, ours) in checks {
        let reference = read_tensor(&file, &name);
        assert_eq!(ours.dims(), reference.shape.as_slice(), "{name}");
        let rel = rel_frobenius(&flat(ours), &reference.f64);
        println!("080 {name}: rel Frobenius {rel:.3e} (tol 1e-4)");
        assert!(rel <= 1e-4, "{name}: rel Frobenius {rel:e}");
    }
    let (_, cos) = check_features(&shared, "tr_reg_080", &features, 1e-4);
    assert!(cos >= 0.9999, "per-vertex cosine {cos}");
}

#[test]
fn parity_on_fixture_operators_second_shape() {
    let Some(shared) = shared_dir("parity_on_fixture_operators_second_shape") else {
        return;
    };
    let net = DiffusionNet::load_safetensors(&weights(&shared, "faust"), &Device::Cpu).unwrap();
    let features = net
        .forward(&fixture_inputs(&shared, "tr_reg_081"), false)
        .unwrap();
    let (_, cos) = check_features(&shared, "tr_reg_081", &features, 1e-4);
    assert!(cos >= 0.9999, "per-vertex cosine {cos}");
}

#[test]
fn end_to_end_from_raw_off() {
    let Some(shared) = shared_dir("end_to_end_from_raw_off") else {
        return;
    };
    let net = DiffusionNet::load_safetensors(&weights(&shared, "faust"), &Device::Cpu).unwrap();
    let bytes = std::fs::read(shared.join("data/FAUST_r/off/tr_reg_080.off")).unwrap();
    let params = PrepareParams::default();
    let t0 = Instant::now();
    let shape = prepare_bytes(&bytes, Some("tr_reg_080.off"), &params, &CancelFlag::new()).unwrap();
    println!("prepare_bytes: {:.2} s", t0.elapsed().as_secs_f64());
    let wks_ref = read_tensor(&shape_file(&shared, "tr_reg_080", "wks"), "wks").f64;
    let wks_ours: Vec<f64> = (0..shape.wks.nrows())
        .flat_map(|i| (0..shape.wks.ncols()).map(move |j| (i, j)))
        .map(|(i, j)| shape.wks[(i, j)])
        .collect();
    println!(
        "080 own WKS vs fixture: rel Frobenius {:.3e}",
        rel_frobenius(&wks_ours, &wks_ref)
    );
    let inputs = ShapeInputs::from_prepared(&shape, K_EIG, InputKind::Wks, &Device::Cpu).unwrap();
    let features = net.forward(&inputs, false).unwrap();
    let (rel_f64_parse, _) = check_features(&shared, "tr_reg_080", &features, 1e-3);

    // The fixture verts went through float32 parses; prepare the fixture's own (float32,
    // already normalized) verts with our operators to see how much of the gap that explains.
    let mesh = common::fixture_mesh(&shared, "tr_reg_080");
    let shape32 = prepare_mesh(mesh, &ReadInfo::default(), &params, &CancelFlag::new()).unwrap();
    let inputs32 =
        ShapeInputs::from_prepared(&shape32, K_EIG, InputKind::Wks, &Device::Cpu).unwrap();
    let f32_parse = net.forward(&inputs32, false).unwrap();
    let (rel_f32_parse, _) = check_features(&shared, "tr_reg_080", &f32_parse, 1e-3);
    println!(
        "effect of the float32 vertex parse: rel {rel_f64_parse:.3e} (f64 .off parse) vs {rel_f32_parse:.3e} (fixture f32 verts)"
    );
}

#[test]
fn checkpoints_load_with_all_keys() {
    let Some(shared) = shared_dir("checkpoints_load_with_all_keys") else {
        return;
    };
    for (name, in_channels, n_params) in [("faust", 128, 510_336), ("smal", 3, 494_336)] {
        let path = weights(&shared, name);
        let net = DiffusionNet::load_safetensors(&path, &Device::Cpu).unwrap();
        assert_eq!(net.config().in_channels, in_channels, "{name}");
        assert_eq!(net.config().n_parameters(), n_params, "{name}");
        let tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
        let expected = net.config().parameter_shapes();
        assert_eq!(expected.len(), 40);
        assert_eq!(tensors.len(), 40, "{name}: file key count");
        for (key, shape) in &expected {
            assert_eq!(tensors[key].dims(), shape.as_slice(), "{name}: {key}");
        }
        // Loaded values are the file's values (spot check one diffusion time vector).
        let t_file = flat(&tensors["blocks.2.diffusion.diffusion_time"]);
        assert_eq!(flat(net.diffusion_times()[2]), t_file);
    }
    // Missing, unexpected and mis-shaped keys are clean errors naming the key.
    let path = weights(&shared, "faust");
    let cfg = DiffusionNetConfig::default();
    let base = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    let mut missing = base.clone();
    missing.remove("blocks.3.mlp.miniMLP_linear_001.bias");
    let e = DiffusionNet::from_tensors(missing, &cfg, &Device::Cpu).unwrap_err();
    assert!(
        matches!(e, FeatureError::Weights { .. })
            && e.to_string()
                .contains("missing key blocks.3.mlp.miniMLP_linear_001.bias"),
        "{e}"
    );
    let mut extra = base.clone();
    extra.insert(
        "blocks.4.diffusion.diffusion_time".into(),
        Tensor::zeros(128, DType::F32, &Device::Cpu).unwrap(),
    );
    let e = DiffusionNet::from_tensors(extra, &cfg, &Device::Cpu).unwrap_err();
    assert!(e.to_string().contains("unexpected key blocks.4"), "{e}");
    let e = DiffusionNet::from_tensors(base, &DiffusionNetConfig::pdcmatch(3), &Device::Cpu)
        .unwrap_err();
    assert!(
        e.to_string()
            .contains("first_linear.weight: shape [128, 128]"),
        "{e}"
    );
    let e = DiffusionNet::load_safetensors(Path::new("/nonexistent/x.safetensors"), &Device::Cpu)
        .unwrap_err();
    assert!(e.to_string().contains("/nonexistent/x.safetensors"), "{e}");
}

#[test]
fn smal_xyz_model_runs_on_xyz_inputs() {
    let Some(shared) = shared_dir("smal_xyz_model_runs_on_xyz_inputs") else {
        return;
    };
    let net = DiffusionNet::load_safetensors(&weights(&shared, "smal"), &Device::Cpu).unwrap();
    let inputs = fixture_inputs(&shared, "tr_reg_080");
    let verts = read_tensor(&shape_file(&shared, "tr_reg_080", "verts"), "verts");
    let xyz = Tensor::from_vec(verts.f64, (verts.shape[0], 3), &Device::Cpu)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    // The WKS inputs do not fit the xyz model: a clean error, not a panic.
    assert!(net.forward(&inputs, false).is_err());
    let f = net
        .forward(&inputs.with_features(xyz).unwrap(), false)
        .unwrap();
    assert_eq!(f.dims(), &[5000, 256]);
    assert!(flat(&f).iter().all(|v| v.is_finite()));
}

#[test]
#[ignore = "benchmark: run with --ignored on an idle machine"]
fn forward_timing_5k_vertices() {
    let Some(shared) = shared_dir("forward_timing_5k_vertices") else {
        return;
    };
    let net = DiffusionNet::load_safetensors(&weights(&shared, "faust"), &Device::Cpu).unwrap();
    let inputs = fixture_inputs(&shared, "tr_reg_080");
    // The machine is shared: report the median and the minimum wall time of 9 runs, and the
    // process CPU time per forward (robust to other processes, inflated by rayon spinning).
    let stats = |f: &dyn Fn()| {
        f();
        let mut v: Vec<f64> = (0..9)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect();
        v.sort_by(f64::total_cmp);
        (v[v.len() / 2], v[0])
    };
    let time = |f: &dyn Fn()| stats(f).0;
    let cpu0 = process_cpu_seconds();
    let (fwd, fwd_min) = stats(&|| {
        net.forward(&inputs, false).unwrap();
    });
    let cpu_per_fwd = process_cpu_seconds().zip(cpu0).map(|(b, a)| (b - a) / 10.0);
    // Parts of one block, times 4 blocks, to see what dominates.
    let x = net
        .forward_with_intermediates(&inputs, false)
        .unwrap()
        .1
        .first_linear_out;
    let spectral = time(&|| {
        let s = inputs.evecs_t_mass.matmul(&x).unwrap();
        inputs.evecs.matmul(&s).unwrap();
    });
    let sparse = time(&|| {
        inputs.grad_x.matmul(&x).unwrap();
        inputs.grad_y.matmul(&x).unwrap();
    });
    let w = Tensor::zeros((128, 128), DType::F32, &Device::Cpu).unwrap();
    let w384 = Tensor::zeros((384, 128), DType::F32, &Device::Cpu).unwrap();
    let x384 = Tensor::cat(&[&x, &x, &x], 1).unwrap();
    let dense = time(&|| {
        for _ in 0..4 {
            x.matmul(&w).unwrap();
        }
        x384.matmul(&w384).unwrap();
    });
    let threads = candle_core::utils::get_num_threads();
    println!(
        "DiffusionNet forward, n = 5000, {threads} threads: median {:.1} ms, min {:.1} ms (reference CPU 124 ms: {:.1}x / {:.1}x), process CPU time {:.1} ms per forward",
        fwd * 1e3,
        fwd_min * 1e3,
        0.124 / fwd,
        0.124 / fwd_min,
        cpu_per_fwd.unwrap_or(f64::NAN) * 1e3
    );
    println!(
        "  per forward (4 blocks): spectral matmuls {:.1} ms, sparse grad ops {:.1} ms, block dense layers {:.1} ms",
        4.0 * spectral * 1e3,
        4.0 * sparse * 1e3,
        4.0 * dense * 1e3
    );
    // Loose guard only (shared, contended machine): the best run must beat the reference.
    assert!(
        fwd_min < 0.124,
        "forward {fwd_min} s is slower than the reference"
    );
}

/// utime + stime of this process from /proc (Linux), in seconds.
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesized command name; utime, stime are fields 14 and 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}
