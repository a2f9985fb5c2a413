//! Functional-map layer against the official PDCMatch fixtures (X = tr_reg_080 = source,
//! Y = tr_reg_081 = target). Inputs are the fixture's own evecs/evals/mass/features, so sign
//! conventions match and results are compared directly (README section 3).

mod common;

use common::{pair_file, read_tensor, shape_file, shared_dir};
use faer::{Mat, MatRef, Par};
use pdcmatch::fmap::{
    FmapSolveParams, fmap_from_pointmap, regularized_fmap, resolvent_mask,
    source_from_target_by_features, source_from_target_from_fmap, spectral_descriptors,
};
use pdcmatch::spectral::eigen::Eigenbasis;
use std::path::Path;

fn matrix(t: &common::Tensor) -> Mat<f64> {
    let (r, c) = (t.shape[0], t.shape[1]);
    Mat::from_fn(r, c, |i, j| t.f64[i * c + j])
}

fn basis(shared: &Path, shape: &str) -> Eigenbasis {
    let evecs = matrix(&read_tensor(&shape_file(shared, shape, "evecs"), "evecs"));
    let evals = read_tensor(&shape_file(shared, shape, "evals"), "evals").f64;
    let mass = read_tensor(&shape_file(shared, shape, "mass"), "mass").f64;
    let evecs_t_mass = Mat::from_fn(evecs.ncols(), evecs.nrows(), |i, j| evecs[(j, i)] * mass[j]);
    Eigenbasis {
        residuals: vec![0.0; evals.len()],
        evals,
        evecs,
        evecs_t_mass,
        stats: Default::default(),
    }
}

fn features(shared: &Path, shape: &str) -> Mat<f64> {
    matrix(&read_tensor(
        &shape_file(shared, shape, "features_pdcmatch_faust"),
        "features",
    ))
}

fn rel_frobenius(a: MatRef<f64>, b: MatRef<f64>) -> f64 {
    assert_eq!(a.shape(), b.shape());
    (a - b).norm_l2() / b.norm_l2()
}

fn agreement(a: &[u32], b: &[i64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).filter(|(x, y)| **x as i64 == **y).count() as f64 / a.len() as f64
}

#[test]
fn regularized_fmap_matches_reference() {
    let Some(shared) = shared_dir("regularized_fmap_matches_reference") else {
        return;
    };
    let (bx, by) = (basis(&shared, "tr_reg_080"), basis(&shared, "tr_reg_081"));
    let (fx, fy) = (
        features(&shared, "tr_reg_080"),
        features(&shared, "tr_reg_081"),
    );
    let rf = pair_file(&shared, "regularized_fmap");

    let a = spectral_descriptors(&bx, 200, fx.as_ref()).unwrap();
    let b = spectral_descriptors(&by, 200, fy.as_ref()).unwrap();
    let err_a = rel_frobenius(a.as_ref(), matrix(&read_tensor(&rf, "A_spec_x")).as_ref());
    let err_b = rel_frobenius(b.as_ref(), matrix(&read_tensor(&rf, "B_spec_y")).as_ref());
    let mask = resolvent_mask(&bx.evals, &by.evals, 0.5);
    let err_d = rel_frobenius(mask.as_ref(), matrix(&read_tensor(&rf, "mask_D")).as_ref());

    let params = FmapSolveParams {
        par: Par::rayon(2),
        ..Default::default()
    };
    let cxy = regularized_fmap(a.as_ref(), b.as_ref(), &bx.evals, &by.evals, &params).unwrap();
    let cyx = regularized_fmap(b.as_ref(), a.as_ref(), &by.evals, &bx.evals, &params).unwrap();
    let err_cxy = rel_frobenius(cxy.as_ref(), matrix(&read_tensor(&rf, "Cxy")).as_ref());
    let err_cyx = rel_frobenius(cyx.as_ref(), matrix(&read_tensor(&rf, "Cyx")).as_ref());
    eprintln!(
        "rel Frobenius: A_spec_x {err_a:.2e}, B_spec_y {err_b:.2e}, mask_D {err_d:.2e}, \
         Cxy {err_cxy:.2e}, Cyx {err_cyx:.2e}"
    );
    // Tolerances: README section 3 (float32 reference vs our float64 on the same inputs).
    assert!(
        err_a <= 1e-5 && err_b <= 1e-5,
        "spectral descriptors {err_a} {err_b}"
    );
    assert!(err_d <= 1e-5, "mask {err_d}");
    assert!(
        err_cxy <= 1e-4 && err_cyx <= 1e-4,
        "Cxy {err_cxy}, Cyx {err_cyx}"
    );
    // The sequential path gives the same numbers (rows are independent).
    let seq = regularized_fmap(
        a.as_ref(),
        b.as_ref(),
        &bx.evals,
        &by.evals,
        &Default::default(),
    )
    .unwrap();
    assert_eq!(seq, cxy);
}

