//! Configuration and input errors of the learned method are typed errors, never panics; a
//! randomly initialized network exercises the whole matcher without ../shared.
mod common;

use std::path::PathBuf;

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use pdcmatch::CancelFlag;
use pdcmatch::features::{DiffusionNet, DiffusionNetConfig, InputKind};
use pdcmatch::learned::{Branch, LearnedError, LearnedMatcher, LearnedParams};
use pdcmatch::matcher::{MatchError, Matcher};
use pdcmatch::mesh::ReadInfo;
use pdcmatch::methods::{MatcherError, MatcherOptions, Method, matcher_for};

const ONE_THREAD: MatcherOptions = MatcherOptions {
    refine: None,
    zoomout: None,
    zoomout_from: None,
    zoomout_search: None,
    threads: 1,
    feature_cache_bytes: None,
    model: pdcmatch::learned::registry::ModelChoice::Default,
    orientation: None,
};
use pdcmatch::prepare::{PrepareParams, PreparedShape, prepare_mesh};
use pdcmatch::shapes;

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pdcmatch-learned-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir.join(name)
}

/// Random (PyTorch-init) weights with `in_channels` inputs, saved as safetensors.
fn random_weights(in_channels: usize, name: &str) -> PathBuf {
    let vm = VarMap::new();
    let cfg = DiffusionNetConfig::pdcmatch(in_channels);
    DiffusionNet::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), &cfg).expect("net");
    let path = temp(name);
    vm.save(&path).expect("save");
    path
}

fn sphere(k: usize, gradients: bool) -> PreparedShape {
    let mut p = PrepareParams::default();
    p.eigen.k = k;
    p.gradients = gradients;
    prepare_mesh(
        shapes::icosphere(3, 1.0),
        &ReadInfo::default(),
        &p,
        &CancelFlag::new(),
    )
    .expect("prepare")
}

#[test]
fn learned_without_weights_is_the_embedded_model_and_axiomatic_rejects_weights() {
    let embedded = matcher_for(Method::Learned, &[], &ONE_THREAD).expect("embedded model");
    assert_eq!(embedded.name(), "learned");
    assert_eq!(Method::default(), Method::Learned);
    assert!(matches!(
        matcher_for(
            Method::Axiomatic,
            &[PathBuf::from("w.safetensors")],
            &ONE_THREAD
        ),
        Err(MatcherError::UnexpectedWeights(_))
    ));
    assert!(matcher_for(Method::Axiomatic, &[], &ONE_THREAD).is_ok());
    // The learned method's ZoomOut switch does not apply to axiomatic (whose ZoomOut is not
    // optional): a typed error instead of a silently ignored flag.
    let no_zoomout = MatcherOptions {
        zoomout: Some(false),
        ..ONE_THREAD
    };
    assert!(matches!(
        matcher_for(Method::Axiomatic, &[], &no_zoomout),
        Err(MatcherError::NotApplicable { .. })
    ));
    assert!(matcher_for(Method::Learned, &[], &no_zoomout).is_ok());
    let start_80 = MatcherOptions {
        zoomout_from: Some(80),
        ..ONE_THREAD
    };
    assert!(matches!(
        matcher_for(Method::Axiomatic, &[], &start_80),
        Err(MatcherError::NotApplicable { .. })
    ));
}

#[test]
fn missing_and_malformed_weights_are_typed_errors() {
    let missing = temp("does-not-exist.safetensors");
    assert!(matches!(
        matcher_for(
            Method::Learned,
            std::slice::from_ref(&missing),
            &MatcherOptions {
                refine: Some(false),
                ..ONE_THREAD
            },
        ),
        Err(MatcherError::Learned(LearnedError::Io { .. }))
    ));
    let garbage = temp("garbage.safetensors");
    std::fs::write(&garbage, b"\xff\xff\xff\xff not a safetensors file").expect("write");
    let e = LearnedMatcher::from_safetensors(&garbage, LearnedParams::default());
    assert!(matches!(e, Err(LearnedError::Weights(_))), "{e:?}");
    // A valid safetensors file with the wrong tensors.
    let vm = VarMap::new();
    vm.get(
        (2, 2),
        "unrelated",
        candle_nn::Init::Const(0.0),
        DType::F32,
        &Device::Cpu,
    )
    .expect("var");
    let wrong = temp("wrong-keys.safetensors");
    vm.save(&wrong).expect("save");
    let e = LearnedMatcher::from_safetensors(&wrong, LearnedParams::default());
    assert!(matches!(e, Err(LearnedError::Weights(_))), "{e:?}");
}

