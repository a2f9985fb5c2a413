//! Which pairs an evaluation runs: every ordered pair of a split ([`BenchmarkSet::pairs`]) or the
//! pairs listed in a file ([`PairList::from_file`]), optionally cut to the first `limit`.
//!
//! # Pair file
//! One benchmark pair per line, `X Y` or `X,Y` (spaces and tabs around either separator are
//! ignored); blank lines and `#` comments (whole lines or the rest of a line) are skipped. `X`
//! and `Y` are shape names of the set (the mesh file stems under `off/`, any split). A line
//! `X Y` is the benchmark pair `(X, Y)` of the module docs of [`super`]: source = Y is matched
//! onto target = X and the error is measured on X. Pairs run in file order, repeats included.

use std::fmt;
use std::path::{Path, PathBuf};

use thiserror::Error;

use super::dataset::{BenchmarkSet, Split};

/// How many shape names an [`PairFileError::UnknownShape`] message lists.
const KNOWN_PREVIEW: usize = 5;

/// Why a pair file cannot be used. Every variant names the file; line numbers are 1-based.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum PairFileError {
    #[error("pair file {path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error(
        "pair file {path}:{line}: {text:?} is not a pair ({reason}); write `X Y` or `X,Y` with two shape names"
    )]
    BadLine {
        path: PathBuf,
        line: usize,
        text: String,
        reason: String,
    },
    #[error(
        "pair file {path}:{line}: set {set} has no shape {name:?}; its {n_shapes} shapes are {known} (names are mesh file stems under off/)"
    )]
    UnknownShape {
        path: PathBuf,
        line: usize,
        name: String,
        set: String,
        n_shapes: usize,
        /// The first few shape names, comma-separated, `...` when there are more.
        known: String,
    },
    #[error("pair file {path} lists no pairs (only blank lines and comments)")]
    Empty { path: PathBuf },
}

/// Where a [`PairList`] came from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PairOrigin {
    /// Every ordered pair of the split, X outer, Y inner.
    Split(Split),
    /// A pair file (see the module docs).
    File(PathBuf),
}

impl fmt::Display for PairOrigin {
    /// What the report's `pairs_from` field says: `all ordered pairs of <split>` or
    /// `file: <path>`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PairOrigin::Split(s) => write!(f, "all ordered pairs of {}", s.name()),
            PairOrigin::File(p) => write!(f, "file: {}", p.display()),
        }
    }
}

/// The benchmark pairs `(X, Y)` of one evaluation, in evaluation order, and their origin.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PairList {
    /// `[n_pairs]` of `(X = target, Y = source)` shape names, all shapes of the set.
    pub pairs: Vec<(String, String)>,
    pub origin: PairOrigin,
}

impl PairList {
    /// Every ordered pair of `split` in the reference order ([`BenchmarkSet::pairs`]).
    pub fn split(set: &BenchmarkSet, split: Split) -> Self {
        PairList {
            pairs: set.pairs(split, None),
            origin: PairOrigin::Split(split),
        }
    }

    /// Reads and checks a pair file against the shapes of `set` (format in the module docs).
    pub fn from_file(path: &Path, set: &BenchmarkSet) -> Result<Self, PairFileError> {
        let text = std::fs::read_to_string(path).map_err(|e| PairFileError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let names: Vec<&str> = set.shapes.iter().map(|s| s.name.as_str()).collect();
        Ok(PairList {
            pairs: parse_pair_file(&text, path, &set.name, &names)?,
            origin: PairOrigin::File(path.to_path_buf()),
        })
    }

    /// Keeps the first `limit` pairs (all with `None`).
    pub fn limited(mut self, limit: Option<usize>) -> Self {
        if let Some(n) = limit {
            self.pairs.truncate(n);
        }
        self
    }
}

/// Parses the text of a pair file (`path` only names it in errors) and checks every name
/// against `known` (the shape names of set `set_name`). Returns `[n_pairs]` `(X, Y)` in file
/// order.
pub fn parse_pair_file(
    text: &str,
    path: &Path,
    set_name: &str,
    known: &[&str],
) -> Result<Vec<(String, String)>, PairFileError> {
    let mut pairs = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let content = raw.split('#').next().unwrap_or_default().trim();
        if content.is_empty() {
            continue;
        }
        let (x, y) = split_pair(content).map_err(|reason| PairFileError::BadLine {
            path: path.to_path_buf(),
            line,
            text: raw.trim().to_string(),
            reason,
        })?;
        for name in [x, y] {
            if !known.contains(&name) {
                return Err(PairFileError::UnknownShape {
                    path: path.to_path_buf(),
                    line,
                    name: name.to_string(),
                    set: set_name.to_string(),
                    n_shapes: known.len(),
                    known: preview(known),
                });
            }
        }
        pairs.push((x.to_string(), y.to_string()));
    }
    if pairs.is_empty() {
        return Err(PairFileError::Empty {
            path: path.to_path_buf(),
        });
    }
    Ok(pairs)
}

