//! Calibrated per-vertex confidence: the probability that a source vertex's match lies within
//! [`CONFIDENCE_RADIUS`] (geodesic, unit-area target) of its true counterpart.
//!
//! The PDC posterior alone says whether a match agrees with one smooth deformation. Wrong
//! matches also show in cheap signals the match already has, which the posterior does not see:
//! the residual between the deformed source and its matched target point, how much the map
//! stretches or tears the source's edges, whether many source vertices collapse onto one
//! target region, how good the pair's map is as a whole (a vertex of a bad map is rarely
//! right), whether a vertex and its match have the same WKS descriptor, how far out on a limb
//! the vertex is (tips of hands and feet are where maps slip), and, for a method with learned
//! features ([`FeatureEvidence`]), how far the match lies from the features' own nearest and
//! how much less similar it is. Wrong matches come in
//! patches (a slipped hand, a flipped region), so local signals are also averaged over a
//! neighbourhood of [`SMOOTH_ROUNDS`] (and [`WIDE_ROUNDS`]) edge rings. A signal whose weight
//! is 0 is still computed (it is cheap), so the fitting script sees every candidate.
//!
//! [`vertex_signals`] computes the signals (`[n_s][N_SIGNALS]`);
//! [`super::calibration::ConfidenceWeights::apply`] combines them as
//! `sigmoid(w0 + sum w_k s_k)` with weights fitted by logistic regression on **training**
//! shapes only (`scripts/fit_confidence.py`; `docs/experiments.md`, "Per-vertex confidence").
//!
//! Cost: `O(WIDE_ROUNDS (nnz(L_s) + nnz(L_t)) + (n_s + n_t) (d_wks + EXTREMITY_K))`, no
//! nearest-neighbour search.

use crate::knn::VertexGraph;
use crate::mesh::vec3::dist as distance;
use crate::prepare::PreparedShape;

/// Geodesic radius (unit-area target) within which a match counts as right for the
/// calibration: the evaluation harness's "landmark error below 0.05".
pub const CONFIDENCE_RADIUS: f64 = 0.05;

/// Rounds of neighbour averaging of the smoothed signals (each round reaches one ring further).
pub const SMOOTH_ROUNDS: usize = 8;

/// Rounds of the wide smoothing (about four times the reach of [`SMOOTH_ROUNDS`]).
pub const WIDE_ROUNDS: usize = 32;

/// Eigenpairs (after the constant one) of the extremity signal.
pub const EXTREMITY_K: usize = 50;

/// Number of signals per vertex.
pub const N_SIGNALS: usize = 20;

/// The signals' names, in column order (the fitting script's CSV header).
pub const SIGNAL_NAMES: [&str; N_SIGNALS] = [
    "posterior",
    "posterior_smooth",
    "log_residual",
    "log_residual_smooth",
    "distortion",
    "distortion_smooth",
    "collapse",
    "pair_posterior",
    "posterior_wide",
    "distortion_wide",
    "wks_distance",
    "wks_distance_smooth",
    "extremity",
    "extremity_gap",
    "feature_disagreement",
    "feature_disagreement_smooth",
    "feature_score_gap",
    "feature_score_gap_smooth",
    "feature_disagreement_wide",
    "log_residual_wide",
];

/// A feature-based method's second opinion on its final map, per source main-part vertex.
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureEvidence {
    /// `[n_source]`: each source vertex's nearest target vertex in feature space (the hard
    /// argmax of cosine similarity, before the spectral steps).
    pub feature_target_from_source: Vec<u32>,
    /// `[n_source]`, `>= 0` up to rounding: the cosine similarity of a source vertex's
    /// features with those of its feature-space nearest minus that with its final match.
    pub score_gap: Vec<f64>,
}

/// `[n_s][N_SIGNALS]`: the signals of every source main-part vertex (columns as
/// [`SIGNAL_NAMES`]); all finite.
#[derive(Clone, Debug, PartialEq)]
pub struct VertexSignals {
    pub rows: Vec<[f64; N_SIGNALS]>,
}

