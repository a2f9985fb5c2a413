//! The on-disk distance cache: hits read what was written, truncated and corrupted files are
//! detected and recomputed, missing rows extend the file, a changed mesh gets its own file.

use std::path::PathBuf;
use std::time::Instant;

use pdcmatch::eval::geodesic_error::RowsOrigin;
use pdcmatch::eval::{DistanceCache, pair_errors};
use pdcmatch::mesh::normalize;
use pdcmatch::shapes::{icosphere, scaled};
use pdcmatch::spectral::geodesic::EdgeGraph;

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pdcmatch-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

#[test]
fn cache_roundtrip_corruption_and_extension() {
    let dir = temp_dir("eval-cache");
    let (mesh, _) = normalize(&icosphere(4, 1.0)); // 2562 vertices
    let n = mesh.n_vertices();
    let sources: Vec<u32> = (0..n as u32).step_by(3).collect();
    let cache = DistanceCache::new(Some(dir.clone()));
    let path = cache.file_path("sphere", &mesh).expect("path");

    let t = Instant::now();
    let first = cache.rows("sphere", &mesh, &sources).expect("compute");
    let t_compute = t.elapsed();
    assert_eq!(first.origin, RowsOrigin::Computed);
    assert!(path.is_file());
    let t = Instant::now();
    let second = cache.rows("sphere", &mesh, &sources).expect("read");
    let t_read = t.elapsed();
    assert_eq!(second.origin, RowsOrigin::Disk);
    eprintln!(
        "{} rows x {n}: compute+write {:.1} ms, read {:.1} ms",
        sources.len(),
        t_compute.as_secs_f64() * 1e3,
        t_read.as_secs_f64() * 1e3
    );
    // Bitwise equal, and equal to Dijkstra rounded to f32.
    let graph = EdgeGraph::new(&mesh).expect("graph");
    for &s in &sources {
        let a = first.row(s).expect("row");
        assert_eq!(a, second.row(s).expect("row"));
        if s % 300 == 0 {
            let d = graph.distances_from(s as usize).expect("dijkstra");
            assert!(a.iter().zip(&d).all(|(&x, &y)| x == y as f32));
        }
    }
    assert!(first.row(1).is_none(), "vertex 1 was not requested");

    // Truncated file.
    let bytes = std::fs::read(&path).expect("read cache");
    std::fs::write(&path, &bytes[..bytes.len() - 1000]).expect("truncate");
    let r = cache.rows("sphere", &mesh, &sources).expect("recompute");
    match &r.origin {
        RowsOrigin::Recomputed { reason } => eprintln!("truncated: {reason}"),
        o => panic!("truncated file not detected: {o:?}"),
    }
    assert_eq!(r.row(0), first.row(0));
    assert_eq!(
        std::fs::read(&path).expect("reread"),
        bytes,
        "rewritten identically"
    );

    // One flipped byte in the middle of the rows.
    let mut bad = bytes.clone();
    let mid = bad.len() / 2;
    bad[mid] ^= 0x10;
    std::fs::write(&path, &bad).expect("corrupt");
    let r = cache.rows("sphere", &mesh, &sources).expect("recompute");
    match &r.origin {
        RowsOrigin::Recomputed { reason } => {
            eprintln!("corrupted: {reason}");
            assert!(reason.contains("checksum"));
        }
        o => panic!("corrupted file not detected: {o:?}"),
    }
    assert_eq!(
        cache.rows("sphere", &mesh, &sources).expect("hit").origin,
        RowsOrigin::Disk
    );

    // Requesting more rows computes only the missing ones and extends the file.
    let more: Vec<u32> = (0..n as u32).step_by(2).collect();
    let ext = cache.rows("sphere", &mesh, &more).expect("extend");
    let n_missing = more.iter().filter(|s| *s % 3 != 0).count();
    assert_eq!(ext.origin, RowsOrigin::DiskExtended { n_missing });
    assert_eq!(ext.row(3), first.row(3));
    assert!(ext.row(2).is_some());
    assert_eq!(
        cache.rows("sphere", &mesh, &more).expect("hit").origin,
        RowsOrigin::Disk
    );

    // A different mesh (other scale) never reads these distances.
    let big = scaled(&mesh, 2.0);
    let other = cache.file_path("sphere", &big).expect("path");
    assert_ne!(other, path);
    let rb = cache.rows("sphere", &big, &[0]).expect("compute");
    assert_eq!(rb.origin, RowsOrigin::Computed);
    let d_far = rb
        .row(0)
        .expect("row")
        .iter()
        .copied()
        .fold(0.0f32, f32::max);
    let d_far_small = first
        .row(0)
        .expect("row")
        .iter()
        .copied()
        .fold(0.0f32, f32::max);
    assert!((d_far / d_far_small - 2.0).abs() < 1e-5);

    // No cache dir: computed every time, nothing written.
    let none = DistanceCache::new(None);
    assert!(none.file_path("sphere", &mesh).is_none());
    assert_eq!(
        none.rows("sphere", &mesh, &[5]).expect("rows").origin,
        RowsOrigin::Computed
    );

    // Out-of-range sources are errors, not panics.
    assert!(cache.rows("sphere", &mesh, &[n as u32]).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn pair_errors_checks_ranges() {
    let (mesh, _) = normalize(&icosphere(1, 1.0)); // 42 vertices
    let cache = DistanceCache::new(None);
    let rows = cache.rows("s", &mesh, &[0, 1, 2]).expect("rows");
    let id: Vec<u32> = (0..42).collect();
    let e = pair_errors(&rows, &[0, 1, 2], &[0, 1, 2], &id).expect("errors");
    assert_eq!(e, vec![0.0, 0.0, 0.0]);
    let e = pair_errors(&rows, &[0], &[5], &id).expect("errors");
    assert_eq!(e[0], f64::from(rows.get(0, 5).expect("d")));
    assert!(e[0] > 0.0);
    assert!(
        pair_errors(&rows, &[0, 1], &[0], &id).is_err(),
        "length mismatch"
    );
    assert!(
        pair_errors(&rows, &[3], &[0], &id).is_err(),
        "no row for vertex 3"
    );
    assert!(
        pair_errors(&rows, &[0], &[50], &id).is_err(),
        "source out of map"
    );
    let bad_map = vec![99u32; 42];
    assert!(
        pair_errors(&rows, &[0], &[0], &bad_map).is_err(),
        "mapped vertex out of range"
    );
}
