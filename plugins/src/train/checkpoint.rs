//! Training checkpoints: the model's own safetensors weight file (every tensor under its
//! upstream name, the metadata `agdo ground` reads) with the training state added, so that one
//! file both grounds and resumes. Added are the metadata keys `train.iter`, `train.total`,
//! `train.recipe`, `train.seed`, `train.best_kld`, `train.best_iter` and the optimizer's
//! momentum buffers as tensors `train_state.momentum.<variable name>`, which the model loader
//! ignores as stored-but-unused tensors. Files are written next to their target and renamed
//! into place, so a crash never leaves half a checkpoint.

use super::{Recipe, TrainError};
use crate::models::GroundingModel;
use crate::models::weights::WeightFile;
use agdo_core::Precision;
use safetensors::{Dtype, SafeTensors, View};
use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use tch::{Device, Kind, Tensor};

/// Name prefix of the stored momentum buffers.
pub const MOMENTUM_PREFIX: &str = "train_state.momentum.";

/// Where a run stands.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainState {
    /// Iterations done.
    pub iter: u64,
    /// Iterations of the whole run (the cosine schedule's length).
    pub total: u64,
    pub recipe: Recipe,
    pub seed: u64,
    /// Best held-out KLD so far and its iteration.
    pub best: Option<(f64, u64)>,
}

impl TrainState {
    fn metadata(&self) -> Vec<(String, String)> {
        let mut m = vec![
            ("train.iter".to_owned(), self.iter.to_string()),
            ("train.total".to_owned(), self.total.to_string()),
            ("train.recipe".to_owned(), self.recipe.name().to_owned()),
            ("train.seed".to_owned(), self.seed.to_string()),
        ];
        if let Some((kld, iter)) = self.best {
            m.push(("train.best_kld".to_owned(), format!("{kld:.17e}")));
            m.push(("train.best_iter".to_owned(), iter.to_string()));
        }
        m
    }

    fn from_metadata(path: &Path, meta: &HashMap<String, String>) -> Result<Self, TrainError> {
        let bad = |reason: String| TrainError::Checkpoint { path: path.to_owned(), reason };
        let get = |key: &str| -> Result<&String, TrainError> {
            meta.get(key).ok_or_else(|| bad(format!("metadata `{key}` is missing: not a training checkpoint")))
        };
        let num = |key: &str| -> Result<u64, TrainError> {
            let v = get(key)?;
            v.parse().map_err(|_| bad(format!("metadata `{key}` = `{v}` is not a count")))
        };
        let recipe_name = get("train.recipe")?;
        let recipe = recipe_name.parse().map_err(bad)?;
        let best = match (meta.get("train.best_kld"), meta.get("train.best_iter")) {
            (Some(k), Some(_)) => Some((
                k.parse::<f64>().map_err(|_| bad(format!("metadata `train.best_kld` = `{k}` is not a number")))?,
                num("train.best_iter")?,
            )),
            _ => None,
        };
        let state =
            Self { iter: num("train.iter")?, total: num("train.total")?, recipe, seed: num("train.seed")?, best };
        if state.iter > state.total {
            return Err(bad(format!("iteration {} is past the run's {} iterations", state.iter, state.total)));
        }
        Ok(state)
    }
}

/// A tensor to write: either one of the model file's, or an owned f32 buffer.
enum Entry<'a> {
    Stored(safetensors::tensor::TensorView<'a>),
    Owned { shape: Vec<usize>, data: Vec<u8> },
}

impl View for &Entry<'_> {
    fn dtype(&self) -> Dtype {
        match self {
            Entry::Stored(t) => t.dtype(),
            Entry::Owned { .. } => Dtype::F32,
        }
    }
    fn shape(&self) -> &[usize] {
        match self {
            Entry::Stored(t) => t.shape(),
            Entry::Owned { shape, .. } => shape,
        }
    }
    fn data(&self) -> Cow<'_, [u8]> {
        match self {
            Entry::Stored(t) => Cow::Borrowed(t.data()),
            Entry::Owned { data, .. } => Cow::Borrowed(data),
        }
    }
    fn data_len(&self) -> usize {
        match self {
            Entry::Stored(t) => t.data().len(),
            Entry::Owned { data, .. } => data.len(),
        }
    }
}

