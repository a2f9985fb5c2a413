//! Exact nearest neighbours by blocked GEMM against a naive search, and the graph-local search.

use faer::{Mat, MatRef, Par};
use pdcmatch::knn::{
    GraphSearchParams, KnnError, VertexGraph, max_inner_product, nearest_neighbors,
    nearest_neighbors_on_graph, nearest_neighbors_spatial, nearest_neighbors_with_distance,
};

/// SplitMix64: a seeded, dependency-free generator for test data.
struct Rng(u64);
impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

fn random(rng: &mut Rng, n: usize, d: usize) -> Mat<f64> {
    Mat::from_fn(n, d, |_, _| rng.uniform())
}

fn sq_dist(a: MatRef<f64>, i: usize, b: MatRef<f64>, j: usize) -> f64 {
    (0..a.ncols())
        .map(|c| (a[(i, c)] - b[(j, c)]).powi(2))
        .sum()
}

/// O(n_q n_p d) reference: smallest exact squared distance, first index on ties.
fn naive(q: MatRef<f64>, p: MatRef<f64>) -> Vec<u32> {
    (0..q.nrows())
        .map(|i| {
            let mut best = (f64::INFINITY, 0);
            for j in 0..p.nrows() {
                let d = sq_dist(q, i, p, j);
                if d < best.0 {
                    best = (d, j);
                }
            }
            best.1 as u32
        })
        .collect()
}

#[test]
fn matches_naive_search_on_random_data() {
    let mut rng = Rng(42);
    // Sizes chosen so several query blocks (incl. a ragged last one) are exercised.
    for (d, n_q, n_p) in [
        (3, 2500, 1800),
        (16, 1500, 1300),
        (128, 1100, 900),
        (256, 700, 1200),
    ] {
        let q = random(&mut rng, n_q, d);
        let p = random(&mut rng, n_p, d);
        let want = naive(q.as_ref(), p.as_ref());
        for par in [Par::Seq, Par::rayon(2)] {
            let got = nearest_neighbors(q.as_ref(), p.as_ref(), par).unwrap();
            let wrong = got.iter().zip(&want).filter(|(a, b)| a != b).count();
            // Random continuous data has no near-ties at the 1e-12 level: demand exact equality.
            assert_eq!(wrong, 0, "d = {d}, par = {par:?}: {wrong} of {n_q} differ");
        }
        let (idx, dist) =
            nearest_neighbors_with_distance(q.as_ref(), p.as_ref(), Par::Seq).unwrap();
        assert_eq!(idx, want);
        for (i, (&j, &dd)) in idx.iter().zip(&dist).enumerate() {
            let exact = sq_dist(q.as_ref(), i, p.as_ref(), j as usize);
            assert!(
                (dd - exact).abs() <= 1e-15 * exact.max(1.0),
                "distance {dd} vs {exact}"
            );
        }
    }
}

#[test]
fn ties_and_duplicates_go_to_the_lowest_index() {
    // Small-integer coordinates make every score exact, so ties are exact ties.
    let mut rng = Rng(7);
    let d = 5;
    let base = Mat::from_fn(300, d, |_, _| (rng.below(5) as f64) - 2.0);
    // Points: base rows, then duplicates of random base rows (all exact duplicates).
    let dup: Vec<usize> = (0..200).map(|_| rng.below(300)).collect();
    let points = Mat::from_fn(500, d, |i, j| {
        if i < 300 {
            base[(i, j)]
        } else {
            base[(dup[i - 300], j)]
        }
    });
    // Queries: every point itself (distance 0, possibly duplicated) and lattice midpoints, which
    // are equidistant from many lattice points.
    let n_q = 500 + 400;
    let queries = Mat::from_fn(n_q, d, |i, j| {
        if i < 500 {
            points[(i, j)]
        } else {
            (rng.below(9) as f64) * 0.5 - 2.0
        }
    });
    let want = naive(queries.as_ref(), points.as_ref());
    for par in [Par::Seq, Par::rayon(2)] {
        let got = nearest_neighbors(queries.as_ref(), points.as_ref(), par).unwrap();
        assert_eq!(got, want, "par = {par:?}");
    }
    // A duplicated query must resolve to the first copy of its point.
    let got = nearest_neighbors(queries.as_ref(), points.as_ref(), Par::Seq).unwrap();
    for (i, &g) in got.iter().enumerate().take(500).skip(300) {
        let first = (0..500)
            .find(|&j| sq_dist(points.as_ref(), j, points.as_ref(), i) == 0.0)
            .unwrap();
        assert_eq!(g as usize, first);
    }
    let n_ties = (500..n_q)
        .filter(|&i| {
            let best = sq_dist(queries.as_ref(), i, points.as_ref(), want[i] as usize);
            (0..500)
                .filter(|&j| sq_dist(queries.as_ref(), i, points.as_ref(), j) == best)
                .count()
                > 1
        })
        .count();
    eprintln!("{n_ties} of 400 midpoint queries have exact ties");
    assert!(n_ties > 100, "the tie case must actually contain ties");
}

