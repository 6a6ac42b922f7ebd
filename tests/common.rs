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

/// Kills the child process when the test ends, passing or failing.
#[allow(dead_code)]
pub struct ChildGuard(pub std::process::Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Start `agdo` with `args`, its standard output piped, and wait until its first line
/// contains `announce` (within 30 s); the line is returned with the guarded child.
#[allow(dead_code)]
pub fn spawn_announced(args: &[&str], announce: &str) -> (ChildGuard, String) {
    use std::io::BufRead;
    let mut child = ChildGuard(
        Command::new(env!("CARGO_BIN_EXE_agdo"))
            .args(args)
            .current_dir(root())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("start agdo"),
    );
    let stdout = child.0.stdout.take().expect("piped stdout");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut line = String::new();
        let _ = std::io::BufReader::new(stdout).read_line(&mut line);
        let _ = tx.send(line);
    });
    let line = rx.recv_timeout(std::time::Duration::from_secs(30)).unwrap_or_default();
    assert!(line.contains(announce), "agdo {args:?} should announce `{announce}`, said `{line}`");
    (child, line)
}
