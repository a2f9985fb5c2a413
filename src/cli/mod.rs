//! Subcommand implementations of the `pdcmatch` binary.

pub mod bench;
pub mod serve;
pub mod spectrum;
