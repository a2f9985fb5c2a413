//! When the learned method's point-map searches may start from the previous map (the warm
//! searches of the first point map and the ZoomOut) and with which settings; pairs that do not
//! suit them search exhaustively.

use crate::fmap::WarmSearchParams;
use crate::knn::GraphSearchParams;
use crate::prepare::PreparedShape;

/// [`super::LearnedParams::zoomout_warm`]'s default.
pub const DEFAULT_ZOOMOUT_WARM: WarmSearchParams = WarmSearchParams {
    exhaustive_steps: 0,
    descent: GraphSearchParams {
        rings: 1,
        max_moves: 16,
    },
    seed_sample: None,
    exhaustive_final: false,
};

/// Area-sampled target vertices whose nearest gives the warm-started first point map its
/// second start per source vertex (a search costing `POINTMAP_SEEDS / n_t` of an exhaustive one).
pub const POINTMAP_SEEDS: usize = 500;

/// Whether the warm-started point-map searches suit this pair: not when either shape has
/// filled holes, where a local search from the previous map stays in the wrong basin around the
/// patches (on 20 FAUST_r pairs with five holes per shape, 4.20 against 3.37 exhaustive;
/// `docs/experiments.md`, "Warm-started ZoomOut searches"). Those pairs search exhaustively.
///
/// Nor when either has more than [`WARM_MAX_PINCHES`] pinch sites (clusters of non-manifold
/// edges and vertices): a scan fused where the surface touches itself (a hand on a thigh) has a
/// pinch at each contact, which a local search follows into the other part (the robustness
/// suite's `topo-noise`). Sites, not edges, so that a finer triangulation of the same surface
/// keeps the same decision.
pub(super) fn warm_searches_fit(source: &PreparedShape, target: &PreparedShape) -> bool {
    let fits =
        |s: &PreparedShape| s.n_patch_vertices() == 0 && s.report.pinch_sites <= WARM_MAX_PINCHES;
    fits(source) && fits(target)
}

/// Pinch sites a shape may have and keep the warm searches: clean scans have a few isolated
/// ones (SCAPE: one vertex per shape; FAUST_a: up to three; SCAPE_a: up to two), a fused one
/// more (10-16 on most `topo-noise` copies that got welds).
pub const WARM_MAX_PINCHES: usize = 3;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cancel::CancelFlag;
    use crate::mesh::ReadInfo;
    use crate::prepare::{PrepareParams, prepare_mesh};
    use crate::shapes;

    fn prepared(mesh: crate::mesh::TriMesh) -> PreparedShape {
        let mut params = PrepareParams::default();
        params.eigen.k = 20;
        params.k_descriptor = 20;
        params.gradients = false;
        prepare_mesh(mesh, &ReadInfo::default(), &params, &CancelFlag::new()).expect("prepare")
    }

    #[test]
    fn pairs_with_a_filled_hole_search_exhaustively() {
        let closed = shapes::icosphere(3, 1.0);
        // Drop the faces around vertex 0: a one-ring hole that preparation fills.
        let mut holed = closed.clone();
        holed.faces.retain(|f| !f.contains(&0));
        let (closed, holed) = (prepared(closed), prepared(holed));
        assert!(holed.n_patch_vertices() > 0, "the hole was filled");
        assert!(warm_searches_fit(&closed, &closed));
        assert!(!warm_searches_fit(&holed, &closed));
        assert!(!warm_searches_fit(&closed, &holed));
    }

    #[test]
    fn pairs_with_many_pinches_search_exhaustively() {
        let sphere = shapes::icosphere(3, 1.0);
        let antipode = |u: usize| {
            let p = sphere.positions[u];
            (0..sphere.n_vertices()).find(|&v| {
                let q = sphere.positions[v];
                (0..3).all(|c| (p[c] + q[c]).abs() < 1e-9)
            })
        };
        // Weld `n` vertices of the base icosahedron to their antipodes: a pinch vertex each.
        let pinched = |n: usize| {
            let mut m = sphere.clone();
            let mut welded = Vec::new();
            for u in 0..12 {
                if welded.len() == n {
                    break;
                }
                let Some(v) = antipode(u) else { continue };
                if welded
                    .iter()
                    .any(|&(a, b)| [a, b].contains(&u) || [a, b].contains(&v))
                {
                    continue;
                }
                let (from, to) = (v as u32, u as u32);
                for f in &mut m.faces {
                    for c in f.iter_mut() {
                        if *c == from {
                            *c = to;
                        }
                    }
                }
                welded.push((u, v));
            }
            prepared(m)
        };
        let (one, four) = (pinched(1), pinched(4));
        assert_eq!(one.report.non_manifold_vertices, 1);
        assert_eq!(four.report.non_manifold_vertices, 4);
        assert_eq!(four.report.pinch_sites, 4, "four welds far apart");
        let sphere = prepared(sphere.clone());
        assert!(
            warm_searches_fit(&one, &sphere),
            "one pinch is a clean scan's defect"
        );
        assert!(!warm_searches_fit(&four, &sphere));
        assert!(!warm_searches_fit(&sphere, &four));
    }
}
