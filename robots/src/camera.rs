//! RGB-D frames over Zenoh (message format `agdo.rgbd/1`, documented in
//! `robots/camera/README.md`): depth-aligned 8-bit RGB, 16-bit depth in millimetres and the
//! colour intrinsics of an Intel RealSense D435i, as the camera node publishes them. Here are
//! the encoder and decoder, a file-backed publisher that serves a frame directory in the same
//! format (tests, machines without a camera), and a subscriber that turns the newest message
//! into an `agdo_core::Frame`.

use agdo_core::{DepthImage, Frame, Intrinsics};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Session;
use zenoh::bytes::Encoding;

/// Schema id of RGB-D frame messages.
pub const RGBD_SCHEMA: &str = "agdo.rgbd/1";
/// First four bytes of every message.
pub const MAGIC: &[u8; 4] = b"RGBD";
/// Largest image side accepted (pixels).
pub const MAX_SIDE: u32 = 8192;
/// Largest JSON header accepted (bytes); a real one is about 300.
pub const MAX_HEADER_BYTES: usize = 64 << 10;

/// Why a frame message could not be built, read or received.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("RGB-D message: {0}")]
    Format(String),
    #[error("frame has no {0}; an RGB-D message needs depth and intrinsics")]
    Incomplete(&'static str),
    #[error(transparent)]
    Read(#[from] agdo_core::FrameReadError),
    #[error("zenoh {what}: {reason}")]
    Zenoh { what: String, reason: String },
    #[error("no frame on `{key}` within {timeout_ms} ms")]
    NoFrame { key: String, timeout_ms: u64 },
    #[error(
        "no frame on `{key}` taken after the last motion ended (at {not_before_ms}) with the scene at rest within {timeout_ms} ms; newest: {newest}"
    )]
    NotFresh { key: String, not_before_ms: u64, timeout_ms: u64, newest: String },
    #[error("the simulated cell on `{key}` stopped: {reason}")]
    WorldFailed { key: String, reason: String },
}

/// What a frame must be to be grounded on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Freshness {
    /// Taken after this (Unix ms) ...
    pub not_before_ms: u64,
    /// ... and this much later still when the camera cannot tell whether the scene is at rest
    /// (a real camera): time for the cloth to settle after the arms stopped.
    pub dwell_ms: u64,
}

/// The JSON header of a message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RgbdHeader {
    pub schema: String,
    pub seq: u64,
    pub stamp_ms: u64,
    pub width: u32,
    pub height: u32,
    /// Colour intrinsics; depth is aligned to the colour image.
    pub intrinsics: Intrinsics,
    /// Metres per depth unit (0.001 on D400).
    pub depth_unit_m: f64,
    /// Pixel layout of the colour block: `rgb8`.
    pub rgb_format: String,
    /// Pixel layout of the depth block: `z16le`.
    pub depth_format: String,
    /// What a simulated cell knows about the moment of capture (absent from a real camera).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scene: Option<SceneFlags>,
}

/// The state of a simulated scene when a frame was rendered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneFlags {
    /// The cloth's fastest vertex was below the settling speed and nothing held it.
    pub settled: bool,
    /// The mirrored arms had caught up with their reports and were not moving.
    pub arms_still: bool,
    /// Speed of the fastest cloth vertex (m/s).
    #[serde(default)]
    pub max_speed_mps: f64,
    /// Simulated time of the world (s).
    #[serde(default)]
    pub sim_time_s: f64,
    /// Why the world stopped simulating, if it did.
    #[serde(default)]
    pub error: Option<String>,
    /// Every cloth vertex as rendered, world frame, tenths of a millimetre (the source of the
    /// cell's ground truth, `agdo_core::world::labels`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cloth_vertices_dmm: Option<Vec<[i64; 3]>>,
}

impl SceneFlags {
    /// The cloth's vertices as rendered, metres, if the world sent them.
    pub fn cloth_vertices(&self) -> Option<Vec<[f64; 3]>> {
        self.cloth_vertices_dmm.as_ref().map(|v| v.iter().map(|p| p.map(|c| c as f64 * 1e-4)).collect())
    }
}

/// The Zenoh encoding of frame messages.
pub fn encoding() -> Encoding {
    Encoding::APPLICATION_OCTET_STREAM.with_schema(RGBD_SCHEMA)
}