#[test]
fn input_kind_contradicting_the_weights_is_rejected() {
    let xyz = random_weights(3, "xyz.safetensors");
    let e = LearnedMatcher::from_safetensors(
        &xyz,
        LearnedParams {
            input: Some(InputKind::Wks),
            ..Default::default()
        },
    );
    assert!(
        matches!(e, Err(LearnedError::InputMismatch { in_channels: 3, .. })),
        "{e:?}"
    );
    let auto = LearnedMatcher::from_safetensors(&xyz, LearnedParams::default()).expect("auto");
    assert_eq!(auto.input(), InputKind::Xyz);
    assert_eq!(auto.branch(), Branch::NonIsometric);

    let wks = random_weights(128, "wks.safetensors");
    let e = LearnedMatcher::from_safetensors(
        &wks,
        LearnedParams {
            input: Some(InputKind::Xyz),
            ..Default::default()
        },
    );
    assert!(
        matches!(
            e,
            Err(LearnedError::InputMismatch {
                in_channels: 128,
                ..
            })
        ),
        "{e:?}"
    );

    // The reference's SMAL checkpoint (xyz input) forced onto the WKS path.
    if let Some(shared) = common::shared_dir("input_kind_contradicting_the_weights_is_rejected") {
        let smal = shared.join("reference/weights/pdcmatch_smal.safetensors");
        let e = LearnedMatcher::from_safetensors(
            &smal,
            LearnedParams {
                input: Some(InputKind::Wks),
                ..Default::default()
            },
        );
        assert!(
            matches!(e, Err(LearnedError::InputMismatch { in_channels: 3, .. })),
            "{e:?}"
        );
    }
}

#[test]
fn random_network_matches_both_branches_and_bad_inputs_are_typed() {
    let wks = random_weights(128, "wks-run.safetensors");
    let m = LearnedMatcher::from_safetensors(
        &wks,
        LearnedParams {
            refine: true,
            ..Default::default()
        },
    )
    .expect("weights");
    assert!(m.model().starts_with("wks-run-") && m.model().len() == "wks-run-".len() + 12);
    // Too few eigenpairs for the network (it diffuses with 128): a typed error.
    let small = sphere(40, true);
    assert!(matches!(
        m.match_shapes(&small, &small, &CancelFlag::new()),
        Err(MatchError::InvalidInput(_))
    ));
    let (s, t) = (sphere(140, true), sphere(140, true));
    let r = m.match_shapes(&s, &t, &CancelFlag::new()).expect("match");
    assert_eq!(r.target_from_source.len(), s.n_vertices());
    assert_eq!(r.method, "learned");
    assert_eq!(r.model.as_deref(), Some(m.model()));
    assert_eq!(r.fmap_source_from_target.shape(), (140, 140));
    for stage in [
        "features_source",
        "features_target",
        "similarity",
        "fmap",
        "pointmap",
        "zoomout",
        "pdc_refine",
    ] {
        assert!(r.timings.get(stage).is_some(), "stage {stage}");
    }
    // The features' second opinion, for the calibrated confidence: one entry per source
    // vertex, a target vertex each, a similarity gap that is never negative beyond rounding.
    let evidence = r
        .feature_evidence
        .as_ref()
        .expect("learned reports feature evidence");
    assert_eq!(evidence.feature_target_from_source.len(), s.n_vertices());
    assert_eq!(evidence.score_gap.len(), s.n_vertices());
    assert!(
        evidence
            .feature_target_from_source
            .iter()
            .all(|&j| (j as usize) < t.n_vertices())
    );
    assert!(
        evidence
            .score_gap
            .iter()
            .all(|&g| g > -1e-9 && g <= 2.0 + 1e-9)
    );

    let xyz = random_weights(3, "xyz-run.safetensors");
    let mx = LearnedMatcher::from_safetensors(&xyz, LearnedParams::default()).expect("xyz");
    let r = mx
        .match_shapes(&s, &t, &CancelFlag::new())
        .expect("xyz match");
    assert_eq!(r.target_from_source.len(), s.n_vertices());
    // The ZoomOut belongs to the isometric branch only.
    assert!(r.timings.get("zoomout").is_none());

    // No gradient operators: DiffusionNet cannot run.
    let bare = sphere(140, false);
    assert!(matches!(
        m.match_shapes(&bare, &t, &CancelFlag::new()),
        Err(MatchError::InvalidInput(_))
    ));
    // Cancellation.
    let c = CancelFlag::new();
    c.cancel();
    assert!(matches!(
        m.match_shapes(&s, &t, &c),
        Err(MatchError::Cancelled)
    ));
}

