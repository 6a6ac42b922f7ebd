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

/// Largest run record read (bytes).
pub const MAX_RECORD_BYTES: usize = 256 << 20;
/// Most events in one record.
pub const MAX_EVENTS: usize = 1_000_000;

/// Read a JSON Lines record.
pub fn read_jsonl(path: &Path) -> Result<Vec<Value>, RecordError> {
    let io = |source| RecordError::Io { path: path.to_owned(), source };
    let len = std::fs::metadata(path).map_err(io)?.len();
    if len > MAX_RECORD_BYTES as u64 {
        let reason = format!("{len} bytes, more than the {MAX_RECORD_BYTES} a record may hold");
        return Err(io(std::io::Error::new(std::io::ErrorKind::InvalidData, reason)));
    }
    let text = std::fs::read_to_string(path).map_err(io)?;
    parse_jsonl(&text, path)
}

/// Parse JSON Lines record text; `path` names it in errors. Every line must be an object.
pub fn parse_jsonl(text: &str, path: &Path) -> Result<Vec<Value>, RecordError> {
    let bad = |reason: String| RecordError::Io {
        path: path.to_owned(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, reason),
    };
    if text.len() > MAX_RECORD_BYTES {
        return Err(bad(format!("{} bytes, more than the {MAX_RECORD_BYTES} a record may hold", text.len())));
    }
    let mut events = Vec::new();
    for (i, line) in text.lines().filter(|l| !l.trim().is_empty()).enumerate() {
        if events.len() == MAX_EVENTS {
            return Err(bad(format!("more than {MAX_EVENTS} events")));
        }
        let event: Value = serde_json::from_str(line).map_err(|e| bad(format!("line {}: {e}", i + 1)))?;
        if !event.is_object() {
            return Err(bad(format!("line {}: an event must be a JSON object", i + 1)));
        }
        events.push(event);
    }
    Ok(events)
}

fn round3(v: &Value) -> Value {
    match v {
        Value::Number(n) => n.as_f64().map(|f| serde_json::json!((f * 1e3).round() / 1e3)).unwrap_or(v.clone()),
        Value::Array(a) => Value::Array(a.iter().map(round3).collect()),
        other => other.clone(),
    }
}

/// The decisions of a record, one line each, in order: what `agdo replay` compares (plan,
/// step, decision, grasp pixels and points, command sequence, outcome).
pub fn decisions(events: &[Value]) -> Vec<String> {
    let mut out = Vec::new();
    for e in events {
        match e["event"].as_str().unwrap_or("") {
            "plan_started" | "plan_completed" => out.push(format!("{} {}", e["event"], e["plan"])),
            "plan_abandoned" => out.push(format!("plan_abandoned {} ({})", e["plan"], e["reason"])),
            "step" => out.push(format!(
                "step {} attempt {} frame {} -> {} (confidence {}, peak {})",
                e["step"],
                e["attempt"],
                e["frame"],
                e["decision"],
                round3(&e["confidence"]),
                e["heatmap"]["peak"]
            )),
            "step_executed" => {
                let d = &e["detail"];
                let grasps: Vec<String> = d["grasps"]
                    .as_object()
                    .map(|g| {
                        g.iter().map(|(arm, g)| format!("{arm}@{} {}", g["pixel"], round3(&g["point_world"]))).collect()
                    })
                    .unwrap_or_default();
                let commands: Vec<String> = d["commands"]
                    .as_array()
                    .map(|c| c.iter().map(|c| format!("{}:{}:{}", c["arm"], c["kind"], c["outcome"])).collect())
                    .unwrap_or_default();
                out.push(format!(
                    "executed {} -> {} [{}] [{}]",
                    e["step"],
                    e["outcome"],
                    grasps.join(", "),
                    commands.join(" ")
                ));
            }
            "run_finished" => out.push(format!("run_finished {} {}", e["outcome"], e["plan"])),
            _ => {}
        }
    }
    out
}

/// A file a record names inside its run directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordedFile {
    /// What it is: `heatmap file` (under `heatmaps/`) or `overlay` (under the run directory).
    pub what: &'static str,
    /// The name as recorded, relative to the folder it lives in.
    pub name: String,
    /// The event (by `seq`, or index when absent) that names it.
    pub event: u64,
}

impl RecordedFile {
    /// The folder of the run directory the name is relative to.
    pub fn folder(&self) -> &'static str {
        if self.what == "heatmap file" { "heatmaps" } else { "" }
    }
}

/// Every heatmap file and overlay a record names, in order (non-string names are skipped;
/// they name nothing).
pub fn recorded_files(events: &[Value]) -> Vec<RecordedFile> {
    let mut out = Vec::new();
    for (i, e) in events.iter().enumerate() {
        let event = e["seq"].as_u64().unwrap_or(i as u64);
        let mut add = |what, v: &Value| {
            if let Some(name) = v.as_str() {
                out.push(RecordedFile { what, name: name.to_owned(), event });
            }
        };
        add("heatmap file", &e["heatmap_file"]);
        add("overlay", &e["detail"]["overlay"]);
        if let Some(commands) = e["detail"]["commands"].as_array() {
            for c in commands {
                add("heatmap file", &c["provenance"]["heatmap_file"]);
            }
        }
    }
    out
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
