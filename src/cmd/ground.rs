//! `agdo ground`: ask a grounding plugin (OS-AGDO, OOAL, ...) where affordances apply on one
//! photo. Prints the peak and strength of each heatmap; `--raw-out` writes the 224x224 float32
//! map (after OEKFM unless `--no-oekfm`, before any min-max normalisation) as `.npy`, and
//! `--overlay` the photo with the map in a colour map and the peak marked. With several
//! prompts each file gets the prompt in its name.

use agdo_core::{Affordance, Frame, Heatmap, PluginConfig, PrecisionChoice};
use agdo_plugins::models::{ModelKind, OekfmInput};
use anyhow::{Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Args)]
pub struct GroundArgs {
    /// Grounding plugin (os-agdo, ooal, ...).
    #[arg(long)]
    pub plugin: String,
    /// Weight file of a learned plugin (safetensors).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Colour photo (PNG or JPEG); resized to 224x224 for the model unless it already is.
    #[arg(long)]
    pub image: PathBuf,
    /// Affordance to ground, e.g. grasp_sleeve; repeat for several.
    #[arg(long = "prompt", required = true, value_name = "AFFORDANCE")]
    pub prompts: Vec<String>,
    /// Write the raw 224x224 float32 heatmap here (.npy).
    #[arg(long, value_name = "FILE.npy")]
    pub raw_out: Option<PathBuf>,
    /// Write the photo with the heatmap overlaid and the peak marked here (.png).
    #[arg(long, value_name = "FILE.png")]
    pub overlay: Option<PathBuf>,
    /// Skip the OEKFM keypoint refinement (OS-AGDO).
    #[arg(long)]
    pub no_oekfm: bool,
    /// What ORB looks at in OEKFM (OS-AGDO): photo, or released (the normalised input times
    /// 255 cast to uint8, as the released code did).
    #[arg(long, default_value = "photo")]
    pub oekfm_input: OekfmInput,
    /// Numeric precision: auto (bf16 where the CPU has native bf16 matrix support, AMX or
    /// AVX512_BF16, else fp32), fp32 or bf16.
    #[arg(long, default_value = "auto")]
    pub precision: PrecisionChoice,
    /// Compute device: cpu, cuda or cuda:N.
    #[arg(long)]
    pub device: Option<String>,
    /// Plugin-specific setting `key=value` (e.g. `key=lab/ground` and `connect=tcp/host:7450`
    /// for the `remote` plugin); repeatable.
    #[arg(long = "plugin-option", value_name = "KEY=VALUE", value_parser = super::organize::parse_option)]
    pub plugin_options: Vec<(String, String)>,
}

pub fn run(args: GroundArgs) -> Result<ExitCode> {
    let prompts = args
        .prompts
        .iter()
        .map(|p| Affordance::new(p).with_context(|| format!("prompt `{p}`")))
        .collect::<Result<Vec<_>>>()?;
    let bytes = std::fs::read(&args.image).with_context(|| format!("reading image {}", args.image.display()))?;
    let rgb = agdo_core::readers::decode_rgb(&bytes)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("reading image {}", args.image.display()))?;
    let mut cfg = PluginConfig {
        weights: args.weights.clone(),
        precision: args.precision,
        device: args.device.clone(),
        no_oekfm: args.no_oekfm,
        options: args.plugin_options.iter().cloned().collect(),
        ..Default::default()
    };
    if args.plugin == ModelKind::OsAgdo.name() {
        cfg.options.insert("oekfm_input".into(), args.oekfm_input.name().to_owned());
    }
    let spinner = indicatif::ProgressBar::new_spinner();
    spinner.enable_steady_tick(std::time::Duration::from_millis(120));
    spinner.set_message(format!("loading {}", args.plugin));
    let started = std::time::Instant::now();
    let plugin = crate::plugins::create(&args.plugin, &cfg)?;
    let loaded = started.elapsed();
    spinner.set_message(format!("grounding {} prompt(s)", prompts.len()));
    let frame = Frame::rgb_only(0, rgb);
    let started = std::time::Instant::now();
    let groundings = plugin.ground(&frame, &prompts)?;
    let grounded = started.elapsed();
    spinner.finish_and_clear();

    println!(
        "{} on {} ({}x{}): load {:.0} ms, ground {:.0} ms",
        plugin.name(),
        args.image.display(),
        frame.rgb.width(),
        frame.rgb.height(),
        loaded.as_secs_f64() * 1e3,
        grounded.as_secs_f64() * 1e3
    );
    println!("{:<18} {:>8} {:>8} {:>8} {:>12}", "prompt", "max", "mean", "conf", "peak (x,y)");
    let several = groundings.len() > 1;
    for g in &groundings {
        let s = g.heatmap.summary();
        println!(
            "{:<18} {:>8.4} {:>8.4} {:>8.3} {:>12}",
            g.prompt.as_str(),
            s.max,
            s.mean,
            g.confidence,
            format!("({},{})", s.peak[0], s.peak[1])
        );
        if let Some(path) = &args.raw_out {
            let path = per_prompt(path, g.prompt.as_str(), several);
            g.heatmap.write_npy(&path).with_context(|| format!("writing {}", path.display()))?;
            println!("  raw heatmap: {}", path.display());
        }
        if let Some(path) = &args.overlay {
            let path = per_prompt(path, g.prompt.as_str(), several);
            overlay(&frame.rgb, &g.heatmap).save(&path).with_context(|| format!("writing {}", path.display()))?;
            println!("  overlay: {}", path.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `dir/name.ext` -> `dir/name-<prompt>.ext` when several prompts share one output name.
fn per_prompt(path: &Path, prompt: &str, several: bool) -> PathBuf {
    if !several {
        return path.to_owned();
    }
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let name = match path.extension() {
        Some(ext) => format!("{stem}-{prompt}.{}", ext.to_string_lossy()),
        None => format!("{stem}-{prompt}"),
    };
    path.with_file_name(name)
}

/// The photo with the min-max normalised heatmap blended in a jet colour map, and the peak
/// marked by a white ring.
fn overlay(photo: &image::RgbImage, heatmap: &Heatmap) -> image::RgbImage {
    use agdo_core::overlay::{CANDIDATE_COLOR, Marker, MarkerShape, draw_marker, heatmap_overlay};
    let mut out = heatmap_overlay(photo, heatmap, 0.6);
    let [px, py] = heatmap.argmax();
    let sx = f64::from(photo.width()) / heatmap.width().max(1) as f64;
    let sy = f64::from(photo.height()) / heatmap.height().max(1) as f64;
    let size = (photo.width().min(photo.height()) / 30).max(4);
    let pixel = [(px as f64 + 0.5) * sx, (py as f64 + 0.5) * sy];
    draw_marker(&mut out, &Marker { pixel, color: CANDIDATE_COLOR, shape: MarkerShape::Ring, size });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn several_prompts_get_their_own_files() {
        assert_eq!(per_prompt(Path::new("out/h.npy"), "grasp_sleeve", true), PathBuf::from("out/h-grasp_sleeve.npy"));
        assert_eq!(per_prompt(Path::new("out/h.npy"), "grasp_sleeve", false), PathBuf::from("out/h.npy"));
    }
}
