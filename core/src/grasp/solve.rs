//! One step's assignment from problem to answer: the assignment program, then the refinement
//! program on its pairs; when either has no solution, the elastic programs find the closest
//! assignment and name what it violates. Every outcome, Clarabel's status included, is data.

use super::assign::{self, LpOutcome, Pair};
use super::problem::{AssignProblem, ProblemError};
use super::refine::{self, RefineOutcome};
use super::solution::{ArmAssignment, AssignSolution, AssignStatus, AssignTimings, Violation, round6};
use crate::strategy::Arms;
use std::collections::BTreeMap;
use std::time::Instant;

fn millis(since: Instant) -> f64 {
    round6(since.elapsed().as_secs_f64() * 1e3)
}

fn assignment_of(problem: &AssignProblem, pairs: &[Pair], points: &[[f64; 3]]) -> BTreeMap<crate::Arm, ArmAssignment> {
    pairs
        .iter()
        .zip(points)
        .map(|(pair, p)| {
            let c = problem.candidates.get(pair.candidate).map(|c| c.point).unwrap_or(*p);
            let shift = (0..3).map(|i| (p[i] - c[i]).powi(2)).sum::<f64>().sqrt();
            let point = [round6(p[0]), round6(p[1]), round6(p[2])];
            (pair.arm, ArmAssignment { candidate: pair.candidate, point, shift: round6(shift) })
        })
        .collect()
}

fn total_cost(pairs: &[Pair]) -> Option<f64> {
    Some(round6(pairs.iter().map(|p| p.cost).sum()))
}

/// Solve one step's assignment problem. Only a malformed problem is an error; infeasible
/// steps and solver failures are answers.
#[tracing::instrument(skip_all, fields(step = %problem.step.id, candidates = problem.candidates.len()))]
pub fn solve(problem: &AssignProblem) -> Result<AssignSolution, ProblemError> {
    problem.validate()?;
    let start = Instant::now();
    let mut answer = AssignSolution {
        step: problem.step.id.clone(),
        status: AssignStatus::Infeasible,
        assignment: BTreeMap::new(),
        cost: None,
        violations: Vec::new(),
        closest: BTreeMap::new(),
        solver: Default::default(),
        timings_ms: AssignTimings::default(),
    };
    let finish = |mut answer: AssignSolution| {
        answer.timings_ms.total = millis(start);
        if !answer.is_solved() {
            tracing::info!(status = ?answer.status, why = %answer.explanation(), "step has no assignment");
        }
        Ok(answer)
    };
    let needed = if problem.step.arms == Arms::Both { 2 } else { 1 };
    let mut regions: Vec<u64> = (0..problem.candidates.len()).map(|c| problem.region_of(c)).collect();
    regions.sort_unstable();
    regions.dedup();
    if regions.len() < needed {
        let found = regions.len();
        answer.violations.push(Violation {
            constraint: if found == 0 { "candidates" } else { "regions" }.into(),
            arm: None,
            amount: (needed - found) as f64,
            message: if found == 0 {
                "no candidate to assign".into()
            } else {
                format!("step needs candidates from {needed} distinct regions, found {found}")
            },
        });
        return finish(answer);
    }

    let t = Instant::now();
    let (outcome, report) = assign::solve_assignment(problem, false);
    answer.solver.lp = Some(report);
    answer.timings_ms.lp = millis(t);
    let pairs = match outcome {
        LpOutcome::Assigned(pairs) => pairs,
        LpOutcome::Infeasible => {
            let t = Instant::now();
            let (outcome, report) = assign::solve_assignment(problem, true);
            answer.solver.elastic_lp = Some(report);
            match outcome {
                LpOutcome::Assigned(pairs) => explain(problem, &pairs, &mut answer),
                _ => answer.status = AssignStatus::SolverFailed,
            }
            answer.timings_ms.elastic = millis(t);
            return finish(answer);
        }
        LpOutcome::NotIntegral | LpOutcome::Failed => {
            answer.status = AssignStatus::SolverFailed;
            return finish(answer);
        }
    };

    let t = Instant::now();
    let (outcome, report) = refine::refine(problem, &pairs);
    answer.solver.socp = Some(report);
    answer.timings_ms.socp = millis(t);
    match outcome {
        RefineOutcome::Placed(points) => {
            answer.status = AssignStatus::Solved;
            answer.assignment = assignment_of(problem, &pairs, &points);
            answer.cost = total_cost(&pairs);
        }
        RefineOutcome::Infeasible => {
            let t = Instant::now();
            explain(problem, &pairs, &mut answer);
            answer.timings_ms.elastic = millis(t);
        }
        RefineOutcome::Failed => answer.status = AssignStatus::SolverFailed,
    }
    finish(answer)
}

/// Fill `answer` with the elastic refinement of `pairs`: the closest points and the violations.
fn explain(problem: &AssignProblem, pairs: &[Pair], answer: &mut AssignSolution) {
    let (points, violations, report) = refine::explain(problem, pairs);
    answer.solver.elastic_socp = Some(report);
    let Some(points) = points else {
        answer.status = AssignStatus::SolverFailed;
        return;
    };
    answer.status = AssignStatus::Infeasible;
    answer.closest = assignment_of(problem, pairs, &points);
    answer.cost = total_cost(pairs);
    answer.violations = violations;
    for pair in pairs {
        if let Some(reason) = &pair.unreachable {
            answer.violations.push(Violation {
                constraint: "motion".into(),
                arm: Some(pair.arm),
                amount: 1.0,
                message: format!(
                    "the {} arm cannot make the step's motion from candidate {}: {reason}",
                    pair.arm, pair.candidate
                ),
            });
        }
    }
    if answer.violations.is_empty() {
        // The strict programs found no solution yet the elastic one needs no slack: the
        // problem sits on the edge of feasibility. Say so rather than claim a violation.
        answer.violations.push(Violation {
            constraint: "tolerance".into(),
            arm: None,
            amount: 0.0,
            message: "the constraints can only just be met (within solver tolerance); widen a margin".into(),
        });
    }
}
