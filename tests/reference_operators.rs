//! Reference parity of the per-shape operators (Laplacian, mass, frames, gradX/gradY) against
//! the official-code fixtures, plus analytic and invariance checks of normals, frames and
//! gradient operators that need no data.
//!
//! Tolerances come from `shared/reference/README.md` section 3.

mod common;

use std::time::Instant;

use faer::sparse::{SparseColMat, SparseRowMat};
use pdcmatch::TriMesh;
use pdcmatch::shapes;
use pdcmatch::spectral::frames::{near_frame_switch, tangent_frames, vertex_normals};
use pdcmatch::spectral::gradient::{
    GRAD_REGULARIZATION, GradientOperators, gradient_operators, gradient_operators_with_eps,
};
use pdcmatch::spectral::laplacian::{cotan_laplacian, lumped_mass};

/// Sorted `(row, col, val)` of a CSC matrix.
fn csc_coo(a: &SparseColMat<usize, f64>) -> Vec<(usize, usize, f64)> {
    let mut v: Vec<_> = a
        .as_ref()
        .triplet_iter()
        .map(|t| (t.row, t.col, *t.val))
        .collect();
    v.sort_by_key(|&(r, c, _)| (r, c));
    v
}

/// `(row, col, val)` of a CSR matrix, already sorted by construction.
fn csr_coo(a: &SparseRowMat<usize, f64>) -> Vec<(usize, usize, f64)> {
    let sym = a.symbolic();
    let (rp, ci, val) = (sym.row_ptr(), sym.col_idx(), a.val());
    let mut out = Vec::with_capacity(val.len());
    for r in 0..a.nrows() {
        for k in rp[r]..rp[r + 1] {
            out.push((r, ci[k], val[k]));
        }
    }
    out
}

fn fixture_coo(c: &common::Coo) -> Vec<(usize, usize, f64)> {
    let mut v: Vec<_> = (0..c.vals.len())
        .map(|k| (c.rows[k], c.cols[k], c.vals[k]))
        .collect();
    v.sort_by_key(|&(r, c, _)| (r, c));
    v
}

fn assert_same_pattern(
    ours: &[(usize, usize, f64)],
    reference: &[(usize, usize, f64)],
    what: &str,
) {
    assert_eq!(ours.len(), reference.len(), "{what}: nnz differs");
    for (a, b) in ours.iter().zip(reference) {
        assert_eq!((a.0, a.1), (b.0, b.1), "{what}: pattern differs");
    }
}

