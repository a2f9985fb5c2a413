//! Robustness of normals, frames, gradient operators and heat geodesics on the mesh zoo, and
//! accuracy of the heat method against analytic distances.

mod common;

use std::collections::VecDeque;
use std::time::Instant;

use pdcmatch::TriMesh;
use pdcmatch::shapes;
use pdcmatch::spectral::SpectralError;
use pdcmatch::spectral::frames::{tangent_frames, vertex_normals};
use pdcmatch::spectral::geodesic_heat::{HeatGeodesic, HeatParams};
use pdcmatch::spectral::gradient::gradient_operators;
use pdcmatch::spectral::laplacian::cotan_laplacian;

fn heat(mesh: &TriMesh) -> HeatGeodesic {
    HeatGeodesic::new(mesh, &HeatParams::default()).unwrap()
}

/// Vertices reachable from `source` through faces (the test's own flood fill).
fn reachable(mesh: &TriMesh, source: usize) -> Vec<bool> {
    let n = mesh.n_vertices();
    let mut adj = vec![Vec::new(); n];
    for f in &mesh.faces {
        for k in 0..3 {
            let (a, b) = (f[k] as usize, f[(k + 1) % 3] as usize);
            adj[a].push(b);
            adj[b].push(a);
        }
    }
    let mut seen = vec![false; n];
    seen[source] = true;
    let mut queue = VecDeque::from([source]);
    while let Some(v) = queue.pop_front() {
        for &w in &adj[v] {
            if !seen[w] {
                seen[w] = true;
                queue.push_back(w);
            }
        }
    }
    seen
}

#[test]
fn zoo_runs_without_nan_or_panic() {
    for (name, mesh) in shapes::zoo() {
        let n = mesh.n_vertices();
        for nrm in vertex_normals(&mesh) {
            let len = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
            assert!((len - 1.0).abs() < 1e-12, "{name}: normal {nrm:?}");
        }
        let frames = tangent_frames(&mesh);
        assert!(
            frames.iter().flatten().flatten().all(|c| c.is_finite()),
            "{name}: frames"
        );
        let lap = cotan_laplacian(&mesh).unwrap();
        let ops = gradient_operators(&mesh, &frames, &lap).unwrap();
        for op in [&ops.grad_x, &ops.grad_y] {
            assert!(
                op.val().iter().all(|v| v.is_finite()),
                "{name}: gradient NaN/inf"
            );
            assert_eq!((op.nrows(), op.ncols()), (n, n));
        }
        let solver = heat(&mesh);
        // A spread of sources, always including the last vertex (isolated in one mesh).
        let sources: Vec<usize> = [0, n / 3, n / 2, n - 1].into();
        let dists = solver.distances_from_many(&sources).unwrap();
        for (&s, d) in sources.iter().zip(&dists) {
            assert_eq!(d.len(), n);
            assert_eq!(d[s], 0.0, "{name}: source {s}");
            let reach = reachable(&mesh, s);
            for v in 0..n {
                assert!(!d[v].is_nan(), "{name}: NaN at {v} from {s}");
                assert!(d[v] >= 0.0);
                // Infinity exactly across components.
                assert_eq!(
                    d[v].is_finite(),
                    reach[v],
                    "{name}: vertex {v} from source {s}"
                );
            }
        }
    }
}

/// Mean relative error against an analytic distance, excluding the source's 1-ring scale
/// (`d_true > min_dist`), and the max error as a fraction of the largest true distance.
fn errors(d: &[f64], truth: &[f64], min_dist: f64) -> (f64, f64) {
    let (mut sum, mut count, mut max_abs) = (0.0, 0usize, 0.0f64);
    let diameter = truth.iter().fold(0.0f64, |a, &b| a.max(b));
    for (a, b) in d.iter().zip(truth) {
        max_abs = max_abs.max((a - b).abs());
        if *b > min_dist {
            sum += (a - b).abs() / b;
            count += 1;
        }
    }
    (sum / count as f64, max_abs / diameter)
}

#[test]
fn heat_matches_great_circle_distance_on_a_sphere() {
    let mesh = shapes::icosphere(5, 1.0);
    let t0 = Instant::now();
    let solver = heat(&mesh);
    let t_pre = t0.elapsed();
    let mut worst_mean = 0.0f64;
    for source in [0, 1234, 7777] {
        let t1 = Instant::now();
        let d = solver.distances_from(source).unwrap();
        let t_src = t1.elapsed();
        let s = mesh.positions[source];
        let truth: Vec<f64> = mesh
            .positions
            .iter()
            .map(|p| {
                (p[0] * s[0] + p[1] * s[1] + p[2] * s[2])
                    .clamp(-1.0, 1.0)
                    .acos()
            })
            .collect();
        let (mean_rel, max_frac) = errors(&d, &truth, 0.05);
        eprintln!(
            "icosphere(5) n={} source {source}: mean rel err {:.2}% (tol 5%), max err {:.2}% of \
             pi; precompute {t_pre:?}, per source {t_src:?}",
            mesh.n_vertices(),
            100.0 * mean_rel,
            100.0 * max_frac
        );
        worst_mean = worst_mean.max(mean_rel);
        assert!(max_frac < 0.05, "max error {max_frac}");
    }
    assert!(worst_mean < 0.05, "mean relative error {worst_mean}");
}

