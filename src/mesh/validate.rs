//! (to be written)
pub struct MeshReport;
pub fn validate() {}
