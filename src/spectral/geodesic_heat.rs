//! Heat-method geodesic distances (Crane, Weischedel, Wardetzky 2013) over a prefactored
//! cotangent Laplacian. An approximate surface distance for cross-checks and for meshes
//! without a shipped distance matrix; the reference metric itself uses edge-graph Dijkstra
//! (`geodesic.rs`).
//!
//! Conventions:
//! - boundaries are handled with Neumann conditions only (the natural boundary condition of
//!   the cotan Laplacian; Crane et al.'s Neumann/Dirichlet average is not done), so
//!   distances near a boundary are slightly less accurate than in the interior;
//! - vertices in another connected component than the source (face connectivity; an
//!   unreferenced vertex is its own component) get `f64::INFINITY`;
//! - distances are shifted so the source is exactly 0, and the few tiny negative values that
//!   the Poisson solve leaves next to the source are clamped to 0.

use faer::sparse::{SparseColMat, Triplet};
use faer::{MatMut, Par};
use rayon::prelude::*;

use super::SpectralError;
use super::cholesky::SpdFactor;
use super::laplacian::{cotan_laplacian, lumped_mass};
use crate::mesh::TriMesh;
use crate::mesh::vec3::{cross, dot, norm, sub};

/// Relative regularization of the Poisson matrix: `L + POISSON_SHIFT * M` (in the internal
/// unit-mean-edge scaling), which makes the singular Laplacian definite per component.
pub const POISSON_SHIFT: f64 = 1e-8;

/// Parameters of [`HeatGeodesic`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HeatParams {
    /// Heat time as a multiple of `h^2`, `h` the mean edge length (Crane et al. use 1).
    pub t_factor: f64,
}

impl Default for HeatParams {
    fn default() -> Self {
        Self { t_factor: 1.0 }
    }
}

fn solve_vec(factor: &SpdFactor, rhs: &mut [f64]) {
    let n = rhs.len();
    factor.solve_in_place(MatMut::from_column_major_slice_mut(rhs, n, 1), Par::Seq);
}

/// Prefactored heat-method solver for one mesh. `Sync`: query it from many threads.
pub struct HeatGeodesic {
    n: usize,
    faces: Vec<[usize; 3]>,
    /// Per face and corner c: `A_f * grad(hat_c) = 0.5 * n_f x e_c` (internal units).
    hat_grads: Vec<[[f64; 3]; 3]>,
    component: Vec<usize>,
    component_size: Vec<usize>,
    /// Mean edge length: the internal unit of length.
    h: f64,
    heat: SpdFactor,
    poisson: SpdFactor,
}

impl std::fmt::Debug for HeatGeodesic {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HeatGeodesic")
            .field("n_vertices", &self.n)
            .field("n_faces", &self.faces.len())
            .field("mean_edge_length", &self.h)
            .finish()
    }
}

impl HeatGeodesic {
    /// Precomputes, for `mesh` (validated: finite positions, indices in range, no
    /// zero-area faces), the cotan Laplacian `L` and lumped mass `M` of the mesh rescaled to a
    /// unit mean edge length (so the result is exactly scale-covariant and the reference's
    /// absolute cotan guard `1e-10` stays negligible on tiny meshes), `t = t_factor * h^2`,
    /// and the Cholesky factors of `M + t L` and `L + 1e-8 M` (one symbolic analysis).
    ///
    /// Errors: `InvalidInput` for a bad `t_factor`, non-finite positions or out-of-range
    /// faces; `Factorization` when a matrix is not numerically positive definite (only for
    /// degenerate input, e.g. zero-area faces).
    pub fn new(mesh: &TriMesh, params: &HeatParams) -> Result<Self, SpectralError> {
        let n = mesh.n_vertices();
        if !(params.t_factor.is_finite() && params.t_factor > 0.0) {
            return Err(SpectralError::InvalidInput(format!(
                "heat geodesic: t_factor must be finite and > 0, got {}",
                params.t_factor
            )));
        }
        if mesh.positions.iter().flatten().any(|c| !c.is_finite()) {
            return Err(SpectralError::InvalidInput(
                "heat geodesic: non-finite vertex position".into(),
            ));
        }
        let mut faces = Vec::with_capacity(mesh.n_faces());
        for f in &mesh.faces {
            let f = f.map(|i| i as usize);
            if f.iter().any(|&i| i >= n) {
                return Err(SpectralError::InvalidInput(format!(
                    "heat geodesic: face {f:?} out of range for {n} vertices"
                )));
            }
            faces.push(f);
        }
        let p = &mesh.positions;
        let mut edge_sum = 0.0;
        for &[a, b, c] in &faces {
            edge_sum += norm(sub(p[b], p[a])) + norm(sub(p[c], p[b])) + norm(sub(p[a], p[c]));
        }
        let h = edge_sum / (3 * faces.len().max(1)) as f64;
        let h = if h.is_finite() && h > 0.0 { h } else { 1.0 };
        let unit = TriMesh::new(
            p.iter().map(|q| q.map(|c| c / h)).collect(),
            mesh.faces.clone(),
        );
        let lap = cotan_laplacian(&unit)?;
        let mass = lumped_mass(&unit);
        let t = params.t_factor; // (t_factor * h^2) in units where h = 1

        let [heat_m, poisson_m] = shifted_pair(&lap, &mass, t, POISSON_SHIFT)?;
        // One symbolic analysis for both (same pattern); the solves run sequentially because
        // the callers parallelize over sources instead.
        let symbolic = SpdFactor::symbolic_of(&heat_m)?;
        let heat = SpdFactor::with_symbolic(&symbolic, &heat_m, Par::Seq)?;
        let poisson = SpdFactor::with_symbolic(&symbolic, &poisson_m, Par::Seq)?;

        let q = &unit.positions;
        let hat_grads = faces
            .iter()
            .map(|&[a, b, c]| {
                let raw = cross(sub(q[b], q[a]), sub(q[c], q[a]));
                let len = norm(raw);
                if len.is_nan() || len <= 0.0 {
                    return [[0.0; 3]; 3];
                }
                let nf = raw.map(|x| x / len);
                // Edge opposite each corner, counter-clockwise: its rotation by 90 degrees
                // in the face plane points into the face, towards the corner.
                let opp = [sub(q[c], q[b]), sub(q[a], q[c]), sub(q[b], q[a])];
                opp.map(|e| cross(nf, e).map(|x| 0.5 * x))
            })
            .collect();
        let (component, component_size) = components(n, &faces);
        Ok(Self {
            n,
            faces,
            hat_grads,
            component,
            component_size,
            h,
            heat,
            poisson,
        })
    }

