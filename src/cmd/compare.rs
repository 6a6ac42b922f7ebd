//! `agdo compare`: two grounding plugins (OS-AGDO, OOAL, the heuristic, ...) on the same test
//! images of an AGDDO15-layout data set. Writes one side-by-side picture per test image
//! (photo, ground truth, A, B) under `pairs/`, `compare.json` with both evaluation reports, and
//! a report as Markdown (`report.md`, pictures linked) and as one self-contained HTML page
//! (`report.html`, pictures embedded) with the metric table and the per-category and
//! per-affordance deltas (B - A; lower KLD and higher SIM / NSS are better).

use super::eval::{PluginSpec, create_plugin, fit, gt_heatmap, image_bar, side_by_side};
use agdo_core::dataset::Dataset;
use agdo_core::eval::{self, EvalReport, GroupScore};
use agdo_core::overlay::heatmap_overlay;
use anyhow::{Context, Result};
use base64::Engine;
use clap::Args;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

/// Longest side of each panel of a side-by-side picture.
const PANEL_SIDE: u32 = 320;

#[derive(Args)]
pub struct CompareArgs {
    /// Plugin A as PLUGIN:WEIGHTS (`heuristic:` for a plugin without weights).
    #[arg(long)]
    pub a: String,
    /// Plugin B as PLUGIN:WEIGHTS.
    #[arg(long)]
    pub b: String,
    /// Data set root in the AGDDO15 layout.
    #[arg(long)]
    pub data: PathBuf,
    /// Output directory of the pictures and reports.
    #[arg(long)]
    pub out: PathBuf,
    /// Compute device for learned plugins: cpu, cuda or cuda:N.
    #[arg(long)]
    pub device: Option<String>,
    /// Numeric precision of learned plugins: auto (bf16 where the CPU has native bf16 matrix
    /// support, else fp32), fp32 or bf16.
    #[arg(long, default_value = "auto")]
    pub precision: agdo_core::PrecisionChoice,
}

/// One side-by-side picture and what it shows.
struct Pair {
    file: String,
    jpeg: Vec<u8>,
    caption: String,
}

fn delta_cells(a: &GroupScore, b: &GroupScore) -> [String; 9] {
    [
        format!("{:.4}", a.kld),
        format!("{:.4}", b.kld),
        format!("{:+.4}", b.kld - a.kld),
        format!("{:.4}", a.sim),
        format!("{:.4}", b.sim),
        format!("{:+.4}", b.sim - a.sim),
        format!("{:.3}", a.nss),
        format!("{:.3}", b.nss),
        format!("{:+.3}", b.nss - a.nss),
    ]
}

/// Rows (name, count, cells) of a per-group delta table over the groups both reports share.
fn group_rows(a: &BTreeMap<String, GroupScore>, b: &BTreeMap<String, GroupScore>) -> Vec<(String, usize, [String; 9])> {
    a.iter().filter_map(|(name, ga)| b.get(name).map(|gb| (name.clone(), ga.count, delta_cells(ga, gb)))).collect()
}

const HEADERS: [&str; 11] = ["", "n", "KLD A", "KLD B", "ΔKLD", "SIM A", "SIM B", "ΔSIM", "NSS A", "NSS B", "ΔNSS"];

fn markdown_table(out: &mut String, first: &str, rows: &[(String, usize, [String; 9])]) {
    let mut headers = HEADERS;
    headers[0] = first;
    let _ = writeln!(out, "| {} |", headers.join(" | "));
    let _ = writeln!(out, "|{}", "---|".repeat(headers.len()));
    for (name, n, cells) in rows {
        let _ = writeln!(out, "| {name} | {n} | {} |", cells.join(" | "));
    }
    out.push('\n');
}

fn html_table(out: &mut String, first: &str, rows: &[(String, usize, [String; 9])]) {
    let esc = |s: &str| html_escape::encode_text(s).into_owned();
    let mut headers = HEADERS;
    headers[0] = first;
    out.push_str("<table><tr>");
    for h in headers {
        let _ = write!(out, "<th>{}</th>", esc(h));
    }
    out.push_str("</tr>\n");
    for (name, n, cells) in rows {
        let _ = write!(out, "<tr><td>{}</td><td>{n}</td>", esc(name));
        for (i, c) in cells.iter().enumerate() {
            // Deltas (every third cell) are coloured by which side they favour.
            let class = if i % 3 == 2 {
                let v: f64 = c.parse().unwrap_or(0.0);
                let better_b = if i == 2 { v < 0.0 } else { v > 0.0 };
                if v == 0.0 {
                    ""
                } else if better_b {
                    " class=\"b\""
                } else {
                    " class=\"a\""
                }
            } else {
                ""
            };
            let _ = write!(out, "<td{class}>{}</td>", esc(c));
        }
        out.push_str("</tr>\n");
    }
    out.push_str("</table>\n");
}

