//! Matching whole inputs: the method matches the main parts, every other source component is
//! carried into place, and the result indexes the caller's vertices and carries its verdict.
//!
//! Every front end (CLI, evaluation, service) calls [`match_inputs`], never
//! [`Matcher::match_shapes`] directly.
//!
//! **Carrying an island** (a source component other than the main part: an eyeball, a hat, a
//! stray triangle). Each of its vertices is anchored to the nearest source main-part vertex in
//! space; the anchors (grown along the main part's edges to at least [`MIN_ANCHORS`]) and where
//! the match sends them (the PDC deformation of the source, `deformed_source`, or the matched
//! target vertices when a method has none) give one weighted rigid motion (Kabsch, weights = the
//! anchors' confidences). The island moves with it and each of its vertices takes the nearest
//! target vertex of any component. Main-part vertices only ever match the target's main part,
//! so small target islands cannot capture them.
//!
//! **Confidence of a carried vertex** = (mean confidence of its island's anchors) x
//! `exp(-d^2 / (2 sigma^2))`, with `d` the distance from the carried position to the matched
//! target vertex and `sigma` twice the target's mean edge length: a carried vertex is never
//! more trusted than the surface it hangs on, and less the farther it lands from any target
//! surface. A vertex that no face uses gets its nearest main vertex's match and confidence 0.
//!
//! **Holes.** Filled holes' patch vertices ([`crate::mesh::holes`]) are matched like the
//! surface. A source patch vertex is not the caller's and is dropped; a match that lands on a
//! target patch vertex is read back on the rim vertex the patch vertex was sampled from, its
//! confidence times `exp(-d^2 / (2 sigma^2))` with `d` the distance between the two (the same
//! `sigma`): deep in a hole, the vertex has no counterpart on the target.
//!
//! Cost beyond the method: one kd-tree over the source main part and one over the target input
//! (`O(n log n)`), queries for the non-main vertices only, `O(n)` bookkeeping.

use faer::{Mat, Par};

use crate::cancel::CancelFlag;
use crate::knn::VertexGraph;
use crate::knn::nearest_neighbors_spatial;
use crate::matcher::{ComponentsMatched, MatchError, MatchResult, Matcher};
use crate::mesh::TriMesh;
use crate::mesh::components::UNREFERENCED;
use crate::mesh::rigid::RigidMotion;
use crate::mesh::vec3::dist;
use crate::pdc::calibration::ConfidenceWeights;
use crate::pdc::confidence::{VertexSignals, vertex_signals};
use crate::prepare::PreparedShape;
use crate::quality::{QualityWeights, pair_quality};

/// Fewest anchors of one island's rigid motion (3 would determine it; more average out noise).
pub const MIN_ANCHORS: usize = 16;

/// Matches `source` to `target` with `matcher` and returns a result over the caller's input
/// vertices (`[source.n_input_vertices()]`, values `< target.n_input_vertices()`), with the
/// pair-level quality and the components report filled in.
pub fn match_inputs(
    matcher: &dyn Matcher,
    source: &PreparedShape,
    target: &PreparedShape,
    cancel: &CancelFlag,
) -> Result<MatchResult, MatchError> {
    match_inputs_with_signals(matcher, source, target, cancel).map(|(result, _)| result)
}

