//! Weight files: safetensors with the upstream PyTorch names (as written by
//! `tools/export_checkpoint.py`, `tools/export_backbones.py` or [`save_var_store`]) and
//! metadata `model` (`os-agdo` / `ooal`), `affordances` (a JSON list in channel order; the
//! AGDDO15 list when absent) and the head / group counts. Loading checks every variable of the
//! model against the file and lists all missing and mis-shaped tensors at once; stored tensors
//! the model does not use (the decoder's `self_attn` / `norm1`, `mask_token`) are accepted.

use super::ModelError;
use super::config::ModelKind;
use agdo_core::weights::{WeightIndex, index_safetensors};
use safetensors::{Dtype, View};
use sha2::{Digest, Sha256};
use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use tch::{Kind, Tensor, nn};

/// Format tag written into the metadata.
pub const FORMAT: &str = "agdo-grounding-1";

/// A safetensors weight file read into memory.
pub struct WeightFile {
    pub path: PathBuf,
    bytes: Vec<u8>,
    index: WeightIndex,
}

impl std::fmt::Debug for WeightFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WeightFile").field("path", &self.path).field("tensors", &self.index.tensors.len()).finish()
    }
}

impl WeightFile {
    /// Read and index a safetensors file (header checks in `agdo_core::weights`).
    pub fn open(path: &Path) -> Result<Self, ModelError> {
        let read_err = |reason: String| ModelError::Read { path: path.to_owned(), reason };
        let bytes = std::fs::read(path).map_err(|e| read_err(e.to_string()))?;
        let index = index_safetensors(&bytes).map_err(read_err)?;
        Ok(Self { path: path.to_owned(), bytes, index })
    }

    /// Stored tensor names and shapes.
    pub fn shapes(&self) -> BTreeMap<String, Vec<i64>> {
        self.index.tensors.iter().map(|(k, v)| (k.clone(), v.shape.clone())).collect()
    }

    /// The string metadata of the header.
    pub fn metadata(&self) -> &HashMap<String, String> {
        &self.index.metadata
    }

    /// SHA-256 of the whole file, hex.
    pub fn sha256(&self) -> String {
        Sha256::digest(&self.bytes).iter().map(|b| format!("{b:02x}")).collect()
    }

    /// One stored tensor on the CPU in its stored kind.
    pub fn tensor(&self, name: &str) -> Result<Tensor, ModelError> {
        let t = self
            .index
            .tensors
            .get(name)
            .ok_or_else(|| ModelError::WeightsMismatch { missing: vec![name.to_owned()], misshaped: vec![] })?;
        let kind = match t.dtype {
            Dtype::F32 => Kind::Float,
            Dtype::F16 => Kind::Half,
            Dtype::BF16 => Kind::BFloat16,
            Dtype::F64 => Kind::Double,
            Dtype::I64 => Kind::Int64,
            Dtype::U8 => Kind::Uint8,
            other => {
                return Err(ModelError::Read {
                    path: self.path.clone(),
                    reason: format!("tensor {name} has unsupported dtype {other:?}"),
                });
            }
        };
        let data = self
            .index
            .tensor_bytes(&self.bytes, name)
            .map_err(|reason| ModelError::Read { path: self.path.clone(), reason })?;
        Ok(Tensor::f_from_data_size(data, &t.shape, kind)?)
    }

    /// The model kind: metadata `model`, else OS-AGDO when DefoSEM tensors are stored.
    pub fn kind(&self) -> Result<ModelKind, ModelError> {
        let detected =
            if self.index.tensors.keys().any(|k| k.starts_with("sem.") || k.starts_with("prompt_learner.meta_net.")) {
                ModelKind::OsAgdo
            } else {
                ModelKind::Ooal
            };
        match self.index.metadata.get("model") {
            None => Ok(detected),
            Some(name) => match ModelKind::from_name(name) {
                Some(kind) if kind == detected => Ok(kind),
                Some(kind) => Err(ModelError::Read {
                    path: self.path.clone(),
                    reason: format!(
                        "metadata says `{}` but the tensors are those of `{}`",
                        kind.name(),
                        detected.name()
                    ),
                }),
                None => Err(ModelError::Read {
                    path: self.path.clone(),
                    reason: format!("unknown model `{name}` in the metadata"),
                }),
            },
        }
    }

    /// Affordance names in channel order: metadata `affordances` (JSON list) or AGDDO15.
    pub fn affordances(&self) -> Result<Vec<String>, ModelError> {
        match self.index.affordances() {
            Ok(None) => Ok(agdo_core::vocab::AGDDO15_AFFORDANCES.iter().map(|s| (*s).to_owned()).collect()),
            Ok(Some(names)) => Ok(names),
            Err(reason) => Err(ModelError::Read { path: self.path.clone(), reason }),
        }
    }
}

/// Copy the file's tensors into every variable of `vs`, after checking names and shapes.
pub fn copy_into(vs: &nn::VarStore, file: &WeightFile) -> Result<(), ModelError> {
    let vars: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
    let mut missing = Vec::new();
    let mut misshaped = Vec::new();
    for (name, var) in &vars {
        match file.index.tensors.get(name) {
            None => missing.push(name.clone()),
            Some(t) if t.shape != var.size() => {
                misshaped.push(format!("{name}: stored {:?}, expected {:?}", t.shape, var.size()));
            }
            Some(_) => {}
        }
    }
    if !missing.is_empty() || !misshaped.is_empty() {
        return Err(ModelError::WeightsMismatch { missing, misshaped });
    }
    let _guard = tch::no_grad_guard();
    for (name, var) in &vars {
        let stored = file.tensor(name)?.f_to_kind(var.kind())?.f_to(var.device())?;
        var.shallow_clone().f_copy_(&stored)?;
    }
    let unused: Vec<&String> = file.index.tensors.keys().filter(|k| !vars.contains_key(*k)).collect();
    if !unused.is_empty() {
        tracing::debug!(count = unused.len(), names = ?unused, "stored tensors the model does not use");
    }
    Ok(())
}

/// Tensor bytes for the safetensors writer.
struct OwnedView {
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl View for &OwnedView {
    fn dtype(&self) -> Dtype {
        Dtype::F32
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

/// Write every variable of `vs` as f32 under its name, with `metadata`.
pub fn save_var_store(vs: &nn::VarStore, path: &Path, metadata: HashMap<String, String>) -> Result<(), ModelError> {
    let mut views = Vec::new();
    for (name, var) in vs.variables() {
        let t = var.f_detach()?.f_to_kind(Kind::Float)?.f_to(tch::Device::Cpu)?.f_contiguous()?;
        let n = t.numel();
        let mut values = vec![0f32; n];
        t.f_copy_data(&mut values, n)?;
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let shape = t.size().iter().map(|&d| d as usize).collect();
        views.push((name, OwnedView { shape, data }));
    }
    safetensors::serialize_to_file(views.iter().map(|(n, v)| (n.as_str(), v)), Some(metadata), path)
        .map_err(|e| ModelError::Read { path: path.to_owned(), reason: format!("writing safetensors: {e}") })
}
