//! Subcommand implementations of the `pdcmatch` binary.

pub mod bench;
pub mod bench_dnet;
pub mod bench_learned;
pub mod bench_pair;
pub mod bench_train;
pub mod eval;
pub mod matching;
pub mod serve;
pub mod spectrum;
pub mod train;
