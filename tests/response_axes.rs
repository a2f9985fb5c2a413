//! The one serialization of a match (`pdcmatch::response`): the functional map's axis order
//! is `[k_source][k_target]` and means what the docs say (it pulls target functions back to the
//! source through `target_from_source`), the optional arrays appear only when asked for, and
//! `PrepareParams::for_method` refuses a `k` below the method's minimum.

use pdcmatch::assemble::match_inputs;
use pdcmatch::cancel::CancelFlag;
use pdcmatch::mesh::ReadInfo;
use pdcmatch::methods::{MatcherError, MatcherOptions, Method, matcher_for};
use pdcmatch::prepare::{PrepareParams, prepare_mesh};
use pdcmatch::response::{Include, MatchResponse};
use pdcmatch::shapes;
use pdcmatch::timing::Timings;

#[test]
fn fmap_rows_are_source_coefficients_and_pull_target_functions_back() {
    let matcher = matcher_for(Method::Axiomatic, &[], &MatcherOptions::default()).unwrap();
    let params = PrepareParams::for_method(matcher.as_ref(), 16, 1).unwrap();
    let base = shapes::torus(24, 12, 1.0, 0.4);
    let prep = |m| prepare_mesh(m, &ReadInfo::default(), &params, &CancelFlag::new()).unwrap();
    // Different vertex counts, so a transposed map could not have the documented shape.
    let source = prep(shapes::bend(&base, 0.2));
    let target = prep(shapes::subdivide_midpoint(&shapes::bend(&base, 0.5)));
    let result = match_inputs(matcher.as_ref(), &source, &target, &CancelFlag::new()).unwrap();
    let map = result.target_from_source.clone();
    let c = result.fmap_source_from_target.clone();
    let response = MatchResponse::new(&source, &target, result, Include::all(), 16, Timings::new());
    let json = serde_json::to_value(&response).unwrap();
    let rows = json["fmap_source_from_target"].as_array().unwrap();
    assert_eq!((rows.len(), rows[0].as_array().unwrap().len()), (16, 16));
    for (r, row) in rows.iter().enumerate() {
        for (q, v) in row.as_array().unwrap().iter().enumerate() {
            assert_eq!(v.as_f64().unwrap(), c[(r, q)]);
        }
    }
    // Meaning: for g = target eigenfunction q, pulled back through the map, its source
    // coefficients are column q of C (Phi_s^+ g[target_from_source]).
    let (phi_t, pinv_s) = (&target.basis.evecs, &source.basis.evecs_t_mass);
    for q in [0, 3, 9] {
        for r in [0, 2, 7] {
            let pulled: f64 = (0..source.n_vertices())
                .map(|i| pinv_s[(r, i)] * phi_t[(map[i] as usize, q)])
                .sum();
            assert!((pulled - c[(r, q)]).abs() < 1e-9, "C[{r},{q}]");
        }
    }
    assert_eq!(json["n_source"], source.n_vertices());
    assert_eq!(json["n_target"], target.n_vertices());
    assert_eq!(
        json["deformed_source"].as_array().unwrap().len(),
        source.n_vertices()
    );
    assert!(json.get("cache").is_none(), "the CLI has no cache report");

    let lean = MatchResponse::new(
        &source,
        &target,
        match_inputs(matcher.as_ref(), &source, &target, &CancelFlag::new()).unwrap(),
        Include::default(),
        16,
        Timings::new(),
    );
    let lean = serde_json::to_value(&lean).unwrap();
    assert!(lean.get("fmap_source_from_target").is_none());
    assert!(lean.get("deformed_source").is_none());
    assert_eq!(
        lean["target_from_source"].as_array().unwrap().len(),
        source.n_vertices()
    );
}

#[test]
fn prepare_params_follow_the_method() {
    let axiomatic = matcher_for(Method::Axiomatic, &[], &MatcherOptions::default()).unwrap();
    let p = PrepareParams::for_method(axiomatic.as_ref(), 50, 2).unwrap();
    assert_eq!((p.eigen.k, p.eigen.threads, p.k_descriptor), (50, 2, 50));
    let p = PrepareParams::for_method(axiomatic.as_ref(), 200, 0).unwrap();
    assert_eq!(p.k_descriptor, 128);
    let learned = matcher_for(Method::Learned, &[], &MatcherOptions::default()).unwrap();
    let err = PrepareParams::for_method(learned.as_ref(), 50, 1).unwrap_err();
    assert!(matches!(
        err,
        MatcherError::TooFewEigenpairs {
            needed: 128,
            k: 50,
            ..
        }
    ));
    assert!(err.to_string().contains("--k"), "{err}");
}