#[test]
fn test_pipeline_pointmaps_match_reference() {
    let Some(shared) = shared_dir("test_pipeline_pointmaps_match_reference") else {
        return;
    };
    let (bx, by) = (basis(&shared, "tr_reg_080"), basis(&shared, "tr_reg_081"));
    let (fx, fy) = (
        features(&shared, "tr_reg_080"),
        features(&shared, "tr_reg_081"),
    );
    let tp = pair_file(&shared, "test_p2p");
    let par = Par::rayon(2);

    // Hard Pyx: for each Y (target) vertex the X (source) vertex of maximal cosine similarity.
    let ref_hard = read_tensor(&tp, "pyx_hard_argmax").i64;
    let hard = source_from_target_by_features(fy.as_ref(), fx.as_ref(), par).unwrap();
    let agree_hard = agreement(&hard, &ref_hard);

    // Cxy_test = Phi_y^+ Pyx Phi_x from the reference's hard map (isolates this step).
    let ref_hard_u32: Vec<u32> = ref_hard.iter().map(|&v| v as u32).collect();
    let cxy = fmap_from_pointmap(
        &ref_hard_u32,
        bx.evecs.as_ref(),
        by.evecs_t_mass.as_ref(),
        par,
    )
    .unwrap();
    let ref_cxy = matrix(&read_tensor(&tp, "Cxy_test"));
    let err_c = rel_frobenius(cxy.as_ref(), ref_cxy.as_ref());

    // p2p_yx from the reference Cxy_test, and end to end from our own hard map and fmap.
    let ref_p2p = read_tensor(&tp, "p2p_yx").i64;
    let p2p =
        source_from_target_from_fmap(ref_cxy.as_ref(), bx.evecs.as_ref(), by.evecs.as_ref(), par)
            .unwrap();
    let agree_p2p = agreement(&p2p, &ref_p2p);
    let own_c =
        fmap_from_pointmap(&hard, bx.evecs.as_ref(), by.evecs_t_mass.as_ref(), par).unwrap();
    let own_p2p =
        source_from_target_from_fmap(own_c.as_ref(), bx.evecs.as_ref(), by.evecs.as_ref(), par)
            .unwrap();
    let agree_own = agreement(&own_p2p, &ref_p2p);
    eprintln!(
        "pyx_hard_argmax agreement {:.3}%, Cxy_test rel Frobenius {err_c:.2e}, \
         p2p_yx agreement {:.3}% (from fixture Cxy_test), {:.3}% (end to end)",
        100.0 * agree_hard,
        100.0 * agree_p2p,
        100.0 * agree_own
    );
    assert_eq!(hard.len(), by.evecs.nrows());
    assert!(agree_hard >= 0.995, "hard argmax agreement {agree_hard}");
    assert!(err_c <= 1e-4, "Cxy_test {err_c}");
    assert!(
        agree_p2p >= 0.99 && agree_own >= 0.99,
        "p2p {agree_p2p} / {agree_own}"
    );
}

