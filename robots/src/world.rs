//! The simulated cell's world process and its client. The world (`robots/world/agdo_world`,
//! Python on MuJoCo) mirrors the arms from the command plane, steps the cloth and publishes
//! camera frames; this module starts it with the scene a caller wrote, waits until it is ready,
//! and queries it for the cloth's state (for scores and tests). The Python sources are
//! embedded in this crate and written next to the scene, so a built binary needs only a
//! Python with `mujoco`, `numpy` and `eclipse-zenoh` (the project's virtualenv).

use agdo_core::world::WorldKeys;
use serde::{Deserialize, Serialize};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// The world's Python package, embedded: (file name, text).
const PACKAGE: [(&str, &str); 6] = [
    ("__init__.py", include_str!("../world/agdo_world/__init__.py")),
    ("__main__.py", include_str!("../world/agdo_world/__main__.py")),
    ("scene.py", include_str!("../world/agdo_world/scene.py")),
    ("physics.py", include_str!("../world/agdo_world/physics.py")),
    ("server.py", include_str!("../world/agdo_world/server.py")),
    ("probe.py", include_str!("../world/agdo_world/probe.py")),
];

/// Write the world's Python package into `dir` (as `dir/agdo_world`).
pub fn write_package(dir: &Path) -> Result<(), WorldError> {
    let pkg = dir.join("agdo_world");
    std::fs::create_dir_all(&pkg).map_err(|source| WorldError::Package { path: pkg.clone(), source })?;
    for (name, text) in PACKAGE {
        let path = pkg.join(name);
        std::fs::write(&path, text).map_err(|source| WorldError::Package { path, source })?;
    }
    Ok(())
}

/// What a scripted probe of the world did (`agdo_world.probe`).
#[derive(Debug, Clone, Deserialize)]
pub struct ProbeResult {
    pub start_vertices: Vec<[f64; 3]>,
    pub end_vertices: Vec<[f64; 3]>,
    /// What each catch caught: arm, TCP, width, vertices, layers, and why nothing if nothing.
    pub catches: Vec<serde_json::Value>,
    /// Every slip: arm, time, vertices slipped and still held, pull and what the grip held.
    pub slips: Vec<serde_json::Value>,
    /// Vertices each hand holds at the end.
    pub held: std::collections::BTreeMap<String, u32>,
    pub sim_time_s: f64,
}

/// Run the world's hands through `ops` (see `agdo_world.probe`) on the scene in `scene_dir`,
/// without the command plane.
pub fn probe(scene_dir: &Path, ops: &serde_json::Value, python: &Path) -> Result<ProbeResult, WorldError> {
    write_package(scene_dir)?;
    let script = scene_dir.join("probe-script.json");
    let out = scene_dir.join("probe-out.json");
    let werr = |path: &Path, source| WorldError::Package { path: path.to_owned(), source };
    std::fs::write(&script, ops.to_string()).map_err(|e| werr(&script, e))?;
    let _ = std::fs::remove_file(&out);
    let output = Command::new(python)
        .args(["-m", "agdo_world.probe", "--scene"])
        .arg(scene_dir.join(agdo_core::world::scene::SCENE_FILE))
        .arg("--script")
        .arg(&script)
        .arg("--out")
        .arg(&out)
        .env("PYTHONPATH", scene_dir)
        .stdin(Stdio::null())
        .output()
        .map_err(|source| WorldError::Spawn { python: python.to_owned(), source })?;
    let key = format!("probe of {}", scene_dir.display());
    if !output.status.success() {
        let reason = String::from_utf8_lossy(&output.stderr).trim().to_owned();
        return Err(WorldError::Query { key, reason: format!("{}: {reason}", output.status) });
    }
    let text = std::fs::read_to_string(&out).map_err(|e| werr(&out, e))?;
    serde_json::from_str(&text).map_err(|e| WorldError::Query { key, reason: format!("bad result: {e}") })
}

