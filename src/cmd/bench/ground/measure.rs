//! The measuring side of `agdo bench ground`: the benchmark frames, the matmul peak, and the
//! child process that loads one precision and times its steps. Each precision runs in a
//! process of its own so that its load time and peak RSS (getrusage) are its own.

use agdo_core::{Affordance, Frame, PluginConfig, Precision};
use agdo_plugins::learned::LearnedPlugin;
use agdo_plugins::models::{ModelKind, StageTimes};
use agdo_plugins::tch::{Device, Kind, Tensor};
use anyhow::{Context, Result, anyhow, bail};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Instant;

/// Size of the benchmark frames (a D435i colour frame).
pub const FRAME_WIDTH: u32 = 640;
pub const FRAME_HEIGHT: u32 = 480;
/// Name of the frame tensor (F, H, W, 3) u8 in the frames file.
pub const FRAMES_TENSOR: &str = "frames";
/// Name of the raw heatmaps (K, 224, 224) of frame 0 in a parity file.
pub const RAW_TENSOR: &str = "raw";

/// What a child measured for one precision.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ChildReport {
    pub precision: Precision,
    pub load_ms: f64,
    pub peak_rss_mb: f64,
    /// The first step after loading (page faults of mapped weights, kernel set-up).
    pub first_step_ms: f64,
    pub cases: Vec<ChildCase>,
}

/// The steps of one prompt count.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ChildCase {
    pub prompts: usize,
    pub step_ms: Vec<f64>,
    /// Median of each stage over the steps.
    pub stages_ms: StageTimes,
}

/// Median and 90th percentile (nearest rank) of `values`.
pub fn median_p90(values: &[f64]) -> (f64, f64) {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let rank = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    let median = if v.len() % 2 == 1 { v[v.len() / 2] } else { (v[v.len() / 2 - 1] + v[v.len() / 2]) / 2.0 };
    (median, rank(0.9))
}

