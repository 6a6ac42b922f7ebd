//! `agdo assign` and the grasp pipeline end to end: the checked-in problem schema, the example
//! calibration and problems, the printed answer against hand-computed solutions, and a plan
//! made from a frame directory on disk that replays through the command.
#![allow(clippy::unwrap_used)]

use crate::common::{agdo, repo, text};
use agdo_core::geometry::{Calibration, PerArm};
use agdo_core::grasp::{self, AssignStatus, GraspParams, GraspRequest};
use agdo_core::strategy::Arms;
use agdo_core::{Arm, DepthImage, Frame, Heatmap, Intrinsics};
use serde_json::Value;

fn run_json(args: &[&str]) -> (Option<i32>, Value, String) {
    let out = agdo(args);
    let (stdout, stderr) = text(&out);
    let value = serde_json::from_str(&stdout).unwrap_or(Value::Null);
    (out.status.code(), value, stderr)
}

fn close(v: &Value, want: f64, tol: f64) -> bool {
    v.as_f64().is_some_and(|got| (got - want).abs() <= tol)
}

fn point_close(v: &Value, want: [f64; 3]) -> bool {
    (0..3).all(|i| close(&v[i], want[i], 2e-5))
}

#[test]
fn checked_in_schema_equals_the_generated_one() {
    let path = repo("schemas/assign-problem.schema.json");
    let on_disk = std::fs::read_to_string(&path).expect("read schemas/assign-problem.schema.json");
    assert!(
        on_disk == grasp::json_schema(),
        "{} is stale: regenerate it with `agdo assign --schema > schemas/assign-problem.schema.json`",
        path.display()
    );
    let out = agdo(&["assign", "--schema"]);
    assert!(out.status.success());
    assert_eq!(text(&out).0, on_disk);
    let schema: Value = serde_json::from_str(&on_disk).unwrap();
    assert_eq!(schema["title"], "AssignProblem");
    assert!(schema.get("additionalProperties").is_none(), "extra fields are allowed");
}

#[test]
fn every_example_problem_parses_and_the_calibration_loads() {
    for name in ["assign-both", "assign-either", "assign-out-of-reach", "assign-too-close"] {
        let text = std::fs::read_to_string(repo(&format!("examples/{name}.json"))).unwrap();
        grasp::parse_problem(&text).unwrap_or_else(|e| panic!("examples/{name}.json: {e}"));
    }
    let c = Calibration::load(&repo("examples/calibration.yaml")).unwrap();
    let below = c.deproject_to_world(&c.intrinsics, 320.0, 240.0, 0.9);
    assert!((below.x - 0.45).abs() < 1e-9 && below.y.abs() < 1e-9 && below.z.abs() < 1e-9, "looks straight down");
    let shoulder = c.shoulder_in_world(Arm::Right);
    assert!(shoulder.x.abs() < 1e-12 && (shoulder.y + 0.3).abs() < 1e-12 && (shoulder.z - 0.333).abs() < 1e-12);
}

#[test]
fn assign_prints_the_documented_json_for_a_two_arm_step() {
    // Hand-computed in core's reference tests: left -> 0, right -> 1, points unchanged,
    // cost = 2 sqrt(0.0909) - 1.7.
    let (code, answer, stderr) = run_json(&["assign", "--problem", "examples/assign-both.json"]);
    assert_eq!(code, Some(0), "{stderr}");
    assert_eq!(answer["status"], "solved");
    assert_eq!(answer["step"], "grasp_sleeve");
    assert_eq!(answer["assignment"]["left"]["candidate"], 0);
    assert_eq!(answer["assignment"]["right"]["candidate"], 1);
    assert!(point_close(&answer["assignment"]["left"]["point"], [0.5, 0.2, 0.02]), "{answer}");
    assert!(point_close(&answer["assignment"]["right"]["point"], [0.5, -0.2, 0.02]), "{answer}");
    assert!(close(&answer["cost"], 2.0 * 0.0909f64.sqrt() - 1.7, 1e-6), "{answer}");
    assert_eq!(answer["violations"], Value::Array(Vec::new()));
    assert_eq!(answer["solver"]["lp"]["status"], "Solved");
    assert_eq!(answer["solver"]["socp"]["status"], "Solved");
    assert!(answer["timings_ms"]["total"].as_f64().is_some());

    let (code, answer, _) = run_json(&["assign", "--problem", "examples/assign-either.json", "--compact"]);
    assert_eq!(code, Some(0));
    assert_eq!(answer["assignment"].as_object().unwrap().keys().collect::<Vec<_>>(), vec!["right"]);
}

