//! The closed loop in the simulated cell: `agdo organize --world` against the MuJoCo world,
//! the in-process simulated arms it mirrors (and the franky-sim rig through the Python
//! driver), frames taken after every motion once the cloth settled, grasp verification, and
//! the score of the end state. The assertions are physical: positions of the grasps, the
//! cloth's footprint, area and layers from the world's vertices, the settled state of every
//! frame grounded on.

use crate::common::{agdo, repo, text};
use agdo_core::record;
use serde_json::Value;
use std::path::Path;

fn organize_world(dir: &Path, category: &str, extra: &[&str]) -> (Vec<Value>, String) {
    let out_dir = dir.join("run");
    // The tests run several worlds at once on few cores: a state stream of the in-process
    // arms that pauses under that load is no lost driver (that watchdog is tested in faults).
    let mut args = vec!["organize", "--world", "--category", category, "--out", out_dir.to_str().unwrap()];
    if !extra.contains(&"--state-timeout-ms") {
        args.extend_from_slice(&["--state-timeout-ms", "2000"]);
    }
    args.extend_from_slice(extra);
    let out = agdo(&args);
    let (stdout, stderr) = text(&out);
    let log = format!("{stdout}{stderr}");
    let events = record::read_jsonl(&out_dir.join("record.jsonl")).unwrap_or_else(|e| panic!("{e}: {log}"));
    (events, log)
}

fn executed<'a>(events: &'a [Value], step: &str) -> Vec<&'a Value> {
    events.iter().filter(|e| e["event"] == "step_executed" && e["step"] == step).collect()
}

/// The execution of a step that got done (after any missed grasps it retried).
fn done<'a>(events: &'a [Value], step: &str) -> &'a Value {
    let runs = executed(events, step);
    runs.iter().rev().find(|e| e["outcome"] == "done").copied().unwrap_or_else(|| panic!("{step} never done: {runs:?}"))
}

fn grasp_points(e: &Value) -> Vec<[f64; 3]> {
    let g = e["detail"]["grasps"].as_object().unwrap();
    g.values().map(|v| serde_json::from_value(v["point_world"].clone()).unwrap()).collect()
}

fn scored(events: &[Value]) -> &Value {
    events.iter().find(|e| e["event"] == "scored").expect("a scored event")
}

/// Every grounding was on a frame of the world with the cloth settled and the arms still.
fn assert_grounded_at_rest(events: &[Value]) {
    let steps: Vec<&Value> = events.iter().filter(|e| e["event"] == "step" && !e["frame"].is_null()).collect();
    assert!(!steps.is_empty());
    for s in steps {
        let c = &s["capture"];
        assert_eq!(c["settled"], true, "step {} grounded on a frame with the cloth moving: {s}", s["step"]);
        assert_eq!(c["arms_still"], true, "step {} grounded while the arms moved: {s}", s["step"]);
        assert!(c["stamp_ms"].as_u64().unwrap() > 0);
    }
}