/// Encode a frame with depth and intrinsics: `RGBD`, u32 LE header length, JSON header,
/// RGB8 rows, then u16 LE depth rows in millimetres (0 = no data).
pub fn encode_frame(frame: &Frame, seq: u64, stamp_ms: u64) -> Result<Vec<u8>, CameraError> {
    let depth = frame.depth.as_ref().ok_or(CameraError::Incomplete("depth image"))?;
    let intrinsics = frame.intrinsics.ok_or(CameraError::Incomplete("intrinsics"))?;
    let (width, height) = frame.rgb.dimensions();
    if (depth.width, depth.height) != (width, height) {
        return Err(CameraError::Format(format!(
            "depth {}x{} is not aligned to colour {width}x{height}",
            depth.width, depth.height
        )));
    }
    let header = RgbdHeader {
        schema: RGBD_SCHEMA.into(),
        seq,
        stamp_ms,
        width,
        height,
        intrinsics,
        depth_unit_m: 0.001,
        rgb_format: "rgb8".into(),
        depth_format: "z16le".into(),
        scene: None,
    };
    let json = serde_json::to_vec(&header).map_err(|e| CameraError::Format(e.to_string()))?;
    let mut out = Vec::with_capacity(8 + json.len() + frame.rgb.as_raw().len() + depth.data.len() * 2);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(frame.rgb.as_raw());
    for mm in depth.to_millimetres() {
        out.extend_from_slice(&mm.to_le_bytes());
    }
    Ok(out)
}

/// Decode a message into its header and an `agdo_core::Frame` with the given id.
pub fn decode_frame(bytes: &[u8], id: u64) -> Result<(RgbdHeader, Frame), CameraError> {
    let bad = |m: String| CameraError::Format(m);
    if bytes.len() < 8 || &bytes[..4] != MAGIC {
        return Err(bad("does not start with the `RGBD` magic".into()));
    }
    let header_len = u32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]) as usize;
    let body = &bytes[8..];
    if header_len > MAX_HEADER_BYTES {
        return Err(bad(format!("header length {header_len} above the {MAX_HEADER_BYTES} accepted")));
    }
    if header_len > body.len() {
        return Err(bad(format!("header length {header_len} exceeds the message ({} bytes)", bytes.len())));
    }
    let header: RgbdHeader =
        serde_json::from_slice(&body[..header_len]).map_err(|e| bad(format!("bad header: {e}")))?;
    if header.schema != RGBD_SCHEMA || header.rgb_format != "rgb8" || header.depth_format != "z16le" {
        return Err(bad(format!(
            "unsupported schema/format {} {} {} (expected {RGBD_SCHEMA} rgb8 z16le)",
            header.schema, header.rgb_format, header.depth_format
        )));
    }
    let (w, h) = (header.width, header.height);
    if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
        return Err(bad(format!("image size {w}x{h} outside 1..={MAX_SIDE}")));
    }
    if (header.intrinsics.width, header.intrinsics.height) != (w, h) {
        return Err(bad(format!(
            "intrinsics are for {}x{} but the image is {w}x{h}",
            header.intrinsics.width, header.intrinsics.height
        )));
    }
    let intr_text = serde_json::to_string(&header.intrinsics).map_err(|e| bad(e.to_string()))?;
    agdo_core::inputs::parse_intrinsics(&intr_text).map_err(bad)?;
    if !(header.depth_unit_m.is_finite() && header.depth_unit_m > 0.0 && header.depth_unit_m < 1.0) {
        return Err(bad(format!("depth unit {} m is not plausible", header.depth_unit_m)));
    }
    let pixels = w as usize * h as usize;
    let data = &body[header_len..];
    if data.len() != pixels * 5 {
        return Err(bad(format!("{w}x{h} needs {} bytes of pixels, got {}", pixels * 5, data.len())));
    }
    let (rgb_bytes, depth_bytes) = data.split_at(pixels * 3);
    let rgb = image::RgbImage::from_raw(w, h, rgb_bytes.to_vec()).ok_or_else(|| bad("colour block size".into()))?;
    // Divide by units per metre (1000 on D400) so millimetres read exactly as Frame::load_dir reads them.
    let per_metre = (1.0 / header.depth_unit_m) as f32;
    let metres: Vec<f32> =
        depth_bytes.chunks_exact(2).map(|c| f32::from(u16::from_le_bytes([c[0], c[1]])) / per_metre).collect();
    let depth = DepthImage::new(w, h, metres).ok_or_else(|| bad("depth block size".into()))?;
    let frame = Frame { id, rgb, depth: Some(depth), intrinsics: Some(header.intrinsics) };
    Ok((header, frame))
}