fn f32_entry(t: &Tensor) -> Result<Entry<'static>, TrainError> {
    let t = t.f_detach()?.f_to_kind(Kind::Float)?.f_to(Device::Cpu)?.f_contiguous()?;
    let n = t.numel();
    let mut values = vec![0f32; n];
    t.f_copy_data(&mut values, n)?;
    let shape = t.size().iter().map(|&d| d as usize).collect();
    Ok(Entry::Owned { shape, data: values.iter().flat_map(|v| v.to_le_bytes()).collect() })
}

fn sibling(path: &Path, suffix: &str) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.{suffix}"))
}

/// Write `model` with the training state and momentum buffers to `path`.
#[tracing::instrument(skip_all, fields(path = %path.display(), iter = state.iter))]
pub fn save(
    model: &GroundingModel,
    state: &TrainState,
    momentum: &BTreeMap<String, Tensor>,
    path: &Path,
) -> Result<(), TrainError> {
    let io = |p: &Path, e: std::io::Error| TrainError::Io { path: p.to_owned(), reason: e.to_string() };
    let weights_tmp = sibling(path, "weights");
    model.save(&weights_tmp)?;
    let bytes = std::fs::read(&weights_tmp).map_err(|e| io(&weights_tmp, e))?;
    let _ = std::fs::remove_file(&weights_tmp);
    let bad = |reason: String| TrainError::Checkpoint { path: path.to_owned(), reason };
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
    let file = SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
    let mut meta: HashMap<String, String> = header.metadata().clone().unwrap_or_default();
    meta.extend(state.metadata());
    let mut entries: Vec<(String, Entry<'_>)> =
        file.tensors().into_iter().map(|(name, view)| (name, Entry::Stored(view))).collect();
    for (name, buf) in momentum {
        entries.push((format!("{MOMENTUM_PREFIX}{name}"), f32_entry(buf)?));
    }
    let partial = sibling(path, "partial");
    safetensors::serialize_to_file(entries.iter().map(|(n, e)| (n.as_str(), e)), Some(meta), &partial)
        .map_err(|e| bad(format!("writing safetensors: {e}")))?;
    std::fs::rename(&partial, path).map_err(|e| io(path, e))?;
    tracing::debug!(momentum = momentum.len(), "checkpoint written");
    Ok(())
}

/// A checkpoint read back: the model (fp32 on `device`), the state and the momentum buffers.
pub struct Loaded {
    pub model: GroundingModel,
    pub state: TrainState,
    pub momentum: BTreeMap<String, Tensor>,
}

/// Read a checkpoint written by [`save`].
#[tracing::instrument(skip_all, fields(path = %path.display()))]
pub fn load(path: &Path, device: Device) -> Result<Loaded, TrainError> {
    let file = WeightFile::open(path)?;
    let state = TrainState::from_metadata(path, file.metadata())?;
    let model = GroundingModel::load(path, device, Precision::Fp32)?;
    let vars = model.var_store().variables();
    let mut momentum = BTreeMap::new();
    for name in file.shapes().keys() {
        let Some(var_name) = name.strip_prefix(MOMENTUM_PREFIX) else { continue };
        let var = vars.get(var_name).ok_or_else(|| TrainError::Checkpoint {
            path: path.to_owned(),
            reason: format!("momentum buffer `{name}` belongs to no variable of the model"),
        })?;
        let t = file.tensor(name)?;
        if t.size() != var.size() {
            return Err(TrainError::Checkpoint {
                path: path.to_owned(),
                reason: format!("momentum buffer `{name}` is {:?}, its variable {:?}", t.size(), var.size()),
            });
        }
        momentum.insert(var_name.to_owned(), t.f_to_kind(Kind::Float)?.f_to(device)?);
    }
    Ok(Loaded { model, state, momentum })
}

/// The training state of a weight file, if it is a checkpoint.
pub fn read_state(path: &Path) -> Result<Option<TrainState>, TrainError> {
    let file = WeightFile::open(path)?;
    if !file.metadata().contains_key("train.iter") {
        return Ok(None);
    }
    TrainState::from_metadata(path, file.metadata()).map(Some)
}
