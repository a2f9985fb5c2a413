//! Learned per-vertex features: DiffusionNet (Sharp et al.) in the PDCMatch/ULRSSM variant,
//! as a candle module that loads the reference checkpoints and can be trained.
//!
//! - [`inputs`]: per-shape network inputs (spectral basis, mass, gradient operators, WKS or
//!   xyz) as f32 tensors built from a [`crate::prepare::PreparedShape`].
//! - [`diffusion_net`]: the model.
//! - [`sparse_op`]: sparse CSR x dense product with backward, used for the gradient operators.

mod block_op;
pub mod diffusion_net;
pub mod dropout;
pub(crate) mod dtype;
pub mod inputs;
pub(crate) mod kernels;
pub(crate) mod linear_op;
pub mod sparse_op;

pub use diffusion_net::{DiffusionNet, DiffusionNetConfig, Intermediates, MIN_DIFFUSION_TIME};
pub use dropout::Dropout;
pub use inputs::{InputKind, ShapeInputs};
pub use sparse_op::SparseCsr;

use thiserror::Error;

#[derive(Debug, Error)]
pub enum FeatureError {
    #[error("invalid sparse operator: {0}")]
    InvalidSparse(String),
    #[error("invalid network input: {0}")]
    InvalidInput(String),
    #[error("weights {path}: {message}")]
    Weights { path: String, message: String },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}
