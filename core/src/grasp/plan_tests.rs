//! Reference solutions of whole-step plans. The camera of the test cell hangs at (0.45, 0, 0.9)
//! looking straight down (fx = fy = 615, principal point (320, 240) at 640x480) with image right
//! towards the robot's right (-y) and image down towards the robot (-x), so a depth pixel
//! (u, v) at depth z lies at world (0.45 - (v - 240) z / 615, -(u - 320) z / 615, 0.9 - z). The
//! arm bases sit at (0, +-0.3, 0) without rotation. Depth is 0.88 m everywhere (cloth surface
//! at z = 0.02), and heatmaps are 224x224 (model resolution), scaled by pixel centres.

use super::{AssignStatus, GraspError, GraspParams, GraspRequest, YawSource, plan_step};
use crate::geometry::{PerArm, parse_calibration};
use crate::strategy::Arms;
use crate::{Arm, DepthImage, Frame, Heatmap, Intrinsics};

/// The example cell: camera 0.9 m above the table, arm bases 0.6 m apart.
const CALIBRATION: &str = include_str!("../../../examples/calibration.yaml");

const TCP: PerArm<[f64; 3]> = PerArm { left: [0.4, 0.25, 0.3], right: [0.4, -0.25, 0.3] };

fn frame(depth: impl Fn(u32, u32) -> f32) -> Frame {
    let data = (0..480u32).flat_map(|v| (0..640u32).map(move |u| (u, v))).map(|(u, v)| depth(u, v)).collect();
    Frame {
        id: 7,
        rgb: image::RgbImage::new(640, 480),
        depth: DepthImage::new(640, 480, data),
        intrinsics: Some(Intrinsics { width: 640, height: 480, fx: 615.0, fy: 615.0, ppx: 320.0, ppy: 240.0 }),
    }
}

/// World point of heatmap pixel (x, y) at depth z, by the formula of the module comment.
fn world_of(x: usize, y: usize, z: f64) -> [f64; 3] {
    let u = (x as f64 + 0.5) * 640.0 / 224.0 - 0.5;
    let v = (y as f64 + 0.5) * 480.0 / 224.0 - 0.5;
    [0.45 - (v - 240.0) * z / 615.0, -(u - 320.0) * z / 615.0, 0.9 - z]
}

fn two_blobs() -> Heatmap {
    let mut h = Heatmap::zeros(224, 224);
    h.add_gaussian_max(56.0, 112.0, 4.0, 1.0);
    h.add_gaussian_max(168.0, 112.0, 4.0, 0.9);
    h
}

fn request<'a>(
    arms: Arms,
    heatmap: &'a Heatmap,
    frame: &'a Frame,
    calibration: &'a crate::geometry::Calibration,
    params: &'a GraspParams,
) -> GraspRequest<'a> {
    GraspRequest {
        step_id: "grasp_hem",
        arms,
        regions: if arms == Arms::Both { 2 } else { 1 },
        side: None,
        heatmap,
        frame,
        calibration,
        tcp: TCP,
        params,
        motion_check: None,
    }
}

fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
    (0..3).all(|i| (a[i] - b[i]).abs() <= tol)
}