#[test]
fn a_towel_is_folded_in_quarters_in_the_closed_loop() {
    let dir = tempfile::tempdir().unwrap();
    let (events, log) = organize_world(dir.path(), "towel", &[]);
    assert_eq!(events.iter().find(|e| e["event"] == "run_finished").unwrap()["outcome"], "succeeded", "{log}");
    assert_grounded_at_rest(&events);
    // The second fold grasps elsewhere than the first: the frames follow the folds.
    // A grasp may miss (the fingertips beside a fold's raised edge) and be retried.
    let first = grasp_points(done(&events, "pick_right"));
    let second = grasp_points(done(&events, "pick_top"));
    let nearest = |p: [f64; 3], set: &[[f64; 3]]| {
        set.iter().map(|q| (p[0] - q[0]).hypot(p[1] - q[1])).fold(f64::INFINITY, f64::min)
    };
    for p in &second {
        assert!(nearest(*p, &first) > 0.05, "second fold grasp {p:?} within 5 cm of the first ({first:?})");
    }
    // What the world says about the cloth at the end.
    let s = scored(&events);
    assert_eq!(s["success"], true, "{s}");
    let m = &s["measures"];
    let coverage = m["coverage"].as_f64().unwrap();
    assert!((0.15..0.35).contains(&coverage), "footprint {coverage} of the start, a quarter expected");
    assert!(m["area_change"].as_f64().unwrap() < 0.05, "cloth area not preserved: {m}");
    assert!(m["layers_median"].as_f64().unwrap() >= 3.0, "layers do not stack: {m}");
    assert!(m["height_max"].as_f64().unwrap() > 3.0 * 0.003, "four layers of 3 mm stand higher: {m}");
    // Each step shows the frame it grounded on and the one after it.
    for step in ["pick_right", "place_left", "pick_top", "place_bottom"] {
        let f = &done(&events, step)["detail"]["frames"];
        for which in ["before", "after"] {
            let id = f[which].as_u64().unwrap_or_else(|| panic!("{step}: no {which} frame"));
            assert!(dir.path().join(format!("run/frames/{id}/rgb.png")).exists());
        }
    }
    let html = std::fs::read_to_string(dir.path().join("run/report.html")).unwrap();
    assert!(html.contains("goal reached"), "the report shows the score");
}

#[test]
fn a_short_t_shirt_gets_its_sleeves_in_and_is_folded_in_half() {
    let dir = tempfile::tempdir().unwrap();
    let (events, log) = organize_world(dir.path(), "short_T-shirt", &[]);
    assert_eq!(events.iter().find(|e| e["event"] == "run_finished").unwrap()["outcome"], "succeeded", "{log}");
    assert_grounded_at_rest(&events);
    let sleeves = grasp_points(executed(&events, "grasp_sleeves")[0]);
    let shoulders = grasp_points(executed(&events, "grasp_shoulders")[0]);
    // Sleeves far out on both sides; the shoulders nearer the middle.
    let spread = |v: &[[f64; 3]]| (v[0][1] - v[1][1]).abs();
    assert!(spread(&sleeves) > 0.45 && spread(&shoulders) < 0.3, "{sleeves:?} {shoulders:?}");
    let m = &scored(&events)["measures"];
    assert_eq!(scored(&events)["success"], true, "{m}");
    assert!(m["coverage"].as_f64().unwrap() < 0.55, "{m}");
    assert!(m["layers_median"].as_f64().unwrap() >= 2.0, "{m}");
    assert!(m["area_change"].as_f64().unwrap() < 0.05, "{m}");
}

/// A pair of socks, seeded scene 1002: the right sock laid on the left one, the pair is rolled
/// from the toes. Taken where the toe was grounded, one fingertip came down on the stack and
/// the pads closed on the top sock alone; pinched across the toe, both fingertips come down
/// on the table beside it and the pads close on both socks.
#[test]
fn a_pair_of_socks_is_rolled_with_both_toes_pinched_across() {
    let dir = tempfile::tempdir().unwrap();
    let (events, log) = organize_world(dir.path(), "socks", &["--randomise", "--seed", "1002"]);
    let roll = done(&events, "roll_pair");
    let d = &roll["detail"];
    let (arm, pinched) = d["pinched"].as_object().unwrap().iter().next().unwrap_or_else(|| panic!("{log}"));
    let grounded = &d["grasps"][arm]["point_world"];
    let moved = (pinched[0].as_f64().unwrap() - grounded[0].as_f64().unwrap())
        .hypot(pinched[1].as_f64().unwrap() - grounded[1].as_f64().unwrap());
    assert!(moved <= 0.03 + 1e-6, "{pinched} from {grounded}");
    // Two layers or more between the pads (one sock's cloth is 3 mm).
    assert!(d["grasp_check"]["widths_m"][arm].as_f64().unwrap() >= 0.0055, "{d}");
    let m = &scored(&events)["measures"];
    assert_eq!(scored(&events)["success"], true, "{m}");
    assert!(m["coverage"].as_f64().unwrap() <= 0.45, "{m}");
}

