//! Procedural meshes: analytic test shapes (sphere, torus, grid), a zoo of awkward meshes for
//! robustness tests, the built-in pair the service uses for its readiness self-test, and the
//! example pair `pdcmatch example` writes (a four-legged creature in two poses).

use std::collections::HashMap;

use crate::mesh::TriMesh;

/// Icosphere of the given radius: the icosahedron with every triangle split into four
/// `subdivisions` times, vertices projected onto the sphere.
/// `n_vertices = 10 * 4^s + 2`, `n_faces = 20 * 4^s`; closed, genus 0.
pub fn icosphere(subdivisions: u32, radius: f64) -> TriMesh {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let positions: Vec<[f64; 3]> = vec![
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ];
    let faces: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    let mut mesh = TriMesh::new(positions, faces);
    for _ in 0..subdivisions {
        mesh = subdivide_midpoint(&mesh);
    }
    let TriMesh {
        mut positions,
        faces,
    } = mesh;
    for p in &mut positions {
        let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        *p = [radius * p[0] / r, radius * p[1] / r, radius * p[2] / r];
    }
    TriMesh::new(positions, faces)
}

/// Torus with major radius `big_r` and minor radius `small_r`, sampled on a regular
/// `n_major x n_minor` grid; closed, genus 1.
pub fn torus(n_major: usize, n_minor: usize, big_r: f64, small_r: f64) -> TriMesh {
    use std::f64::consts::TAU;
    let mut positions = Vec::with_capacity(n_major * n_minor);
    for i in 0..n_major {
        let u = TAU * i as f64 / n_major as f64;
        for j in 0..n_minor {
            let v = TAU * j as f64 / n_minor as f64;
            let r = big_r + small_r * v.cos();
            positions.push([r * u.cos(), r * u.sin(), small_r * v.sin()]);
        }
    }
    let idx = |i: usize, j: usize| ((i % n_major) * n_minor + (j % n_minor)) as u32;
    let mut faces = Vec::with_capacity(2 * n_major * n_minor);
    for i in 0..n_major {
        for j in 0..n_minor {
            faces.push([idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)]);
            faces.push([idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)]);
        }
    }
    TriMesh::new(positions, faces)
}

/// Flat `width x height` rectangle in the z = 0 plane, `nx x ny` vertices, alternating
/// diagonals (so the mesh has no preferred direction); one boundary loop.
pub fn grid(nx: usize, ny: usize, width: f64, height: f64) -> TriMesh {
    let mut positions = Vec::with_capacity(nx * ny);
    for j in 0..ny {
        for i in 0..nx {
            positions.push([
                width * i as f64 / (nx - 1) as f64,
                height * j as f64 / (ny - 1) as f64,
                0.0,
            ]);
        }
    }
    let idx = |i: usize, j: usize| (j * nx + i) as u32;
    let mut faces = Vec::with_capacity(2 * (nx - 1) * (ny - 1));
    for j in 0..ny - 1 {
        for i in 0..nx - 1 {
            let (a, b, c, d) = (idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1));
            if (i + j) % 2 == 0 {
                faces.push([a, b, c]);
                faces.push([a, c, d]);
            } else {
                faces.push([a, b, d]);
                faces.push([b, c, d]);
            }
        }
    }
    TriMesh::new(positions, faces)
}

/// Bends a mesh smoothly: rotates each point about the y axis by an angle proportional to its
/// x coordinate (`angle = strength * x`). An isometry-like, smooth, non-rigid deformation.
pub fn bend(mesh: &TriMesh, strength: f64) -> TriMesh {
    let positions = mesh
        .positions
        .iter()
        .map(|&[x, y, z]| {
            let a = strength * x;
            let (s, c) = a.sin_cos();
            // Bend around the axis through (0, y, 1/strength) so arc length along x is kept.
            if strength.abs() < 1e-12 {
                [x, y, z]
            } else {
                let r = 1.0 / strength - z;
                [r * s, y, 1.0 / strength - r * c]
            }
        })
        .collect();
    TriMesh::new(positions, mesh.faces.clone())
}

