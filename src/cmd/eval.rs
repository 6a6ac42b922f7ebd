//! `agdo eval`: score a grounding plugin on the test split of an AGDDO15-layout data set with
//! KLD, SIM and NSS as the OS-AGDO / OOAL evaluation defines them (`agdo_core::eval`): mean,
//! per affordance and per object, printed as a table; with `--out`, also `eval.json` and
//! overlay pictures of the best and worst images by KLD (prediction | ground truth).
//! `--oekfm-input released` runs OS-AGDO's ORB the way the released code did, to re-score
//! published checkpoints as their tables were made; eval.json records the mode.
//! The helpers here (plugin specs, panels, tables) are shared with `agdo compare`.

use agdo_core::dataset::{Dataset, TestEntry};
use agdo_core::eval::{self, EvalReport, GroupScore, SampleScore};
use agdo_core::overlay::heatmap_overlay;
use agdo_core::{GroundingPlugin, Heatmap, PluginConfig, PrecisionChoice};
use agdo_plugins::models::{ModelKind, OekfmInput};
use anyhow::{Context, Result, anyhow};
use clap::Args;
use image::RgbImage;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Args)]
pub struct EvalArgs {
    /// Grounding plugin (os-agdo, ooal, heuristic, ...).
    #[arg(long)]
    pub plugin: String,
    /// Weight file of a learned plugin (safetensors); none for the heuristic.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Data set root in the AGDDO15 layout.
    #[arg(long)]
    pub data: PathBuf,
    /// Write eval.json and the best / worst overlays here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// How many best and worst images get an overlay.
    #[arg(long, default_value_t = 4)]
    pub cases: usize,
    /// Skip the OEKFM keypoint refinement (OS-AGDO).
    #[arg(long)]
    pub no_oekfm: bool,
    /// What ORB looks at in OEKFM (OS-AGDO): photo, or released (the normalised input times
    /// 255 cast to uint8, as the released code did, to re-score published checkpoints).
    #[arg(long, default_value = "photo")]
    pub oekfm_input: OekfmInput,
    /// Compute device: cpu, cuda or cuda:N.
    #[arg(long)]
    pub device: Option<String>,
    /// Numeric precision: auto (bf16 where the CPU has native bf16 matrix support, AMX or
    /// AVX512_BF16, else fp32), fp32 or bf16.
    #[arg(long, default_value = "auto")]
    pub precision: PrecisionChoice,
}

/// A plugin and its weights as written on the command line: `NAME:WEIGHTS`, `NAME:` or
/// `NAME:none` (no weights, e.g. `heuristic:`), or a bare `NAME`.
#[derive(Debug, Clone, PartialEq)]
pub struct PluginSpec {
    pub name: String,
    pub weights: Option<PathBuf>,
}

impl PluginSpec {
    pub fn parse(text: &str) -> Result<Self> {
        let (name, weights) = match text.split_once(':') {
            Some((name, "" | "none")) => (name, None),
            Some((name, path)) => (name, Some(PathBuf::from(path))),
            None => (text, None),
        };
        if name.is_empty() {
            return Err(anyhow!("plugin spec `{text}` has no plugin name (expected PLUGIN:WEIGHTS or PLUGIN:)"));
        }
        Ok(Self { name: name.to_owned(), weights })
    }

    /// `name` or `name (file)` for tables and reports.
    pub fn label(&self) -> String {
        match &self.weights {
            Some(w) => format!("{} ({})", self.name, w.file_name().map(|f| f.to_string_lossy()).unwrap_or_default()),
            None => self.name.clone(),
        }
    }
}

/// Build a plugin from the binary's registry.
pub fn create_plugin(
    spec: &PluginSpec,
    device: Option<&str>,
    precision: PrecisionChoice,
    no_oekfm: bool,
) -> Result<Box<dyn GroundingPlugin>> {
    create_plugin_with(spec, device, precision, no_oekfm, BTreeMap::new())
}

