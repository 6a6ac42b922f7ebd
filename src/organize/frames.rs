//! Frame sources of `agdo organize`: a frame directory re-read at every grounding (so a
//! process that rewrites it supplies the newest view), or the newest message on a Zenoh key
//! from the camera node or the simulated cell. A camera frame is grounded on only when it was
//! taken after the previous step's last motion ended: with the simulated cell's word that
//! the cloth had settled and the arms were still, or, from a real camera that cannot tell,
//! stamped at least [`SETTLE_DWELL_MS`] after the motion ended. Each frame used is copied into
//! the run directory for replay.

use agdo_core::Frame;
use agdo_core::planner::{Capture, FrameError, FrameRequest, FrameSource};
use agdo_core::synth::world::write_cloth;
use std::path::PathBuf;
use std::time::Duration;

/// Saves each frame that differs from the previous one under `<run>/frames/<id>/`, so the
/// run can be replayed (a still scene is stored once).
#[derive(Default)]
struct Keeper {
    dir: Option<PathBuf>,
    last: Option<(image::RgbImage, Option<Vec<f32>>)>,
}

impl Keeper {
    fn new(dir: Option<PathBuf>) -> Self {
        Self { dir, last: None }
    }

    fn keep(&mut self, frame: &Frame) -> Result<(), FrameError> {
        self.keep_with_cloth(frame, None)
    }

    /// Keep a frame and, from a simulated cell, where its cloth's vertices were when it was
    /// rendered (`cloth.json`, world frame, metres: the source of the cell's ground truth).
    fn keep_with_cloth(&mut self, frame: &Frame, cloth: Option<Vec<[f64; 3]>>) -> Result<(), FrameError> {
        let Some(dir) = &self.dir else { return Ok(()) };
        let content = (frame.rgb.clone(), frame.depth.as_ref().map(|d| d.data.clone()));
        if self.last.as_ref() == Some(&content) {
            return Ok(());
        }
        let d = dir.join("frames").join(frame.id.to_string());
        let failed = |e: &dyn std::fmt::Display| FrameError(format!("saving frame to {}: {e}", d.display()));
        frame.save_dir(&d).map_err(|e| failed(&e))?;
        if let Some(vertices) = cloth {
            write_cloth(&d, &vertices).map_err(|e| failed(&e))?;
        }
        self.last = Some(content);
        Ok(())
    }
}

/// A frame directory, re-read for every grounding.
pub struct DirFrames {
    dir: PathBuf,
    next_id: u64,
    keeper: Keeper,
}

impl DirFrames {
    /// Check the directory holds a complete RGB-D frame now, so a bad one fails before any
    /// motion.
    pub fn open(dir: PathBuf, keep_in: Option<PathBuf>) -> Result<Self, agdo_core::FrameReadError> {
        Frame::load_dir(&dir, 0, true)?;
        Ok(Self { dir, next_id: 0, keeper: Keeper::new(keep_in) })
    }
}

impl FrameSource for DirFrames {
    fn next_frame(&mut self, _request: &FrameRequest) -> Result<Frame, FrameError> {
        let frame = Frame::load_dir(&self.dir, self.next_id, true).map_err(|e| FrameError(e.to_string()))?;
        self.next_id += 1;
        self.keeper.keep(&frame)?;
        Ok(frame)
    }
}

/// Recorded frames of a run directory (`frames/<id>/`): frame k is the stored frame with the
/// largest id not above k, as it was when recorded.
pub struct RecordedFrames {
    dirs: Vec<(u64, PathBuf)>,
    next: u64,
    keeper: Keeper,
}

impl RecordedFrames {
    pub fn open(run_dir: &std::path::Path, keep_in: Option<PathBuf>) -> std::io::Result<Self> {
        let mut dirs: Vec<(u64, PathBuf)> = std::fs::read_dir(run_dir.join("frames"))?
            .filter_map(|e| e.ok())
            .filter_map(|e| e.file_name().to_str().and_then(|n| n.parse::<u64>().ok()).map(|id| (id, e.path())))
            .collect();
        dirs.sort();
        Ok(Self { dirs, next: 0, keeper: Keeper::new(keep_in) })
    }
}

impl FrameSource for RecordedFrames {
    fn next_frame(&mut self, _request: &FrameRequest) -> Result<Frame, FrameError> {
        let id = self.next;
        let (_, dir) = self
            .dirs
            .iter()
            .rev()
            .find(|(k, _)| *k <= id)
            .ok_or_else(|| FrameError(format!("the run directory holds no frame for id {id}")))?;
        self.next += 1;
        let frame = Frame::load_dir(dir, id, true).map_err(|e| FrameError(e.to_string()))?;
        self.keeper.keep(&frame)?;
        Ok(frame)
    }
}

