//! Benchmark of the bimanual grasp assignment: the median and 90th-percentile wall time of
//! solving a two-arm step (assignment LP plus refinement SOCP, Clarabel) with six candidates,
//! of an infeasible two-arm step (plus the elastic explanation), and of a whole `plan_step`
//! from a 224x224 heatmap and a 640x480 depth image. Run with
//! `cargo bench -p agdo-core --bench assign`.

use agdo_core::geometry::{PerArm, parse_calibration};
use agdo_core::grasp::{self, GraspParams, GraspRequest};
use agdo_core::strategy::Arms;
use agdo_core::{DepthImage, Frame, Heatmap, Intrinsics};
use std::hint::black_box;
use std::time::Instant;

/// The example cell: camera 0.9 m above the table, arm bases 0.6 m apart.
const CALIBRATION: &str = include_str!("../../examples/calibration.yaml");

fn two_arm_problem(separation: f64) -> grasp::AssignProblem {
    let text = format!(
        r#"{{"step": {{"id": "grasp_sleeve", "arms": "both", "regions": 2}},
        "arms": {{"left":  {{"base": [0.0, 0.3, 0.333], "tcp": [0.4, 0.25, 0.3]}},
                  "right": {{"base": [0.0, -0.3, 0.333], "tcp": [0.4, -0.25, 0.3]}}}},
        "candidates": [
          {{"point": [0.5, 0.2, 0.02], "score": 0.9, "radius": 0.02}},
          {{"point": [0.5, -0.2, 0.02], "score": 0.8, "radius": 0.02}},
          {{"point": [0.7, 0.0, 0.02], "score": 0.3, "radius": 0.02}},
          {{"point": [0.35, 0.1, 0.03], "score": 0.6, "radius": 0.02}},
          {{"point": [0.6, -0.35, 0.01], "score": 0.5, "radius": 0.02}},
          {{"point": [0.45, 0.4, 0.02], "score": 0.7, "radius": 0.02}}],
        "table_z": 0.0, "workspace": {{"min": [0.0, -1.0, 0.0], "max": [1.0, 1.0, 0.5]}},
        "min_separation": {separation}}}"#
    );
    match grasp::parse_problem(&text) {
        Ok(p) => p,
        Err(e) => panic!("benchmark problem: {e}"),
    }
}

/// Median and 90th percentile in milliseconds of `runs` calls of `f`, after a warm-up.
fn time(runs: usize, mut f: impl FnMut()) -> (f64, f64) {
    for _ in 0..runs / 10 + 1 {
        f();
    }
    let mut samples: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    samples.sort_by(f64::total_cmp);
    (samples[runs / 2], samples[runs * 9 / 10])
}

fn main() {
    let solved = two_arm_problem(0.15);
    let check = grasp::solve(&solved).map(|s| s.status);
    let infeasible = two_arm_problem(1.2);
    let check_infeasible = grasp::solve(&infeasible).map(|s| s.status);
    println!("two-arm step, 6 candidates: {check:?}; with min_separation 1.2 m: {check_infeasible:?}");

    let (median, p90) = time(500, || {
        black_box(grasp::solve(black_box(&solved)).ok());
    });
    println!("assign two-arm step (LP + SOCP):             median {median:.3} ms, p90 {p90:.3} ms (500 runs)");
    let (median, p90) = time(500, || {
        black_box(grasp::solve(black_box(&infeasible)).ok());
    });
    println!("assign infeasible two-arm step (+ elastic):  median {median:.3} ms, p90 {p90:.3} ms (500 runs)");

    let calibration = match parse_calibration(CALIBRATION, "benchmark") {
        Ok(c) => c,
        Err(e) => panic!("{e}"),
    };
    let mut heat = Heatmap::zeros(224, 224);
    heat.add_gaussian_max(56.0, 112.0, 4.0, 1.0);
    heat.add_gaussian_max(168.0, 112.0, 4.0, 0.9);
    heat.add_gaussian_max(110.0, 60.0, 3.0, 0.6);
    let frame = Frame {
        id: 0,
        rgb: image::RgbImage::new(640, 480),
        depth: DepthImage::new(640, 480, vec![0.88; 640 * 480]),
        intrinsics: Some(Intrinsics { width: 640, height: 480, fx: 615.0, fy: 615.0, ppx: 320.0, ppy: 240.0 }),
    };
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
    let status = grasp::plan_step(&request).map(|p| p.status);
    println!("plan_step on a 224x224 heatmap and 640x480 depth: {status:?}");
    let (median, p90) = time(100, || {
        black_box(grasp::plan_step(black_box(&request)).ok());
    });
    println!("plan_step two-arm (peaks, lift, assign, poses): median {median:.3} ms, p90 {p90:.3} ms (100 runs)");
}