fn reports_markdown(
    a_label: &str,
    b_label: &str,
    a: &EvalReport,
    b: &EvalReport,
    data: &str,
    pairs: &[Pair],
) -> String {
    let mut md = String::new();
    let _ = writeln!(md, "# Comparison on {data}\n");
    let _ = writeln!(md, "- A: `{a_label}`\n- B: `{b_label}`\n- test images: {}\n", a.mean.count);
    let _ = writeln!(md, "Δ = B − A; lower KLD, higher SIM and NSS are better.\n");
    let _ = writeln!(md, "## Metrics\n");
    markdown_table(&mut md, "", &[("all".to_owned(), a.mean.count, delta_cells(&a.mean, &b.mean))]);
    let _ = writeln!(md, "## Per object category\n");
    markdown_table(&mut md, "category", &group_rows(&a.per_object, &b.per_object));
    let _ = writeln!(md, "## Per affordance\n");
    markdown_table(&mut md, "affordance", &group_rows(&a.per_affordance, &b.per_affordance));
    let _ = writeln!(md, "## Images (photo | ground truth | A | B)\n");
    for p in pairs {
        let _ = writeln!(md, "{}\n\n![{}](pairs/{})\n", p.caption, p.caption, p.file);
    }
    md
}

fn reports_html(a_label: &str, b_label: &str, a: &EvalReport, b: &EvalReport, data: &str, pairs: &[Pair]) -> String {
    let esc = |s: &str| html_escape::encode_text(s).into_owned();
    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>Comparison on {}</title>\n<style>\
         body{{font-family:sans-serif;margin:2em;background:#fafafa}}table{{border-collapse:collapse;margin-bottom:1.5em}}\
         td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}td:first-child{{text-align:left}}\
         td.a{{background:#fde2e2}}td.b{{background:#e0f3e0}}figure{{margin:0 0 1.5em 0}}img{{max-width:100%}}\
         </style></head><body>\n",
        esc(data)
    );
    let _ = write!(
        h,
        "<h1>Comparison on {}</h1>\n<ul><li>A: <code>{}</code></li><li>B: <code>{}</code></li><li>test images: {}</li></ul>\n\
         <p>Δ = B − A; lower KLD, higher SIM and NSS are better (green: B better, red: A better).</p>\n",
        esc(data),
        esc(a_label),
        esc(b_label),
        a.mean.count
    );
    h.push_str("<h2>Metrics</h2>\n");
    html_table(&mut h, "", &[("all".to_owned(), a.mean.count, delta_cells(&a.mean, &b.mean))]);
    h.push_str("<h2>Per object category</h2>\n");
    html_table(&mut h, "category", &group_rows(&a.per_object, &b.per_object));
    h.push_str("<h2>Per affordance</h2>\n");
    html_table(&mut h, "affordance", &group_rows(&a.per_affordance, &b.per_affordance));
    h.push_str("<h2>Images (photo | ground truth | A | B)</h2>\n");
    let b64 = base64::engine::general_purpose::STANDARD;
    for p in pairs {
        let _ = writeln!(
            h,
            "<figure><img alt=\"{}\" src=\"data:image/jpeg;base64,{}\"><figcaption>{}</figcaption></figure>",
            esc(&p.caption),
            b64.encode(&p.jpeg),
            esc(&p.caption)
        );
    }
    h.push_str("</body></html>\n");
    h
}

/// A picture as JPEG bytes (quality 88).
pub fn jpeg(img: &image::RgbImage) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 88).encode_image(img)?;
    Ok(bytes)
}

