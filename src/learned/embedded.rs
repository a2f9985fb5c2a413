//! The model pdcmatch ships and embeds: DiffusionNet (WKS input) trained by `pdcmatch train`
//! on FAUST_r + SCAPE train shapes. Its card, with data, schedule and numbers, is
//! `assets/models/pdcmatch_faust_scape.md`.

use std::path::Path;

use candle_core::Device;

use super::{LearnedError, LearnedMatcher, LearnedParams};
use crate::features::DiffusionNet;

/// The safetensors bytes of the embedded model (reference state-dict key names).
pub const MODEL_BYTES: &[u8] =
    include_bytes!("../../assets/models/pdcmatch_faust_scape.safetensors");

/// File stem of the embedded model, the first half of its model id.
pub const MODEL_NAME: &str = "pdcmatch_faust_scape";

/// Label of the embedded model in errors and logs.
pub(crate) const ORIGIN: &str = "<embedded pdcmatch_faust_scape>";

/// `"<name>-<first 12 hex digits of blake3(bytes)>"`, the id [`LearnedMatcher`] reports.
pub fn model_id(stem: &str, bytes: &[u8]) -> String {
    let hash = blake3::hash(bytes).to_hex();
    format!("{stem}-{}", &hash.as_str()[..12])
}

impl LearnedMatcher {
    /// The learned method with the embedded model.
    pub fn embedded(params: LearnedParams) -> Result<Self, LearnedError> {
        let net = DiffusionNet::from_safetensors_bytes(MODEL_BYTES, ORIGIN, &Device::Cpu)?;
        Self::from_net(
            net,
            model_id(MODEL_NAME, MODEL_BYTES),
            Path::new(ORIGIN),
            params,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_model_loads_with_wks_input() {
        let m = LearnedMatcher::embedded(LearnedParams::default()).unwrap();
        assert_eq!(m.input(), crate::features::InputKind::Wks);
        assert!(
            m.model().starts_with("pdcmatch_faust_scape-"),
            "{}",
            m.model()
        );
        assert_eq!(m.model().len(), MODEL_NAME.len() + 13);
    }
}
