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

/// `--refine` / `--no-refine` (mutually exclusive) as the matcher's refinement choice; neither:
/// the method's default.
pub fn refine_flag(refine: bool, no_refine: bool) -> Option<bool> {
    match (refine, no_refine) {
        (true, _) => Some(true),
        (_, true) => Some(false),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn refine_flags_map_to_the_matcher_choice() {
        assert_eq!(super::refine_flag(false, false), None);
        assert_eq!(super::refine_flag(true, false), Some(true));
        assert_eq!(super::refine_flag(false, true), Some(false));
    }
}
