//! Functional maps on synthetic isometric pairs: a flat rectangle (source) and a bent copy with
//! permuted vertices (target), so the ground truth is a known permutation and both shapes have
//! their own, independently computed eigenbases (own signs and degenerate-block rotations).

use faer::{Mat, MatRef, Par};
use pdcmatch::CancelFlag;
use pdcmatch::fmap::{
    FmapError, FmapRegularizer, FmapSolveParams, WarmSearch, WarmSearchParams, ZoomOutParams,
    fmap_from_pointmap, regularized_fmap, source_from_target_from_fmap, spectral_descriptors,
    target_from_source_from_fmap, zoomout, zoomout_target_from_source,
};
use pdcmatch::knn::{GraphSearchParams, VertexGraph};
use pdcmatch::mesh::TriMesh;
use pdcmatch::shapes;
use pdcmatch::spectral::eigen::{EigenParams, Eigenbasis, eigenbasis};
use pdcmatch::spectral::laplacian::{cotan_laplacian, lumped_mass};

fn solve_basis(mesh: &TriMesh, k: usize) -> Eigenbasis {
    let l = cotan_laplacian(mesh).unwrap();
    let m = lumped_mass(mesh);
    let params = EigenParams {
        k,
        ..Default::default()
    };
    eigenbasis(&l, &m, &params, &CancelFlag::new()).unwrap()
}

/// Seeded Fisher-Yates permutation.
fn permutation(n: usize, seed: u64) -> Vec<u32> {
    let mut s = seed;
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 33) as usize
    };
    let mut p: Vec<u32> = (0..n as u32).collect();
    for i in (1..n).rev() {
        p.swap(i, next() % (i + 1));
    }
    p
}

struct Pair {
    source: TriMesh,
    target: TriMesh,
    /// `source_from_target[v]`: ground truth (target vertex v is source vertex perm[v]).
    gt_source_from_target: Vec<u32>,
    bs: Eigenbasis,
    bt: Eigenbasis,
}

/// Flat `1 x 0.618` grid (golden aspect: no exactly degenerate low eigenvalues) and its bent,
/// vertex-permuted copy.
fn pair(nx: usize, ny: usize, k: usize) -> Pair {
    let source = shapes::grid(nx, ny, 1.0, 0.618);
    let bent = shapes::bend(&source, 1.5);
    let perm = permutation(source.n_vertices(), 99);
    let mut inv = vec![0u32; perm.len()];
    for (v, &u) in perm.iter().enumerate() {
        inv[u as usize] = v as u32;
    }
    let positions = perm.iter().map(|&u| bent.positions[u as usize]).collect();
    let faces = bent
        .faces
        .iter()
        .map(|f| f.map(|u| inv[u as usize]))
        .collect();
    let target = TriMesh::new(positions, faces);
    let (bs, bt) = (solve_basis(&source, k), solve_basis(&target, k));
    Pair {
        source,
        target,
        gt_source_from_target: perm,
        bs,
        bt,
    }
}

fn exact_fraction(a: &[u32], b: &[u32]) -> f64 {
    a.iter().zip(b).filter(|(x, y)| x == y).count() as f64 / a.len() as f64
}

/// Mean Euclidean error on the flat source (= geodesic error, the rectangle is convex).
fn mean_error(source: &TriMesh, got: &[u32], truth: &[u32]) -> f64 {
    let d = |a: u32, b: u32| {
        let (p, q) = (source.positions[a as usize], source.positions[b as usize]);
        ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
    };
    got.iter().zip(truth).map(|(&a, &b)| d(a, b)).sum::<f64>() / got.len() as f64
}

fn gt_fmap(p: &Pair, k: usize) -> Mat<f64> {
    fmap_from_pointmap(
        &p.gt_source_from_target,
        p.bs.evecs.as_ref().subcols(0, k),
        p.bt.evecs_t_mass.as_ref().subrows(0, k),
        Par::Seq,
    )
    .unwrap()
}

