//! Benchmark layouts: shapes, ground-truth correspondences, splits and the reference pair order.
//!
//! Layout of a set directory (as `datasets/shape_dataset.py` of the reference):
//! - `off/<name>.<ext>`: one mesh per shape (any format [`crate::mesh::read_mesh_file`] reads;
//!   the benchmarks ship `.off`);
//! - `corres/<name>.vts`: optional ground truth, one **1-based** vertex id per line; line `k` of
//!   every file is the same point, so a pair's truth is `A.vts[k] <-> B.vts[k]`. A `0` line says
//!   that point has no counterpart on this shape (it was cut away, e.g. by `pdcmatch perturb
//!   --kind holes`): it is read as [`NO_COUNTERPART`] and a pair skips every landmark that is
//!   missing on either side ([`paired_landmarks`]). Shapes without a `.vts` file (the whole
//!   SCAPE set) use [`Correspondence::Identity`];
//! - `train.txt` / `test.txt`: optional split files, one shape name per line (SMAL_r).
//!
//! Splits, when there are no split files, are built in by set name: `FAUST_r` (100 shapes sorted
//! by number: first 80 train, last 20 test), `SCAPE` (mesh000..050 train, mesh052..071 test),
//! and every other set (FAUST_a, SCAPE_a, unknown sets): all shapes are test.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use super::EvalError;
use crate::mesh::MeshFormat;

/// Which shapes of a set to use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Test,
    /// Every shape of the set, in sorted order.
    All,
}

impl Split {
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
            Split::All => "all",
        }
    }
}

impl std::str::FromStr for Split {
    type Err = EvalError;
    fn from_str(s: &str) -> Result<Self, EvalError> {
        match s {
            "train" => Ok(Split::Train),
            "test" => Ok(Split::Test),
            "all" => Ok(Split::All),
            other => Err(EvalError::InvalidInput(format!(
                "unknown split {other:?} (train, test, all)"
            ))),
        }
    }
}

/// The landmark id of a point that has no counterpart on the shape (a `0` line in a `.vts`).
pub const NO_COUNTERPART: u32 = u32::MAX;

/// Ground truth of one shape: which vertex carries landmark `k`.
#[derive(Clone, Debug, PartialEq)]
pub enum Correspondence {
    /// `[n_landmarks]` 0-based vertex ids (from a 1-based `.vts` file); [`NO_COUNTERPART`]
    /// where the point is missing on this shape.
    Landmarks(Vec<u32>),
    /// Vertex `i` is landmark `i` for every vertex (SCAPE: all meshes share a vertex order).
    Identity,
}

impl Correspondence {
    /// The landmark vertices on a mesh of `n_vertices`, `[n_landmarks]`, range-checked
    /// (`what` names the shape in the error); [`NO_COUNTERPART`] entries are kept as they are.
    pub fn landmarks(&self, n_vertices: usize, what: &str) -> Result<Vec<u32>, EvalError> {
        match self {
            Correspondence::Identity => Ok((0..n_vertices as u32).collect()),
            Correspondence::Landmarks(v) => {
                if let Some((k, &bad)) = v
                    .iter()
                    .enumerate()
                    .find(|(_, i)| **i != NO_COUNTERPART && **i as usize >= n_vertices)
                {
                    return Err(EvalError::InvalidInput(format!(
                        "{what}: landmark {k} (line {}) is vertex {} (1-based) but the mesh has {n_vertices} vertices",
                        k + 1,
                        bad as u64 + 1
                    )));
                }
                Ok(v.clone())
            }
        }
    }
}

/// One shape of a set.
#[derive(Clone, Debug)]
pub struct ShapeEntry {
    pub name: String,
    pub mesh_path: PathBuf,
    pub correspondence: Correspondence,
}

/// A benchmark set on disk: its shapes (sorted, see [`sort_names`]) and split membership.
#[derive(Clone, Debug)]
pub struct BenchmarkSet {
    /// Set name (the directory name unless given), e.g. `FAUST_r`; selects the built-in split.
    pub name: String,
    pub dir: PathBuf,
    /// All shapes, sorted by [`sort_names`].
    pub shapes: Vec<ShapeEntry>,
    train: Vec<String>,
    test: Vec<String>,
}

