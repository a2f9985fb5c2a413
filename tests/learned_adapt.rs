//! Test-time adaptation of the learned method (`--adapt N`): the steps lower the pair's loss,
//! every pair starts again from the shipped weights (the same pair twice gives the same map),
//! and the adapted map differs from the unadapted one. Runs on small synthetic shapes with
//! the embedded model, without ../shared.

use std::sync::Arc;

use pdcmatch::CancelFlag;
use pdcmatch::learned::registry::default_model;
use pdcmatch::learned::{AdaptParams, AdaptedMatcher, LearnedMatcher, LearnedParams};
use pdcmatch::matcher::{MatchError, Matcher};
use pdcmatch::mesh::ReadInfo;
use pdcmatch::methods::{MatcherOptions, adapted_matcher_for};
use pdcmatch::prepare::{PrepareParams, PreparedShape, prepare_mesh};
use pdcmatch::shapes;

/// A torus with a bump that breaks its symmetries, bent by `bend`. (The plain torus's repeated
/// eigenvalues make its features degenerate and the regularized fmaps ill-conditioned: its loss
/// starts at ~1e5 and Adam's first step takes it to ~1e7, a regime where whether six steps end
/// lower depends on rounding.)
fn torus(bend: f64) -> PreparedShape {
    let mut t = shapes::torus(30, 14, 1.0, 0.35);
    for p in &mut t.positions {
        let (x, y) = (p[0], p[1]);
        let bump = 0.25 * (-((x - 0.9).powi(2) + (y - 0.4).powi(2)) / 0.08).exp();
        p[2] += bend * x * x + bump + 0.05 * x * y;
    }
    let mut params = PrepareParams::default();
    // The embedded model diffuses with 128 eigenpairs.
    params.eigen.k = 130;
    prepare_mesh(t, &ReadInfo::default(), &params, &CancelFlag::new()).expect("prepare")
}

fn adapted(steps: usize) -> AdaptedMatcher {
    AdaptedMatcher::new(
        Arc::from(default_model().bytes),
        "<embedded>",
        "embedded",
        LearnedParams::default(),
        AdaptParams {
            steps,
            lr: 1e-3,
            sample: 0,
            seed: 7,
            w_dirichlet: 0.0,
        },
    )
    .expect("adapted matcher")
}

#[test]
fn adaptation_lowers_the_loss_and_restarts_from_the_weights_every_pair() {
    let (source, target) = (torus(0.0), torus(0.3));
    let m = adapted(6);
    assert_eq!(m.model(), "embedded+adapt6");
    let a = m
        .adapt_pair(&source, &target, &CancelFlag::new())
        .expect("adapt");
    assert_eq!(a.losses.len(), 6);
    assert!(a.losses.iter().all(|l| l.is_finite()));
    assert!(
        a.losses[5] < 0.75 * a.losses[0],
        "loss before the first and the last step: {:?}",
        a.losses
    );
    let first = m
        .match_shapes(&source, &target, &CancelFlag::new())
        .expect("match");
    let again = m
        .match_shapes(&source, &target, &CancelFlag::new())
        .expect("match");
    assert_eq!(first.target_from_source, again.target_from_source);
    assert_eq!(first.model.as_deref(), Some("embedded+adapt6"));
    assert!(first.timings.get("adapt").is_some_and(|ms| ms > 0.0));
    let plain = LearnedMatcher::embedded(LearnedParams::default())
        .expect("embedded")
        .match_shapes(&source, &target, &CancelFlag::new())
        .expect("match");
    assert_ne!(first.target_from_source, plain.target_from_source);
    assert!(first.confidence.iter().all(|c| (0.0..=1.0).contains(c)));
}

#[test]
fn zero_steps_is_the_plain_learned_map_and_cancel_stops_adaptation() {
    let (source, target) = (torus(0.0), torus(0.3));
    let zero = adapted(0)
        .match_shapes(&source, &target, &CancelFlag::new())
        .expect("match");
    let plain = LearnedMatcher::embedded(LearnedParams::default())
        .expect("embedded")
        .match_shapes(&source, &target, &CancelFlag::new())
        .expect("match");
    assert_eq!(zero.target_from_source, plain.target_from_source);
    let cancel = CancelFlag::new();
    cancel.cancel();
    assert!(matches!(
        adapted(3).match_shapes(&source, &target, &cancel),
        Err(MatchError::Cancelled)
    ));
    // The pipeline's constructor: the embedded model by default, a missing file is an error.
    let one_thread = MatcherOptions {
        threads: 1,
        ..Default::default()
    };
    let m = adapted_matcher_for(&[], &one_thread, AdaptParams::default()).expect("embedded");
    assert_eq!(m.name(), "learned");
    assert!(
        adapted_matcher_for(
            &["/nonexistent.safetensors".into()],
            &one_thread,
            AdaptParams::default()
        )
        .is_err()
    );
}