/// The signals of a match between the main parts of `source` and `target`.
///
/// `target_from_source: [n_s]` (values `< n_t`; out-of-range entries are treated as matched to
/// vertex 0), `posterior: [n_s]` (the PDC posteriors), `deformed: [n_s]` the deformed source in
/// the target's normalized frame, or `None` (the residual is then 0), and `evidence` the
/// method's features' view of the map (`None`: the `feature_*` signals are 0). Both shapes are
/// in their normalized, unit-area frames, so lengths are comparable without further scaling.
pub fn vertex_signals(
    source: &PreparedShape,
    target: &PreparedShape,
    target_from_source: &[u32],
    posterior: &[f64],
    deformed: Option<&[[f64; 3]]>,
    evidence: Option<&FeatureEvidence>,
) -> VertexSignals {
    let n_s = source.n_vertices();
    let n_t = target.n_vertices();
    let xs = &source.mesh.positions;
    let yt = &target.mesh.positions;
    let j_of = |i: usize| {
        target_from_source
            .get(i)
            .map(|&j| j as usize)
            .filter(|&j| j < n_t)
            .unwrap_or(0)
    };
    let y_of = |i: usize| yt.get(j_of(i)).copied().unwrap_or_default();
    let p: Vec<f64> = (0..n_s)
        .map(|i| {
            posterior
                .get(i)
                .copied()
                .filter(|v| v.is_finite())
                .unwrap_or(0.0)
                .clamp(0.0, 1.0)
        })
        .collect();
    let s_graph = VertexGraph::new(source.laplacian.symbolic());
    let t_graph = VertexGraph::new(target.laplacian.symbolic());

    let residual: Vec<f64> = (0..n_s)
        .map(|i| match deformed.and_then(|d| d.get(i)) {
            Some(d) => (distance(*d, y_of(i)) + 1e-4).ln(),
            None => 1e-4f64.ln(),
        })
        .collect();

    // Edge-length distortion: mean |ln| of the ratio of mapped to source edge lengths over the
    // 1-ring, with a floor of half the target's mean edge length (a collapsed edge has ratio
    // floor / length, not 0).
    let floor = 0.5 * mean_edge(&t_graph, yt).max(1e-9);
    let distortion: Vec<f64> = (0..n_s)
        .map(|i| {
            let (mut sum, mut count) = (0.0, 0usize);
            let xi = xs.get(i).copied().unwrap_or_default();
            let yi = y_of(i);
            for k in s_graph.neighbors(i) {
                let xk = xs.get(k).copied().unwrap_or_default();
                let ratio = (distance(yi, y_of(k)) + floor) / (distance(xi, xk) + floor);
                sum += ratio.ln().abs();
                count += 1;
            }
            if count > 0 { sum / count as f64 } else { 0.0 }
        })
        .collect();

    // Collapse: |ln| of the source mass landing near a target vertex over that vertex's own
    // mass, both averaged over the same target neighbourhood (1 for a bijection of equal
    // areas, large where many source vertices pile onto one region or where none land).
    let mut landed = vec![0.0; n_t];
    for i in 0..n_s {
        landed[j_of(i)] += source.mass.get(i).copied().unwrap_or(0.0);
    }
    let landed = smooth(&t_graph, &landed, SMOOTH_ROUNDS);
    let own = smooth(&t_graph, &target.mass, SMOOTH_ROUNDS);
    let tiny = 1e-6 / n_t.max(1) as f64;
    let collapse: Vec<f64> = (0..n_s)
        .map(|i| {
            let j = j_of(i);
            ((landed[j] + tiny) / (own.get(j).copied().unwrap_or(0.0) + tiny))
                .ln()
                .abs()
        })
        .collect();

    let (mut num, mut den) = (0.0, 0.0);
    for (i, &pi) in p.iter().enumerate() {
        let m = source.mass.get(i).copied().unwrap_or(0.0);
        num += m * pi;
        den += m;
    }
    let pair_posterior = if den > 0.0 { num / den } else { 0.0 };

    // Descriptor agreement: relative distance of the WKS rows of a vertex and its match (both
    // shapes' WKS channels are mass-normalized, so rows of the same point on two isometric
    // shapes agree).
    let wks_distance: Vec<f64> = (0..n_s)
        .map(|i| {
            let j = j_of(i);
            if i >= source.wks.nrows() || j >= target.wks.nrows() {
                return 0.0;
            }
            let d = source.wks.ncols().min(target.wks.ncols());
            let (mut diff, mut na, mut nb) = (0.0, 0.0, 0.0);
            for c in 0..d {
                let (a, b) = (source.wks[(i, c)], target.wks[(j, c)]);
                diff += (a - b) * (a - b);
                na += a * a;
                nb += b * b;
            }
            diff.sqrt() / (0.5 * (na.sqrt() + nb.sqrt()) + 1e-12)
        })
        .collect();
    let ext_s = extremity(source);
    let ext_t = extremity(target);
    let extremity_gap: Vec<f64> = (0..n_s)
        .map(|i| {
            (ext_s.get(i).copied().unwrap_or(0.0) - ext_t.get(j_of(i)).copied().unwrap_or(0.0))
                .abs()
        })
        .collect();

    // How far (in the target's frame) the final match lies from the features' own nearest, and
    // how much less similar it is.
    let (disagreement, score_gap): (Vec<f64>, Vec<f64>) = match evidence {
        Some(e) => (0..n_s)
            .map(|i| {
                let a = e
                    .feature_target_from_source
                    .get(i)
                    .and_then(|&a| yt.get(a as usize));
                let d = a.map_or(0.0, |&a| distance(a, y_of(i)));
                ((d + 1e-3).ln(), e.score_gap.get(i).copied().unwrap_or(0.0))
            })
            .unzip(),
        None => (vec![0.0; n_s], vec![0.0; n_s]),
    };
    let disagreement_smooth = smooth(&s_graph, &disagreement, SMOOTH_ROUNDS);
    let score_gap_smooth = smooth(&s_graph, &score_gap, SMOOTH_ROUNDS);

    let p_smooth = smooth(&s_graph, &p, SMOOTH_ROUNDS);
    let residual_smooth = smooth(&s_graph, &residual, SMOOTH_ROUNDS);
    let distortion_smooth = smooth(&s_graph, &distortion, SMOOTH_ROUNDS);
    let p_wide = smooth(&s_graph, &p_smooth, WIDE_ROUNDS - SMOOTH_ROUNDS);
    let distortion_wide = smooth(&s_graph, &distortion_smooth, WIDE_ROUNDS - SMOOTH_ROUNDS);
    let wks_smooth = smooth(&s_graph, &wks_distance, SMOOTH_ROUNDS);
    let disagreement_wide = smooth(&s_graph, &disagreement_smooth, WIDE_ROUNDS - SMOOTH_ROUNDS);
    let residual_wide = smooth(&s_graph, &residual_smooth, WIDE_ROUNDS - SMOOTH_ROUNDS);
    let rows = (0..n_s)
        .map(|i| {
            [
                p[i],
                p_smooth[i],
                residual[i],
                residual_smooth[i],
                distortion[i],
                distortion_smooth[i],
                collapse[i],
                pair_posterior,
                p_wide[i],
                distortion_wide[i],
                wks_distance[i],
                wks_smooth[i],
                ext_s.get(i).copied().unwrap_or(0.0),
                extremity_gap[i],
                disagreement[i],
                disagreement_smooth[i],
                score_gap[i],
                score_gap_smooth[i],
                disagreement_wide[i],
                residual_wide[i],
            ]
            .map(|v| if v.is_finite() { v } else { 0.0 })
        })
        .collect();
    VertexSignals { rows }
}

