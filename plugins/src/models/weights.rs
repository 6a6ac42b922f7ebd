//! Weight files: safetensors with the upstream PyTorch names (as written by
//! `tools/export_checkpoint.py`, `tools/export_backbones.py` or [`save_var_store`]) and
//! metadata `model` (`os-agdo` / `ooal`), `affordances` (a JSON list in channel order; the
//! AGDDO15 list when absent) and the head / group counts.
//!
//! Opening a file reads its header only. A model takes its variables from a [`WeightSource`]
//! as it builds them, so no variable is ever initialised and then overwritten: in fp32 on the
//! CPU the file is memory-mapped by libtorch (private, read-only pages) and every variable is a
//! view into the mapping, so the page cache holds the only copy of the weights; in another
//! precision or on another device each tensor is read on its own and converted once. Every
//! variable of the model is checked against the file and all missing and mis-shaped tensors
//! are listed at once; stored tensors the model does not use (the decoder's `self_attn` /
//! `norm1`, `mask_token`, training state) are accepted. The SHA-256 of the file is computed on
//! first use, not at load.

use super::ModelError;
use super::config::ModelKind;
use agdo_core::weights::{StoredTensor, WeightIndex, index_header};
use safetensors::{Dtype, View};
use sha2::{Digest, Sha256};
use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};
use tch::{Device, Kind, TchError, Tensor, nn};

/// Format tag written into the metadata.
pub const FORMAT: &str = "agdo-grounding-1";

/// The libtorch kind of a stored dtype.
fn kind_of(dtype: Dtype) -> Option<Kind> {
    match dtype {
        Dtype::F32 => Some(Kind::Float),
        Dtype::F16 => Some(Kind::Half),
        Dtype::BF16 => Some(Kind::BFloat16),
        Dtype::F64 => Some(Kind::Double),
        Dtype::I64 => Some(Kind::Int64),
        Dtype::U8 => Some(Kind::Uint8),
        _ => None,
    }
}

/// An indexed safetensors weight file (its header; tensors are read or mapped on demand).
pub struct WeightFile {
    pub path: PathBuf,
    len: u64,
    index: WeightIndex,
}

impl std::fmt::Debug for WeightFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WeightFile").field("path", &self.path).field("tensors", &self.index.tensors.len()).finish()
    }
}

impl WeightFile {
    /// Read and check the header of a safetensors file (checks in `agdo_core::weights`); the
    /// tensors stay in the file until a model takes them.
    pub fn open(path: &Path) -> Result<Self, ModelError> {
        let read_err = |reason: String| ModelError::Read { path: path.to_owned(), reason };
        let mut file = std::fs::File::open(path).map_err(|e| read_err(e.to_string()))?;
        let len = file.metadata().map_err(|e| read_err(e.to_string()))?.len();
        let mut head = vec![0u8; 8];
        file.read_exact(&mut head).map_err(|_| read_err("not a safetensors file: shorter than its header".into()))?;
        let header_len = agdo_core::weights::announced_header_len(&head, len).map_err(read_err)?;
        head.resize(8 + header_len, 0);
        file.read_exact(&mut head[8..]).map_err(|e| read_err(e.to_string()))?;
        let index = index_header(&head, len).map_err(read_err)?;
        Ok(Self { path: path.to_owned(), len, index })
    }

    /// Stored tensor names and shapes.
    pub fn shapes(&self) -> BTreeMap<String, Vec<i64>> {
        self.index.tensors.iter().map(|(k, v)| (k.clone(), v.shape.clone())).collect()
    }

    /// The string metadata of the header.
    pub fn metadata(&self) -> &HashMap<String, String> {
        &self.index.metadata
    }

    /// Size of the file in bytes.
    pub fn len(&self) -> u64 {
        self.len
    }

    /// Whether the file holds no tensor data.
    pub fn is_empty(&self) -> bool {
        self.len == self.index.data_start as u64
    }

    /// SHA-256 of the whole file, hex (reads the file).
    pub fn sha256(&self) -> Result<String, ModelError> {
        sha256_file(&self.path)
    }

