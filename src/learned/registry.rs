//! The models pdcmatch ships, embedded in the binary: each one's weights and card
//! (`assets/models/<name>.safetensors` and `<name>.md`), the input it takes and the shape
//! categories it was trained on. `pdcmatch models`, `--model NAME`, the service's `"model"`
//! option and `GET /v1/models` all read [`MODELS`].
//!
//! Every model was trained by `pdcmatch train` on research-only benchmark data; its card says
//! on what, how, and with which validation and test results.

use candle_core::Device;

use super::{LearnedError, LearnedMatcher, LearnedParams};
use crate::features::{DiffusionNet, InputKind};

/// One shipped model.
#[derive(Debug)]
pub struct RegisteredModel {
    /// The name callers use (`--model`, `"model"`), also the asset's file stem.
    pub name: &'static str,
    /// The network's input: WKS (intrinsic, any orientation) or xyz (oriented positions).
    pub input: InputKind,
    /// Shape categories it was trained on, e.g. `humans`.
    pub categories: &'static [&'static str],
    /// Benchmark sets of its training shapes.
    pub trained_on: &'static [&'static str],
    /// One line: what to use it for.
    pub summary: &'static str,
    /// The safetensors weights (reference state-dict key names).
    pub bytes: &'static [u8],
    /// The model card (Markdown).
    pub card: &'static str,
}

impl PartialEq for RegisteredModel {
    fn eq(&self, other: &Self) -> bool {
        self.name == other.name
    }
}

impl Eq for RegisteredModel {}

/// The models, the default first.
pub static MODELS: &[RegisteredModel] = &[
    RegisteredModel {
        name: "pdcmatch_faust_scape",
        input: InputKind::Wks,
        categories: &["humans"],
        trained_on: &["FAUST_r", "SCAPE"],
        summary: "Humans: scans and templates of people in any pose, any orientation (WKS input).",
        bytes: include_bytes!("../../assets/models/pdcmatch_faust_scape.safetensors"),
        card: include_str!("../../assets/models/pdcmatch_faust_scape.md"),
    },
    RegisteredModel {
        name: "pdcmatch_smal",
        input: InputKind::Xyz,
        categories: &["quadrupeds"],
        trained_on: &["SMAL_r"],
        summary: "Four-legged animals (cats, dogs, horses, cows, hippos, ...); xyz input \
                  trained y up, other orientations searched in principal frames when the map \
                  scores low.",
        bytes: include_bytes!("../../assets/models/pdcmatch_smal.safetensors"),
        card: include_str!("../../assets/models/pdcmatch_smal.md"),
    },
];

/// The name of the model `--method learned` runs when none is named.
pub const DEFAULT_MODEL: &str = "pdcmatch_faust_scape";

/// The name that runs every shipped model and keeps the best-scoring map
/// ([`super::auto::AutoMatcher`]).
pub use crate::matcher::AUTO_MODEL as AUTO;

/// `"<name>-<first 12 hex digits of blake3(bytes)>"`, the id [`LearnedMatcher`] reports.
pub fn model_id(stem: &str, bytes: &[u8]) -> String {
    let hash = blake3::hash(bytes).to_hex();
    format!("{stem}-{}", &hash.as_str()[..12])
}

impl RegisteredModel {
    /// The id results report as `model`: the name and the first 12 hex digits of the blake3
    /// hash of the weights.
    pub fn id(&self) -> String {
        model_id(self.name, self.bytes)
    }

    /// Label of the model in errors and logs.
    pub fn origin(&self) -> String {
        format!("<embedded {}>", self.name)
    }
}

/// The default model ([`DEFAULT_MODEL`]).
pub fn default_model() -> &'static RegisteredModel {
    &MODELS[0]
}

/// The shipped model called `name` (exact, case-sensitive).
pub fn find(name: &str) -> Result<&'static RegisteredModel, LearnedError> {
    MODELS
        .iter()
        .find(|m| m.name == name)
        .ok_or_else(|| LearnedError::UnknownModel {
            name: name.chars().take(64).collect(),
            known: known_names(),
        })
}

/// `"a, b, auto"`: what a caller may name.
pub fn known_names() -> String {
    let mut names: Vec<&str> = MODELS.iter().map(|m| m.name).collect();
    names.push(AUTO);
    names.join(", ")
}

/// Which model a learned matcher runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ModelChoice {
    /// [`DEFAULT_MODEL`].
    #[default]
    Default,
    /// One shipped model.
    Named(&'static RegisteredModel),
    /// Every shipped model; the map with the higher pair quality is kept.
    Auto,
}

impl std::str::FromStr for ModelChoice {
    type Err = LearnedError;

    /// A shipped model's name or `auto`.
    fn from_str(name: &str) -> Result<Self, Self::Err> {
        if name == AUTO {
            Ok(ModelChoice::Auto)
        } else {
            find(name).map(ModelChoice::Named)
        }
    }
}

impl LearnedMatcher {
    /// The learned method with the default shipped model.
    pub fn embedded(params: LearnedParams) -> Result<Self, LearnedError> {
        Self::registered(default_model(), params)
    }

    /// The learned method with a shipped model.
    pub fn registered(
        model: &RegisteredModel,
        params: LearnedParams,
    ) -> Result<Self, LearnedError> {
        let origin = model.origin();
        let net = DiffusionNet::from_safetensors_bytes(model.bytes, &origin, &Device::Cpu)?;
        Self::from_nets(vec![net], model.id(), &[origin], params)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_model_loads_with_the_input_its_entry_states() {
        for entry in MODELS {
            let m = LearnedMatcher::registered(entry, LearnedParams::default()).unwrap();
            assert_eq!(m.input(), entry.input, "{}", entry.name);
            assert_eq!(m.model(), entry.id());
            assert!(m.model().starts_with(&format!("{}-", entry.name)));
            assert_eq!(m.model().len(), entry.name.len() + 13);
            assert!(
                entry.card.contains(&format!("`{}`", entry.name)),
                "the card of {} names it",
                entry.name
            );
        }
        assert_eq!(default_model().name, DEFAULT_MODEL);
    }

    #[test]
    fn names_are_unique_and_unknown_names_are_typed_errors() {
        let mut names: Vec<&str> = MODELS.iter().map(|m| m.name).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), MODELS.len());
        assert!(!names.contains(&AUTO));
        match "pdcmatch_cats".parse::<ModelChoice>() {
            Err(LearnedError::UnknownModel { name, known }) => {
                assert_eq!(name, "pdcmatch_cats");
                assert!(
                    known.contains("pdcmatch_smal") && known.contains("auto"),
                    "{known}"
                );
            }
            other => panic!("{other:?}"),
        }
        assert_eq!("auto".parse::<ModelChoice>().unwrap(), ModelChoice::Auto);
        assert_eq!(
            "pdcmatch_smal".parse::<ModelChoice>().unwrap(),
            ModelChoice::Named(&MODELS[1])
        );
    }
}