/// `[n]`: `ln sum_{k=1..K} phi_k(i)^2 / lambda_k` (K = [`EXTREMITY_K`], the constant
/// eigenvector skipped): the diagonal of the truncated Green's function, large at the tips of
/// limbs and fingers, where matches go wrong most often, and an intrinsic quantity, so a
/// vertex and its true match have similar values. 0 where undefined.
fn extremity(shape: &PreparedShape) -> Vec<f64> {
    let n = shape.n_vertices().min(shape.basis.evecs.nrows());
    let k = shape.basis.k().min(EXTREMITY_K + 1);
    (0..n)
        .map(|i| {
            let g: f64 = (1..k)
                .filter(|&c| shape.basis.evals[c] > 1e-9)
                .map(|c| shape.basis.evecs[(i, c)].powi(2) / shape.basis.evals[c])
                .sum();
            if g > 0.0 { g.ln() } else { 0.0 }
        })
        .collect()
}

/// `rounds` of `v_i <- (v_i + sum_{k ~ i} v_k) / (1 + deg i)` on `graph` (`[n]`).
fn smooth(graph: &VertexGraph<'_>, values: &[f64], rounds: usize) -> Vec<f64> {
    let n = values.len().min(graph.n_vertices());
    let mut cur: Vec<f64> = values[..n].to_vec();
    let mut next = vec![0.0; n];
    for _ in 0..rounds {
        for (v, out) in next.iter_mut().enumerate() {
            let (mut sum, mut count) = (cur[v], 1usize);
            for u in graph.neighbors(v).filter(|&u| u < n) {
                sum += cur[u];
                count += 1;
            }
            *out = sum / count as f64;
        }
        std::mem::swap(&mut cur, &mut next);
    }
    cur.resize(values.len(), 0.0);
    cur
}