/// [`create_plugin`] with plugin options (e.g. `oekfm_input`).
pub fn create_plugin_with(
    spec: &PluginSpec,
    device: Option<&str>,
    precision: PrecisionChoice,
    no_oekfm: bool,
    options: BTreeMap<String, String>,
) -> Result<Box<dyn GroundingPlugin>> {
    let cfg = PluginConfig {
        weights: spec.weights.clone(),
        precision,
        device: device.map(str::to_owned),
        no_oekfm,
        options,
        ..Default::default()
    };
    crate::plugins::create(&spec.name, &cfg).with_context(|| format!("creating plugin `{}`", spec.name))
}

/// A progress bar over the test images.
pub fn image_bar(total: usize) -> indicatif::ProgressBar {
    indicatif::ProgressBar::new(total as u64).with_style(
        indicatif::ProgressStyle::with_template("{bar:36} {pos}/{len} images {msg} [{elapsed_precise} < {eta}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    )
}

/// The photo scaled so that its longer side is at most `max_side` (never enlarged).
pub fn fit(photo: &RgbImage, max_side: u32) -> RgbImage {
    let (w, h) = photo.dimensions();
    let scale = f64::from(max_side) / f64::from(w.max(h));
    if scale >= 1.0 {
        return photo.clone();
    }
    let (nw, nh) = (((f64::from(w) * scale).round() as u32).max(1), ((f64::from(h) * scale).round() as u32).max(1));
    image::imageops::resize(photo, nw, nh, image::imageops::FilterType::Triangle)
}

/// Panels side by side with a 4-pixel dark gap.
pub fn side_by_side(panels: &[RgbImage]) -> RgbImage {
    tile(panels, true)
}

/// Panels one above the other with a 4-pixel dark gap.
pub fn stacked(panels: &[RgbImage]) -> RgbImage {
    tile(panels, false)
}

fn tile(panels: &[RgbImage], across: bool) -> RgbImage {
    const GAP: u32 = 4;
    let gaps = GAP * panels.len().saturating_sub(1) as u32;
    let (along, other): (Vec<u32>, Vec<u32>) =
        panels.iter().map(|p| if across { (p.width(), p.height()) } else { (p.height(), p.width()) }).unzip();
    let (length, thickness) = (along.iter().sum::<u32>() + gaps, other.iter().copied().max().unwrap_or(1));
    let (w, h) = if across { (length, thickness) } else { (thickness, length) };
    let mut out = RgbImage::from_pixel(w.max(1), h.max(1), image::Rgb([24, 24, 24]));
    let mut at = 0i64;
    for (p, n) in panels.iter().zip(along) {
        let (x, y) = if across { (at, 0) } else { (0, at) };
        image::imageops::overlay(&mut out, p, x, y);
        at += i64::from(n + GAP);
    }
    out
}

/// The ground-truth mask as a heatmap in [0, 1].
pub fn gt_heatmap(gt: &image::GrayImage) -> Heatmap {
    Heatmap::from_fn(gt.width() as usize, gt.height() as usize, |x, y| {
        f32::from(gt.get_pixel(x as u32, y as u32).0[0]) / 255.0
    })
}

/// The test entry a score came from.
pub fn entry_of<'a>(dataset: &'a Dataset, s: &SampleScore) -> Option<&'a TestEntry> {
    dataset.test.iter().find(|t| t.image == s.image && t.affordance.as_str() == s.affordance)
}

fn row(name: &str, g: &GroupScore) -> String {
    format!("{name:<20} {:>5} {:>9.4} {:>9.4} {:>9.4}", g.count, g.kld, g.sim, g.nss)
}

/// The metric table of one report.
pub fn print_table(report: &EvalReport) {
    println!("{:<20} {:>5} {:>9} {:>9} {:>9}", "", "n", "KLD", "SIM", "NSS");
    println!("{}", row("all", &report.mean));
    println!("-- per affordance");
    for (name, g) in &report.per_affordance {
        println!("{}", row(name, g));
    }
    println!("-- per object");
    for (name, g) in &report.per_object {
        println!("{}", row(name, g));
    }
    if report.constant_predictions > 0 {
        println!("{} constant prediction(s) scored as the uniform map", report.constant_predictions);
    }
    if !report.skipped.is_empty() {
        println!("{} image(s) skipped (ground truth without a region)", report.skipped.len());
    }
}

