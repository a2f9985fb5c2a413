//! `pdcmatch remesh`: anisotropically remeshed copies of a set's shapes, with ground truth.
//!
//! FAUST_a and SCAPE_a mesh one side of each body about twice as coarsely as the other (on
//! FAUST_a the mean edge length doubles over the last quarter of the vertices along x). Their
//! shapes are test shapes, so settings meant for such meshes are chosen here on held-out
//! *training* shapes remeshed the same way: a target edge length that ramps from `dense` to
//! `coarse` across a plane normal to `--direction`, reached by half-edge collapses
//! ([`pdcmatch::remesh::decimate`]), optionally after midpoint subdivision so that the dense side
//! can be finer than the input, then tangential relaxation with Delaunay flips
//! ([`pdcmatch::remesh::relax`], [`pdcmatch::remesh::flip`]) for a remesher's triangle quality.
//! Each landmark goes to the output vertex nearest its input position (Euclidean; at most
//! about one coarse edge away), as FAUST_a's own truth was transferred; with `--relax 0` kept
//! vertices are input vertices and their landmarks stay exactly where they were.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use pdcmatch::eval::dataset::{BenchmarkSet, Correspondence, vts_text};
use pdcmatch::knn::nearest_vertices;
use pdcmatch::mesh::format::{ReadLimits, read_mesh_file};
use pdcmatch::mesh::write::write_off;
use pdcmatch::remesh::decimate::{
    DecimateParams, MEDIAN_OVER_BOUND, decimate_to_edge_length, median_edge, median_edge_where,
};
use pdcmatch::remesh::flip::{FlipParams, flip_to_delaunay};
use pdcmatch::remesh::relax::relax_onto;
use pdcmatch::shapes::subdivide_midpoint;

#[derive(clap::Args, Debug)]
pub struct RemeshArgs {
    /// Folder holding the source set (e.g. ../shared/data).
    #[arg(long)]
    data: PathBuf,
    /// Source set (a folder under --data), e.g. FAUST_r.
    #[arg(long)]
    set: String,
    /// Comma-separated shape names to remesh (e.g. tr_reg_075,tr_reg_076).
    #[arg(long, value_delimiter = ',', required = true)]
    shapes: Vec<String>,
    /// Output set folder: writes off/<name>.off and corres/<name>.vts (1-based).
    #[arg(long)]
    out: PathBuf,
    /// Midpoint subdivisions before decimating (each quarters the edge length).
    #[arg(long, default_value_t = 1)]
    subdivide: u32,
    /// Target edge length on the dense side, as a multiple of the input's median edge.
    #[arg(long, default_value_t = 0.9)]
    dense: f64,
    /// Target edge length on the coarse side, as a multiple of the input's median edge.
    #[arg(long, default_value_t = 1.9)]
    coarse: f64,
    /// Direction across which the density changes: x, y, z (the file's frame) or random (one
    /// seeded direction per shape, uniform on the sphere: for training augmentation).
    #[arg(long, default_value = "x")]
    direction: String,
    /// Seed of the random directions (with the shape's name).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where the coarse side starts: this quantile of the vertices' coordinate along the
    /// direction.
    #[arg(long, default_value_t = 0.6)]
    split: f64,
    /// Rounds of tangential relaxation (projected onto the subdivided input), with Delaunay
    /// flips before the first and after each, for a remesher's triangle quality (FAUST_r at
    /// FAUST_a's density: smallest angle's 10th percentile 26 -> 42 degrees, FAUST_a 44).
    /// 0: decimation only, so vertices are input vertices.
    #[arg(long, default_value_t = 3)]
    relax: usize,
    /// For shapes whose truth is the vertex order (SCAPE), keep every N-th vertex as a landmark.
    #[arg(long, default_value_t = 10)]
    landmarks_every: usize,
}

/// Most midpoint subdivisions (a 5k-vertex body becomes 320k vertices at 3).
const MAX_SUBDIVIDE: u32 = 3;

