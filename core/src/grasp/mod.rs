//! Bimanual grasp assignment: from a step's affordance heatmap to per-arm grasp poses, as pure
//! functions over the Clarabel interior-point solver (no libtorch).
//!
//! The pipeline, one module per stage: [`candidates`] finds heatmap peaks by non-maximum
//! suppression and labels their contact regions; [`lift`] takes them to 3D with a robust
//! depth and the calibration, and builds top-down grasp poses; `assign` chooses which arm
//! takes which candidate (a linear program); `refine` places each grasp point (a
//! second-order cone program) and, when the step is infeasible, explains it with an elastic
//! program that names each violated constraint and its amount. [`problem`] and [`solution`]
//! are the JSON-facing problem and answer types of `agdo assign`; [`plan::plan_step`] is the
//! one call the planner makes per step.

mod assign;
pub mod candidates;
pub mod lift;
pub mod plan;
pub mod problem;
mod program;
mod refine;
pub mod solution;
mod solve;

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod plan_tests;
#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests;

pub use candidates::{Peak, PeakParams, find_peaks};
pub use lift::{ArmGrasp, TopDownPose, YawSource};
pub use plan::{
    CandidateRecord, GraspError, GraspParams, GraspPlan, GraspRequest, MotionCheck, PlanTimings, plan_step,
};
pub use problem::{AssignProblem, ProblemError, json_schema, parse_problem};
pub use solution::{ArmAssignment, AssignSolution, AssignStatus, SolverReport, Violation};
pub use solve::solve;
