//! Dijkstra on the mesh edge graph: reference evaluation parity, analytic cases, zoo, timing.

mod common;

use std::collections::BTreeSet;
use std::path::Path;
use std::time::Instant;

use common::{fixture_mesh, pair_file, read_tensor, shared_dir};
use pdcmatch::CancelFlag;
use pdcmatch::shapes;
use pdcmatch::spectral::SpectralError;
use pdcmatch::spectral::geodesic::EdgeGraph;

fn read_vts(path: &Path) -> Vec<usize> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("read {}: {e}", path.display()))
        .split_whitespace()
        .map(|s| s.parse::<usize>().unwrap() - 1)
        .collect()
}

#[test]
fn geodesic_errors_match_reference_evaluation() {
    let Some(shared) = shared_dir("geodesic_errors_match_reference_evaluation") else {
        return;
    };
    let corres = shared.join("data/FAUST_r/corres");
    if !corres.is_dir() {
        common::skip(
            "geodesic_errors_match_reference_evaluation",
            &format!("{} missing", corres.display()),
        );
        return;
    }
    let corr_x = read_vts(&corres.join("tr_reg_080.vts"));
    let corr_y = read_vts(&corres.join("tr_reg_081.vts"));
    let f = pair_file(&shared, "test_p2p");
    let p2p: Vec<usize> = read_tensor(&f, "p2p_yx")
        .i64
        .iter()
        .map(|&v| v as usize)
        .collect();
    let geo_err = read_tensor(&f, "geo_err").f64;
    let geo_err_mean = read_tensor(&f, "geo_err_mean").f64[0];
    assert_eq!(corr_x.len(), geo_err.len());
    assert_eq!(corr_y.len(), geo_err.len());

    let mesh = fixture_mesh(&shared, "tr_reg_080");
    let graph = EdgeGraph::new(&mesh).unwrap();
    let sources: Vec<usize> = corr_x
        .iter()
        .copied()
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let t0 = Instant::now();
    let rows = graph.distances_from_many(&sources).unwrap();
    let dt = t0.elapsed();
    let row_of = |x: usize| &rows[sources.binary_search(&x).unwrap()];

    let mut max_abs = 0.0f64;
    let mut sum = 0.0f64;
    for l in 0..geo_err.len() {
        // The reference stores dist_X as float32, then indexes it.
        let e = row_of(corr_x[l])[p2p[corr_y[l]]] as f32 as f64;
        max_abs = max_abs.max((e - geo_err[l]).abs());
        sum += e;
    }
    let mean = sum / geo_err.len() as f64;
    eprintln!(
        "geo_err: {} landmarks, {} sources in {:.0} ms; max abs diff {max_abs:.3e} (tol 2e-6), \
         mean {mean:.7} vs reference {geo_err_mean:.7} (diff {:.2e}, tol 1e-6)",
        geo_err.len(),
        sources.len(),
        dt.as_secs_f64() * 1e3,
        (mean - geo_err_mean).abs()
    );
    assert!(
        max_abs <= 2e-6,
        "max abs geodesic error difference {max_abs:e}"
    );
    assert!((mean - geo_err_mean).abs() <= 1e-6);
    assert!((mean - 0.0109152).abs() <= 1e-6);
}

