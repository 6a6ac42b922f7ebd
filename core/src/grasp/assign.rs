//! Which arm takes which candidate: a linear program over `x[a, c]` in [0, 1] (arm `a` takes
//! candidate `c`), solved by Clarabel. Each acting arm takes exactly one candidate (for
//! `either`, exactly one arm acts), each contact region goes to at most one arm, and pairs
//! whose candidate region lies beyond the arm's reach sphere or outside the workspace are
//! excluded (`x = 0`), as are pairs whose whole motion the arm cannot make (the candidate's
//! `unreachable`, filled in by the caller's motion check). The cost is `travel * |tcp - point| - score * score + crossing * c` with
//! `c` how far the point lies past the cell's midline (halfway between the two reach centres)
//! on the other arm's side. The constraint matrix is the incidence matrix of a bipartite graph
//! (arms against regions), so optimal vertices are integral; a tiny cost offset by pair order
//! breaks ties deterministically, and the solution is checked to be integral.
//!
//! In the elastic form every pair is allowed and the distance by which it is out of reach
//! (or outside the workspace) is charged at a high price, so that the closest assignment can be
//! refined and its violations explained.

use super::problem::{AssignProblem, acting_arms};
use super::program::{ConeProgram, Row};
use super::solution::SolverReport;
use crate::Arm;
use crate::strategy::Arms;

/// Price per metre of a pair's distance out of reach in the elastic program.
const ELASTIC_PRICE: f64 = 1000.0;
/// What a pair whose motion the arm cannot make is charged in the elastic program, as metres
/// out of reach: more than any cell's distances, so it is chosen only when nothing else is.
const UNREACHABLE_MOTION: f64 = 10.0;
/// Cost offset per position in pair order, to break ties (left arm and lower index first).
const TIE_BREAK: f64 = 1e-5;
/// How far from 0 or 1 a value may be and still count as integral. The program's vertices are
/// assignments (0 or 1 everywhere); where two of them cost within the tie break of each other,
/// the interior-point solver stops a few thousandths short of the one it approaches (0.996
/// seen), which is still the assignment it chose.
const INTEGRAL_TOLERANCE: f64 = 0.02;

/// One arm-candidate pair of the program.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Pair {
    pub arm: Arm,
    pub candidate: usize,
    /// The exact assignment cost (no tie offset, no penalty).
    pub cost: f64,
    /// Distance of the candidate's region beyond the arm's reach or the workspace, metres.
    pub excess: f64,
    /// Why the arm cannot make the step's motion from this candidate, when it cannot.
    pub unreachable: Option<String>,
}

/// The outcome of the assignment program.
pub(crate) enum LpOutcome {
    /// One pair per acting arm, left first.
    Assigned(Vec<Pair>),
    Infeasible,
    /// Solved, but not to a 0/1 vector.
    NotIntegral,
    Failed,
}

/// Distance from `arm`'s reach centre to the nearest point of candidate `c`'s region (the disc
/// of its radius around the point, at heights from the table clearance up to the point).
pub(crate) fn closest_distance(problem: &AssignProblem, arm: Arm, c: usize) -> f64 {
    let (Some(spec), Some(cand)) = (problem.arms.get(arm), problem.candidates.get(c)) else {
        return f64::INFINITY;
    };
    let (b, p) = (spec.base, cand.point);
    let horizontal = ((b[0] - p[0]).powi(2) + (b[1] - p[1]).powi(2)).sqrt();
    let gap = (horizontal - cand.radius).max(0.0);
    let low = (problem.table_z + problem.table_clearance).min(p[2]);
    let dz = b[2] - b[2].clamp(low, p[2]);
    (gap * gap + dz * dz).sqrt()
}

/// How far candidate `c`'s region lies outside the workspace box, metres.
fn workspace_excess(problem: &AssignProblem, c: usize) -> f64 {
    let Some(cand) = problem.candidates.get(c) else { return f64::INFINITY };
    let (w, p) = (&problem.workspace, cand.point);
    let dx = (w.min[0] - p[0]).max(p[0] - w.max[0]).max(0.0);
    let dy = (w.min[1] - p[1]).max(p[1] - w.max[1]).max(0.0);
    let horizontal = ((dx * dx + dy * dy).sqrt() - cand.radius).max(0.0);
    let low = (problem.table_z + problem.table_clearance).min(p[2]);
    let vertical = (w.min[2] - p[2]).max(low - w.max[2]).max(0.0);
    horizontal.max(vertical)
}

