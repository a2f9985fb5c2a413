//! `run_evaluation` end to end on a synthetic layout written to a temp dir, with test matchers,
//! checked against errors computed independently with Dijkstra; JSON and PNG outputs.

use std::path::{Path, PathBuf};

use pdcmatch::TriMesh;
use pdcmatch::cancel::CancelFlag;
use pdcmatch::eval::{
    BenchmarkSet, DistanceCache, EvalError, EvalReport, Split, run_evaluation, write_pck_plot,
};
use pdcmatch::matcher::{MatchError, MatchResult, Matcher};
use pdcmatch::mesh::normalize;
use pdcmatch::mesh::write::write_off;
use pdcmatch::prepare::{PrepareParams, PreparedShape};
use pdcmatch::shapes::{bend, icosphere};
use pdcmatch::spectral::geodesic::EdgeGraph;
use pdcmatch::timing::Timings;

/// Maps source vertex i to target vertex i; confidence falls with the distance between the two
/// normalized positions, so correct matches (same point) are the confident ones.
struct IndexMatcher;

impl Matcher for IndexMatcher {
    fn name(&self) -> &str {
        "index"
    }
    fn match_shapes(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
    ) -> Result<MatchResult, MatchError> {
        if cancel.is_cancelled() {
            return Err(MatchError::Cancelled);
        }
        let mut timings = Timings::new();
        let (map, conf) = timings.time("match", || {
            let n_t = target.n_vertices() as u32;
            let map: Vec<u32> = (0..source.n_vertices() as u32).map(|i| i % n_t).collect();
            let conf = map
                .iter()
                .enumerate()
                .map(|(i, &t)| {
                    let (a, b) = (source.mesh.positions[i], target.mesh.positions[t as usize]);
                    let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2))
                        .sqrt();
                    (1.0 - 2.0 * d).max(0.0)
                })
                .collect();
            (map, conf)
        });
        Ok(MatchResult {
            target_from_source: map,
            confidence: conf,
            fmap_source_from_target: faer::Mat::zeros(0, 0),
            deformed_source: None,
            timings,
            quality: None,
            components: None,
            method: "index".into(),
            model: None,
            model_candidates: Vec::new(),
            feature_evidence: None,
        })
    }
}

/// Maps everything to target vertex 0 and reports no confidence.
struct ConstantMatcher(usize);

impl Matcher for ConstantMatcher {
    fn name(&self) -> &str {
        "constant"
    }
    fn match_shapes(
        &self,
        source: &PreparedShape,
        _target: &PreparedShape,
        _cancel: &CancelFlag,
    ) -> Result<MatchResult, MatchError> {
        Ok(MatchResult {
            target_from_source: vec![0; source.n_vertices() + self.0],
            confidence: Vec::new(),
            fmap_source_from_target: faer::Mat::zeros(0, 0),
            deformed_source: None,
            timings: Timings::new(),
            quality: None,
            components: None,
            method: "constant".into(),
            model: None,
            model_candidates: Vec::new(),
            feature_evidence: None,
        })
    }
}

/// s0 = icosphere, s1 = bent s0 (same vertex order: identity truth, no .vts), s2 = s0 with its
/// vertices permuted (`.vts` line k = 1 + new index of vertex k).
fn synthetic_layout(dir: &Path) -> Vec<(String, TriMesh, Vec<u32>)> {
    std::fs::create_dir_all(dir.join("off")).expect("mkdir");
    std::fs::create_dir_all(dir.join("corres")).expect("mkdir");
    let s0 = icosphere(2, 1.0);
    let n = s0.n_vertices();
    let s1 = bend(&s0, 0.8);
    let perm: Vec<u32> = (0..n as u32).map(|i| (i * 37 + 11) % n as u32).collect();
    let mut pos = vec![[0.0; 3]; n];
    for (i, &p) in perm.iter().enumerate() {
        pos[p as usize] = s0.positions[i];
    }
    let faces = s0
        .faces
        .iter()
        .map(|f| f.map(|i| perm[i as usize]))
        .collect();
    let s2 = TriMesh::new(pos, faces);
    let ident: Vec<u32> = (0..n as u32).collect();
    let vts: String = perm.iter().map(|p| format!("{}\n", p + 1)).collect();
    std::fs::write(dir.join("corres/s2.vts"), vts).expect("vts");
    let out = vec![
        ("s0".to_string(), s0, ident.clone()),
        ("s1".to_string(), s1, ident),
        ("s2".to_string(), s2, perm),
    ];
    for (name, mesh, _) in &out {
        std::fs::write(dir.join(format!("off/{name}.off")), write_off(mesh)).expect("off");
    }
    out
}