fn parity(shape: &str) {
    let Some(shared) = common::shared_dir("reference_operators::parity") else {
        return;
    };
    let mesh = common::fixture_mesh(&shared, shape);
    let n = mesh.n_vertices();

    // Laplacian: identical pattern, values rel <= 1e-6 of the largest |entry|.
    let lap = cotan_laplacian(&mesh).unwrap();
    let ours = csc_coo(&lap);
    let reference = fixture_coo(&common::read_coo(&common::shape_file(
        &shared,
        shape,
        "laplacian",
    )));
    assert_same_pattern(&ours, &reference, "L");
    let max_abs = reference.iter().map(|e| e.2.abs()).fold(0.0, f64::max);
    let l_err = ours
        .iter()
        .zip(&reference)
        .map(|(a, b)| (a.2 - b.2).abs())
        .fold(0.0, f64::max)
        / max_abs;
    assert!(l_err <= 1e-6, "{shape} L: max err {l_err:e} of max abs");

    // Mass: elementwise relative <= 1e-6.
    let mass = lumped_mass(&mesh);
    let mass_ref = common::read_tensor(&common::shape_file(&shared, shape, "mass"), "mass").f64;
    let m_err = mass
        .iter()
        .zip(&mass_ref)
        .map(|(a, b)| (a - b).abs() / b.abs())
        .fold(0.0, f64::max);
    assert!(m_err <= 1e-6, "{shape} mass: max rel err {m_err:e}");

    // Frames: abs <= 1e-5. The normal row must always match; basis rows may differ only for
    // vertices next to the |n.e_x| = 0.9 switch (float32 reference), at most a handful.
    let frames = tangent_frames(&mesh);
    let fr = common::read_tensor(&common::shape_file(&shared, shape, "frames"), "frames").f64;
    assert_eq!(fr.len(), n * 9);
    let (mut normal_err, mut basis_err, mut switched) = (0.0f64, 0.0f64, Vec::new());
    for (i, f) in frames.iter().enumerate() {
        let row_err = |r: usize| {
            (0..3)
                .map(|c| (f[r][c] - fr[i * 9 + r * 3 + c]).abs())
                .fold(0.0, f64::max)
        };
        normal_err = normal_err.max(row_err(2));
        let b = row_err(0).max(row_err(1));
        if b > 1e-5 {
            assert!(
                near_frame_switch(f[2], 1e-5),
                "{shape} vertex {i}: basis differs by {b:e} away from the switch (n = {:?})",
                f[2]
            );
            switched.push(i);
        } else {
            basis_err = basis_err.max(b);
        }
    }
    assert!(
        normal_err <= 1e-5,
        "{shape} normals: max abs err {normal_err:e}"
    );
    assert!(
        basis_err <= 1e-5,
        "{shape} basis: max abs err {basis_err:e}"
    );
    assert!(
        switched.len() <= 5,
        "{shape}: {} switched frames",
        switched.len()
    );

    // gradX / gradY: same pattern as L, rel Frobenius <= 1e-5 over non-switched rows.
    let t0 = Instant::now();
    let ops = gradient_operators(&mesh, &frames, &lap).unwrap();
    let dt = t0.elapsed();
    for (which, op) in [("gradX", &ops.grad_x), ("gradY", &ops.grad_y)] {
        let ours = csr_coo(op);
        let reference = fixture_coo(&common::read_coo(&common::shape_file(
            &shared, shape, which,
        )));
        assert_same_pattern(&ours, &reference, which);
        let (mut num, mut den, mut max_entry, mut max_ref) = (0.0, 0.0, 0.0f64, 0.0f64);
        for (a, b) in ours.iter().zip(&reference) {
            if switched.contains(&a.0) {
                continue;
            }
            num += (a.2 - b.2).powi(2);
            den += b.2 * b.2;
            max_entry = max_entry.max((a.2 - b.2).abs());
            max_ref = max_ref.max(b.2.abs());
        }
        let rel = (num / den).sqrt();
        eprintln!(
            "{shape} {which}: rel Frobenius {rel:.2e}, max entry err {:.2e} of max abs \
             (tol 1e-5); L err {l_err:.1e}, mass err {m_err:.1e}, normal err {normal_err:.1e}, \
             basis err {basis_err:.1e}, switched rows {}",
            max_entry / max_ref,
            switched.len()
        );
        assert!(rel <= 1e-5, "{shape} {which}: rel Frobenius {rel:e}");
    }
    eprintln!("{shape}: gradient_operators on {n} vertices took {dt:?}");
    // Loose bound so the test can catch an accidental O(n^2) (target < 15 ms, unloaded).
    assert!(dt.as_secs_f64() < 0.25, "gradient_operators took {dt:?}");
}

#[test]
fn parity_tr_reg_080() {
    parity("tr_reg_080");
}

#[test]
fn parity_tr_reg_081() {
    parity("tr_reg_081");
}

fn ops_of(mesh: &TriMesh, eps: f64) -> GradientOperators {
    let lap = cotan_laplacian(mesh).unwrap();
    gradient_operators_with_eps(mesh, &tangent_frames(mesh), &lap, eps).unwrap()
}

fn apply(op: &SparseRowMat<usize, f64>, f: &[f64]) -> Vec<f64> {
    let sym = op.symbolic();
    let (rp, ci, val) = (sym.row_ptr(), sym.col_idx(), op.val());
    (0..op.nrows())
        .map(|r| (rp[r]..rp[r + 1]).map(|k| val[k] * f[ci[k]]).sum())
        .collect()
}

