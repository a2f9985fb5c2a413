//! pdcmatch: dense non-rigid shape correspondence with the PDCMatch method.
//!
//! Data flow (see README "Architecture"): bytes -> [`mesh::TriMesh`] -> validated, main part
//! normalized ([`prepare`]) -> [`spectral`] operators and eigenbasis -> descriptors or
//! DiffusionNet features ([`features`]) -> functional map and point map ([`fmap`]) -> PDC EM
//! ([`pdc`]) -> [`matcher::MatchResult`] -> components carried and the pair's quality
//! ([`assemble`], [`quality`]) -> [`response::MatchResponse`].
//!
//! Layers (a module imports only modules of its own layer or below; no cycles):
//! 1. `cancel`, `timing`, `linalg`, `stats`, `knn`, `mesh`, `remesh`, `shapes`
//! 2. `spectral`, then `prepare` (per-shape preparation) and `store` (content keys, caches)
//! 3. `fmap`, `pdc`, `features`, `quality`
//! 4. `matcher` (the trait every method implements), `assemble` (whole inputs), `response`
//! 5. `eval` (runs any matcher), `train` (its validation uses `eval`), `perturb`
//! 6. `axiomatic`, `learned` (its test-time adaptation uses `train`), then `methods` (the
//!    factory that names them)
//! 7. `server`, and the binary's `cli`

pub mod assemble;
pub mod axiomatic;
pub mod cancel;
pub mod eval;
pub mod features;
pub mod fmap;
pub mod knn;
pub mod learned;
pub mod linalg;
pub mod matcher;
pub mod mesh;
pub mod methods;
pub mod pdc;
pub mod perturb;
pub mod prepare;
pub mod quality;
pub mod remesh;
pub mod response;
pub mod server;
pub mod shapes;
pub mod spectral;
pub mod stats;
pub mod store;
pub mod timing;
pub mod train;

pub use cancel::CancelFlag;
pub use mesh::TriMesh;