/// Why the world could not start or answer.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    #[error("writing the world's package under {path}: {source}")]
    Package { path: PathBuf, source: std::io::Error },
    #[error(
        "starting the world with {python}: {source}; set AGDO_PYTHON to a Python with mujoco, numpy and eclipse-zenoh (tools/setup.sh makes one)"
    )]
    Spawn { python: PathBuf, source: std::io::Error },
    #[error("the world did not get ready within {seconds} s{}", log_tail(.log))]
    NotReady { seconds: u64, log: PathBuf },
    #[error("the world exited before it was ready ({status}){}", log_tail(.log))]
    Exited { status: String, log: PathBuf },
    #[error("world query `{key}`: {reason}")]
    Query { key: String, reason: String },
}

fn log_tail(log: &Path) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let lines: Vec<&str> = text.lines().rev().take(6).collect();
    if lines.is_empty() {
        String::new()
    } else {
        format!("; its log {} ends:\n  {}", log.display(), lines.into_iter().rev().collect::<Vec<_>>().join("\n  "))
    }
}

/// The Python that runs the world: `AGDO_PYTHON`, else the project's virtualenv.
pub fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("AGDO_PYTHON") {
        return PathBuf::from(p);
    }
    let cache = std::env::var_os("AGDO_CACHE").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("/var/cache/agdo"));
    cache.join("venv/bin/python")
}

/// How to start the world.
#[derive(Debug, Clone)]
pub struct WorldLaunch {
    /// The scene directory (`scene.json` and its textures).
    pub scene_dir: PathBuf,
    /// Zenoh endpoints to connect to and to listen on.
    pub connect: Vec<String>,
    pub listen: Vec<String>,
    /// Seed of the camera noise.
    pub seed: u64,
    pub python: PathBuf,
    pub ready_timeout: Duration,
    /// Run on the simulated cell's one clock from this simulated time (Unix ms): the world
    /// steps only when asked (`sim::lockstep`). `None`: it keeps wall time beside arms that
    /// keep their own (a driver rig such as franky-sim).
    pub lockstep_start_ms: Option<u64>,
}

impl WorldLaunch {
    pub fn new(scene_dir: &Path, connect: Vec<String>) -> Self {
        Self {
            scene_dir: scene_dir.to_owned(),
            connect,
            listen: Vec::new(),
            seed: 0,
            python: python(),
            ready_timeout: Duration::from_secs(120),
            lockstep_start_ms: None,
        }
    }
}

/// A running world process; dropping it stops the world (standard input closes).
pub struct WorldProcess {
    child: Option<Child>,
    pub log: PathBuf,
}

