//! Meshes of several connected components: the main part is matched as if the islands were not
//! there, islands are carried into place and matched in space, target islands never capture a
//! main-part match, and degenerate splits give typed errors instead of panics or NaN.

use faer::Par;
use pdcmatch::assemble::match_inputs;
use pdcmatch::cancel::CancelFlag;
use pdcmatch::matcher::Matcher;
use pdcmatch::mesh::{ReadInfo, TriMesh};
use pdcmatch::methods::{MatcherOptions, Method, matcher_for};
use pdcmatch::prepare::{PrepareError, PrepareParams, PreparedShape, prepare_mesh};
use pdcmatch::quality::{QualityWeights, pair_quality};
use pdcmatch::shapes;

fn params() -> PrepareParams {
    let mut p = PrepareParams::default();
    p.eigen.k = 20;
    p.k_descriptor = 20;
    p
}

fn prepare(m: &TriMesh) -> Result<PreparedShape, PrepareError> {
    prepare_mesh(
        m.clone(),
        &ReadInfo::default(),
        &params(),
        &CancelFlag::new(),
    )
}

fn matcher() -> Box<dyn Matcher> {
    matcher_for(Method::Axiomatic, &[], &MatcherOptions::default()).expect("axiomatic")
}

/// A bent, slightly asymmetric torus (no symmetric flips for the test to trip over).
fn body(bend: f64) -> TriMesh {
    let mut t = shapes::torus(30, 14, 1.0, 0.35);
    for p in &mut t.positions {
        p[0] *= 1.0 + 0.2 * p[1].max(0.0);
    }
    shapes::bend(&t, bend)
}

/// `mesh` with small spheres (radius `r`, 42 vertices) appended at `centres`, after it.
fn with_islands(mesh: &TriMesh, centres: &[[f64; 3]], r: f64) -> TriMesh {
    let mut m = mesh.clone();
    let ball = shapes::icosphere(1, r);
    for c in centres {
        let off = m.positions.len() as u32;
        m.positions.extend(
            ball.positions
                .iter()
                .map(|p| [p[0] + c[0], p[1] + c[1], p[2] + c[2]]),
        );
        m.faces
            .extend(ball.faces.iter().map(|f| f.map(|i| i + off)));
    }
    m
}

/// Two "eyeballs" just above the surface near vertex 0 and vertex 200 of `mesh`.
fn eyes(mesh: &TriMesh) -> Vec<[f64; 3]> {
    [0usize, 200]
        .iter()
        .map(|&v| {
            let p = mesh.positions[v];
            [p[0], p[1], p[2] + 0.45]
        })
        .collect()
}

fn run(source: &PreparedShape, target: &PreparedShape) -> pdcmatch::matcher::MatchResult {
    match_inputs(matcher().as_ref(), source, target, &CancelFlag::new()).expect("match")
}

#[test]
fn islands_leave_the_main_match_unchanged_and_are_carried() {
    let (src_body, tgt_body) = (body(0.3), body(0.6));
    let n_body = src_body.n_vertices();
    let clean = run(&prepare(&src_body).unwrap(), &prepare(&tgt_body).unwrap());

    let src = prepare(&with_islands(&src_body, &eyes(&src_body), 0.08)).unwrap();
    let tgt = prepare(&with_islands(&tgt_body, &eyes(&tgt_body), 0.08)).unwrap();
    assert_eq!(src.report.connected_components, 3);
    assert_eq!(src.report.components.len(), 3);
    assert!(src.report.components[0].main && src.report.components[0].area_share > 0.9);
    assert_eq!(src.n_vertices(), n_body);
    assert_eq!(src.n_input_vertices(), n_body + 84);

    let r = run(&src, &tgt);
    assert_eq!(r.target_from_source.len(), n_body + 84);
    // The main part is matched exactly as without islands.
    assert_eq!(r.target_from_source[..n_body], clean.target_from_source[..]);
    let components = r.components.expect("components report");
    assert_eq!(components.source_main_vertices, n_body);
    assert_eq!(components.source_carried_vertices, 84);
    assert_eq!(components.source_carried_components, 2);
    assert_eq!(components.target_other_vertices, 84);
    assert!(r.confidence.iter().all(|c| (0.0..=1.0).contains(c)));
    assert!(r.quality.expect("quality").score.is_finite());
    // Carried eyeballs land on the target's eyeballs (or at worst next to them).
    let tgt_parts = tgt.parts.as_ref().expect("target parts");
    let on_island = r.target_from_source[n_body..]
        .iter()
        .filter(|&&j| tgt_parts.component_of[j as usize] != 0)
        .count();
    assert!(
        on_island >= 70,
        "{on_island} of 84 carried vertices on target islands"
    );
}

