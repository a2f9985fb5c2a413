//! Shared helpers for integration tests: locating `../shared` and reading reference fixtures.
//!
//! Data-backed tests call [`shared_dir`]; when `../shared` is absent they [`skip`] (a `SKIP`
//! line, and a record in `$PDCMATCH_SKIP_LOG` that `scripts/test.sh` counts and lists after the
//! run) and return early, unless `PDCMATCH_REQUIRE_SHARED=1` (set by `.ci/run`), in which case a
//! missing `../shared` is a test failure.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// `../shared` (or `$PDCMATCH_SHARED`), if present.
pub fn shared_dir(test: &str) -> Option<PathBuf> {
    let dir = std::env::var_os("PDCMATCH_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared"));
    if dir.join("reference").is_dir() || dir.join("data").is_dir() {
        return Some(dir);
    }
    if std::env::var("PDCMATCH_REQUIRE_SHARED").as_deref() == Ok("1") {
        panic!(
            "{test}: PDCMATCH_REQUIRE_SHARED=1 but {} is missing",
            dir.display()
        );
    }
    skip(test, &format!("{} not found", dir.display()));
    None
}

/// Records that data-backed test `test` returned early for `reason`: a `SKIP` line on stderr
/// (libtest shows a passing test's output only with `--nocapture`) and, when
/// `PDCMATCH_SKIP_LOG` names a file (`scripts/test.sh` sets it), one appended line
/// `<test crate>::<test>: <reason>`. One short `O_APPEND` write per line, so tests running in
/// parallel do not interleave.
pub fn skip(test: &str, reason: &str) {
    let line = format!("{}::{test}: {reason}\n", env!("CARGO_CRATE_NAME"));
    eprint!("SKIP {line}");
    if let Some(path) = std::env::var_os("PDCMATCH_SKIP_LOG") {
        use std::io::Write;
        let written = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .and_then(|mut f| f.write_all(line.as_bytes()));
        if let Err(e) = written {
            eprintln!(
                "could not record the skip in {}: {e}",
                Path::new(&path).display()
            );
        }
    }
}

/// One tensor from a safetensors file, converted to f64 (F32/F64) or i64 (I64/I32).
pub struct Tensor {
    pub shape: Vec<usize>,
    pub f64: Vec<f64>,
    pub i64: Vec<i64>,
}

pub fn read_tensor(path: &Path, name: &str) -> Tensor {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("read {}: {e}", path.display()));
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .unwrap_or_else(|e| panic!("parse {}: {e}", path.display()));
    let view = st
        .tensor(name)
        .unwrap_or_else(|e| panic!("{}: tensor {name}: {e}", path.display()));
    let data = view.data();
    let shape = view.shape().to_vec();
    use safetensors::Dtype;
    let (mut f, mut i) = (Vec::new(), Vec::new());
    match view.dtype() {
        Dtype::F32 => {
            f = data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
                .collect()
        }
        Dtype::F64 => {
            f = data
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect()
        }
        Dtype::I64 => {
            i = data
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                .collect()
        }
        Dtype::I32 => {
            i = data
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64)
                .collect()
        }
        other => panic!("unsupported dtype {other:?}"),
    }
    Tensor {
        shape,
        f64: f,
        i64: i,
    }
}

/// Path of a per-shape fixture file, e.g. `shape_file(shared, "tr_reg_080", "evals")`.
pub fn shape_file(shared: &Path, shape: &str, file: &str) -> PathBuf {
    shared
        .join("reference/fixtures")
        .join(format!("shape_{shape}"))
        .join(format!("{file}.safetensors"))
}

pub fn pair_file(shared: &Path, file: &str) -> PathBuf {
    shared
        .join("reference/fixtures/pair_tr_reg_080_tr_reg_081")
        .join(format!("{file}.safetensors"))
}

/// The fixture mesh (normalized verts and faces) as a TriMesh.
pub fn fixture_mesh(shared: &Path, shape: &str) -> pdcmatch::TriMesh {
    let v = read_tensor(&shape_file(shared, shape, "verts"), "verts");
    let f = read_tensor(&shape_file(shared, shape, "faces"), "faces");
    let positions = v.f64.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let faces = f
        .i64
        .chunks_exact(3)
        .map(|c| [c[0] as u32, c[1] as u32, c[2] as u32])
        .collect();
    pdcmatch::TriMesh::new(positions, faces)
}

/// A sparse COO fixture (`rows`, `cols`, `vals`, `shape`).
pub struct Coo {
    pub n_rows: usize,
    pub n_cols: usize,
    pub rows: Vec<usize>,
    pub cols: Vec<usize>,
    pub vals: Vec<f64>,
}

pub fn read_coo(path: &Path) -> Coo {
    let shape = read_tensor(path, "shape").i64;
    Coo {
        n_rows: shape[0] as usize,
        n_cols: shape[1] as usize,
        rows: read_tensor(path, "rows")
            .i64
            .iter()
            .map(|&x| x as usize)
            .collect(),
        cols: read_tensor(path, "cols")
            .i64
            .iter()
            .map(|&x| x as usize)
            .collect(),
        vals: read_tensor(path, "vals").f64,
    }
}