/// The unit direction named by `--direction`; `random` draws one per shape from blake3 of the
/// seed and the name, uniform on the sphere.
fn direction(name_of_dir: &str, seed: u64, shape: &str) -> [f64; 3] {
    match name_of_dir {
        "y" => [0.0, 1.0, 0.0],
        "z" => [0.0, 0.0, 1.0],
        "random" => {
            let h = blake3::hash(format!("{seed}:{shape}").as_bytes());
            let b = h.as_bytes();
            let unit = |i: usize| {
                let w = u64::from_le_bytes([
                    b[i],
                    b[i + 1],
                    b[i + 2],
                    b[i + 3],
                    b[i + 4],
                    b[i + 5],
                    b[i + 6],
                    b[i + 7],
                ]);
                (w >> 11) as f64 / (1u64 << 53) as f64
            };
            let z = 2.0 * unit(0) - 1.0;
            let phi = 2.0 * std::f64::consts::PI * unit(8);
            let r = (1.0 - z * z).max(0.0).sqrt();
            [r * phi.cos(), r * phi.sin(), z]
        }
        _ => [1.0, 0.0, 0.0],
    }
}

pub fn run(args: &RemeshArgs) -> anyhow::Result<()> {
    if !["x", "y", "z", "random"].contains(&args.direction.as_str()) {
        bail!("--direction is x, y, z or random, got {:?}", args.direction);
    }
    if !(args.dense > 0.0 && args.coarse > 0.0) {
        bail!("--dense and --coarse must be positive");
    }
    if args.subdivide > MAX_SUBDIVIDE {
        bail!(
            "--subdivide {} is over the limit of {MAX_SUBDIVIDE} (each level quadruples the mesh)",
            args.subdivide
        );
    }
    if !(0.0..=1.0).contains(&args.split) {
        bail!("--split is a quantile in [0, 1], got {}", args.split);
    }
    super::check_set_dir(&args.data, &args.set, None)?;
    let set = BenchmarkSet::open(&args.data.join(&args.set), Some(&args.set))?;
    for dir in ["off", "corres"] {
        std::fs::create_dir_all(args.out.join(dir))
            .with_context(|| format!("creating {}", args.out.join(dir).display()))?;
    }
    for name in &args.shapes {
        let entry = set
            .shape(name)
            .with_context(|| format!("{} has no shape {name}", args.set))?;
        remesh_one(args, name, &entry.mesh_path, &entry.correspondence)?;
    }
    Ok(())
}

