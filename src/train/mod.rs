//! Unsupervised PDCMatch training (SPEC sections 5-7): the pair loss on candle tensors with
//! differentiable solves and an unrolled EM, and the training loop.
//!
//! - [`solve_op`]: differentiable SPD solves (candle has none).
//! - [`softmap_op`]: soft maps applied blockwise, never materialized (`softmax(q k^T / tau) v`);
//!   [`softmap_pair_op`]: both directions of a pair from one score matrix.
//! - [`em_tensor`]: the PDC EM with every pass on the autograd tape; [`mstep_op`]: its M-step.
//! - [`matmul_op`]: a matmul without cotangents for constant operands.
//! - [`pair_loss`]: bijectivity, orthogonality, coupling and deformation losses of a pair;
//!   [`dirichlet`]: the Dirichlet energy of a soft map (test-time refinement, non-isometric sets).
//! - [`adam`]: Adam, clipping and the cosine schedule, with savable state.
//! - [`augment`]: the reference's train-time augmentation of xyz inputs.
//! - [`data`], [`validate`]: training shapes and pairs; held-out validation.
//! - [`trainer`], [`checkpoint`], [`run`]: the loop, checkpoints and resume, logging.

pub mod adam;
pub mod augment;
pub mod checkpoint;
pub mod data;
pub mod dirichlet;
pub mod em_tensor;
pub mod matmul_op;
pub mod mstep_op;
pub mod pair_loss;
pub mod run;
pub mod sampling;
pub mod softmap_op;
pub mod softmap_pair_op;
pub mod solve_op;
pub mod trainer;
pub mod validate;

#[cfg(test)]
mod test_util;

pub use augment::XyzAugment;
pub use pair_loss::{
    DeformMode, LossValues, PairLoss, PairLossConfig, SampleBy, TrainShape,
    bijectivity_orthogonality, deform_loss_tensor, pair_loss, projector_on,
};
pub use run::{RunOptions, run_training};
pub use sampling::{inclusion_probabilities, sample_vertices_weighted};
pub use trainer::{StepRecord, TrainConfig, Trainer};

use thiserror::Error;

/// Errors of training.
#[derive(Debug, Error)]
pub enum TrainError {
    #[error("training data {what}: {message}")]
    Data { what: String, message: String },
    #[error("training configuration: {0}")]
    Config(String),
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: String, message: String },
    #[error("non-finite value at step {step}: {what}")]
    NonFinite { step: u64, what: String },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Features(#[from] crate::features::FeatureError),
    #[error("{0}")]
    Internal(String),
}