    fn stored(&self, name: &str) -> Result<(&StoredTensor, Kind), ModelError> {
        let t = self
            .index
            .tensors
            .get(name)
            .ok_or_else(|| ModelError::WeightsMismatch { missing: vec![name.to_owned()], misshaped: vec![] })?;
        let kind = kind_of(t.dtype).ok_or_else(|| ModelError::Read {
            path: self.path.clone(),
            reason: format!("tensor {name} has unsupported dtype {:?}", t.dtype),
        })?;
        Ok((t, kind))
    }

    /// Read the bytes of one stored tensor into `buf` (resized to fit).
    fn read_into(
        &self,
        file: &std::fs::File,
        name: &str,
        t: &StoredTensor,
        buf: &mut Vec<u8>,
    ) -> Result<(), ModelError> {
        buf.resize(t.end - t.start, 0);
        file.read_exact_at(buf, (self.index.data_start + t.start) as u64)
            .map_err(|e| ModelError::Read { path: self.path.clone(), reason: format!("reading tensor {name}: {e}") })
    }

    /// One stored tensor on the CPU in its stored kind (read from the file).
    pub fn tensor(&self, name: &str) -> Result<Tensor, ModelError> {
        let (t, kind) = self.stored(name)?;
        let file = std::fs::File::open(&self.path)
            .map_err(|e| ModelError::Read { path: self.path.clone(), reason: e.to_string() })?;
        let mut data = Vec::new();
        self.read_into(&file, name, t, &mut data)?;
        Ok(Tensor::f_from_data_size(&data, &t.shape, kind)?)
    }