/// The landmarks present on both shapes of a pair: `(target, source)` with every `k` dropped
/// where either side is [`NO_COUNTERPART`], order kept. Errors if the lists differ in length.
pub fn paired_landmarks(target: &[u32], source: &[u32]) -> Result<(Vec<u32>, Vec<u32>), EvalError> {
    if target.len() != source.len() {
        return Err(EvalError::InvalidInput(format!(
            "{} target landmarks but {} source landmarks (line k of every .vts must be the same point)",
            target.len(),
            source.len()
        )));
    }
    Ok(target
        .iter()
        .zip(source)
        .filter(|&(&t, &s)| t != NO_COUNTERPART && s != NO_COUNTERPART)
        .map(|(&t, &s)| (t, s))
        .unzip())
}

/// The text of a `.vts` file for `[n_landmarks]` 0-based ids: one 1-based id per line, `0` for
/// [`NO_COUNTERPART`] (what [`read_vts`] reads back).
pub fn vts_text(landmarks: &[u32]) -> String {
    landmarks
        .iter()
        .map(|&v| {
            if v == NO_COUNTERPART {
                "0\n".to_string()
            } else {
                format!("{}\n", u64::from(v) + 1)
            }
        })
        .collect()
}

/// Reads a `.vts` file: one 1-based vertex id per line (blank lines ignored), returned 0-based;
/// `0` (no counterpart on this shape) becomes [`NO_COUNTERPART`].
pub fn read_vts(path: &Path) -> Result<Vec<u32>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.is_empty() {
            continue;
        }
        let parse_err = |message: String| EvalError::Parse {
            path: path.to_path_buf(),
            line: i + 1,
            message,
        };
        let v: i64 = t
            .parse()
            .map_err(|e| parse_err(format!("{t:?} is not an integer vertex id: {e}")))?;
        if v == 0 {
            out.push(NO_COUNTERPART);
            continue;
        }
        if v < 0 || v > u32::MAX as i64 {
            return Err(parse_err(format!(
                "vertex id {v} out of range (ids are 1-based; 0 means no counterpart)"
            )));
        }
        out.push((v - 1) as u32);
    }
    Ok(out)
}

/// Integer right before the extension of a file name or stem (`tr_reg_080` -> 80).
fn trailing_number(name: &str) -> Option<u64> {
    let digits: String = name
        .chars()
        .rev()
        .take_while(|c| c.is_ascii_digit())
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    digits.parse().ok()
}

/// The reference's `sort_list`: by the integer right before the extension when every name has
/// one (ties broken lexicographically, so the order is total), else lexicographic.
pub fn sort_names(names: &mut [String]) {
    let keys: Option<Vec<u64>> = names.iter().map(|n| trailing_number(n)).collect();
    if keys.is_some() {
        names.sort_by(|a, b| {
            (trailing_number(a), a.as_str()).cmp(&(trailing_number(b), b.as_str()))
        });
    } else {
        names.sort();
    }
}

/// Names listed in a split file (one per line, blank lines ignored), file order kept: the
/// reference reads SMAL's split files line by line without sorting.
fn read_split_file(path: &Path) -> Result<Vec<String>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
    Ok(text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(str::to_string)
        .collect())
}