#[test]
fn two_blobs_become_a_bimanual_grasp_in_each_base_frame() {
    let calibration = parse_calibration(CALIBRATION, "test").unwrap();
    let params = GraspParams::default();
    let (heat, frame) = (two_blobs(), frame(|_, _| 0.88));
    let plan = plan_step(&request(Arms::Both, &heat, &frame, &calibration, &params)).unwrap();
    assert_eq!(plan.status, AssignStatus::Solved, "{:#?}", plan.solution);
    assert_eq!(plan.candidates.len(), 2);
    assert_eq!(plan.candidates[0].pixel, [56, 112]);
    assert_eq!(
        plan.candidates[0].depth_pixel,
        [56.5 * 640.0 / 224.0 - 0.5, 112.5 * 480.0 / 224.0 - 0.5].map(|v| (v * 1e6f64).round() / 1e6)
    );
    let surface = world_of(56, 112, 0.88);
    assert!(close(plan.candidates[0].point_world.unwrap(), surface, 1e-6), "{:?}", plan.candidates[0]);
    // 5 mm into the cloth.
    let grasp = [surface[0], surface[1], 0.015];
    assert!(close(plan.candidates[0].grasp_world.unwrap(), grasp, 1e-6));
    // Radius: 3 heatmap px = 3 * 640 / 224 depth px at 0.88 m and fx 615.
    assert!((plan.candidates[0].radius.unwrap() - 3.0 * 640.0 / 224.0 * 0.88 / 615.0).abs() < 1e-6);

    let left = &plan.grasps[&Arm::Left];
    assert_eq!(left.candidate, 0, "the blob on the image left (+y) goes to the left arm");
    assert!(close(left.point_world, grasp, 2e-5));
    assert!(close(left.pose.position, [grasp[0], grasp[1] - 0.3, 0.015], 2e-5), "{left:?}");
    assert!(close(left.approach, [grasp[0], grasp[1] - 0.3, 0.015 + 0.08], 2e-5));
    assert!(close(left.retreat, [grasp[0], grasp[1] - 0.3, 0.015 + 0.12], 2e-5));
    assert_eq!((left.pose.yaw, left.yaw_source), (0.0, YawSource::Default), "round blob: yaw 0");
    assert_eq!(left.pose.orientation_xyzw, [1.0, 0.0, 0.0, 0.0]);
    let right = &plan.grasps[&Arm::Right];
    let other = world_of(168, 112, 0.88);
    assert!(close(right.pose.position, [other[0], other[1] + 0.3, 0.015], 2e-5), "{right:?}");
    // The problem is replayable: shoulders 0.333 m above each base.
    assert_eq!(plan.problem.arms.left.as_ref().unwrap().base, [0.0, 0.3, 0.333]);
    assert!(serde_json::to_value(&plan).unwrap()["timings_ms"]["total"].as_f64().unwrap() >= 0.0);
}

#[test]
fn yaw_closes_the_fingers_across_an_elongated_region() {
    let calibration = parse_calibration(CALIBRATION, "test").unwrap();
    let params = GraspParams::default();
    let frame = frame(|_, _| 0.88);
    let blob = |sx: f32, sy: f32| {
        Heatmap::from_fn(224, 224, |x, y| {
            let (dx, dy) = (x as f32 - 150.0, y as f32 - 112.0);
            (-(dx * dx) / (2.0 * sx * sx) - (dy * dy) / (2.0 * sy * sy)).exp()
        })
    };
    // Along image u, i.e. along world y: the fingers close along world x, a quarter turn.
    let heat = blob(8.0, 2.0);
    let plan = plan_step(&request(Arms::Right, &heat, &frame, &calibration, &params)).unwrap();
    let g = &plan.grasps[&Arm::Right];
    assert_eq!(g.yaw_source, YawSource::PrincipalAxis);
    assert!((g.pose.yaw.abs() - std::f64::consts::FRAC_PI_2).abs() < 1e-6, "{g:?}");
    // Along image v, i.e. along world x: the fingers close along y, yaw 0.
    let heat = blob(2.0, 8.0);
    let plan = plan_step(&request(Arms::Right, &heat, &frame, &calibration, &params)).unwrap();
    assert!(plan.grasps[&Arm::Right].pose.yaw.abs() < 1e-6, "{:?}", plan.grasps[&Arm::Right]);
}

#[test]
fn no_valid_depth_drops_every_candidate_and_says_why() {
    let calibration = parse_calibration(CALIBRATION, "test").unwrap();
    let params = GraspParams::default();
    let heat = two_blobs();
    let frame = frame(|_, _| 0.0);
    let plan = plan_step(&request(Arms::Both, &heat, &frame, &calibration, &params)).unwrap();
    assert_eq!(plan.status, AssignStatus::Infeasible);
    assert!(plan.grasps.is_empty());
    // Heatmap (56, 112) -> depth (160.93, 240.57) -> window centred on (161, 241).
    assert_eq!(
        plan.candidates[0].dropped.as_deref(),
        Some("no valid depth in the 7x7 window around depth pixel (161, 241)")
    );
    assert!(plan.candidates.iter().all(|c| c.dropped.is_some() && c.point_world.is_none()));
    assert_eq!(plan.solution.violations[0].constraint, "candidates");
    assert_eq!(plan.solution.violations[0].message, "none of the 2 heatmap peaks has valid depth");
}

