//! The run record: JSON Lines, one event per decision, so that every command can be traced
//! back to its step, prompt and plugin. Timings live under `timings_ms` and wall-clock stamps
//! under `stamp`, which [`comparable`] strips to compare runs with golden records.

use serde::Serialize;
use serde_json::{Map, Value};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Errors writing a record.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("run record {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("run record event is not a JSON object: {0}")]
    NotObject(String),
}

/// Collects events in memory and, when given a path, appends them to a JSON Lines file.
#[derive(Debug, Default)]
pub struct RunRecorder {
    events: Vec<Value>,
    file: Option<(PathBuf, std::io::BufWriter<std::fs::File>)>,
}

impl RunRecorder {
    /// A recorder that keeps events in memory only.
    pub fn in_memory() -> Self {
        Self::default()
    }

    /// A recorder that also writes `path` (created or truncated).
    pub fn to_file(path: &Path) -> Result<Self, RecordError> {
        let file = std::fs::File::create(path).map_err(|source| RecordError::Io { path: path.to_owned(), source })?;
        Ok(Self { events: Vec::new(), file: Some((path.to_owned(), std::io::BufWriter::new(file))) })
    }

    /// Append one event: `kind` goes in `"event"`, `seq` is added.
    pub fn emit(&mut self, kind: &str, fields: impl Serialize) -> Result<(), RecordError> {
        let value = serde_json::to_value(fields).map_err(|e| RecordError::NotObject(e.to_string()))?;
        let Value::Object(fields) = value else {
            return Err(RecordError::NotObject(value.to_string()));
        };
        let mut obj = Map::new();
        obj.insert("seq".into(), Value::from(self.events.len()));
        obj.insert("event".into(), Value::from(kind));
        obj.extend(fields);
        let event = Value::Object(obj);
        if let Some((path, w)) = &mut self.file {
            let line = event.to_string();
            writeln!(w, "{line}")
                .and_then(|_| w.flush())
                .map_err(|source| RecordError::Io { path: path.clone(), source })?;
        }
        self.events.push(event);
        Ok(())
    }

    /// Events so far.
    pub fn events(&self) -> &[Value] {
        &self.events
    }
}

/// Read a JSON Lines record.
pub fn read_jsonl(path: &Path) -> Result<Vec<Value>, RecordError> {
    let text = std::fs::read_to_string(path).map_err(|source| RecordError::Io { path: path.to_owned(), source })?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| RecordError::Io {
                path: path.to_owned(),
                source: std::io::Error::new(std::io::ErrorKind::InvalidData, format!("line {}: {e}", i + 1)),
            })
        })
        .collect()
}

/// A copy of an event without the fields that vary between identical runs
/// (`timings_ms`, `stamp`, and anything under them), for golden comparisons.
pub fn comparable(event: &Value) -> Value {
    match event {
        Value::Object(m) => Value::Object(
            m.iter()
                .filter(|(k, _)| k.as_str() != "timings_ms" && k.as_str() != "stamp")
                .map(|(k, v)| (k.clone(), comparable(v)))
                .collect(),
        ),
        Value::Array(a) => Value::Array(a.iter().map(comparable).collect()),
        other => other.clone(),
    }
}

/// Where two records first differ (after [`comparable`]), as a human-readable list.
pub fn diff(expected: &[Value], actual: &[Value]) -> Vec<String> {
    let mut out = Vec::new();
    for i in 0..expected.len().max(actual.len()) {
        match (expected.get(i).map(comparable), actual.get(i).map(comparable)) {
            (Some(e), Some(a)) if e == a => {}
            (Some(e), Some(a)) => out.push(format!("event {i}: expected {e}, got {a}")),
            (Some(e), None) => out.push(format!("event {i}: expected {e}, got nothing")),
            (None, Some(a)) => out.push(format!("event {i}: unexpected {a}")),
            (None, None) => {}
        }
    }
    out
}