/// Curtains, seeded scene 3002, 0.74 m across: folded top onto bottom first, each arm taking
/// the far corner on its own side, then the half, as wide and half as deep, right onto left.
/// Folded, the half lies beside the arms' bases, where a top-down hand cannot come down on
/// its near corner: it is drawn away from the arms by its far edge, then folded.
#[test]
fn curtains_are_folded_top_onto_bottom_then_drawn_away_from_the_arms_and_folded_right_onto_left() {
    let dir = tempfile::tempdir().unwrap();
    let (events, log) = organize_world(dir.path(), "curtains", &["--randomise", "--seed", "3002"]);
    assert_eq!(steps_done(&events, &["pull_flat"]), ["pick_top", "place_bottom", "pick_right", "place_left"], "{log}");
    assert_each_arm_on_its_side(&events, "pick_top", 0.55);
    assert_drawn_away(&events, "pick_right", &log);
    assert_folded_in_quarters(&events, "straighten_and_fold");
}

/// The steps done, in order, but those of `skip`.
fn steps_done<'a>(events: &'a [Value], skip: &[&str]) -> Vec<&'a str> {
    events
        .iter()
        .filter(|e| e["event"] == "step_executed" && e["outcome"] == "done")
        .filter_map(|e| e["step"].as_str())
        .filter(|s| !skip.contains(s))
        .collect()
}

/// Each arm took `step`'s cloth on its own side of the object, farther out than `x` (m).
fn assert_each_arm_on_its_side(events: &[Value], step: &str, x: f64) {
    let grasps = &done(events, step)["detail"]["grasps"];
    for (arm, side) in [("left", 1.0), ("right", -1.0)] {
        let p = &grasps[arm]["point_world"];
        assert!(p[1].as_f64().unwrap() * side > 0.0 && p[0].as_f64().unwrap() > x, "{arm}: {p}");
    }
}

/// `step` recovered by drawing the object away from the arms by its far edge.
fn assert_drawn_away(events: &[Value], step: &str, log: &str) {
    let drawn = executed(events, step)
        .into_iter()
        .filter_map(|e| e["reason"].as_str())
        .find(|r| r.contains("away from the arms"))
        .unwrap_or_else(|| panic!("no drag away from the arms: {log}"));
    assert!(drawn.contains("far edge"), "{drawn}");
}

/// The run ended with `plan` and reached its goal, folded in quarters: a median of 3 layers
/// or more, on 0.4 of the footprint or less.
fn assert_folded_in_quarters(events: &[Value], plan: &str) {
    let s = scored(events);
    assert_eq!((s["plan"].as_str(), &s["success"]), (Some(plan), &Value::Bool(true)), "{s}");
    let m = &s["measures"];
    assert!(m["layers_median"].as_f64().unwrap() >= 3.0 && m["coverage"].as_f64().unwrap() <= 0.4, "{m}");
}

/// Long pants, seeded scene 3001: the waist onto the legs first, each arm taking the waist
/// corner on its own side; then the half right onto left by the fold edge's right corner and
/// the hem's, two points apart where the folded template laid them on each other before. The
/// half lies beside the bases, where the place that follows would lay the hem corner too near
/// the left arm's base: the grasp is refused up front, and the pants are drawn away first.
#[test]
fn pants_are_folded_waist_onto_legs_then_drawn_away_from_the_arms_and_folded_by_the_fold_edges_corner() {
    let dir = tempfile::tempdir().unwrap();
    let (events, log) = organize_world(dir.path(), "pants", &["--randomise", "--seed", "3001"]);
    assert_eq!(steps_done(&events, &[]), ["grasp_waist", "waist_to_legs", "pick_right", "place_left"], "{log}");
    assert_each_arm_on_its_side(&events, "grasp_waist", 0.6);
    let refused = executed(&events, "pick_right")
        .into_iter()
        .flat_map(|e| e["detail"]["candidates"].as_array().cloned().unwrap_or_default())
        .flat_map(|c| c["unreachable"].as_object().cloned().unwrap_or_default().into_values())
        .any(|why| why.as_str().is_some_and(|w| w.contains("a fold across the table is not laid within")));
    assert!(refused, "no grasp refused for a place beside the base: {log}");
    assert_drawn_away(&events, "pick_right", &log);
    // The fold edge's corner and the hem's: far apart along the half.
    let picks = grasp_points(done(&events, "pick_right"));
    assert!((picks[0][0] - picks[1][0]).abs() > 0.15, "{picks:?}");
    assert_folded_in_quarters(&events, "waist_then_legs");
}