/// ZoomOut on the real pair, scored with the reference metric (graph geodesics on X at every
/// 10th FAUST landmark): starting from the reference test fmap truncated to 20x20, the
/// subsampled ZoomOut to 200 must clearly improve on its start and land near the reference map
/// (which uses the network's full 200x200 fmap). Measured (x100): reference 1.070, start 2.596,
/// subsampled ZoomOut 1.397 (full-resolution ZoomOut: 1.183).
#[test]
fn zoomout_on_faust_pair_keeps_or_improves_geodesic_error() {
    use pdcmatch::CancelFlag;
    use pdcmatch::fmap::{ZoomOutParams, zoomout};
    use pdcmatch::spectral::geodesic::EdgeGraph;
    let Some(shared) = shared_dir("zoomout_on_faust_pair_keeps_or_improves_geodesic_error") else {
        return;
    };
    let read_vts = |name: &str| -> Vec<usize> {
        let path = shared.join(format!("data/FAUST_r/corres/{name}.vts"));
        let text = std::fs::read_to_string(path).unwrap();
        text.split_whitespace()
            .map(|t| t.parse::<usize>().unwrap() - 1)
            .collect()
    };
    let (corr_x, corr_y) = (read_vts("tr_reg_080"), read_vts("tr_reg_081"));
    let landmarks: Vec<usize> = (0..corr_x.len()).step_by(10).collect();
    let graph = EdgeGraph::new(&common::fixture_mesh(&shared, "tr_reg_080")).unwrap();
    let sources: Vec<usize> = landmarks.iter().map(|&l| corr_x[l]).collect();
    let dist = graph.distances_from_many(&sources).unwrap();
    let geo = |p2p: &[u32]| -> f64 {
        landmarks
            .iter()
            .enumerate()
            .map(|(s, &l)| dist[s][p2p[corr_y[l]] as usize])
            .sum::<f64>()
            / landmarks.len() as f64
    };
    let (bx, by) = (basis(&shared, "tr_reg_080"), basis(&shared, "tr_reg_081"));
    let tp = pair_file(&shared, "test_p2p");
    let ref_p2p: Vec<u32> = read_tensor(&tp, "p2p_yx")
        .i64
        .iter()
        .map(|&v| v as u32)
        .collect();
    let cxy = matrix(&read_tensor(&tp, "Cxy_test"));
    let c20 = cxy.as_ref().submatrix(0, 0, 20, 20);
    let par = Par::rayon(2);
    let p2p20 =
        source_from_target_from_fmap(c20, bx.evecs.as_ref(), by.evecs.as_ref(), par).unwrap();
    let params = ZoomOutParams {
        k_end: 200,
        step: 5,
        par,
        subsample: Some(1000),
        ..Default::default()
    };
    let z = zoomout(c20, &bx, &by, &params, &CancelFlag::new()).unwrap();
    let (e_ref, e20, ez) = (geo(&ref_p2p), geo(&p2p20), geo(&z.source_from_target));
    eprintln!(
        "mean geodesic error x100 on {} landmarks: reference p2p {:.3}, Cxy_test[:20,:20] {:.3}, \
         ZoomOut 20->200 (subsample 1000) {:.3}",
        landmarks.len(),
        100.0 * e_ref,
        100.0 * e20,
        100.0 * ez
    );
    // The metric reproduces the fixture's geo_err on these landmarks (float32 distances there).
    let ref_err = read_tensor(&tp, "geo_err").f64;
    let fixture_mean = landmarks.iter().map(|&l| ref_err[l]).sum::<f64>() / landmarks.len() as f64;
    assert!(
        (e_ref - fixture_mean).abs() < 1e-5,
        "{e_ref} vs fixture {fixture_mean}"
    );
    assert!(
        ez < 0.6 * e20,
        "ZoomOut must improve on its start: {ez} vs {e20}"
    );
    assert!(ez < 1.5 * e_ref, "ZoomOut {ez} vs reference {e_ref}");
}
