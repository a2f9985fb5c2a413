//! Evaluation protocols: how a benchmark set is run, beyond the matcher's own defaults.
//!
//! [`Protocol::Plain`] matches every pair as the service does (no per-pair training).
//! [`Protocol::Reference`] follows the reference's test configuration for the set (SPEC section 8,
//! the "PDC test yaml" table): FAUST_a and SCAPE_a run 12 steps of test-time adaptation per pair
//! with the unsupervised spectral losses before matching it (the deformation loss is inactive
//! there in the reference as well), FAUST_r and SCAPE none. The paper's FAUST_a and SCAPE_a
//! numbers were measured this way (SPEC discrepancy 7). SMAL_r runs 15 steps and TOPKIDS 16
//! with the Dirichlet term at weight 5 ([`crate::train::dirichlet`]); SMAL_r's non-isometric
//! branch is the xyz model's default path. DT4D inter-class (the non-isometric branch with a WKS
//! model) is refused rather than approximated.

use serde::Serialize;

/// How `pdcmatch eval` runs a set.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Protocol {
    /// The matcher as configured: what a client of the service gets.
    #[default]
    Plain,
    /// The reference's per-set test configuration (test-time adaptation where it adapts).
    Reference,
}

/// Why a protocol cannot run a set.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ProtocolError {
    #[error(
        "the reference protocol for {set} ({what}) is not implemented; use --protocol plain or --adapt N"
    )]
    Unsupported { set: String, what: &'static str },
    #[error(
        "no reference protocol is known for set {set:?} (known: FAUST_r, FAUST, SCAPE_r, SCAPE, FAUST_a, SCAPE_a, SHREC19); use --protocol plain or --adapt N"
    )]
    UnknownSet { set: String },
    #[error(
        "the reference protocol for {set} runs {steps} adaptation steps per pair and --adapt differs ({requested}); drop --adapt or use --protocol plain"
    )]
    AdaptConflict {
        set: String,
        steps: usize,
        requested: usize,
    },
}

/// The per-pair test-time adaptation a protocol runs: `steps` Adam steps of the unsupervised
/// losses, with the Dirichlet term at weight `w_dirichlet` (0: off).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Adaptation {
    pub steps: usize,
    pub w_dirichlet: f64,
}

/// The adaptation the reference's test configuration runs for `set` (matched
/// case-insensitively on the set's name; SPEC section 8).
pub fn reference_adaptation(set: &str) -> Result<Adaptation, ProtocolError> {
    let steps = |steps, w_dirichlet| Ok(Adaptation { steps, w_dirichlet });
    match set.to_ascii_lowercase().as_str() {
        "faust" | "faust_r" | "scape" | "scape_r" => steps(0, 0.0),
        "faust_a" | "scape_a" | "shrec19" | "shrec19_r" => steps(12, 0.0),
        // The non-isometric branch is the xyz model's own default inference path.
        "smal" | "smal_r" => steps(15, 5.0),
        "topkids" => steps(16, 5.0),
        "dt4d" | "dt4d_r" => Err(ProtocolError::Unsupported {
            set: set.to_string(),
            what: "15 inter-class steps with a Dirichlet loss on the non-isometric branch of \
                   a WKS model",
        }),
        _ => Err(ProtocolError::UnknownSet {
            set: set.to_string(),
        }),
    }
}

/// Test-time adaptation steps per pair of the reference's configuration for `set`.
pub fn reference_adapt_steps(set: &str) -> Result<usize, ProtocolError> {
    reference_adaptation(set).map(|a| a.steps)
}

impl Protocol {
    /// The adaptation for `set` under this protocol, given the `--adapt` steps the user asked
    /// for (`requested`; only [`Protocol::Plain`] honours it, without the Dirichlet term; the
    /// reference protocol fixes the steps itself and refuses a different explicit request).
    pub fn adaptation(
        self,
        set: &str,
        requested: Option<usize>,
    ) -> Result<Adaptation, ProtocolError> {
        match self {
            Protocol::Plain => Ok(Adaptation {
                steps: requested.unwrap_or(0),
                w_dirichlet: 0.0,
            }),
            Protocol::Reference => {
                let adaptation = reference_adaptation(set)?;
                match requested {
                    Some(requested) if requested != adaptation.steps => {
                        Err(ProtocolError::AdaptConflict {
                            set: set.to_string(),
                            steps: adaptation.steps,
                            requested,
                        })
                    }
                    _ => Ok(adaptation),
                }
            }
        }
    }

    /// [`Self::adaptation`]'s steps.
    pub fn adapt_steps(self, set: &str, requested: Option<usize>) -> Result<usize, ProtocolError> {
        self.adaptation(set, requested).map(|a| a.steps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_steps_follow_the_reference_test_configs() {
        assert_eq!(reference_adapt_steps("FAUST_a"), Ok(12));
        assert_eq!(reference_adapt_steps("scape_a"), Ok(12));
        assert_eq!(reference_adapt_steps("FAUST_r"), Ok(0));
        assert_eq!(reference_adapt_steps("SCAPE"), Ok(0));
        assert_eq!(
            reference_adaptation("SMAL_r"),
            Ok(Adaptation {
                steps: 15,
                w_dirichlet: 5.0
            })
        );
        assert!(matches!(
            reference_adapt_steps("DT4D_r"),
            Err(ProtocolError::Unsupported { .. })
        ));
        let unknown = reference_adapt_steps("my_scans").unwrap_err();
        assert!(unknown.to_string().contains("my_scans"), "{unknown}");
    }

    #[test]
    fn plain_honours_adapt_and_reference_refuses_a_different_one() {
        assert_eq!(Protocol::Plain.adapt_steps("FAUST_a", None), Ok(0));
        assert_eq!(Protocol::Plain.adapt_steps("FAUST_a", Some(6)), Ok(6));
        assert_eq!(Protocol::Plain.adapt_steps("SMAL_r", Some(3)), Ok(3));
        assert_eq!(Protocol::Reference.adapt_steps("FAUST_a", None), Ok(12));
        assert_eq!(Protocol::Reference.adapt_steps("FAUST_a", Some(12)), Ok(12));
        assert_eq!(
            Protocol::Reference.adapt_steps("FAUST_a", Some(6)),
            Err(ProtocolError::AdaptConflict {
                set: "FAUST_a".into(),
                steps: 12,
                requested: 6
            })
        );
        assert_eq!(Protocol::Reference.adapt_steps("FAUST_r", None), Ok(0));
    }
}