/// A bag, seeded scene 1001: taken at the top of its strap, where the camera sees the table
/// through the loop, and threaded on the cell's hook; once the hand let go and parked, it
/// hangs from the peg by the strap.
#[test]
fn a_bag_taken_by_its_strap_is_threaded_on_the_hook_and_hangs_from_it() {
    let dir = tempfile::tempdir().unwrap();
    let (events, log) = organize_world(dir.path(), "bag", &["--randomise", "--seed", "1001"]);
    assert_eq!(events.iter().find(|e| e["event"] == "run_finished").unwrap()["outcome"], "succeeded", "{log}");
    assert_grounded_at_rest(&events);
    let hang = done(&events, "hang_bag");
    let phases: Vec<&str> =
        hang["detail"]["commands"].as_array().unwrap().iter().filter_map(|c| c["phase"].as_str()).collect();
    assert!(phases.contains(&"thread") && !phases.contains(&"drape"), "{phases:?}");
    let m = &scored(&events)["measures"];
    assert_eq!(scored(&events)["success"], true, "{m}");
    assert!(m["lifted"].as_f64().unwrap() >= 0.5, "{m}");
    // The strap lies over the peg (0.46 m up, 8 mm thick); no hand holds it.
    let top = m["height_max"].as_f64().unwrap();
    assert!((0.46..0.50).contains(&top), "the highest cloth at {top} m: {m}");
}

/// A strategy of one towel fold with two plans: plan A retries its grasp once, then plan B.
const MISS_STRATEGY: &str = r#"
category: towel
plans:
  - id: A
    steps:
      - { id: pick_a, prompt: pick, arms: both, regions: 2, action: grasp, side: right, retries: 1 }
      - { id: place_a, prompt: place, arms: both, regions: 2, action: place, side: left, continues: pick_a }
  - id: B
    steps:
      - { id: pick_b, prompt: pick, arms: both, regions: 2, action: grasp, side: right }
      - { id: place_b, prompt: place, arms: both, regions: 2, action: place, side: left, continues: pick_b }
goal:
  ideal: [{ line: vertical_centre, moving: right }]
  success: { coverage_max: 0.7, layers_median_min: 2 }
"#;

/// Pick answers (pixels of the cell's 640 x 480 view): twice on the bare table right of the
/// towel, then on its right corners; the place on its left corners.
const MISS_SCRIPT: &str = r#"
size: [640, 480]
prompts:
  pick:
    - blobs: [{ x: 600, y: 150, sigma: 6 }, { x: 600, y: 330, sigma: 6, peak: 0.95 }]
    - blobs: [{ x: 600, y: 150, sigma: 6 }, { x: 600, y: 330, sigma: 6, peak: 0.95 }]
    - blobs: [{ x: 455, y: 150, sigma: 6 }, { x: 455, y: 330, sigma: 6, peak: 0.95 }]
  place:
    - blobs: [{ x: 185, y: 150, sigma: 6 }, { x: 185, y: 330, sigma: 6, peak: 0.95 }]
"#;

