//! Geodesic distance rows with an on-disk cache. The per-landmark error computed from them is in
//! [`super::landmark_errors`] (re-exported here as [`pair_errors`]).
//!
//! Distances are the reference's: Dijkstra on the undirected mesh edge graph of the
//! **normalized** target mesh with f64 Euclidean edge lengths ([`EdgeGraph`]), stored as f32
//! (the reference keeps `dist` as float32). Only the rows of the needed source vertices (the
//! target's landmark vertices) are computed: `rows[s][v] = d(s, v)`, `[n_sources][n_vertices]`.
//! A FAUST_r shape needs 3400-3600 distinct rows (69 MB at 5000 vertices), a SCAPE shape with
//! identity ground truth every row (12500^2 f32 = 625 MB in memory and on disk per shape), so
//! callers keep one shape's rows at a time.
//!
//! # Cache file (`<dir>/<shape>-<key>.dist`, little endian)
//! `b"PDCDIST\0"`, `u32` version, `u32` 0, `u64` key, `u64` n_vertices, `u64` n_sources,
//! `[u32; n_sources]` ascending source ids, `[f32; n_sources * n_vertices]` rows, then a `u64`
//! checksum of every preceding byte (blake3, first 8 bytes). `key` is the normalized mesh's
//! content key ([`crate::store::mesh_key`], first 8 bytes),
//! so a changed mesh or normalization never reads stale distances. Files are written to a
//! temporary name and renamed, so readers see a whole file or none; a truncated or corrupted file
//! (length or checksum mismatch) is reported in [`RowsOrigin::Recomputed`] and rewritten.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use super::EvalError;
use crate::cancel::CancelFlag;
use crate::mesh::TriMesh;
use crate::spectral::geodesic::EdgeGraph;
use crate::store::ContentHasher;

pub use super::landmark_errors::pair_errors;

const MAGIC: &[u8; 8] = b"PDCDIST\0";
/// Bump when the distance definition, the file layout or the hashing changes (2: blake3 key and
/// checksum).
const VERSION: u32 = 2;
/// Domain of the file checksum ([`ContentHasher`] over every preceding byte, first 8 bytes).
const CHECKSUM_DOMAIN: &str = "pdcmatch-geodesic-rows-v2";
const HEADER_BYTES: u64 = 8 + 4 + 4 + 8 + 8 + 8;
/// Sources per parallel Dijkstra batch: bounds the f64 scratch (256 x 5000 x 8 B = 10 MB) and
/// how often `cancel` is checked.
const BATCH: usize = 256;

/// Cache key of a normalized mesh: the first 8 bytes of its content key
/// ([`crate::store::mesh_key`]: counts, positions, faces).
pub fn mesh_key(mesh: &TriMesh) -> u64 {
    crate::store::key::short(&crate::store::mesh_key(mesh))
}

/// Where a [`DistanceRows`] came from.
#[derive(Clone, Debug, PartialEq)]
pub enum RowsOrigin {
    /// Computed (no cache, or no cache file yet).
    Computed,
    /// Read from the cache file, every requested row present.
    Disk,
    /// Read from the cache file; `n_missing` requested rows were computed and the file extended.
    DiskExtended { n_missing: usize },
    /// The cache file was unusable (`reason`: truncated, bad checksum, ...) and was rewritten.
    Recomputed { reason: String },
}

/// Distance rows of one shape: `d(s, v)` for the stored sources `s`, every vertex `v`.
#[derive(Clone, Debug)]
pub struct DistanceRows {
    pub shape: String,
    n_vertices: usize,
    /// Ascending, unique.
    sources: Vec<u32>,
    /// `[n_vertices]`: row index of vertex `s`, `u32::MAX` if not stored.
    row_of: Vec<u32>,
    /// `[sources.len() * n_vertices]` row-major f32.
    data: Vec<f32>,
    pub origin: RowsOrigin,
}

impl DistanceRows {
    fn new(shape: &str, n: usize, sources: Vec<u32>, data: Vec<f32>, origin: RowsOrigin) -> Self {
        let mut row_of = vec![u32::MAX; n];
        for (r, &s) in sources.iter().enumerate() {
            row_of[s as usize] = r as u32;
        }
        Self {
            shape: shape.to_string(),
            n_vertices: n,
            sources,
            row_of,
            data,
            origin,
        }
    }

    pub fn n_vertices(&self) -> usize {
        self.n_vertices
    }

    /// Stored source vertices, ascending.
    pub fn sources(&self) -> &[u32] {
        &self.sources
    }

    /// `d(source, ·)`, `[n_vertices]`, if that row is stored.
    pub fn row(&self, source: u32) -> Option<&[f32]> {
        let r = *self.row_of.get(source as usize)?;
        if r == u32::MAX {
            return None;
        }
        let s = r as usize * self.n_vertices;
        Some(&self.data[s..s + self.n_vertices])
    }

    /// `d(source, target)` if the source row is stored and `target` is in range.
    pub fn get(&self, source: u32, target: u32) -> Option<f32> {
        self.row(source)?.get(target as usize).copied()
    }
}

