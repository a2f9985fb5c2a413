//! The per-landmark geodesic error of one pair, with the rule for landmarks whose match cannot
//! be reached.
//!
//! `err_l = d_target(corr_target[l], target_from_source[corr_source[l]])` on the normalized
//! (unit-area) target, from the target's [`DistanceRows`]: the reference's
//! `dist_X[corr_x[l], p2p[corr_y[l]]]` with target = X, source = Y.
//!
//! # Unreachable landmarks
//! On a target with several connected components (or isolated vertices) the matched vertex can
//! lie on another component of the edge graph than the truth vertex `t = corr_target[l]`, and
//! `d(t, matched)` is infinite. Such a landmark is scored
//! `err_l = max { d(t, v) : d(t, v) finite }`, the largest finite geodesic distance from the
//! truth vertex: as if the match were as far from the truth as anything on the truth's own
//! component. It comes from the same row as every other error, so it is in the same unit-area
//! units (the reference's `sqrt(area)` normalization of the target) and counts in means, PCK and
//! AUC like any other landmark; [`LandmarkErrors::unreachable`] counts these landmarks. A truth
//! vertex on no edge at all (an isolated vertex) has only `d(t, t) = 0` finite, so the rule
//! gives 0 there. No error this module returns is infinite or NaN.

use std::collections::HashMap;

use super::EvalError;
use super::geodesic_error::DistanceRows;

/// The per-landmark errors of one pair and how many of them the unreachable rule scored.
#[derive(Clone, Debug, PartialEq)]
pub struct LandmarkErrors {
    /// `[n_landmarks]`, normalized units (not x100), all finite.
    pub errors: Vec<f64>,
    /// Landmarks whose matched vertex is not connected to the truth vertex (scored by the
    /// rule in the module docs).
    pub unreachable: usize,
}

/// Per-landmark geodesic errors of one pair in the target's normalized units, unreachable
/// matches scored by the module's rule. `target_rows` must hold the rows of every
/// `corr_target[l]`; `corr_target` and `corr_source` are `[n_landmarks]`, `target_from_source`
/// is `[n_source]`.
///
/// Errors: landmark lists of different lengths, a source landmark outside the map, a mapped
/// vertex outside the target, a missing distance row.
pub fn landmark_errors(
    target_rows: &DistanceRows,
    corr_target: &[u32],
    corr_source: &[u32],
    target_from_source: &[u32],
) -> Result<LandmarkErrors, EvalError> {
    if corr_target.len() != corr_source.len() {
        return Err(EvalError::InvalidInput(format!(
            "{} target landmarks but {} source landmarks",
            corr_target.len(),
            corr_source.len()
        )));
    }
    let shape = &target_rows.shape;
    // Farthest finite distance per truth vertex, computed once per vertex that needs it.
    let mut farthest: HashMap<u32, f32> = HashMap::new();
    let mut unreachable = 0;
    let mut errors = Vec::with_capacity(corr_target.len());
    for (l, (&t, &s)) in corr_target.iter().zip(corr_source).enumerate() {
        let mapped = *target_from_source.get(s as usize).ok_or_else(|| {
            EvalError::InvalidInput(format!(
                "landmark {l}: source vertex {s} out of range for a map of {} vertices",
                target_from_source.len()
            ))
        })?;
        let row = target_rows.row(t).ok_or_else(|| {
            EvalError::InvalidInput(format!(
                "{shape}: no distance row for landmark {l} (vertex {t})"
            ))
        })?;
        let d = *row.get(mapped as usize).ok_or_else(|| {
            EvalError::InvalidInput(format!(
                "landmark {l}: mapped vertex {mapped} out of range for {shape} ({} vertices)",
                row.len()
            ))
        })?;
        let d = if d.is_finite() {
            d
        } else {
            unreachable += 1;
            *farthest.entry(t).or_insert_with(|| farthest_finite(row))
        };
        errors.push(f64::from(d));
    }
    Ok(LandmarkErrors {
        errors,
        unreachable,
    })
}

/// [`landmark_errors`] without the count: `[n_landmarks]` finite errors.
pub fn pair_errors(
    target_rows: &DistanceRows,
    corr_target: &[u32],
    corr_source: &[u32],
    target_from_source: &[u32],
) -> Result<Vec<f64>, EvalError> {
    landmark_errors(target_rows, corr_target, corr_source, target_from_source).map(|e| e.errors)
}

