//! Area-proportional vertex sampling for the training soft maps (`pdcmatch train --sample-by
//! area`): the sampler draws about in proportion to the weights, and the projector built on
//! such a sample still integrates over the whole surface. Needs nothing from ../shared.

use candle_core::DType;
use pdcmatch::CancelFlag;
use pdcmatch::mesh::ReadInfo;
use pdcmatch::prepare::{PrepareParams, prepare_mesh};
use pdcmatch::remesh::decimate::{DecimateParams, decimate_to_edge_length};
use pdcmatch::shapes::icosphere;
use pdcmatch::train::{
    SampleBy, TrainShape, inclusion_probabilities, projector_on, sample_vertices_weighted,
};

#[test]
fn weighted_samples_are_distinct_sorted_seeded_and_follow_the_weights() {
    // 500 light vertices, 500 four times heavier, 10 weightless.
    let mut w = vec![1.0; 500];
    w.extend(std::iter::repeat_n(4.0, 500));
    w.extend(std::iter::repeat_n(0.0, 10));
    let s = sample_vertices_weighted(&w, 200, 7);
    assert_eq!(s.len(), 200);
    assert!(s.windows(2).all(|p| p[0] < p[1]), "not sorted and distinct");
    assert_eq!(s, sample_vertices_weighted(&w, 200, 7));
    assert_ne!(s, sample_vertices_weighted(&w, 200, 8));
    assert!(s.iter().all(|&i| i < 1000), "a weightless vertex was drawn");
    // Without replacement at 20 % of the vertices the heavy share stays near 4 / 5.
    let heavy = s.iter().filter(|&&i| (500..1000).contains(&i)).count();
    assert!((140..=180).contains(&heavy), "{heavy} of 200 heavy");
    // Inclusion probabilities: proportional, summing to m, capped at 1.
    let pi = inclusion_probabilities(&w, 200);
    assert!((pi.iter().sum::<f64>() - 200.0).abs() < 1e-9);
    assert!((pi[600] / pi[0] - 4.0).abs() < 1e-12 && pi[1005] == 0.0);
    let mut skewed = vec![1.0; 100];
    skewed[0] = 1000.0;
    let pi = inclusion_probabilities(&skewed, 10);
    assert_eq!(pi[0], 1.0);
    assert!((pi.iter().sum::<f64>() - 10.0).abs() < 1e-9 && (pi[1] - 9.0 / 99.0).abs() < 1e-12);
    assert!(sample_vertices_weighted(&skewed, 10, 3).contains(&0));
    assert_eq!(sample_vertices_weighted(&w, 0, 1).len(), w.len());
    assert_eq!(sample_vertices_weighted(&w, 5000, 1).len(), w.len());
}

#[test]
fn area_samples_on_an_uneven_mesh_integrate_like_the_whole_surface() {
    // A sphere meshed twice as coarsely for x > 0: coarse vertices carry about 4x the mass.
    let mesh = decimate_to_edge_length(
        &icosphere(4, 1.0),
        |p| if p[0] > 0.0 { 0.24 } else { 0.12 },
        &DecimateParams::default(),
    )
    .mesh;
    let mut p = PrepareParams::default();
    p.eigen.k = 24;
    p.k_descriptor = 16;
    let prepared = prepare_mesh(mesh, &ReadInfo::default(), &p, &CancelFlag::new()).unwrap();
    let n = prepared.n_vertices();
    let shape = TrainShape::from_prepared("uneven", &prepared, 24, 16, DType::F64).unwrap();
    // Coefficients of f(v) = 1 + x(v) in the first 8 eigenfunctions, over the whole surface.
    let f: Vec<f64> = prepared.mesh.positions.iter().map(|q| 1.0 + q[0]).collect();
    let coefficients = |proj: &candle_core::Tensor, idx: &[u32]| -> Vec<f64> {
        let rows: Vec<Vec<f64>> = proj.to_vec2().unwrap();
        rows.iter()
            .map(|r| r.iter().zip(idx).map(|(a, &i)| a * f[i as usize]).sum())
            .collect()
    };
    let all: Vec<u32> = (0..n as u32).collect();
    let exact = coefficients(
        &projector_on(&shape, 8, &all, SampleBy::Area, n).unwrap(),
        &all,
    );
    let m = n / 5;
    // Each draw is a Monte Carlo quadrature (about 1 / sqrt(m) relative noise per
    // coefficient); averaged over seeds it must land on the whole-surface integral.
    let seeds = 100;
    let mut mean = vec![0.0; exact.len()];
    for seed in 0..seeds {
        let idx = sample_vertices_weighted(&shape.mass, m, seed);
        let estimate = coefficients(
            &projector_on(&shape, 8, &idx, SampleBy::Area, m).unwrap(),
            &idx,
        );
        for (acc, e) in mean.iter_mut().zip(&estimate) {
            *acc += e / seeds as f64;
        }
    }
    let norm = exact.iter().map(|c| c * c).sum::<f64>().sqrt();
    let err = exact
        .iter()
        .zip(&mean)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(
        err < 0.03 * norm,
        "area-sample projection off by {err} of {norm} on average"
    );
    let by_area = sample_vertices_weighted(&shape.mass, m, 3);
    // The coarse half (x > 0) holds about half the area but a third of the vertices; area
    // samples put about half of their draws there.
    let coarse = by_area
        .iter()
        .filter(|&&i| prepared.mesh.positions[i as usize][0] > 0.0)
        .count() as f64;
    let coarse_vertices = prepared
        .mesh
        .positions
        .iter()
        .filter(|q| q[0] > 0.0)
        .count() as f64;
    assert!(
        coarse / m as f64 > coarse_vertices / n as f64 + 0.08,
        "{coarse} of {m} area samples on the coarse side, which has {coarse_vertices} of {n} vertices"
    );
}

#[test]
fn uniform_sampling_leaves_the_config_of_older_runs_unchanged() {
    // Resume compares config JSON byte for byte: a run from before `sample_by` must still match.
    let uniform = serde_json::to_string(&pdcmatch::train::PairLossConfig::default()).unwrap();
    assert!(!uniform.contains("sample_by"), "{uniform}");
    let old: pdcmatch::train::PairLossConfig = serde_json::from_str(&uniform).unwrap();
    assert_eq!(old.sample_by, SampleBy::Uniform);
    let area = pdcmatch::train::PairLossConfig {
        sample_by: SampleBy::Area,
        ..Default::default()
    };
    assert!(
        serde_json::to_string(&area)
            .unwrap()
            .contains("\"sample_by\":\"area\"")
    );
}
