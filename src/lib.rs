//! pdcmatch: dense non-rigid shape correspondence with the PDCMatch method.
//!
//! Data flow (see README "Architecture"):
//! bytes -> [`mesh::TriMesh`] -> validated, normalized -> [`spectral`] operators and eigenbasis
//! -> descriptors -> per-pair functional maps ([`fmap`]) -> point map -> PDC EM ([`pdc`])
//! -> [`pipeline::MatchResult`].

pub mod assemble;
pub mod axiomatic;
pub mod cancel;
pub mod eval;
pub mod features;
pub mod fmap;
pub mod knn;
pub mod learned;
pub mod linalg;
pub mod mesh;
pub mod pdc;
pub mod perturb;
pub mod pipeline;
pub mod prepare;
pub mod quality;
pub mod server;
pub mod shapes;
pub mod spectral;
pub mod timing;
pub mod train;

pub use cancel::CancelFlag;
pub use mesh::TriMesh;