#[test]
fn max_inner_product_matches_naive_argmax() {
    let mut rng = Rng(3);
    let q = random(&mut rng, 700, 64);
    let p = random(&mut rng, 900, 64);
    let got = max_inner_product(q.as_ref(), p.as_ref(), Par::rayon(2)).unwrap();
    for (i, &g) in got.iter().enumerate() {
        let mut best = (f64::NEG_INFINITY, 0);
        for j in 0..p.nrows() {
            let s: f64 = (0..64).map(|c| q[(i, c)] * p[(j, c)]).sum();
            if s > best.0 {
                best = (s, j);
            }
        }
        assert_eq!(g as usize, best.1, "query {i}");
    }
}

#[test]
fn rejects_bad_shapes_and_handles_empty_inputs() {
    let q = Mat::<f64>::zeros(4, 3);
    let p = Mat::<f64>::zeros(5, 2);
    assert_eq!(
        nearest_neighbors(q.as_ref(), p.as_ref(), Par::Seq),
        Err(KnnError::DimensionMismatch {
            queries: 3,
            points: 2
        })
    );
    let empty = Mat::<f64>::zeros(0, 3);
    assert_eq!(
        nearest_neighbors(q.as_ref(), empty.as_ref(), Par::Seq),
        Err(KnnError::NoPoints { n_queries: 4 })
    );
    assert_eq!(
        nearest_neighbors(empty.as_ref(), q.as_ref(), Par::Seq),
        Ok(vec![])
    );
}

#[test]
fn exact_below_f32_resolution() {
    // Points and queries on a large common offset with differences far below f32 resolution
    // (offset 1e3, f32 spacing there ~6e-5, differences ~1e-7): an f32 search alone cannot
    // tell them apart; the answer must still be the exact f64 nearest point.
    let mut rng = Rng(11);
    let d = 24;
    let offset = Mat::from_fn(1, d, |_, _| 1e3 * (1.0 + rng.uniform()));
    let jitter =
        |rng: &mut Rng, n: usize| Mat::from_fn(n, d, |_, j| offset[(0, j)] + 1e-7 * rng.uniform());
    let p = jitter(&mut rng, 300);
    let q = jitter(&mut rng, 200);
    let want = naive(q.as_ref(), p.as_ref());
    for par in [Par::Seq, Par::rayon(2)] {
        assert_eq!(
            nearest_neighbors(q.as_ref(), p.as_ref(), par).unwrap(),
            want
        );
    }
    // Inner products: the same scale problem on the winning margin.
    let got = max_inner_product(q.as_ref(), p.as_ref(), Par::Seq).unwrap();
    for (i, &g) in got.iter().enumerate() {
        let dot = |j: usize| (0..d).map(|c| q[(i, c)] * p[(j, c)]).sum::<f64>();
        let best = (0..p.nrows()).map(dot).fold(f64::NEG_INFINITY, f64::max);
        assert_eq!(dot(g as usize), best, "query {i}");
    }
}

#[test]
fn non_finite_and_huge_inputs_take_the_f64_path() {
    // Entries beyond the f32 screen's range: results must still equal the naive search.
    let mut rng = Rng(5);
    let p = Mat::from_fn(400, 8, |_, _| 1e18 * rng.uniform());
    let q = Mat::from_fn(300, 8, |_, _| 1e18 * rng.uniform());
    let want = naive(q.as_ref(), p.as_ref());
    assert_eq!(
        nearest_neighbors(q.as_ref(), p.as_ref(), Par::Seq).unwrap(),
        want
    );
    let mut with_nan = p.clone();
    with_nan[(3, 2)] = f64::NAN;
    let got = nearest_neighbors(q.as_ref(), with_nan.as_ref(), Par::Seq).unwrap();
    assert!(got.iter().all(|&i| i != 3), "a NaN point never wins");
}

/// A joint space as the refinement builds it: a sharp spatial block (3 columns) followed by a
/// `d`-column block of comparable scale, with queries near (noisy copies of) their points.
fn joint(rng: &mut Rng, n: usize, d: usize, noise: f64) -> (Mat<f64>, Mat<f64>) {
    let points = random(rng, n, 3 + d);
    let queries = Mat::from_fn(n, 3 + d, |i, c| points[(i, c)] + noise * rng.uniform());
    (queries, points)
}

