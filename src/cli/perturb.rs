//! `pdcmatch perturb`: perturbed copies of a set's shapes, with ground truth, as sets that
//! `pdcmatch eval` reads (the robustness suite; the kinds are [`pdcmatch::perturb`]).
//!
//! For each `--kind K` the set `<out>/<set>_<K>/` is written: `off/<name>.off`,
//! `corres/<name>.vts` (1-based; `0` where the point was cut away, see
//! [`pdcmatch::eval::dataset::NO_COUNTERPART`]), `train.txt` / `test.txt` with the written
//! shapes in the source set's split (so `eval --set <set>_<K>` tests the same shapes), and
//! `perturb.json` (what was done to each shape). Shapes with identity truth (SCAPE) get a
//! `.vts` with one line per input vertex. A directory that `perturb` wrote before is replaced;
//! any other existing, non-empty directory is refused.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use pdcmatch::eval::dataset::{BenchmarkSet, Correspondence, Split, vts_text};
use pdcmatch::mesh::format::{ReadLimits, read_mesh_file};
use pdcmatch::mesh::write::write_off;
use pdcmatch::perturb::{Kind, NO_COUNTERPART, Rng, carry_landmarks, perturb};

use super::eval::SplitArg;

/// The manifest written next to the shapes; its presence marks a directory as ours.
const MANIFEST: &str = "perturb.json";

#[derive(clap::Args, Debug)]
pub struct PerturbArgs {
    /// Folder holding the source set (e.g. ../shared/data).
    #[arg(long)]
    data: PathBuf,
    /// Source set (a folder under --data), e.g. FAUST_r.
    #[arg(long)]
    set: String,
    /// Perturbation(s), comma-separated: clean, eyeballs, hat, holes, partial, noise, decimate,
    /// subdivide, rigid, scale-small, scale-large, flip, unweld, topo-noise.
    #[arg(long, value_enum, value_delimiter = ',', required = true)]
    kind: Vec<Kind>,
    /// Parent folder of the output: each kind writes the set <out>/<set>_<kind>/.
    #[arg(long)]
    out: PathBuf,
    /// Seed; each shape draws from its own stream of (seed, kind, shape name).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Which shapes of the source set to perturb.
    #[arg(long, value_enum, default_value_t = SplitArg::Test)]
    split: SplitArg,
    /// Only the first N shapes of the split (in the split's order).
    #[arg(long)]
    limit: Option<usize>,
}

#[derive(serde::Serialize)]
struct ShapeRecord {
    name: String,
    n_vertices_in: usize,
    n_vertices: usize,
    n_faces: usize,
    n_landmarks: usize,
    landmarks_without_counterpart: usize,
    summary: String,
}

#[derive(serde::Serialize)]
struct Manifest<'a> {
    source_set: &'a str,
    source_dir: String,
    kind: &'static str,
    seed: u64,
    split: &'static str,
    shapes: Vec<ShapeRecord>,
}

pub fn run(args: &PerturbArgs) -> anyhow::Result<()> {
    super::check_set_dir(&args.data, &args.set, None)?;
    let source_dir = args.data.join(&args.set);
    let set = BenchmarkSet::open(&source_dir, Some(&args.set))
        .with_context(|| format!("opening {}", source_dir.display()))?;
    let split = args.split.split();
    let mut names = set.split(split);
    if let Some(n) = args.limit {
        names.truncate(n);
    }
    if names.is_empty() {
        bail!(
            "{}: split {} has no shapes to perturb (try --split all)",
            args.set,
            split.name()
        );
    }
    let mut kinds = args.kind.clone();
    kinds.dedup();
    for &kind in &kinds {
        let dir = args.out.join(format!("{}_{}", args.set, kind.name()));
        prepare_dir(&dir)?;
        let mut records = Vec::with_capacity(names.len());
        for name in &names {
            let record = perturb_one(&set, name, kind, args.seed, &dir)
                .with_context(|| format!("{} {}: {name}", args.set, kind.name()))?;
            println!(
                "{}/{name}: {} -> {} vertices, {} of {} landmarks without counterpart; {}",
                kind.name(),
                record.n_vertices_in,
                record.n_vertices,
                record.landmarks_without_counterpart,
                record.n_landmarks,
                record.summary
            );
            records.push(record);
        }
        // The source set's split, restricted to the written shapes, in the source's order.
        for (file, part) in [("train.txt", Split::Train), ("test.txt", Split::Test)] {
            let listed: String = set
                .split(part)
                .into_iter()
                .filter(|n| names.contains(n))
                .map(|n| format!("{n}\n"))
                .collect();
            write(&dir.join(file), listed.as_bytes())?;
        }
        let manifest = Manifest {
            source_set: &args.set,
            source_dir: source_dir.display().to_string(),
            kind: kind.name(),
            seed: args.seed,
            split: split.name(),
            shapes: records,
        };
        write(
            &dir.join(MANIFEST),
            serde_json::to_string_pretty(&manifest)?.as_bytes(),
        )?;
        println!("wrote {} ({} shapes)", dir.display(), names.len());
    }
    Ok(())
}

fn write(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// Empties a directory `perturb` wrote before (its shapes, splits and manifest), refuses any
/// other non-empty one, and creates `off/` and `corres/`.
fn prepare_dir(dir: &Path) -> anyhow::Result<()> {
    if dir.exists() {
        if dir.join(MANIFEST).is_file() {
            for sub in ["off", "corres"] {
                let p = dir.join(sub);
                if p.exists() {
                    std::fs::remove_dir_all(&p)
                        .with_context(|| format!("removing the old {}", p.display()))?;
                }
            }
        } else if std::fs::read_dir(dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .next()
            .is_some()
        {
            bail!(
                "{} exists and was not written by pdcmatch perturb (no {MANIFEST}); choose another --out or remove it",
                dir.display()
            );
        }
    }
    for sub in ["off", "corres"] {
        let p = dir.join(sub);
        std::fs::create_dir_all(&p).with_context(|| format!("creating {}", p.display()))?;
    }
    Ok(())
}

fn perturb_one(
    set: &BenchmarkSet,
    name: &str,
    kind: Kind,
    seed: u64,
    dir: &Path,
) -> anyhow::Result<ShapeRecord> {
    let entry = set
        .shape(name)
        .with_context(|| format!("the set has no shape {name}"))?;
    let (input, _) = read_mesh_file(&entry.mesh_path, &ReadLimits::default())
        .with_context(|| format!("reading {}", entry.mesh_path.display()))?;
    let landmarks = match &entry.correspondence {
        Correspondence::Landmarks(_) => entry.correspondence.landmarks(input.n_vertices(), name)?,
        // Identity truth: landmark k is vertex k, so the .vts gets one line per vertex.
        Correspondence::Identity => (0..input.n_vertices() as u32).collect(),
    };
    let mut rng = Rng::for_shape(seed, kind.name(), name);
    let out = perturb(kind, &input, &mut rng)?;
    let carried = carry_landmarks(&landmarks, &out.new_of_old);
    write(
        &dir.join("off").join(format!("{name}.off")),
        &write_off(&out.mesh),
    )?;
    write(
        &dir.join("corres").join(format!("{name}.vts")),
        vts_text(&carried).as_bytes(),
    )?;
    Ok(ShapeRecord {
        name: name.to_string(),
        n_vertices_in: input.n_vertices(),
        n_vertices: out.mesh.n_vertices(),
        n_faces: out.mesh.n_faces(),
        n_landmarks: carried.len(),
        landmarks_without_counterpart: carried.iter().filter(|&&v| v == NO_COUNTERPART).count(),
        summary: out.summary,
    })
}
