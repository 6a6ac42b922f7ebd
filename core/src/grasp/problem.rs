//! The assignment problem of one step, as the JSON that `agdo assign --problem` reads and the
//! planner builds from a heatmap: the acting arms (reach sphere and current TCP), the 3D
//! candidates (a disc of `radius` around each point, a heat score, a region label), the table
//! height, the workspace box and the minimum gripper separation. All positions are metres in
//! one world frame with +z up and +y to the robot's left. Extra fields are allowed and ignored;
//! the JSON schema checked in at `schemas/assign-problem.schema.json` comes from these types.
//!
//! ```
//! let text = r#"{"step": {"id": "grasp_towel", "arms": "right", "regions": 1},
//!   "arms": {"right": {"base": [0.0, -0.3, 0.333], "reach": 0.855, "tcp": [0.4, -0.3, 0.3]}},
//!   "candidates": [{"point": [0.5, -0.2, 0.02], "score": 0.9, "radius": 0.02}],
//!   "table_z": 0.0, "workspace": {"min": [0.1, -0.7, 0.0], "max": [0.9, 0.7, 0.5]},
//!   "min_separation": 0.15}"#;
//! let problem = agdo_core::inputs::parse_assign_problem(text).unwrap();
//! assert_eq!(problem.candidates.len(), 1);
//! ```

use crate::Arm;
use crate::geometry::FR3_REACH;
use crate::strategy::{Arms, Side};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Most candidates one problem may hold (the planner keeps at most a few dozen peaks).
pub const MAX_CANDIDATES: usize = 256;

/// One step's grasp assignment problem.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct AssignProblem {
    /// The step being grounded.
    pub step: StepSpec,
    /// The arms of the cell; every arm the step may use must be given.
    pub arms: ProblemArms,
    /// Where the arms may grasp.
    pub candidates: Vec<CandidateSpec>,
    /// Height of the table top, metres; grasp points stay `table_clearance` above it.
    pub table_z: f64,
    /// Axis-aligned box every grasp point must lie in.
    pub workspace: BoxSpec,
    /// Minimum distance between the two grippers along the line joining their regions, metres.
    pub min_separation: f64,
    /// How far above the table a grasp point must stay, metres.
    #[serde(default = "default_table_clearance")]
    pub table_clearance: f64,
    /// Weights of the assignment cost.
    #[serde(default)]
    pub weights: CostWeights,
}

/// Which step is assigned and what it needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct StepSpec {
    pub id: String,
    /// Which arms act: `left`, `right`, `both` or `either`.
    pub arms: Arms,
    /// Contact regions the step needs: 2 for `both`, 1 otherwise.
    pub regions: u8,
    /// Expected side of the object (recorded; the planner folds it into the scores).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub side: Option<Side>,
}

/// The arms given to the problem.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ProblemArms {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub left: Option<ArmSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub right: Option<ArmSpec>,
}

impl ProblemArms {
    pub fn get(&self, arm: Arm) -> Option<&ArmSpec> {
        match arm {
            Arm::Left => self.left.as_ref(),
            Arm::Right => self.right.as_ref(),
        }
    }
}

/// One arm: its reach sphere and where its TCP is now.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ArmSpec {
    /// Centre of the reach sphere: the FR3 shoulder point, (0, 0, 0.333) of the arm's base
    /// frame, in world coordinates.
    pub base: [f64; 3],
    /// Radius of the reach sphere, metres.
    #[serde(default = "default_reach")]
    pub reach: f64,
    /// Current tool centre point.
    pub tcp: [f64; 3],
}

/// One place to grasp.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct CandidateSpec {
    /// Grasp point at the peak of the heat (already a few millimetres into the cloth).
    pub point: [f64; 3],
    /// Heat score; higher is better.
    pub score: f64,
    /// Radius of the horizontal disc around `point` the grasp may move within, metres.
    pub radius: f64,
    /// Contact region label; two arms never share a region. Absent: a region of its own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub region: Option<u32>,
    /// Arms that cannot make the step's whole motion from this candidate (the inverse
    /// kinematics or the safety envelope refuses one of its commands), each with the reason.
    /// Such a pair is never assigned.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub unreachable: BTreeMap<Arm, String>,
}

/// An axis-aligned box.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct BoxSpec {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// Weights of the assignment cost: `travel * |tcp - point| - score * score + crossing * c`,
/// where `c` is how far the point lies past the cell's midline on the other arm's side.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct CostWeights {
    #[serde(default = "one")]
    pub travel: f64,
    #[serde(default = "one")]
    pub score: f64,
    #[serde(default = "one")]
    pub crossing: f64,
}

impl Default for CostWeights {
    fn default() -> Self {
        Self { travel: 1.0, score: 1.0, crossing: 1.0 }
    }
}

fn one() -> f64 {
    1.0
}

