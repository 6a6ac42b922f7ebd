//! One step's grasp plan, the pure function the planner calls: heatmap peaks become 3D
//! candidates (each kept with its pixel, score, depth and points, or dropped with the reason),
//! the candidates and the arms become an [`AssignProblem`], Clarabel assigns and refines, and
//! each assigned arm gets a top-down grasp pose with approach and retreat waypoints in its base
//! frame. Everything a run record needs is in the returned [`GraspPlan`]; only a frame without
//! depth or intrinsics, or bad parameters, is an error.

use super::candidates::{PeakParams, find_peaks};
use super::lift::{ArmGrasp, DepthSample, edge_direction_world, heatmap_to_depth_pixel, robust_depth, top_down_grasp};
use super::problem::{
    ArmSpec, AssignProblem, BoxSpec, CandidateSpec, CostWeights, ProblemArms, ProblemError, StepSpec, acting_arms,
};
use super::solution::{AssignSolution, AssignStatus, round6};
use super::solve::solve;
use crate::geometry::{Calibration, FR3_REACH, PerArm};
use crate::strategy::{Arms, Side, Step};
use crate::{Arm, Frame, Heatmap};
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::Instant;

/// The tunable parameters of grasp planning (metres unless said otherwise).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct GraspParams {
    pub peaks: PeakParams,
    /// Half size of the depth window whose median is a candidate's depth, depth pixels.
    pub depth_window: u32,
    /// Radius of a candidate's region around its peak, heatmap pixels (converted to metres at
    /// the candidate's depth) ...
    pub region_radius_px: f64,
    /// ... but at most this many metres.
    pub max_region_radius: f64,
    /// How far below the measured cloth surface the fingers close.
    pub grasp_depth: f64,
    pub table_z: f64,
    /// Grasp points stay at least this far above the table.
    pub table_clearance: f64,
    /// Height of the approach waypoint above the grasp.
    pub approach_height: f64,
    /// Height of the retreat waypoint above the grasp.
    pub retreat_height: f64,
    /// World-frame box every grasp point must lie in.
    pub workspace: BoxSpec,
    pub min_separation: f64,
    /// Reach of each arm from its shoulder point.
    pub reach: f64,
    pub weights: CostWeights,
    /// Score bonus for a candidate at the far end of the step's side hint, in image terms.
    pub side_weight: f64,
}

impl Default for GraspParams {
    fn default() -> Self {
        Self {
            peaks: PeakParams::default(),
            depth_window: 3,
            region_radius_px: 3.0,
            max_region_radius: 0.03,
            grasp_depth: 0.005,
            table_z: 0.0,
            table_clearance: super::problem::default_table_clearance(),
            approach_height: 0.08,
            retreat_height: 0.12,
            workspace: BoxSpec { min: [0.05, -0.75, 0.0], max: [0.95, 0.75, 0.6] },
            min_separation: 0.15,
            reach: FR3_REACH,
            weights: CostWeights::default(),
            side_weight: 0.2,
        }
    }
}

/// Everything one step's grasp plan depends on.
#[derive(Debug, Clone, Copy)]
pub struct GraspRequest<'a> {
    pub step_id: &'a str,
    pub arms: Arms,
    /// Contact regions the step needs (1 or 2).
    pub regions: u8,
    pub side: Option<Side>,
    /// The step's affordance heatmap, at any resolution.
    pub heatmap: &'a Heatmap,
    /// The frame it was grounded on: depth aligned to colour, and colour intrinsics.
    pub frame: &'a Frame,
    pub calibration: &'a Calibration,
    /// Each arm's current TCP, world frame.
    pub tcp: PerArm<[f64; 3]>,
    pub params: &'a GraspParams,
    /// Checks each arm's whole motion from each candidate before the assignment; absent, only
    /// the reach sphere and the workspace box rule pairs out.
    pub motion_check: Option<&'a dyn MotionCheck>,
}

/// Whether an arm can make a step's whole motion (approach, descent, grasp, lift, carry,
/// place, the wrist turn it needs) from a candidate grasp: the caller knows the action and
/// the robot's kinematics, the planner asks per candidate and arm.
pub trait MotionCheck {
    /// `Err` names the first command of the motion the arm cannot make, and why.
    fn check(&self, arm: Arm, grasp: &ArmGrasp, surface_z: f64) -> Result<(), String>;
}