fn dot3(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Gradient of a linear function `f(p) = g . p` in each vertex's frame, at interior vertices.
/// The fit is exact for linear fields up to the 1e-5 Tikhonov bias, which is ~1e-6 relative
/// at unit edge length. Tolerance: 1e-3 relative to |g|.
fn check_linear_gradient(mesh: &TriMesh, g: [f64; 3], interior: impl Fn(usize) -> bool) -> f64 {
    let ops = ops_of(mesh, GRAD_REGULARIZATION);
    let frames = tangent_frames(mesh);
    let f: Vec<f64> = mesh.positions.iter().map(|&p| dot3(g, p)).collect();
    let (gx, gy) = (apply(&ops.grad_x, &f), apply(&ops.grad_y, &f));
    let gn = dot3(g, g).sqrt();
    let mut worst = 0.0f64;
    for (i, fr) in frames.iter().enumerate().filter(|(i, _)| interior(*i)) {
        let (ex, ey) = (dot3(g, fr[0]), dot3(g, fr[1]));
        worst = worst.max(((gx[i] - ex).powi(2) + (gy[i] - ey).powi(2)).sqrt() / gn);
    }
    assert!(worst <= 1e-3, "linear gradient rel err {worst:e}");
    worst
}

#[test]
fn linear_functions_on_flat_grids() {
    let (nx, ny) = (21, 17);
    let mesh = shapes::grid(nx, ny, 20.0, 16.0); // unit spacing
    let interior = |i: usize| {
        let (x, y) = (i % nx, i / nx);
        x > 0 && y > 0 && x < nx - 1 && y < ny - 1
    };
    let a = check_linear_gradient(&mesh, [0.7, -1.3, 0.0], interior);
    // Tilted and moved, so frames are not axis-aligned; g lies in the new plane.
    let moved = shapes::rigid(&mesh, [1.0, 2.0, 0.5], 0.8, [3.0, -1.0, 2.0]);
    let rot = rotation_of([1.0, 2.0, 0.5], 0.8);
    let g = mat_vec(&rot, [0.7, -1.3, 0.0]);
    let b = check_linear_gradient(&moved, g, interior);
    eprintln!("linear gradient rel err: axis-aligned {a:.2e}, tilted {b:.2e} (tol 1e-3)");
}

/// The rotation `shapes::rigid` applies, read off by moving the unit vectors.
fn rotation_of(axis: [f64; 3], angle: f64) -> [[f64; 3]; 3] {
    let probe = TriMesh::new(
        vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        vec![],
    );
    let moved = shapes::rigid(&probe, axis, angle, [0.0; 3]);
    let mut r = [[0.0; 3]; 3];
    for (c, col) in moved.positions[1..].iter().enumerate() {
        for (row, value) in col.iter().enumerate() {
            r[row][c] = *value;
        }
    }
    r
}

fn mat_vec(r: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    [dot3(r[0], v), dot3(r[1], v), dot3(r[2], v)]
}

#[test]
fn icosphere_normals_are_radial_and_frames_orthonormal() {
    let mesh = shapes::icosphere(4, 1.0);
    let normals = vertex_normals(&mesh);
    let mut worst_radial = 0.0f64;
    for (p, nrm) in mesh.positions.iter().zip(&normals) {
        let r = dot3(*p, *p).sqrt();
        let d: f64 = (0..3).map(|k| (nrm[k] - p[k] / r).powi(2)).sum();
        worst_radial = worst_radial.max(d.sqrt());
    }
    assert!(worst_radial <= 1e-2, "normal vs radial: {worst_radial:e}");
    let mut worst_ortho = 0.0f64;
    for f in tangent_frames(&mesh) {
        for a in 0..3 {
            for b in 0..3 {
                let want = if a == b { 1.0 } else { 0.0 };
                worst_ortho = worst_ortho.max((dot3(f[a], f[b]) - want).abs());
            }
        }
    }
    assert!(
        worst_ortho <= 1e-10,
        "frame orthonormality: {worst_ortho:e}"
    );
    eprintln!(
        "icosphere(4): normal vs radial {worst_radial:.2e} (tol 1e-2), orthonormality {worst_ortho:.1e}"
    );
}

fn max_abs_diff(a: &[(usize, usize, f64)], b: &[(usize, usize, f64)], s: f64) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            assert_eq!((x.0, x.1), (y.0, y.1));
            (x.2 - s * y.2).abs()
        })
        .fold(0.0, f64::max)
}

