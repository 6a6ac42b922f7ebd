//! The answer to an assignment problem, as `agdo assign` prints it and the run record keeps
//! it: the status, the arm-to-candidate assignment with each refined grasp point, the cost,
//! the violated constraints with their amounts when the step is infeasible, Clarabel's status
//! for each program it solved, and the time each phase took (under `timings_ms`).

use crate::Arm;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Outcome of a step's assignment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AssignStatus {
    /// Every acting arm has a grasp point satisfying every constraint.
    Solved,
    /// No assignment satisfies the constraints; `violations` says which and by how much.
    Infeasible,
    /// Clarabel stopped without an answer (iteration limit, numerical trouble); see `solver`.
    SolverFailed,
}

/// One arm's part of the answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmAssignment {
    /// Index into the problem's `candidates`.
    pub candidate: usize,
    /// The refined grasp point, world frame.
    pub point: [f64; 3],
    /// How far the refinement moved it from the candidate's point, metres.
    pub shift: f64,
}

/// A constraint of the program that no assignment can meet.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Violation {
    /// `reach`, `table`, `workspace`, `separation`, `left_of_right`, `regions`, `candidates`
    /// or `motion` (the arm cannot make the step's motion from the candidate it was given).
    pub constraint: String,
    /// The arm it concerns, absent for constraints between the arms or on the whole step.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arm: Option<Arm>,
    /// By how much it is violated (metres, or a count for `regions`, `candidates` and `motion`).
    pub amount: f64,
    /// For people, e.g. "right arm: target 0.93 m from its base, reach 0.855 m".
    pub message: String,
}

/// What Clarabel reported for one program.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SolverReport {
    /// Clarabel's `SolverStatus`, e.g. `Solved` or `PrimalInfeasible`.
    pub status: String,
    pub iterations: u32,
    pub objective: f64,
    /// For the assignment programs: whether the solution was integral (0 or 1 everywhere).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub integral: Option<bool>,
}

/// Clarabel's reports, one per program that ran.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SolverReports {
    /// The assignment linear program.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lp: Option<SolverReport>,
    /// The assignment program with unreachable pairs penalised instead of excluded.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub elastic_lp: Option<SolverReport>,
    /// The refinement second-order cone program.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub socp: Option<SolverReport>,
    /// The refinement program with penalised slacks that explains infeasibility.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub elastic_socp: Option<SolverReport>,
}

/// Milliseconds per phase.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AssignTimings {
    pub lp: f64,
    pub socp: f64,
    pub elastic: f64,
    pub total: f64,
}

/// The answer to an [`super::AssignProblem`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AssignSolution {
    pub step: String,
    pub status: AssignStatus,
    /// The arms that act, each with its candidate and grasp point; empty unless solved.
    pub assignment: BTreeMap<Arm, ArmAssignment>,
    /// The assignment cost (travel minus score plus crossing penalty) of the chosen pairs;
    /// when infeasible, that of the closest assignment.
    pub cost: Option<f64>,
    /// Empty when solved.
    pub violations: Vec<Violation>,
    /// When infeasible: the assignment of the elastic program, which comes closest.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub closest: BTreeMap<Arm, ArmAssignment>,
    pub solver: SolverReports,
    pub timings_ms: AssignTimings,
}

impl AssignSolution {
    pub fn is_solved(&self) -> bool {
        self.status == AssignStatus::Solved
    }

    /// The violations as one line for a record or an error message; where the solver failed
    /// without any, which program failed and how.
    pub fn explanation(&self) -> String {
        if self.violations.is_empty() && self.status == AssignStatus::SolverFailed {
            return self.solver_failure();
        }
        self.violations.iter().map(|v| v.message.as_str()).collect::<Vec<_>>().join("; ")
    }

    fn solver_failure(&self) -> String {
        let s = &self.solver;
        let programs = [
            ("assignment", &s.lp),
            ("elastic assignment", &s.elastic_lp),
            ("refinement", &s.socp),
            ("elastic refinement", &s.elastic_socp),
        ];
        for (name, report) in programs {
            let Some(r) = report else { continue };
            if r.integral == Some(false) {
                return format!("the {name} program's solution lies between assignments (not 0 or 1)");
            }
            if r.status != "Solved" {
                return format!("the {name} program was not solved (Clarabel: {})", r.status);
            }
        }
        "the solver failed".into()
    }
}

/// Round to a micrometre (or a millionth) for stable output.
pub(crate) fn round6(v: f64) -> f64 {
    (v * 1e6).round() / 1e6
}

/// A length for messages: at most three decimals, trailing zeros dropped (0.930 -> 0.93).
pub(crate) fn metres(v: f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".into() } else { s.to_owned() }
}
