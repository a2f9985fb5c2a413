//! pdcmatch: dense non-rigid shape correspondence with the PDCMatch method.
//!
//! Data flow (see README "Architecture"):
//! bytes -> [`mesh::TriMesh`] -> validated, normalized -> [`spectral`] operators and eigenbasis
//! -> descriptors -> per-pair functional maps -> point map -> PDC EM -> result.

pub mod cancel;
pub mod linalg;
pub mod mesh;
pub mod pipeline;
pub mod prepare;
pub mod server;
pub mod shapes;
pub mod spectral;
pub mod timing;

pub use cancel::CancelFlag;
pub use mesh::TriMesh;
