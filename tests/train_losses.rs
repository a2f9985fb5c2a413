//! Training losses: the differentiable solves and the whole pair loss against finite
//! differences (f64), each term on a hand-computed case, and the reference fixture's loss
//! values for the fixture pair (../shared).

mod common;
mod numeric;

use std::path::Path;
use std::sync::Arc;

use candle_core::{DType, Device, Tensor, Var};
use common::{read_coo, read_tensor, shape_file, shared_dir};
use faer::Mat;
use numeric::{Lcg, flat, worst_central_difference};
use pdcmatch::features::inputs::InputParts;
use pdcmatch::features::{ShapeInputs, SparseCsr};
use pdcmatch::pdc::DeformLossKind;
use pdcmatch::train::solve_op::{row_regularized_solve, spd_solve};
use pdcmatch::train::{
    PairLossConfig, TrainShape, bijectivity_orthogonality, deform_loss_tensor, pair_loss,
};

fn t64(v: Vec<f64>, shape: (usize, usize)) -> Tensor {
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

/// Max relative error of the analytic gradient of `f` at `var` against central differences
/// on `n_probe` coordinates (spread over the tensor).
fn gradcheck(var: &Var, f: &dyn Fn(&Tensor) -> Tensor, n_probe: usize, h: f64) -> f64 {
    let loss = f(var.as_tensor());
    let grads = loss.backward().unwrap();
    let g = flat(
        grads
            .get(var.as_tensor())
            .expect("no gradient reached the input"),
    );
    let base = flat(var.as_tensor());
    let shape = var.as_tensor().shape().clone();
    worst_central_difference(&base, &g, (0..n_probe).map(|p| p * 7919), h, |v| {
        scalar(&f(
            &Tensor::from_vec(v, shape.clone(), &Device::Cpu).unwrap()
        ))
    })
}

fn random_spd(rng: &mut Lcg, k: usize) -> Vec<f64> {
    let a = rng.vec(k * k, -1.0, 1.0);
    let mut s = vec![0.0; k * k];
    for i in 0..k {
        for j in 0..k {
            s[i * k + j] = (0..k).map(|l| a[i * k + l] * a[j * k + l]).sum::<f64>();
        }
        s[i * k + i] += 0.5;
    }
    s
}

#[test]
fn spd_solve_matches_its_residual_and_finite_differences() {
    let mut rng = Lcg(3);
    let k = 7;
    let a = t64(random_spd(&mut rng, k), (k, k));
    let b = t64(rng.vec(k * 3, -1.0, 1.0), (k, 3));
    let x = spd_solve(&a, &b).unwrap();
    let residual = (a.matmul(&x).unwrap() - &b).unwrap();
    assert!(flat(&residual).iter().all(|v| v.abs() < 1e-12));

    let weights = t64(rng.vec(k * 3, -1.0, 1.0), (k, 3));
    let b_var = Var::from_tensor(&b).unwrap();
    let err_b = gradcheck(
        &b_var,
        &|bb| {
            (spd_solve(&a, bb).unwrap() * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
        },
        21,
        1e-6,
    );
    assert!(err_b < 1e-7, "d/dB rel err {err_b}");
    // Symmetric perturbations keep A positive definite and are what a Gram matrix sees.
    let a_var = Var::from_tensor(&a).unwrap();
    let sym = |aa: &Tensor| ((aa + aa.t().unwrap()).unwrap() * 0.5).unwrap();
    let err_a = gradcheck(
        &a_var,
        &|aa| {
            (spd_solve(&sym(aa), &b).unwrap() * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
        },
        25,
        1e-6,
    );
    assert!(err_a < 1e-7, "d/dA rel err {err_a}");
}

#[test]
fn row_regularized_solve_rows_and_gradients() {
    let mut rng = Lcg(5);
    let (k, m) = (6, 4);
    let g = t64(random_spd(&mut rng, k), (k, k));
    let r = t64(rng.vec(m * k, -1.0, 1.0), (m, k));
    let d: Vec<f64> = (0..m * k).map(|_| rng.next() * 3.0).collect();
    let diag = Arc::new(Mat::from_fn(m, k, |i, j| d[i * k + j]));
    let x = row_regularized_solve(&g, &r, diag.clone()).unwrap();
    let (gv, rv, xv) = (flat(&g), flat(&r), flat(&x));
    for i in 0..m {
        for row in 0..k {
            let lhs: f64 = (0..k)
                .map(|c| {
                    let a = gv[row * k + c] + if row == c { d[i * k + c] } else { 0.0 };
                    a * xv[i * k + c]
                })
                .sum();
            assert!((lhs - rv[i * k + row]).abs() < 1e-12, "row {i} residual");
        }
    }
    let weights = t64(rng.vec(m * k, -1.0, 1.0), (m, k));
    let r_var = Var::from_tensor(&r).unwrap();
    let err_r = gradcheck(
        &r_var,
        &|rr| {
            (row_regularized_solve(&g, rr, diag.clone()).unwrap() * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
        },
        20,
        1e-6,
    );
    assert!(err_r < 1e-7, "d/dR rel err {err_r}");
    let g_var = Var::from_tensor(&g).unwrap();
    let err_g = gradcheck(
        &g_var,
        &|gg| {
            let s = ((gg + gg.t().unwrap()).unwrap() * 0.5).unwrap();
            (row_regularized_solve(&s, &r, diag.clone()).unwrap() * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
        },
        30,
        1e-6,
    );
    assert!(err_g < 1e-7, "d/dG rel err {err_g}");
}

#[test]
fn bijectivity_and_orthogonality_hand_case() {
    // Cxy = diag(2, 1), Cyx = I: Cxy Cyx - I = diag(1, 0) twice -> 2; Cxy^T Cxy - I = diag(3, 0)
    // -> 9, Cyx -> 0.
    let c_xy = t64(vec![2.0, 0.0, 0.0, 1.0], (2, 2));
    let c_yx = t64(vec![1.0, 0.0, 0.0, 1.0], (2, 2));
    let (bij, orth) = bijectivity_orthogonality(&c_xy, &c_yx).unwrap();
    assert!((scalar(&bij) - 2.0).abs() < 1e-12);
    assert!((scalar(&orth) - 9.0).abs() < 1e-12);
}

#[test]
fn deform_loss_hand_case() {
    // Two points, distances 3 (3-4-0 triangle... (3,4,0) -> 5) and 0; p = (0.5, 1):
    // D = 0.5 * 5 + 1 * 0 = 2.5, W = (2 - 1.5) / 1.5 = 1/3.
    let a = t64(vec![3.0, 4.0, 0.0, 1.0, 1.0, 1.0], (2, 3));
    let b = t64(vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0], (2, 3));
    let p = Tensor::from_vec(vec![0.5f64, 1.0], 2, &Device::Cpu).unwrap();
    let full = scalar(&deform_loss_tensor(&a, &b, &p, DeformLossKind::Full, 2.0, 1.0).unwrap());
    assert!((full - 2.0 * 2.5 / 3.0).abs() < 1e-6, "full {full}");
    let d_only = scalar(&deform_loss_tensor(&a, &b, &p, DeformLossKind::NoP, 1.0, 2.0).unwrap());
    // The 1e-12 floor under the square root adds 1e-6 per exactly matched point.
    assert!((d_only - 5.0).abs() < 1e-5, "noP with scale 2: {d_only}");
    let w_only =
        scalar(&deform_loss_tensor(&a, &b, &p, DeformLossKind::NoOutlier, 1.0, 1.0).unwrap());
    assert!((w_only - 1.0 / 3.0).abs() < 1e-12);
}

const K_EIG: usize = 128;

fn coo_op(shared: &Path, shape: &str, file: &str) -> SparseCsr {
    let c = read_coo(&shape_file(shared, shape, file));
    SparseCsr::from_coo(c.n_rows, c.n_cols, &c.rows, &c.cols, &c.vals).unwrap()
}

fn fixture_shape(shared: &Path, name: &str) -> (TrainShape, Tensor) {
    let evals = read_tensor(&shape_file(shared, name, "evals"), "evals").f64;
    let evecs = read_tensor(&shape_file(shared, name, "evecs"), "evecs");
    let (n, k_all) = (evecs.shape[0], evecs.shape[1]);
    let evecs128: Vec<f64> = (0..n)
        .flat_map(|i| evecs.f64[i * k_all..i * k_all + K_EIG].to_vec())
        .collect();
    let mass = read_tensor(&shape_file(shared, name, "mass"), "mass").f64;
    let wks = read_tensor(&shape_file(shared, name, "wks"), "wks");
    let verts = read_tensor(&shape_file(shared, name, "verts"), "verts").f64;
    let inputs = ShapeInputs::new(
        InputParts {
            evals: &evals[..K_EIG],
            evecs: &evecs128,
            mass: &mass,
            grad_x: coo_op(shared, name, "gradX"),
            grad_y: coo_op(shared, name, "gradY"),
            features: &wks.f64,
            in_channels: wks.shape[1],
        },
        &Device::Cpu,
    )
    .unwrap();
    let shape = TrainShape::from_parts(name, inputs, &evecs.f64, &evals, &mass, &verts, DType::F32)
        .unwrap();
    let f = read_tensor(
        &shape_file(shared, name, "features_pdcmatch_faust"),
        "features",
    );
    let feats = Tensor::from_vec(f.f64, (f.shape[0], f.shape[1]), &Device::Cpu)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    (shape, feats)
}

#[test]
fn fixture_pair_losses_match_the_reference() {
    let Some(shared) = shared_dir("fixture_pair_losses_match_the_reference") else {
        return;
    };
    let (x, fx) = fixture_shape(&shared, "tr_reg_080");
    let (y, fy) = fixture_shape(&shared, "tr_reg_081");
    let all = |n: usize| (0..n as u32).collect::<Vec<_>>();
    let cfg = PairLossConfig::default();
    let loss = pair_loss(
        &fx,
        &fy,
        &x,
        &y,
        &all(x.n_vertices()),
        &all(y.n_vertices()),
        &cfg,
        true,
    )
    .unwrap();
    let v = &loss.values;
    let losses = shared.join("reference/fixtures/pair_tr_reg_080_tr_reg_081/losses.safetensors");
    let reference = |name: &str| read_tensor(&losses, name).f64[0];
    for (what, ours, tol) in [
        ("l_bij", v.bij, 1e-5),
        ("l_orth", v.orth, 1e-5),
        ("l_align", v.align, 1e-5),
        // fixtures README: losses rel <= 1e-4, l_deform <= 1e-3 (19 unrolled EM passes with a
        // thresholded gamma amplify rounding; measured 2.9e-4 with our EM in f64, 8.5e-4 to
        // 1.0e-3 when it ran in f32).
        ("l_deform_full_w2", v.deform, 1e-3),
    ] {
        let r = reference(what);
        let rel = (ours - r).abs() / r.abs();
        eprintln!("{what}: ours {ours:.6}, reference {r:.6}, rel {rel:.2e}");
        assert!(
            rel <= tol,
            "{what}: ours {ours}, reference {r} (rel {rel:.2e} > {tol})"
        );
    }
    assert_eq!(
        v.em_passes, 19,
        "the fixture pair runs the maximum 19 passes"
    );
}

/// The Dirichlet term of the pair loss is `w (E_x(Pxy Y) + E_y(Pyx X))` with the soft maps
/// formed densely here, independently of the blockwise soft-map op; its gradient in the
/// features matches central differences; and it refuses sampled soft maps.
#[test]
fn dirichlet_term_is_the_energy_of_both_soft_maps() {
    use pdcmatch::CancelFlag;
    use pdcmatch::features::InputKind;
    use pdcmatch::mesh::ReadInfo;
    use pdcmatch::prepare::{PrepareParams, prepare_mesh};
    use pdcmatch::train::dirichlet::{dirichlet_energy, stiffness_of};
    let prepared = |bend: f64| {
        let mut params = PrepareParams::default();
        params.eigen.k = 12;
        params.k_descriptor = 12;
        let mesh = pdcmatch::shapes::bend(&pdcmatch::shapes::torus(10, 6, 1.0, 0.4), bend);
        prepare_mesh(mesh, &ReadInfo::default(), &params, &CancelFlag::new()).unwrap()
    };
    let (px, py) = (prepared(0.2), prepared(0.5));
    let shape = |name: &str, p| {
        TrainShape::from_prepared_input(name, p, 10, 10, InputKind::Xyz, DType::F64).unwrap()
    };
    let (x, y) = (shape("x", &px), shape("y", &py));
    let (nx, ny) = (x.n_vertices(), y.n_vertices());
    let mut rng = Lcg(11);
    let fx = t64(rng.vec(nx * 8, -1.0, 1.0), (nx, 8));
    let fy = t64(rng.vec(ny * 8, -1.0, 1.0), (ny, 8));
    let all = |n: usize| (0..n as u32).collect::<Vec<_>>();
    let cfg = |w: f64| PairLossConfig {
        k: 10,
        w_dirichlet: w,
        ..PairLossConfig::default()
    };
    let loss = |fx: &Tensor, w: f64| {
        pair_loss(fx, &fy, &x, &y, &all(nx), &all(ny), &cfg(w), false).unwrap()
    };
    let (off, on) = (loss(&fx, 0.0), loss(&fx, 5.0));

    // Dense soft maps: rows L2-normalized, scores / tau, row softmax each way.
    let normalize = |f: &Tensor| {
        let norm = f.sqr().unwrap().sum_keepdim(1).unwrap().sqrt().unwrap();
        f.broadcast_div(&norm).unwrap()
    };
    let s = (normalize(&fx).matmul(&normalize(&fy).t().unwrap()).unwrap() / 0.07).unwrap();
    let softmax = |s: &Tensor| candle_nn_free_softmax(s);
    let f_x = softmax(&s).matmul(&y.verts).unwrap();
    let f_y = softmax(&s.t().unwrap().contiguous().unwrap())
        .matmul(&x.verts)
        .unwrap();
    let energy = |f: &Tensor, p| {
        let l = stiffness_of(p)
            .unwrap()
            .to_dense(DType::F64, &Device::Cpu)
            .unwrap();
        scalar(&(f * l.matmul(f).unwrap()).unwrap().sum_all().unwrap()) / 3.0
    };
    let want = 5.0 * (energy(&f_x, &px) + energy(&f_y, &py));
    assert!(want > 0.0);
    let got = on.values.total - off.values.total;
    assert!((got - want).abs() < 1e-9 * want, "{got} vs {want}");
    assert!((on.values.dirichlet - want).abs() < 1e-9 * want);
    // The sparse energy equals the dense one.
    let sparse = scalar(&dirichlet_energy(&f_x, &stiffness_of(&px).unwrap()).unwrap());
    assert!((sparse - energy(&f_x, &px)).abs() < 1e-10 * sparse.abs().max(1e-30));

    // Gradient in the source features through the soft maps.
    let var = Var::from_tensor(&fx).unwrap();
    let worst = gradcheck(&var, &|f| loss(f, 5.0).total, 12, 1e-6);
    assert!(worst < 1e-5, "worst relative gradient error {worst}");

    // Sampled soft maps cannot carry a whole-mesh energy.
    let sampled: Vec<u32> = (0..nx as u32).step_by(2).collect();
    let e = pair_loss(&fx, &fy, &x, &y, &sampled, &all(ny), &cfg(5.0), false).unwrap_err();
    assert!(e.to_string().contains("set sample to 0"), "{e}");
}

/// Row softmax of a dense f64 matrix, written out (max-shifted).
fn candle_nn_free_softmax(s: &Tensor) -> Tensor {
    let max = s.max_keepdim(1).unwrap();
    let e = s.broadcast_sub(&max).unwrap().exp().unwrap();
    let sum = e.sum_keepdim(1).unwrap();
    e.broadcast_div(&sum).unwrap()
}