#[test]
fn a_server_computing_fewer_eigenpairs_than_the_network_needs_refuses_to_start() {
    let m: std::sync::Arc<dyn Matcher> =
        std::sync::Arc::from(matcher_for(Method::Learned, &[], &ONE_THREAD).expect("embedded"));
    assert_eq!(m.min_eigenpairs(), 128);
    let small = pdcmatch::server::ServerConfig {
        k: 80,
        ..pdcmatch::server::ServerConfig::default()
    };
    let e = pdcmatch::server::AppState::new(small, m.clone())
        .err()
        .expect("refused");
    assert!(e.to_string().contains("at least 128 eigenpairs"), "{e}");
    let enough = pdcmatch::server::ServerConfig {
        k: 128,
        max_k: 300,
        ..pdcmatch::server::ServerConfig::default()
    };
    assert!(pdcmatch::server::AppState::new(enough, m).is_ok());
}

#[test]
fn an_ensemble_averages_its_members_and_refuses_mismatched_ones() {
    let a = random_weights(128, "ens-a.safetensors");
    let b = random_weights(128, "ens-b.safetensors");
    let one = MatcherOptions {
        refine: Some(false),
        ..ONE_THREAD
    };
    assert_ne!(
        std::fs::read(&a).expect("a"),
        std::fs::read(&b).expect("b"),
        "two random initializations are equal"
    );
    // Not a shape and itself: that pair's map is the identity whatever the features.
    let s = sphere(140, true);
    let mut p = PrepareParams::default();
    p.eigen.k = 140;
    let t = prepare_mesh(
        shapes::bend(&shapes::icosphere(3, 1.0), 0.4),
        &ReadInfo::default(),
        &p,
        &CancelFlag::new(),
    )
    .expect("prepare");
    let run = |files: &[PathBuf]| {
        matcher_for(Method::Learned, files, &one)
            .expect("weights")
            .match_shapes(&s, &t, &CancelFlag::new())
            .expect("match")
    };
    let single = run(std::slice::from_ref(&a));
    // A member twice: the concatenated rows, each half scaled by 1/sqrt(2), have the same
    // inner products as the member's own, so the map is the single model's.
    let twice = run(&[a.clone(), a.clone()]);
    let same = single
        .target_from_source
        .iter()
        .zip(&twice.target_from_source)
        .filter(|(x, y)| x == y)
        .count();
    assert!(
        same * 100 >= 99 * s.n_vertices(),
        "{same} of {} equal",
        s.n_vertices()
    );
    let pair = run(&[a.clone(), b.clone()]);
    let model = pair.model.expect("model id");
    let ids: Vec<&str> = model.split('+').collect();
    assert_eq!(ids.len(), 2, "{model}");
    assert!(ids[0].starts_with("ens-a-") && ids[1].starts_with("ens-b-"));
    let differs = single
        .target_from_source
        .iter()
        .zip(&pair.target_from_source)
        .filter(|(x, y)| x != y)
        .count();
    assert!(differs > 0, "a second random member changed nothing");

    let xyz = random_weights(3, "ens-xyz.safetensors");
    let e = LearnedMatcher::from_safetensors_files(&[a.clone(), xyz], LearnedParams::default());
    assert!(
        matches!(
            e,
            Err(LearnedError::EnsembleMismatch {
                in_channels: 3,
                first_in: 128,
                ..
            })
        ),
        "{e:?}"
    );
    assert!(matches!(
        pdcmatch::methods::adapted_matcher_for(
            &[a, b],
            &ONE_THREAD,
            pdcmatch::learned::AdaptParams::default()
        ),
        Err(MatcherError::NotApplicable { .. })
    ));
}

