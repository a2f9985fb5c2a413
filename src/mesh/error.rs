use thiserror::Error;

/// Everything that can be wrong with mesh input. Each variant names the problem, where it is and,
/// where one applies, the limit that was exceeded.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum MeshError {
    #[error("unsupported mesh format: {0}")]
    UnsupportedFormat(String),
    #[error("{format} parse error at {location}: {message}")]
    Parse {
        format: &'static str,
        /// Human-readable position, e.g. "line 12" or "byte 84".
        location: String,
        message: String,
    },
    #[error("{format}: input ends early ({message})")]
    Truncated {
        format: &'static str,
        message: String,
    },
    #[error("{what} = {value} exceeds the limit of {limit}")]
    LimitExceeded {
        what: &'static str,
        value: u64,
        limit: u64,
    },
    #[error("header declares {declared} {what} but the body has {found}")]
    CountMismatch {
        what: &'static str,
        declared: u64,
        found: u64,
    },
    #[error("mesh has no vertices")]
    Empty,
    #[error("mesh has no faces (after dropping {dropped_degenerate} degenerate faces)")]
    NoFaces { dropped_degenerate: usize },
    #[error("vertex {vertex} has a non-finite coordinate")]
    NonFinite { vertex: usize },
    #[error("face {face} references vertex {index} but the mesh has {n_vertices} vertices")]
    IndexOutOfRange {
        face: usize,
        index: i64,
        n_vertices: usize,
    },
    #[error("glTF: {0}")]
    Gltf(String),
    #[error("external resource refused: {uri} (only embedded buffers and data URIs are read)")]
    ExternalUri { uri: String },
    /// A binary structure (glTF accessor or buffer view, PLY list) points outside its data.
    #[error("{format}: {what} is out of bounds: {message}")]
    OutOfBounds {
        format: &'static str,
        /// What was out of bounds, e.g. "accessor 3".
        what: String,
        message: String,
    },
    /// The mesh has zero (or non-finite) total area, so it cannot be scaled to unit area.
    #[error("mesh total area is {area}; cannot normalize to unit area")]
    ZeroArea { area: f64 },
    #[error("i/o error: {0}")]
    Io(String),
}
