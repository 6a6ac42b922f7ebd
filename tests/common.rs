//! Helpers shared by the integration tests.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The repository root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A path under the repository root.
pub fn repo(rel: &str) -> PathBuf {
    root().join(rel)
}

/// Run the `agdo` binary with `args` in the repository root.
pub fn agdo(args: &[&str]) -> Output {
    agdo_in(&root(), args)
}

/// Run the `agdo` binary with `args` in `dir`.
pub fn agdo_in(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_agdo")).args(args).current_dir(dir).output().expect("run agdo")
}

/// Standard output and error of a run, as text.
pub fn text(out: &Output) -> (String, String) {
    (String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

/// The Python of the project's virtualenv.
#[allow(dead_code)]
pub fn python() -> PathBuf {
    std::env::var_os("AGDO_PYTHON").map(PathBuf::from).unwrap_or_else(|| "/var/cache/agdo/venv/bin/python".into())
}

/// (step, outcome) of every `step_executed` event of a record, in order.
pub fn step_outcomes(events: &[serde_json::Value]) -> Vec<(String, String)> {
    events
        .iter()
        .filter(|e| e["event"] == "step_executed")
        .map(|e| {
            (e["step"].as_str().unwrap_or_default().to_owned(), e["outcome"].as_str().unwrap_or_default().to_owned())
        })
        .collect()
}