/// The quality gate refines a map only below its threshold and never returns a map of lower
/// quality than the unrefined one.
#[test]
fn quality_gated_refinement_keeps_the_better_map() {
    let wks = random_weights(128, "gate-run.safetensors");
    let (s, t) = (sphere(140, true), sphere(140, true));
    let matcher = |gate: Option<f64>| {
        LearnedMatcher::from_safetensors(
            &wks,
            LearnedParams {
                refine_below_quality: gate,
                ..Default::default()
            },
        )
        .expect("weights")
    };
    let quality = |r: &pdcmatch::matcher::MatchResult| {
        pdcmatch::quality::pair_quality(
            &s,
            &t,
            &r.target_from_source,
            &r.confidence,
            r.fmap_source_from_target.as_ref(),
            &pdcmatch::quality::QualityWeights::default(),
        )
        .score
    };
    let plain = matcher(None)
        .match_shapes(&s, &t, &CancelFlag::new())
        .unwrap();
    // Without refinement the EM only scores the map: `confidence_em`, not `pdc_refine`.
    assert!(plain.timings.get("confidence_em").is_some());
    assert!(plain.timings.get("pdc_refine").is_none());
    assert!(plain.timings.get("pdc_refine_gated").is_none());
    // A threshold above every score always tries the refinement.
    let gated = matcher(Some(1.01))
        .match_shapes(&s, &t, &CancelFlag::new())
        .unwrap();
    assert!(gated.timings.get("pdc_refine_gated").is_some());
    assert!(quality(&gated) >= quality(&plain));
    // A threshold below every score never does, and changes nothing.
    let never = matcher(Some(-1.0))
        .match_shapes(&s, &t, &CancelFlag::new())
        .unwrap();
    assert!(never.timings.get("pdc_refine_gated").is_none());
    assert_eq!(never.target_from_source, plain.target_from_source);
    // The first look (what `model: auto` compares) stops before the gate and says so; below
    // every threshold it is the full match.
    let look = matcher(Some(1.01))
        .first_look(&s, &t, &CancelFlag::new())
        .unwrap();
    assert!(!look.complete);
    assert!(look.result.timings.get("pdc_refine_gated").is_none());
    assert_eq!(look.result.target_from_source, plain.target_from_source);
    let look = matcher(Some(-1.0))
        .first_look(&s, &t, &CancelFlag::new())
        .unwrap();
    assert!(look.complete);
    assert_eq!(look.result.target_from_source, plain.target_from_source);
}

/// A pair with a filled hole is always refined (the spectral steps can swap a region around a
/// patch while the quality stays high); `refine_patched: false` leaves it to the quality gate.
#[test]
fn pairs_with_a_filled_hole_are_refined() {
    let wks = random_weights(128, "patched-run.safetensors");
    let mut p = PrepareParams::default();
    p.eigen.k = 140;
    // Drop the faces around vertex 0: a one-ring hole that preparation fills.
    let mut holed = shapes::icosphere(3, 1.0);
    holed.faces.retain(|f| !f.contains(&0));
    let holed = prepare_mesh(holed, &ReadInfo::default(), &p, &CancelFlag::new()).expect("holed");
    assert!(holed.n_patch_vertices() > 0, "the hole was filled");
    let closed = sphere(140, true);
    let matcher = |refine_patched: bool| {
        LearnedMatcher::from_safetensors(
            &wks,
            LearnedParams {
                refine_patched,
                // No quality gate, so that only the patch rule can refine.
                refine_below_quality: None,
                ..Default::default()
            },
        )
        .expect("weights")
    };
    let refined = |m: &LearnedMatcher, s: &PreparedShape, t: &PreparedShape| {
        let r = m.match_shapes(s, t, &CancelFlag::new()).expect("match");
        assert_eq!(r.target_from_source.len(), s.n_vertices());
        r.timings.get("pdc_refine").is_some()
    };
    let on = matcher(true);
    assert!(refined(&on, &holed, &closed));
    assert!(refined(&on, &closed, &holed));
    assert!(
        !refined(&on, &closed, &closed),
        "closed pairs are not refined"
    );
    assert!(!refined(&matcher(false), &holed, &closed));
}