impl BenchmarkSet {
    /// Opens the set in `dir` (layout in the module docs). `name` overrides the set name used to
    /// pick a built-in split (default: the directory's name).
    ///
    /// Errors: no `off/` folder or no mesh in it, two meshes with the same name, an unreadable or
    /// malformed `.vts` (file and line named), a split file naming a missing shape, or a FAUST_r
    /// folder without exactly 100 shapes (the reference asserts that).
    pub fn open(dir: &Path, name: Option<&str>) -> Result<BenchmarkSet, EvalError> {
        let layout = |message: String| EvalError::Layout {
            dir: dir.to_path_buf(),
            message,
        };
        let set_name = match name {
            Some(n) => n.to_string(),
            None => dir
                .file_name()
                .and_then(|s| s.to_str())
                .map(str::to_string)
                .ok_or_else(|| layout("cannot derive a set name from the path".into()))?,
        };
        let off_dir = dir.join("off");
        let entries = std::fs::read_dir(&off_dir).map_err(|e| EvalError::io(&off_dir, e))?;
        let mut meshes: BTreeMap<String, PathBuf> = BTreeMap::new();
        for entry in entries {
            let path = entry.map_err(|e| EvalError::io(&off_dir, e))?.path();
            let (Some(stem), Some(ext)) = (
                path.file_stem().and_then(|s| s.to_str()),
                path.extension().and_then(|s| s.to_str()),
            ) else {
                continue;
            };
            if MeshFormat::from_extension(ext).is_none() || !path.is_file() {
                continue;
            }
            if let Some(prev) = meshes.insert(stem.to_string(), path.clone()) {
                return Err(layout(format!(
                    "two meshes named {stem}: {} and {}",
                    prev.display(),
                    path.display()
                )));
            }
        }
        if meshes.is_empty() {
            return Err(layout(format!("no mesh files in {}", off_dir.display())));
        }
        let mut names: Vec<String> = meshes.keys().cloned().collect();
        sort_names(&mut names);
        let mut shapes = Vec::with_capacity(names.len());
        for n in &names {
            let vts = dir.join("corres").join(format!("{n}.vts"));
            let correspondence = if vts.is_file() {
                Correspondence::Landmarks(read_vts(&vts)?)
            } else {
                Correspondence::Identity
            };
            shapes.push(ShapeEntry {
                name: n.clone(),
                mesh_path: meshes[n].clone(),
                correspondence,
            });
        }
        let (train, test) = splits(dir, &set_name, &names, &layout)?;
        let known: HashSet<&str> = names.iter().map(String::as_str).collect();
        for n in train.iter().chain(&test) {
            if !known.contains(n.as_str()) {
                return Err(layout(format!("split names {n} but off/ has no such mesh")));
            }
        }
        Ok(BenchmarkSet {
            name: set_name,
            dir: dir.to_path_buf(),
            shapes,
            train,
            test,
        })
    }

    /// Shape names of a split, in the reference's order.
    pub fn split(&self, split: Split) -> Vec<String> {
        match split {
            Split::Train => self.train.clone(),
            Split::Test => self.test.clone(),
            Split::All => self.shapes.iter().map(|s| s.name.clone()).collect(),
        }
    }

    pub fn shape(&self, name: &str) -> Option<&ShapeEntry> {
        self.shapes.iter().find(|s| s.name == name)
    }

    /// All ordered pairs `(X, Y)` of the split, self-pairs included, in the reference order
    /// (`itertools.product(split, repeat=2)`: X outer, Y inner). `limit = Some(n)` keeps the
    /// first `n` pairs of that list (so a small limit evaluates X = the first shape against the
    /// first `n` shapes). The harness matches source = Y onto target = X (see the module docs
    /// of [`super`]).
    pub fn pairs(&self, split: Split, limit: Option<usize>) -> Vec<(String, String)> {
        let names = self.split(split);
        let total = names.len() * names.len();
        let n = limit.map_or(total, |l| l.min(total));
        (0..n)
            .map(|i| {
                (
                    names[i / names.len()].clone(),
                    names[i % names.len()].clone(),
                )
            })
            .collect()
    }
}

/// Train and test lists: split files when present, else the built-in split of `set_name`.
fn splits(
    dir: &Path,
    set_name: &str,
    sorted: &[String],
    layout: &dyn Fn(String) -> EvalError,
) -> Result<(Vec<String>, Vec<String>), EvalError> {
    let (train_txt, test_txt) = (dir.join("train.txt"), dir.join("test.txt"));
    if train_txt.is_file() || test_txt.is_file() {
        let read = |p: &Path| {
            if p.is_file() {
                read_split_file(p)
            } else {
                Ok(Vec::new())
            }
        };
        return Ok((read(&train_txt)?, read(&test_txt)?));
    }
    match set_name {
        "FAUST_r" => {
            if sorted.len() != 100 {
                return Err(layout(format!(
                    "FAUST_r must have 100 shapes (the reference asserts it), found {}",
                    sorted.len()
                )));
            }
            Ok((sorted[..80].to_vec(), sorted[80..].to_vec()))
        }
        "SCAPE" => {
            // mesh051 is absent from the data; split by number so that a missing pose does not
            // shift the boundary.
            let num = |n: &String| trailing_number(n).unwrap_or(u64::MAX);
            Ok((
                sorted.iter().filter(|n| num(n) <= 50).cloned().collect(),
                sorted
                    .iter()
                    .filter(|n| (52..=71).contains(&num(n)))
                    .cloned()
                    .collect(),
            ))
        }
        _ => Ok((Vec::new(), sorted.to_vec())),
    }
}
