//! Training data: the shapes of the training split of each set, prepared once (eigenbases
//! cached on disk), split into training and held-out validation shapes, and the ordered pairs
//! the loop iterates over.
//!
//! As the reference: every ordered pair `(i, j)` of one set's training shapes, self-pairs
//! included, sets concatenated without cross-set pairs. Unlike the reference, model selection
//! uses held-out *training* shapes (the last `val_shapes` of each set's training split, never
//! paired with the rest), not the test split.

use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressStyle};

use super::TrainError;
use super::pair_loss::TrainShape;
use crate::cancel::CancelFlag;
use crate::eval::dataset::{BenchmarkSet, Split};
use crate::mesh::read_mesh_file;
use crate::prepare::{PrepareParams, PreparedShape, prepare_mesh_with_basis};
use crate::server::cache::{CanonicalMesh, shape_key};
use crate::server::disk::DiskCache;
use crate::spectral::eigen::eigenbasis;

/// A loaded training shape: the tensors of the loss, and for validation shapes the prepared
/// shape (its f64 basis and normalized mesh feed the evaluation).
pub struct LoadedShape {
    pub set: String,
    pub train: TrainShape,
    pub prepared: Option<PreparedShape>,
}

/// Shapes and pairs of a training run.
pub struct TrainData {
    pub shapes: Vec<LoadedShape>,
    /// Indices into `shapes`, `(x, y)`, in the reference's order per set.
    pub pairs: Vec<(usize, usize)>,
    /// Ordered validation pairs `(x, y)`, self-pairs excluded (they score 0 for any model).
    pub val_pairs: Vec<(usize, usize)>,
    /// Benchmark sets by name, for ground truth during validation.
    pub sets: Vec<BenchmarkSet>,
}

/// Where the data comes from.
#[derive(Clone, Debug)]
pub struct DataSpec {
    pub data_dir: PathBuf,
    pub sets: Vec<String>,
    /// Held-out shapes per set (the last ones of its training split).
    pub val_shapes: usize,
    /// Use only the first `limit_shapes` training shapes of each set (tests, quick runs).
    pub limit_shapes: Option<usize>,
    pub cache_dir: Option<PathBuf>,
    pub k: usize,
    pub k_eig: usize,
}

/// Prepares (or loads from the disk cache) the shape at `path`.
pub fn prepare_cached(
    path: &Path,
    params: &PrepareParams,
    cache: Option<&DiskCache>,
) -> Result<PreparedShape, TrainError> {
    let (mesh, info) = read_mesh_file(path, &params.limits).map_err(|e| TrainError::Data {
        what: path.display().to_string(),
        message: e.to_string(),
    })?;
    let key = shape_key(&mesh, params);
    let canonical = CanonicalMesh { mesh, info };
    if let Some(hit) = cache.and_then(|c| c.load(&key, &canonical, params)) {
        return Ok(hit);
    }
    let shape = prepare_mesh_with_basis(canonical.mesh, &canonical.info, params, |l, m| {
        eigenbasis(l, m, &params.eigen, &CancelFlag::new())
    })
    .map_err(|e| TrainError::Data {
        what: path.display().to_string(),
        message: e.to_string(),
    })?;
    if shape.parts.is_some() {
        // Training losses index the prepared vertices; a split input would misalign its truth.
        return Err(TrainError::Data {
            what: path.display().to_string(),
            message: format!(
                "the mesh has {} connected components (or vertices to weld); training needs \
                 one-surface meshes: keep the largest component before training on it",
                shape.report.connected_components
            ),
        });
    }
    if let Some(c) = cache {
        c.store(&key, &shape);
    }
    Ok(shape)
}

/// Loads every set of `spec`.
pub fn load(spec: &DataSpec, progress: bool) -> Result<TrainData, TrainError> {
    let params = PrepareParams::default();
    let cache = match &spec.cache_dir {
        Some(dir) => Some(
            DiskCache::open(&dir.join("shapes")).map_err(|e| TrainError::Data {
                what: dir.display().to_string(),
                message: e.to_string(),
            })?,
        ),
        None => None,
    };
    let mut sets = Vec::new();
    let mut plan: Vec<(usize, String, bool)> = Vec::new(); // (set index, shape, is validation)
    for name in &spec.sets {
        let set = BenchmarkSet::open(&spec.data_dir.join(name), Some(name)).map_err(|e| {
            TrainError::Data {
                what: name.clone(),
                message: e.to_string(),
            }
        })?;
        let mut names = set.split(Split::Train);
        if let Some(l) = spec.limit_shapes {
            names.truncate(l);
        }
        if names.len() <= spec.val_shapes {
            return Err(TrainError::Data {
                what: name.clone(),
                message: format!(
                    "{} training shapes cannot hold out {} for validation",
                    names.len(),
                    spec.val_shapes
                ),
            });
        }
        let n_train = names.len() - spec.val_shapes;
        for (i, shape) in names.into_iter().enumerate() {
            plan.push((sets.len(), shape, i >= n_train));
        }
        sets.push(set);
    }

    let bar = if progress {
        ProgressBar::new(plan.len() as u64)
    } else {
        ProgressBar::hidden()
    };
    if let Ok(style) =
        ProgressStyle::with_template("preparing {msg:16} [{bar:30}] {pos}/{len} ETA {eta}")
    {
        bar.set_style(style.progress_chars("=> "));
    }
    let mut shapes = Vec::with_capacity(plan.len());
    let mut is_val = Vec::with_capacity(plan.len());
    for (set_idx, name, val) in &plan {
        bar.set_message(name.clone());
        let set = &sets[*set_idx];
        let entry = set.shape(name).ok_or_else(|| TrainError::Data {
            what: name.clone(),
            message: "listed in the split but missing".into(),
        })?;
        let prepared = prepare_cached(&entry.mesh_path, &params, cache.as_ref())?;
        let train =
            TrainShape::from_prepared(name, &prepared, spec.k, spec.k_eig, candle_core::DType::F32)
                .map_err(|e| TrainError::Data {
                    what: name.clone(),
                    message: e.to_string(),
                })?;
        shapes.push(LoadedShape {
            set: set.name.clone(),
            train,
            prepared: val.then_some(prepared),
        });
        is_val.push(*val);
        bar.inc(1);
    }
    bar.finish_and_clear();

    let (mut pairs, mut val_pairs) = (Vec::new(), Vec::new());
    for set_idx in 0..sets.len() {
        let members = |want_val: bool| -> Vec<usize> {
            plan.iter()
                .enumerate()
                .filter(|(_, (s, _, v))| *s == set_idx && *v == want_val)
                .map(|(i, _)| i)
                .collect()
        };
        let (train, val) = (members(false), members(true));
        for &x in &train {
            for &y in &train {
                pairs.push((x, y));
            }
        }
        for &x in &val {
            for &y in &val {
                if x != y {
                    val_pairs.push((x, y));
                }
            }
        }
    }
    Ok(TrainData {
        shapes,
        pairs,
        val_pairs,
        sets,
    })
}