/// The largest finite value of a distance row (0 when none is: a row always holds its own
/// vertex's 0, so that happens only for an isolated vertex).
fn farthest_finite(row: &[f32]) -> f32 {
    row.iter()
        .copied()
        .filter(|d| d.is_finite())
        .fold(0.0, f32::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::geodesic_error::DistanceCache;
    use crate::mesh::{TriMesh, normalize};
    use crate::shapes::{grid, icosphere};
    use crate::spectral::geodesic::EdgeGraph;

    /// An icosphere (vertices `0..n_a`) and a grid far away (the rest), normalized together.
    fn two_components() -> (TriMesh, usize) {
        let mut mesh = icosphere(2, 1.0);
        let n_a = mesh.n_vertices();
        let g = grid(8, 6, 2.0, 1.5);
        mesh.positions
            .extend(g.positions.iter().map(|p| [p[0] + 5.0, p[1], p[2]]));
        mesh.faces
            .extend(g.faces.iter().map(|f| f.map(|i| i + n_a as u32)));
        (normalize(&mesh).0, n_a)
    }

    #[test]
    fn a_match_into_the_other_component_scores_the_farthest_distance_on_the_truths_component() {
        let (mesh, n_a) = two_components();
        let n = mesh.n_vertices();
        let rows = DistanceCache::new(None)
            .rows("two", &mesh, &[3, 7, n_a as u32 + 2])
            .expect("rows");
        // The premise: the two parts are not connected.
        assert!(rows.get(3, n_a as u32 + 5).is_some_and(f32::is_infinite));

        // Independently: Dijkstra on the sphere part alone (same normalized positions).
        let sphere = TriMesh::new(
            mesh.positions[..n_a].to_vec(),
            mesh.faces
                .iter()
                .copied()
                .filter(|f| f[0] < n_a as u32)
                .collect(),
        );
        let graph = EdgeGraph::new(&sphere).expect("graph");
        let farthest_from_3 = graph
            .distances_from(3)
            .expect("row")
            .into_iter()
            .fold(0.0, f64::max);
        assert!(farthest_from_3 > 0.1, "{farthest_from_3}");

        // Landmarks: 0 matched correctly, 1 and 3 into the grid, 2 on the sphere, 4 from the
        // grid's truth vertex into the sphere.
        let corr_target = [3, 3, 7, 3, n_a as u32 + 2];
        let corr_source = [0, 1, 2, 3, 4];
        let map = [3, n_a as u32 + 5, 9, n as u32 - 1, 0];
        let got = landmark_errors(&rows, &corr_target, &corr_source, &map).expect("errors");
        assert_eq!(got.unreachable, 3);
        assert!(got.errors.iter().all(|e| e.is_finite()), "{:?}", got.errors);
        assert_eq!(got.errors[0], 0.0);
        for l in [1, 3] {
            assert!(
                (got.errors[l] - farthest_from_3).abs() < 1e-5,
                "landmark {l}: {} vs {farthest_from_3}",
                got.errors[l]
            );
        }
        let reachable = f64::from(rows.get(7, 9).expect("distance"));
        assert!(reachable.is_finite() && reachable > 0.0);
        assert_eq!(got.errors[2], reachable);
        // The grid's truth vertex: its own component's farthest vertex (a grid corner region).
        let grid_row = rows.row(n_a as u32 + 2).expect("row");
        let grid_far = grid_row[n_a..].iter().copied().fold(0.0, f32::max);
        assert!(grid_row[..n_a].iter().all(|d| d.is_infinite()));
        assert_eq!(got.errors[4], f64::from(grid_far));
        assert!(got.errors[4] < farthest_from_3 * 2.0 && got.errors[4] > 0.0);

        // pair_errors applies the same rule.
        let plain = pair_errors(&rows, &corr_target, &corr_source, &map).expect("errors");
        assert_eq!(plain, got.errors);
    }

    #[test]
    fn connected_targets_count_nothing_and_an_isolated_truth_vertex_scores_zero() {
        let mut mesh = icosphere(1, 1.0);
        let n = mesh.n_vertices() as u32;
        mesh.positions.push([3.0, 0.0, 0.0]); // isolated vertex n
        let mesh = normalize(&mesh).0;
        let rows = DistanceCache::new(None)
            .rows("iso", &mesh, &[0, n])
            .expect("rows");
        let ok = landmark_errors(&rows, &[0, 0], &[0, 1], &[0, 5]).expect("errors");
        assert_eq!(ok.unreachable, 0);
        assert_eq!(ok.errors[1], f64::from(rows.get(0, 5).expect("d")));
        // Match onto the isolated vertex: unreachable from the sphere.
        let onto = landmark_errors(&rows, &[0], &[0], &[n]).expect("errors");
        assert_eq!(onto.unreachable, 1);
        assert!(onto.errors[0].is_finite() && onto.errors[0] > 0.0);
        // Truth on the isolated vertex: nothing else is reachable, the rule gives 0.
        let from = landmark_errors(&rows, &[n], &[0], &[0]).expect("errors");
        assert_eq!((from.unreachable, from.errors[0]), (1, 0.0));
    }

    #[test]
    fn ranges_are_checked() {
        let mesh = normalize(&icosphere(1, 1.0)).0;
        let rows = DistanceCache::new(None)
            .rows("s", &mesh, &[0])
            .expect("rows");
        assert!(landmark_errors(&rows, &[0, 0], &[0], &[0]).is_err());
        assert!(landmark_errors(&rows, &[0], &[1], &[0]).is_err());
        assert!(landmark_errors(&rows, &[1], &[0], &[0]).is_err());
        assert!(landmark_errors(&rows, &[0], &[0], &[500]).is_err());
    }
}
