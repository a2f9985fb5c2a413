//! `pdcmatch example --out DIR`: writes the example pair (`pdcmatch::shapes::example_pair`), a
//! procedural creature at rest (`template.off`) and standing up (`scan.ply`), so that every
//! command of the README runs without any data.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use pdcmatch::mesh::write::{write_off, write_ply};
use pdcmatch::mesh::{PlyEncoding, TriMesh};
use pdcmatch::shapes::example_pair;

/// Shown after the options in `pdcmatch example --help`.
const AFTER_HELP: &str = "\
The creature has a body, four legs of different lengths, a head with one ear and a tail (no \
symmetry, so there is one right answer). template.off is its rest pose (legs sprawled sideways); \
scan.ply is the same surface standing up (legs down and bent, head turned, tail curled), with \
its vertices listed in reverse order: scan vertex i is template vertex n - 1 - i (n = 4482). \
Try `pdcmatch match DIR/scan.ply DIR/template.off`. The files are the same, byte for byte, on \
every run.";

#[derive(Args)]
#[command(after_help = AFTER_HELP)]
pub struct ExampleArgs {
    /// Folder to write `template.off` (ASCII OFF) and `scan.ply` (binary PLY) into; created if
    /// missing, existing files of those names are replaced.
    #[arg(long)]
    out: PathBuf,
}

fn write(dir: &Path, name: &str, bytes: &[u8], mesh: &TriMesh) -> anyhow::Result<()> {
    let path = dir.join(name);
    std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
    eprintln!(
        "wrote {} ({} vertices, {} faces)",
        path.display(),
        mesh.n_vertices(),
        mesh.n_faces()
    );
    Ok(())
}

pub fn run(args: &ExampleArgs) -> anyhow::Result<()> {
    let dir = &args.out;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let pair = example_pair();
    write(
        dir,
        "template.off",
        &write_off(&pair.template),
        &pair.template,
    )?;
    let scan = write_ply(&pair.scan, PlyEncoding::BinaryLe, None).context("encoding scan.ply")?;
    write(dir, "scan.ply", &scan, &pair.scan)?;
    eprintln!(
        "scan vertex i corresponds to template vertex {} - i; match them with: pdcmatch match {} {}",
        pair.scan.n_vertices() - 1,
        dir.join("scan.ply").display(),
        dir.join("template.off").display()
    );
    Ok(())
}
