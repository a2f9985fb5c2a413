//! (to be written)
pub struct Normalization;
pub fn normalize() {}