impl std::fmt::Debug for dyn MotionCheck + '_ {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("MotionCheck")
    }
}

impl<'a> GraspRequest<'a> {
    /// The request for a strategy step.
    pub fn for_step(
        step: &'a Step,
        heatmap: &'a Heatmap,
        frame: &'a Frame,
        calibration: &'a Calibration,
        tcp: PerArm<[f64; 3]>,
        params: &'a GraspParams,
    ) -> Self {
        Self {
            step_id: step.id.as_str(),
            arms: step.arms,
            regions: step.regions,
            side: step.side,
            heatmap,
            frame,
            calibration,
            tcp,
            params,
            motion_check: None,
        }
    }
}

/// Why no plan could be made at all.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GraspError {
    #[error("step `{step}`: frame {frame} has no depth image; grasping needs depth aligned to colour")]
    MissingDepth { step: String, frame: u64 },
    #[error("step `{step}`: {problem}")]
    Problem { step: String, problem: ProblemError },
    #[error("step `{step}`: grasp parameter `{field}`: {reason}")]
    BadParams { step: String, field: &'static str, reason: String },
}

/// One heatmap peak and what became of it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CandidateRecord {
    /// Peak pixel (x, y) in the heatmap.
    pub pixel: [usize; 2],
    /// The same point in the depth image (u, v).
    pub depth_pixel: [f64; 2],
    /// Mean heat around the peak.
    pub score: f64,
    /// What the side hint added to the score.
    pub side_bonus: f64,
    pub region: u32,
    /// The robust depth used, when there was one.
    pub depth: Option<DepthSample>,
    pub point_camera: Option<[f64; 3]>,
    /// The measured cloth surface, world frame.
    pub point_world: Option<[f64; 3]>,
    /// The grasp point (into the cloth, above the table), world frame.
    pub grasp_world: Option<[f64; 3]>,
    /// Region radius, metres.
    pub radius: Option<f64>,
    /// Index in the assignment problem's candidates, when kept.
    pub problem_index: Option<usize>,
    /// Why it was dropped.
    pub dropped: Option<String>,
    /// Arms that cannot make the step's motion from it, and why.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub unreachable: BTreeMap<Arm, String>,
}

/// Milliseconds per phase of a plan.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PlanTimings {
    pub peaks: f64,
    pub lift: f64,
    pub assign: f64,
    pub poses: f64,
    pub total: f64,
}

/// One step's grasp plan.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GraspPlan {
    pub step: String,
    pub status: AssignStatus,
    /// Which intrinsics were used: `frame` or `calibration`.
    pub intrinsics_from: &'static str,
    pub candidates: Vec<CandidateRecord>,
    /// The problem handed to the solver (replayable with `agdo assign --problem`).
    pub problem: AssignProblem,
    /// The solver's answer: assignment, cost, violations, Clarabel statuses.
    pub solution: AssignSolution,
    /// Per assigned arm, its grasp; empty unless solved.
    pub grasps: BTreeMap<Arm, ArmGrasp>,
    pub timings_ms: PlanTimings,
}

/// `p` moved into the workspace box across the table (x and y, 1 mm inside its faces) when that
/// is at most `radius` away, else `p`: a candidate just beyond the workspace whose region
/// reaches into it is checked where the solver can put its grasp.
fn within_workspace(p: [f64; 3], radius: f64, w: &BoxSpec) -> [f64; 3] {
    const INSIDE: f64 = 0.001;
    let clamp = |v: f64, i: usize| {
        let (lo, hi) = (w.min[i] + INSIDE, w.max[i] - INSIDE);
        if lo <= hi { v.clamp(lo, hi) } else { v }
    };
    let q = [clamp(p[0], 0), clamp(p[1], 1), p[2]];
    if (q[0] - p[0]).hypot(q[1] - p[1]) <= radius { q } else { p }
}

fn ms(since: Instant) -> f64 {
    round6(since.elapsed().as_secs_f64() * 1e3)
}

fn p3(p: Point3<f64>) -> [f64; 3] {
    [round6(p.x), round6(p.y), round6(p.z)]
}

/// How strongly a pixel lies towards `side` of the image, in [0, 1].
fn side_factor(side: Side, [u, v]: [f64; 2], width: f64, height: f64) -> f64 {
    let (x, y) = ((u / width).clamp(0.0, 1.0), (v / height).clamp(0.0, 1.0));
    match side {
        Side::Left => 1.0 - x,
        Side::Right => x,
        Side::Top => 1.0 - y,
        Side::Bottom => y,
        Side::Center => 1.0 - (((x - 0.5).powi(2) + (y - 0.5).powi(2)).sqrt() / 0.5f64.sqrt()),
    }
}