/// Mean edge length of `graph` with vertex positions `positions`; 0 without edges.
fn mean_edge(graph: &VertexGraph<'_>, positions: &[[f64; 3]]) -> f64 {
    let (mut sum, mut count) = (0.0, 0usize);
    for v in 0..graph.n_vertices() {
        for u in graph.neighbors(v).filter(|&u| u > v) {
            if let (Some(&a), Some(&b)) = (positions.get(v), positions.get(u)) {
                sum += distance(a, b);
                count += 1;
            }
        }
    }
    if count > 0 { sum / count as f64 } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cancel::CancelFlag;
    use crate::mesh::ReadInfo;
    use crate::prepare::{PrepareParams, prepare_mesh};
    use crate::shapes::icosphere;

    fn sphere() -> PreparedShape {
        let mut p = PrepareParams::default();
        p.eigen.k = 10;
        p.k_descriptor = 10;
        prepare_mesh(
            icosphere(3, 1.0),
            &ReadInfo::default(),
            &p,
            &CancelFlag::new(),
        )
        .expect("prepared sphere")
    }

    fn column(s: &VertexSignals, name: &str) -> Vec<f64> {
        let c = SIGNAL_NAMES
            .iter()
            .position(|&n| n == name)
            .expect("signal");
        s.rows.iter().map(|r| r[c]).collect()
    }

    fn mean(v: &[f64]) -> f64 {
        v.iter().sum::<f64>() / v.len() as f64
    }

    #[test]
    fn the_identity_map_has_no_residual_distortion_or_collapse() {
        let shape = sphere();
        let n = shape.n_vertices();
        let map: Vec<u32> = (0..n as u32).collect();
        let posterior = vec![0.9; n];
        let deformed = shape.mesh.positions.clone();
        let s = vertex_signals(
            &shape,
            &shape,
            &map,
            &posterior,
            Some(deformed.as_slice()),
            None,
        );
        assert_eq!(s.rows.len(), n);
        assert!(s.rows.iter().flatten().all(|v| v.is_finite()));
        assert!(column(&s, "distortion").iter().all(|&d| d < 1e-9));
        assert!(column(&s, "collapse").iter().all(|&c| c < 1e-6));
        assert!(column(&s, "log_residual").iter().all(|&r| r < -9.0));
        let pair = column(&s, "pair_posterior");
        assert!(pair.iter().all(|&p| (p - 0.9).abs() < 1e-9), "{}", pair[0]);
    }

    #[test]
    fn a_scrambled_map_and_a_collapsed_one_show_in_the_signals() {
        let shape = sphere();
        let n = shape.n_vertices();
        let identity: Vec<u32> = (0..n as u32).collect();
        // A fixed permutation that sends neighbours far apart.
        let scrambled: Vec<u32> = (0..n).map(|i| ((i * 7919) % n) as u32).collect();
        let collapsed = vec![0u32; n];
        let p = vec![1.0; n];
        let ident = vertex_signals(&shape, &shape, &identity, &p, None, None);
        let scram = vertex_signals(&shape, &shape, &scrambled, &p, None, None);
        let coll = vertex_signals(&shape, &shape, &collapsed, &p, None, None);
        assert!(mean(&column(&scram, "distortion")) > 1.0);
        assert!(mean(&column(&scram, "distortion_smooth")) > 1.0);
        assert!(mean(&column(&coll, "collapse")) > mean(&column(&ident, "collapse")) + 2.0);
        // Without a deformation the residual is the constant floor.
        let r = column(&ident, "log_residual");
        assert!(r.iter().all(|&v| v == r[0]));
    }

    #[test]
    fn smoothing_spreads_a_low_posterior_to_its_neighbours() {
        let shape = sphere();
        let n = shape.n_vertices();
        let map: Vec<u32> = (0..n as u32).collect();
        let mut p = vec![1.0; n];
        p[0] = 0.0;
        let s = vertex_signals(&shape, &shape, &map, &p, None, None);
        let smooth = column(&s, "posterior_smooth");
        let graph = VertexGraph::new(shape.laplacian.symbolic());
        let neighbour = graph.neighbors(0).next().expect("a neighbour");
        let far = (0..n)
            .max_by(|&a, &b| {
                let d = |v: usize| distance(shape.mesh.positions[v], shape.mesh.positions[0]);
                d(a).total_cmp(&d(b))
            })
            .expect("a vertex");
        assert!(smooth[0] < smooth[neighbour] && smooth[neighbour] < smooth[far]);
        assert!(smooth[0] > 0.0 && smooth[far] == 1.0);
    }
}
