//! Weight files: safetensors with the upstream PyTorch names (as written by
//! `tools/export_checkpoint.py`, `tools/export_backbones.py` or [`save_var_store`]) and
//! metadata `model` (`os-agdo` / `ooal`), `affordances` (a JSON list in channel order; the
//! AGDDO15 list when absent) and the head / group counts. Loading checks every variable of the
//! model against the file and lists all missing and mis-shaped tensors at once; stored tensors
//! the model does not use (the decoder's `self_attn` / `norm1`, `mask_token`) are accepted.

use super::ModelError;
use super::config::ModelKind;
use safetensors::{Dtype, SafeTensors, View};
use sha2::{Digest, Sha256};
use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use tch::{Kind, Tensor, nn};

/// Format tag written into the metadata.
pub const FORMAT: &str = "agdo-grounding-1";

#[derive(Debug, Clone)]
struct StoredTensor {
    dtype: Dtype,
    shape: Vec<i64>,
    start: usize,
    end: usize,
}

/// A safetensors weight file read into memory.
pub struct WeightFile {
    pub path: PathBuf,
    bytes: Vec<u8>,
    data_start: usize,
    tensors: BTreeMap<String, StoredTensor>,
    metadata: HashMap<String, String>,
}

impl std::fmt::Debug for WeightFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WeightFile").field("path", &self.path).field("tensors", &self.tensors.len()).finish()
    }
}

impl WeightFile {
    /// Read and index a safetensors file.
    pub fn open(path: &Path) -> Result<Self, ModelError> {
        let read_err = |reason: String| ModelError::Read { path: path.to_owned(), reason };
        let bytes = std::fs::read(path).map_err(|e| read_err(e.to_string()))?;
        let (header_len, meta) =
            SafeTensors::read_metadata(&bytes).map_err(|e| read_err(format!("not a safetensors file: {e}")))?;
        let mut tensors = BTreeMap::new();
        for (name, info) in meta.tensors() {
            let shape = info.shape.iter().map(|&d| d as i64).collect();
            let (start, end) = info.data_offsets;
            tensors.insert(name, StoredTensor { dtype: info.dtype, shape, start, end });
        }
        let metadata = meta.metadata().clone().unwrap_or_default();
        Ok(Self { path: path.to_owned(), data_start: 8 + header_len, bytes, tensors, metadata })
    }

    /// Stored tensor names and shapes.
    pub fn shapes(&self) -> BTreeMap<String, Vec<i64>> {
        self.tensors.iter().map(|(k, v)| (k.clone(), v.shape.clone())).collect()
    }

    /// The string metadata of the header.
    pub fn metadata(&self) -> &HashMap<String, String> {
        &self.metadata
    }

    /// SHA-256 of the whole file, hex.
    pub fn sha256(&self) -> String {
        Sha256::digest(&self.bytes).iter().map(|b| format!("{b:02x}")).collect()
    }

    /// One stored tensor on the CPU in its stored kind.
    pub fn tensor(&self, name: &str) -> Result<Tensor, ModelError> {
        let t = self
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
        let data = self.bytes.get(self.data_start + t.start..self.data_start + t.end).ok_or_else(|| {
            ModelError::Read { path: self.path.clone(), reason: format!("tensor {name} lies outside the file") }
        })?;
        Ok(Tensor::f_from_data_size(data, &t.shape, kind)?)
    }

    /// The model kind: metadata `model`, else OS-AGDO when DefoSEM tensors are stored.
    pub fn kind(&self) -> Result<ModelKind, ModelError> {
        let detected =
            if self.tensors.keys().any(|k| k.starts_with("sem.") || k.starts_with("prompt_learner.meta_net.")) {
                ModelKind::OsAgdo
            } else {
                ModelKind::Ooal
            };
        match self.metadata.get("model") {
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
        match self.metadata.get("affordances") {
            None => Ok(agdo_core::vocab::AGDDO15_AFFORDANCES.iter().map(|s| (*s).to_owned()).collect()),
            Some(text) => serde_json::from_str::<Vec<String>>(text).map_err(|e| ModelError::Read {
                path: self.path.clone(),
                reason: format!("metadata `affordances` is not a JSON list of names: {e}"),
            }),
        }
    }
}

/// Copy the file's tensors into every variable of `vs`, after checking names and shapes.
pub fn copy_into(vs: &nn::VarStore, file: &WeightFile) -> Result<(), ModelError> {
    let vars: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
    let mut missing = Vec::new();
    let mut misshaped = Vec::new();
    for (name, var) in &vars {
        match file.tensors.get(name) {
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
    let unused: Vec<&String> = file.tensors.keys().filter(|k| !vars.contains_key(*k)).collect();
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