/// [`match_inputs`] and the confidence signals of the source main part (`[n_s][N_SIGNALS]`,
/// main-part vertex order, [`crate::pdc::confidence::vertex_signals`]), for calibrating the
/// confidence weights on training pairs.
///
/// The method's confidences (the PDC posteriors) become calibrated confidences here
/// ([`ConfidenceWeights::with_features`] when the method reports feature evidence,
/// [`ConfidenceWeights::default`] otherwise); the pair quality is computed from the posteriors, as its
/// weights were fitted on them.
pub fn match_inputs_with_signals(
    matcher: &dyn Matcher,
    source: &PreparedShape,
    target: &PreparedShape,
    cancel: &CancelFlag,
) -> Result<(MatchResult, VertexSignals), MatchError> {
    let mut result = matcher.match_shapes(source, target, cancel)?;
    let quality = pair_quality(
        source,
        target,
        &result.target_from_source,
        &result.confidence,
        result.fmap_source_from_target.as_ref(),
        &QualityWeights::default(),
    );
    let signals = if result.confidence.len() == source.n_vertices() {
        let mut timings = std::mem::take(&mut result.timings);
        let signals = timings.time("confidence", || {
            vertex_signals(
                source,
                target,
                &result.target_from_source,
                &result.confidence,
                result.deformed_source.as_deref(),
                result.feature_evidence.as_ref(),
            )
        });
        result.timings = timings;
        let graph = VertexGraph::new(source.laplacian.symbolic());
        let weights = match result.feature_evidence {
            Some(_) => ConfidenceWeights::with_features(),
            None => ConfidenceWeights::default(),
        };
        let calibrated = weights.apply(&signals);
        for (i, (c, new)) in result.confidence.iter_mut().zip(calibrated).enumerate() {
            // A vertex that no face uses carries no surface: its match means nothing.
            *c = if graph.neighbors(i).next().is_some() {
                new
            } else {
                0.0
            };
        }
        signals
    } else {
        VertexSignals { rows: Vec::new() }
    };
    let unreferenced = source
        .report
        .unreferenced_vertices
        .min(source.n_surface_vertices());
    let mut report = ComponentsMatched {
        source_main_vertices: source.n_surface_vertices() - unreferenced,
        source_unreferenced_vertices: unreferenced,
        target_main_vertices: target.n_surface_vertices(),
        ..Default::default()
    };
    if source.parts.is_some() || target.parts.is_some() {
        let mut timings = std::mem::take(&mut result.timings);
        let expanded = timings.time("components", || expand(source, target, &result));
        result.timings = timings;
        let (map, confidence, deformed, counts) = expanded?;
        result.target_from_source = map;
        result.confidence = confidence;
        result.deformed_source = deformed;
        report = counts;
    }
    result.quality = Some(quality);
    result.components = Some(report);
    Ok((result, signals))
}

type Expanded = (Vec<u32>, Vec<f64>, Option<Vec<[f64; 3]>>, ComponentsMatched);