#[test]
fn grid_with_alternating_diagonals_has_octile_distances() {
    // shapes::grid puts diagonals in every cell, alternating direction. Every diagonal joins
    // two vertices with i + j even, and each such vertex has all four diagonal neighbours, so
    // from an even source the graph is as good as the 8-connected grid, whose distance with
    // unit spacing is sqrt(2) * min(dx, dy) + |dx - dy|.
    let (nx, ny) = (13, 9);
    let mesh = shapes::grid(nx, ny, (nx - 1) as f64, (ny - 1) as f64);
    let g = EdgeGraph::new(&mesh).unwrap();
    assert_eq!(
        g.n_edges(),
        (nx - 1) * ny + nx * (ny - 1) + (nx - 1) * (ny - 1)
    );
    for (si, sj) in [(0usize, 0usize), (4, 2), (6, 4), (11, 7)] {
        let d = g.distances_from(sj * nx + si).unwrap();
        for j in 0..ny {
            for i in 0..nx {
                let (dx, dy) = (i.abs_diff(si) as f64, j.abs_diff(sj) as f64);
                let expect = 2f64.sqrt() * dx.min(dy) + (dx - dy).abs();
                let got = d[j * nx + i];
                assert!(
                    (got - expect).abs() <= 1e-12,
                    "source ({si},{sj}) -> ({i},{j}): {got} vs {expect}"
                );
            }
        }
    }
    // From an odd source the first and last steps cannot be diagonal: (1,0) -> (2,1) costs 2.
    let d = g.distances_from(1).unwrap();
    assert_eq!(d[nx + 2], 2.0);
}

#[test]
fn hand_built_graph() {
    // 0 -1- 1 -1- 2, plus a long direct edge 0-2 (3.0) given twice (shorter copy 2.5 wins),
    // vertex 3 isolated, and a self-loop that must be ignored.
    let g = EdgeGraph::from_edges(
        4,
        &[
            (0, 1, 1.0),
            (1, 2, 1.0),
            (2, 0, 3.0),
            (0, 2, 2.5),
            (1, 1, 0.0),
        ],
    )
    .unwrap();
    assert_eq!(g.n_edges(), 3);
    assert_eq!(
        g.distances_from(0).unwrap(),
        vec![0.0, 1.0, 2.0, f64::INFINITY]
    );
    assert_eq!(
        g.distances_from(3).unwrap(),
        vec![f64::INFINITY, f64::INFINITY, f64::INFINITY, 0.0]
    );
    let g2 = EdgeGraph::from_edges(3, &[(0, 2, 2.5), (0, 1, 9.0)]).unwrap();
    assert_eq!(g2.distances_from(1).unwrap(), vec![9.0, 0.0, 11.5]);
    assert!(matches!(
        g.distances_from(4),
        Err(SpectralError::InvalidInput(_))
    ));
    assert!(g.distances_from_many(&[0, 9]).is_err());
    assert!(EdgeGraph::from_edges(2, &[(0, 2, 1.0)]).is_err());
    assert!(EdgeGraph::from_edges(2, &[(0, 1, -1.0)]).is_err());
    assert!(EdgeGraph::from_edges(2, &[(0, 1, f64::NAN)]).is_err());
    let mut bad = shapes::grid(3, 3, 1.0, 1.0);
    bad.faces.push([0, 1, 99]);
    assert!(EdgeGraph::new(&bad).is_err());
    let mut nan = shapes::grid(3, 3, 1.0, 1.0);
    nan.positions[4][2] = f64::NAN;
    assert!(EdgeGraph::new(&nan).is_err());
}

#[test]
fn torus_metric_properties_and_all_pairs() {
    let mesh = shapes::torus(20, 10, 1.0, 0.35);
    let g = EdgeGraph::new(&mesh).unwrap();
    let n = g.n_vertices();
    let all = g.all_pairs_row_major_f32(&CancelFlag::new()).unwrap();
    let rows = g.distances_from_many(&(0..n).collect::<Vec<_>>()).unwrap();
    let mut asym = 0.0f64;
    for a in 0..n {
        assert_eq!(rows[a], g.distances_from(a).unwrap());
        for b in 0..n {
            let (dab, dba) = (rows[a][b], rows[b][a]);
            assert!(dab.is_finite());
            assert_eq!(all[a * n + b], dab as f32, "all_pairs row {a} col {b}");
            asym = asym.max((dab - dba).abs() / dab.max(f64::MIN_POSITIVE));
        }
        assert_eq!(rows[a][a], 0.0);
    }
    // Path sums run in opposite orders for (a, b) and (b, a), so symmetry holds to rounding.
    eprintln!("torus: max relative asymmetry |d(a,b) - d(b,a)| / d = {asym:.2e} (tol 1e-14)");
    assert!(asym <= 1e-14);
    // Relaxation optimality holds exactly in floating point: d(s, v) <= fl(d(s, u) + w(u, v)).
    for row in rows.iter().step_by(7) {
        for u in 0..n {
            for (v, w) in g.neighbors(u) {
                assert!(row[v] <= row[u] + w);
            }
        }
    }
    // Triangle inequality over all triples of a subset, to rounding.
    let pick: Vec<usize> = (0..n).step_by(9).collect();
    for &a in &pick {
        for &b in &pick {
            for &c in &pick {
                assert!(rows[a][c] <= (rows[a][b] + rows[b][c]) * (1.0 + 1e-14));
            }
        }
    }
}