fn zerr(what: &str) -> impl FnOnce(zenoh::Error) -> CameraError + '_ {
    move |e| CameraError::Zenoh { what: what.to_string(), reason: e.to_string() }
}

/// Publishes a frame directory (`Frame::load_dir`) on a key at a fixed rate.
pub struct FileFramePublisher {
    stop: tokio::sync::watch::Sender<bool>,
    task: tokio::task::JoinHandle<()>,
}

impl FileFramePublisher {
    /// Load `dir` once and publish it every `1 / rate_hz` seconds until stopped.
    pub async fn spawn(session: &Session, key: &str, dir: &Path, rate_hz: f64) -> Result<Self, CameraError> {
        if !(rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= 100.0) {
            return Err(CameraError::Format(format!("publish rate {rate_hz} Hz outside (0, 100]")));
        }
        let frame = Frame::load_dir(dir, 0, true)?;
        encode_frame(&frame, 0, 0)?;
        let publisher =
            session.declare_publisher(key.to_string()).encoding(encoding()).await.map_err(zerr("frame publisher"))?;
        let (stop, mut stopped) = tokio::sync::watch::channel(false);
        let period = Duration::from_secs_f64(1.0 / rate_hz);
        let task = tokio::spawn(async move {
            let mut ticker = tokio::time::interval(period);
            let mut seq = 0u64;
            loop {
                tokio::select! {
                    _ = ticker.tick() => {}
                    _ = stopped.changed() => break,
                }
                seq += 1;
                match encode_frame(&frame, seq, crate::plane::now_ms()) {
                    Ok(bytes) => {
                        if let Err(e) = publisher.put(bytes).await {
                            tracing::warn!(error = %e, "frame publish failed");
                        }
                    }
                    Err(e) => tracing::warn!(error = %e, "frame encode failed"),
                }
            }
        });
        Ok(Self { stop, task })
    }

    /// Stop publishing.
    pub async fn stop(self) {
        let _ = self.stop.send(true);
        let _ = self.task.await;
    }
}

type Latest = Arc<Mutex<Option<(Result<(RgbdHeader, Frame), String>, Instant)>>>;

