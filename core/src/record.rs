//! The run record: JSON Lines, one event per decision, so that every command can be traced
//! back to its step, prompt and plugin. Timings live under `timings_ms` and wall-clock stamps
//! under `stamp`, which [`comparable`] strips to compare runs with golden records. An
//! observer can watch every event as it is written (a live view of the run), and a
//! [`RecordInbox`] lets another thread add events (an operator's stop), written in order at
//! the next emit or [`RunRecorder::drain_inbox`].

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

type Queued = (String, Map<String, Value>);

/// Called with every event once it is recorded; it must not block.
pub type Observer = Box<dyn FnMut(&Value) + Send>;

/// Adds events to a record from another thread; they are written at the recorder's next
/// emit (or drain), before the event being emitted.
#[derive(Debug, Clone)]
pub struct RecordInbox(std::sync::mpsc::Sender<Queued>);

impl RecordInbox {
    /// Queue one event: `kind` goes in `"event"`; `fields` must be a JSON object. Returns
    /// false when the recorder is gone or `fields` is not an object.
    pub fn send(&self, kind: &str, fields: Value) -> bool {
        match fields {
            Value::Object(m) => self.0.send((kind.to_owned(), m)).is_ok(),
            _ => false,
        }
    }
}

/// Collects events in memory and, when given a path, appends them to a JSON Lines file.
#[derive(Default)]
pub struct RunRecorder {
    events: Vec<Value>,
    file: Option<(PathBuf, std::io::BufWriter<std::fs::File>)>,
    observer: Option<Observer>,
    inbox: Option<(std::sync::mpsc::Sender<Queued>, std::sync::mpsc::Receiver<Queued>)>,
}

impl std::fmt::Debug for RunRecorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunRecorder")
            .field("events", &self.events.len())
            .field("file", &self.file.as_ref().map(|(p, _)| p))
            .field("observer", &self.observer.is_some())
            .finish()
    }
}

impl RunRecorder {
    /// A recorder that keeps events in memory only.
    pub fn in_memory() -> Self {
        Self::default()
    }

    /// A recorder that also writes `path` (created or truncated).
    pub fn to_file(path: &Path) -> Result<Self, RecordError> {
        let file = std::fs::File::create(path).map_err(|source| RecordError::Io { path: path.to_owned(), source })?;
        Ok(Self { file: Some((path.to_owned(), std::io::BufWriter::new(file))), ..Self::default() })
    }

    /// Watch every event from now on.
    pub fn set_observer(&mut self, observer: Observer) {
        self.observer = Some(observer);
    }

    /// A handle through which other threads add events to this record.
    pub fn inbox(&mut self) -> RecordInbox {
        let (tx, _) = self.inbox.get_or_insert_with(std::sync::mpsc::channel);
        RecordInbox(tx.clone())
    }

    /// Write the events queued in the inbox now.
    pub fn drain_inbox(&mut self) -> Result<(), RecordError> {
        let queued: Vec<_> = match &self.inbox {
            Some((_, rx)) => rx.try_iter().collect(),
            None => return Ok(()),
        };
        for (kind, fields) in queued {
            self.push(&kind, fields)?;
        }
        Ok(())
    }

    /// Append one event: `kind` goes in `"event"`, `seq` is added. Events queued in the
    /// inbox are written first.
    pub fn emit(&mut self, kind: &str, fields: impl Serialize) -> Result<(), RecordError> {
        let value = serde_json::to_value(fields).map_err(|e| RecordError::NotObject(e.to_string()))?;
        let Value::Object(fields) = value else {
            return Err(RecordError::NotObject(value.to_string()));
        };
        self.drain_inbox()?;
        self.push(kind, fields)
    }

