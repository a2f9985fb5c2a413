//! PDC refinement at inference on a synthetic pair with known truth (a bent torus and its
//! straight copy, same vertex order): it repairs scrambled matches, `rematch_below` leaves the
//! matches the deformation explains alone, and descriptors join the re-matching space.

use faer::Mat;
use faer::Par;
use pdcmatch::CancelFlag;
use pdcmatch::mesh::ReadInfo;
use pdcmatch::pdc::PdcError;
use pdcmatch::pdc::refine::{Descriptors, RefineParams, WarmStart, pdc_refine};
use pdcmatch::prepare::{PrepareParams, PreparedShape, prepare_mesh};
use pdcmatch::shapes;
use pdcmatch::stats::auroc;

fn prepared(bend: f64) -> PreparedShape {
    let mut t = shapes::torus(40, 16, 1.0, 0.35);
    for p in &mut t.positions {
        let (x, z) = (p[0], p[2]);
        p[2] = z + bend * x * x;
    }
    let mut params = PrepareParams::default();
    params.eigen.k = 60;
    prepare_mesh(t, &ReadInfo::default(), &params, &CancelFlag::new()).expect("prepare")
}

/// The identity map with a seeded quarter of its entries sent to unrelated vertices.
fn scrambled(n: usize) -> (Vec<u32>, Vec<bool>) {
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut map: Vec<u32> = (0..n as u32).collect();
    let mut wrong = vec![false; n];
    for i in 0..n {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        if state.is_multiple_of(4) {
            map[i] = ((i + n / 2 + (state >> 8) as usize % 97) % n) as u32;
            wrong[i] = true;
        }
    }
    (map, wrong)
}

fn n_wrong(map: &[u32]) -> usize {
    map.iter()
        .enumerate()
        .filter(|&(i, &j)| j as usize != i)
        .count()
}

fn params() -> RefineParams {
    RefineParams {
        k_deform: 30,
        k_embed: 30,
        ..RefineParams::default()
    }
}

#[test]
fn refinement_repairs_scrambled_matches() {
    let (src, tgt) = (prepared(0.0), prepared(0.25));
    let (start, _) = scrambled(src.n_vertices());
    let before = n_wrong(&start);
    let out = pdc_refine(
        &src,
        &tgt,
        &start,
        None,
        &params(),
        Par::Seq,
        &CancelFlag::new(),
    )
    .expect("refine");
    let after = n_wrong(&out.target_from_source);
    assert!(before > src.n_vertices() / 5, "{before}");
    assert!(after * 10 < before, "wrong matches {before} -> {after}");
    assert!(out.confidence.iter().all(|c| (0.0..=1.0).contains(c)));
}

/// A warm-started final EM changes no match (it only scores the final map), lands on the cold
/// EM's confidences, and flags wrong matches. Warm starts in every round still repair the map.
#[test]
fn warm_starts_keep_the_map_and_the_confidences_meaningful() {
    let (src, tgt) = (prepared(0.0), prepared(0.25));
    let (start, wrong) = scrambled(src.n_vertices());
    let run = |warm_start: WarmStart| {
        let p = RefineParams {
            warm_start,
            ..params()
        };
        pdc_refine(&src, &tgt, &start, None, &p, Par::Seq, &CancelFlag::new()).expect("refine")
    };
    let (off, fin, every) = (
        run(WarmStart::Off),
        run(WarmStart::Final),
        run(WarmStart::EveryRound),
    );
    assert_eq!(fin.target_from_source, off.target_from_source);
    assert_eq!(fin.changed_fraction, off.changed_fraction);
    let max_diff = off
        .confidence
        .iter()
        .zip(&fin.confidence)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    eprintln!(
        "final EM passes: cold {}, warm {}; max confidence difference {max_diff:.3e}",
        off.em_passes, fin.em_passes
    );
    // The warm final EM lands on the cold one's fixed point (here 1.5e-7 apart, 3 passes
    // instead of 18).
    assert!(fin.em_passes < off.em_passes);
    assert!(max_diff < 1e-3, "confidences differ by up to {max_diff}");
    // Refinement repairs every match here, so score a map that stays wrong: one round that
    // re-matches nothing (threshold 0) keeps the scrambled map, and the warm final EM's
    // confidences must still rank its scrambled matches low.
    let kept = pdc_refine(
        &src,
        &tgt,
        &start,
        None,
        &RefineParams {
            warm_start: WarmStart::Final,
            max_rounds: 1,
            rematch_below: Some(0.0),
            ..params()
        },
        Par::Seq,
        &CancelFlag::new(),
    )
    .expect("refine");
    assert_eq!(kept.target_from_source, start);
    let correct: Vec<bool> = (0..start.len()).map(|i| !wrong[i]).collect();
    let auc = auroc(&kept.confidence, &correct);
    eprintln!("warm final EM on the scrambled map: AUROC {auc:.4}");
    assert!(
        auc > 0.9,
        "AUROC of warm-start confidences on the scrambled map {auc}"
    );
    assert!(n_wrong(&every.target_from_source) * 10 < n_wrong(&start));
}

