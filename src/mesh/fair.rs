//! Fairing of free vertices: the positions of vertices `free_from..` that make the surface as
//! smooth as its fixed part allows, the rest of the mesh held in place.
//!
//! [`fair`] minimizes the thin-plate energy `E = sum_{v in S} |U(v)|^2` over the free
//! positions, with `U(v) = mean_{w in N(v)} x_w - x_v` the umbrella vector of `v` and `S` the
//! free vertices and their fixed neighbours. Including the fixed ring in `S` makes the patch
//! continue the surface's curvature across its rim (a hole on a sphere gets a piece of sphere,
//! not a flat membrane). `E` is quadratic, `E = |A x + c|^2` with `A: [|S|, n_free]`, and is
//! minimized by conjugate gradients on the normal equations `A^T A x = -A^T c`, one per
//! coordinate, started from umbrella smoothing (the membrane).
//!
//! Cost: `O(F)` to gather the neighbourhoods, `O(nnz(A))` per iteration; at most
//! [`MAX_ITERATIONS`] iterations.

use super::TriMesh;
use super::vec3::{add, scale, sub};

/// Rounds of umbrella smoothing before the thin-plate solve (its starting point).
pub const MEMBRANE_ROUNDS: usize = 20;

/// Conjugate-gradient iterations at most.
pub const MAX_ITERATIONS: usize = 2000;

/// Stop when the normal equations' residual falls below this share of its start.
pub const TOLERANCE: f64 = 1e-10;

/// Moves vertices `free_from..` of `mesh` to their thin-plate positions (every other vertex
/// fixed). Vertices of no face are left where they are.
pub fn fair(mesh: &mut TriMesh, free_from: usize) {
    let n = mesh.positions.len();
    if free_from >= n {
        return;
    }
    let system = Neighbourhoods::gather(mesh, free_from);
    membrane(mesh, &system);
    thin_plate(mesh, &system);
}

/// `S` (free vertices first, then their fixed neighbours) and each member's neighbours.
struct Neighbourhoods {
    free_from: usize,
    /// Mesh vertex of each member of `S`; the first `n_free` are `free_from..`.
    members: Vec<usize>,
    n_free: usize,
    /// Per member of `S`, its neighbours (mesh indices).
    neighbours: Vec<Vec<u32>>,
}

impl Neighbourhoods {
    fn gather(mesh: &TriMesh, free_from: usize) -> Self {
        let n = mesh.positions.len();
        let n_free = n - free_from;
        let mut slot = vec![usize::MAX; n];
        let mut members: Vec<usize> = (free_from..n).collect();
        for (s, &v) in members.iter().enumerate() {
            slot[v] = s;
        }
        // Fixed vertices that share a face with a free one join S.
        for f in &mesh.faces {
            if f.iter().any(|&v| v as usize >= free_from) {
                for &v in f {
                    let v = v as usize;
                    if slot[v] == usize::MAX {
                        slot[v] = members.len();
                        members.push(v);
                    }
                }
            }
        }
        let mut neighbours: Vec<Vec<u32>> = vec![Vec::new(); members.len()];
        for f in &mesh.faces {
            for k in 0..3 {
                let (a, b) = (f[k] as usize, f[(k + 1) % 3] as usize);
                if slot[a] != usize::MAX {
                    neighbours[slot[a]].push(b as u32);
                }
                if slot[b] != usize::MAX {
                    neighbours[slot[b]].push(a as u32);
                }
            }
        }
        for list in &mut neighbours {
            list.sort_unstable();
            list.dedup();
        }
        Self {
            free_from,
            members,
            n_free,
            neighbours,
        }
    }

    fn is_free(&self, v: usize) -> bool {
        v >= self.free_from
    }

    /// `A x` over S for free positions `x: [n_free]` (fixed vertices at 0).
    fn apply(&self, x: &[[f64; 3]]) -> Vec<[f64; 3]> {
        self.members
            .iter()
            .zip(&self.neighbours)
            .map(|(&v, list)| {
                let mut u = [0.0; 3];
                if !list.is_empty() {
                    let w = 1.0 / list.len() as f64;
                    for &q in list {
                        if self.is_free(q as usize) {
                            u = add(u, scale(x[q as usize - self.free_from], w));
                        }
                    }
                }
                if self.is_free(v) {
                    u = sub(u, x[v - self.free_from]);
                }
                u
            })
            .collect()
    }

    /// `A^T y` for `y: [|S|]`.
    fn apply_transpose(&self, y: &[[f64; 3]]) -> Vec<[f64; 3]> {
        let mut out = vec![[0.0; 3]; self.n_free];
        for ((&v, list), &yv) in self.members.iter().zip(&self.neighbours).zip(y) {
            if !list.is_empty() {
                let w = 1.0 / list.len() as f64;
                for &q in list {
                    if self.is_free(q as usize) {
                        let o = &mut out[q as usize - self.free_from];
                        *o = add(*o, scale(yv, w));
                    }
                }
            }
            if self.is_free(v) {
                let o = &mut out[v - self.free_from];
                *o = sub(*o, yv);
            }
        }
        out
    }

    /// `c`: the umbrella vectors over S with every free position at 0.
    fn constant(&self, mesh: &TriMesh) -> Vec<[f64; 3]> {
        self.members
            .iter()
            .zip(&self.neighbours)
            .map(|(&v, list)| {
                let mut u = [0.0; 3];
                if !list.is_empty() {
                    let w = 1.0 / list.len() as f64;
                    for &q in list {
                        if !self.is_free(q as usize) {
                            u = add(u, scale(mesh.positions[q as usize], w));
                        }
                    }
                }
                if !self.is_free(v) {
                    u = sub(u, mesh.positions[v]);
                }
                u
            })
            .collect()
    }
}

