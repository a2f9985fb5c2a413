//! Timings of the functional-map layer at benchmark size (prints, asserts nothing about speed).
//! Ignored by default; run with
//! `cargo test --release --test fmap_timing -- --ignored --nocapture`.

mod common;

use std::time::Instant;

use faer::{Mat, Par};
use pdcmatch::CancelFlag;
use pdcmatch::fmap::{
    FmapSolveParams, ZoomOutParams, regularized_fmap, source_from_target_from_fmap,
    spectral_descriptors, zoomout,
};
use pdcmatch::knn::nearest_neighbors;
use pdcmatch::spectral::eigen::Eigenbasis;

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn pseudo_random(n: usize, d: usize, seed: u64) -> Mat<f64> {
    let mut s = seed;
    Mat::from_fn(n, d, |_, _| {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    })
}

fn fixture_basis(shared: &std::path::Path, shape: &str) -> (Eigenbasis, Mat<f64>) {
    use common::{read_tensor, shape_file};
    let m = |t: common::Tensor| {
        let c = t.shape[1];
        Mat::from_fn(t.shape[0], c, |i, j| t.f64[i * c + j])
    };
    let evecs = m(read_tensor(&shape_file(shared, shape, "evecs"), "evecs"));
    let evals = read_tensor(&shape_file(shared, shape, "evals"), "evals").f64;
    let mass = read_tensor(&shape_file(shared, shape, "mass"), "mass").f64;
    let feats = m(read_tensor(
        &shape_file(shared, shape, "features_pdcmatch_faust"),
        "features",
    ));
    let evecs_t_mass = Mat::from_fn(evecs.ncols(), evecs.nrows(), |i, j| evecs[(j, i)] * mass[j]);
    let basis = Eigenbasis {
        residuals: vec![0.0; evals.len()],
        evals,
        evecs,
        evecs_t_mass,
        stats: Default::default(),
    };
    (basis, feats)
}

#[test]
#[ignore = "timing; run explicitly with --ignored --nocapture"]
fn timings_at_5k() {
    let threads = rayon::current_num_threads();
    let par = Par::rayon(0);
    eprintln!("rayon threads: {threads}");
    // Machine calibration (the box is shared): one dense 2000^3 f64 GEMM, 1 thread.
    let x = pseudo_random(2000, 2000, 3);
    let t = Instant::now();
    let y = x.as_ref() * x.as_ref();
    eprintln!(
        "calibration: 2000^3 GEMM {:.1} ms = {:.1} GFLOP/s (1 thread, idle box ~72)",
        ms(t),
        16e3 / ms(t)
    );
    assert_eq!(y.nrows(), 2000);

    let q = pseudo_random(5000, 200, 1);
    let p = pseudo_random(5000, 200, 2);
    for (name, par) in [("1 thread", Par::Seq), ("rayon", par)] {
        let t = Instant::now();
        let nn = nearest_neighbors(q.as_ref(), p.as_ref(), par).unwrap();
        eprintln!(
            "nearest_neighbors 5000 x 5000, d = 200, {name}: {:.1} ms",
            ms(t)
        );
        assert_eq!(nn.len(), 5000);
    }

    let Some(shared) = common::shared_dir("timings_at_5k (pair part)") else {
        return;
    };
    let (bx, fx) = fixture_basis(&shared, "tr_reg_080");
    let (by, fy) = fixture_basis(&shared, "tr_reg_081");
    for (name, par) in [("1 thread", Par::Seq), ("rayon", par)] {
        let t0 = Instant::now();
        let a = spectral_descriptors(&bx, 200, fx.as_ref()).unwrap();
        let b = spectral_descriptors(&by, 200, fy.as_ref()).unwrap();
        let t_desc = ms(t0);
        let t = Instant::now();
        let params = FmapSolveParams {
            par,
            ..Default::default()
        };
        let cxy = regularized_fmap(a.as_ref(), b.as_ref(), &bx.evals, &by.evals, &params).unwrap();
        let t_solve = ms(t);
        let t = Instant::now();
        let p2p =
            source_from_target_from_fmap(cxy.as_ref(), bx.evecs.as_ref(), by.evecs.as_ref(), par)
                .unwrap();
        let t_conv = ms(t);
        let t = Instant::now();
        let zp = ZoomOutParams {
            k_end: 200,
            step: 5,
            both_directions: false,
            par,
            subsample: None,
            project_at_full: true,
            project_sample: None,
            final_sample: None,
        };
        let c20 = cxy.as_ref().submatrix(0, 0, 20, 20);
        let z = zoomout(c20, &bx, &by, &zp, &CancelFlag::new()).unwrap();
        let t_zoom = ms(t);
        eprintln!(
            "{name}: descriptors {t_desc:.1} ms, regularized_fmap k=200 d=256 {t_solve:.1} ms, \
             fmap->pointmap k=200 {t_conv:.1} ms, ZoomOut 20->200 step 5 ({} steps) {t_zoom:.1} ms; \
             total {:.1} ms",
            z.iterations,
            ms(t0)
        );
        let t = Instant::now();
        let fast = ZoomOutParams {
            subsample: Some(1000),
            ..zp
        };
        let zf = zoomout(c20, &bx, &by, &fast, &CancelFlag::new()).unwrap();
        let t_fast = ms(t);
        let agree = zf
            .source_from_target
            .iter()
            .zip(&z.source_from_target)
            .filter(|(a, b)| a == b)
            .count();
        eprintln!(
            "  ZoomOut 20->200 step 5, subsample 1000 (last two maps at full resolution): {t_fast:.1} ms; \
             descriptors + fmap + map + this ZoomOut {:.1} ms; map equals the full ZoomOut's on {agree} of {}",
            t_desc + t_solve + t_conv + t_fast,
            zf.source_from_target.len()
        );
        let same = p2p
            .iter()
            .zip(&z.source_from_target)
            .filter(|(a, b)| a == b)
            .count();
        eprintln!(
            "  ZoomOut map agrees with the direct k=200 map on {same} of {} vertices",
            p2p.len()
        );
    }
}
