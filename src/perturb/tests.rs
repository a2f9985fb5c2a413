//! Every kind: deterministic per seed, read back by `read_mesh_file`, truth carried correctly.

use super::*;
use crate::mesh::format::{ReadLimits, read_mesh_file};
use crate::mesh::validate;
use crate::mesh::write::write_off;
use crate::shapes::{bend, grid, icosphere};

/// A 642-vertex ellipsoid, twice as long along y as across: a "body" with a top end.
fn ellipsoid() -> TriMesh {
    let mut m = icosphere(3, 1.0);
    for p in &mut m.positions {
        p[1] *= 2.0;
        p[2] *= 0.6;
    }
    m
}

/// A 60 x 8 strip rolled into a tube whose two ends almost meet (gap about 0.02): close in
/// space, 6 apart along the surface.
fn rolled_strip() -> TriMesh {
    let gap = 0.02;
    bend(&grid(61, 8, 6.0, 1.0), (std::f64::consts::TAU - gap) / 6.0)
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

fn run(kind: Kind, mesh: &TriMesh, seed: u64) -> Perturbed {
    perturb(kind, mesh, &mut Rng::for_shape(seed, kind.name(), "shape"))
        .unwrap_or_else(|e| panic!("{}: {e}", kind.name()))
}

fn components(mesh: &TriMesh) -> usize {
    let mut uf = UnionFind::new(mesh.n_vertices());
    for f in &mesh.faces {
        uf.union(f[0], f[1]);
        uf.union(f[1], f[2]);
    }
    let mut roots: Vec<u32> = mesh.faces.iter().map(|f| uf.find(f[0])).collect();
    roots.sort_unstable();
    roots.dedup();
    roots.len()
}

fn input_for(kind: Kind) -> TriMesh {
    match kind {
        Kind::TopoNoise => rolled_strip(),
        _ => ellipsoid(),
    }
}

#[test]
fn every_kind_is_deterministic_and_reads_back() {
    let dir = std::env::temp_dir().join(format!("pdcmatch-perturb-unit-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    for kind in Kind::ALL {
        let input = input_for(kind);
        let a = run(kind, &input, 7);
        let b = run(kind, &input, 7);
        let bytes = write_off(&a.mesh);
        assert!(bytes == write_off(&b.mesh), "{}: same seed", kind.name());
        assert!(a.new_of_old == b.new_of_old, "{}", kind.name());
        // topo-noise's seed only orders the candidates, which matters once there are more
        // than it welds (its own test checks that).
        if kind.is_random() && kind != Kind::TopoNoise {
            let c = run(kind, &input, 8);
            assert!(bytes != write_off(&c.mesh), "{}: other seed", kind.name());
        }
        assert_eq!(a.new_of_old.len(), input.n_vertices());
        assert!(
            a.new_of_old
                .iter()
                .all(|&v| v == NO_COUNTERPART || (v as usize) < a.mesh.n_vertices())
        );
        let path = dir.join(format!("{}.off", kind.name()));
        std::fs::write(&path, &bytes).expect("write");
        let (back, info) = read_mesh_file(&path, &ReadLimits::default()).expect("read back");
        assert_eq!(back.n_vertices(), a.mesh.n_vertices(), "{}", kind.name());
        assert!(back.faces == a.mesh.faces, "{}", kind.name());
        let (_, report) = validate(back, &info).expect("valid");
        assert_eq!(
            report.degenerate_faces_dropped,
            0,
            "{}: {}",
            kind.name(),
            a.summary
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn rigid_and_scale_kinds_move_landmarks_exactly() {
    let input = ellipsoid();
    for (kind, s) in [
        (Kind::Rigid, 1.0),
        (Kind::ScaleSmall, 0.01),
        (Kind::ScaleLarge, 100.0),
    ] {
        let out = run(kind, &input, 3);
        assert!(out.new_of_old == (0..input.n_vertices() as u32).collect::<Vec<_>>());
        assert!(out.mesh.faces == input.faces);
        // p' = s (R p + t): every distance scales by s, and some vertex really moved.
        for (a, b) in [(0, 1), (5, 300), (17, 641), (100, 200)] {
            let before = dist(input.positions[a], input.positions[b]);
            let after = dist(out.mesh.positions[a], out.mesh.positions[b]);
            assert!(
                (after - s * before).abs() <= 1e-12 * s * before.max(1.0),
                "{}",
                kind.name()
            );
        }
        assert!(dist(out.mesh.positions[0], input.positions[0].map(|c| c * s)) > 1e-6 * s);
        // Orientation is kept (a rotation, not a reflection): the signed volume scales by s^3.
        let volume = |m: &TriMesh| {
            m.faces
                .iter()
                .map(|f| {
                    let [a, b, c] = f.map(|v| m.positions[v as usize]);
                    a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                        + a[2] * (b[0] * c[1] - b[1] * c[0])
                })
                .sum::<f64>()
        };
        let ratio = volume(&out.mesh) / volume(&input) / s.powi(3);
        assert!((ratio - 1.0).abs() < 1e-9, "{}: {ratio}", kind.name());
    }
}

#[test]
fn unweld_keeps_every_landmark_position_on_its_own_corner() {
    let input = ellipsoid();
    let out = run(Kind::Unweld, &input, 0);
    assert_eq!(out.mesh.n_vertices(), 3 * input.n_faces());
    assert_eq!(components(&out.mesh), input.n_faces());
    for (old, &new) in out.new_of_old.iter().enumerate() {
        assert_eq!(out.mesh.positions[new as usize], input.positions[old]);
    }
}

#[test]
fn holes_and_partial_remove_their_share_and_mark_removed_landmarks() {
    let input = ellipsoid();
    let area = total_area(&input);
    for (kind, lo, hi) in [(Kind::Holes, 0.10, 0.16), (Kind::Partial, 0.10, 0.20)] {
        for seed in 0..3 {
            let out = run(kind, &input, seed);
            let share = 1.0 - total_area(&out.mesh) / area;
            assert!(
                (lo..=hi).contains(&share),
                "{} seed {seed}: {share} ({})",
                kind.name(),
                out.summary
            );
            assert_eq!(components(&out.mesh), 1, "{}", kind.name());
            let mut lost = 0;
            for (old, &new) in out.new_of_old.iter().enumerate() {
                if new == NO_COUNTERPART {
                    lost += 1;
                } else {
                    assert_eq!(out.mesh.positions[new as usize], input.positions[old]);
                }
            }
            assert_eq!(lost, input.n_vertices() - out.mesh.n_vertices());
            assert!(lost > 0);
        }
    }
}

#[test]
fn resampling_kinds_reach_their_sizes_and_keep_points() {
    // 10242 vertices with edges of varying length (a regular icosphere collapses all or none).
    let mut input = icosphere(5, 1.0);
    for p in &mut input.positions {
        p[1] *= 2.0;
        p[2] *= 0.6;
    }
    let out = resample::decimate(&input, 1500).expect("decimate");
    let n = out.mesh.n_vertices() as f64;
    assert!((n / 1500.0 - 1.0).abs() <= 0.05, "{}", out.summary);
    // Kept vertices are input vertices; a collapsed one's point is at most a coarse edge away.
    let mut exact = 0;
    for (old, &new) in out.new_of_old.iter().enumerate() {
        let d = dist(out.mesh.positions[new as usize], input.positions[old]);
        assert!(d < 0.2, "{d}");
        exact += usize::from(d == 0.0);
    }
    assert_eq!(exact, out.mesh.n_vertices());

    let small = ellipsoid();
    let out = resample::subdivide(&small, 10_000);
    assert_eq!(out.mesh.n_vertices(), 642 + 1920 + 7680); // two levels: 10242
    assert!(out.mesh.positions[..642] == small.positions[..]);
}

#[test]
fn noise_moves_along_normals_and_flip_reverses_half() {
    let input = ellipsoid();
    let out = run(Kind::Noise, &input, 1);
    let normals = crate::spectral::frames::vertex_normals(&input);
    let sigma = transform::NOISE_SIGMA_REL * bbox_diagonal(&input.positions);
    let mut sq = 0.0;
    for ((p, q), n) in input
        .positions
        .iter()
        .zip(&out.mesh.positions)
        .zip(&normals)
    {
        let d: [f64; 3] = std::array::from_fn(|k| q[k] - p[k]);
        let along: f64 = (0..3).map(|k| d[k] * n[k]).sum();
        assert!(dist(d, n.map(|c| c * along)) < 1e-12);
        sq += along * along;
    }
    let rms = (sq / input.n_vertices() as f64).sqrt();
    assert!((rms / sigma - 1.0).abs() < 0.15, "{rms} vs {sigma}");

    let out = run(Kind::Flip, &input, 1);
    let flipped = out
        .mesh
        .faces
        .iter()
        .zip(&input.faces)
        .filter(|(a, b)| a != b)
        .count();
    assert_eq!(flipped, input.n_faces() / 2);
    assert!(
        out.mesh
            .faces
            .iter()
            .zip(&input.faces)
            .all(|(a, b)| a == b || *a == [b[0], b[2], b[1]])
    );
}

#[test]
fn clutter_adds_separate_components_at_the_top() {
    let input = ellipsoid();
    let n = input.n_vertices();
    for kind in [Kind::Eyeballs, Kind::Hat] {
        let out = run(kind, &input, 0);
        assert!(
            out.mesh.positions[..n] == input.positions[..],
            "{}",
            kind.name()
        );
        assert!(out.mesh.faces[..input.n_faces()] == input.faces[..]);
        assert!(out.new_of_old == (0..n as u32).collect::<Vec<_>>());
        let extra = &out.mesh.positions[n..];
        let mean_y = extra.iter().map(|p| p[1]).sum::<f64>() / extra.len() as f64;
        assert!(mean_y > 1.5, "{}: clutter at y = {mean_y}", kind.name());
        match kind {
            Kind::Eyeballs => {
                assert_eq!(components(&out.mesh), 3);
                assert_eq!(extra.len(), 2 * 642);
                // In front (+z) of the surface, not touching it.
                let front = input
                    .positions
                    .iter()
                    .map(|p| p[2])
                    .fold(f64::MIN, f64::max);
                assert!(extra.iter().all(|p| p[2] > 0.0));
                let min_gap = extra
                    .iter()
                    .map(|e| {
                        input
                            .positions
                            .iter()
                            .map(|p| dist(*e, *p))
                            .fold(f64::MAX, f64::min)
                    })
                    .fold(f64::MAX, f64::min);
                assert!(min_gap > 0.0 && front > 0.0, "{min_gap}");
            }
            _ => {
                assert_eq!(components(&out.mesh), 2);
                let hat = TriMesh::new(
                    out.mesh.positions.clone(),
                    out.mesh.faces[input.n_faces()..].to_vec(),
                );
                let share = total_area(&hat) / total_area(&input);
                assert!((0.05..=0.10).contains(&share), "{share}");
            }
        }
    }
}

#[test]
fn topo_noise_welds_close_but_far_apart_points_into_one_vertex() {
    let input = rolled_strip();
    let out = run(Kind::TopoNoise, &input, 0);
    let welded = input.n_vertices() - out.mesh.n_vertices();
    assert!(
        (1..=weld::WeldParams::default().max_welds).contains(&welded),
        "{}",
        out.summary
    );
    assert!(out.new_of_old.iter().all(|&v| v != NO_COUNTERPART));
    let mut seen = std::collections::HashMap::new();
    let mut pairs = 0;
    for (old, &new) in out.new_of_old.iter().enumerate() {
        if let Some(&other) = seen.get(&new) {
            pairs += 1;
            let (a, b) = (input.positions[old], input.positions[other]);
            assert!(dist(a, b) < 0.03, "welded points {} apart", dist(a, b));
            // Both ends of the strip: x = 0 and x = 6 on the flat grid.
            let mid: [f64; 3] = std::array::from_fn(|k| 0.5 * (a[k] + b[k]));
            assert!(dist(out.mesh.positions[new as usize], mid) < 1e-12);
        } else {
            seen.insert(new, old);
        }
    }
    assert_eq!(pairs, welded);
    // With fewer welds than candidates, the seed picks which.
    let few = weld::WeldParams {
        max_welds: 2,
        ..Default::default()
    };
    let pick = |seed| {
        weld::topo_noise(&input, &mut Rng::new(seed), &few)
            .expect("welds")
            .mesh
    };
    assert!(pick(1) == pick(1));
    assert!((2..20).any(|s| pick(s) != pick(1)));
    // A plain sphere has no such pair: copied unchanged.
    let sphere = icosphere(3, 1.0);
    let same = run(Kind::TopoNoise, &sphere, 0);
    assert!(same.mesh == sphere, "{}", same.summary);
}

#[test]
fn carried_landmarks_follow_the_map() {
    let map = vec![2, NO_COUNTERPART, 0];
    assert_eq!(
        carry_landmarks(&[0, 1, 2, NO_COUNTERPART, 9], &map),
        vec![2, NO_COUNTERPART, 0, NO_COUNTERPART, NO_COUNTERPART]
    );
    assert!(matches!(
        perturb(Kind::Clean, &TriMesh::default(), &mut Rng::new(0)),
        Err(PerturbError::TooSmall { .. })
    ));
}