#[test]
fn spatial_pruned_search_is_exact() {
    let mut rng = Rng(7);
    for (n, d, noise) in [
        (1500, 60, 0.05),
        (1200, 8, 0.5),
        (900, 0, 0.1),
        (800, 30, 2.0),
    ] {
        let (q, p) = joint(&mut rng, n, d, noise);
        let want = naive(q.as_ref(), p.as_ref());
        // No seed, good seeds (the identity), bad seeds (random), out-of-range seeds.
        let good: Vec<u32> = (0..n as u32).collect();
        let bad: Vec<u32> = (0..n).map(|_| rng.below(n) as u32).collect();
        let out_of_range = vec![u32::MAX; n];
        for seeds in [None, Some(&good), Some(&bad), Some(&out_of_range)] {
            let got =
                nearest_neighbors_spatial(q.as_ref(), p.as_ref(), seeds.map(|s| &s[..]), Par::Seq)
                    .unwrap();
            assert_eq!(got, want, "n {n}, d {d}, noise {noise}");
        }
        let par =
            nearest_neighbors_spatial(q.as_ref(), p.as_ref(), Some(&bad), Par::rayon(2)).unwrap();
        assert_eq!(par, want);
        // Same indices as the GEMM search, which the refinement used before.
        assert_eq!(
            nearest_neighbors(q.as_ref(), p.as_ref(), Par::Seq).unwrap(),
            want
        );
    }
}

#[test]
fn spatial_pruned_search_ties_and_errors() {
    // Duplicated points: the lowest index wins whatever the seed says.
    let mut rng = Rng(11);
    let base = random(&mut rng, 300, 6);
    let p = Mat::from_fn(600, 6, |i, c| base[(i % 300, c)]);
    let q = Mat::from_fn(300, 6, |i, c| base[(i, c)]);
    let seeds: Vec<u32> = (300..600).collect();
    let got = nearest_neighbors_spatial(q.as_ref(), p.as_ref(), Some(&seeds), Par::Seq).unwrap();
    assert_eq!(got, (0..300).collect::<Vec<u32>>());
    // Fewer than three coordinates, mismatched dimensions or seed count: typed errors.
    let flat = Mat::<f64>::zeros(4, 2);
    assert!(nearest_neighbors_spatial(flat.as_ref(), flat.as_ref(), None, Par::Seq).is_err());
    assert!(matches!(
        nearest_neighbors_spatial(q.as_ref(), base.as_ref().subcols(0, 5), None, Par::Seq),
        Err(KnnError::DimensionMismatch { .. })
    ));
    assert!(
        nearest_neighbors_spatial(q.as_ref(), p.as_ref(), Some(&seeds[..5]), Par::Seq).is_err()
    );
    // NaN seeds' distances and NaN points never win.
    let mut with_nan = p.clone();
    for c in 0..6 {
        with_nan[(0, c)] = f64::NAN;
    }
    let got =
        nearest_neighbors_spatial(q.as_ref(), with_nan.as_ref(), Some(&vec![0; 300]), Par::Seq)
            .unwrap();
    assert_eq!(got[0], 300);
    assert_eq!(&got[1..], &(1..300).collect::<Vec<u32>>()[..]);
}

/// The vertex positions of `mesh` as `[n, 3]`.
fn positions(mesh: &pdcmatch::mesh::TriMesh) -> Mat<f64> {
    Mat::from_fn(mesh.n_vertices(), 3, |r, c| mesh.positions[r][c])
}