fn check_params(step: &str, p: &GraspParams) -> Result<(), GraspError> {
    let bad = |field: &'static str, reason: String| Err(GraspError::BadParams { step: step.to_owned(), field, reason });
    let positive = [
        ("region_radius_px", p.region_radius_px),
        ("max_region_radius", p.max_region_radius),
        ("reach", p.reach),
        ("peaks.nms_distance", p.peaks.nms_distance),
    ];
    for (field, v) in positive {
        if !(v.is_finite() && v > 0.0) {
            return bad(field, format!("must be positive, got {v}"));
        }
    }
    let non_negative = [
        ("grasp_depth", p.grasp_depth),
        ("approach_height", p.approach_height),
        ("retreat_height", p.retreat_height),
        ("side_weight", p.side_weight),
    ];
    for (field, v) in non_negative {
        if !(v.is_finite() && v >= 0.0) {
            return bad(field, format!("must be >= 0, got {v}"));
        }
    }
    let fractions =
        [("peaks.peak_threshold", p.peaks.peak_threshold), ("peaks.region_threshold", p.peaks.region_threshold)];
    for (field, v) in fractions {
        if !(0.0..=1.0).contains(&v) {
            return bad(field, format!("must be in [0, 1], got {v}"));
        }
    }
    Ok(())
}