/// The cell's midline (y halfway between the reach centres), when both arms are given.
fn midline(problem: &AssignProblem) -> Option<f64> {
    Some((problem.arms.left.as_ref()?.base[1] + problem.arms.right.as_ref()?.base[1]) / 2.0)
}

/// All pairs of acting arms and candidates, left arm first, in candidate order.
pub(crate) fn pairs(problem: &AssignProblem) -> Vec<Pair> {
    let k = problem.weights;
    let mid = midline(problem);
    let mut out = Vec::new();
    for &arm in acting_arms(problem.step.arms) {
        let Some(spec) = problem.arms.get(arm) else { continue };
        for (c, cand) in problem.candidates.iter().enumerate() {
            let travel = (0..3).map(|i| (spec.tcp[i] - cand.point[i]).powi(2)).sum::<f64>().sqrt();
            let crossing = match (mid, arm) {
                (Some(m), Arm::Left) => (m - cand.point[1]).max(0.0),
                (Some(m), Arm::Right) => (cand.point[1] - m).max(0.0),
                (None, _) => 0.0,
            };
            let cost = k.travel * travel - k.score * cand.score + k.crossing * crossing;
            let reach_excess = (closest_distance(problem, arm, c) - spec.reach).max(0.0);
            let excess = reach_excess + workspace_excess(problem, c);
            let unreachable = cand.unreachable.get(&arm).cloned();
            out.push(Pair { arm, candidate: c, cost, excess, unreachable });
        }
    }
    out
}

/// Whether every value of an assignment program's solution is 0 or 1, within
/// [`INTEGRAL_TOLERANCE`].
pub(super) fn integral(x: &[f64]) -> bool {
    x.iter().all(|&v| v.abs() < INTEGRAL_TOLERANCE || (v - 1.0).abs() < INTEGRAL_TOLERANCE)
}

/// Solve the assignment program (strict: out-of-reach pairs fixed to 0; elastic: charged).
pub(crate) fn solve_assignment(problem: &AssignProblem, elastic: bool) -> (LpOutcome, SolverReport) {
    let pairs = pairs(problem);
    let n = pairs.len();
    let mut program = ConeProgram::new(n);
    for (j, pair) in pairs.iter().enumerate() {
        let motion = if pair.unreachable.is_some() { UNREACHABLE_MOTION } else { 0.0 };
        let penalty = if elastic { ELASTIC_PRICE * (pair.excess + motion) } else { 0.0 };
        program.add_objective(j, 0.0, pair.cost + penalty + TIE_BREAK * j as f64);
    }
    let sum_over = |keep: &dyn Fn(&Pair) -> bool| -> Row {
        (pairs.iter().enumerate().filter(|(_, p)| keep(p)).map(|(j, _)| (j, 1.0)).collect(), 1.0)
    };
    let mut equalities: Vec<Row> = match problem.step.arms {
        Arms::Both => Arm::BOTH.iter().map(|&a| sum_over(&|p: &Pair| p.arm == a)).collect(),
        Arms::Left | Arms::Right | Arms::Either => vec![sum_over(&|_| true)],
    };
    if !elastic {
        equalities.extend(
            pairs
                .iter()
                .enumerate()
                .filter(|(_, p)| p.excess > 1e-9 || p.unreachable.is_some())
                .map(|(j, _)| (vec![(j, 1.0)], 0.0)),
        );
    }
    program.equal(equalities);
    let mut regions: Vec<u64> = (0..problem.candidates.len()).map(|c| problem.region_of(c)).collect();
    regions.sort_unstable();
    regions.dedup();
    let region_rows = regions.iter().map(|&r| sum_over(&|p: &Pair| problem.region_of(p.candidate) == r)).collect();
    program.at_most(region_rows);
    program.at_most((0..n).map(|j| (vec![(j, -1.0)], 0.0)).collect());
    let solution = program.solve(false);
    let mut report = solution.report.clone();
    if solution.infeasible() {
        return (LpOutcome::Infeasible, report);
    }
    if !solution.solved() {
        return (LpOutcome::Failed, report);
    }
    let integral = integral(&solution.x);
    let chosen: Vec<Pair> = pairs.iter().zip(&solution.x).filter(|(_, v)| **v > 0.5).map(|(p, _)| p.clone()).collect();
    let expected = if problem.step.arms == Arms::Both { 2 } else { 1 };
    let integral = integral && chosen.len() == expected;
    report.integral = Some(integral);
    if !integral {
        tracing::warn!(values = ?solution.x, "assignment program returned a fractional solution");
        return (LpOutcome::NotIntegral, report);
    }
    (LpOutcome::Assigned(chosen), report)
}
