//! Geodesic error against the reference fixture (X = tr_reg_080, Y = tr_reg_081), self-pairs and
//! ground-truth maps on FAUST_r.
mod common;

use std::path::Path;
use std::time::Instant;

use pdcmatch::TriMesh;
use pdcmatch::eval::geodesic_error::RowsOrigin;
use pdcmatch::eval::{BenchmarkSet, DistanceCache, auc, pair_errors, pck, pck_thresholds};
use pdcmatch::mesh::{ReadLimits, normalize, read_mesh_file};

fn normalized(shared: &Path, name: &str) -> TriMesh {
    let path = shared.join(format!("data/FAUST_r/off/{name}.off"));
    let (mesh, _) = read_mesh_file(&path, &ReadLimits::default()).expect("read mesh");
    normalize(&mesh).0
}

fn landmarks(set: &BenchmarkSet, name: &str, n: usize) -> Vec<u32> {
    set.shape(name)
        .expect("shape")
        .correspondence
        .landmarks(n, name)
        .expect("landmarks")
}

#[test]
fn fixture_geodesic_error_and_cache() {
    let Some(shared) = common::shared_dir("fixture_geodesic_error_and_cache") else {
        return;
    };
    let set = BenchmarkSet::open(&shared.join("data/FAUST_r"), None).expect("open FAUST_r");
    // Benchmark pair (X, Y) = (080, 081): source = Y = 081, target = X = 080.
    let target = normalized(&shared, "tr_reg_080");
    let n_source = 5001;
    let corr_target = landmarks(&set, "tr_reg_080", target.n_vertices());
    let corr_source = landmarks(&set, "tr_reg_081", n_source);
    let fx = common::pair_file(&shared, "test_p2p");
    let p2p = common::read_tensor(&fx, "p2p_yx");
    assert_eq!(p2p.shape, vec![n_source]);
    let target_from_source: Vec<u32> = p2p.i64.iter().map(|&v| v as u32).collect();
    let want = common::read_tensor(&fx, "geo_err").f64;
    let want_mean = common::read_tensor(&fx, "geo_err_mean").f64[0];

    let dir = std::env::temp_dir().join(format!("pdcmatch-eval-ref-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cache = DistanceCache::new(Some(dir.clone()));
    let t = Instant::now();
    let rows = cache
        .rows("tr_reg_080", &target, &corr_target)
        .expect("rows");
    let t_compute = t.elapsed().as_secs_f64();
    assert_eq!(rows.origin, RowsOrigin::Computed);
    let t = Instant::now();
    let cached = cache
        .rows("tr_reg_080", &target, &corr_target)
        .expect("cached rows");
    let t_read = t.elapsed().as_secs_f64();
    assert_eq!(cached.origin, RowsOrigin::Disk);
    eprintln!(
        "tr_reg_080: {} rows x {}: Dijkstra + write {t_compute:.2} s, cache read {t_read:.3} s",
        rows.sources().len(),
        rows.n_vertices()
    );

    let err = pair_errors(&rows, &corr_target, &corr_source, &target_from_source).expect("errors");
    let err_cached =
        pair_errors(&cached, &corr_target, &corr_source, &target_from_source).expect("errors");
    assert_eq!(err, err_cached, "cache hit must give bit-identical errors");
    assert_eq!(err.len(), want.len());
    let max_diff = err
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    let mean = err.iter().sum::<f64>() / err.len() as f64;
    eprintln!(
        "per-landmark max |err - geo_err| = {max_diff:e}; mean {mean:.9} vs fixture {want_mean:.9} \
         (diff {:e}); x100 = {:.6}",
        mean - want_mean,
        100.0 * mean
    );
    assert!(max_diff <= 1e-5, "per-landmark errors differ by {max_diff}");
    assert!((mean - want_mean).abs() <= 1e-5);
    assert!((mean - 0.0109152).abs() <= 1e-5);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn faust_self_pairs_and_ground_truth_maps() {
    let Some(shared) = common::shared_dir("faust_self_pairs_and_ground_truth_maps") else {
        return;
    };
    let set = BenchmarkSet::open(&shared.join("data/FAUST_r"), None).expect("open FAUST_r");
    let cache = DistanceCache::new(None);
    let x = normalized(&shared, "tr_reg_080");
    let nx = x.n_vertices();
    let corr_x = landmarks(&set, "tr_reg_080", nx);
    let rows = cache.rows("tr_reg_080", &x, &corr_x).expect("rows");

    // Self-pair (080, 080) with the identity map: exactly 0 error, PCK 1 everywhere, AUC 1.
    let identity: Vec<u32> = (0..nx as u32).collect();
    let err = pair_errors(&rows, &corr_x, &corr_x, &identity).expect("errors");
    assert!(err.iter().all(|&e| e == 0.0));
    let p = pck(&err, &pck_thresholds());
    assert!(p.iter().all(|&v| v == 1.0));
    assert!((auc(&p) - 1.0).abs() < 1e-12);

    // Pairs (080, Y) mapped through the ground truth: target_from_source[Y.vts[l]] = X.vts[l].
    // A vertex can carry several landmarks (tr_reg_080.vts has 3462 distinct ids for 5000
    // lines), so the map is exact on every landmark whose assignment it keeps, and the error of
    // the others is the ground truth's own spread.
    for y in ["tr_reg_081", "tr_reg_099"] {
        let ny = read_mesh_file(
            &shared.join(format!("data/FAUST_r/off/{y}.off")),
            &ReadLimits::default(),
        )
        .expect("read")
        .0
        .n_vertices();
        let corr_y = landmarks(&set, y, ny);
        let mut map = vec![0u32; ny];
        for (&sy, &sx) in corr_y.iter().zip(&corr_x) {
            map[sy as usize] = sx;
        }
        let err = pair_errors(&rows, &corr_x, &corr_y, &map).expect("errors");
        let kept: Vec<usize> = (0..err.len())
            .filter(|&l| map[corr_y[l] as usize] == corr_x[l])
            .collect();
        assert!(kept.iter().all(|&l| err[l] == 0.0));
        let mean = err.iter().sum::<f64>() / err.len() as f64;
        eprintln!(
            "ground-truth map {y} -> tr_reg_080: {} of {} landmarks exact, mean error x100 = {:.4}",
            kept.len(),
            err.len(),
            100.0 * mean
        );
        assert!(kept.len() >= 3000);
    }
}