#[test]
fn assign_explains_an_infeasible_step_and_exits_2() {
    let (code, answer, _) = run_json(&["assign", "--problem", "examples/assign-out-of-reach.json"]);
    assert_eq!(code, Some(2));
    assert_eq!(answer["status"], "infeasible");
    assert_eq!(answer["assignment"], Value::Object(Default::default()));
    let v = &answer["violations"][0];
    assert_eq!(v["constraint"], "reach");
    assert_eq!(v["arm"], "right");
    assert!(close(&v["amount"], 0.075, 1e-5), "{v}");
    assert_eq!(v["message"], "right arm: target 0.93 m from its base, reach 0.855 m");
    assert_eq!(answer["solver"]["lp"]["status"], "PrimalInfeasible");

    let (code, answer, _) = run_json(&["assign", "--problem", "examples/assign-too-close.json"]);
    assert_eq!(code, Some(2));
    assert_eq!(answer["violations"][0]["constraint"], "separation");
    assert!(close(&answer["violations"][0]["amount"], 0.01, 1e-5));
    assert!(answer["violations"][0].get("arm").is_none());
}

#[test]
fn assign_rejects_a_malformed_problem_naming_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.json");
    let problem = std::fs::read_to_string(repo("examples/assign-both.json"))
        .unwrap()
        .replace("\"radius\": 0.02}", "\"radius\": -1}");
    std::fs::write(&path, problem).unwrap();
    let out = agdo(&["assign", "--problem", path.to_str().unwrap()]);
    let (stdout, stderr) = text(&out);
    assert_eq!(out.status.code(), Some(1));
    assert!(stdout.is_empty());
    assert!(stderr.contains("bad.json") && stderr.contains("candidates[0].radius"), "{stderr}");
    let out = agdo(&["assign", "--problem", "does/not/exist.json"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out).1.contains("reading problem does/not/exist.json"));
}

#[test]
fn a_plan_from_a_frame_directory_replays_through_agdo_assign() {
    // A 640x480 frame of cloth 0.88 m below the example camera (z = 0.02 m on the table) and a
    // 224x224 heatmap with a blob on each side of the image. The grasps match those planned
    // with the calibration's own 640x480 intrinsics.
    let dir = tempfile::tempdir().unwrap();
    let frame = Frame {
        id: 3,
        rgb: image::RgbImage::from_pixel(640, 480, image::Rgb([180, 60, 60])),
        depth: DepthImage::from_millimetres(640, 480, &vec![880u16; 640 * 480]),
        // Written for the 1280x960 colour mode; the plan scales them to the 640x480 depth.
        intrinsics: Some(Intrinsics { width: 1280, height: 960, fx: 1230.0, fy: 1230.0, ppx: 640.0, ppy: 480.0 }),
    };
    frame.save_dir(dir.path()).unwrap();
    let frame = Frame::load_dir(dir.path(), 3, true).unwrap();
    let calibration = Calibration::load(&repo("examples/calibration.yaml")).unwrap();
    let mut heat = Heatmap::zeros(224, 224);
    heat.add_gaussian_max(60.0, 100.0, 4.0, 1.0);
    heat.add_gaussian_max(165.0, 120.0, 4.0, 0.8);
    let params = GraspParams::default();
    let request = GraspRequest {
        step_id: "grasp_sleeve",
        arms: Arms::Both,
        regions: 2,
        side: None,
        heatmap: &heat,
        frame: &frame,
        calibration: &calibration,
        tcp: PerArm { left: [0.4, 0.25, 0.3], right: [0.4, -0.25, 0.3] },
        params: &params,
        motion_check: None,
    };
    let plan = grasp::plan_step(&request).unwrap();
    assert_eq!(plan.status, AssignStatus::Solved, "{:#?}", plan.solution);
    assert_eq!(plan.intrinsics_from, "frame");
    assert!(plan.grasps[&Arm::Left].point_world[1] > 0.0 && plan.grasps[&Arm::Right].point_world[1] < 0.0);
    assert!(plan.grasps.values().all(|g| (g.point_world[2] - 0.015).abs() < 1e-6), "5 mm into the cloth");
    let mut own = frame.clone();
    own.intrinsics = None;
    let reference = grasp::plan_step(&GraspRequest { frame: &own, ..request }).unwrap();
    assert_eq!(reference.intrinsics_from, "calibration");
    assert_eq!(reference.grasps, plan.grasps);

    let problem_path = dir.path().join("problem.json");
    std::fs::write(&problem_path, serde_json::to_string(&plan.problem).unwrap()).unwrap();
    let (code, answer, stderr) = run_json(&["assign", "--problem", problem_path.to_str().unwrap()]);
    assert_eq!(code, Some(0), "{stderr}");
    let mut replayed = answer["assignment"].clone();
    let mut planned = serde_json::to_value(&plan.solution.assignment).unwrap();
    for arm in ["left", "right"] {
        assert!(point_close(&replayed[arm]["point"], serde_json::from_value(planned[arm]["point"].clone()).unwrap()));
        replayed[arm]["point"] = Value::Null;
        planned[arm]["point"] = Value::Null;
        replayed[arm]["shift"] = Value::Null;
        planned[arm]["shift"] = Value::Null;
    }
    assert_eq!(replayed, planned);
}