fn write_cases(
    plugin: &dyn GroundingPlugin,
    dataset: &Dataset,
    cases: &[&SampleScore],
    dir: &Path,
    tag: &str,
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for (rank, s) in cases.iter().enumerate() {
        let entry = entry_of(dataset, s).ok_or_else(|| anyhow!("no test entry for {}", s.image.display()))?;
        let sample = entry.load()?;
        let frame = eval::frame_for(dataset, entry, &sample);
        let pred = eval::ground_entry(plugin, entry, &frame)?;
        let panels =
            [heatmap_overlay(&sample.rgb, &pred, 0.6), heatmap_overlay(&sample.rgb, &gt_heatmap(&sample.gt), 0.6)];
        let path = dir.join(format!("{tag}_{:02}_{}_{}_{}.png", rank + 1, s.affordance, s.category, s.name));
        side_by_side(&panels).save(&path).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

pub fn run(args: EvalArgs) -> Result<ExitCode> {
    let spec = PluginSpec { name: args.plugin.clone(), weights: args.weights.clone() };
    let dataset = Dataset::open(&args.data).with_context(|| format!("opening data set {}", args.data.display()))?;
    // Only OS-AGDO has OEKFM; the mode is recorded in eval.json where it applies.
    let oekfm_input = (spec.name == ModelKind::OsAgdo.name() && !args.no_oekfm).then_some(args.oekfm_input);
    let options = oekfm_input.iter().map(|m| ("oekfm_input".to_owned(), m.name().to_owned())).collect();
    let plugin = create_plugin_with(&spec, args.device.as_deref(), args.precision, args.no_oekfm, options)?;
    let bar = image_bar(dataset.test.len());
    let started = std::time::Instant::now();
    let report = eval::evaluate_plugin(plugin.as_ref(), &dataset, |p| {
        bar.set_position(p.done as u64);
        if let Some(s) = p.score {
            bar.set_message(format!("{} KLD {:.3}", s.key(), s.kld));
        }
    })
    .with_context(|| format!("evaluating {} on {}", spec.label(), args.data.display()))?;
    bar.finish_and_clear();
    println!(
        "{} on {} test images of {} in {:.1} s{}",
        spec.label(),
        report.mean.count,
        args.data.display(),
        started.elapsed().as_secs_f64(),
        oekfm_input.map(|m| format!(" (OEKFM input: {m})")).unwrap_or_default()
    );
    print_table(&report);
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let json = out.join("eval.json");
        let mut value = serde_json::to_value(&report)?;
        if let (Some(mode), Some(map)) = (oekfm_input, value.as_object_mut()) {
            map.insert("oekfm_input".into(), mode.name().into());
        }
        let text = serde_json::to_string_pretty(&value)?;
        std::fs::write(&json, text).with_context(|| format!("writing {}", json.display()))?;
        let ranked = report.ranked_by_kld();
        let n = args.cases.min(ranked.len());
        write_cases(plugin.as_ref(), &dataset, &ranked[..n], &out.join("best"), "best")?;
        let worst: Vec<&SampleScore> = ranked.iter().rev().take(n).copied().collect();
        write_cases(plugin.as_ref(), &dataset, &worst, &out.join("worst"), "worst")?;
        println!("wrote {} and {n} best / {n} worst overlays (prediction | ground truth)", json.display());
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plugin_specs_parse() {
        let s = PluginSpec::parse("os-agdo:runs/a/best.safetensors").unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(s.weights, Some(PathBuf::from("runs/a/best.safetensors")));
        for text in ["heuristic:", "heuristic:none", "heuristic"] {
            let s = PluginSpec::parse(text).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!((s.name.as_str(), s.weights), ("heuristic", None));
        }
        assert!(PluginSpec::parse(":x").is_err());
    }
}