/// Computes distance rows and caches them on disk (one file per shape), or in no place when
/// constructed with `None`.
#[derive(Clone, Debug, Default)]
pub struct DistanceCache {
    dir: Option<PathBuf>,
}

impl DistanceCache {
    pub fn new(cache_dir: Option<PathBuf>) -> Self {
        Self { dir: cache_dir }
    }

    pub fn dir(&self) -> Option<&Path> {
        self.dir.as_deref()
    }

    /// The cache file of `shape_name` with this normalized mesh, when caching is on.
    pub fn file_path(&self, shape_name: &str, normalized_mesh: &TriMesh) -> Option<PathBuf> {
        let safe: String = shape_name
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        let key = mesh_key(normalized_mesh);
        self.dir
            .as_ref()
            .map(|d| d.join(format!("{safe}-{key:016x}.dist")))
    }

    /// Rows `d(s, ·)` on `normalized_mesh` for every `s` in `sources` (any order, repeats
    /// allowed, [`super::dataset::NO_COUNTERPART`] skipped); see [`Self::rows_cancellable`].
    pub fn rows(
        &self,
        shape_name: &str,
        normalized_mesh: &TriMesh,
        sources: &[u32],
    ) -> Result<DistanceRows, EvalError> {
        self.rows_cancellable(shape_name, normalized_mesh, sources, &CancelFlag::new())
    }

    /// Like [`Self::rows`]; `cancel` is checked between Dijkstra batches. The result holds at
    /// least the requested rows (all rows of the cache file when one is read).
    pub fn rows_cancellable(
        &self,
        shape_name: &str,
        normalized_mesh: &TriMesh,
        sources: &[u32],
        cancel: &CancelFlag,
    ) -> Result<DistanceRows, EvalError> {
        let n = normalized_mesh.n_vertices();
        let mut wanted: Vec<u32> = sources
            .iter()
            .copied()
            .filter(|&s| s != super::dataset::NO_COUNTERPART)
            .collect();
        wanted.sort_unstable();
        wanted.dedup();
        if let Some(&bad) = wanted.last().filter(|&&s| s as usize >= n) {
            return Err(EvalError::InvalidInput(format!(
                "{shape_name}: distance source {bad} out of range for {n} vertices"
            )));
        }
        let key = mesh_key(normalized_mesh);
        let path = self.file_path(shape_name, normalized_mesh);
        let mut origin = RowsOrigin::Computed;
        let (mut have_src, mut have_data) = (Vec::new(), Vec::new());
        if let Some(p) = path.as_ref().filter(|p| p.exists()) {
            match read_cache(p, key, n) {
                Ok((s, d)) => {
                    (have_src, have_data) = (s, d);
                    origin = RowsOrigin::Disk;
                }
                Err(reason) => origin = RowsOrigin::Recomputed { reason },
            }
        }
        let missing: Vec<u32> = wanted
            .iter()
            .copied()
            .filter(|s| have_src.binary_search(s).is_err())
            .collect();
        if missing.is_empty() {
            return Ok(DistanceRows::new(
                shape_name, n, have_src, have_data, origin,
            ));
        }
        let new_data = compute_rows(shape_name, normalized_mesh, &missing, cancel)?;
        let (all_src, all_data) = merge(n, &have_src, &have_data, &missing, &new_data);
        if origin == RowsOrigin::Disk {
            origin = RowsOrigin::DiskExtended {
                n_missing: missing.len(),
            };
        }
        if let Some(p) = &path {
            write_cache(p, key, n, &all_src, &all_data)?;
        }
        Ok(DistanceRows::new(shape_name, n, all_src, all_data, origin))
    }
}

/// Dijkstra rows for `sources` (ascending), `[sources.len() * n]` f32, in parallel batches.
fn compute_rows(
    shape: &str,
    mesh: &TriMesh,
    sources: &[u32],
    cancel: &CancelFlag,
) -> Result<Vec<f32>, EvalError> {
    let geo = |source| EvalError::Geodesic {
        shape: shape.to_string(),
        source,
    };
    let graph = EdgeGraph::new(mesh).map_err(geo)?;
    let n = mesh.n_vertices();
    let mut out = Vec::with_capacity(sources.len() * n);
    for batch in sources.chunks(BATCH) {
        if cancel.is_cancelled() {
            return Err(EvalError::Cancelled);
        }
        let idx: Vec<usize> = batch.iter().map(|&s| s as usize).collect();
        for row in graph.distances_from_many(&idx).map_err(geo)? {
            out.extend(row.iter().map(|&d| d as f32));
        }
    }
    Ok(out)
}

/// Union of two ascending, disjoint source sets with their rows, ascending.
fn merge(n: usize, a_src: &[u32], a: &[f32], b_src: &[u32], b: &[f32]) -> (Vec<u32>, Vec<f32>) {
    let mut src = Vec::with_capacity(a_src.len() + b_src.len());
    let mut data = Vec::with_capacity(a.len() + b.len());
    let (mut i, mut j) = (0, 0);
    while i < a_src.len() || j < b_src.len() {
        if j == b_src.len() || (i < a_src.len() && a_src[i] < b_src[j]) {
            src.push(a_src[i]);
            data.extend_from_slice(&a[i * n..(i + 1) * n]);
            i += 1;
        } else {
            src.push(b_src[j]);
            data.extend_from_slice(&b[j * n..(j + 1) * n]);
            j += 1;
        }
    }
    (src, data)
}