pub fn run(args: CompareArgs) -> Result<ExitCode> {
    let spec_a = PluginSpec::parse(&args.a).context("--a")?;
    let spec_b = PluginSpec::parse(&args.b).context("--b")?;
    let dataset = Dataset::open(&args.data).with_context(|| format!("opening data set {}", args.data.display()))?;
    let plugin_a = create_plugin(&spec_a, args.device.as_deref(), args.precision, false).context("plugin A")?;
    let plugin_b = create_plugin(&spec_b, args.device.as_deref(), args.precision, false).context("plugin B")?;
    let pairs_dir = args.out.join("pairs");
    std::fs::create_dir_all(&pairs_dir).with_context(|| format!("creating {}", pairs_dir.display()))?;

    let order = eval::view_order(&dataset);
    let bar = image_bar(order.len());
    let (mut scores_a, mut scores_b, mut skipped_a, mut skipped_b, mut pairs) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (i, entry) in order.iter().enumerate() {
        let sample = entry.load()?;
        let frame = eval::frame_for(&dataset, entry, &sample);
        let pred_a = eval::ground_entry(plugin_a.as_ref(), entry, &frame).context("plugin A")?;
        let pred_b = eval::ground_entry(plugin_b.as_ref(), entry, &frame).context("plugin B")?;
        let (sa, sb) = (eval::score_entry(entry, &pred_a, &sample.gt), eval::score_entry(entry, &pred_b, &sample.gt));
        let caption = format!(
            "{}/{}/{}: KLD A {} B {}",
            entry.affordance,
            entry.category,
            entry.name,
            sa.as_ref().map(|s| format!("{:.3}", s.kld)).unwrap_or_else(|_| "n/a".into()),
            sb.as_ref().map(|s| format!("{:.3}", s.kld)).unwrap_or_else(|_| "n/a".into()),
        );
        match sa {
            Ok(s) => scores_a.push(s),
            Err(s) => skipped_a.push(s),
        }
        match sb {
            Ok(s) => scores_b.push(s),
            Err(s) => skipped_b.push(s),
        }
        let photo = fit(&sample.rgb, PANEL_SIDE);
        let panel = |m: &agdo_core::Heatmap| heatmap_overlay(&photo, m, 0.6);
        let picture = side_by_side(&[photo.clone(), panel(&gt_heatmap(&sample.gt)), panel(&pred_a), panel(&pred_b)]);
        let file = format!("{}__{}__{}.jpg", entry.affordance, entry.category, entry.name);
        let bytes = jpeg(&picture)?;
        let path = pairs_dir.join(&file);
        std::fs::write(&path, &bytes).with_context(|| format!("writing {}", path.display()))?;
        pairs.push(Pair { file, jpeg: bytes, caption });
        bar.set_position(i as u64 + 1);
    }
    bar.finish_and_clear();
    let data = args.data.clone();
    let report_a = EvalReport::from_scores(plugin_a.name(), plugin_a.weights_hash(), data.clone(), scores_a, skipped_a)
        .context("plugin A")?;
    let report_b = EvalReport::from_scores(plugin_b.name(), plugin_b.weights_hash(), data, scores_b, skipped_b)
        .context("plugin B")?;

    let (la, lb, shown) = (spec_a.label(), spec_b.label(), args.data.display().to_string());
    let json =
        serde_json::json!({ "a": { "spec": args.a, "report": report_a }, "b": { "spec": args.b, "report": report_b } });
    let files = [
        ("compare.json", serde_json::to_string_pretty(&json)?),
        ("report.md", reports_markdown(&la, &lb, &report_a, &report_b, &shown, &pairs)),
        ("report.html", reports_html(&la, &lb, &report_a, &report_b, &shown, &pairs)),
    ];
    for (name, text) in files {
        let path = args.out.join(name);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    println!("{:<12} {:>9} {:>9} {:>9}", "", "KLD", "SIM", "NSS");
    for (label, r) in [("A", &report_a), ("B", &report_b)] {
        println!("{label:<12} {:>9.4} {:>9.4} {:>9.4}", r.mean.kld, r.mean.sim, r.mean.nss);
    }
    println!(
        "{:<12} {:>+9.4} {:>+9.4} {:>+9.4}",
        "B - A",
        report_b.mean.kld - report_a.mean.kld,
        report_b.mean.sim - report_a.mean.sim,
        report_b.mean.nss - report_a.mean.nss
    );
    println!("A = {la}, B = {lb}; {} pictures and report.md / report.html in {}", pairs.len(), args.out.display());
    Ok(ExitCode::SUCCESS)
}
