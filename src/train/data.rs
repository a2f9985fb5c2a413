//! Training data: the shapes of the training split of each set, prepared once (eigenbases
//! cached on disk), split into training and held-out validation shapes, and the ordered pairs
//! the loop iterates over.
//!
//! As the reference: every ordered pair `(i, j)` of one set's training shapes, self-pairs
//! included, sets concatenated without cross-set pairs. Unlike the reference, model selection
//! uses held-out *training* shapes, never paired with the rest, not the test split: the shapes
//! named in [`DataSpec::val_names`] (e.g. one per species of SMAL_r), or else the last
//! `val_shapes` of each set's training split.

use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressStyle};

use super::TrainError;
use super::pair_loss::TrainShape;
use crate::cancel::CancelFlag;
use crate::eval::dataset::{BenchmarkSet, Split};
use crate::features::InputKind;
use crate::mesh::read_mesh_file;
use crate::prepare::{PrepareParams, PreparedShape, prepare_mesh_with_basis};
use crate::spectral::eigen::eigenbasis;
use crate::store::DiskCache;
use crate::store::{CanonicalMesh, shape_key};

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
    /// Held-out shapes per set (the last ones of its training split); ignored when
    /// `val_names` is not empty.
    pub val_shapes: usize,
    /// Held-out shapes by name: each must be in the training split of one of `sets` (a
    /// test-split shape is refused). Sets none of them belongs to hold out nothing.
    pub val_names: Vec<String>,
    /// The network's input signal (WKS, or xyz for SMAL).
    pub input: InputKind,
    /// Use only the first `limit_shapes` training shapes of each set (tests, quick runs).
    pub limit_shapes: Option<usize>,
    pub cache_dir: Option<PathBuf>,
    pub k: usize,
    pub k_eig: usize,
    /// Threads of each shape's eigensolver (0 = all of rayon's current pool; 1 = sequential).
    /// Thread counts do not change the result, nor the cache keys.
    pub threads: usize,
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
    let mut params = PrepareParams {
        // The losses and the truth index the prepared vertices: no patch vertices.
        fill_holes: None,
        ..PrepareParams::default()
    };
    params.eigen.threads = spec.threads;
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
        let held = held_out(name, &names, &spec.val_names, spec.val_shapes)?;
        for (shape, val) in names.into_iter().zip(held) {
            plan.push((sets.len(), shape, val));
        }
        sets.push(set);
    }
    for v in &spec.val_names {
        if !plan.iter().any(|(_, n, _)| n == v) {
            let in_test = sets.iter().any(|s| s.split(Split::Test).contains(v));
            return Err(TrainError::Data {
                what: v.clone(),
                message: match in_test {
                    true => "a test-split shape cannot be a validation shape".into(),
                    false => format!("not in the training split of {}", spec.sets.join(", ")),
                },
            });
        }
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
        let train = TrainShape::from_prepared_input(
            name,
            &prepared,
            spec.k,
            spec.k_eig,
            spec.input,
            candle_core::DType::F32,
        )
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

    let roles: Vec<(usize, bool)> = plan.iter().map(|(s, _, v)| (*s, *v)).collect();
    let (pairs, val_pairs) = ordered_pairs(&roles, sets.len());
    Ok(TrainData {
        shapes,
        pairs,
        val_pairs,
        sets,
    })
}

/// Which of set `set`'s training shapes `names` are held out: those in `val_names` when it is
/// not empty, else the last `val_shapes`. At least one shape must be left for training.
pub fn held_out(
    set: &str,
    names: &[String],
    val_names: &[String],
    val_shapes: usize,
) -> Result<Vec<bool>, TrainError> {
    let held: Vec<bool> = match val_names.is_empty() {
        true => {
            let n_train = names.len().saturating_sub(val_shapes);
            (0..names.len()).map(|i| i >= n_train).collect()
        }
        false => names.iter().map(|n| val_names.contains(n)).collect(),
    };
    let n_val = held.iter().filter(|&&h| h).count();
    if n_val >= names.len() {
        return Err(TrainError::Data {
            what: set.to_string(),
            message: format!(
                "{} training shapes cannot hold out {} for validation",
                names.len(),
                n_val
            ),
        });
    }
    Ok(held)
}

/// An ordered pair `(x, y)` of indices into [`TrainData::shapes`].
pub type ShapePair = (usize, usize);

/// Training and validation pairs of shapes with `roles[i] = (set index, held out)`: every
/// ordered pair of one set's training shapes (self-pairs included, in shape order), and
/// every ordered pair of distinct held-out shapes of one set. Held-out shapes never appear in
/// a training pair.
pub fn ordered_pairs(roles: &[(usize, bool)], n_sets: usize) -> (Vec<ShapePair>, Vec<ShapePair>) {
    let (mut pairs, mut val_pairs) = (Vec::new(), Vec::new());
    for set_idx in 0..n_sets {
        let members = |want_val: bool| -> Vec<usize> {
            roles
                .iter()
                .enumerate()
                .filter(|(_, (s, v))| *s == set_idx && *v == want_val)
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
    (pairs, val_pairs)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn named_shapes_are_held_out_and_never_trained_on() {
        let set = names(&["cow", "dog", "lion", "hippo", "horse", "dog2"]);
        let held = held_out("SMAL_r", &set, &names(&["dog", "hippo"]), 5).unwrap();
        assert_eq!(held, [false, true, false, true, false, false]);
        let roles: Vec<(usize, bool)> = held.iter().map(|&h| (0, h)).collect();
        let (pairs, val) = ordered_pairs(&roles, 1);
        // 4 training shapes: 16 ordered pairs, self-pairs included, none with 1 or 3.
        assert_eq!(pairs.len(), 16);
        assert!(
            pairs
                .iter()
                .all(|&(x, y)| ![x, y].contains(&1) && ![x, y].contains(&3))
        );
        assert!(pairs.contains(&(0, 0)) && pairs.contains(&(5, 2)));
        assert_eq!(val, [(1, 3), (3, 1)]);
    }

    #[test]
    fn without_names_the_last_shapes_are_held_out() {
        let set = names(&["a", "b", "c", "d"]);
        assert_eq!(
            held_out("S", &set, &[], 1).unwrap(),
            [false, false, false, true]
        );
        // A name list that misses this set holds nothing of it out.
        assert_eq!(held_out("S", &set, &names(&["z"]), 1).unwrap(), [false; 4]);
        assert!(held_out("S", &set, &[], 4).is_err());
        assert!(held_out("S", &set, &names(&["a", "b", "c", "d"]), 0).is_err());
    }

    #[test]
    fn sets_do_not_pair_across() {
        let roles = [
            (0, false),
            (0, true),
            (1, false),
            (1, false),
            (1, true),
            (1, true),
        ];
        let (pairs, val) = ordered_pairs(&roles, 2);
        assert_eq!(pairs, [(0, 0), (2, 2), (2, 3), (3, 2), (3, 3)]);
        assert_eq!(val, [(4, 5), (5, 4)]);
    }
}