/// Reads and checks a cache file; `Err(reason)` when it is unusable for this mesh.
fn read_cache(path: &Path, key: u64, n: usize) -> Result<(Vec<u32>, Vec<f32>), String> {
    let file = File::open(path).map_err(|e| format!("open: {e}"))?;
    let file_len = file.metadata().map_err(|e| format!("stat: {e}"))?.len();
    let mut r = BufReader::with_capacity(1 << 20, file);
    let mut h = ContentHasher::new(CHECKSUM_DOMAIN);
    let mut header = [0u8; HEADER_BYTES as usize];
    r.read_exact(&mut header)
        .map_err(|_| "truncated header".to_string())?;
    h.bytes(&header);
    let u64_at = |o: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&header[o..o + 8]);
        u64::from_le_bytes(b)
    };
    if &header[..8] != MAGIC {
        return Err("bad magic".into());
    }
    let version = u32::from_le_bytes([header[8], header[9], header[10], header[11]]);
    if version != VERSION {
        return Err(format!("version {version}, expected {VERSION}"));
    }
    if u64_at(16) != key {
        return Err("mesh key mismatch".into());
    }
    if u64_at(24) != n as u64 {
        return Err(format!("{} vertices, mesh has {n}", u64_at(24)));
    }
    let n_src = u64_at(32);
    // Check the length before allocating anything sized by the header.
    let expected = n_src
        .checked_mul(4 + 4 * n as u64)
        .and_then(|b| b.checked_add(HEADER_BYTES + 8));
    if expected != Some(file_len) || n_src > n as u64 {
        return Err(format!(
            "length {file_len} does not match the header (truncated?)"
        ));
    }
    let mut buf = vec![0u8; 4 * n_src as usize];
    r.read_exact(&mut buf)
        .map_err(|e| format!("read sources: {e}"))?;
    h.bytes(&buf);
    let sources: Vec<u32> = buf
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    if sources.windows(2).any(|w| w[0] >= w[1]) || sources.last().is_some_and(|&s| s as usize >= n)
    {
        return Err("sources not ascending or out of range".into());
    }
    let total = n_src as usize * n;
    let mut data = Vec::with_capacity(total);
    let mut chunk = vec![0u8; 4 << 20];
    while data.len() < total {
        let take = (4 * (total - data.len())).min(chunk.len());
        r.read_exact(&mut chunk[..take])
            .map_err(|e| format!("read rows: {e}"))?;
        h.bytes(&chunk[..take]);
        data.extend(
            chunk[..take]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
        );
    }
    let mut stored = [0u8; 8];
    r.read_exact(&mut stored)
        .map_err(|e| format!("read checksum: {e}"))?;
    if u64::from_le_bytes(stored) != h.finish_u64() {
        return Err("checksum mismatch (corrupted)".into());
    }
    Ok((sources, data))
}

/// Writes a cache file atomically: a unique temporary file in the same directory, then rename.
fn write_cache(
    path: &Path,
    key: u64,
    n: usize,
    sources: &[u32],
    data: &[f32],
) -> Result<(), EvalError> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| EvalError::io(dir, e))?;
    let tmp = path.with_extension(format!(
        "tmp.{}.{}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let result = (|| -> std::io::Result<()> {
        let mut w = BufWriter::with_capacity(1 << 20, File::create(&tmp)?);
        let mut h = ContentHasher::new(CHECKSUM_DOMAIN);
        let mut put = |w: &mut BufWriter<File>, b: &[u8]| -> std::io::Result<()> {
            h.bytes(b);
            w.write_all(b)
        };
        put(&mut w, MAGIC)?;
        put(&mut w, &VERSION.to_le_bytes())?;
        put(&mut w, &0u32.to_le_bytes())?;
        put(&mut w, &key.to_le_bytes())?;
        put(&mut w, &(n as u64).to_le_bytes())?;
        put(&mut w, &(sources.len() as u64).to_le_bytes())?;
        let src_bytes: Vec<u8> = sources.iter().flat_map(|s| s.to_le_bytes()).collect();
        put(&mut w, &src_bytes)?;
        let mut chunk = Vec::with_capacity(4 << 20);
        for block in data.chunks(1 << 20) {
            chunk.clear();
            chunk.extend(block.iter().flat_map(|d| d.to_le_bytes()));
            put(&mut w, &chunk)?;
        }
        let sum = h.finish_u64();
        w.write_all(&sum.to_le_bytes())?;
        w.into_inner().map_err(|e| e.into_error())?.sync_all()
    })();
    if let Err(e) = result.and_then(|_| std::fs::rename(&tmp, path)) {
        let _ = std::fs::remove_file(&tmp);
        return Err(EvalError::io(path, format!("writing distance cache: {e}")));
    }
    Ok(())
}