#[test]
fn graph_walk_reaches_the_nearest_vertex_of_a_planar_delaunay_grid() {
    // On a Delaunay triangulation a greedy walk toward any point ends at its nearest vertex,
    // so from the worst start (a corner) with no rings the walk alone must find the exact
    // nearest grid vertex of every query.
    let mesh = pdcmatch::shapes::grid(25, 20, 1.0, 0.8);
    let laplacian = pdcmatch::spectral::laplacian::cotan_laplacian(&mesh).unwrap();
    let graph = VertexGraph::new(laplacian.symbolic());
    let points = positions(&mesh);
    let mut rng = Rng(41);
    let queries = Mat::from_fn(300, 3, |_, c| match c {
        0 => 0.5 + 0.55 * rng.uniform(),
        1 => 0.4 + 0.45 * rng.uniform(),
        _ => 0.05 * rng.uniform(),
    });
    let walk = GraphSearchParams {
        rings: 0,
        max_moves: 1000,
    };
    let start = vec![0u32; queries.nrows()];
    for par in [Par::Seq, Par::rayon(2)] {
        let got = nearest_neighbors_on_graph(
            queries.as_ref(),
            points.as_ref(),
            graph,
            &start,
            &walk,
            par,
        )
        .unwrap();
        let want = naive(queries.as_ref(), points.as_ref());
        for (q, (&g, &w)) in got.iter().zip(&want).enumerate() {
            let (dg, dw) = (
                sq_dist(queries.as_ref(), q, points.as_ref(), g as usize),
                sq_dist(queries.as_ref(), q, points.as_ref(), w as usize),
            );
            assert!(
                dg == dw,
                "query {q}: walk ended at {g} ({dg}), nearest is {w} ({dw})"
            );
        }
    }
    // A walk capped at a few moves from the corner stops short for far queries.
    let short = GraphSearchParams {
        rings: 0,
        max_moves: 3,
    };
    let got = nearest_neighbors_on_graph(
        queries.as_ref(),
        points.as_ref(),
        graph,
        &start,
        &short,
        Par::Seq,
    )
    .unwrap();
    assert!(got != naive(queries.as_ref(), points.as_ref()));
}

#[test]
fn graph_search_polishes_sampled_matches_and_never_moves_away() {
    // Sphere vertices as points, a jittered copy as queries; the start is the nearest of 1 in
    // 8 vertices. Rings + walk recover the exact nearest vertex of almost every query, and no
    // answer is ever farther than its start.
    let mesh = pdcmatch::shapes::icosphere(3, 1.0);
    let laplacian = pdcmatch::spectral::laplacian::cotan_laplacian(&mesh).unwrap();
    let graph = VertexGraph::new(laplacian.symbolic());
    let points = positions(&mesh);
    let n = points.nrows();
    let mut rng = Rng(7);
    let queries = Mat::from_fn(n, 3, |r, c| points[(r, c)] + 0.03 * rng.uniform());
    let samples: Vec<usize> = (0..n).step_by(8).collect();
    let sampled = Mat::from_fn(samples.len(), 3, |r, c| points[(samples[r], c)]);
    let start: Vec<u32> = nearest_neighbors(queries.as_ref(), sampled.as_ref(), Par::Seq)
        .unwrap()
        .into_iter()
        .map(|i| samples[i as usize] as u32)
        .collect();
    let exact = naive(queries.as_ref(), points.as_ref());
    let exact_at_start = start.iter().zip(&exact).filter(|(s, e)| s == e).count();
    let got = nearest_neighbors_on_graph(
        queries.as_ref(),
        points.as_ref(),
        graph,
        &start,
        &GraphSearchParams::default(),
        Par::Seq,
    )
    .unwrap();
    let exact_after = got.iter().zip(&exact).filter(|(g, e)| g == e).count();
    assert!(
        exact_at_start < n / 4,
        "{exact_at_start} of {n} exact before"
    );
    assert!(
        exact_after * 100 >= 99 * n,
        "{exact_after} of {n} exact after"
    );
    for q in 0..n {
        let d_got = sq_dist(queries.as_ref(), q, points.as_ref(), got[q] as usize);
        let d_start = sq_dist(queries.as_ref(), q, points.as_ref(), start[q] as usize);
        assert!(
            d_got <= d_start,
            "query {q} moved away: {d_got} > {d_start}"
        );
    }
}

#[test]
fn graph_search_rejects_mismatched_inputs() {
    let mesh = pdcmatch::shapes::grid(4, 4, 1.0, 1.0);
    let laplacian = pdcmatch::spectral::laplacian::cotan_laplacian(&mesh).unwrap();
    let graph = VertexGraph::new(laplacian.symbolic());
    let points = positions(&mesh);
    let q = Mat::<f64>::zeros(2, 3);
    let params = GraphSearchParams::default();
    let run = |p: MatRef<f64>, start: &[u32]| {
        nearest_neighbors_on_graph(q.as_ref(), p, graph, start, &params, Par::Seq)
    };
    assert_eq!(
        run(points.subrows(0, 15), &[0, 0]),
        Err(KnnError::GraphMismatch {
            graph: 16,
            points: 15
        })
    );
    assert_eq!(
        run(points.as_ref(), &[0]),
        Err(KnnError::StartCount {
            starts: 1,
            queries: 2
        })
    );
    assert_eq!(
        run(points.as_ref(), &[0, 16]),
        Err(KnnError::StartOutOfRange {
            position: 1,
            value: 16,
            n: 16
        })
    );
    assert_eq!(run(points.as_ref(), &[5, 0]).unwrap().len(), 2);
}