#[test]
fn heat_matches_euclidean_distance_on_a_flat_grid() {
    let (nx, ny) = (41, 41);
    let mesh = shapes::grid(nx, ny, 1.0, 1.0);
    let solver = heat(&mesh);
    // Centre and an off-centre source; the Neumann boundary bends level sets slightly.
    for source in [20 * nx + 20, 12 * nx + 9] {
        let d = solver.distances_from(source).unwrap();
        let s = mesh.positions[source];
        let truth: Vec<f64> = mesh
            .positions
            .iter()
            .map(|p| ((p[0] - s[0]).powi(2) + (p[1] - s[1]).powi(2)).sqrt())
            .collect();
        let (mean_rel, max_frac) = errors(&d, &truth, 0.1);
        eprintln!(
            "grid 41x41 source {source}: mean rel err {:.2}% (tol 5%), max err {:.2}% of max",
            100.0 * mean_rel,
            100.0 * max_frac
        );
        assert!(mean_rel < 0.05 && max_frac < 0.08, "{mean_rel} {max_frac}");
    }
}

/// Largest `|d(a,b) - d(b,a)| / mean` over all pairs of `picks`.
fn asymmetry(mesh: &TriMesh, picks: &[usize]) -> f64 {
    let all = heat(mesh).distances_from_many(picks).unwrap();
    let mut worst = 0.0f64;
    for (i, da) in all.iter().enumerate() {
        for (j, db) in all.iter().enumerate().skip(i + 1) {
            let (ab, ba) = (da[picks[j]], db[picks[i]]);
            worst = worst.max((ab - ba).abs() / (0.5 * (ab + ba)));
        }
    }
    worst
}

#[test]
fn heat_distance_is_nearly_symmetric() {
    // Closed surface (anisotropic structured torus): tolerance 5 %.
    let torus = shapes::torus(60, 24, 1.0, 0.35);
    let closed = asymmetry(&torus, &[0, 200, 555, 901, 1300]);
    // Bent open grid (40 x 25 vertices), interior sources at least 4 rings from the boundary:
    // tolerance 5 %.
    let (nx, ny) = (40, 25);
    let bent = shapes::bend(&shapes::grid(nx, ny, 2.0, 1.2), 1.2);
    let at = |i: usize, j: usize| j * nx + i;
    let interior = asymmetry(
        &bent,
        &[at(5, 5), at(20, 4), at(34, 12), at(10, 19), at(30, 20)],
    );
    // Sources on the boundary and in a corner: the Neumann-only heat method is known to be
    // less accurate there (no Neumann/Dirichlet averaging); tolerance 10 %.
    let boundary = asymmetry(
        &bent,
        &[at(3, 0), at(0, 16), at(39, 24), at(37, 12), at(21, 2)],
    );
    eprintln!(
        "symmetry max rel: torus {:.2}% (tol 5%), bent grid interior {:.2}% (tol 5%), \
         boundary/corner {:.2}% (tol 10%)",
        100.0 * closed,
        100.0 * interior,
        100.0 * boundary
    );
    assert!(closed < 0.05, "closed asymmetry {closed}");
    assert!(interior < 0.05, "interior asymmetry {interior}");
    assert!(boundary < 0.10, "boundary asymmetry {boundary}");
}

#[test]
fn heat_distance_is_scale_covariant_and_errors_are_typed() {
    let mesh = shapes::icosphere(3, 1.0);
    let d1 = heat(&mesh).distances_from(5).unwrap();
    for s in [1e-8, 1e8] {
        let ds = heat(&shapes::scaled(&mesh, s)).distances_from(5).unwrap();
        let err = d1
            .iter()
            .zip(&ds)
            .map(|(a, b)| (a - b / s).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-9, "scale {s}: {err:e}");
    }
    let solver = heat(&mesh);
    assert!(matches!(
        solver.distances_from(mesh.n_vertices()),
        Err(SpectralError::InvalidInput(_))
    ));
    assert!(solver.distances_from_many(&[0, usize::MAX]).is_err());
    for t_factor in [0.0, -1.0, f64::NAN] {
        assert!(HeatGeodesic::new(&mesh, &HeatParams { t_factor }).is_err());
    }
    let mut bad = mesh.clone();
    bad.faces.push([0, 1, 1_000_000]);
    assert!(HeatGeodesic::new(&bad, &HeatParams::default()).is_err());
}

#[test]
fn heat_timing_on_the_fixture_mesh() {
    let Some(shared) = common::shared_dir("operators_zoo::heat_timing") else {
        return;
    };
    let mesh = common::fixture_mesh(&shared, "tr_reg_080");
    let t0 = Instant::now();
    let solver = heat(&mesh);
    let t_pre = t0.elapsed();
    let sources: Vec<usize> = (0..64).map(|k| k * 73).collect();
    let t1 = Instant::now();
    let all = solver.distances_from_many(&sources).unwrap();
    let t_many = t1.elapsed();
    for d in &all {
        assert!(d.iter().all(|v| v.is_finite() && *v >= 0.0));
        // Unit-area human: no surface distance comes close to 10 mesh units.
        assert!(d.iter().fold(0.0f64, |a, &b| a.max(b)) < 10.0);
    }
    eprintln!(
        "tr_reg_080 (n={}): heat precompute {t_pre:?}, {} sources in {t_many:?} ({:?}/source)",
        mesh.n_vertices(),
        sources.len(),
        t_many / sources.len() as u32
    );
}
