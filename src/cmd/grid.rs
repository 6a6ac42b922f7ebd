//! `agdo grid`: several grounding plugins (OS-AGDO, its ablations, OOAL, the heuristic) scored on
//! the same test split, and a picture of their maps beside the ground truth at several stages of
//! organizing. Each plugin is `LABEL=PLUGIN:WEIGHTS` (or `PLUGIN:WEIGHTS`, labelled by its name
//! and file). Writes `metrics.json` (every report), `metrics.md` (KLD / SIM / NSS per plugin,
//! mean and per category), `grid.jpg` (a row per picked frame: photo, ground truth, then one
//! panel per plugin in the order given) and `grid.html` (the tables and the picture with its
//! row and column names). The frames are [`agdo_core::eval::stage_picks`]: spread over each
//! category's first test run, with the prompt of the step each frame was grounded for when the
//! data set has `world-frames.jsonl` (`agdo synth --world`).

use super::compare::jpeg;
use super::eval::{PluginSpec, create_plugin, fit, gt_heatmap, image_bar, side_by_side, stacked};
use agdo_core::dataset::Dataset;
use agdo_core::eval::{self, EvalReport, GroupScore};
use agdo_core::overlay::heatmap_overlay;
use anyhow::{Context, Result, bail};
use base64::Engine;
use clap::Args;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Args)]
pub struct GridArgs {
    /// A plugin as LABEL=PLUGIN:WEIGHTS or PLUGIN:WEIGHTS (`heuristic:` has no weights); repeat,
    /// at least once. Columns and table rows follow this order.
    #[arg(long = "plugin", required = true)]
    pub plugins: Vec<String>,
    /// Data set root in the AGDDO15 layout (e.g. from `agdo synth --world`).
    #[arg(long)]
    pub data: PathBuf,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Frames per category in the picture (first, last and evenly between).
    #[arg(long, default_value_t = 3)]
    pub stages: usize,
    /// Only these categories in the picture (comma list; the tables keep every category).
    #[arg(long, value_delimiter = ',')]
    pub categories: Vec<String>,
    /// Longest side of each panel of the picture, in pixels (photos are never enlarged).
    #[arg(long, default_value_t = 200)]
    pub panel_side: u32,
    /// Compute device for learned plugins: cpu, cuda or cuda:N.
    #[arg(long)]
    pub device: Option<String>,
    /// Numeric precision of learned plugins: auto, fp32 or bf16.
    #[arg(long, default_value = "auto")]
    pub precision: agdo_core::PrecisionChoice,
}

/// `LABEL=SPEC` or `SPEC`.
fn labelled(text: &str) -> Result<(String, PluginSpec)> {
    match text.split_once('=') {
        Some((label, spec)) if !label.is_empty() => Ok((label.to_owned(), PluginSpec::parse(spec)?)),
        Some(_) => bail!("--plugin `{text}` has an empty label (expected LABEL=PLUGIN:WEIGHTS)"),
        None => {
            let spec = PluginSpec::parse(text)?;
            Ok((spec.label(), spec))
        }
    }
}

fn cells(g: &GroupScore) -> String {
    format!("{:.4} / {:.4} / {:.3}", g.kld, g.sim, g.nss)
}

fn markdown(labels: &[String], reports: &[EvalReport], data: &str) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# Grounding on {data}\n");
    let _ = writeln!(md, "Lower KLD, higher SIM and NSS are better.\n");
    let _ = writeln!(md, "| plugin | n | KLD | SIM | NSS |\n|---|---|---|---|---|");
    for (l, r) in labels.iter().zip(reports) {
        let m = &r.mean;
        let _ = writeln!(md, "| {l} | {} | {:.4} | {:.4} | {:.3} |", m.count, m.kld, m.sim, m.nss);
    }
    let _ = writeln!(md, "\nPer category (KLD / SIM / NSS):\n");
    let _ = writeln!(md, "| category | n | {} |", labels.join(" | "));
    let _ = writeln!(md, "|---|---|{}", "---|".repeat(labels.len()));
    for (category, g) in reports.first().map(|r| &r.per_object).into_iter().flatten() {
        let row: Vec<String> =
            reports.iter().map(|r| r.per_object.get(category).map(cells).unwrap_or_else(|| "-".into())).collect();
        let _ = writeln!(md, "| {category} | {} | {} |", g.count, row.join(" | "));
    }
    md
}

fn html(labels: &[String], md_tables: &str, rows: &[String], grid_jpeg: &[u8]) -> String {
    let esc = |s: &str| html_escape::encode_text(s).into_owned();
    let mut h = String::from(
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>Grounding grid</title>\n<style>\
         body{font-family:sans-serif;margin:2em;background:#fafafa}table{border-collapse:collapse;margin-bottom:1.5em}\
         td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}td:first-child{text-align:left}\
         img{max-width:100%}</style></head><body>\n",
    );
    let _ = writeln!(h, "<pre>{}</pre>", esc(md_tables));
    let _ = writeln!(h, "<p>Columns: photo | ground truth | {}</p>", esc(&labels.join(" | ")));
    h.push_str("<p>Rows, top to bottom:</p><ol>\n");
    for r in rows {
        let _ = writeln!(h, "<li>{}</li>", esc(r));
    }
    h.push_str("</ol>\n");
    let b64 = base64::engine::general_purpose::STANDARD.encode(grid_jpeg);
    let _ = writeln!(h, "<img alt=\"grid\" src=\"data:image/jpeg;base64,{b64}\">\n</body></html>");
    h
}