#[test]
fn gradient_operators_scale_as_one_over_s() {
    let mesh = shapes::torus(30, 14, 3.0, 1.2);
    let s = 3.7;
    let big = shapes::scaled(&mesh, s);
    let max = |v: &[(usize, usize, f64)]| v.iter().map(|e| e.2.abs()).fold(0.0, f64::max);
    // Exact homogeneity once the absolute regularizer is scaled with the mesh.
    let base = ops_of(&mesh, GRAD_REGULARIZATION);
    let exact = ops_of(&big, GRAD_REGULARIZATION * s * s);
    for (a, b) in [(&exact.grad_x, &base.grad_x), (&exact.grad_y, &base.grad_y)] {
        let (a, b) = (csr_coo(a), csr_coo(b));
        let err = max_abs_diff(&a, &b, 1.0 / s) / max(&b);
        assert!(err <= 1e-12, "scaled eps: {err:e}");
    }
    // With the fixed reference 1e-5 the bias is ~eps / |edge|^2, here ~1e-5 relative.
    let fixed = ops_of(&big, GRAD_REGULARIZATION);
    let (a, b) = (csr_coo(&fixed.grad_x), csr_coo(&base.grad_x));
    let err = max_abs_diff(&a, &b, 1.0 / s) / max(&b);
    eprintln!("1/s scaling with fixed eps: max rel entry err {err:.2e} (tol 1e-4)");
    assert!(err <= 1e-4, "fixed eps: {err:e}");
}

#[test]
fn normals_and_gradient_magnitudes_follow_rigid_motions() {
    let mesh = shapes::bend(&shapes::grid(25, 15, 2.0, 1.2), 0.9);
    let (axis, angle) = ([0.3, -1.0, 0.4], 1.1);
    let moved = shapes::rigid(&mesh, axis, angle, [0.5, 2.0, -3.0]);
    let rot = rotation_of(axis, angle);
    let (n0, n1) = (vertex_normals(&mesh), vertex_normals(&moved));
    let mut worst = 0.0f64;
    for (a, b) in n0.iter().zip(&n1) {
        let ra = mat_vec(&rot, *a);
        worst = worst.max((0..3).map(|k| (ra[k] - b[k]).abs()).fold(0.0, f64::max));
    }
    assert!(worst <= 1e-12, "rotated normals: {worst:e}");
    // The tangent basis itself is tied to e_x (not rotation-covariant), but it stays in the
    // rotated tangent plane, so per-vertex gradient magnitudes are invariant.
    for (f, nrm) in tangent_frames(&moved).iter().zip(&n1) {
        assert!(dot3(f[0], *nrm).abs() < 1e-12 && dot3(f[1], *nrm).abs() < 1e-12);
    }
    let field: Vec<f64> = mesh
        .positions
        .iter()
        .map(|p| (3.0 * p[0]).sin() + p[1] * p[2] + 0.5 * p[1] * p[1])
        .collect();
    let (o0, o1) = (
        ops_of(&mesh, GRAD_REGULARIZATION),
        ops_of(&moved, GRAD_REGULARIZATION),
    );
    let mag = |o: &GradientOperators| {
        let (x, y) = (apply(&o.grad_x, &field), apply(&o.grad_y, &field));
        x.iter()
            .zip(&y)
            .map(|(a, b)| a.hypot(*b))
            .collect::<Vec<_>>()
    };
    let (m0, m1) = (mag(&o0), mag(&o1));
    let scale = m0.iter().fold(0.0f64, |a, &b| a.max(b));
    let err = m0
        .iter()
        .zip(&m1)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max)
        / scale;
    assert!(
        err <= 1e-10,
        "gradient magnitude under rigid motion: {err:e}"
    );
    eprintln!("rigid motion: normals {worst:.1e} (tol 1e-12), |grad f| {err:.1e} (tol 1e-10)");
}

#[test]
fn isolated_vertex_gets_a_finite_zero_row() {
    let mut mesh = shapes::icosphere(1, 1.0);
    mesh.positions.push([4.0, 0.0, 0.0]);
    let ops = ops_of(&mesh, GRAD_REGULARIZATION);
    let last = mesh.n_vertices() - 1;
    for op in [&ops.grad_x, &ops.grad_y] {
        let coo = csr_coo(op);
        assert!(coo.iter().all(|e| e.2.is_finite()));
        let row: Vec<_> = coo.iter().filter(|e| e.0 == last).collect();
        assert_eq!(row.len(), 1, "isolated row holds just its diagonal");
        assert_eq!(row[0].2, 0.0);
    }
    // Shape mismatch is a typed error, not a panic.
    let lap = cotan_laplacian(&mesh).unwrap();
    assert!(gradient_operators(&mesh, &tangent_frames(&mesh)[1..], &lap).is_err());
}