#[test]
fn target_islands_never_capture_main_part_matches() {
    let (src_body, tgt_body) = (body(0.3), body(0.6));
    let src = prepare(&src_body).unwrap();
    // Islands right on the target surface, where main-part matches would otherwise land.
    let centres: Vec<[f64; 3]> = (0..40).map(|v| tgt_body.positions[v * 10]).collect();
    let tgt = prepare(&with_islands(&tgt_body, &centres, 0.05)).unwrap();
    let r = run(&src, &tgt);
    let parts = tgt.parts.as_ref().unwrap();
    assert!(
        r.target_from_source
            .iter()
            .all(|&j| parts.component_of[j as usize] == 0)
    );
    let clean = run(&src, &prepare(&tgt_body).unwrap());
    assert_eq!(r.target_from_source, clean.target_from_source);
}

#[test]
fn an_unwelded_copy_matches_like_the_welded_mesh() {
    let (src_body, tgt_body) = (body(0.3), body(0.6));
    let soup = TriMesh::new(
        src_body
            .faces
            .iter()
            .flat_map(|f| f.map(|i| src_body.positions[i as usize]))
            .collect(),
        (0..src_body.n_faces() as u32)
            .map(|f| [3 * f, 3 * f + 1, 3 * f + 2])
            .collect(),
    );
    let src = prepare(&soup).unwrap();
    assert_eq!(src.report.connected_components, 1);
    assert_eq!(src.n_vertices(), src_body.n_vertices());
    let tgt = prepare(&tgt_body).unwrap();
    let r = run(&src, &tgt);
    let clean = run(&prepare(&src_body).unwrap(), &tgt);
    // The welded main part lists vertices in order of first appearance, a permutation of the
    // original order, so the eigensolver's rounding differs: nearly every corner, not every.
    let same = r
        .target_from_source
        .iter()
        .enumerate()
        .filter(|&(corner, &j)| {
            j == clean.target_from_source[src_body.faces[corner / 3][corner % 3] as usize]
        })
        .count();
    assert!(
        same as f64 >= 0.9 * soup.n_vertices() as f64,
        "{same} of {} corners agree",
        soup.n_vertices()
    );
}

#[test]
fn many_single_triangle_islands_and_unreferenced_vertices() {
    let mut m = body(0.3);
    let n_body = m.n_vertices();
    for t in 0..200u32 {
        let x = 3.0 + 0.01 * f64::from(t);
        let base = m.positions.len() as u32;
        m.positions
            .extend([[x, 0.0, 0.0], [x + 0.005, 0.0, 0.0], [x, 0.005, 0.0]]);
        m.faces.push([base, base + 1, base + 2]);
    }
    m.positions.push([9.0, 9.0, 9.0]);
    let src = prepare(&m).unwrap();
    assert_eq!(src.report.connected_components, 201);
    assert_eq!(src.report.components.len(), 16);
    assert_eq!(src.report.components_not_listed, 185);
    let r = run(&src, &prepare(&body(0.6)).unwrap());
    assert_eq!(r.target_from_source.len(), m.n_vertices());
    assert!(
        r.confidence
            .iter()
            .all(|c| c.is_finite() && (0.0..=1.0).contains(c))
    );
    assert_eq!(*r.confidence.last().unwrap(), 0.0, "unreferenced vertex");
    let c = r.components.unwrap();
    assert_eq!(c.source_main_vertices, n_body);
    assert_eq!(c.source_carried_components, 200);
    assert_eq!(c.source_unreferenced_vertices, 1);
    // Far-away specks land far from any target surface: low confidence.
    assert!(r.confidence[n_body..n_body + 600].iter().all(|&c| c < 0.05));
}

