//! The index of a safetensors weight file (header and metadata), read without any tensor
//! library: tensor names, dtypes, shapes and byte ranges, and the string metadata. The learned
//! plugins build their tensors from it; every range is checked to lie inside the file and to
//! hold exactly the bytes its shape and dtype need, so tensor creation never reads past the
//! data it is given.

use safetensors::Dtype;
use safetensors::tensor::Metadata;
use std::collections::{BTreeMap, HashMap};

/// Largest header accepted (bytes); a full OS-AGDO checkpoint's header is about 60 KB.
pub const MAX_HEADER_BYTES: usize = 16 << 20;
/// Most tensors in one file.
pub const MAX_TENSORS: usize = 100_000;
/// Most affordance names in the `affordances` metadata.
pub const MAX_AFFORDANCES: usize = 1024;

/// One stored tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredTensor {
    pub dtype: Dtype,
    pub shape: Vec<i64>,
    /// Byte range inside the data section (after the header).
    pub start: usize,
    pub end: usize,
}

/// What a safetensors file holds, as checked by [`index_safetensors`].
#[derive(Debug, Clone, PartialEq)]
pub struct WeightIndex {
    /// Offset of the data section in the file (8 + header length).
    pub data_start: usize,
    pub tensors: BTreeMap<String, StoredTensor>,
    pub metadata: HashMap<String, String>,
}

/// Read and check the header of a safetensors file held in `bytes`.
pub fn index_safetensors(bytes: &[u8]) -> Result<WeightIndex, String> {
    index_header(bytes, bytes.len() as u64)
}

/// The header length a safetensors file announces in its first 8 bytes, checked against the
/// limit and the file's length `file_len`.
pub fn announced_header_len(head: &[u8], file_len: u64) -> Result<usize, String> {
    let Some(b) = head.get(..8) else { return Err("not a safetensors file: shorter than its header".into()) };
    let n = u64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]);
    if n > MAX_HEADER_BYTES as u64 {
        return Err(format!("header of {n} bytes, more than the {MAX_HEADER_BYTES} accepted"));
    }
    if 8 + n > file_len {
        return Err(format!("not a safetensors file: a {n}-byte header in {file_len} bytes"));
    }
    Ok(n as usize)
}

/// Index a safetensors file of `file_len` bytes from its start `head` (at least the length
/// and the header); every tensor range is checked against the file's length.
pub fn index_header(head: &[u8], file_len: u64) -> Result<WeightIndex, String> {
    let header_len = announced_header_len(head, file_len)?;
    let data_start = 8 + header_len;
    let header = head.get(8..data_start).ok_or("not a safetensors file: its header is cut short")?;
    let meta: Metadata = serde_json::from_slice(header).map_err(|e| format!("not a safetensors file: {e}"))?;
    let data_len = usize::try_from(file_len - data_start as u64).map_err(|_| "file too large")?;
    let stored = meta.tensors();
    if stored.len() > MAX_TENSORS {
        return Err(format!("{} tensors, more than the {MAX_TENSORS} accepted", stored.len()));
    }
    let mut tensors = BTreeMap::new();
    for (name, info) in stored {
        let (start, end) = info.data_offsets;
        let numel = info.shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
        let need = numel.and_then(|n| n.checked_mul(info.dtype.bitsize()).map(|bits| bits.div_ceil(8)));
        if start > end || end > data_len || need != Some(end - start) {
            return Err(format!(
                "tensor `{name}`: bytes {start}..{end} of {data_len} do not hold shape {:?} of {:?}",
                info.shape, info.dtype
            ));
        }
        let shape = info.shape.iter().map(|&d| i64::try_from(d)).collect::<Result<Vec<_>, _>>();
        let shape = shape.map_err(|_| format!("tensor `{name}`: dimension too large"))?;
        tensors.insert(name, StoredTensor { dtype: info.dtype, shape, start, end });
    }
    let metadata = meta.metadata().clone().unwrap_or_default();
    Ok(WeightIndex { data_start, tensors, metadata })
}

impl WeightIndex {
    /// The bytes of one stored tensor inside `file` (the bytes the index was read from).
    pub fn tensor_bytes<'a>(&self, file: &'a [u8], name: &str) -> Result<&'a [u8], String> {
        let t = self.tensors.get(name).ok_or_else(|| format!("no tensor `{name}`"))?;
        let range = self.data_start.checked_add(t.start).zip(self.data_start.checked_add(t.end));
        range.and_then(|(a, b)| file.get(a..b)).ok_or_else(|| format!("tensor `{name}` lies outside the file"))
    }

    /// Affordance names in channel order from metadata `affordances` (a JSON list), if given.
    pub fn affordances(&self) -> Result<Option<Vec<String>>, String> {
        let Some(text) = self.metadata.get("affordances") else { return Ok(None) };
        let names: Vec<String> = serde_json::from_str(text)
            .map_err(|e| format!("metadata `affordances` is not a JSON list of names: {e}"))?;
        if names.is_empty() || names.len() > MAX_AFFORDANCES {
            return Err(format!("metadata `affordances` needs 1 to {MAX_AFFORDANCES} names, got {}", names.len()));
        }
        Ok(Some(names))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn file(header: &str, data: &[u8]) -> Vec<u8> {
        let mut out = (header.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(data);
        out
    }

    #[test]
    fn indexes_tensors_and_metadata() {
        let h = r#"{"__metadata__":{"affordances":"[\"grasp_sleeve\"]"},"w":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#;
        let bytes = file(h, &[0; 8]);
        let index = index_safetensors(&bytes).unwrap();
        assert_eq!(index.tensors["w"].shape, vec![2]);
        assert_eq!(index.tensor_bytes(&bytes, "w").unwrap().len(), 8);
        assert_eq!(index.affordances().unwrap(), Some(vec!["grasp_sleeve".to_owned()]));
    }

    #[test]
    fn refuses_short_data_and_huge_headers() {
        let h = r#"{"w":{"dtype":"F32","shape":[4],"data_offsets":[0,8]}}"#;
        assert!(index_safetensors(&file(h, &[0; 8])).is_err());
        let mut huge = u64::MAX.to_le_bytes().to_vec();
        huge.extend_from_slice(b"{}");
        assert!(index_safetensors(&huge).unwrap_err().contains("header"));
        assert!(index_safetensors(b"").is_err());
    }
}
