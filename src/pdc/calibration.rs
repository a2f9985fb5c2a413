//! The calibrated confidence's logistic weights over the signals of [`super::confidence`]:
//! one set for matches with feature evidence (the learned method), one for matches without
//! (the axiomatic method). Both were fitted on training pairs only.

use super::confidence::{N_SIGNALS, SIGNAL_NAMES, VertexSignals};

/// Logistic weights of the calibrated confidence.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ConfidenceWeights {
    pub bias: f64,
    /// Per signal, in [`SIGNAL_NAMES`] order.
    pub weights: [f64; N_SIGNALS],
}

/// [`ConfidenceWeights::with_features`]'s bias and weights: every signal, as the
/// leave-one-file-out comparison of `scripts/fit_confidence.py --cv` chose (0.821 mean AUROC on
/// the held-out training file of six, against 0.790 for nine signals and 0.762 for the six
/// without features). Several signals are correlated (plain, smoothed and wide versions), so single
/// weights have mixed signs; only their sum is meaningful.
const WITH_FEATURES_BIAS: f64 = -0.798;
const WITH_FEATURES: [(&str, f64); N_SIGNALS] = [
    ("posterior", 0.4982),
    ("posterior_smooth", 0.1991),
    ("log_residual", -0.2946),
    ("log_residual_smooth", 0.1574),
    ("distortion", -0.8481),
    ("distortion_smooth", -1.695),
    ("collapse", -2.03),
    ("pair_posterior", -2.765),
    ("posterior_wide", -1.095),
    ("distortion_wide", 0.2845),
    ("wks_distance", -4.031),
    ("wks_distance_smooth", 2.956),
    ("extremity", 0.7894),
    ("extremity_gap", -0.7755),
    ("feature_disagreement", -0.03004),
    ("feature_disagreement_smooth", 0.192),
    ("feature_score_gap", -0.9586),
    ("feature_score_gap_smooth", 1.859),
    ("feature_disagreement_wide", -1.152),
    ("log_residual_wide", -0.7121),
];

impl Default for ConfidenceWeights {
    /// The weights for a match without feature evidence (the axiomatic method): fitted by
    /// logistic regression on training pairs only (FAUST_r tr_reg_000..079 and SCAPE
    /// mesh000..050) with the default method, on six of the signals: the others add nothing
    /// on the training pairs once these are in (`scripts/fit_confidence.py`; the commands are
    /// in `docs/experiments.md`, "Per-vertex confidence").
    fn default() -> Self {
        Self::named(
            3.638,
            &[
                ("posterior", 0.01222),
                ("log_residual_smooth", -0.5051),
                ("collapse", -2.703),
                ("distortion_wide", -7.866),
                ("wks_distance_smooth", -0.6129),
                ("extremity_gap", -1.766),
            ],
        )
    }
}

impl ConfidenceWeights {
    /// The weights for a match with feature evidence (the learned method), with the
    /// `feature_*` signals in: fitted like [`Self::default`] on FAUST_r and SCAPE training
    /// pairs plus anisotropically remeshed FAUST_r training shapes (tr_reg_060..079, `pdcmatch
    /// remesh --direction random`), so that the edge-length signals see more than one meshing
    /// (pair lists in `docs/pairs/*.train*.pairs`).
    pub fn with_features() -> Self {
        Self::named(WITH_FEATURES_BIAS, &WITH_FEATURES)
    }

    /// `bias` and the named signals' weights (the others 0; an unknown name is ignored).
    fn named(bias: f64, named: &[(&str, f64)]) -> Self {
        let mut weights = [0.0; N_SIGNALS];
        for &(name, w) in named {
            if let Some(c) = SIGNAL_NAMES.iter().position(|&n| n == name) {
                weights[c] = w;
            }
        }
        Self { bias, weights }
    }

    /// `[n]` confidences in `[0, 1]` (`sigmoid(bias + weights . s)`; a non-finite score gives 0).
    pub fn apply(&self, signals: &VertexSignals) -> Vec<f64> {
        signals
            .rows
            .iter()
            .map(|s| {
                let z = self.bias + self.weights.iter().zip(s).map(|(w, x)| w * x).sum::<f64>();
                if z.is_nan() {
                    0.0
                } else {
                    (1.0 / (1.0 + (-z).exp())).clamp(0.0, 1.0)
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_weighted_signal_exists() {
        let named: Vec<&str> = WITH_FEATURES.iter().map(|&(n, _)| n).collect();
        for name in &named {
            assert!(SIGNAL_NAMES.contains(name), "{name}");
        }
        let with = ConfidenceWeights::with_features();
        let nonzero = with.weights.iter().filter(|&&w| w != 0.0).count();
        assert_eq!(nonzero, named.len(), "every named weight landed");
        assert_eq!(
            ConfidenceWeights::default()
                .weights
                .iter()
                .filter(|&&w| w != 0.0)
                .count(),
            6
        );
        // The weights without features never look at the feature signals (0 for the axiomatic
        // method): a match without evidence scores the same whatever they hold.
        for (c, name) in SIGNAL_NAMES.iter().enumerate() {
            if name.starts_with("feature_") {
                assert_eq!(ConfidenceWeights::default().weights[c], 0.0, "{name}");
            }
        }
    }

    #[test]
    fn confidences_fall_as_the_feature_evidence_disagrees() {
        let with = ConfidenceWeights::with_features();
        let c = |name: &str| SIGNAL_NAMES.iter().position(|&n| n == name).expect(name);
        // A vertex whose neighbourhood agrees with the features' own nearest against one
        // whose whole neighbourhood lies 0.3 away from it, 0.5 less similar (every other
        // signal equal).
        let disagreement = [
            "feature_disagreement",
            "feature_disagreement_smooth",
            "feature_disagreement_wide",
        ];
        let mut agree = [0.0; N_SIGNALS];
        agree[c("posterior")] = 1.0;
        for name in disagreement {
            agree[c(name)] = (1e-3f64).ln();
        }
        let mut disagree = agree;
        for name in disagreement {
            disagree[c(name)] = (0.3f64).ln();
        }
        for name in ["feature_score_gap", "feature_score_gap_smooth"] {
            disagree[c(name)] = 0.5;
        }
        let scores = with.apply(&VertexSignals {
            rows: vec![agree, disagree],
        });
        // Compared as log-odds: both are near 1, where probabilities saturate.
        let logit = |p: f64| (p / (1.0 - p)).ln();
        assert!(logit(scores[0]) > logit(scores[1]) + 2.0, "{scores:?}");
    }

    #[test]
    fn confidences_are_probabilities_that_rise_with_a_positive_weight() {
        let w = ConfidenceWeights {
            bias: -2.0,
            weights: {
                let mut w = [0.0; N_SIGNALS];
                w[0] = 4.0;
                w[2] = -1.0;
                w
            },
        };
        let row = |p: f64, r: f64| {
            let mut s = [0.0; N_SIGNALS];
            s[0] = p;
            s[2] = r;
            s
        };
        let s = VertexSignals {
            rows: vec![
                row(0.1, 0.0),
                row(0.9, 0.0),
                row(0.9, 5.0),
                row(f64::NAN, 0.0),
            ],
        };
        let c = w.apply(&s);
        assert!(c.iter().all(|v| (0.0..=1.0).contains(v)));
        assert!(c[1] > c[0] && c[2] < c[1]);
        assert_eq!(c[3], 0.0);
        let d = ConfidenceWeights::default().apply(&s);
        assert!(d.iter().all(|v| (0.0..=1.0).contains(v)));
    }
}