#[test]
fn identity_round_trips_on_one_basis() {
    let mesh = shapes::grid(40, 25, 1.0, 0.618);
    let b = solve_basis(&mesh, 30);
    let id: Vec<u32> = (0..mesh.n_vertices() as u32).collect();
    let c = fmap_from_pointmap(&id, b.evecs.as_ref(), b.evecs_t_mass.as_ref(), Par::Seq).unwrap();
    let err = (c.as_ref() - Mat::<f64>::identity(30, 30)).norm_max();
    let back =
        source_from_target_from_fmap(c.as_ref(), b.evecs.as_ref(), b.evecs.as_ref(), Par::Seq)
            .unwrap();
    eprintln!(
        "identity map -> fmap: max |C - I| = {err:.1e}; fmap -> map exact {:.2}%",
        100.0 * exact_fraction(&back, &id)
    );
    // Phi^T M Phi = I up to the eigensolver's orthonormality (~1e-12).
    assert!(err < 1e-9, "{err}");
    assert_eq!(back, id);
}

#[test]
fn ground_truth_fmap_is_signed_diagonal_and_maps_back_exactly() {
    let p = pair(40, 25, 30);
    let k_diag = 8; // below the first near-degenerate pair (11.47 vs 11.62 in units of pi^2)
    let c = gt_fmap(&p, 30);
    let orth = (c.as_ref().transpose() * c.as_ref() - Mat::<f64>::identity(30, 30)).norm_l2();
    let min_diag = (0..k_diag).map(|i| c[(i, i)].abs()).fold(1.0, f64::min);
    eprintln!(
        "GT fmap (k=30): ||C^T C - I||_F = {orth:.3e}; min |C_ii| over the first {k_diag} = {min_diag:.5}"
    );
    // Isometry up to the bend's discretization (chords vs arcs): near-orthogonal, +-1 diagonal.
    assert!(orth < 0.05, "{orth}");
    assert!(min_diag > 0.99, "{min_diag}");

    // The rounded sign-diagonal fmap (the identity up to eigenvector signs) recovers the map.
    let signs = Mat::from_fn(k_diag, k_diag, |i, j| {
        if i == j { c[(i, i)].signum() } else { 0.0 }
    });
    let map = source_from_target_from_fmap(
        signs.as_ref(),
        p.bs.evecs.as_ref(),
        p.bt.evecs.as_ref(),
        Par::Seq,
    )
    .unwrap();
    let exact_signs = exact_fraction(&map, &p.gt_source_from_target);
    // The full ground-truth fmap at k = 30, in both directions (C^T as the inverse for X <- Y).
    let map30 = source_from_target_from_fmap(
        c.as_ref(),
        p.bs.evecs.as_ref(),
        p.bt.evecs.as_ref(),
        Par::rayon(2),
    )
    .unwrap();
    let exact30 = exact_fraction(&map30, &p.gt_source_from_target);
    let ct = c.as_ref().transpose().to_owned();
    let t_from_s = target_from_source_from_fmap(
        ct.as_ref(),
        p.bt.evecs.as_ref(),
        p.bs.evecs.as_ref(),
        Par::Seq,
    )
    .unwrap();
    let exact_inv = (0..t_from_s.len())
        .filter(|&u| p.gt_source_from_target[t_from_s[u] as usize] as usize == u)
        .count() as f64
        / t_from_s.len() as f64;
    eprintln!(
        "sign-diagonal k={k_diag}: {:.2}% exact; GT fmap k=30: {:.2}% exact (target<-source via C^T: {:.2}%)",
        100.0 * exact_signs,
        100.0 * exact30,
        100.0 * exact_inv
    );
    assert!(exact_signs >= 0.99, "{exact_signs}");
    assert!(
        exact30 >= 0.99 && exact_inv >= 0.99,
        "{exact30} {exact_inv}"
    );
}