/// How long after the arms stopped a real camera's frame may show the cloth at rest.
pub const SETTLE_DWELL_MS: u64 = 500;
/// How long to wait for a fresh frame by default: the simulated cell can be slower than real
/// time while a fold settles.
pub const FRESH_FRAME_TIMEOUT: Duration = Duration::from_secs(60);

/// The newest RGB-D message on a Zenoh key.
pub struct CameraFrames {
    rt: tokio::runtime::Runtime,
    subscriber: agdo_robots::camera::FrameSubscriber,
    _session: Option<zenoh::Session>,
    next_id: u64,
    keeper: Keeper,
    timeout: Duration,
    last: Option<Capture>,
}

impl CameraFrames {
    pub fn open(key: &str, settings: Option<&std::path::Path>, keep_in: Option<PathBuf>) -> anyhow::Result<Self> {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
        let config = match settings {
            Some(p) => agdo_robots::Settings::load(p)?.to_zenoh(agdo_robots::Role::Planner)?,
            None => zenoh::Config::default(),
        };
        let (session, subscriber) = rt.block_on(async {
            let session = agdo_robots::config::open(config).await?;
            let sub = agdo_robots::camera::FrameSubscriber::declare(&session, key).await?;
            anyhow::Ok((session, sub))
        })?;
        Ok(Self {
            rt,
            subscriber,
            _session: Some(session),
            next_id: 0,
            keeper: Keeper::new(keep_in),
            timeout: Duration::from_secs(5),
            last: None,
        })
    }

    /// Frames from `key` on a session of the caller's (the simulated cell's loopback pair).
    pub fn on_session(session: &zenoh::Session, key: &str, keep_in: Option<PathBuf>) -> anyhow::Result<Self> {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
        let subscriber = rt.block_on(agdo_robots::camera::FrameSubscriber::declare(session, key))?;
        Ok(Self {
            rt,
            subscriber,
            _session: None,
            next_id: 0,
            keeper: Keeper::new(keep_in),
            timeout: Duration::from_secs(30),
            last: None,
        })
    }
}

impl FrameSource for CameraFrames {
    fn next_frame(&mut self, request: &FrameRequest) -> Result<Frame, FrameError> {
        let started = std::time::Instant::now();
        // Before any motion a frame needs only to show the scene at rest.
        let (not_before_ms, dwell_ms, timeout) = match request.not_before_ms {
            Some(t) => (t, SETTLE_DWELL_MS, request.timeout.unwrap_or(FRESH_FRAME_TIMEOUT)),
            None => (0, 0, request.timeout.unwrap_or(self.timeout)),
        };
        let fresh = agdo_robots::camera::Freshness { not_before_ms, dwell_ms };
        let (header, mut frame) =
            self.rt.block_on(self.subscriber.fresh_frame(fresh, timeout)).map_err(|e| FrameError(e.to_string()))?;
        let cloth = header.scene.as_ref().and_then(|s| s.cloth_vertices());
        let header = Some(header);
        self.last = Some(Capture {
            stamp_ms: header.as_ref().map(|h| h.stamp_ms),
            settled: header.as_ref().and_then(|h| h.scene.as_ref().map(|s| s.settled)),
            arms_still: header.as_ref().and_then(|h| h.scene.as_ref().map(|s| s.arms_still)),
            waited_ms: (started.elapsed().as_secs_f64() * 1e4).round() / 10.0,
        });
        frame.id = self.next_id;
        self.next_id += 1;
        if frame.depth.is_none() || frame.intrinsics.is_none() {
            return Err(FrameError("camera frame without depth or intrinsics".into()));
        }
        self.keeper.keep_with_cloth(&frame, cloth)?;
        Ok(frame)
    }

    fn last_capture(&self) -> Option<Capture> {
        self.last
    }
}

/// The simulated cell's camera on its one clock: a wait for a fresh frame ticks the cell
/// (arms and world) until the world has published a settled frame taken after the last motion
/// ended, then takes that frame from the camera key as [`CameraFrames`] does. The timeout is
/// simulated time.
pub struct LockstepFrames {
    camera: CameraFrames,
    clock: super::link::LockstepHandle,
}

impl LockstepFrames {
    pub fn new(camera: CameraFrames, clock: super::link::LockstepHandle) -> Self {
        Self { camera, clock }
    }
}

impl FrameSource for LockstepFrames {
    fn next_frame(&mut self, request: &FrameRequest) -> Result<Frame, FrameError> {
        if let Some(not_before_ms) = request.not_before_ms {
            let limit = request.timeout.unwrap_or(FRESH_FRAME_TIMEOUT);
            self.clock.run_until_frame(not_before_ms, limit).map_err(|e| {
                FrameError(format!("no frame taken after the last motion ended at {not_before_ms}: {e}"))
            })?;
        }
        self.camera.next_frame(request)
    }

    fn last_capture(&self) -> Option<Capture> {
        self.camera.last_capture()
    }
}