/// The main-part result `main` over the caller's input vertices of both sides.
fn expand(
    source: &PreparedShape,
    target: &PreparedShape,
    main: &MatchResult,
) -> Result<Expanded, MatchError> {
    let n_in = source.n_input_vertices();
    let n_main = source.n_vertices();
    let bad = |what: &str| MatchError::Numerical {
        stage: "components",
        message: format!("the method's result does not fit the main part: {what}"),
    };
    if main.target_from_source.len() != n_main || main.confidence.len() != n_main {
        return Err(bad("length"));
    }
    // Where the match sends each source main vertex, in the target's normalized frame.
    let sent: Vec<[f64; 3]> = match &main.deformed_source {
        Some(d) if d.len() == n_main => d.clone(),
        _ => main
            .target_from_source
            .iter()
            .map(|&j| {
                target
                    .mesh
                    .positions
                    .get(j as usize)
                    .copied()
                    .unwrap_or_default()
            })
            .collect(),
    };
    let mut map = vec![0u32; n_in];
    let mut confidence = vec![0.0; n_in];
    let mut deformed = vec![[0.0; 3]; n_in];
    let mut off_main = Vec::new();
    let target_input = target.input_mesh();
    let sigma = 2.0 * mean_edge_length(target_input).max(f64::MIN_POSITIVE);
    let mut into_holes = 0;
    // Vertices of the main part that no face uses (a one-surface input keeps them there).
    let graph = VertexGraph::new(source.laplacian.symbolic());
    let mut unreferenced_on_main = 0;
    for i in 0..n_in {
        match source.main_from_input(i) {
            Some(m) => {
                if graph.neighbors(m).next().is_none() {
                    unreferenced_on_main += 1;
                }
                let j = *main.target_from_source.get(m).ok_or_else(|| bad("index"))? as usize;
                let rim = target.input_from_main(j);
                map[i] = rim as u32;
                confidence[i] = main.confidence[m];
                deformed[i] = sent[m];
                if target.is_patch_vertex(j) {
                    into_holes += 1;
                    let d = dist(target.mesh.positions[j], target_input.positions[rim]);
                    confidence[i] *= (-d * d / (2.0 * sigma * sigma)).exp();
                }
            }
            None => off_main.push(i),
        }
    }
    let component_of = |i: usize| {
        source
            .parts
            .as_ref()
            .and_then(|p| p.component_of.get(i).copied())
            .unwrap_or(UNREFERENCED)
    };
    let mut counts = ComponentsMatched {
        source_main_vertices: n_in - off_main.len() - unreferenced_on_main,
        source_unreferenced_vertices: unreferenced_on_main,
        target_main_vertices: target.n_surface_vertices(),
        target_other_vertices: target
            .n_input_vertices()
            .saturating_sub(target.n_surface_vertices()),
        matched_into_target_holes: into_holes,
        ..Default::default()
    };
    if !off_main.is_empty() {
        let input = source.input_mesh();
        let anchor = nearest(&source.mesh.positions, &off_main, input)?;
        // Islands: off-main vertices grouped by component, in component order.
        let mut islands: std::collections::BTreeMap<u32, Vec<(usize, usize)>> =
            std::collections::BTreeMap::new();
        for (q, &i) in off_main.iter().enumerate() {
            islands
                .entry(component_of(i))
                .or_default()
                .push((i, anchor[q] as usize));
        }
        let mut carried: Vec<(usize, [f64; 3], f64)> = Vec::with_capacity(off_main.len());
        for (&component, members) in &islands {
            if component == UNREFERENCED {
                counts.source_unreferenced_vertices += members.len();
                for &(i, a) in members {
                    map[i] = target.input_from_main(main.target_from_source[a] as usize) as u32;
                    deformed[i] = sent[a];
                }
                continue;
            }
            counts.source_carried_components += 1;
            counts.source_carried_vertices += members.len();
            let anchors = grow_anchors(&graph, members.iter().map(|&(_, a)| a));
            let pairs: Vec<crate::mesh::rigid::PointPair> = anchors
                .iter()
                .map(|&a| (source.mesh.positions[a], sent[a], main.confidence[a]))
                .collect();
            let motion = RigidMotion::fit(&pairs);
            let trust = pairs.iter().map(|p| p.2).sum::<f64>() / pairs.len().max(1) as f64;
            for &(i, _) in members {
                carried.push((i, motion.apply(input.positions[i]), trust));
            }
        }
        let queries: Vec<usize> = (0..carried.len()).collect();
        let positions: Vec<[f64; 3]> = carried.iter().map(|c| c.1).collect();
        let to = nearest(
            &target_input.positions,
            &queries,
            &TriMesh::new(positions, vec![]),
        )?;
        for (&(i, p, trust), &j) in carried.iter().zip(&to) {
            let q = target_input.positions[j as usize];
            let d2 = (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f64>();
            map[i] = j;
            deformed[i] = p;
            confidence[i] = (trust * (-d2 / (2.0 * sigma * sigma)).exp()).clamp(0.0, 1.0);
        }
    }
    let deformed = main.deformed_source.is_some().then_some(deformed);
    Ok((map, confidence, deformed, counts))
}

/// For each `queries[q]` (an index into `from.positions`), the nearest of `points`.
fn nearest(points: &[[f64; 3]], queries: &[usize], from: &TriMesh) -> Result<Vec<u32>, MatchError> {
    let p = Mat::<f64>::from_fn(points.len(), 3, |r, c| points[r][c]);
    let q = Mat::<f64>::from_fn(queries.len(), 3, |r, c| from.positions[queries[r]][c]);
    nearest_neighbors_spatial(q.as_ref(), p.as_ref(), None, Par::Seq).map_err(|e| {
        MatchError::Numerical {
            stage: "components",
            message: e.to_string(),
        }
    })
}

/// The distinct `seeds`, grown breadth-first along `graph` until there are [`MIN_ANCHORS`] (or
/// the seeds' component is exhausted). Sorted, deterministic.
fn grow_anchors(graph: &VertexGraph<'_>, seeds: impl Iterator<Item = usize>) -> Vec<usize> {
    let mut set: Vec<usize> = seeds.collect();
    set.sort_unstable();
    set.dedup();
    let mut seen: std::collections::HashSet<usize> = set.iter().copied().collect();
    let mut frontier = set.clone();
    while set.len() < MIN_ANCHORS && !frontier.is_empty() {
        let mut next = Vec::new();
        for &v in &frontier {
            for u in graph.neighbors(v) {
                if seen.insert(u) {
                    next.push(u);
                }
            }
        }
        next.sort_unstable();
        set.extend(&next);
        frontier = next;
    }
    set.sort_unstable();
    set
}

/// Mean length of the faces' edges (each interior edge counted twice); 0 without faces.
fn mean_edge_length(mesh: &TriMesh) -> f64 {
    let (mut sum, mut count) = (0.0, 0usize);
    for f in &mesh.faces {
        for k in 0..3 {
            let (a, b) = (f[k] as usize, f[(k + 1) % 3] as usize);
            if let (Some(p), Some(q)) = (mesh.positions.get(a), mesh.positions.get(b)) {
                sum += (0..3).map(|c| (p[c] - q[c]).powi(2)).sum::<f64>().sqrt();
                count += 1;
            }
        }
    }
    if count > 0 { sum / count as f64 } else { 0.0 }
}