pub fn run(args: GridArgs) -> Result<ExitCode> {
    let specs = args
        .plugins
        .iter()
        .map(|p| labelled(p).with_context(|| format!("--plugin {p}")))
        .collect::<Result<Vec<_>>>()?;
    let dataset = Dataset::open(&args.data).with_context(|| format!("opening data set {}", args.data.display()))?;
    if dataset.test.is_empty() {
        bail!("data set {}: the test split is empty", args.data.display());
    }
    let plugins = specs
        .iter()
        .map(|(label, spec)| {
            create_plugin(spec, args.device.as_deref(), args.precision, false)
                .with_context(|| format!("plugin {label}"))
        })
        .collect::<Result<Vec<_>>>()?;
    if let Some(c) = args.categories.iter().find(|c| !dataset.test.iter().any(|t| t.category.as_str() == c.as_str())) {
        bail!("--categories: no test image of `{c}` in {}", args.data.display());
    }
    let shown: Vec<agdo_core::dataset::TestEntry> = dataset
        .test
        .iter()
        .filter(|t| args.categories.is_empty() || args.categories.iter().any(|c| c == t.category.as_str()))
        .cloned()
        .collect();
    let prompts = agdo_core::synth::world::step_prompts(&args.data)?;
    let picks: Vec<(String, String)> = eval::stage_picks(&shown, args.stages, &prompts)
        .into_iter()
        .map(|e| (e.name.clone(), e.affordance.to_string()))
        .collect();
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;

    let order = eval::view_order(&dataset);
    let bar = image_bar(order.len());
    let mut scores: Vec<(Vec<eval::SampleScore>, Vec<eval::Skipped>)> =
        specs.iter().map(|_| Default::default()).collect();
    let mut rows: Vec<(usize, image::RgbImage, String)> = Vec::new();
    for (i, entry) in order.iter().enumerate() {
        let sample = entry.load()?;
        let frame = eval::frame_for(&dataset, entry, &sample);
        let pick = picks.iter().position(|(n, a)| *n == entry.name && *a == entry.affordance.as_str());
        // Panels are drawn for the picked rows only.
        let photo = pick.map(|_| fit(&sample.rgb, args.panel_side.max(16)));
        let mut panels: Vec<image::RgbImage> =
            photo.iter().flat_map(|p| [p.clone(), heatmap_overlay(p, &gt_heatmap(&sample.gt), 0.6)]).collect();
        let mut klds = Vec::new();
        for ((label, _), (plugin, (ok, skipped))) in specs.iter().zip(plugins.iter().zip(scores.iter_mut())) {
            let pred = eval::ground_entry(plugin.as_ref(), entry, &frame).with_context(|| format!("plugin {label}"))?;
            match eval::score_entry(entry, &pred, &sample.gt) {
                Ok(s) => {
                    klds.push(format!("{label} {:.2}", s.kld));
                    ok.push(s);
                }
                Err(s) => {
                    klds.push(format!("{label} n/a"));
                    skipped.push(s);
                }
            }
            if let Some(p) = &photo {
                panels.push(heatmap_overlay(p, &pred, 0.6));
            }
        }
        if let Some(k) = pick {
            let caption = format!("{} {} `{}`: KLD {}", entry.category, entry.name, entry.affordance, klds.join(", "));
            rows.push((k, side_by_side(&panels), caption));
        }
        bar.set_position(i as u64 + 1);
    }
    bar.finish_and_clear();
    let reports = specs
        .iter()
        .zip(plugins.iter().zip(scores))
        .map(|((label, _), (plugin, (ok, skipped)))| {
            EvalReport::from_scores(plugin.name(), plugin.weights_hash(), args.data.clone(), ok, skipped)
                .with_context(|| format!("plugin {label}"))
        })
        .collect::<Result<Vec<_>>>()?;
    rows.sort_by_key(|r| r.0);
    let labels: Vec<String> = specs.iter().map(|(l, _)| l.clone()).collect();
    let md = markdown(&labels, &reports, &args.data.display().to_string());
    let grid_bytes = if rows.is_empty() {
        Vec::new()
    } else {
        jpeg(&stacked(&rows.iter().map(|r| r.1.clone()).collect::<Vec<_>>()))?
    };
    let captions: Vec<String> = rows.iter().map(|r| r.2.clone()).collect();
    let json = serde_json::json!({
        "plugins": specs.iter().zip(&reports).map(|((label, spec), r)| serde_json::json!({
            "label": label, "plugin": spec.name, "weights": spec.weights, "report": r,
        })).collect::<Vec<_>>(),
        "grid_rows": captions,
    });
    let mut files: Vec<(&str, Vec<u8>)> = vec![
        ("metrics.json", (serde_json::to_string_pretty(&json)? + "\n").into_bytes()),
        ("metrics.md", md.clone().into_bytes()),
        ("grid.html", html(&labels, &md, &captions, &grid_bytes).into_bytes()),
    ];
    if !grid_bytes.is_empty() {
        files.push(("grid.jpg", grid_bytes));
    }
    for (name, bytes) in files {
        let path = args.out.join(name);
        std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
    }
    println!("{:<28} {:>5} {:>9} {:>9} {:>9}", "plugin", "n", "KLD", "SIM", "NSS");
    for (l, r) in labels.iter().zip(&reports) {
        println!("{l:<28} {:>5} {:>9.4} {:>9.4} {:>9.4}", r.mean.count, r.mean.kld, r.mean.sim, r.mean.nss);
    }
    println!(
        "{} rows of photo | ground truth | {} in {}",
        rows.len(),
        labels.join(" | "),
        args.out.join("grid.jpg").display()
    );
    Ok(ExitCode::SUCCESS)
}
