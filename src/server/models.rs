//! The models a request can name (`"model"` in its options) and the body of `GET /v1/models`
//! (its handler is in `handlers`).
//!
//! A server running the learned method with its shipped models (no `--weights`) serves every
//! registered model and `auto`; its default is `--model` (the registry's default when not
//! given). A server with `--weights`, or running the weight-free method, serves its one matcher
//! and accepts `"model"` only when it names that matcher's model.

use std::sync::Arc;

use super::error::AppError;
use crate::features::InputKind;
use crate::learned::auto::{AutoMatcher, AutoParams};
use crate::learned::registry::{AUTO, DEFAULT_MODEL, MODELS, ModelChoice, RegisteredModel};
use crate::matcher::Matcher;
use crate::methods::{MatcherOptions, Method, matcher_for};

/// The matchers a server can run, by the name a request gives.
pub struct ServedModels {
    /// Run when a request names no model.
    default: Arc<dyn Matcher>,
    /// The name the default answers to (a registry name, `auto`, or the model id of
    /// `--weights`; `None` for a weight-free method).
    default_name: Option<String>,
    /// Every other name a request may give: the registered models and `auto`.
    named: Vec<(String, Arc<dyn Matcher>)>,
}

impl ServedModels {
    /// One matcher, no per-request choice (`--weights`, the weight-free method, tests); a
    /// request's `"model"` may name its model id.
    pub fn single(matcher: Arc<dyn Matcher>) -> Self {
        Self {
            default_name: matcher.model_id(),
            default: matcher,
            named: Vec::new(),
        }
    }

    /// The learned method with every shipped model and `auto` (built once; each model keeps
    /// its own feature cache and `auto` runs the same instances), `default` run when a request
    /// names none; `options.model` is ignored.
    pub fn shipped(default: ModelChoice, options: &MatcherOptions) -> anyhow::Result<Self> {
        let mut named: Vec<(String, Arc<dyn Matcher>)> = Vec::new();
        for m in MODELS {
            let options = MatcherOptions {
                model: ModelChoice::Named(m),
                ..*options
            };
            named.push((
                m.name.to_string(),
                Arc::from(matcher_for(Method::Learned, &[], &options)?),
            ));
        }
        let members: Vec<Arc<dyn Matcher>> = named.iter().map(|(_, m)| m.clone()).collect();
        named.push((
            AUTO.to_string(),
            Arc::new(AutoMatcher::new(members, AutoParams::default())?),
        ));
        let default_name = match default {
            ModelChoice::Default => DEFAULT_MODEL,
            ModelChoice::Named(m) => m.name,
            ModelChoice::Auto => AUTO,
        };
        let default = named
            .iter()
            .find(|(n, _)| n == default_name)
            .map(|(_, m)| m.clone())
            .ok_or_else(|| anyhow::anyhow!("model {default_name} is not registered"))?;
        Ok(Self {
            default,
            default_name: Some(default_name.to_string()),
            named,
        })
    }

    /// The matcher run when a request names no model.
    pub fn default_matcher(&self) -> &Arc<dyn Matcher> {
        &self.default
    }

    /// The name the default answers to, if any.
    pub fn default_name(&self) -> Option<&str> {
        self.default_name.as_deref()
    }

    /// Whether requests may pick among the shipped models.
    pub fn per_request(&self) -> bool {
        !self.named.is_empty()
    }

    /// The matcher for a request's `"model"` (`None`: the default). An unknown or unserved
    /// name is the caller's error (400 `unknown_model`), found before any work.
    pub fn resolve(&self, model: Option<&str>) -> Result<&Arc<dyn Matcher>, AppError> {
        let Some(name) = model else {
            return Ok(&self.default);
        };
        if self.default_name.as_deref() == Some(name) {
            return Ok(&self.default);
        }
        if let Some((_, m)) = self.named.iter().find(|(n, _)| n == name) {
            return Ok(m);
        }
        let shown: String = name.chars().take(64).collect();
        let served = if self.per_request() {
            let names: Vec<&str> = self.named.iter().map(|(n, _)| n.as_str()).collect();
            format!("this server runs {} (GET /v1/models)", names.join(", "))
        } else {
            match &self.default_name {
                Some(n) => format!("this server runs only {n} (started with --weights)"),
                None => "this server's method has no model; leave `model` out".to_string(),
            }
        };
        Err(AppError::new(
            axum::http::StatusCode::BAD_REQUEST,
            "unknown_model",
            format!("model `{shown}` is not served: {served}"),
        ))
    }
}

/// One entry of `GET /v1/models`.
#[derive(Clone, Debug, serde::Serialize, utoipa::ToSchema)]
pub struct ModelInfo {
    /// The name a request's `"model"` option takes.
    pub name: String,
    /// The id results report as `model` (name and weights hash).
    pub id: String,
    /// `wks` (intrinsic input, any orientation) or `xyz` (oriented positions).
    #[schema(example = "wks")]
    pub input: String,
    /// Shape categories it was trained on.
    pub categories: Vec<String>,
    /// Benchmark sets of its training shapes.
    pub trained_on: Vec<String>,
    pub summary: String,
}

/// `GET /v1/models`.
#[derive(Clone, Debug, serde::Serialize, utoipa::ToSchema)]
pub struct ModelList {
    /// The shipped models (empty when the server runs `--weights` or a weight-free method).
    pub models: Vec<ModelInfo>,
    /// What a request without `"model"` runs.
    pub default: Option<String>,
    /// Whether `"model": "auto"` is served: every model is run and the map with the higher
    /// pair quality kept (`model_candidates` in the response lists what was run).
    pub auto: bool,
}

fn info(m: &RegisteredModel) -> ModelInfo {
    ModelInfo {
        name: m.name.into(),
        id: m.id(),
        input: match m.input {
            InputKind::Wks => "wks".into(),
            InputKind::Xyz => "xyz".into(),
        },
        categories: m.categories.iter().map(|s| s.to_string()).collect(),
        trained_on: m.trained_on.iter().map(|s| s.to_string()).collect(),
        summary: m.summary.into(),
    }
}

/// The registry as `GET /v1/models` lists it on a server with the shipped models
/// (`pdcmatch models --json`).
pub fn model_list() -> ModelList {
    ModelList {
        models: MODELS.iter().map(info).collect(),
        default: Some(DEFAULT_MODEL.into()),
        auto: true,
    }
}