#[test]
fn a_missed_grasp_is_caught_before_any_place_then_retried_then_the_alternative_runs() {
    let dir = tempfile::tempdir().unwrap();
    let strategies = dir.path().join("strategies");
    std::fs::create_dir_all(&strategies).unwrap();
    std::fs::write(strategies.join("towel.yaml"), MISS_STRATEGY).unwrap();
    let script = dir.path().join("script.yaml");
    std::fs::write(&script, MISS_SCRIPT).unwrap();
    let (events, log) = organize_world(
        dir.path(),
        "towel",
        &["--plugin", "scripted", "--script", script.to_str().unwrap(), "--strategies", strategies.to_str().unwrap()],
    );
    // Plan A: both attempts close on the bare table; each miss is recorded with the widths.
    let a = executed(&events, "pick_a");
    assert_eq!(a.len(), 2, "{log}");
    for attempt in &a {
        assert_eq!(attempt["outcome"], "infeasible", "{attempt}");
        assert!(attempt["reason"].as_str().unwrap().contains("grasp missed"), "{attempt}");
        let check = &attempt["detail"]["grasp_check"];
        assert_eq!(check["held"], false);
        for (_, w) in check["widths_m"].as_object().unwrap() {
            assert!(w.as_f64().unwrap() < check["min_width_m"].as_f64().unwrap());
        }
        // Nothing after the grasp ran: no lift with an empty gripper, and no fold.
        let commands = attempt["detail"]["commands"].as_array().unwrap();
        let sent: Vec<&str> =
            commands.iter().filter(|c| c["outcome"] != "not_sent").map(|c| c["phase"].as_str().unwrap()).collect();
        assert!(sent.contains(&"grasp") && !sent.contains(&"lift") && !sent.contains(&"fold"), "{sent:?}");
        // The lift stays in the record, planned and never sent.
        assert!(commands.iter().any(|c| c["phase"] == "lift" && c["outcome"] == "not_sent"));
        assert!(attempt["detail"]["recovery"].as_array().unwrap().iter().any(|c| c["phase"] == "release"));
    }
    assert!(executed(&events, "place_a").is_empty(), "plan A never placed");
    assert!(events.iter().any(|e| e["event"] == "plan_abandoned" && e["plan"] == "A"));
    // Plan B grasps the towel, checks it holds, and folds it.
    let b = executed(&events, "pick_b");
    assert_eq!(b[0]["outcome"], "done", "{log}");
    assert_eq!(b[0]["detail"]["grasp_check"]["held"], true);
    let place = executed(&events, "place_b");
    assert_eq!(place[0]["outcome"], "done");
    // Every fold in the record follows a grasp check that found cloth.
    let folds = events
        .iter()
        .filter(|e| e["event"] == "step_executed")
        .filter(|e| e["detail"]["commands"].as_array().is_some_and(|c| c.iter().any(|c| c["phase"] == "fold")))
        .count();
    assert_eq!(folds, 1);
    let s = scored(&events);
    assert_eq!(s["success"], true, "{s}");
    assert!(s["measures"]["coverage"].as_f64().unwrap() < 0.7);
}

#[test]
fn world_unit_tests_pass() {
    let out = std::process::Command::new(crate::common::python())
        .args(["-m", "unittest", "discover", "-s", "tests", "-t", "."])
        .current_dir(repo("robots/world"))
        .output()
        .expect("run python");
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "world unit tests failed:\n{text}");
    assert!(text.contains("OK"), "{text}");
}

#[test]
fn the_world_refuses_a_bad_scene_with_its_reason() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("scene.json"), r#"{"schema": "agdo.world-scene/0"}"#).unwrap();
    let out = std::process::Command::new(crate::common::python())
        .args(["-m", "agdo_world", "--scene"])
        .arg(dir.path().join("scene.json"))
        .env("PYTHONPATH", repo("robots/world"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("schema") && err.contains("agdo.world-scene/1"), "{err}");
}

