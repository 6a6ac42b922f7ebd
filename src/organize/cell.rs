//! The simulated cell of an organize run: the scene written into the run directory (cloth
//! mesh, textures, calibration), the MuJoCo world process mirroring the arms of the link, the
//! camera frames it publishes, a progress line while it steps, and the score of the end state
//! against the strategy's goal.

use super::link::RobotLink;
use agdo_core::score::{self, Goal, Score};
use agdo_core::world::{BuiltScene, CellLayout, SceneOptions, WorldKeys, scene};
use agdo_robots::world::{WorldLaunch, WorldProcess, WorldState, query_state};
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// The rig name of the simulated cell.
pub const RIG: &str = "sim";

/// A running simulated cell.
pub struct SimCell {
    pub built: BuiltScene,
    pub scene_dir: PathBuf,
    pub keys: WorldKeys,
    world: WorldProcess,
    progress: Option<(Arc<AtomicBool>, std::thread::JoinHandle<()>)>,
}

impl SimCell {
    /// Write the scene of `category` under `run_dir/scene`, its world on the keys of `rig`.
    pub fn write_scene(
        category: &str,
        options: SceneOptions,
        run_dir: &Path,
        prefix: &str,
        rig: &str,
    ) -> Result<(BuiltScene, PathBuf)> {
        let keys = WorldKeys::new(prefix, rig);
        let built = scene::build(category, &CellLayout::default(), keys, options)
            .with_context(|| format!("building the simulated scene of `{category}`"))?;
        let dir = run_dir.join("scene");
        built.write_dir(&dir).with_context(|| format!("writing the scene to {}", dir.display()))?;
        Ok((built, dir))
    }

    /// Start the world on the link's session (in-process arms) or beside a rig reached over
    /// `connect` endpoints, once the scene is written; with `lockstep_start_ms` on the cell's
    /// one clock from that simulated time.
    pub fn start(
        built: BuiltScene,
        scene_dir: PathBuf,
        connect: Vec<String>,
        listen: Vec<String>,
        seed: u64,
        lockstep_start_ms: Option<u64>,
    ) -> Result<Self> {
        let mut launch = WorldLaunch::new(&scene_dir, connect);
        launch.listen = listen;
        launch.seed = seed;
        launch.lockstep_start_ms = lockstep_start_ms;
        let world = WorldProcess::spawn(&launch).context("starting the simulated cell's world")?;
        let keys = built.scene.keys.clone();
        Ok(Self { built, scene_dir, keys, world, progress: None })
    }

    /// Show the world's clock and the cloth's motion on the terminal while the run goes on.
    pub fn show_progress(&mut self, link: &RobotLink, label: &str) {
        let Some(session) = link.session().cloned() else { return };
        let keys = self.keys.clone();
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let bar = indicatif::ProgressBar::new_spinner();
        bar.set_style(
            indicatif::ProgressStyle::with_template("{spinner} {prefix}: {msg} [{elapsed}]")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
        );
        bar.set_prefix(label.to_owned());
        let handle = std::thread::spawn(move || {
            let Ok(rt) = tokio::runtime::Builder::new_current_thread().enable_all().build() else { return };
            while !flag.load(Ordering::Relaxed) {
                if let Ok(s) = rt.block_on(query_state(&session, &keys, Duration::from_secs(2))) {
                    let held: usize = s.holding.values().sum();
                    bar.set_message(format!(
                        "world at {:.1} s simulated, cloth {} (fastest vertex {:.3} m/s){}",
                        s.sim_time_s,
                        if s.settled { "settled" } else { "moving" },
                        s.max_speed_mps,
                        if held > 0 { format!(", {held} vertices held") } else { String::new() }
                    ));
                }
                bar.tick();
                std::thread::sleep(Duration::from_millis(250));
            }
            bar.finish_and_clear();
        });
        self.progress = Some((stop, handle));
    }

    fn stop_progress(&mut self) {
        if let Some((stop, handle)) = self.progress.take() {
            stop.store(true, Ordering::Relaxed);
            let _ = handle.join();
        }
    }

    /// The world's state now.
    pub fn state(&self, link: &RobotLink) -> Result<WorldState> {
        let session = link.session().context("the link has no session")?;
        link.block_on(query_state(session, &self.keys, Duration::from_secs(10)))
            .context("asking the world for its state")
    }

    /// Score the end state against `goal`.
    pub fn score(&self, goal: &Goal, state: &WorldState) -> Result<Score> {
        let start = state.start_vertices.as_deref().context("the world has no start state")?;
        score::score(goal, &self.built.scene.placed_template(), start, &state.vertices).context("scoring the end state")
    }

    /// Stop the world.
    pub fn stop(mut self) {
        self.stop_progress();
        self.world.stop();
    }
}

impl Drop for SimCell {
    fn drop(&mut self) {
        self.stop_progress();
    }
}