/// Plan one step's grasps. See the module documentation.
#[tracing::instrument(skip_all, fields(step = request.step_id, frame = request.frame.id))]
pub fn plan_step(request: &GraspRequest) -> Result<GraspPlan, GraspError> {
    let start = Instant::now();
    let step = request.step_id.to_owned();
    let params = request.params;
    check_params(&step, params)?;
    let depth =
        request.frame.depth.as_ref().ok_or(GraspError::MissingDepth { step: step.clone(), frame: request.frame.id })?;
    let (intrinsics, intrinsics_from) = match request.frame.intrinsics {
        Some(i) => (i, "frame"),
        None => (request.calibration.intrinsics, "calibration"),
    };
    let intrinsics = if (intrinsics.width, intrinsics.height) == (depth.width, depth.height) {
        intrinsics
    } else {
        intrinsics.scaled_to(depth.width, depth.height)
    };
    let heat = request.heatmap;
    let hm_size = [heat.width(), heat.height()];
    let scale =
        [f64::from(depth.width) / heat.width().max(1) as f64, f64::from(depth.height) / heat.height().max(1) as f64];

    let t = Instant::now();
    let peaks = find_peaks(heat, &params.peaks, request.regions);
    let peaks_ms = ms(t);

    let t = Instant::now();
    let low = params.table_z + params.table_clearance;
    let mut records = Vec::with_capacity(peaks.len());
    let mut candidates = Vec::new();
    let mut edges: Vec<Option<Vector3<f64>>> = Vec::new();
    for peak in &peaks {
        let [x, y] = peak.pixel;
        let uv = heatmap_to_depth_pixel(x, y, hm_size, [depth.width, depth.height]);
        let side_bonus = request
            .side
            .map(|s| params.side_weight * side_factor(s, uv, f64::from(depth.width), f64::from(depth.height)))
            .unwrap_or(0.0);
        let mut record = CandidateRecord {
            pixel: peak.pixel,
            depth_pixel: [round6(uv[0]), round6(uv[1])],
            score: round6(peak.score),
            side_bonus: round6(side_bonus),
            region: peak.region,
            depth: None,
            point_camera: None,
            point_world: None,
            grasp_world: None,
            radius: None,
            problem_index: None,
            dropped: None,
            unreachable: BTreeMap::new(),
        };
        match robust_depth(depth, uv[0], uv[1], params.depth_window) {
            Err(reason) => record.dropped = Some(reason),
            Ok(sample) => {
                let z = sample.metres;
                let camera = crate::geometry::deproject(&intrinsics, uv[0], uv[1], z);
                let surface = request.calibration.camera_to_world(camera);
                let grasp = Point3::new(surface.x, surface.y, (surface.z - params.grasp_depth).max(low));
                let radius = (params.region_radius_px * scale[0] * z / intrinsics.fx).min(params.max_region_radius);
                record.depth = Some(DepthSample { metres: round6(z), ..sample });
                record.point_camera = Some(p3(camera));
                record.point_world = Some(p3(surface));
                record.grasp_world = Some(p3(grasp));
                record.radius = Some(round6(radius));
                record.problem_index = Some(candidates.len());
                edges.push(
                    peak.axis.and_then(|a| edge_direction_world(request.calibration, &intrinsics, uv, z, a, scale)),
                );
                candidates.push(CandidateSpec {
                    point: p3(grasp),
                    score: round6(peak.score + side_bonus),
                    radius: round6(radius),
                    region: Some(peak.region),
                    unreachable: BTreeMap::new(),
                });
            }
        }
        records.push(record);
    }
    // The grasp of an arm at a point of a problem candidate: (record index, grasp).
    let grasp_at = |arm: Arm, c: usize, p: [f64; 3]| {
        let record_index = records.iter().position(|r| r.problem_index == Some(c))?;
        let edge = edges.get(c).copied().flatten();
        let point = Point3::new(p[0], p[1], p[2]);
        let (approach, retreat) = (params.approach_height, params.retreat_height);
        Some((record_index, top_down_grasp(request.calibration, arm, record_index, point, edge, approach, retreat)))
    };
    // Each acting arm's whole motion from each candidate, before the solver picks.
    let mut excluded = Vec::new();
    if let Some(check) = request.motion_check {
        for (c, cand) in candidates.iter().enumerate() {
            for &arm in acting_arms(request.arms) {
                // Where the solver may put the grasp: the candidate, or the nearest point of its
                // region inside the workspace when it lies just beyond it.
                let at = within_workspace(cand.point, cand.radius, &params.workspace);
                let Some((record_index, grasp)) = grasp_at(arm, c, at) else { continue };
                let surface = records[record_index].point_world.map(|p| p[2]).unwrap_or(cand.point[2]);
                if let Err(reason) = check.check(arm, &grasp, surface) {
                    tracing::debug!(candidate = c, %arm, %reason, "candidate out of the arm's motion");
                    excluded.push((c, record_index, arm, reason));
                }
            }
        }
    }
    for (c, _, arm, reason) in &excluded {
        candidates[*c].unreachable.insert(*arm, reason.clone());
    }
    let lift_ms = ms(t);

    let arm_spec = |arm: Arm| ArmSpec {
        base: p3(request.calibration.shoulder_in_world(arm)),
        reach: params.reach,
        tcp: *request.tcp.get(arm),
    };
    let problem = AssignProblem {
        step: StepSpec { id: step.clone(), arms: request.arms, regions: request.regions, side: request.side },
        arms: ProblemArms { left: Some(arm_spec(Arm::Left)), right: Some(arm_spec(Arm::Right)) },
        candidates,
        table_z: params.table_z,
        workspace: params.workspace,
        min_separation: params.min_separation,
        table_clearance: params.table_clearance,
        weights: params.weights,
    };
    let t = Instant::now();
    let mut solution = solve(&problem).map_err(|problem| GraspError::Problem { step: step.clone(), problem })?;
    if let (true, Some(v)) = (problem.candidates.is_empty(), solution.violations.first_mut()) {
        v.message = if peaks.is_empty() {
            format!(
                "the heatmap has no peak at or above {} of its maximum {}",
                params.peaks.peak_threshold,
                round6(f64::from(heat.max()))
            )
        } else {
            format!("none of the {} heatmap peaks has valid depth", peaks.len())
        };
    }
    let assign_ms = ms(t);

    let t = Instant::now();
    let mut grasps = BTreeMap::new();
    for (&arm, a) in &solution.assignment {
        if let Some((_, grasp)) = grasp_at(arm, a.candidate, a.point) {
            grasps.insert(arm, grasp);
        }
    }
    for (_, record_index, arm, reason) in excluded {
        records[record_index].unreachable.insert(arm, reason);
    }
    let poses_ms = ms(t);
    let timings_ms =
        PlanTimings { peaks: peaks_ms, lift: lift_ms, assign: assign_ms, poses: poses_ms, total: ms(start) };
    Ok(GraspPlan {
        step,
        status: solution.status,
        intrinsics_from,
        candidates: records,
        problem,
        solution,
        grasps,
        timings_ms,
    })
}