    /// The model kind: metadata `model`, else OS-AGDO when DefoSEM or Meta-Net tensors are
    /// stored (or parts are said to be left out: an ablation may have neither).
    pub fn kind(&self) -> Result<ModelKind, ModelError> {
        let ablation = self.index.metadata.get(super::Ablation::METADATA_KEY).is_some_and(|w| !w.trim().is_empty());
        let detected = if ablation
            || self.index.tensors.keys().any(|k| k.starts_with("sem.") || k.starts_with("prompt_learner.meta_net."))
        {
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

/// SHA-256 of a file, hex, read in 1 MiB pieces.
pub fn sha256_file(path: &Path) -> Result<String, ModelError> {
    let err = |e: std::io::Error| ModelError::Read { path: path.to_owned(), reason: e.to_string() };
    let mut file = std::fs::File::open(path).map_err(err)?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut buf).map_err(err)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// The SHA-256 of a weight file, computed on first use (hashing 0.5 GB takes a while).
#[derive(Debug)]
pub struct WeightsHash {
    path: PathBuf,
    value: OnceLock<Option<String>>,
}

impl WeightsHash {
    pub fn new(path: &Path) -> Self {
        Self { path: path.to_owned(), value: OnceLock::new() }
    }

    /// The hash, or `None` when the file can no longer be read.
    pub fn get(&self) -> Option<&str> {
        self.value
            .get_or_init(|| match sha256_file(&self.path) {
                Ok(h) => Some(h),
                Err(e) => {
                    tracing::warn!(error = %e, "weights hash");
                    None
                }
            })
            .as_deref()
    }
}

/// What a model asked of a source that the file could not give.
#[derive(Debug, Default)]
struct Problems {
    missing: Vec<String>,
    misshaped: Vec<String>,
    unreadable: Vec<String>,
}

/// How a source gets at the tensor bytes.
enum Access {
    /// The whole file as one u8 tensor, memory-mapped by libtorch (private mapping).
    Mapped(Tensor),
    /// Positional reads, one tensor at a time, into one reused buffer.
    Read(std::fs::File, Mutex<Vec<u8>>),
}

/// The variables of a model being built, taken from a weight file: floating tensors in
/// `kind` on `device`. See the module documentation.
pub struct WeightSource<'f> {
    file: &'f WeightFile,
    kind: Kind,
    device: Device,
    access: Access,
    problems: Mutex<Problems>,
}

impl<'f> WeightSource<'f> {
    /// A source giving floating tensors in `kind` on `device`: mapped for fp32 on the CPU,
    /// read and converted tensor by tensor otherwise.
    pub fn new(file: &'f WeightFile, kind: Kind, device: Device) -> Result<Self, ModelError> {
        let read_err = |reason: String| ModelError::Read { path: file.path.clone(), reason };
        let mapped = match (kind, device, file.path.to_str()) {
            (Kind::Float, Device::Cpu, Some(path)) if file.len > 0 => {
                Some(Tensor::f_from_file(path, false, Some(file.len as i64), (Kind::Uint8, Device::Cpu))?)
            }
            _ => None,
        };
        let access = match mapped {
            Some(t) => Access::Mapped(t),
            None => {
                let f = std::fs::File::open(&file.path).map_err(|e| read_err(e.to_string()))?;
                Access::Read(f, Mutex::new(Vec::new()))
            }
        };
        Ok(Self { file, kind, device, access, problems: Mutex::new(Problems::default()) })
    }

    /// Whether the variables are views into the memory-mapped file.
    pub fn is_mapped(&self) -> bool {
        matches!(self.access, Access::Mapped(_))
    }

    fn note(&self, f: impl FnOnce(&mut Problems)) {
        if let Ok(mut p) = self.problems.lock() {
            f(&mut p);
        }
    }

    /// The stored tensor `name` with shape `dims`, floating kinds converted to the source's
    /// kind. A missing, mis-shaped or unreadable tensor is noted (see [`Self::finish`]) and an
    /// uninitialised placeholder of the asked shape is returned, so that building goes on and
    /// every problem is listed at once.
    pub fn take(&self, name: &str, dims: &[i64]) -> Result<Tensor, TchError> {
        let placeholder = || Tensor::f_empty(dims, (self.kind, self.device));
        let Some(t) = self.file.index.tensors.get(name) else {
            self.note(|p| p.missing.push(name.to_owned()));
            return placeholder();
        };
        if t.shape != dims {
            self.note(|p| p.misshaped.push(format!("{name}: stored {:?}, expected {dims:?}", t.shape)));
            return placeholder();
        }
        let Some(stored) = kind_of(t.dtype) else {
            self.note(|p| p.unreadable.push(format!("{name}: unsupported dtype {:?}", t.dtype)));
            return placeholder();
        };
        let floating = matches!(stored, Kind::Float | Kind::Half | Kind::BFloat16 | Kind::Double);
        let want = if floating { self.kind } else { stored };
        let numel: i64 = dims.iter().product();
        if numel == 0 {
            return Tensor::f_zeros(dims, (want, self.device));
        }
        let tensor = match &self.access {
            Access::Mapped(whole) => {
                let offset = (self.file.index.data_start + t.start) as u64;
                let bytes = whole.f_narrow(0, offset as i64, (t.end - t.start) as i64)?;
                // A view needs the offset aligned to the element size; else copy to a fresh buffer.
                let bytes = if offset.is_multiple_of(stored.elt_size_in_bytes() as u64) {
                    bytes
                } else {
                    bytes.f_detach_copy()?
                };
                bytes.f_view_dtype(stored)?.f_view(dims)?
            }
            Access::Read(file, buf) => {
                let mut buf = buf.lock().map_err(|_| TchError::Kind("weight read buffer poisoned".into()))?;
                match self.file.read_into(file, name, t, &mut buf) {
                    Ok(()) => Tensor::f_from_data_size(&buf, dims, stored)?,
                    Err(e) => {
                        self.note(|p| p.unreadable.push(e.to_string()));
                        return placeholder();
                    }
                }
            }
        };
        tensor.f_to_kind(want)?.f_to(self.device)
    }

    /// Everything that could not be taken, as one error naming every tensor.
    pub fn finish(self) -> Result<(), ModelError> {
        let p = self.problems.into_inner().unwrap_or_default();
        if let Some(first) = p.unreadable.first() {
            return Err(ModelError::Read { path: self.file.path.clone(), reason: first.clone() });
        }
        if p.missing.is_empty() && p.misshaped.is_empty() {
            Ok(())
        } else {
            Err(ModelError::WeightsMismatch { missing: p.missing, misshaped: p.misshaped })
        }
    }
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