fn remesh_one(
    args: &RemeshArgs,
    name: &str,
    path: &Path,
    truth: &Correspondence,
) -> anyhow::Result<()> {
    let (input, _) = read_mesh_file(path, &ReadLimits::default())
        .with_context(|| format!("reading {}", path.display()))?;
    let n_in = input.n_vertices();
    if n_in < 4 || input.n_faces() == 0 {
        bail!(
            "{name}: {n_in} vertices and {} faces is not a surface to remesh",
            input.n_faces()
        );
    }
    let landmarks_in = match truth {
        Correspondence::Landmarks(_) => truth.landmarks(n_in, name)?,
        Correspondence::Identity => (0..n_in as u32)
            .step_by(args.landmarks_every.max(1))
            .collect(),
    };
    let edge = median_edge(&input);
    let dir = direction(&args.direction, args.seed, name);
    let along_of = move |p: [f64; 3]| p[0] * dir[0] + p[1] * dir[1] + p[2] * dir[2];
    let mut along: Vec<f64> = input.positions.iter().map(|&p| along_of(p)).collect();
    along.sort_unstable_by(f64::total_cmp);
    let split_at = along[((along.len() - 1) as f64 * args.split).round() as usize];
    let extent = along[along.len() - 1] - along[0];
    // A short ramp (5 % of the extent) instead of a step, as FAUST_a's transition decile shows.
    let width = 0.05 * extent.max(f64::MIN_POSITIVE);
    // Collapsing every edge shorter than h leaves edges between h and about 2.5 h, median
    // about 1.6 h (measured on FAUST_r), so the collapse bound is the wanted median over 1.6.
    let bound = edge / MEDIAN_OVER_BOUND;
    let (dense, coarse) = (args.dense * bound, args.coarse * bound);
    let target = |p: [f64; 3]| {
        let t = ((along_of(p) - split_at) / width + 0.5).clamp(0.0, 1.0);
        let s = t * t * (3.0 - 2.0 * t);
        dense + (coarse - dense) * s
    };
    let mut fine = input.clone();
    for _ in 0..args.subdivide {
        fine = subdivide_midpoint(&fine);
    }
    let mut out = decimate_to_edge_length(&fine, target, &DecimateParams::default());
    let mut flips = 0;
    if args.relax > 0 {
        flips += flip_to_delaunay(&mut out.mesh, &FlipParams::default());
    }
    for _ in 0..args.relax {
        relax_onto(&mut out.mesh, &fine, 1);
        flips += flip_to_delaunay(&mut out.mesh, &FlipParams::default());
    }
    // Every landmark goes to the output vertex nearest its input position: a kept, unmoved
    // vertex is its own nearest (distance 0), the others are at most about an edge away.
    let landmark_positions: Vec<[f64; 3]> = landmarks_in
        .iter()
        .map(|&v| input.positions[v as usize])
        .collect();
    let landmarks_out = nearest_vertices(&landmark_positions, &out.mesh.positions)?;
    let (mut n_moved, mut max_moved) = (0usize, 0.0f64);
    for (&to, from) in landmarks_out.iter().zip(&landmark_positions) {
        let at = out.mesh.positions[to as usize];
        let d = (0..3)
            .map(|c| (at[c] - from[c]).powi(2))
            .sum::<f64>()
            .sqrt();
        if d > 0.0 {
            n_moved += 1;
        }
        max_moved = max_moved.max(d);
    }
    let vts = vts_text(&landmarks_out);
    let off_path = args.out.join("off").join(format!("{name}.off"));
    let vts_path = args.out.join("corres").join(format!("{name}.vts"));
    std::fs::write(&off_path, write_off(&out.mesh))
        .with_context(|| format!("writing {}", off_path.display()))?;
    std::fs::write(&vts_path, vts).with_context(|| format!("writing {}", vts_path.display()))?;
    let edge_dense = median_edge_where(&out.mesh, |p| along_of(p) < split_at - width);
    let edge_coarse = median_edge_where(&out.mesh, |p| along_of(p) > split_at + width);
    println!(
        "{name}: {n_in} -> {} vertices; median edge {:.4} dense side, {:.4} coarse side (input {:.4}); {} of {} landmarks moved to the nearest output vertex (at most {:.4}); {flips} Delaunay flips, smallest angle's 10th percentile {:.1} degrees",
        out.mesh.n_vertices(),
        edge_dense,
        edge_coarse,
        edge,
        n_moved,
        landmarks_in.len(),
        max_moved,
        smallest_angle_p10(&out.mesh),
    );
    Ok(())
}

/// The 10th percentile over faces of each face's smallest angle, in degrees.
fn smallest_angle_p10(mesh: &pdcmatch::mesh::TriMesh) -> f64 {
    let p = &mesh.positions;
    let mut smallest: Vec<f64> = mesh
        .faces
        .iter()
        .map(|f| {
            (0..3)
                .map(|k| {
                    let (a, b, c) = (
                        p[f[k] as usize],
                        p[f[(k + 1) % 3] as usize],
                        p[f[(k + 2) % 3] as usize],
                    );
                    let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
                    let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
                    let d = u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
                    let x = [
                        u[1] * v[2] - u[2] * v[1],
                        u[2] * v[0] - u[0] * v[2],
                        u[0] * v[1] - u[1] * v[0],
                    ];
                    (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt().atan2(d)
                })
                .fold(f64::INFINITY, f64::min)
                .to_degrees()
        })
        .collect();
    smallest.sort_unstable_by(f64::total_cmp);
    smallest.get(smallest.len() / 10).copied().unwrap_or(0.0)
}