#[test]
fn rematch_below_keeps_explained_matches_and_repairs_the_rest() {
    let (src, tgt) = (prepared(0.0), prepared(0.25));
    let (start, wrong) = scrambled(src.n_vertices());
    let with_threshold = |t: f64| {
        let p = RefineParams {
            rematch_below: Some(t),
            ..params()
        };
        pdc_refine(&src, &tgt, &start, None, &p, Par::Seq, &CancelFlag::new()).expect("refine")
    };
    // Threshold 0: no posterior is below it, so nothing may change.
    let out = with_threshold(0.0);
    assert_eq!(out.target_from_source, start);
    assert_eq!(out.changed_fraction, vec![0.0]);
    // Threshold 0.5: the scrambled matches are outliers, re-matched; correct ones stay.
    let out = with_threshold(0.5);
    let broken = (0..start.len())
        .filter(|&i| !wrong[i] && out.target_from_source[i] as usize != i)
        .count();
    assert_eq!(broken, 0, "correct matches that were moved");
    let after = n_wrong(&out.target_from_source);
    assert!(
        after * 10 < n_wrong(&start),
        "{} -> {after}",
        n_wrong(&start)
    );
}

#[test]
fn exact_descriptors_dominate_when_weighted_heavily() {
    let (src, tgt) = (prepared(0.0), prepared(0.25));
    let (start, _) = scrambled(src.n_vertices());
    // Per-vertex descriptors that identify each vertex: the straight torus' positions, on both.
    let d = Mat::from_fn(src.n_vertices(), 3, |i, c| src.mesh.positions[i][c]);
    let heavy = RefineParams {
        descriptor_weight: 1e4,
        ..params()
    };
    let descriptors = Descriptors {
        source: d.as_ref(),
        target: d.as_ref(),
    };
    let out = pdc_refine(
        &src,
        &tgt,
        &start,
        Some(descriptors),
        &heavy,
        Par::Seq,
        &CancelFlag::new(),
    )
    .expect("refine");
    assert_eq!(n_wrong(&out.target_from_source), 0);
}

#[test]
fn mismatched_descriptors_are_a_typed_error() {
    let (src, tgt) = (prepared(0.0), prepared(0.25));
    let start: Vec<u32> = (0..src.n_vertices() as u32).collect();
    let short = Mat::<f64>::zeros(src.n_vertices() - 1, 4);
    let full = Mat::<f64>::zeros(tgt.n_vertices(), 4);
    let e = pdc_refine(
        &src,
        &tgt,
        &start,
        Some(Descriptors {
            source: short.as_ref(),
            target: full.as_ref(),
        }),
        &params(),
        Par::Seq,
        &CancelFlag::new(),
    );
    assert!(matches!(e, Err(PdcError::ShapeMismatch(_))), "{e:?}");
}