fn params() -> PrepareParams {
    let mut p = PrepareParams::default();
    p.eigen.k = 12;
    p.k_descriptor = 12;
    p.wks.n_energies = 16;
    p.gradients = false;
    p
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pdcmatch-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn run_evaluation_synthetic_end_to_end() {
    let root = temp_dir("eval-e2e");
    let data = root.join("toy");
    let shapes = synthetic_layout(&data);
    let set = BenchmarkSet::open(&data, None).expect("open");
    assert_eq!(set.pairs(Split::Test, None).len(), 9);
    let cache = DistanceCache::new(Some(root.join("cache")));
    let cancel = CancelFlag::new();
    let report = run_evaluation(
        &set,
        Split::Test,
        None,
        &IndexMatcher,
        &params(),
        &cache,
        false,
        &cancel,
    )
    .expect("evaluate");

    // Independent expectation: identity map, err_l = d_X(X.lm[l], Y.lm[l]) on the normalized X.
    let mut all = Vec::new();
    let mut non_self = Vec::new();
    for (k, (x, y)) in set.pairs(Split::Test, None).iter().enumerate() {
        let (_, xm, xl) = shapes.iter().find(|s| &s.0 == x).expect("x");
        let (_, _, yl) = shapes.iter().find(|s| &s.0 == y).expect("y");
        let graph = EdgeGraph::new(&normalize(xm).0).expect("graph");
        let errs: Vec<f64> = xl
            .iter()
            .zip(yl)
            .map(|(&a, &b)| {
                f64::from(graph.distances_from(a as usize).expect("d")[b as usize] as f32)
            })
            .collect();
        let m = errs.iter().sum::<f64>() / errs.len() as f64;
        let pr = &report.pairs[k];
        assert_eq!(
            (pr.target.as_str(), pr.source.as_str()),
            (x.as_str(), y.as_str())
        );
        assert!(
            (pr.mean_geodesic_error - 100.0 * m).abs() < 1e-9,
            "pair {k}"
        );
        // Only pairs mixing the permuted shape with another one are wrong.
        let wrong = (x == "s2") != (y == "s2");
        assert_eq!(m > 0.0, wrong, "pair {x} <- {y}: {m}");
        if x != y {
            non_self.extend_from_slice(&errs);
        }
        all.extend(errs);
    }
    let mean_all = 100.0 * all.iter().sum::<f64>() / all.len() as f64;
    let mean_ns = 100.0 * non_self.iter().sum::<f64>() / non_self.len() as f64;
    eprintln!(
        "synthetic: mean x100 {} (non-self {:?}), auc {}, auroc {:?}",
        report.mean_geodesic_error,
        report.mean_geodesic_error_non_self,
        report.auc,
        report.confidence_auroc
    );
    assert!((report.mean_geodesic_error - mean_all).abs() < 1e-9);
    assert!((report.mean_geodesic_error_non_self.expect("non-self") - mean_ns).abs() < 1e-9);
    assert_eq!(report.n_pairs, 9);
    assert_eq!(report.n_landmark_errors, all.len());
    assert_eq!(report.method, "index");
    assert_eq!(report.n_shapes_prepared, 3);
    assert_eq!(report.pck.len(), 40);
    assert!(report.auc > 0.0 && report.auc < 1.0);
    assert!(report.pck.windows(2).all(|w| w[0] <= w[1]));
    // Correct matches have confidence 1, most wrong ones less: AUROC close to 1.
    let auroc = report.confidence_auroc.expect("auroc");
    assert!(auroc > 0.9, "auroc {auroc}");
    assert_eq!(
        report
            .confidence_deciles
            .iter()
            .map(|d| d.count)
            .sum::<usize>(),
        all.len()
    );
    assert!(report.timings_ms.get("match").is_some());
    assert!(report.timings_ms.get("prepare.eigenbasis").is_some());
    assert!(report.seconds_per_pair > 0.0);

    // JSON round trip.
    let json = serde_json::to_string_pretty(&report).expect("json");
    let back: EvalReport = serde_json::from_str(&json).expect("parse back");
    assert_eq!(back, report);
    assert!(json.contains("\"source\": \"s1\""));
    std::fs::write(root.join("report.json"), &json).expect("write json");

    // Second run (first 4 pairs, progress bar on: hidden when stderr is not a terminal): every
    // target's rows come from the cache, same numbers.
    let again = run_evaluation(
        &set,
        Split::Test,
        Some(4),
        &IndexMatcher,
        &params(),
        &cache,
        true,
        &cancel,
    )
    .expect("evaluate again");
    assert_eq!(again.n_pairs, 4);
    assert_eq!(
        again.pairs[..],
        report.pairs[..4]
            .iter()
            .cloned()
            .map(|mut p| {
                p.timings_ms = again
                    .pairs
                    .iter()
                    .find(|q| q.source == p.source && q.target == p.target)
                    .expect("pair")
                    .timings_ms
                    .clone();
                p
            })
            .collect::<Vec<_>>()[..]
    );

    // A matcher without confidences: no AUROC, no deciles; all-to-vertex-0 errors.
    let constant = run_evaluation(
        &set,
        Split::Test,
        None,
        &ConstantMatcher(0),
        &params(),
        &cache,
        false,
        &cancel,
    )
    .expect("constant");
    assert_eq!(constant.confidence_auroc, None);
    assert!(constant.confidence_deciles.is_empty());
    assert!(constant.mean_geodesic_error > report.mean_geodesic_error);

    // PNG with both curves.
    let png = root.join("pck.png");
    write_pck_plot(
        &png,
        &[
            ("index", &report.pck_thresholds, &report.pck),
            ("constant", &constant.pck_thresholds, &constant.pck),
        ],
    )
    .expect("plot");
    let bytes = std::fs::read(&png).expect("read png");
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    assert!(bytes.len() > 1000);
    if let Ok(keep) = std::env::var("PDCMATCH_KEEP_PLOT") {
        std::fs::copy(&png, keep).expect("keep plot");
    }
    assert!(write_pck_plot(&png, &[("bad", &[0.0, 0.1], &[1.0])]).is_err());

    // Errors: wrong map length, cancellation.
    let e = run_evaluation(
        &set,
        Split::Test,
        Some(1),
        &ConstantMatcher(1),
        &params(),
        &cache,
        false,
        &cancel,
    )
    .expect_err("bad map");
    assert!(e.to_string().contains("entries"), "{e}");
    let cancelled = CancelFlag::new();
    cancelled.cancel();
    assert!(matches!(
        run_evaluation(
            &set,
            Split::Test,
            None,
            &IndexMatcher,
            &params(),
            &cache,
            false,
            &cancelled
        ),
        Err(EvalError::Cancelled)
    ));
    assert!(
        run_evaluation(
            &set,
            Split::Train,
            None,
            &IndexMatcher,
            &params(),
            &cache,
            false,
            &cancel
        )
        .is_err()
    );
    let _ = std::fs::remove_dir_all(&root);
}

/// Sends source vertex `i` to the target input vertex nearest to the position of `i`'s
/// first neighbour on the source (a one-ring slip), so every error is one edge's geodesic.
struct SlipMatcher;

impl Matcher for SlipMatcher {
    fn name(&self) -> &str {
        "slip"
    }
    fn match_shapes(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        _cancel: &CancelFlag,
    ) -> Result<MatchResult, MatchError> {
        let graph =
            EdgeGraph::new(&source.mesh).map_err(|e| MatchError::InvalidInput(e.to_string()))?;
        let tp = &target.mesh.positions;
        let map = (0..source.n_vertices())
            .map(|i| {
                let k = graph.neighbors(i).next().map_or(i, |(k, _)| k);
                let p = source.mesh.positions[k];
                let d = |j: usize| (0..3).map(|c| (tp[j][c] - p[c]).powi(2)).sum::<f64>();
                (0..tp.len())
                    .min_by(|&a, &b| d(a).total_cmp(&d(b)))
                    .unwrap_or(0) as u32
            })
            .collect();
        Ok(MatchResult {
            target_from_source: map,
            confidence: vec![1.0; source.n_vertices()],
            fmap_source_from_target: faer::Mat::zeros(0, 0),
            deformed_source: None,
            timings: Timings::new(),
            quality: None,
            components: None,
            method: "slip".into(),
            model: None,
            model_candidates: Vec::new(),
            feature_evidence: None,
        })
    }
}

#[test]
fn an_unwelded_target_is_scored_on_its_welded_surface() {
    let root = temp_dir("eval-unweld");
    let data = root.join("soup");
    std::fs::create_dir_all(data.join("off")).expect("mkdir");
    std::fs::create_dir_all(data.join("corres")).expect("mkdir");
    let sphere = icosphere(2, 1.0);
    let n = sphere.n_vertices();
    // The soup: three own vertices per face; vertex v's landmark is the first corner using it.
    let mut positions = Vec::new();
    let mut faces = Vec::new();
    let mut first_corner = vec![u32::MAX; n];
    for f in &sphere.faces {
        let base = positions.len() as u32;
        for (c, &v) in f.iter().enumerate() {
            positions.push(sphere.positions[v as usize]);
            if first_corner[v as usize] == u32::MAX {
                first_corner[v as usize] = base + c as u32;
            }
        }
        faces.push([base, base + 1, base + 2]);
    }
    let soup = TriMesh::new(positions, faces);
    std::fs::write(data.join("off/a.off"), write_off(&sphere)).expect("off");
    std::fs::write(data.join("off/b.off"), write_off(&soup)).expect("off");
    let vts: String = first_corner
        .iter()
        .map(|c| format!("{}\n", c + 1))
        .collect();
    std::fs::write(data.join("corres/b.vts"), vts).expect("vts");
    let set = BenchmarkSet::open(&data, None).expect("open");
    let report = run_evaluation(
        &set,
        Split::Test,
        None,
        &SlipMatcher,
        &params(),
        &DistanceCache::new(None),
        false,
        &CancelFlag::new(),
    )
    .expect("evaluate");
    // Independently: the mean edge length of the welded sphere, normalized (which edge each
    // vertex slips along depends on the vertex order, so compare means loosely).
    let graph = EdgeGraph::new(&normalize(&sphere).0).expect("graph");
    let (sum, count) = (0..n)
        .flat_map(|i| graph.neighbors(i).map(|(_, len)| len).collect::<Vec<_>>())
        .fold((0.0, 0usize), |(s, c), len| (s + len, c + 1));
    let edge = 100.0 * sum / count as f64;
    for pair in &report.pairs {
        // On the soup's own graph every slipped landmark would be unreachable (another
        // triangle); on the welded surface none is, and the error is one edge.
        assert_eq!(pair.unreachable_landmarks, 0, "{pair:?}");
        assert_eq!(pair.n_landmarks, n);
        assert!(
            (pair.mean_geodesic_error - edge).abs() < 0.15 * edge,
            "{} <- {}: {} vs edge {edge}",
            pair.target,
            pair.source,
            pair.mean_geodesic_error
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}