/// The franky-sim rig (the Python driver over two simulated FR3s speaking libfranka's
/// protocol) with the world beside it: the driver closes each gripper on what the world says
/// lies between its fingers. Shorts, plan A: the right leg onto the left.
#[test]
fn shorts_are_folded_through_the_franky_sim_rig() {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};
    let dir = tempfile::tempdir().unwrap();
    let port = agdo_robots::config::free_loopback_port().unwrap();
    let safety =
        r#"{"table_floor_z": -0.011, "workspace_min": [0.05, -0.75, -0.011], "workspace_max": [0.8, 0.75, 0.75]}"#;
    let mut rig = Command::new(crate::common::python())
        .args(["-m", "agdo_fr3_driver.franky_sim_rig", "--rig", "fsim", "--listen", &format!("tcp/127.0.0.1:{port}")])
        .args(["--safety", safety, "--world-grasp", "agdo/fsim/world/grasp"])
        .env("PYTHONPATH", repo("robots/driver"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start the franky-sim rig");
    let stdout = rig.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if line.trim() == "ready" {
                let _ = tx.send(());
            }
        }
    });
    rx.recv_timeout(std::time::Duration::from_secs(120)).expect("the franky-sim rig printed `ready`");
    let settings = dir.path().join("settings.json5");
    std::fs::write(
        &settings,
        format!(
            "{{prefix: \"agdo\", rig: \"fsim\", mode: \"peer\", connect: [\"tcp/127.0.0.1:{port}\"], listen: [], \
             multicast_scouting: false, gossip: false, safety: {safety}}}"
        ),
    )
    .unwrap();
    let (events, log) = organize_world(
        dir.path(),
        "shorts",
        &[
            "--robot",
            "zenoh",
            "--zenoh",
            settings.to_str().unwrap(),
            "--settle-timeout",
            "120",
            "--state-timeout-ms",
            "3000",
        ],
    );
    drop(rig.stdin.take());
    let _ = rig.wait();
    assert_eq!(events.iter().find(|e| e["event"] == "run_finished").unwrap()["outcome"], "succeeded", "{log}");
    assert_grounded_at_rest(&events);
    let pick = executed(&events, "pick_right");
    assert_eq!(pick[0]["detail"]["grasp_check"]["held"], true, "{log}");
    let s = scored(&events);
    assert_eq!(s["success"], true, "{s}");
    assert!(s["measures"]["coverage"].as_f64().unwrap() < 0.65, "{s}");
}

/// A long T-shirt, seeded scene 1: the sleeves fold in; the folded shirt is grounded against
/// the template folded the same way (the flat one fits it at 0.26, under the step's 0.3), so
/// the shoulders are found; they lie beyond the arms' motions, and the record says so per arm
/// and candidate before anything moves. Then the shoulders are folded onto the hem as seen
/// before they were taken (the hands over the collar put a fit of the frame of now off), and,
/// the hem lying beside the arms' bases, short of it: the shirt is folded in half.
#[test]
fn a_long_t_shirt_with_its_sleeves_in_is_grounded_folded_and_its_reach_explained() {
    let dir = tempfile::tempdir().unwrap();
    let (events, log) = organize_world(dir.path(), "long_T-shirt", &["--randomise", "--seed", "1"]);
    assert_eq!(done(&events, "sleeves_to_center")["outcome"], "done", "{log}");
    let grounded: Vec<&Value> =
        events.iter().filter(|e| e["event"] == "step" && e["step"] == "grasp_shoulders").collect();
    assert!(!grounded.is_empty(), "{log}");
    assert!(grounded.iter().all(|e| e["confidence"].as_f64().unwrap() >= 0.3), "{grounded:?}");
    let shoulders = executed(&events, "grasp_shoulders");
    let first = shoulders.first().unwrap_or_else(|| panic!("grasp_shoulders never executed: {log}"));
    if first["outcome"] == "infeasible" {
        let reason = first["reason"].as_str().unwrap();
        assert!(reason.contains("cannot make the step's motion"), "{reason}");
        let candidates = first["detail"]["candidates"].as_array().unwrap();
        assert!(candidates.iter().any(|c| c["unreachable"].is_object()), "{candidates:?}");
    }
    let hem = events.iter().rfind(|e| e["event"] == "step" && e["step"] == "shoulders_to_hem").unwrap();
    let shoulders = events.iter().rfind(|e| e["event"] == "step" && e["step"] == "grasp_shoulders").unwrap();
    assert_eq!(hem["frame"], shoulders["frame"], "the hem grounded on the view before the grasp: {hem}");
    assert!(hem["before_grasp"]["confidence"].as_f64().unwrap() < hem["confidence"].as_f64().unwrap(), "{hem}");
    let fold = done(&events, "shoulders_to_hem");
    assert!(fold["detail"]["place_inset"].as_f64().unwrap() > 0.05, "folded short of the hem: {fold}");
    let s = scored(&events);
    assert_eq!(s["success"], true, "{s}");
}

