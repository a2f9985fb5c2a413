//! Unsupervised PDCMatch training (SPEC sections 5-7): the pair loss on candle tensors with
//! differentiable solves and an unrolled EM, and the training loop.
//!
//! - [`solve_op`]: differentiable SPD solves (candle has none).
//! - [`em_tensor`]: the PDC EM with every pass on the autograd tape.
//! - [`pair_loss`]: bijectivity, orthogonality, coupling and deformation losses of a pair.

pub mod em_tensor;
pub mod pair_loss;
pub mod solve_op;

pub use pair_loss::{
    DeformMode, LossValues, PairLoss, PairLossConfig, TrainShape, bijectivity_orthogonality,
    deform_loss_tensor, pair_loss,
};