/// Umbrella smoothing of the free vertices: each moved to its neighbours' mean.
fn membrane(mesh: &mut TriMesh, system: &Neighbourhoods) {
    let free = system.free_from..mesh.positions.len();
    for _ in 0..MEMBRANE_ROUNDS {
        let moved: Vec<[f64; 3]> = (0..system.n_free)
            .map(|s| {
                let list = &system.neighbours[s];
                if list.is_empty() {
                    return mesh.positions[system.free_from + s];
                }
                let sum = list
                    .iter()
                    .fold([0.0; 3], |acc, &w| add(acc, mesh.positions[w as usize]));
                scale(sum, 1.0 / list.len() as f64)
            })
            .collect();
        mesh.positions[free.clone()].copy_from_slice(&moved);
    }
}

/// Conjugate gradients on `A^T A x = -A^T c`, per coordinate, from the current positions.
fn thin_plate(mesh: &mut TriMesh, system: &Neighbourhoods) {
    let first = system.free_from;
    let c = system.constant(mesh);
    let mut x: Vec<[f64; 3]> = mesh.positions[first..].to_vec();
    // r = -A^T c - A^T A x
    let ax = system.apply(&x);
    let residual_in: Vec<[f64; 3]> = ax.iter().zip(&c).map(|(&a, &b)| add(a, b)).collect();
    let mut r: Vec<[f64; 3]> = system
        .apply_transpose(&residual_in)
        .into_iter()
        .map(|v| scale(v, -1.0))
        .collect();
    let mut p = r.clone();
    let dot3 = |a: &[[f64; 3]], b: &[[f64; 3]]| {
        let mut s = [0.0; 3];
        for (u, v) in a.iter().zip(b) {
            for k in 0..3 {
                s[k] += u[k] * v[k];
            }
        }
        s
    };
    let mut rr = dot3(&r, &r);
    let start = rr;
    for _ in 0..MAX_ITERATIONS {
        if (0..3).all(|k| rr[k] <= TOLERANCE * TOLERANCE * start[k].max(f64::MIN_POSITIVE)) {
            break;
        }
        let ap = system.apply(&p);
        let pap = dot3(&ap, &ap);
        let alpha: [f64; 3] =
            std::array::from_fn(|k| if pap[k] > 0.0 { rr[k] / pap[k] } else { 0.0 });
        let atap = system.apply_transpose(&ap);
        for i in 0..x.len() {
            for k in 0..3 {
                x[i][k] += alpha[k] * p[i][k];
                r[i][k] -= alpha[k] * atap[i][k];
            }
        }
        let next = dot3(&r, &r);
        let beta: [f64; 3] =
            std::array::from_fn(|k| if rr[k] > 0.0 { next[k] / rr[k] } else { 0.0 });
        for i in 0..p.len() {
            for k in 0..3 {
                p[i][k] = r[i][k] + beta[k] * p[i][k];
            }
        }
        rr = next;
    }
    if x.iter().all(|v| v.iter().all(|c| c.is_finite())) {
        mesh.positions[first..].copy_from_slice(&x);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::vec3::norm;
    use crate::shapes;

    /// A unit icosphere whose vertices within `cap` of the north pole are free, moved to
    /// the pole's tangent plane (a flat start), and the index of the first free vertex.
    fn sphere_with_flattened_cap(cap: f64) -> (TriMesh, usize) {
        let sphere = shapes::icosphere(4, 1.0);
        // Renumber: fixed vertices first, then the cap's.
        let (mut fixed, mut free): (Vec<usize>, Vec<usize>) =
            (0..sphere.n_vertices()).partition(|&v| sphere.positions[v][2] < 1.0 - cap);
        let first = fixed.len();
        fixed.append(&mut free);
        let mut new_of = vec![0u32; sphere.n_vertices()];
        for (new, &old) in fixed.iter().enumerate() {
            new_of[old] = new as u32;
        }
        let positions = fixed
            .iter()
            .enumerate()
            .map(|(new, &old)| {
                let p = sphere.positions[old];
                if new >= first {
                    [p[0], p[1], 1.0 - cap]
                } else {
                    p
                }
            })
            .collect();
        let faces = sphere
            .faces
            .iter()
            .map(|f| f.map(|v| new_of[v as usize]))
            .collect();
        (TriMesh::new(positions, faces), first)
    }

    fn max_radius_error(mesh: &TriMesh, first: usize) -> f64 {
        mesh.positions[first..]
            .iter()
            .map(|&p| (norm(p) - 1.0).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn thin_plate_restores_a_spherical_cap_the_membrane_flattens() {
        let (flat, first) = sphere_with_flattened_cap(0.3);
        assert!(flat.n_vertices() - first > 100);
        let mut membrane_only = flat.clone();
        let system = Neighbourhoods::gather(&membrane_only, first);
        membrane(&mut membrane_only, &system);
        let mut faired = flat.clone();
        fair(&mut faired, first);
        let (m, t) = (
            max_radius_error(&membrane_only, first),
            max_radius_error(&faired, first),
        );
        // A thin plate reproduces the cap's quadratic part exactly; what remains is the
        // sphere's quartic term, about r^4 / 8 = 0.03 at this cap's rim radius r = 0.71.
        assert!(t < 0.045, "thin plate off the sphere by {t}");
        assert!(m > 4.0 * t, "membrane {m} vs thin plate {t}");
        // Fixed vertices never move.
        assert_eq!(faired.positions[..first], flat.positions[..first]);
    }

    #[test]
    fn nothing_free_changes_nothing() {
        let sphere = shapes::icosphere(2, 1.0);
        let mut copy = sphere.clone();
        fair(&mut copy, sphere.n_vertices());
        assert_eq!(copy, sphere);
    }
}
