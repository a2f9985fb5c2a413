//! Checkpoints: the network's parameters, Adam's moments and the loop position in one
//! safetensors file (written to a temporary name and renamed, so a kill mid-write leaves the
//! previous checkpoint intact), and weight-only model files loadable by
//! [`crate::features::DiffusionNet::load_safetensors`].

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{Device, Tensor, Var};

use super::TrainError;
use super::adam::Adam;

const FORMAT: &str = "pdcmatch-train-checkpoint-v1";

/// Where the loop stands. `step` counts optimizer steps taken (the reference's `curr_iter`
/// after the step); the next step is pair `next_index` of `epoch`'s permutation.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LoopState {
    pub step: u64,
    /// 1-based.
    pub epoch: usize,
    pub next_index: usize,
    /// Best validation error so far (x100) and the step it was reached at.
    pub best_val: Option<(f64, u64)>,
}

fn io(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Checkpoint {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Writes `tensors` with `metadata` to `path` atomically.
fn save_atomic(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
    metadata: HashMap<String, String>,
) -> Result<(), TrainError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| io(path, e))?;
    }
    let mut views: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    views.sort_by(|a, b| a.0.cmp(&b.0));
    let data: Vec<(String, Vec<u8>, Vec<usize>)> = views
        .iter()
        .map(|(k, t)| -> Result<_, TrainError> {
            let v: Vec<f32> = t
                .flatten_all()
                .and_then(|f| f.to_vec1::<f32>())
                .map_err(|e| io(path, e))?;
            let bytes = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            Ok((k.clone(), bytes, t.dims().to_vec()))
        })
        .collect::<Result<_, _>>()?;
    let st_views: Vec<(String, safetensors::tensor::TensorView<'_>)> = data
        .iter()
        .map(|(k, bytes, shape)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
                .map(|v| (k.clone(), v))
                .map_err(|e| io(path, e))
        })
        .collect::<Result<_, _>>()?;
    let bytes = safetensors::serialize(st_views, Some(metadata)).map_err(|e| io(path, e))?;
    let tmp = path.with_extension("safetensors.tmp");
    std::fs::write(&tmp, bytes).map_err(|e| io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io(path, e))
}

/// Saves the parameters only (the 40 reference keys), e.g. `best.safetensors`.
pub fn save_model(
    path: &Path,
    vars: &BTreeMap<String, Var>,
    metadata: HashMap<String, String>,
) -> Result<(), TrainError> {
    let tensors = vars
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    save_atomic(path, &tensors, metadata)
}

/// Saves parameters, optimizer moments and the loop state; `config_json` is checked on resume.
pub fn save_checkpoint(
    path: &Path,
    vars: &BTreeMap<String, Var>,
    adam: &Adam,
    state: &LoopState,
    config_json: &str,
) -> Result<(), TrainError> {
    let mut tensors: HashMap<String, Tensor> = vars
        .iter()
        .map(|(k, v)| (format!("param.{k}"), v.as_tensor().clone()))
        .collect();
    tensors.extend(adam.state_tensors(vars).map_err(|e| io(path, e))?);
    let meta = HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        (
            "state".to_string(),
            serde_json::to_string(state).map_err(|e| io(path, e))?,
        ),
        ("adam_step".to_string(), adam.step.to_string()),
        ("config".to_string(), config_json.to_string()),
    ]);
    save_atomic(path, &tensors, meta)
}

/// A checkpoint read back.
pub struct Loaded {
    pub state: LoopState,
    pub config_json: String,
}

/// Restores `vars` and `adam` from `path`. Every parameter must be present with its shape.
pub fn load_checkpoint(
    path: &Path,
    vars: &BTreeMap<String, Var>,
    adam: &mut Adam,
) -> Result<Loaded, TrainError> {
    let bytes = std::fs::read(path).map_err(|e| io(path, e))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| io(path, e))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some(FORMAT) {
        return Err(io(path, "not a pdcmatch training checkpoint"));
    }
    let field = |k: &str| {
        meta.get(k)
            .cloned()
            .ok_or_else(|| io(path, format!("metadata lacks {k}")))
    };
    let state: LoopState =
        serde_json::from_str(&field("state")?).map_err(|e| io(path, format!("state: {e}")))?;
    let adam_step: u64 = field("adam_step")?
        .parse()
        .map_err(|e| io(path, format!("adam_step: {e}")))?;
    let tensors =
        candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|e| io(path, e))?;
    for (name, var) in vars {
        let t = tensors
            .get(&format!("param.{name}"))
            .ok_or_else(|| io(path, format!("missing parameter {name}")))?;
        if t.dims() != var.as_tensor().dims() {
            return Err(io(
                path,
                format!(
                    "{name}: shape {:?}, model has {:?}",
                    t.dims(),
                    var.as_tensor().dims()
                ),
            ));
        }
        var.set(t).map_err(|e| io(path, e))?;
    }
    adam.restore(adam_step, &tensors, vars)
        .map_err(|e| io(path, e))?;
    Ok(Loaded {
        state,
        config_json: field("config")?,
    })
}
