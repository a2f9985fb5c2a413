//! Remeshing: half-edge-collapse decimation to a target edge length ([`decimate`]), tangential
//! relaxation onto the input surface ([`relax`]) and Delaunay edge flips ([`flip`]). Used by
//! `pdcmatch remesh` (anisotropic copies of benchmark shapes), the robustness suite's
//! `decimate` perturbation and the trainer's resolution sampling.

pub mod decimate;
pub mod flip;
pub mod relax;