/// Midpoint (1-to-4) subdivision without smoothing: the surface is unchanged, the vertex count
/// grows about fourfold. Original vertices keep their indices; new ones follow.
pub fn subdivide_midpoint(mesh: &TriMesh) -> TriMesh {
    let mut positions = mesh.positions.clone();
    let mut midpoint: HashMap<(u32, u32), u32> = HashMap::with_capacity(mesh.faces.len() * 2);
    let mut mid = |a: u32, b: u32, positions: &mut Vec<[f64; 3]>| -> u32 {
        *midpoint.entry((a.min(b), a.max(b))).or_insert_with(|| {
            let (pa, pb) = (positions[a as usize], positions[b as usize]);
            positions.push([
                0.5 * (pa[0] + pb[0]),
                0.5 * (pa[1] + pb[1]),
                0.5 * (pa[2] + pb[2]),
            ]);
            (positions.len() - 1) as u32
        })
    };
    let mut faces = Vec::with_capacity(mesh.faces.len() * 4);
    for &[a, b, c] in &mesh.faces {
        let ab = mid(a, b, &mut positions);
        let bc = mid(b, c, &mut positions);
        let ca = mid(c, a, &mut positions);
        faces.extend_from_slice(&[[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
    }
    TriMesh::new(positions, faces)
}

/// Awkward meshes every operator must survive without NaN: `(name, mesh)`.
pub fn zoo() -> Vec<(&'static str, TriMesh)> {
    let mut out = Vec::new();
    out.push(("boundary_grid", grid(12, 9, 1.0, 0.7)));

    // Three triangles sharing the edge (0, 1): a non-manifold edge, plus a closing cap.
    let mut nm = icosphere(1, 1.0);
    let n = nm.positions.len() as u32;
    let (a, b) = (nm.faces[0][0], nm.faces[0][1]);
    nm.positions.push([0.0, 0.0, 2.0]);
    nm.faces.push([a, b, n]);
    out.push(("non_manifold_edge", nm));

    let mut iso = icosphere(2, 1.0);
    iso.positions.push([3.0, 0.0, 0.0]);
    out.push(("isolated_vertex", iso));

    let mut two = icosphere(2, 1.0);
    let offset = two.positions.len() as u32;
    let other = torus(16, 8, 1.0, 0.3);
    two.positions
        .extend(other.positions.iter().map(|p| [p[0] + 4.0, p[1], p[2]]));
    two.faces
        .extend(other.faces.iter().map(|f| f.map(|i| i + offset)));
    out.push(("two_components", two));

    // A grid whose middle column is squeezed into slivers (aspect ratio ~1e6).
    let mut sliver = grid(10, 10, 1.0, 1.0);
    for p in &mut sliver.positions {
        let i = (p[0] * 9.0).round() as i64;
        if i == 5 {
            p[0] = 4.0 / 9.0 + 1e-7;
        }
    }
    out.push(("slivers", sliver));

    let tiny = scaled(&icosphere(2, 1.0), 1e-8);
    out.push(("scale_1e-8", tiny));
    let huge = scaled(&torus(20, 10, 1.0, 0.4), 1e8);
    out.push(("scale_1e8", huge));
    out
}

/// Uniformly scaled copy.
pub fn scaled(mesh: &TriMesh, s: f64) -> TriMesh {
    let positions = mesh.positions.iter().map(|p| p.map(|c| c * s)).collect();
    TriMesh::new(positions, mesh.faces.clone())
}

/// Rigidly moved copy: rotation by `angle` about the unit `axis`, then translation.
pub fn rigid(mesh: &TriMesh, axis: [f64; 3], angle: f64, translation: [f64; 3]) -> TriMesh {
    let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    let [x, y, z] = axis.map(|c| c / n);
    let (s, c) = angle.sin_cos();
    let t = 1.0 - c;
    let r = [
        [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
        [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
        [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
    ];
    let positions = mesh
        .positions
        .iter()
        .map(|p| {
            let mut q = translation;
            for (i, qi) in q.iter_mut().enumerate() {
                *qi += r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2];
            }
            q
        })
        .collect();
    TriMesh::new(positions, mesh.faces.clone())
}

fn sub3(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross3(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot3(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `p` rotated by `angle` (radians) about the unit `axis` through `pivot` (Rodrigues).
fn rotate_about(p: [f64; 3], pivot: [f64; 3], axis: [f64; 3], angle: f64) -> [f64; 3] {
    let v = sub3(p, pivot);
    let (s, c) = angle.sin_cos();
    let kxv = cross3(axis, v);
    let kv = dot3(axis, v);
    [0, 1, 2].map(|i| pivot[i] + v[i] * c + kxv[i] * s + axis[i] * kv * (1.0 - c))
}

/// Loop subdivision of a closed triangle mesh: every triangle split into four, vertices moved
/// by Loop's weights, so a coarse cage becomes a smooth surface (about four times the vertices
/// per level). Original vertices keep their indices; edge vertices follow in the order their
/// edges first appear in the face list. Deterministic. On boundary edges (not used here) new
/// vertices are plain midpoints and boundary vertices get the interior rule.
pub fn loop_subdivide(mesh: &TriMesh) -> TriMesh {
    let n = mesh.positions.len();
    let mut neighbours: Vec<Vec<u32>> = vec![Vec::new(); n];
    let mut edge_index: HashMap<(u32, u32), u32> = HashMap::with_capacity(mesh.faces.len() * 2);
    // (a, b, the corners opposite the edge) in first-seen order; the map is only looked up.
    let mut edges: Vec<(u32, u32, Vec<u32>)> = Vec::with_capacity(mesh.faces.len() * 3 / 2);
    let mut faces = Vec::with_capacity(4 * mesh.faces.len());
    for &[a, b, c] in &mesh.faces {
        let mut mid = |x: u32, y: u32, opposite: u32| -> u32 {
            let key = (x.min(y), x.max(y));
            let id = *edge_index.entry(key).or_insert_with(|| {
                edges.push((key.0, key.1, Vec::new()));
                (n + edges.len() - 1) as u32
            });
            edges[id as usize - n].2.push(opposite);
            id
        };
        let ab = mid(a, b, c);
        let bc = mid(b, c, a);
        let ca = mid(c, a, b);
        faces.extend_from_slice(&[[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        for (x, y) in [(a, b), (b, c), (c, a)] {
            if !neighbours[x as usize].contains(&y) {
                neighbours[x as usize].push(y);
            }
            if !neighbours[y as usize].contains(&x) {
                neighbours[y as usize].push(x);
            }
        }
    }
    let p = &mesh.positions;
    let mut positions = Vec::with_capacity(n + edges.len());
    for (i, nb) in neighbours.iter().enumerate() {
        if nb.is_empty() {
            positions.push(p[i]);
            continue;
        }
        let k = nb.len() as f64;
        let w = 0.375 + 0.25 * (std::f64::consts::TAU / k).cos();
        let beta = (0.625 - w * w) / k;
        let mut q = p[i].map(|c| c * (1.0 - k * beta));
        for &j in nb {
            for a in 0..3 {
                q[a] += beta * p[j as usize][a];
            }
        }
        positions.push(q);
    }
    for (a, b, opposite) in &edges {
        let (pa, pb) = (p[*a as usize], p[*b as usize]);
        positions.push(match opposite[..] {
            [c, d] => {
                let (pc, pd) = (p[c as usize], p[d as usize]);
                [0, 1, 2].map(|i| 0.375 * (pa[i] + pb[i]) + 0.125 * (pc[i] + pd[i]))
            }
            _ => [0, 1, 2].map(|i| 0.5 * (pa[i] + pb[i])),
        });
    }
    TriMesh::new(positions, faces)
}

/// A closed quad control cage built by extruding faces.
struct Cage {
    positions: Vec<[f64; 3]>,
    quads: Vec<[u32; 4]>,
}

impl Cage {
    fn centroid(&self, f: usize) -> [f64; 3] {
        let mut c = [0.0; 3];
        for i in self.quads[f] {
            for a in 0..3 {
                c[a] += 0.25 * self.positions[i as usize][a];
            }
        }
        c
    }

    fn normal_of(&self, q: [u32; 4]) -> [f64; 3] {
        let p = q.map(|i| self.positions[i as usize]);
        cross3(sub3(p[2], p[0]), sub3(p[3], p[1]))
    }

    /// Adds the quad with corners in cyclic order `q`, reversed if needed so that its normal
    /// points along `outward`.
    fn quad(&mut self, q: [u32; 4], outward: [f64; 3]) -> usize {
        let q = if dot3(self.normal_of(q), outward) < 0.0 {
            [q[0], q[3], q[2], q[1]]
        } else {
            q
        };
        self.quads.push(q);
        self.quads.len() - 1
    }

    /// Extrudes quad `f` by `offset`, the new cap scaled by `scale` about the old face's centre.
    /// The cap takes `f`'s place and four side quads are added; returns their indices.
    fn extrude(&mut self, f: usize, offset: [f64; 3], scale: f64) -> [usize; 4] {
        let q = self.quads[f];
        let c = self.centroid(f);
        let first = self.positions.len() as u32;
        for &i in &q {
            let p = self.positions[i as usize];
            self.positions
                .push([0, 1, 2].map(|a| c[a] + scale * (p[a] - c[a]) + offset[a]));
        }
        let cap = [first, first + 1, first + 2, first + 3];
        self.quads[f] = cap;
        [0, 1, 2, 3].map(|e| {
            let (a, b) = (q[e], q[(e + 1) % 4]);
            self.quads.push([a, b, cap[(e + 1) % 4], cap[e]]);
            self.quads.len() - 1
        })
    }

    /// The quad among `candidates` whose normal points most along `dir`.
    fn facing(&self, candidates: &[usize], dir: [f64; 3]) -> usize {
        let score = |f: usize| {
            let n = self.normal_of(self.quads[f]);
            dot3(n, dir) / dot3(n, n).sqrt().max(f64::MIN_POSITIVE)
        };
        let mut best = candidates[0];
        for &f in candidates {
            if score(f) > score(best) {
                best = f;
            }
        }
        best
    }
}

/// One joint of the creature: rotations about `pivot` applied to the cage vertices `distal`.
struct Joint {
    pivot: [f64; 3],
    distal: std::ops::Range<u32>,
    /// `(unit axis, radians at pose 1)`, applied in order.
    rotations: Vec<([f64; 3], f64)>,
}

/// A procedural four-legged creature (a body, four two-segment legs, a neck and head with one
/// ear, a three-segment tail), about 4.7 x 3 x 0.6 units at rest, 4482 vertices and 8960
/// faces, closed and manifold: a quad cage built by extrusion, posed joint by joint, then three
/// levels of [`loop_subdivide`]. `pose` scales every joint angle: 0 is the rest pose (legs
/// sprawled sideways, tail straight), 1 stands it up (legs down and bent at the knee, swung
/// forward and back, head turned and tilted, tail curled sideways and raised). The legs have
/// four different lengths and the ear is on one side only, so the shape has no intrinsic
/// symmetry (a symmetric shape has two equally good maps, its mirror included). Every pose has
/// the same triangulation and vertex order, so vertex `i` of one pose is vertex `i` of another.
pub fn creature(pose: f64) -> TriMesh {
    const X: [f64; 3] = [1.0, 0.0, 0.0];
    const Y: [f64; 3] = [0.0, 1.0, 0.0];
    const Z: [f64; 3] = [0.0, 0.0, 1.0];
    // Body: a 2.4 x 0.7 x 0.6 box in three cells along x; the head is at -x.
    let xs = [-1.2, -0.4, 0.4, 1.2];
    let (hy, hz) = (0.35, 0.3);
    let mut cage = Cage {
        positions: Vec::with_capacity(64),
        quads: Vec::with_capacity(64),
    };
    for &x in &xs {
        for y in [-hy, hy] {
            for z in [-hz, hz] {
                cage.positions.push([x, y, z]);
            }
        }
    }
    let id = |i: usize, y: usize, z: usize| (4 * i + 2 * y + z) as u32;
    let mut side = [[0usize; 2]; 3]; // [cell][0: -y (right), 1: +y (left)]
    for i in 0..3 {
        cage.quad(
            [id(i, 0, 1), id(i + 1, 0, 1), id(i + 1, 1, 1), id(i, 1, 1)],
            Z,
        );
        cage.quad(
            [id(i, 0, 0), id(i + 1, 0, 0), id(i + 1, 1, 0), id(i, 1, 0)],
            [0.0, 0.0, -1.0],
        );
        side[i][0] = cage.quad(
            [id(i, 0, 0), id(i + 1, 0, 0), id(i + 1, 0, 1), id(i, 0, 1)],
            [0.0, -1.0, 0.0],
        );
        side[i][1] = cage.quad(
            [id(i, 1, 0), id(i + 1, 1, 0), id(i + 1, 1, 1), id(i, 1, 1)],
            Y,
        );
    }
    let front = cage.quad(
        [id(0, 0, 0), id(0, 1, 0), id(0, 1, 1), id(0, 0, 1)],
        [-1.0, 0.0, 0.0],
    );
    let back = cage.quad([id(3, 0, 0), id(3, 1, 0), id(3, 1, 1), id(3, 0, 1)], X);

    // Joints are listed distal first: each rotates its vertices in the rest frame, so a
    // proximal joint applied later carries the distal ones along (forward kinematics).
    let mut joints: Vec<Joint> = Vec::new();
    // Legs out of the sides of the front and back cells, two segments each: front right,
    // front left, back right, back left (all lengths different).
    for (cell, ys, upper) in [(0, 0, 0.8), (0, 1, 0.5), (2, 0, 0.45), (2, 1, 0.7)] {
        let sign = if ys == 0 { -1.0 } else { 1.0 };
        let f = side[cell][ys];
        let hip = cage.centroid(f);
        let start = cage.positions.len() as u32;
        cage.extrude(f, [0.0, sign * upper, 0.0], 0.6);
        let knee = cage.centroid(f);
        cage.extrude(f, [0.0, sign * upper, 0.0], 0.85);
        let end = cage.positions.len() as u32;
        let swing = if cell == 0 { 0.35 } else { -0.3 } * sign;
        joints.push(Joint {
            pivot: knee,
            distal: start + 4..end,
            rotations: vec![(X, -0.7 * sign)],
        });
        joints.push(Joint {
            pivot: hip,
            distal: start..end,
            rotations: vec![(X, -0.9 * sign), (Z, swing)],
        });
    }
    // Neck and head out of the front, one ear on the head's left (+y) side.
    let neck_base = cage.centroid(front);
    let start = cage.positions.len() as u32;
    cage.extrude(front, [-0.35, 0.0, 0.05], 0.6);
    let neck_end = cage.centroid(front);
    let head_sides = cage.extrude(front, [-0.55, 0.0, 0.05], 1.3);
    let left = cage.facing(&head_sides, Y);
    cage.extrude(left, [0.0, 0.5, 0.2], 0.5);
    let end = cage.positions.len() as u32;
    joints.push(Joint {
        pivot: neck_end,
        distal: start + 4..end,
        rotations: vec![(Y, 0.3)],
    });
    joints.push(Joint {
        pivot: neck_base,
        distal: start..end,
        rotations: vec![(Z, 0.5)],
    });
    // Tail: three tapering segments out of the back, a joint at the base of each.
    let start = cage.positions.len() as u32;
    let mut pivots = Vec::with_capacity(3);
    for _ in 0..3 {
        pivots.push(cage.centroid(back));
        cage.extrude(back, [0.5, 0.0, 0.0], 0.6);
    }
    let end = cage.positions.len() as u32;
    for (j, &pivot) in pivots.iter().enumerate().rev() {
        joints.push(Joint {
            pivot,
            distal: start + 4 * j as u32..end,
            rotations: vec![(Z, 0.45), (Y, -0.15)],
        });
    }

    for joint in &joints {
        for i in joint.distal.clone() {
            let mut p = cage.positions[i as usize];
            for &(axis, angle) in &joint.rotations {
                p = rotate_about(p, joint.pivot, axis, angle * pose);
            }
            cage.positions[i as usize] = p;
        }
    }
    let faces = cage
        .quads
        .iter()
        .flat_map(|&[a, b, c, d]| [[a, b, c], [a, c, d]])
        .collect();
    let mut mesh = TriMesh::new(cage.positions, faces);
    for _ in 0..3 {
        mesh = loop_subdivide(&mesh);
    }
    mesh
}

/// The pair `pdcmatch example` writes: a near-isometric, non-rigid pair with a known answer.
pub struct ExamplePair {
    /// [`creature`] at rest (`pose` 0).
    pub template: TriMesh,
    /// [`creature`] standing (`pose` 1), its vertices listed in reverse order (a scan never
    /// shares the template's vertex order): scan vertex `i` is template vertex `n - 1 - i`.
    pub scan: TriMesh,
}

impl ExamplePair {
    /// The ground truth: the template vertex that scan vertex `i` corresponds to.
    pub fn template_vertex(&self, scan_vertex: usize) -> usize {
        self.scan.n_vertices() - 1 - scan_vertex
    }
}

/// The example pair (deterministic: the same meshes, bit for bit, on every run).
pub fn example_pair() -> ExamplePair {
    let template = creature(0.0);
    let posed = creature(1.0);
    let n = posed.n_vertices() as u32;
    let scan = TriMesh::new(
        posed.positions.iter().rev().copied().collect(),
        posed.faces.iter().map(|f| f.map(|i| n - 1 - i)).collect(),
    );
    ExamplePair { template, scan }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn icosphere_counts() {
        for s in 0..4 {
            let m = icosphere(s, 1.0);
            assert_eq!(m.n_vertices(), 10 * 4usize.pow(s) + 2);
            assert_eq!(m.n_faces(), 20 * 4usize.pow(s));
        }
    }

    #[test]
    fn torus_and_grid_counts() {
        let t = torus(10, 6, 1.0, 0.3);
        assert_eq!((t.n_vertices(), t.n_faces()), (60, 120));
        let g = grid(5, 4, 1.0, 1.0);
        assert_eq!((g.n_vertices(), g.n_faces()), (20, 24));
    }

    /// Every undirected edge in exactly two faces, once in each direction.
    fn closed_oriented_manifold(m: &TriMesh) -> bool {
        let mut directed: HashMap<(u32, u32), usize> = HashMap::new();
        for &[a, b, c] in &m.faces {
            for e in [(a, b), (b, c), (c, a)] {
                *directed.entry(e).or_default() += 1;
            }
        }
        directed
            .iter()
            .all(|(&(a, b), &count)| count == 1 && directed.get(&(b, a)) == Some(&1))
    }

    #[test]
    fn loop_subdivision_counts_and_stays_closed() {
        let m = icosphere(1, 1.0);
        let s = loop_subdivide(&m);
        // V' = V + E, F' = 4F; Euler characteristic kept.
        assert_eq!(s.n_vertices(), 42 + 120);
        assert_eq!(s.n_faces(), 4 * 80);
        assert!(closed_oriented_manifold(&s));
        // The original vertices move inwards (Loop smooths a convex polyhedron).
        let r = |p: [f64; 3]| dot3(p, p).sqrt();
        assert!(s.positions[..42].iter().all(|&p| r(p) < 1.0 && r(p) > 0.8));
    }

    #[test]
    fn creature_poses_share_connectivity_and_the_example_pair_is_deterministic() {
        let rest = creature(0.0);
        let posed = creature(1.0);
        assert_eq!((rest.n_vertices(), rest.n_faces()), (4482, 8960));
        assert_eq!(rest.faces, posed.faces);
        assert!(closed_oriented_manifold(&rest) && closed_oriented_manifold(&posed));
        assert_ne!(rest.positions, posed.positions);
        let pair = example_pair();
        assert_eq!(pair.template, rest);
        assert_eq!(pair.template, example_pair().template);
        assert_eq!(pair.scan, example_pair().scan);
        for i in [0, 17, 4481] {
            assert_eq!(
                pair.scan.positions[i],
                posed.positions[pair.template_vertex(i)]
            );
        }
        // Standing up: the feet go below the body.
        let lowest = |m: &TriMesh| m.positions.iter().map(|p| p[2]).fold(f64::MAX, f64::min);
        assert!(lowest(&rest) > -0.31 && lowest(&posed) < -0.8);
    }
}