/// A dress, seeded scene 3001, its sleeves brought in first (the strategy the shipped one
/// tries second): with its sleeves folded in, the cloth bunches at the
/// shoulders and the shoulder grasp misses. It is tried again with the hand turned a quarter
/// turn, so that the tips come down along the fold; when that misses too, also 3 cm further
/// in, off the ridge. The dress is then folded in half, in the goal's shape (its layers vary
/// with the world's numerics: 2 where one virtualenv was built, 1 where another was).
#[test]
fn a_missed_grasp_is_tried_again_turned_a_quarter_turn_and_further_in() {
    let dir = tempfile::tempdir().unwrap();
    let sleeves_first = repo("tests/strategies/sleeves-first");
    let (events, log) = organize_world(
        dir.path(),
        "dress",
        &["--randomise", "--seed", "3001", "--strategies", sleeves_first.to_str().unwrap()],
    );
    let shoulders = executed(&events, "grasp_shoulders");
    let missed = shoulders.iter().position(|e| e["reason"].as_str().is_some_and(|r| r.starts_with("grasp missed")));
    let missed = missed.unwrap_or_else(|| panic!("no missed grasp to retry: {log}"));
    // The turned retry missed as well; the third try took the shoulders.
    let outcomes: Vec<&Value> = shoulders[missed..].iter().map(|e| &e["outcome"]).collect();
    assert_eq!(outcomes, ["infeasible", "infeasible", "done"], "{log}");
    let retried = shoulders[missed + 2];
    let turn = retried["detail"]["turned"].as_f64().unwrap();
    assert!((turn - std::f64::consts::FRAC_PI_2).abs() < 1e-9, "{retried}");
    // Each arm's yaw is a quarter turn (or three) from the yaw it missed with.
    let yaws = |e: &Value| -> Vec<f64> {
        e["detail"]["commands"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|c| c["phase"] == "descend")
            .map(|c| {
                let q = &c["action"]["pose"]["orientation"];
                let (x, y) = (q[0].as_f64().unwrap(), q[1].as_f64().unwrap());
                2.0 * y.atan2(x)
            })
            .collect()
    };
    for (a, b) in yaws(shoulders[missed]).iter().zip(yaws(retried)) {
        let d = (b - a).rem_euclid(std::f64::consts::PI);
        assert!((d - std::f64::consts::FRAC_PI_2).abs() < 1e-6, "turned by {d} rad: {retried}");
    }
    // After the second miss it also comes down 3 cm further in on the dress than the point
    // grounded, off the ridge that the cloth bunched at its shoulders makes.
    assert_eq!(retried["detail"]["shifted_in_m"], 0.03, "{retried}");
    let commands = retried["detail"]["commands"].as_array().unwrap();
    for arm in ["left", "right"] {
        let c = commands.iter().find(|c| c["phase"] == "descend" && c["arm"] == arm).unwrap();
        let g = &retried["detail"]["grasps"][arm];
        // The descent's target back in the world: the grasp's world point less its base-frame one.
        let (w, b, p) = (&g["point_world"], &g["pose_base"]["position"], &c["action"]["pose"]["position"]);
        let d = [0, 1].map(|i| p[i].as_f64().unwrap() - b[i].as_f64().unwrap());
        assert!((d[0].hypot(d[1]) - 0.03).abs() < 1e-3, "{arm} arm came down {d:?} from {w}");
    }
    done(&events, "shoulders_to_hem");
    let m = &scored(&events)["measures"];
    assert!(m["coverage"].as_f64().unwrap() < 0.6, "{m}");
    assert!(m["iou"].as_f64().unwrap() >= 0.55, "{m}");
    assert!(m["area_change"].as_f64().unwrap() < 0.05, "{m}");
}