/// Frame `index`: smooth colour bands that move with the index, and per-pixel noise.
pub fn frame_pixels(index: u64) -> image::RgbImage {
    let phase = index as f32 * 0.7;
    image::RgbImage::from_fn(FRAME_WIDTH, FRAME_HEIGHT, |x, y| {
        let (fx, fy) = (x as f32, y as f32);
        let mut h = (u64::from(x) << 32 | u64::from(y)) ^ index.wrapping_mul(0x9e37_79b9_7f4a_7c15);
        h = (h ^ (h >> 31)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        let noise = ((h >> 40) & 0x1f) as f32 - 16.0;
        let c = |v: f32| (v + noise).clamp(0.0, 255.0) as u8;
        image::Rgb([
            c(127.0 + 100.0 * (fx / 37.0 + phase).sin()),
            c(127.0 + 100.0 * (fy / 29.0 - phase).cos()),
            c(127.0 + 80.0 * ((fx + fy) / 53.0 + phase).sin()),
        ])
    })
}

/// Write `count` benchmark frames to `path` as one (F, H, W, 3) u8 tensor.
pub fn write_frames(path: &Path, count: usize) -> Result<()> {
    let mut bytes = Vec::with_capacity(count * (FRAME_WIDTH * FRAME_HEIGHT * 3) as usize);
    for i in 0..count {
        bytes.extend_from_slice(frame_pixels(i as u64).as_raw());
    }
    let shape = [count as i64, i64::from(FRAME_HEIGHT), i64::from(FRAME_WIDTH), 3];
    let t = Tensor::f_from_data_size(&bytes, &shape, Kind::Uint8)?;
    Tensor::write_safetensors(&[(FRAMES_TENSOR, &t)], path).with_context(|| format!("writing {}", path.display()))
}

fn read_frames(path: &Path) -> Result<Vec<image::RgbImage>> {
    let tensors = Tensor::read_safetensors(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, t) = tensors
        .into_iter()
        .find(|(n, _)| n == FRAMES_TENSOR)
        .ok_or_else(|| anyhow!("{}: no `{FRAMES_TENSOR}` tensor", path.display()))?;
    let size = t.size();
    let [count, h, w, 3] = size[..] else { bail!("{}: frames of shape {size:?}", path.display()) };
    let n = (h * w * 3) as usize;
    (0..count)
        .map(|i| {
            let mut data = vec![0u8; n];
            t.f_get(i)?.f_contiguous()?.f_copy_data(&mut data, n)?;
            image::RgbImage::from_raw(w as u32, h as u32, data).ok_or_else(|| anyhow!("frame {i} has the wrong size"))
        })
        .collect()
}

/// The best matrix-product throughput measured in one precision.
#[derive(Debug, Clone, Serialize)]
pub struct Peak {
    pub gflops: f64,
    /// The product that reached it, e.g. `matmul 2048x2048x2048` or `linear 1024x768x3072`.
    pub probe: String,
    /// Every probe timed: (name, GFLOP/s); a probe left out was too slow to be worth timing.
    pub probes: Vec<(String, f64)>,
}

/// Matrix products the peak is taken over: plain square products (`matmul`, libtorch's `mm`)
/// and the ViT-B layer shapes as `linear` (bias and all, `addmm`), since libtorch may route
/// them to different kernels: without native bf16, a bf16 `mm` falls back to a scalar loop
/// while a bf16 `linear` goes to oneDNN's emulation.
const PROBES: [(&str, i64, i64, i64); 5] = [
    ("linear", 1024, 768, 3072),
    ("linear", 1024, 3072, 768),
    ("matmul", 512, 512, 512),
    ("matmul", 1024, 1024, 1024),
    ("matmul", 2048, 2048, 2048),
];

/// Best throughput of the probe products in `kind`, in GFLOP/s: each probe timed up to 8
/// times within about a second; one whose first run suggests more than 3 s a run (a scalar
/// fallback on a CPU without native support) is left out after the one run.
pub fn matmul_peak(kind: Kind) -> Result<Peak> {
    let mut probes = Vec::new();
    let mut slow_seconds_per_gflop = 0.0f64;
    for (op, m, k, n) in PROBES {
        let gflop = 2.0 * (m * k * n) as f64 * 1e-9;
        if slow_seconds_per_gflop * gflop > 3.0 {
            continue;
        }
        let a = Tensor::f_randn([m, k], (Kind::Float, Device::Cpu))?.f_to_kind(kind)?;
        let b = Tensor::f_randn([k, n], (Kind::Float, Device::Cpu))?.f_to_kind(kind)?;
        let (w, bias) = (b.f_transpose(0, 1)?.f_contiguous()?, Tensor::f_zeros([n], (kind, Device::Cpu))?);
        let run = || -> Result<f64> {
            let started = Instant::now();
            let c = if op == "linear" { a.f_linear(&w, Some(&bias))? } else { a.f_matmul(&b)? };
            drop(c);
            Ok(started.elapsed().as_secs_f64())
        };
        let first = run()?;
        if op == "matmul" {
            slow_seconds_per_gflop = slow_seconds_per_gflop.max(first / gflop);
        }
        let mut best = first;
        let repeats = ((1.0 / first.max(1e-6)) as usize).clamp(1, 8);
        if first < 3.0 {
            for _ in 0..repeats {
                best = best.min(run()?);
            }
        }
        probes.push((format!("{op} {m}x{k}x{n}"), gflop / best));
    }
    let (probe, gflops) =
        probes.iter().cloned().fold((String::new(), 0.0), |acc, (p, g)| if g > acc.1 { (p, g) } else { acc });
    if gflops <= 0.0 {
        bail!("no matrix product could be timed in {kind:?}");
    }
    Ok(Peak { gflops, probe, probes })
}

/// Peak resident set size of this process in MB (getrusage).
pub fn peak_rss_mb() -> Result<f64> {
    let usage = nix::sys::resource::getrusage(nix::sys::resource::UsageWho::RUSAGE_SELF)?;
    Ok(usage.max_rss() as f64 / 1024.0)
}

/// The prompts of a case with `count` prompts: from `grasp_sleeve` on, round the vocabulary.
pub fn case_prompts(vocabulary: &[Affordance], count: usize) -> Vec<Affordance> {
    let start = vocabulary.iter().position(|a| a.as_str() == "grasp_sleeve").unwrap_or(0);
    (0..count.min(vocabulary.len())).map(|i| vocabulary[(start + i) % vocabulary.len()].clone()).collect()
}

/// What the child is asked to do.
pub struct ChildPlan<'a> {
    pub kind: ModelKind,
    pub weights: &'a Path,
    pub precision: Precision,
    pub frames: &'a Path,
    pub prompts: &'a [usize],
    pub steps: usize,
    pub warmup: usize,
    pub no_oekfm: bool,
    pub oekfm_input: Option<&'a str>,
    pub heatmaps_out: Option<&'a Path>,
}