#[test]
fn a_depth_hole_drops_one_candidate_and_the_other_arm_acts() {
    let calibration = parse_calibration(CALIBRATION, "test").unwrap();
    let params = GraspParams::default();
    let heat = two_blobs();
    // NaN (no data) around the left blob, which has the higher score.
    let frame = frame(|u, _| if u < 200 { f32::NAN } else { 0.88 });
    let plan = plan_step(&request(Arms::Either, &heat, &frame, &calibration, &params)).unwrap();
    assert_eq!(plan.status, AssignStatus::Solved);
    assert!(plan.candidates[0].dropped.is_some());
    assert_eq!(plan.candidates[1].problem_index, Some(0));
    assert_eq!(plan.grasps.keys().copied().collect::<Vec<_>>(), vec![Arm::Right]);
    assert_eq!(plan.grasps[&Arm::Right].candidate, 1);
}

#[test]
fn missing_depth_is_a_typed_error() {
    let calibration = parse_calibration(CALIBRATION, "test").unwrap();
    let params = GraspParams::default();
    let heat = two_blobs();
    let mut frame = frame(|_, _| 0.88);
    frame.depth = None;
    let err = plan_step(&request(Arms::Both, &heat, &frame, &calibration, &params)).unwrap_err();
    assert_eq!(err, GraspError::MissingDepth { step: "grasp_hem".into(), frame: 7 });
    let bad = GraspParams { reach: -1.0, ..GraspParams::default() };
    let frame = self::frame(|_, _| 0.88);
    let err = plan_step(&request(Arms::Both, &heat, &frame, &calibration, &bad)).unwrap_err();
    assert!(matches!(err, GraspError::BadParams { field: "reach", .. }), "{err}");
}

#[test]
fn the_side_hint_tips_the_choice_between_equal_candidates() {
    // Two equal blobs on the image's right half, one near the top (far from the robot,
    // world x = 0.67) and one near the bottom (x = 0.23); the right TCP sits halfway between,
    // so travel is equal and the side bonus (0.2 times how far towards the side) decides.
    let calibration = parse_calibration(CALIBRATION, "test").unwrap();
    let params = GraspParams::default();
    let frame = frame(|_, _| 0.88);
    let mut heat = Heatmap::zeros(224, 224);
    heat.add_gaussian_max(168.0, 40.0, 4.0, 1.0);
    heat.add_gaussian_max(168.0, 184.0, 4.0, 1.0);
    let mut req = request(Arms::Right, &heat, &frame, &calibration, &params);
    req.tcp.right = [0.45, world_of(168, 40, 0.88)[1], 0.3];
    let chosen = |side| {
        let plan = plan_step(&GraspRequest { side, ..req }).unwrap();
        let g = &plan.grasps[&Arm::Right];
        (plan.candidates[g.candidate].pixel, plan.candidates[g.candidate].side_bonus)
    };
    let (top, bonus) = chosen(Some(crate::strategy::Side::Top));
    assert_eq!(top, [168, 40]);
    let v = 40.5 * 480.0 / 224.0 - 0.5;
    assert!((bonus - 0.2 * (1.0 - v / 480.0)).abs() < 1e-6, "{bonus}");
    assert_eq!(chosen(Some(crate::strategy::Side::Bottom)).0, [168, 184]);
}

/// A motion check that refuses one arm every candidate on one side of the cell.
struct RefuseSide {
    arm: Arm,
    /// Candidates with world y above this are refused to `arm`.
    y_above: f64,
}

impl super::MotionCheck for RefuseSide {
    fn check(&self, arm: Arm, grasp: &super::ArmGrasp, _surface_z: f64) -> Result<(), String> {
        if arm == self.arm && grasp.point_world[1] > self.y_above {
            return Err(format!("fold waypoint 5 out of reach at y {:.3}", grasp.point_world[1]));
        }
        Ok(())
    }
}

