//! A test matcher with a fixed map: the identity (a perfect self-match, confidence 0.95) or
//! everything onto vertex 0 (confidence 0.2), its functional map induced by the map, the
//! source's own positions as `deformed_source`, and a count of its runs.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::cancel::CancelFlag;
use crate::matcher::{MatchError, MatchResult, Matcher};
use crate::prepare::PreparedShape;

pub(crate) struct FixedMap {
    /// Reported as `<model>-000000000000`.
    model: &'static str,
    identity: bool,
    pub runs: AtomicUsize,
}

impl FixedMap {
    pub fn new(model: &'static str, identity: bool) -> Arc<Self> {
        Arc::new(Self {
            model,
            identity,
            runs: AtomicUsize::new(0),
        })
    }
}

impl Matcher for FixedMap {
    fn name(&self) -> &str {
        "learned"
    }

    fn match_shapes(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        _cancel: &CancelFlag,
    ) -> Result<MatchResult, MatchError> {
        self.runs.fetch_add(1, Ordering::SeqCst);
        let n = source.n_vertices();
        let (map, conf): (Vec<u32>, Vec<f64>) = match self.identity {
            true => ((0..n as u32).collect(), vec![0.95; n]),
            false => (vec![0; n], vec![0.2; n]),
        };
        let fmap = crate::fmap::fmap_from_pointmap(
            &map,
            target.basis.evecs.as_ref(),
            source.basis.evecs_t_mass.as_ref(),
            faer::Par::Seq,
        )
        .map_err(MatchError::from_fmap("fixed"))?;
        let mut timings = crate::timing::Timings::new();
        timings.add("fixed", 1.0);
        Ok(MatchResult {
            target_from_source: map,
            confidence: conf,
            fmap_source_from_target: fmap,
            deformed_source: Some(source.mesh.positions.clone()),
            timings,
            quality: None,
            components: None,
            method: "learned".into(),
            model: Some(format!("{}-000000000000", self.model)),
            model_candidates: Vec::new(),
            feature_evidence: None,
        })
    }
}