    fn push(&mut self, kind: &str, fields: Map<String, Value>) -> Result<(), RecordError> {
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
        if let Some(observer) = &mut self.observer {
            observer(&event);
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

/// Keys that hold wall-clock figures or stamps (durations, capture stamps, issue times and
/// deadlines, physics and render wall time): they differ between two runs of one seeded scene
/// even when every decision is the same.
pub const TIMING_KEYS: [&str; 9] = [
    "timings_ms",
    "elapsed_ms",
    "waited_ms",
    "stamp_ms",
    "stamp",
    "issued_at_ms",
    "deadline_ms",
    "physics_wall_s",
    "render_s",
];

/// A run's record without its timings and with its run directory written `<run>`: what two
/// runs of the same seeded scene, plugin, weights and strategy must agree on exactly (every
/// grounding and heatmap peak, grasp point, command and outcome, the score and the world's
/// simulated time, steps and frames).
pub fn timeless(events: &[Value], run_dir: &Path) -> Vec<Value> {
    let root = run_dir.display().to_string();
    fn strip(v: &Value, root: &str) -> Value {
        match v {
            Value::Object(m) => Value::Object(
                m.iter()
                    .filter(|(k, _)| !TIMING_KEYS.contains(&k.as_str()))
                    .map(|(k, v)| (k.clone(), strip(v, root)))
                    .collect(),
            ),
            Value::Array(a) => Value::Array(a.iter().map(|x| strip(x, root)).collect()),
            Value::String(s) if !root.is_empty() => Value::String(s.replace(root, "<run>")),
            other => other.clone(),
        }
    }
    events.iter().map(|e| strip(e, &root)).collect()
}

/// Where two timeless records first differ: the event index, its kind, and the first key
/// whose values differ; `None` when they agree.
pub fn first_difference(a: &[Value], b: &[Value]) -> Option<String> {
    for i in 0..a.len().max(b.len()) {
        match (a.get(i), b.get(i)) {
            (Some(x), Some(y)) if x == y => {}
            (Some(x), Some(y)) => {
                let key = x
                    .as_object()
                    .and_then(|m| m.iter().find(|(k, v)| y.get(k.as_str()) != Some(*v)).map(|(k, _)| k.clone()))
                    .unwrap_or_default();
                return Some(format!(
                    "event {i} ({}): `{key}` differs: {} vs {}",
                    x["event"],
                    x[key.as_str()],
                    y[key.as_str()]
                ));
            }
            (Some(x), None) => return Some(format!("event {i} ({}) only in the first", x["event"])),
            (None, Some(y)) => return Some(format!("event {i} ({}) only in the second", y["event"])),
            (None, None) => {}
        }
    }
    None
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

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;
    use std::sync::{Arc, Mutex};

    #[test]
    fn timeless_records_compare_decisions_not_timings() {
        let run = Path::new("/runs/a");
        let one = [json!({"event": "step", "stamp_ms": 1, "heatmap_file": "/runs/a/heatmaps/x.npy",
                          "detail": {"commands": [{"elapsed_ms": 3.0, "outcome": "succeeded"}]}})];
        let two = [json!({"event": "step", "stamp_ms": 9, "heatmap_file": "/runs/a/heatmaps/x.npy",
                          "detail": {"commands": [{"elapsed_ms": 7.5, "outcome": "succeeded"}]}})];
        let (a, b) = (timeless(&one, run), timeless(&two, run));
        assert_eq!(first_difference(&a, &b), None);
        assert_eq!(a[0]["heatmap_file"], "<run>/heatmaps/x.npy");
        let three = [json!({"event": "step", "stamp_ms": 9, "heatmap_file": "/runs/a/heatmaps/x.npy",
                            "detail": {"commands": [{"elapsed_ms": 7.5, "outcome": "aborted"}]}})];
        let d = first_difference(&a, &timeless(&three, run)).unwrap();
        assert!(d.contains("event 0") && d.contains("`detail`"), "{d}");
        assert!(first_difference(&a, &[]).unwrap().contains("only in the first"));
    }

    #[test]
    fn observer_sees_every_event_and_inbox_events_come_before_the_next_emit() {
        let mut rec = RunRecorder::in_memory();
        let seen = Arc::new(Mutex::new(Vec::new()));
        let s2 = seen.clone();
        rec.set_observer(Box::new(move |e| s2.lock().unwrap().push(e["event"].as_str().unwrap_or("").to_owned())));
        let inbox = rec.inbox();
        rec.emit("a", json!({})).unwrap();
        let thread_inbox = inbox.clone();
        std::thread::spawn(move || assert!(thread_inbox.send("stop", json!({"by": "operator"})))).join().unwrap();
        assert!(!inbox.send("bad", json!(3)), "a non-object is refused");
        rec.emit("b", json!({"x": 1})).unwrap();
        assert!(inbox.send("late", json!({})));
        rec.drain_inbox().unwrap();
        let kinds: Vec<&str> = rec.events().iter().map(|e| e["event"].as_str().unwrap()).collect();
        assert_eq!(kinds, ["a", "stop", "b", "late"]);
        assert_eq!(rec.events()[1]["by"], "operator");
        assert_eq!(rec.events()[1]["seq"], 1);
        assert_eq!(*seen.lock().unwrap(), ["a", "stop", "b", "late"]);
    }
}