/// Keeps the newest frame message of a key.
pub struct FrameSubscriber {
    key: String,
    latest: Latest,
    arrived: tokio::sync::watch::Receiver<u64>,
    next_id: std::sync::atomic::AtomicU64,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl FrameSubscriber {
    pub async fn declare(session: &Session, key: &str) -> Result<Self, CameraError> {
        let latest: Latest = Arc::default();
        let slot = latest.clone();
        let (tx, arrived) = tokio::sync::watch::channel(0u64);
        let sub = session
            .declare_subscriber(key.to_string())
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                let decoded = decode_frame(&bytes, 0).map_err(|e| e.to_string());
                if let Ok(mut s) = slot.lock() {
                    *s = Some((decoded, Instant::now()));
                }
                tx.send_modify(|n| *n += 1);
            })
            .await
            .map_err(zerr("frame subscriber"))?;
        Ok(Self { key: key.to_string(), latest, arrived, next_id: 1.into(), _sub: sub })
    }

    /// The newest frame that meets `fresh`: stamped after the motion (plus the dwell when the
    /// message does not say whether the scene was at rest), and from a simulated cell only
    /// with the cloth settled and the arms still. Waits up to `timeout`; returns the header too.
    pub async fn fresh_frame(&self, fresh: Freshness, timeout: Duration) -> Result<(RgbdHeader, Frame), CameraError> {
        let deadline = tokio::time::Instant::now() + timeout;
        let mut arrived = self.arrived.clone();
        let mut newest = "none".to_string();
        loop {
            let latest = self.latest.lock().ok().and_then(|s| s.as_ref().map(|(r, _)| r.clone()));
            match latest {
                Some(Ok((header, mut frame))) => {
                    let ok = match &header.scene {
                        Some(flags) => {
                            if let Some(reason) = &flags.error {
                                return Err(CameraError::WorldFailed { key: self.key.clone(), reason: reason.clone() });
                            }
                            header.stamp_ms > fresh.not_before_ms && flags.settled && flags.arms_still
                        }
                        None => header.stamp_ms > fresh.not_before_ms.saturating_add(fresh.dwell_ms),
                    };
                    if ok {
                        frame.id = self.next_id.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        return Ok((header, frame));
                    }
                    newest = match &header.scene {
                        Some(f) => format!(
                            "seq {} stamped {} (settled {}, arms still {}, fastest cloth vertex {:.3} m/s)",
                            header.seq, header.stamp_ms, f.settled, f.arms_still, f.max_speed_mps
                        ),
                        None => format!("seq {} stamped {}", header.seq, header.stamp_ms),
                    };
                }
                Some(Err(reason)) => newest = format!("unreadable ({reason})"),
                None => {}
            }
            let not_fresh = |newest| CameraError::NotFresh {
                key: self.key.clone(),
                not_before_ms: fresh.not_before_ms,
                timeout_ms: timeout.as_millis() as u64,
                newest,
            };
            match tokio::time::timeout_at(deadline, arrived.changed()).await {
                Ok(Ok(())) => {}
                Ok(Err(_)) => return Err(not_fresh(format!("{newest}; the subscription closed"))),
                Err(_) => return Err(not_fresh(newest)),
            }
        }
    }

    /// The newest frame, waiting up to `timeout` for the first one; ids count up per call.
    pub async fn latest_frame(&self, timeout: Duration) -> Result<Frame, CameraError> {
        let mut arrived = self.arrived.clone();
        let wait = arrived.wait_for(|n| *n > 0);
        if tokio::time::timeout(timeout, wait).await.is_err() {
            return Err(CameraError::NoFrame { key: self.key.clone(), timeout_ms: timeout.as_millis() as u64 });
        }
        let newest = self.latest.lock().ok().and_then(|s| s.as_ref().map(|(r, _)| r.clone()));
        match newest {
            Some(Ok((_, mut frame))) => {
                frame.id = self.next_id.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                Ok(frame)
            }
            Some(Err(reason)) => Err(CameraError::Format(format!("newest message on `{}`: {reason}", self.key))),
            None => Err(CameraError::NoFrame { key: self.key.clone(), timeout_ms: timeout.as_millis() as u64 }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> Frame {
        let rgb = image::RgbImage::from_fn(4, 3, |x, y| image::Rgb([x as u8 * 10, y as u8 * 20, 7]));
        let depth = DepthImage::from_millimetres(4, 3, &[0, 500, 1000, 1500, 2, 3, 4, 5, 6, 7, 8, 65535]).unwrap();
        let intrinsics = Intrinsics { width: 4, height: 3, fx: 600.0, fy: 601.0, ppx: 2.0, ppy: 1.5 };
        Frame { id: 0, rgb, depth: Some(depth), intrinsics: Some(intrinsics) }
    }

    #[test]
    fn frame_round_trips_through_the_message() {
        let f = frame();
        let bytes = encode_frame(&f, 3, 99).unwrap();
        assert_eq!(&bytes[..4], MAGIC);
        let (header, back) = decode_frame(&bytes, 5).unwrap();
        assert_eq!((header.seq, header.stamp_ms), (3, 99));
        assert_eq!(back.id, 5);
        assert_eq!(back.rgb, f.rgb);
        assert_eq!(back.intrinsics, f.intrinsics);
        let d = back.depth.unwrap();
        assert_eq!(d.at(1, 0), Some(0.5));
        assert_eq!(d.at(0, 0), None);
        assert!((d.at(3, 2).unwrap() - 65.535).abs() < 1e-3);
    }

    #[test]
    fn damaged_messages_are_refused() {
        let bytes = encode_frame(&frame(), 1, 1).unwrap();
        assert!(decode_frame(&bytes[..bytes.len() - 1], 0).is_err());
        assert!(decode_frame(b"JPEG....", 0).is_err());
        let mut huge = bytes.clone();
        huge[4..8].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode_frame(&huge, 0).is_err());
        let mut f = frame();
        f.intrinsics = f.intrinsics.map(|i| Intrinsics { fx: -600.0, ..i });
        let bad_focal = encode_frame(&f, 0, 0).unwrap();
        assert!(decode_frame(&bad_focal, 0).unwrap_err().to_string().contains("focal"));
        let mut f = frame();
        f.intrinsics = None;
        assert!(matches!(encode_frame(&f, 0, 0), Err(CameraError::Incomplete("intrinsics"))));
    }
}