fn default_reach() -> f64 {
    FR3_REACH
}

/// Default distance kept above the table, metres.
pub fn default_table_clearance() -> f64 {
    0.002
}

/// Why a problem was rejected: the field and what is wrong with it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProblemError {
    #[error("assign problem: {0}")]
    Parse(String),
    #[error("assign problem: `{field}`: {reason}")]
    Invalid { field: String, reason: String },
}

/// The arms that may act in a step, left first.
pub fn acting_arms(arms: Arms) -> &'static [Arm] {
    match arms {
        Arms::Left => &[Arm::Left],
        Arms::Right => &[Arm::Right],
        Arms::Both | Arms::Either => &Arm::BOTH,
    }
}

impl AssignProblem {
    /// Check that every number is finite and in range and that the step's arms are given.
    pub fn validate(&self) -> Result<(), ProblemError> {
        let bad = |field: String, reason: String| Err(ProblemError::Invalid { field, reason });
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        let regions_needed = if self.step.arms == Arms::Both { 2 } else { 1 };
        if self.step.regions != regions_needed {
            return bad(
                "step.regions".into(),
                format!(
                    "arms `{}` needs {regions_needed} region(s), got {}",
                    arms_label(self.step.arms),
                    self.step.regions
                ),
            );
        }
        for &arm in acting_arms(self.step.arms) {
            let Some(spec) = self.arms.get(arm) else {
                return bad(
                    format!("arms.{arm}"),
                    format!("step `{}` may use the {arm} arm, but the problem gives none", self.step.id),
                );
            };
            if !finite(&spec.base) || !finite(&spec.tcp) {
                return bad(format!("arms.{arm}"), "base and tcp must be finite".into());
            }
            if !(spec.reach.is_finite() && spec.reach > 0.0) {
                return bad(format!("arms.{arm}.reach"), format!("must be positive, got {}", spec.reach));
            }
        }
        if self.candidates.len() > MAX_CANDIDATES {
            return bad(
                "candidates".into(),
                format!("{} candidates, more than the {MAX_CANDIDATES} one step may have", self.candidates.len()),
            );
        }
        for (i, c) in self.candidates.iter().enumerate() {
            if !finite(&c.point) || !c.score.is_finite() {
                return bad(format!("candidates[{i}]"), "point and score must be finite".into());
            }
            if !(c.radius.is_finite() && c.radius >= 0.0) {
                return bad(format!("candidates[{i}].radius"), format!("must be >= 0, got {}", c.radius));
            }
        }
        if !(self.table_z.is_finite() && self.table_clearance.is_finite() && self.table_clearance >= 0.0) {
            return bad("table_z".into(), "table_z must be finite and table_clearance >= 0".into());
        }
        let w = &self.workspace;
        if !finite(&w.min) || !finite(&w.max) {
            return bad("workspace".into(), "bounds must be finite".into());
        }
        for (axis, name) in ["x", "y", "z"].iter().enumerate() {
            if w.min[axis] > w.max[axis] {
                return bad(
                    format!("workspace.min.{name}"),
                    format!("{} is above max.{name} {}", w.min[axis], w.max[axis]),
                );
            }
        }
        if !(self.min_separation.is_finite() && self.min_separation >= 0.0) {
            return bad("min_separation".into(), format!("must be >= 0, got {}", self.min_separation));
        }
        let k = &self.weights;
        if !(finite(&[k.travel, k.score, k.crossing]) && k.travel >= 0.0 && k.score >= 0.0 && k.crossing >= 0.0) {
            return bad("weights".into(), "weights must be finite and >= 0".into());
        }
        Ok(())
    }

    /// The region label of candidate `i` (its own index offset past every given label when absent).
    pub fn region_of(&self, i: usize) -> u64 {
        match self.candidates.get(i).and_then(|c| c.region) {
            Some(r) => u64::from(r),
            None => (1u64 << 32) + i as u64,
        }
    }
}

/// The name of a step's arms, as in strategy files.
pub fn arms_label(arms: Arms) -> &'static str {
    crate::strategy::arms_name(arms)
}

/// Parse and validate problem JSON.
pub fn parse_problem(text: &str) -> Result<AssignProblem, ProblemError> {
    crate::readers::check_text_len("the problem", text.len()).map_err(ProblemError::Parse)?;
    let de = &mut serde_json::Deserializer::from_str(text);
    let problem: AssignProblem = serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner().to_string();
        ProblemError::Parse(if path == "." { inner } else { format!("at `{path}`: {inner}") })
    })?;
    problem.validate()?;
    Ok(problem)
}

/// The JSON schema of the problem format, pretty-printed with a final newline.
pub fn json_schema() -> String {
    let schema = schemars::schema_for!(AssignProblem);
    let mut s = serde_json::to_string_pretty(&schema).unwrap_or_default();
    s.push('\n');
    s
}
