//! The self-contained HTML report of a run: the score of the end state (runs in the simulated
//! cell), the steps as a timeline with their overlay pictures and the frames before and after
//! each step (embedded as data URIs), decisions, grasp points and command outcomes, built from
//! the run record so that it can be regenerated from any run directory.

use base64::Engine;
use html_escape::encode_text;
use serde_json::Value;
use std::fmt::Write;
use std::path::Path;

/// Write `report.html` into `run_dir` from `events`; returns its path.
pub fn write(run_dir: &Path, events: &[Value]) -> std::io::Result<std::path::PathBuf> {
    let html = render(run_dir, events);
    let path = run_dir.join("report.html");
    std::fs::write(&path, html)?;
    Ok(path)
}

fn field<'a>(v: &'a Value, k: &str) -> &'a str {
    v.get(k).and_then(Value::as_str).unwrap_or("")
}

fn image_tag(run_dir: &Path, rel: &str) -> String {
    // A name from the record is only read inside the run directory.
    let origin = agdo_core::confine::Origin { what: "overlay", origin: Path::new("the run record") };
    let Ok(path) = agdo_core::confine::resolve(run_dir, rel, origin) else {
        tracing::warn!(overlay = rel, "overlay outside the run directory left out of the report");
        return String::new();
    };
    match std::fs::read(path) {
        Ok(bytes) => format!(
            "<img alt=\"{}\" src=\"data:image/png;base64,{}\">",
            encode_text(rel),
            base64::engine::general_purpose::STANDARD.encode(bytes)
        ),
        Err(_) => String::new(),
    }
}

/// A frame of the run (`frames/<id>/rgb.png`) at half size, embedded.
fn frame_tag(run_dir: &Path, id: u64, label: &str) -> String {
    let path = run_dir.join("frames").join(id.to_string()).join("rgb.png");
    let Ok(img) = image::open(&path) else { return String::new() };
    let small = img.resize(img.width() / 2, img.height() / 2, image::imageops::FilterType::Triangle);
    let mut png = std::io::Cursor::new(Vec::new());
    if small.write_to(&mut png, image::ImageFormat::Png).is_err() {
        return String::new();
    }
    format!(
        "<figure><img alt=\"frame {id}\" src=\"data:image/png;base64,{}\"><figcaption>{} (frame {id})</figcaption></figure>",
        base64::engine::general_purpose::STANDARD.encode(png.into_inner()),
        encode_text(label)
    )
}

/// The score block of a run in the simulated cell.
fn score_block(scored: &Value) -> String {
    let reached = scored["success"] == true;
    let mut out = format!(
        "<h2 class=\"{}\">score: {}</h2>",
        if reached { "good" } else { "bad" },
        if reached { "goal reached".to_owned() } else { format!("goal not reached: {}", field(scored, "failure")) }
    );
    if let Some(goal) = scored.get("goal").and_then(Value::as_str) {
        let _ = write!(out, "<p>{}</p>", encode_text(goal));
    }
    if let Some(checks) = scored["checks"].as_array() {
        out.push_str("<table><tr><th>threshold</th><th>limit</th><th>measured</th><th></th></tr>");
        for c in checks {
            let _ = write!(
                out,
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                encode_text(field(c, "threshold")),
                c["limit"],
                c["value"],
                if c["passed"] == true { "passed" } else { "failed" }
            );
        }
        out.push_str("</table>");
    }
    if let Some(m) = scored["measures"].as_object() {
        let list: Vec<String> = m.iter().map(|(k, v)| format!("{k} {v}")).collect();
        let _ = write!(out, "<p class=\"measures\">{}</p>", encode_text(&list.join(", ")));
    }
    out
}

