//! Test-time adaptation: the reference's per-pair `refine: n` test option (SPEC section 8).
//!
//! Before a pair is matched, the network takes a few Adam steps on the unsupervised ULRSSM
//! losses (bijectivity, orthogonality, coupling) of that pair alone, in eval mode (no
//! dropout); the pair is then matched by the learned path with the adapted weights, which are
//! dropped afterwards, so every pair starts from the shipped weights. The paper's FAUST_a,
//! SCAPE_a and SHREC'19 numbers use 12 such steps.
//!
//! Differences from the reference, both deliberate: a fresh Adam state per pair (the reference
//! carries it across pairs, so a pair's map would depend on the pairs matched before it), and
//! the soft maps on `sample` seeded vertices per shape, as in pdcmatch's training.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use super::{LearnedError, LearnedMatcher, LearnedParams};
use crate::cancel::CancelFlag;
use crate::features::InputKind;
use crate::matcher::{MatchError, MatchResult, Matcher};
use crate::prepare::PreparedShape;
use crate::train::data::{LoadedShape, TrainData};
use crate::train::pair_loss::{DeformMode, TrainShape};
use crate::train::trainer::{TrainConfig, Trainer};

/// Parameters of [`AdaptedMatcher`].
#[derive(Clone, Debug, PartialEq)]
pub struct AdaptParams {
    /// Adam steps per pair (the reference's test configs: 12).
    pub steps: usize,
    /// Learning rate (the reference: 1e-3, no schedule).
    pub lr: f64,
    /// Vertices per shape in the soft maps (0: all, as the reference).
    pub sample: usize,
    /// Seed of the vertex samples.
    pub seed: u64,
    /// Weight of the Dirichlet term ([`crate::train::dirichlet`]; the reference's SMAL_r and
    /// TOPKIDS protocol: 5). 0: off. On, the soft maps use every vertex (`sample` is ignored).
    pub w_dirichlet: f64,
}

impl Default for AdaptParams {
    fn default() -> Self {
        Self {
            steps: 12,
            lr: 1e-3,
            sample: 2000,
            seed: 1234,
            w_dirichlet: 0.0,
        }
    }
}

/// The outcome of [`AdaptedMatcher::adapt_pair`].
#[derive(Debug)]
pub struct Adapted {
    pub net: crate::features::DiffusionNet,
    /// `[steps]`: the pair's total loss before each step.
    pub losses: Vec<f64>,
}

/// The learned method with per-pair test-time adaptation of its weights.
#[derive(Debug)]
pub struct AdaptedMatcher {
    weights: Arc<[u8]>,
    origin: String,
    model: String,
    in_channels: usize,
    input: InputKind,
    pub params: LearnedParams,
    pub adapt: AdaptParams,
}

impl AdaptedMatcher {
    /// From the bytes of a safetensors model, WKS or xyz input (`origin` labels errors; `model`
    /// is the id of the unadapted weights, reported with `+adapt<steps>`).
    pub fn new(
        weights: Arc<[u8]>,
        origin: &str,
        model: &str,
        params: LearnedParams,
        adapt: AdaptParams,
    ) -> Result<Self, LearnedError> {
        // Validate once: the weights load and fit the learned method's parameters.
        let net = crate::features::DiffusionNet::from_safetensors_bytes(
            &weights,
            origin,
            &candle_core::Device::Cpu,
        )?;
        let in_channels = net.config().in_channels;
        let probe = LearnedMatcher::from_net(net, model.into(), Path::new(origin), params.clone())?;
        let input = probe.input();
        Ok(Self {
            weights,
            origin: origin.into(),
            model: format!("{model}+adapt{}", adapt.steps),
            in_channels,
            input,
            params,
            adapt,
        })
    }

    pub fn model(&self) -> &str {
        &self.model
    }

    /// The network after `adapt.steps` steps on the pair, and the total loss before each step.
    /// The reference's data item is `(X, Y) = (target, source)` (see [`super`]): the steps see
    /// the pair in that order.
    pub fn adapt_pair(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
    ) -> Result<Adapted, MatchError> {
        let failed = |e: crate::train::TrainError| MatchError::Numerical {
            stage: "adapt",
            message: e.to_string(),
        };
        let mut cfg = TrainConfig {
            seed: self.adapt.seed,
            in_channels: self.in_channels,
            ..TrainConfig::default()
        };
        cfg.adam.lr = self.adapt.lr;
        cfg.eta_min = self.adapt.lr;
        cfg.loss.deform = DeformMode::Off;
        cfg.loss.w_dirichlet = self.adapt.w_dirichlet;
        // The Dirichlet term is an energy over the whole mesh: every vertex in the soft maps.
        cfg.loss.sample = match self.adapt.w_dirichlet {
            0.0 => self.adapt.sample,
            _ => 0,
        };
        cfg.loss.k = cfg.loss.k.min(source.basis.k()).min(target.basis.k());
        let k_eig = self
            .params
            .k_eig
            .min(source.basis.k())
            .min(target.basis.k());
        let shape = |name: &str, s: &PreparedShape| -> Result<LoadedShape, MatchError> {
            let train = TrainShape::from_prepared_input(
                name,
                s,
                cfg.loss.k,
                k_eig,
                self.input,
                candle_core::DType::F32,
            )
            .map_err(|e| MatchError::InvalidInput(format!("adapt: {e}")))?;
            Ok(LoadedShape {
                set: String::new(),
                train,
                prepared: None,
            })
        };
        let data = TrainData {
            shapes: vec![shape("target", target)?, shape("source", source)?],
            pairs: vec![(0, 1)],
            val_pairs: Vec::new(),
            sets: Vec::new(),
        };
        let mut trainer = Trainer::new(cfg).map_err(failed)?;
        trainer
            .load_weights_bytes(&self.weights, &self.origin)
            .map_err(failed)?;
        trainer.dropout = false;
        let mut losses = Vec::with_capacity(self.adapt.steps);
        for _ in 0..self.adapt.steps {
            if cancel.is_cancelled() {
                return Err(MatchError::Cancelled);
            }
            losses.push(trainer.step(&data, 0, 1).map_err(failed)?.loss.total);
        }
        Ok(Adapted {
            net: trainer.net.clone(),
            losses,
        })
    }
}

impl Matcher for AdaptedMatcher {
    fn name(&self) -> &str {
        "learned"
    }

    fn min_eigenpairs(&self) -> usize {
        self.params.k_eig
    }

    fn match_shapes(
        &self,
        source: &PreparedShape,
        target: &PreparedShape,
        cancel: &CancelFlag,
    ) -> Result<MatchResult, MatchError> {
        let t0 = Instant::now();
        let net = self.adapt_pair(source, target, cancel)?.net;
        let adapt_ms = t0.elapsed().as_secs_f64() * 1e3;
        // Adapted features are per pair: nothing to cache.
        let params = LearnedParams {
            feature_cache_bytes: 0,
            ..self.params.clone()
        };
        let matcher =
            LearnedMatcher::from_net(net, self.model.clone(), Path::new(&self.origin), params)
                .map_err(|e| MatchError::InvalidInput(format!("adapt: {e}")))?;
        let mut result = matcher.match_shapes(source, target, cancel)?;
        result.timings.add("adapt", adapt_ms);
        Ok(result)
    }
}