/// Busy loops for as long as the guard lives: the machine loaded beside a run. They run at
/// nice 5 (about a third of a core's share each against a normal process), so that the
/// timing-sensitive tests running beside this one in the suite keep their margins.
struct Load(Vec<std::process::Child>);

impl Load {
    fn start(n: usize) -> Self {
        Self(
            (0..n)
                .map(|_| {
                    std::process::Command::new("nice")
                        .args(["-n", "5", "sh", "-c", "while :; do :; done"])
                        .spawn()
                        .expect("a busy loop")
                })
                .collect(),
        )
    }
}

impl Drop for Load {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

#[test]
fn a_seeded_world_run_repeats_its_decisions_and_score_under_load_and_replays() {
    // The same randomised scene twice, the second time with two busy loops on the cores: on
    // the cell's one clock every grounding, grasp point, command, outcome, the score and the
    // world's simulated time, steps and frames are the same; only wall-clock figures differ.
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let extra = ["--randomise", "--seed", "4"];
    let (first, log) = organize_world(a.path(), "shorts", &extra);
    let (second, loaded_log) = {
        let _load = Load::start(2);
        organize_world(b.path(), "shorts", &extra)
    };
    assert_eq!(first.iter().find(|e| e["event"] == "run_config").unwrap()["clock"], "lockstep", "{log}");
    let (ta, tb) = (record::timeless(&first, &a.path().join("run")), record::timeless(&second, &b.path().join("run")));
    assert_eq!(record::first_difference(&ta, &tb), None, "the loaded run differs:\n{log}\n{loaded_log}");
    // The comparison is not empty: grasps, commands and a score were compared.
    let commands: usize = first
        .iter()
        .filter(|e| e["event"] == "step_executed")
        .map(|e| e["detail"]["commands"].as_array().map_or(0, Vec::len))
        .sum();
    assert!(commands >= 8, "only {commands} commands compared");
    assert!(scored(&first)["measures"]["iou"].as_f64().is_some(), "{}", scored(&first));
    let stats = first.iter().find(|e| e["event"] == "world_stats").unwrap();
    assert!(stats["steps"].as_u64().unwrap() > 100 && stats["frames"].as_u64().unwrap() > 3, "{stats}");
    // The stamps are simulated time: the frames grounded on are stamped the same in both runs
    // relative to the clock's start.
    let rel = |events: &[Value]| -> Vec<u64> {
        let start = events.iter().find_map(|e| e["capture"]["stamp_ms"].as_u64()).unwrap();
        events.iter().filter_map(|e| e["capture"]["stamp_ms"].as_u64()).map(|t| t - start).collect()
    };
    assert_eq!(rel(&first), rel(&second));
    // `agdo replay` of the world run, on its recorded frames, reproduces its decisions.
    let out =
        agdo(&["replay", a.path().join("run").to_str().unwrap(), "--out", a.path().join("replay").to_str().unwrap()]);
    let (stdout, stderr) = text(&out);
    assert!(out.status.success() && stdout.contains("replay: no differences"), "{stdout}\n{stderr}");
}