#[test]
fn all_pairs_honours_cancel() {
    let g = EdgeGraph::new(&shapes::torus(10, 6, 1.0, 0.3)).unwrap();
    let c = CancelFlag::new();
    c.cancel();
    assert_eq!(g.all_pairs_row_major_f32(&c), Err(SpectralError::Cancelled));
    let empty = EdgeGraph::from_edges(0, &[]).unwrap();
    assert!(
        empty
            .all_pairs_row_major_f32(&CancelFlag::new())
            .unwrap()
            .is_empty()
    );
}

#[test]
fn zoo_meshes_run_without_nan() {
    for (name, mesh) in shapes::zoo() {
        let g = EdgeGraph::new(&mesh).unwrap_or_else(|e| panic!("{name}: {e}"));
        let n = g.n_vertices();
        let rows = g.distances_from_many(&[0, n / 2, n - 1]).unwrap();
        for (r, &s) in rows.iter().zip(&[0, n / 2, n - 1]) {
            assert!(
                r.iter().all(|d| !d.is_nan() && *d >= 0.0),
                "{name}: NaN or negative"
            );
            assert_eq!(r[s], 0.0, "{name}");
        }
        match name {
            "two_components" => {
                // Vertex 0 is on the sphere (first 162 vertices), n - 1 on the torus.
                let sphere = shapes::icosphere(2, 1.0).n_vertices();
                assert!(rows[0][..sphere].iter().all(|d| d.is_finite()));
                assert!(rows[0][sphere..].iter().all(|d| d.is_infinite()));
                assert!(rows[2][..sphere].iter().all(|d| d.is_infinite()));
                assert!(rows[2][sphere..].iter().all(|d| d.is_finite()));
            }
            "isolated_vertex" => {
                assert!(rows[0][n - 1].is_infinite());
                assert!(
                    rows[2]
                        .iter()
                        .enumerate()
                        .all(|(i, d)| (i == n - 1) == d.is_finite())
                );
            }
            _ => assert!(
                rows[0].iter().all(|d| d.is_finite()),
                "{name}: unexpected infinity"
            ),
        }
    }
}

#[test]
fn timing_on_fixture_mesh() {
    let Some(shared) = shared_dir("timing_on_fixture_mesh") else {
        return;
    };
    let mesh = fixture_mesh(&shared, "tr_reg_080");
    let t0 = Instant::now();
    let g = EdgeGraph::new(&mesh).unwrap();
    let build = t0.elapsed();
    let t1 = Instant::now();
    let reps = 50;
    for s in 0..reps {
        std::hint::black_box(g.distances_from(s * 97 % g.n_vertices()).unwrap());
    }
    let single = t1.elapsed() / reps as u32;
    let t2 = Instant::now();
    let all = g.all_pairs_row_major_f32(&CancelFlag::new()).unwrap();
    let ap = t2.elapsed();
    eprintln!(
        "Dijkstra on tr_reg_080 ({} v, {} edges): graph {:.2} ms, single source {:.3} ms, \
         all pairs {:.2} s ({} rayon threads, {} MB)",
        g.n_vertices(),
        g.n_edges(),
        build.as_secs_f64() * 1e3,
        single.as_secs_f64() * 1e3,
        ap.as_secs_f64(),
        rayon::current_num_threads(),
        all.len() * 4 / 1_000_000
    );
}
