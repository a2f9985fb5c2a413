//! Per-shape spectral operators (all in f64): cotangent Laplacian and lumped mass, the
//! Laplace-Beltrami eigenbasis, DiffusionNet gradient operators, descriptors and geodesics.

mod block_gram_schmidt;
pub mod cholesky;
pub mod descriptors;
pub mod eigen;
mod error;
pub mod frames;
pub mod geodesic;
pub mod geodesic_heat;
pub mod gradient;
pub mod laplacian;

pub use error::SpectralError;