#[test]
fn a_candidate_whose_motion_an_arm_cannot_make_goes_to_the_other_arm_or_none() {
    let calibration = parse_calibration(CALIBRATION, "test").unwrap();
    let params = GraspParams::default();
    let (heat, frame) = (two_blobs(), frame(|_, _| 0.88));
    // Either arm: the stronger blob (image left, +y) would go to the left arm, which cannot
    // make that motion; the right arm takes it instead.
    let refuse = RefuseSide { arm: Arm::Left, y_above: 0.0 };
    let req =
        GraspRequest { motion_check: Some(&refuse), ..request(Arms::Either, &heat, &frame, &calibration, &params) };
    let free = plan_step(&GraspRequest { motion_check: None, ..req }).unwrap();
    assert_eq!(free.grasps.keys().copied().collect::<Vec<_>>(), vec![Arm::Left], "{:#?}", free.solution);
    let plan = plan_step(&req).unwrap();
    assert_eq!(plan.status, AssignStatus::Solved, "{:#?}", plan.solution);
    assert!(!plan.grasps.contains_key(&Arm::Left), "{:?}", plan.grasps);
    assert!(plan.candidates[0].unreachable[&Arm::Left].contains("waypoint 5"), "{:?}", plan.candidates[0]);
    assert_eq!(plan.problem.candidates[0].unreachable.len(), 1, "the problem carries the exclusion");
    // Both arms, and the left may take nothing on its own side: no assignment, and the
    // explanation names the motion.
    let none = RefuseSide { arm: Arm::Left, y_above: -1.0 };
    let plan = plan_step(&GraspRequest {
        motion_check: Some(&none),
        ..request(Arms::Both, &heat, &frame, &calibration, &params)
    })
    .unwrap();
    assert_eq!(plan.status, AssignStatus::Infeasible);
    assert!(plan.grasps.is_empty());
    let motion: Vec<_> = plan.solution.violations.iter().filter(|v| v.constraint == "motion").collect();
    assert!(!motion.is_empty() && motion[0].arm == Some(Arm::Left), "{:#?}", plan.solution.violations);
    assert!(plan.solution.explanation().contains("cannot make the step's motion"), "{}", plan.solution.explanation());
}

/// A motion check that refuses every grasp forward of `x_max` (as the safety envelope refuses
/// a TCP beyond its workspace).
struct RefuseBeyond {
    x_max: f64,
}

impl super::MotionCheck for RefuseBeyond {
    fn check(&self, _arm: Arm, grasp: &super::ArmGrasp, _surface_z: f64) -> Result<(), String> {
        if grasp.point_world[0] > self.x_max {
            return Err(format!("approach: TCP x = {:.3} m is outside the workspace", grasp.point_world[0]));
        }
        Ok(())
    }
}

#[test]
fn a_candidate_just_beyond_the_workspace_is_checked_and_grasped_inside_it() {
    let calibration = parse_calibration(CALIBRATION, "test").unwrap();
    let (heat, frame) = (two_blobs(), frame(|_, _| 0.88));
    let params = GraspParams::default();
    let free = plan_step(&request(Arms::Either, &heat, &frame, &calibration, &params)).unwrap();
    let (point, radius) = (free.problem.candidates[0].point, free.problem.candidates[0].radius);
    // The workspace ends at `x_max`, and the motion check refuses what lies beyond it.
    let plan_within = |x_max: f64| {
        let mut params = GraspParams::default();
        params.workspace.max[0] = x_max;
        let check = RefuseBeyond { x_max };
        plan_step(&GraspRequest {
            motion_check: Some(&check),
            ..request(Arms::Either, &heat, &frame, &calibration, &params)
        })
        .unwrap()
    };
    // The workspace ends a third of the region short of the candidate: its region still
    // reaches into it.
    let x_max = point[0] - radius / 3.0;
    let plan = plan_within(x_max);
    assert_eq!(plan.status, AssignStatus::Solved, "{:#?}", plan.solution);
    assert!(plan.candidates[0].unreachable.is_empty(), "{:?}", plan.candidates[0]);
    let g = plan.grasps.values().next().unwrap();
    assert!(g.point_world[0] <= x_max + 1e-6, "grasp at x {} beyond {x_max}", g.point_world[0]);
    assert!(g.point_world[0] > point[0] - radius, "the grasp stays in the candidate's region");
    // A workspace that ends beyond the region's reach leaves the candidate out of the motion.
    let plan = plan_within(point[0] - 1.5 * radius);
    assert!(!plan.candidates[0].unreachable.is_empty(), "{:?}", plan.candidates[0]);
}