impl WorldProcess {
    /// Write the package next to the scene, start the world and wait for its `ready`.
    #[tracing::instrument(skip_all, fields(scene = %launch.scene_dir.display()))]
    pub fn spawn(launch: &WorldLaunch) -> Result<Self, WorldError> {
        write_package(&launch.scene_dir)?;
        let log = launch.scene_dir.join("world.log");
        let log_file =
            std::fs::File::create(&log).map_err(|source| WorldError::Package { path: log.clone(), source })?;
        let mut cmd = Command::new(&launch.python);
        cmd.args(["-m", "agdo_world", "--scene"])
            .arg(launch.scene_dir.join(agdo_core::world::scene::SCENE_FILE))
            .args(["--seed", &launch.seed.to_string(), "-v"]);
        for c in &launch.connect {
            cmd.args(["--connect", c]);
        }
        for l in &launch.listen {
            cmd.args(["--listen", l]);
        }
        if let Some(start) = launch.lockstep_start_ms {
            cmd.args(["--lockstep", &start.to_string()]);
        }
        cmd.env("PYTHONPATH", &launch.scene_dir)
            .env("MUJOCO_GL", std::env::var("MUJOCO_GL").unwrap_or_else(|_| "egl".into()))
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::from(log_file));
        let mut child = cmd.spawn().map_err(|source| WorldError::Spawn { python: launch.python.clone(), source })?;
        let stdout = child.stdout.take();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            if let Some(out) = stdout {
                for line in BufReader::new(out).lines().map_while(Result::ok) {
                    if line.trim() == "ready" {
                        let _ = tx.send(());
                    }
                }
            }
        });
        let mut process = Self { child: Some(child), log: log.clone() };
        let deadline = std::time::Instant::now() + launch.ready_timeout;
        loop {
            if rx.recv_timeout(Duration::from_millis(200)).is_ok() {
                tracing::info!("world ready");
                return Ok(process);
            }
            if let Some(status) = process.child.as_mut().and_then(|c| c.try_wait().ok().flatten()) {
                process.child = None;
                return Err(WorldError::Exited { status: status.to_string(), log });
            }
            if std::time::Instant::now() > deadline {
                return Err(WorldError::NotReady { seconds: launch.ready_timeout.as_secs(), log });
            }
        }
    }

    /// Whether the process still runs.
    pub fn running(&mut self) -> bool {
        self.child.as_mut().is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }

    /// Stop the world: close its standard input, then kill it if it lingers.
    pub fn stop(&mut self) {
        let Some(mut child) = self.child.take() else { return };
        drop(child.stdin.take());
        for _ in 0..50 {
            if matches!(child.try_wait(), Ok(Some(_))) {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = child.kill();
        let _ = child.wait();
    }
}

impl Drop for WorldProcess {
    fn drop(&mut self) {
        self.stop();
    }
}

/// What the world answers on its state key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldState {
    pub vertices: Vec<[f64; 3]>,
    /// The cloth once laid out and settled, before any motion.
    pub start_vertices: Option<Vec<[f64; 3]>>,
    pub settled: bool,
    pub arms_still: bool,
    pub max_speed_mps: f64,
    pub sim_time_s: f64,
    /// Cloth vertices each gripper holds.
    pub holding: std::collections::BTreeMap<String, usize>,
    pub error: Option<String>,
    /// Physics steps taken and the wall time they took.
    pub steps: u64,
    pub physics_wall_s: f64,
    /// Frames published and the wall time spent rendering them.
    pub frames: u64,
    pub render_s: f64,
    /// Every slip of cloth from a grip: arm, simulated time, vertices slipped and still held,
    /// the pull and what the grip's friction held (N).
    #[serde(default)]
    pub slips: Vec<serde_json::Value>,
}

/// Ask the world for its state.
pub async fn query_state(
    session: &zenoh::Session,
    keys: &WorldKeys,
    timeout: Duration,
) -> Result<WorldState, WorldError> {
    query_json(session, &keys.state(), None, timeout).await
}

/// One query of a world queryable, its JSON answer decoded (an error reply names the reason).
pub(crate) async fn query_json<T: serde::de::DeserializeOwned>(
    session: &zenoh::Session,
    key: &str,
    payload: Option<String>,
    timeout: Duration,
) -> Result<T, WorldError> {
    let err = |reason: String| WorldError::Query { key: key.to_owned(), reason };
    let mut get = session.get(key).timeout(timeout);
    if let Some(p) = payload {
        get = get.payload(p);
    }
    let replies = get.await.map_err(|e| err(e.to_string()))?;
    let reply = tokio::time::timeout(timeout, replies.recv_async())
        .await
        .map_err(|_| err(format!("no answer within {} ms", timeout.as_millis())))?
        .map_err(|_| err("no world answered".into()))?;
    match reply.result() {
        Ok(sample) => serde_json::from_slice(&sample.payload().to_bytes()).map_err(|e| err(format!("bad answer: {e}"))),
        Err(e) => Err(err(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned())),
    }
}

/// What a gripper caught in the world.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Caught {
    /// Width the fingers stop at (m); 0 when they close on nothing.
    pub width: f64,
    pub vertices: u32,
    pub layers: u32,
}

/// Close `arm`'s gripper in the world (the world waits until it has caught up with the arm).
pub async fn query_grasp(
    session: &zenoh::Session,
    key: &str,
    opening: f64,
    force: f64,
    timeout: Duration,
) -> Result<Caught, WorldError> {
    let payload = serde_json::json!({ "opening": opening, "force": force }).to_string();
    query_json(session, key, Some(payload), timeout).await
}
