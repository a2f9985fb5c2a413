use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum SpectralError {
    #[error("cancelled")]
    Cancelled,
    #[error("sparse Cholesky factorization failed: {0}")]
    Factorization(String),
    #[error(
        "eigensolver did not converge: {converged} of {requested} eigenpairs after {iterations} restarts"
    )]
    NotConverged {
        converged: usize,
        requested: usize,
        iterations: usize,
    },
    #[error("requested {requested} eigenpairs but the mesh has only {available} usable vertices")]
    TooFewVertices { requested: usize, available: usize },
    #[error("invalid input: {0}")]
    InvalidInput(String),
}