/// Load one precision and time its steps: every step grounds a new frame (new id and
/// pixels), so the visual stage runs each time.
pub fn run_child(plan: &ChildPlan<'_>) -> Result<ChildReport> {
    let frames = read_frames(plan.frames)?;
    if frames.len() < 2 {
        bail!("the benchmark needs at least 2 frames");
    }
    let mut cfg = PluginConfig {
        weights: Some(plan.weights.to_owned()),
        precision: plan.precision.into(),
        no_oekfm: plan.no_oekfm,
        ..Default::default()
    };
    if let Some(mode) = plan.oekfm_input {
        cfg.options.insert("oekfm_input".into(), mode.to_owned());
    }
    let started = Instant::now();
    let plugin = LearnedPlugin::from_config(plan.kind, &cfg)?;
    let load_ms = started.elapsed().as_secs_f64() * 1e3;
    let vocabulary = agdo_core::GroundingPlugin::vocabulary(&plugin).to_vec();

    let mut id = 0u64;
    let mut next_frame = || {
        id += 1;
        Frame::rgb_only(id, frames[id as usize % frames.len()].clone())
    };
    // First step: frame 0, every prompt, raw maps kept for the parity check.
    let first = Frame::rgb_only(0, frames[0].clone());
    let started = Instant::now();
    let staged = plugin.ground_stages(&first, &vocabulary)?;
    let first_step_ms = started.elapsed().as_secs_f64() * 1e3;
    if let Some(path) = plan.heatmaps_out {
        let data: Vec<f32> = staged.iter().flat_map(|g| g.raw.data().iter().copied()).collect();
        let (h, w) = (staged[0].raw.height() as i64, staged[0].raw.width() as i64);
        let t = Tensor::f_from_slice(&data)?.f_reshape([staged.len() as i64, h, w])?;
        Tensor::write_safetensors(&[(RAW_TENSOR, &t)], path)?;
    }
    let mut cases = Vec::new();
    for &count in plan.prompts {
        let prompts = case_prompts(&vocabulary, count);
        for _ in 0..plan.warmup {
            agdo_core::GroundingPlugin::ground(&plugin, &next_frame(), &prompts)?;
        }
        let mut step_ms = Vec::with_capacity(plan.steps);
        let mut stages = Vec::with_capacity(plan.steps);
        for _ in 0..plan.steps {
            let frame = next_frame();
            let started = Instant::now();
            agdo_core::GroundingPlugin::ground(&plugin, &frame, &prompts)?;
            step_ms.push(started.elapsed().as_secs_f64() * 1e3);
            stages.push(plugin.last_stage_times().unwrap_or_default());
        }
        let med = |f: fn(&StageTimes) -> f64| median_p90(&stages.iter().map(f).collect::<Vec<_>>()).0;
        let stages_ms = StageTimes {
            preprocess: med(|s| s.preprocess),
            backbone: med(|s| s.backbone),
            merge: med(|s| s.merge),
            defosem: med(|s| s.defosem),
            orb: med(|s| s.orb),
            text: med(|s| s.text),
            decoder: med(|s| s.decoder),
            head: med(|s| s.head),
            oekfm: med(|s| s.oekfm),
            output: med(|s| s.output),
        };
        cases.push(ChildCase { prompts: prompts.len(), step_ms, stages_ms });
    }
    Ok(ChildReport { precision: plan.precision, load_ms, peak_rss_mb: peak_rss_mb()?, first_step_ms, cases })
}

/// Raw maps (K, H, W) of a parity file as one flat vector per channel.
pub fn read_raw(path: &Path) -> Result<Vec<agdo_core::Heatmap>> {
    let tensors = Tensor::read_safetensors(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, t) = tensors
        .into_iter()
        .find(|(n, _)| n == RAW_TENSOR)
        .ok_or_else(|| anyhow!("{}: no `{RAW_TENSOR}` tensor", path.display()))?;
    let size = t.size();
    let [k, h, w] = size[..] else { bail!("{}: maps of shape {size:?}", path.display()) };
    let t = t.f_to_kind(Kind::Float)?;
    (0..k)
        .map(|i| {
            let n = (h * w) as usize;
            let mut data = vec![0f32; n];
            t.f_get(i)?.f_contiguous()?.f_copy_data(&mut data, n)?;
            Ok(agdo_core::Heatmap::new(w as usize, h as usize, data)?)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_and_p90_by_nearest_rank() {
        let v: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(median_p90(&v), (5.5, 9.0));
        assert_eq!(median_p90(&[3.0, 1.0, 2.0]), (2.0, 3.0));
    }

    #[test]
    fn frames_differ_from_each_other() {
        assert_ne!(frame_pixels(1), frame_pixels(2));
        assert_eq!(frame_pixels(3), frame_pixels(3));
    }
}