/// `X,Y` (a comma present) or `X Y`: exactly two non-empty names without inner whitespace.
fn split_pair(content: &str) -> Result<(&str, &str), String> {
    let fields: Vec<&str> = if content.contains(',') {
        content.split(',').map(str::trim).collect()
    } else {
        content.split_whitespace().collect()
    };
    match fields.as_slice() {
        [x, y] if x.is_empty() || y.is_empty() => Err("an empty name beside the comma".into()),
        [x, y] if x.contains(char::is_whitespace) || y.contains(char::is_whitespace) => {
            Err("a name contains whitespace (mixed separators?)".into())
        }
        [x, y] => Ok((x, y)),
        fields => Err(format!("{} names, expected 2", fields.len())),
    }
}

/// The first [`KNOWN_PREVIEW`] names, comma-separated, `, ...` appended when there are more.
fn preview(known: &[&str]) -> String {
    let mut s = known
        .iter()
        .take(KNOWN_PREVIEW)
        .copied()
        .collect::<Vec<_>>()
        .join(", ");
    if known.len() > KNOWN_PREVIEW {
        s.push_str(", ...");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    const KNOWN: [&str; 7] = ["a0", "a1", "a2", "b0", "b1", "b2", "c0"];

    fn parse(text: &str) -> Result<Vec<(String, String)>, PairFileError> {
        parse_pair_file(text, Path::new("p.txt"), "toy", &KNOWN)
    }

    fn pair(x: &str, y: &str) -> (String, String) {
        (x.to_string(), y.to_string())
    }

    #[test]
    fn both_separators_comments_and_blank_lines() {
        let text = "# benchmark pairs\n\
                    a0 a1\n\
                    \n\
                    \ta2\t  b0  \n\
                    b1,b2\n\
                    c0 , a0   # trailing comment\n\
                    \x20\x20# indented comment\n\
                    a1,a1\r\n\
                    a0 a1\n";
        let pairs = parse(text).expect("valid file");
        assert_eq!(
            pairs,
            vec![
                pair("a0", "a1"),
                pair("a2", "b0"),
                pair("b1", "b2"),
                pair("c0", "a0"),
                pair("a1", "a1"),
                pair("a0", "a1"),
            ]
        );
    }

    #[test]
    fn bad_lines_name_their_line() {
        for (text, line, needle) in [
            ("a0 a1\na0\n", 2, "1 names"),
            ("a0 a1 a2\n", 1, "3 names"),
            ("\n\na0,\n", 3, "empty name"),
            (",a1\n", 1, "empty name"),
            ("a0,a1,a2\n", 1, "3 names"),
            ("a0, a1 a2\n", 1, "whitespace"),
        ] {
            match parse(text) {
                Err(e @ PairFileError::BadLine { line: l, .. }) => {
                    assert_eq!(l, line, "{text:?}");
                    let msg = e.to_string();
                    assert!(msg.contains(needle), "{text:?}: {msg}");
                    assert!(msg.contains(&format!("p.txt:{line}")), "{msg}");
                }
                other => panic!("{text:?}: {other:?}"),
            }
        }
    }

    #[test]
    fn unknown_names_are_named_with_their_line_and_the_known_shapes() {
        let e = parse("a0 a1\n# x\nb0 tr_reg_080\n").expect_err("unknown name");
        assert!(
            matches!(&e, PairFileError::UnknownShape { line: 3, name, n_shapes: 7, .. } if name == "tr_reg_080"),
            "{e:?}"
        );
        let msg = e.to_string();
        for part in [
            "p.txt:3",
            "\"tr_reg_080\"",
            "set toy",
            "a0, a1, a2, b0, b1, ...",
        ] {
            assert!(msg.contains(part), "{part}: {msg}");
        }
        assert!(!msg.contains("c0"), "{msg}");
        // Names are exact: case and extensions matter.
        assert!(matches!(
            parse("A0 a1\n"),
            Err(PairFileError::UnknownShape { line: 1, .. })
        ));
        assert!(matches!(
            parse("a0 a1.off\n"),
            Err(PairFileError::UnknownShape { line: 1, .. })
        ));
    }

    #[test]
    fn empty_files_and_limits() {
        assert!(matches!(
            parse("# nothing\n\n  \n"),
            Err(PairFileError::Empty { .. })
        ));
        let list = PairList {
            pairs: parse("a0 a1\nb0 b1\nc0 c0\n").expect("valid"),
            origin: PairOrigin::File("p.txt".into()),
        };
        assert_eq!(list.clone().limited(None).pairs.len(), 3);
        assert_eq!(
            list.clone().limited(Some(2)).pairs,
            vec![pair("a0", "a1"), pair("b0", "b1")]
        );
        assert_eq!(list.clone().limited(Some(10)).pairs.len(), 3);
        assert_eq!(list.origin.to_string(), "file: p.txt");
        assert_eq!(
            PairOrigin::Split(Split::Test).to_string(),
            "all ordered pairs of test"
        );
    }
}