#[test]
fn zoomout_repairs_a_noisy_truncated_fmap() {
    let p = pair(45, 28, 80);
    let c = gt_fmap(&p, 20);
    // Noise of 0.15 per entry (the entries of an orthogonal 20x20 C have rms 0.22).
    let mut s = 12345u64;
    let noisy = Mat::from_fn(20, 20, |i, j| {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        c[(i, j)] + 0.15 * (((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0) * 3f64.sqrt()
    });
    let before = source_from_target_from_fmap(
        noisy.as_ref(),
        p.bs.evecs.as_ref(),
        p.bt.evecs.as_ref(),
        Par::Seq,
    )
    .unwrap();
    let params = ZoomOutParams {
        k_end: 80,
        step: 5,
        both_directions: true,
        par: Par::rayon(2),
        subsample: None,
        project_at_full: true,
        project_sample: None,
        final_sample: None,
    };
    let out = zoomout(noisy.as_ref(), &p.bs, &p.bt, &params, &CancelFlag::new()).unwrap();
    let gt = &p.gt_source_from_target;
    let (e0, e1) = (
        mean_error(&p.source, &before, gt),
        mean_error(&p.source, &out.source_from_target, gt),
    );
    let (x0, x1) = (
        exact_fraction(&before, gt),
        exact_fraction(&out.source_from_target, gt),
    );
    let t_from_s = out.target_from_source.as_ref().unwrap();
    let x_inv = (0..t_from_s.len())
        .filter(|&u| gt[t_from_s[u] as usize] as usize == u)
        .count() as f64
        / t_from_s.len() as f64;
    eprintln!(
        "ZoomOut 20->80 ({} steps, {} vertices): mean error {e0:.4} -> {e1:.5} (edge ~{:.4}), exact {:.1}% -> {:.1}% (target<-source {:.1}%)",
        out.iterations,
        gt.len(),
        1.0 / 44.0,
        100.0 * x0,
        100.0 * x1,
        100.0 * x_inv
    );
    assert_eq!(out.fmap_target_from_source.shape(), (80, 80));
    assert_eq!(out.iterations, 12);
    assert!(e1 < 0.25 * e0, "ZoomOut must improve the map: {e0} -> {e1}");
    assert!(x1 >= 0.95 && x_inv >= 0.95, "exact {x1}, inverse {x_inv}");
    // Deterministic regardless of threads.
    let seq = zoomout(
        noisy.as_ref(),
        &p.bs,
        &p.bt,
        &ZoomOutParams {
            par: Par::Seq,
            ..params
        },
        &CancelFlag::new(),
    )
    .unwrap();
    assert_eq!(seq.source_from_target, out.source_from_target);
    let variant = |label: &str, params: ZoomOutParams| {
        let out = zoomout(noisy.as_ref(), &p.bs, &p.bt, &params, &CancelFlag::new()).unwrap();
        let (e, x) = (
            mean_error(&p.source, &out.source_from_target, gt),
            exact_fraction(&out.source_from_target, gt),
        );
        eprintln!(
            "ZoomOut {label}: mean error {e:.5}, exact {:.1}%",
            100.0 * x
        );
        (out, e, x)
    };
    let sampled = ZoomOutParams {
        subsample: Some(400),
        ..params
    };
    // Fast variant: intermediate steps on 400 of 1260 vertices, final map at full resolution.
    let (fast, e2, x2) = variant("subsample 400", sampled);
    assert!(e2 < 0.25 * e0 && x2 >= 0.95, "subsampled: {e2}, {x2}");
    // Without the full-resolution projection: one full-resolution search, from the sampled
    // least-squares fmap, which must still repair the noisy start.
    let (direct, e3, x3) = variant(
        "subsample 400, no projection",
        ZoomOutParams {
            project_at_full: false,
            ..sampled
        },
    );
    // 82.6 % exact with area-proportional samples (the grid's boundary vertices, with half
    // the area, are drawn half as often): the mean error, a fifth of an edge, is the check.
    assert!(
        e3 < 0.25 * e0 && x3 >= 0.8,
        "subsampled, no projection: {e3}, {x3}"
    );
    assert_ne!(direct.fmap_target_from_source, fast.fmap_target_from_source);
    // The projection's search against 600 area-sampled source vertices of 1260.
    let (proj_sampled, e4, x4) = variant(
        "subsample 400, projection on 600 source samples",
        ZoomOutParams {
            project_sample: Some(600),
            ..sampled
        },
    );
    assert!(
        e4 < 0.25 * e0 && x4 >= 0.9,
        "projection on source samples: {e4}, {x4}"
    );
    assert_ne!(
        proj_sampled.fmap_target_from_source,
        fast.fmap_target_from_source
    );
    // The final map among 600 area-sampled source vertices: a coarser map (every image is a
    // sample), for callers that refine it on the full mesh.
    let (final_sampled, e5, _) = variant(
        "subsample 400, final map among 600 source samples",
        ZoomOutParams {
            final_sample: Some(600),
            ..sampled
        },
    );
    let mut images = final_sampled.source_from_target.clone();
    images.sort_unstable();
    images.dedup();
    assert!(images.len() <= 600, "{} distinct images", images.len());
    assert!(
        e5 < 0.5 * e0,
        "final map on source samples: {e5} (start {e0})"
    );
    // Only the last search is sampled: the fmap is the same as without final_sample.
    assert_eq!(
        final_sampled.fmap_target_from_source,
        fast.fmap_target_from_source
    );
    // Sample counts below k_end (80) are rejected.
    for bad in [
        ZoomOutParams {
            final_sample: Some(79),
            ..params
        },
        ZoomOutParams {
            subsample: Some(400),
            project_sample: Some(79),
            ..params
        },
        ZoomOutParams {
            subsample: Some(50),
            ..params
        },
    ] {
        assert!(
            matches!(
                zoomout(noisy.as_ref(), &p.bs, &p.bt, &bad, &CancelFlag::new()),
                Err(FmapError::InvalidParameter(_))
            ),
            "{bad:?}"
        );
    }
}

#[test]
fn zoomout_validates_parameters_and_honours_cancel() {
    let p = pair(12, 8, 20);
    let c = gt_fmap(&p, 10);
    let run = |params: ZoomOutParams, cancel: &CancelFlag| {
        zoomout(c.as_ref(), &p.bs, &p.bt, &params, cancel)
    };
    let ok = ZoomOutParams {
        k_end: 20,
        step: 5,
        ..Default::default()
    };
    assert!(run(ok, &CancelFlag::new()).is_ok());
    assert!(matches!(
        run(ZoomOutParams { step: 0, ..ok }, &CancelFlag::new()),
        Err(FmapError::InvalidParameter(_))
    ));
    assert!(matches!(
        run(ZoomOutParams { k_end: 21, ..ok }, &CancelFlag::new()),
        Err(FmapError::InvalidParameter(_))
    ));
    assert!(matches!(
        run(ZoomOutParams { k_end: 8, ..ok }, &CancelFlag::new()),
        Err(FmapError::InvalidParameter(_))
    ));
    let cancel = CancelFlag::new();
    cancel.cancel();
    assert_eq!(run(ok, &cancel).unwrap_err(), FmapError::Cancelled);
    // A bad point map is an error, not a panic.
    let bad = vec![u32::MAX; p.bt.evecs.nrows()];
    assert!(matches!(
        fmap_from_pointmap(
            &bad,
            p.bs.evecs.as_ref(),
            p.bt.evecs_t_mass.as_ref(),
            Par::Seq
        ),
        Err(FmapError::IndexOutOfRange { position: 0, .. })
    ));
    assert!(matches!(
        fmap_from_pointmap(
            &bad[1..],
            p.bs.evecs.as_ref(),
            p.bt.evecs_t_mass.as_ref(),
            Par::Seq
        ),
        Err(FmapError::ShapeMismatch(_))
    ));
}

/// The pair's true `target_from_source` and a copy with 30 % of its entries sent to random
/// target vertices (seeded).
fn scrambled_target_from_source(p: &Pair) -> (Vec<u32>, Vec<u32>) {
    let perm = &p.gt_source_from_target;
    let mut truth = vec![0u32; perm.len()];
    for (v, &u) in perm.iter().enumerate() {
        truth[u as usize] = v as u32;
    }
    let scramble = permutation(truth.len(), 7);
    let mut noisy = truth.clone();
    for u in 0..noisy.len() {
        if scramble[u] as usize % 10 < 3 {
            noisy[u] = scramble[(u * 7919) % scramble.len()];
        }
    }
    (truth, noisy)
}

/// ZoomOut from a point map (the learned method's post-step): a `target_from_source` with 30% of
/// its entries sent to random target vertices becomes nearly the ground truth, because the
/// induced low-frequency fmap averages the scrambled entries out.
#[test]
fn zoomout_from_a_scrambled_pointmap_recovers_the_truth() {
    let p = pair(45, 28, 60);
    let perm = &p.gt_source_from_target;
    let (truth, noisy) = scrambled_target_from_source(&p);
    let params = ZoomOutParams {
        k_end: 60,
        step: 10,
        ..Default::default()
    };
    let out =
        zoomout_target_from_source(&noisy, &p.bs, &p.bt, 20, &params, None, &CancelFlag::new())
            .unwrap()
            .source_from_target;
    // Errors on the flat source: where the matched target vertex truly comes from.
    let identity: Vec<u32> = (0..truth.len() as u32).collect();
    let back = |m: &[u32]| m.iter().map(|&v| perm[v as usize]).collect::<Vec<u32>>();
    let (e0, e1) = (
        mean_error(&p.source, &back(&noisy), &identity),
        mean_error(&p.source, &back(&out), &identity),
    );
    let (x0, x1) = (exact_fraction(&noisy, &truth), exact_fraction(&out, &truth));
    eprintln!(
        "ZoomOut from a 30%-scrambled map: mean error {e0:.4} -> {e1:.5}, exact {:.1}% -> {:.1}%",
        100.0 * x0,
        100.0 * x1
    );
    assert!(e1 < 0.1 * e0, "mean error {e0} -> {e1}");
    assert!(x1 > 0.9, "exact fraction {x1}");
    // The start size must fit the bases and k_end.
    for k_start in [0, 61] {
        assert!(matches!(
            zoomout_target_from_source(
                &noisy,
                &p.bs,
                &p.bt,
                k_start,
                &params,
                None,
                &CancelFlag::new()
            ),
            Err(FmapError::InvalidParameter(_))
        ));
    }
    assert!(matches!(
        zoomout_target_from_source(
            &noisy[1..],
            &p.bs,
            &p.bt,
            20,
            &params,
            None,
            &CancelFlag::new()
        ),
        Err(FmapError::ShapeMismatch(_))
    ));
}

/// ZoomOut with warm-started searches against the exhaustive one on the scrambled-map pair.
/// With every target vertex a seed, each search's seeded start is the exact nearest vertex and
/// the local search only accepts strictly closer ones, so the result must equal the exhaustive
/// ZoomOut's. From the previous map alone (the first search exhaustive) it is a local search and
/// may differ; it must agree on nearly every vertex and be as accurate.
#[test]
fn warm_started_zoomout_against_the_exhaustive_one() {
    let p = pair(45, 28, 60);
    let (truth, noisy) = scrambled_target_from_source(&p);
    let laplacian = cotan_laplacian(&p.target).unwrap();
    let graph = VertexGraph::new(laplacian.symbolic());
    let params = ZoomOutParams {
        k_end: 60,
        step: 10,
        ..Default::default()
    };
    let cancel = CancelFlag::new();
    let run = |warm: Option<WarmSearchParams>| {
        let warm = warm.map(|params| WarmSearch { graph, params });
        zoomout_target_from_source(&noisy, &p.bs, &p.bt, 20, &params, warm.as_ref(), &cancel)
    };
    let exhaustive = run(None).unwrap();
    let all_seeds = run(Some(WarmSearchParams {
        exhaustive_steps: 0,
        descent: GraphSearchParams::default(),
        seed_sample: Some(p.target.n_vertices()),
        exhaustive_final: false,
    }))
    .unwrap();
    assert_eq!(all_seeds.source_from_target, exhaustive.source_from_target);
    assert_eq!(all_seeds.iterations, exhaustive.iterations);
    let local = run(Some(WarmSearchParams {
        exhaustive_steps: 1,
        descent: GraphSearchParams::default(),
        seed_sample: None,
        exhaustive_final: false,
    }))
    .unwrap();
    let agree = exact_fraction(&local.source_from_target, &exhaustive.source_from_target);
    let (x_ex, x_local) = (
        exact_fraction(&exhaustive.source_from_target, &truth),
        exact_fraction(&local.source_from_target, &truth),
    );
    eprintln!(
        "warm ZoomOut: {:.2}% as exhaustive; exact {:.2}% vs {:.2}%",
        100.0 * agree,
        100.0 * x_local,
        100.0 * x_ex
    );
    assert!(agree > 0.98, "agreement {agree}");
    assert!(x_local > x_ex - 0.01, "exact fraction {x_local} vs {x_ex}");
    // Warm searches need full-resolution steps and the target's graph.
    let sampled = ZoomOutParams {
        subsample: Some(400),
        ..params
    };
    let warm = WarmSearch {
        graph,
        params: WarmSearchParams {
            exhaustive_steps: 1,
            descent: GraphSearchParams::default(),
            seed_sample: None,
            exhaustive_final: true,
        },
    };
    assert!(matches!(
        zoomout_target_from_source(&noisy, &p.bs, &p.bt, 20, &sampled, Some(&warm), &cancel),
        Err(FmapError::InvalidParameter(_))
    ));
    let other = cotan_laplacian(&shapes::grid(10, 10, 1.0, 1.0)).unwrap();
    let wrong = WarmSearch {
        graph: VertexGraph::new(other.symbolic()),
        ..warm
    };
    assert!(matches!(
        zoomout_target_from_source(&noisy, &p.bs, &p.bt, 20, &params, Some(&wrong), &cancel),
        Err(FmapError::ShapeMismatch(_))
    ));
}

/// Descriptors on the target that are exactly the source's pulled back through the ground truth:
/// the regularized solve with a small lambda must recover the ground-truth fmap, for both masks.
#[test]
fn regularized_fmap_recovers_ground_truth_from_transported_descriptors() {
    let p = pair(40, 25, 40);
    let k = 20;
    let n_s = p.bs.evecs.nrows();
    // 60 smooth descriptors on the source: fixed combinations of the first 20 eigenfunctions.
    let mix = Mat::from_fn(k, 60, |i, j| ((i * 7 + j * 13) % 17) as f64 / 17.0 - 0.5);
    let f_s = p.bs.evecs.as_ref().subcols(0, k) * mix.as_ref();
    let f_t = Mat::from_fn(p.bt.evecs.nrows(), 60, |v, j| {
        f_s[(p.gt_source_from_target[v] as usize, j)]
    });
    assert_eq!(f_s.nrows(), n_s);
    let a = spectral_descriptors(&p.bs, k, f_s.as_ref()).unwrap();
    let b = spectral_descriptors(&p.bt, k, f_t.as_ref()).unwrap();
    let c_gt = gt_fmap(&p, k);
    let (es, et) = (&p.bs.evals[..k], &p.bt.evals[..k]);
    for regularizer in [
        FmapRegularizer::Resolvent,
        FmapRegularizer::LaplacianCommutativity,
    ] {
        let params = FmapSolveParams {
            lambda: 1e-3,
            regularizer,
            par: Par::rayon(2),
            ..Default::default()
        };
        let c = regularized_fmap(a.as_ref(), b.as_ref(), es, et, &params).unwrap();
        let err = rel(c.as_ref(), c_gt.as_ref());
        eprintln!("{regularizer:?}: rel error vs ground-truth fmap {err:.2e}");
        // Limited by how far the bent copy is from an exact discrete isometry.
        assert!(err < 1e-2, "{regularizer:?}: {err}");
    }
    // With unrelated target descriptors, a larger lambda must trade data fit for a smaller
    // commutativity penalty sum_ij D_ij C_ij^2 (the exact minimizer is monotone in lambda).
    let b_other = Mat::from_fn(k, 60, |i, j| ((i * 5 + j * 3) % 11) as f64 / 11.0 - 0.5);
    let mask = pdcmatch::fmap::resolvent_mask(es, et, 0.5);
    let mut last = (f64::INFINITY, 0.0);
    for lambda in [0.1, 10.0, 1000.0] {
        let params = FmapSolveParams {
            lambda,
            ..Default::default()
        };
        let c = regularized_fmap(a.as_ref(), b_other.as_ref(), es, et, &params).unwrap();
        let penalty: f64 = (0..k)
            .flat_map(|i| (0..k).map(move |j| (i, j)))
            .map(|(i, j)| mask[(i, j)] * c[(i, j)].powi(2))
            .sum();
        let data = (c.as_ref() * a.as_ref() - b_other.as_ref()).squared_norm_l2();
        eprintln!("lambda {lambda}: penalty {penalty:.4e}, data {data:.4e}");
        assert!(
            penalty < last.0 && data > last.1,
            "lambda {lambda}: {penalty} {data} after {last:?}"
        );
        last = (penalty, data);
    }
    // Input validation.
    let bad = FmapSolveParams {
        lambda: -1.0,
        ..Default::default()
    };
    assert!(matches!(
        regularized_fmap(a.as_ref(), b.as_ref(), es, et, &bad),
        Err(FmapError::InvalidParameter(_))
    ));
    assert!(matches!(
        regularized_fmap(a.as_ref(), b.as_ref(), &es[1..], et, &Default::default()),
        Err(FmapError::ShapeMismatch(_))
    ));
    let mut nan = a.clone();
    nan[(0, 0)] = f64::NAN;
    assert_eq!(
        regularized_fmap(nan.as_ref(), b.as_ref(), es, et, &Default::default()).unwrap_err(),
        FmapError::NonFinite("a_source")
    );
}

fn rel(a: MatRef<f64>, b: MatRef<f64>) -> f64 {
    (a - b).norm_l2() / b.norm_l2()
}