/// The report as HTML text.
pub fn render(run_dir: &Path, events: &[Value]) -> String {
    let started = events.iter().find(|e| e["event"] == "run_started").cloned().unwrap_or(Value::Null);
    let finished = events.iter().rev().find(|e| e["event"] == "run_finished").cloned().unwrap_or(Value::Null);
    let outcome = field(&finished, "outcome");
    let mut body = String::new();
    let _ = write!(
        body,
        "<h1>agdo run: {}</h1><table class=\"meta\">\
         <tr><th>plugin</th><td>{}</td></tr><tr><th>weights</th><td><code>{}</code></td></tr>\
         <tr><th>strategy</th><td>{}</td></tr><tr><th>robot</th><td>{}</td></tr>\
         <tr><th>outcome</th><td class=\"{}\">{} {}</td></tr></table>",
        encode_text(field(&started, "category")),
        encode_text(field(&started, "plugin")),
        encode_text(started.get("weights_hash").and_then(Value::as_str).unwrap_or("none")),
        encode_text(field(&started, "strategy")),
        encode_text(field(&started, "executor")),
        encode_text(outcome),
        encode_text(outcome),
        encode_text(if outcome == "succeeded" { field(&finished, "plan") } else { field(&finished, "reason") }),
    );
    if let Some(scored) = events.iter().rev().find(|e| e["event"] == "scored") {
        body.push_str(&score_block(scored));
    }
    if let Some(t) = events.iter().rev().find(|e| e["event"] == "robot_time") {
        let _ = write!(
            body,
            "<p class=\"robot-time\">robot time {:.1} s from the first motion to the last ({:.0} runs an hour, {} clock)</p>",
            t["robot_time_s"].as_f64().unwrap_or(f64::NAN),
            t["per_hour"].as_f64().unwrap_or(f64::NAN),
            encode_text(field(t, "clock"))
        );
    }
    body.push_str("<ol class=\"timeline\">");
    for e in events {
        match e["event"].as_str().unwrap_or("") {
            "plan_started" => {
                let _ = write!(body, "<li class=\"plan\">plan <b>{}</b> started</li>", encode_text(field(e, "plan")));
            }
            "plan_abandoned" => {
                let _ = write!(
                    body,
                    "<li class=\"plan bad\">plan <b>{}</b> abandoned: {}</li>",
                    encode_text(field(e, "plan")),
                    encode_text(field(e, "reason"))
                );
            }
            "step" => {
                let conf = e.get("confidence").and_then(Value::as_f64).map(|c| format!("{c:.3}")).unwrap_or("-".into());
                let _ = write!(
                    body,
                    "<li class=\"step {}\"><h2>{} <small>{} &middot; arms {} &middot; attempt {}</small></h2>\
                     <p>confidence {} (minimum {}) &rarr; <b>{}</b> {}</p>",
                    encode_text(field(e, "decision")),
                    encode_text(field(e, "step")),
                    encode_text(field(e, "prompt")),
                    encode_text(field(e, "arms")),
                    e["attempt"],
                    conf,
                    e["min_confidence"],
                    encode_text(field(e, "decision")),
                    encode_text(field(e, "reason")),
                );
                if let Some(rel) = e.get("overlay").and_then(Value::as_str) {
                    body.push_str(&image_tag(run_dir, rel));
                }
                body.push_str("</li>");
            }
            "step_executed" => {
                let detail = &e["detail"];
                let _ = write!(
                    body,
                    "<li class=\"exec {}\">{} <b>{}</b> {}",
                    encode_text(field(e, "outcome")),
                    encode_text(field(e, "step")),
                    encode_text(field(e, "outcome")),
                    encode_text(field(e, "reason")),
                );
                if let Some(rel) = detail.get("overlay").and_then(Value::as_str) {
                    body.push_str(&image_tag(run_dir, rel));
                }
                if let (Some(before), Some(after)) =
                    (detail["frames"]["before"].as_u64(), detail["frames"]["after"].as_u64())
                {
                    body.push_str("<div class=\"frames\">");
                    body.push_str(&frame_tag(run_dir, before, "before"));
                    body.push_str(&frame_tag(run_dir, after, "after"));
                    body.push_str("</div>");
                }
                if let Some(grasps) = detail.get("grasps").and_then(Value::as_object) {
                    body.push_str("<table><tr><th>arm</th><th>pixel</th><th>world point (m)</th></tr>");
                    for (arm, g) in grasps {
                        let _ = write!(
                            body,
                            "<tr><td>{}</td><td>{}</td><td>{}</td></tr>",
                            encode_text(arm),
                            encode_text(&g["pixel"].to_string()),
                            encode_text(&g["point_world"].to_string())
                        );
                    }
                    body.push_str("</table>");
                }
                body.push_str("</li>");
            }
            "command" => {
                let _ = write!(
                    body,
                    "<li class=\"cmd {}\"><code>{}</code> {} arm: {} &rarr; {}</li>",
                    encode_text(field(e, "outcome")),
                    encode_text(field(e, "command_id")),
                    encode_text(field(e, "arm")),
                    encode_text(field(e, "kind")),
                    encode_text(field(e, "outcome")),
                );
            }
            _ => {}
        }
    }
    body.push_str("</ol>");
    format!(
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>agdo run</title><style>\
         body{{font-family:sans-serif;max-width:960px;margin:2em auto;color:#222}}\
         .timeline{{list-style:none;padding:0}} .timeline li{{border-left:4px solid #999;margin:.6em 0;padding:.3em .8em}}\
         li.proceed,li.done,li.succeeded{{border-color:#2a2}} li.retry,li.skip{{border-color:#c90}}\
         li.abandon_plan,li.bad,li.failed,li.infeasible,li.aborted,li.rejected{{border-color:#c22}}\
         img{{max-width:100%;display:block;margin:.4em 0}} td.succeeded{{color:#2a2}} td.failed{{color:#c22}}\
         table{{border-collapse:collapse}} td,th{{padding:.1em .6em;text-align:left}} h2 small{{color:#666;font-weight:normal}}\
         .frames{{display:flex;gap:.5em}} figure{{margin:0}} figcaption{{color:#666;font-size:.9em}}\
         h2.good{{color:#2a2}} h2.bad{{color:#c22}}\
         </style></head><body>{body}</body></html>\n"
    )
}