#[test]
fn a_tiny_largest_component_is_a_typed_error() {
    let mut m = TriMesh::default();
    for t in 0..30u32 {
        let x = f64::from(t);
        m.positions
            .extend([[x, 0.0, 0.0], [x + 0.5, 0.0, 0.0], [x, 0.5, 0.0]]);
        m.faces.push([3 * t, 3 * t + 1, 3 * t + 2]);
    }
    match prepare(&m) {
        Err(PrepareError::MainPartTooSmall {
            main_vertices: 3,
            components: 30,
            requested: 20,
            ..
        }) => {}
        other => panic!("expected MainPartTooSmall, got {:?}", other.map(|_| ())),
    }
}

#[test]
fn quality_falls_as_the_map_is_scrambled() {
    let (src, tgt) = (prepare(&body(0.3)).unwrap(), prepare(&body(0.6)).unwrap());
    let good = run(&src, &tgt);
    let n = src.n_vertices();
    let mut previous = f64::INFINITY;
    for fraction in [0.0, 0.2, 0.5, 1.0] {
        // A deterministic scramble: every k-th vertex gets a far-off target vertex.
        let mut map = good.target_from_source.clone();
        let scrambled = (fraction * n as f64) as usize;
        for i in 0..scrambled {
            let v = (i * 7919) % n;
            map[v] = ((map[v] as usize + tgt.n_vertices() / 2 + i) % tgt.n_vertices()) as u32;
        }
        let fmap = pdcmatch::fmap::fmap_from_pointmap(
            &map,
            tgt.basis.evecs.as_ref().subcols(0, 20),
            src.basis.evecs_t_mass.as_ref().subrows(0, 20),
            Par::Seq,
        )
        .unwrap();
        let q = pair_quality(
            &src,
            &tgt,
            &map,
            &good.confidence,
            fmap.as_ref(),
            &QualityWeights::default(),
        );
        assert!(
            q.score < previous,
            "quality {} at {fraction} not below {previous}",
            q.score
        );
        previous = q.score;
    }
}

#[test]
fn half_the_faces_flipped_matches_like_the_clean_mesh() {
    let (src_body, tgt_body) = (body(0.3), body(0.6));
    let mut flipped = src_body.clone();
    for (f, t) in flipped.faces.iter_mut().enumerate() {
        if f % 2 == 0 {
            t.swap(1, 2);
        }
    }
    let src = prepare(&flipped).unwrap();
    assert_eq!(src.report.faces_reoriented, src_body.n_faces() / 2);
    let tgt = prepare(&tgt_body).unwrap();
    let clean = run(&prepare(&src_body).unwrap(), &tgt);
    assert_eq!(run(&src, &tgt).target_from_source, clean.target_from_source);
}

#[test]
fn rigid_motion_and_scale_of_either_input_leave_the_map_unchanged() {
    let (src_body, tgt_body) = (body(0.3), body(0.6));
    let tgt = prepare(&tgt_body).unwrap();
    let clean = run(&prepare(&src_body).unwrap(), &tgt);
    for scale in [0.01, 1.0, 100.0] {
        let moved = shapes::scaled(
            &shapes::rigid(&src_body, [0.3, -0.5, 0.8], 2.1, [5.0, -3.0, 40.0]),
            scale,
        );
        let r = run(&prepare(&moved).unwrap(), &tgt);
        let same = r
            .target_from_source
            .iter()
            .zip(&clean.target_from_source)
            .filter(|(a, b)| a == b)
            .count();
        // Intrinsic up to the eigensolver's rounding on other coordinates.
        assert!(
            same as f64 >= 0.95 * src_body.n_vertices() as f64,
            "scale {scale}: {same} of {} agree",
            src_body.n_vertices()
        );
    }
}