    /// Number of vertices the solver was built for.
    pub fn n_vertices(&self) -> usize {
        self.n
    }

    /// Approximate geodesic distance from `source` to every vertex: `[n_vertices]`, in mesh
    /// units; 0 at the source, `INFINITY` outside its connected component.
    ///
    /// One heat solve, normalized per-face gradient `X = -grad u / |grad u|` (0 where the
    /// heat gradient vanishes), integrated divergence, one Poisson solve. Errors:
    /// `InvalidInput` if `source >= n_vertices`.
    pub fn distances_from(&self, source: usize) -> Result<Vec<f64>, SpectralError> {
        if source >= self.n {
            return Err(SpectralError::InvalidInput(format!(
                "heat geodesic: source {source} out of range for {} vertices",
                self.n
            )));
        }
        let comp = self.component[source];
        let mut out = vec![f64::INFINITY; self.n];
        if self.component_size[comp] == 1 {
            out[source] = 0.0;
            return Ok(out);
        }
        let mut u = vec![0.0; self.n];
        u[source] = 1.0;
        solve_vec(&self.heat, &mut u);

        let mut rhs = vec![0.0; self.n];
        for (f, g) in self.faces.iter().zip(&self.hat_grads) {
            let mut grad = [0.0; 3];
            for c in 0..3 {
                let uc = u[f[c]];
                grad = [
                    grad[0] + uc * g[c][0],
                    grad[1] + uc * g[c][1],
                    grad[2] + uc * g[c][2],
                ];
            }
            let len = norm(grad);
            if !(len > 0.0 && len.is_finite()) {
                continue;
            }
            let x = grad.map(|v| -v / len);
            // Integrated divergence is -sum_f A_f grad(hat_i) . X; the Poisson system
            // L phi = -div then has the stiffness sign of L.
            for c in 0..3 {
                rhs[f[c]] += dot(g[c], x);
            }
        }
        solve_vec(&self.poisson, &mut rhs);

        let phi_s = rhs[source];
        for (v, o) in out.iter_mut().enumerate() {
            if self.component[v] == comp {
                let d = (rhs[v] - phi_s) * self.h;
                *o = if d.is_finite() {
                    d.max(0.0)
                } else {
                    f64::INFINITY
                };
            }
        }
        Ok(out)
    }

    /// [`Self::distances_from`] for several sources in parallel (rayon):
    /// `[sources.len()][n_vertices]`. Fails on the first out-of-range source.
    pub fn distances_from_many(&self, sources: &[usize]) -> Result<Vec<Vec<f64>>, SpectralError> {
        sources
            .par_iter()
            .map(|&s| self.distances_from(s))
            .collect()
    }
}

/// `(M + t L, L + shift M)` with one identical pattern (`L`'s plus the full diagonal), so a
/// single symbolic factorization serves both.
fn shifted_pair(
    lap: &SparseColMat<usize, f64>,
    mass: &[f64],
    t: f64,
    shift: f64,
) -> Result<[SparseColMat<usize, f64>; 2], SpectralError> {
    let n = mass.len();
    let build = |a: f64, b: f64| {
        let mut trips = Vec::with_capacity(lap.compute_nnz() + n);
        for tr in lap.as_ref().triplet_iter() {
            trips.push(Triplet::new(tr.row, tr.col, a * *tr.val));
        }
        trips.extend((0..n).map(|i| Triplet::new(i, i, b * mass[i])));
        SparseColMat::try_new_from_triplets(n, n, &trips)
            .map_err(|e| SpectralError::InvalidInput(format!("heat geodesic matrix: {e:?}")))
    };
    Ok([build(t, 1.0)?, build(1.0, shift)?])
}

/// Face-connected components: `(component id per vertex [n], size per component)`.
fn components(n: usize, faces: &[[usize; 3]]) -> (Vec<usize>, Vec<usize>) {
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(parent: &mut [usize], mut x: usize) -> usize {
        while parent[x] != x {
            parent[x] = parent[parent[x]];
            x = parent[x];
        }
        x
    }
    for &[a, b, c] in faces {
        for (x, y) in [(a, b), (b, c)] {
            let (rx, ry) = (find(&mut parent, x), find(&mut parent, y));
            if rx != ry {
                parent[rx.max(ry)] = rx.min(ry);
            }
        }
    }
    let mut id = vec![usize::MAX; n];
    let mut sizes = Vec::new();
    let mut comp = vec![0; n];
    for (v, c) in comp.iter_mut().enumerate() {
        let r = find(&mut parent, v);
        if id[r] == usize::MAX {
            id[r] = sizes.len();
            sizes.push(0);
        }
        *c = id[r];
        sizes[id[r]] += 1;
    }
    (comp, sizes)
}
