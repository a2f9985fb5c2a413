//! The default method end to end on a synthetic, near-isometric pair with known truth.

use pdcmatch::CancelFlag;
use pdcmatch::mesh::{ReadInfo, TriMesh};
use pdcmatch::methods::{MatcherOptions, Method, matcher_for};
use pdcmatch::prepare::{PrepareParams, prepare_mesh};
use pdcmatch::shapes;
use pdcmatch::spectral::geodesic::EdgeGraph;

/// A shape without symmetries: a torus squashed unevenly, with a bump.
fn asymmetric() -> TriMesh {
    let mut t = shapes::torus(64, 24, 1.0, 0.35);
    for p in &mut t.positions {
        p[0] *= 1.0 + 0.25 * p[1].max(0.0);
        p[2] += 0.15 * (-4.0 * ((p[0] - 0.8).powi(2) + p[1].powi(2))).exp();
    }
    t
}

/// Target = the source bent (close to an isometry) with its vertices shuffled (seeded), so the
/// identity is not a trivial answer. Returns (target, target_index_of_source_vertex).
fn deformed_and_shuffled(source: &TriMesh, bend: f64) -> (TriMesh, Vec<u32>) {
    let bent = shapes::rigid(
        &shapes::bend(source, bend),
        [0.3, 1.0, -0.2],
        0.8,
        [2.0, 0.0, 1.0],
    );
    let n = bent.n_vertices();
    let mut order: Vec<usize> = (0..n).collect();
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    for i in (1..n).rev() {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        order.swap(i, (state % (i as u64 + 1)) as usize);
    }
    // order[new] = old
    let mut new_of_old = vec![0u32; n];
    for (new, &old) in order.iter().enumerate() {
        new_of_old[old] = new as u32;
    }
    let positions = order.iter().map(|&old| bent.positions[old]).collect();
    let faces = bent
        .faces
        .iter()
        .map(|f| f.map(|v| new_of_old[v as usize]))
        .collect();
    (TriMesh::new(positions, faces), new_of_old)
}

/// Runs the default method on (source, deformed + shuffled source) and returns
/// (mean geodesic error on the unit-area target, fraction of exact matches), for every 8th vertex.
fn run(bend: f64) -> (f64, f64) {
    let source = asymmetric();
    let (target, truth) = deformed_and_shuffled(&source, bend);
    let mut params = PrepareParams::default();
    params.eigen.k = 120;
    let cancel = CancelFlag::new();
    let src = prepare_mesh(source, &ReadInfo::default(), &params, &cancel).unwrap();
    let tgt = prepare_mesh(target, &ReadInfo::default(), &params, &cancel).unwrap();
    let result = matcher_for(
        Method::Axiomatic,
        &[],
        &MatcherOptions {
            refine: Some(true),
            threads: 1,
            ..Default::default()
        },
    )
    .unwrap()
    .match_shapes(&src, &tgt, &cancel)
    .unwrap();
    assert_eq!(result.target_from_source.len(), src.n_vertices());
    assert!(result.confidence.iter().all(|c| (0.0..=1.0).contains(c)));

    // Geodesic error on the (unit-area) target, for every 8th source vertex.
    let graph = EdgeGraph::new(&tgt.mesh).unwrap();
    let sample: Vec<usize> = (0..src.n_vertices()).step_by(8).collect();
    let rows = graph
        .distances_from_many(
            &sample
                .iter()
                .map(|&i| truth[i] as usize)
                .collect::<Vec<_>>(),
        )
        .unwrap();
    let errors: Vec<f64> = sample
        .iter()
        .zip(&rows)
        .map(|(&i, row)| row[result.target_from_source[i] as usize])
        .collect();
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    let exact = sample
        .iter()
        .filter(|&&i| result.target_from_source[i] == truth[i])
        .count();
    eprintln!(
        "bend {bend}: mean geodesic error {:.4} (x100 {:.2}), {} of {} sampled vertices exact",
        mean,
        mean * 100.0,
        exact,
        sample.len()
    );
    (mean, exact as f64 / sample.len() as f64)
}

#[test]
fn axiomatic_recovers_a_rigidly_moved_shuffled_copy_exactly() {
    let (mean, exact) = run(0.0);
    assert!(exact >= 0.95, "exact fraction {exact}, mean error {mean}");
}

#[test]
fn axiomatic_tracks_a_bent_shuffled_copy_within_an_edge_length() {
    // The bend stretches the torus by up to ~20 % off its mid-surface, so exact matches are not
    // expected; the unit-area mesh has edges of about 0.036.
    let (mean, _) = run(0.6);
    assert!(mean < 0.03, "mean geodesic error {mean}");
}

#[test]
fn oriented_fmap_operators_are_memoized_per_shape_and_parameters() {
    use pdcmatch::axiomatic::fmap_energy::{
        OrientedFmapParams, reduced_operators, shape_operators,
    };
    use std::sync::Arc;
    let mut params = PrepareParams::default();
    params.eigen.k = 40;
    let shape = prepare_mesh(
        asymmetric(),
        &ReadInfo::default(),
        &params,
        &CancelFlag::new(),
    )
    .unwrap();
    let fmap = OrientedFmapParams::default();
    let first = shape_operators(&shape, &fmap).unwrap();
    let again = shape_operators(&shape, &fmap).unwrap();
    assert!(
        Arc::ptr_eq(&first, &again),
        "the second call reuses the first result"
    );
    // The memo holds exactly what a fresh build gives.
    let fresh = reduced_operators(&shape, &fmap).unwrap();
    assert_eq!(first.spectral_descr, fresh.spectral_descr);
    assert_eq!(first.multiplication, fresh.multiplication);
    assert_eq!(first.orientation, fresh.orientation);
    // Other parameters are computed for themselves and do not replace the memo.
    let other = OrientedFmapParams {
        k: 20,
        descriptor_stride: 8,
        ..fmap.clone()
    };
    let built = shape_operators(&shape, &other).unwrap();
    assert_eq!((built.k, built.descriptor_stride), (20, 8));
    assert_eq!(built.multiplication[0].nrows(), 20);
    assert!(Arc::ptr_eq(
        &shape_operators(&shape, &fmap).unwrap(),
        &first
    ));
}
