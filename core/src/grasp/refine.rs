//! Where exactly each assigned arm grasps: a second-order cone program, solved by Clarabel,
//! that moves each grasp point as little as possible (least squares from its candidate point)
//! while keeping it inside its candidate region (a horizontal disc around the peak, at most
//! the point's height), within the arm's reach sphere, above the table, inside the workspace
//! box, and, with two arms, at least the minimum separation apart along the line joining the
//! two regions without the arms crossing (see `ordering_line`).
//!
//! The elastic form adds a non-negative slack to each of those constraints but the disc,
//! charged at a high price per metre; as an exact penalty its optimum has zero slack wherever
//! the constraint can be met, so each positive slack names a violated constraint and its
//! amount ("right arm: target 0.93 m from its base, reach 0.855 m").

use super::assign::Pair;
use super::problem::AssignProblem;
use super::program::{ConeProgram, Row};
use super::solution::{SolverReport, Violation, metres};
use crate::Arm;

/// Price per metre of slack in the elastic program.
const SLACK_PRICE: f64 = 1000.0;
/// Slack above this (metres) counts as a violation.
const VIOLATION_TOLERANCE: f64 = 1e-5;
/// Smallest disc radius handed to the solver, so the region keeps an interior.
const MIN_RADIUS: f64 = 1e-4;
/// How far above its candidate point a grasp may go, so the height range keeps an interior.
const HEIGHT_TOLERANCE: f64 = 1e-4;

/// The outcome of the refinement program.
pub(crate) enum RefineOutcome {
    /// One point per assigned pair, in pair order.
    Placed(Vec<[f64; 3]>),
    Infeasible,
    Failed,
}

/// Index layout of the elastic slacks of one arm.
#[derive(Clone, Copy)]
struct ArmSlacks {
    reach: usize,
    table: usize,
    workspace: usize,
}

/// A built program, the slack indices of each arm, and those of the separation and the
/// ordering constraint (elastic, two arms).
type Built = (ConeProgram, Vec<ArmSlacks>, Option<(usize, usize)>);

/// The program for `pairs`; with `elastic`, also the slack indices.
fn build(problem: &AssignProblem, pairs: &[Pair], elastic: bool) -> Option<Built> {
    let m = pairs.len();
    let two = m == 2;
    let slack_count = if elastic { 3 * m + if two { 2 } else { 0 } } else { 0 };
    let n = 3 * m + slack_count;
    let mut program = ConeProgram::new(n);
    let arm_slacks: Vec<ArmSlacks> = (0..m)
        .map(|k| ArmSlacks { reach: 3 * m + 3 * k, table: 3 * m + 3 * k + 1, workspace: 3 * m + 3 * k + 2 })
        .collect();
    let pair_slacks = (elastic && two).then_some((3 * m + 3 * m, 3 * m + 3 * m + 1));
    let slack = |i: usize| -> Vec<(usize, f64)> { if elastic { vec![(i, -1.0)] } else { Vec::new() } };
    let low = problem.table_z + problem.table_clearance;
    let mut below: Vec<Row> = Vec::new();
    for (k, pair) in pairs.iter().enumerate() {
        let cand = problem.candidates.get(pair.candidate)?;
        let arm = problem.arms.get(pair.arm)?;
        let (x, y, z) = (3 * k, 3 * k + 1, 3 * k + 2);
        for (i, &c) in cand.point.iter().enumerate() {
            program.add_objective(3 * k + i, 1.0, -2.0 * c);
        }
        let r = cand.radius.max(MIN_RADIUS);
        program.second_order(vec![
            (Vec::new(), r),
            (vec![(x, -1.0)], -cand.point[0]),
            (vec![(y, -1.0)], -cand.point[1]),
        ]);
        let s = arm_slacks[k];
        program.second_order(vec![
            (slack(s.reach), arm.reach),
            (vec![(x, -1.0)], -arm.base[0]),
            (vec![(y, -1.0)], -arm.base[1]),
            (vec![(z, -1.0)], -arm.base[2]),
        ]);
        below.push((vec![(z, 1.0)], cand.point[2] + HEIGHT_TOLERANCE));
        let mut table = vec![(z, -1.0)];
        table.extend(slack(s.table));
        below.push((table, -low));
        for axis in 0..3 {
            let mut upper = vec![(3 * k + axis, 1.0)];
            upper.extend(slack(s.workspace));
            below.push((upper, problem.workspace.max[axis]));
            let mut lower = vec![(3 * k + axis, -1.0)];
            lower.extend(slack(s.workspace));
            below.push((lower, -problem.workspace.min[axis]));
        }
    }
    if two {
        let (l, r) = left_right(pairs)?;
        let u = separation_direction(problem, &pairs[l], &pairs[r])?;
        let (sep_slack, order_slack) = pair_slacks.unwrap_or((usize::MAX, usize::MAX));
        let mut sep = vec![(3 * l, -u[0]), (3 * l + 1, -u[1]), (3 * r, u[0]), (3 * r + 1, u[1])];
        if elastic {
            sep.push((sep_slack, -1.0));
        }
        below.push((sep, -problem.min_separation));
        if !passes_under(problem, &pairs[l], &pairs[r], l, r) {
            let (near, n, b) = ordering_line(problem, &pairs[l], &pairs[r], l, r)?;
            // n . (p_near - b) >= 0, written as -n . p_near <= -n . b.
            let mut order = vec![(3 * near, -n[0]), (3 * near + 1, -n[1])];
            if elastic {
                order.push((order_slack, -1.0));
            }
            below.push((order, -(n[0] * b[0] + n[1] * b[1])));
        }
    }
    if elastic {
        for i in 3 * m..n {
            program.add_objective(i, 0.0, SLACK_PRICE);
            below.push((vec![(i, -1.0)], 0.0));
        }
    }
    program.at_most(below);
    Some((program, arm_slacks, pair_slacks))
}

/// Positions of the left and the right pair in `pairs` (two arms).
fn left_right(pairs: &[Pair]) -> Option<(usize, usize)> {
    let l = pairs.iter().position(|p| p.arm == Arm::Left)?;
    let r = pairs.iter().position(|p| p.arm == Arm::Right)?;
    Some((l, r))
}

/// The no-crossing constraint, seen from above. The arm whose region lies farther forward
/// (+x, away from the robot) of its reach centre sweeps a line from that centre to its region; the other arm's grasp point must
/// stay on its own side of it (the left gripper left of the right arm's line, or the right
/// gripper right of the left arm's). Side by side this is "left gripper not right of the right
/// one"; one behind the other it lets the near arm work in front of the far one without the
/// arms crossing. Returns (index of the constrained pair, unit normal pointing to its side, a
/// point of the line).
fn ordering_line(
    problem: &AssignProblem,
    left: &Pair,
    right: &Pair,
    l: usize,
    r: usize,
) -> Option<(usize, [f64; 2], [f64; 2])> {
    let cl = problem.candidates.get(left.candidate)?.point;
    let cr = problem.candidates.get(right.candidate)?.point;
    let bl = problem.arms.get(Arm::Left)?.base;
    let br = problem.arms.get(Arm::Right)?.base;
    let forward = |c: [f64; 3], b: [f64; 3]| c[0] - b[0];
    let unit = |v: [f64; 2]| {
        let n = (v[0] * v[0] + v[1] * v[1]).sqrt();
        if n < 1e-9 { [0.0, 1.0] } else { [v[0] / n, v[1] / n] }
    };
    if forward(cr, br) >= forward(cl, bl) {
        // The right arm's line; its left normal (-dy, dx).
        let d = [cr[0] - br[0], cr[1] - br[1]];
        Some((l, unit([-d[1], d[0]]), [br[0], br[1]]))
    } else {
        // The left arm's line; its right normal (dy, -dx).
        let d = [cl[0] - bl[0], cl[1] - bl[1]];
        Some((r, unit([d[1], -d[0]]), [bl[0], bl[1]]))
    }
}

/// Height of an FR3 wrist (its flange) above a top-down TCP, metres.
const WRIST_ABOVE_TCP: f64 = 0.21;
/// Height of a Franka Hand with its wrist above the TCP, plus the clearance kept to the other
/// arm's links, metres.
const HAND_AND_CLEARANCE: f64 = 0.19 + 0.06;

/// How far behind the far arm's target (towards the robots) the near region must lie to work
/// under the far arm, metres.
const UNDER_BEHIND: f64 = 0.2;

/// Whether the near arm's region lies under the far arm's links: at least [`UNDER_BEHIND`]
/// behind the far arm's target, where the line from the far arm's shoulder to its wrist above
/// the target runs at least a hand's height plus a clearance above the near region. Then the
/// near arm works under the far arm and the two do not cross, whatever the view from above
/// says.
fn passes_under(problem: &AssignProblem, left: &Pair, right: &Pair, l: usize, r: usize) -> bool {
    let Some((near, _, _)) = ordering_line(problem, left, right, l, r) else { return false };
    let (near_pair, far_pair, far_arm) = if near == l { (left, right, Arm::Right) } else { (right, left, Arm::Left) };
    let (Some(p), Some(c), Some(arm)) = (
        problem.candidates.get(near_pair.candidate).map(|c| c.point),
        problem.candidates.get(far_pair.candidate).map(|c| c.point),
        problem.arms.get(far_arm),
    ) else {
        return false;
    };
    let b = arm.base;
    let d = [c[0] - b[0], c[1] - b[1]];
    let len2 = d[0] * d[0] + d[1] * d[1];
    if len2 < 1e-9 {
        return false;
    }
    let t = ((p[0] - b[0]) * d[0] + (p[1] - b[1]) * d[1]) / len2;
    if !(0.0..=1.0).contains(&t) || p[0] > c[0] - UNDER_BEHIND {
        return false;
    }
    let link_z = b[2] + (c[2] + WRIST_ABOVE_TCP - b[2]) * t;
    link_z - p[2] >= HAND_AND_CLEARANCE
}

/// Horizontal unit vector from the right arm's region centre to the left arm's; +y when the
/// two centres coincide.
fn separation_direction(problem: &AssignProblem, left: &Pair, right: &Pair) -> Option<[f64; 2]> {
    let a = problem.candidates.get(left.candidate)?.point;
    let b = problem.candidates.get(right.candidate)?.point;
    let (dx, dy) = (a[0] - b[0], a[1] - b[1]);
    let norm = (dx * dx + dy * dy).sqrt();
    Some(if norm < 1e-9 { [0.0, 1.0] } else { [dx / norm, dy / norm] })
}

fn points(x: &[f64], m: usize) -> Vec<[f64; 3]> {
    (0..m).map(|k| [x[3 * k], x[3 * k + 1], x[3 * k + 2]]).collect()
}

fn squared_offsets(problem: &AssignProblem, pairs: &[Pair]) -> f64 {
    pairs
        .iter()
        .filter_map(|p| problem.candidates.get(p.candidate))
        .map(|c| c.point.iter().map(|v| v * v).sum::<f64>())
        .sum()
}

/// Refine the grasp points of `pairs`.
pub(crate) fn refine(problem: &AssignProblem, pairs: &[Pair]) -> (RefineOutcome, SolverReport) {
    let Some((program, _, _)) = build(problem, pairs, false) else {
        return (RefineOutcome::Failed, bad_pairs_report());
    };
    let solution = program.solve(true);
    let mut report = solution.report.clone();
    report.objective += squared_offsets(problem, pairs);
    if solution.infeasible() {
        (RefineOutcome::Infeasible, report)
    } else if solution.solved() {
        (RefineOutcome::Placed(points(&solution.x, pairs.len())), report)
    } else {
        (RefineOutcome::Failed, report)
    }
}

/// Solve the elastic program for `pairs` and name each violated constraint with its amount.
/// Returns the closest points (when solved), the violations and Clarabel's report.
pub(crate) fn explain(
    problem: &AssignProblem,
    pairs: &[Pair],
) -> (Option<Vec<[f64; 3]>>, Vec<Violation>, SolverReport) {
    let Some((program, arm_slacks, pair_slacks)) = build(problem, pairs, true) else {
        return (None, Vec::new(), bad_pairs_report());
    };
    let solution = program.solve(false);
    let mut report = solution.report.clone();
    report.objective += squared_offsets(problem, pairs);
    if !solution.solved() {
        return (None, Vec::new(), report);
    }
    let x = &solution.x;
    let placed = points(x, pairs.len());
    let mut violations = Vec::new();
    let low = problem.table_z + problem.table_clearance;
    for (k, pair) in pairs.iter().enumerate() {
        let (Some(arm), Some(cand)) = (problem.arms.get(pair.arm), problem.candidates.get(pair.candidate)) else {
            continue;
        };
        let p = placed[k];
        let s = arm_slacks[k];
        let name = pair.arm;
        if x[s.reach] > VIOLATION_TOLERANCE {
            let d = (0..3).map(|i| (p[i] - arm.base[i]).powi(2)).sum::<f64>().sqrt();
            violations.push(Violation {
                constraint: "reach".into(),
                arm: Some(name),
                amount: super::solution::round6(x[s.reach]),
                message: format!("{name} arm: target {} m from its base, reach {} m", metres(d), metres(arm.reach)),
            });
        }
        if x[s.table] > VIOLATION_TOLERANCE {
            let amount = (low - cand.point[2]).max(x[s.table]);
            violations.push(Violation {
                constraint: "table".into(),
                arm: Some(name),
                amount: super::solution::round6(amount),
                message: format!(
                    "{name} arm: candidate {} is at z = {} m, below the table clearance z = {} m",
                    pair.candidate,
                    metres(cand.point[2]),
                    metres(low)
                ),
            });
        }
        if x[s.workspace] > VIOLATION_TOLERANCE {
            let w = &problem.workspace;
            let axis = (0..3)
                .max_by(|&a, &b| {
                    let out = |i: usize| (w.min[i] - p[i]).max(p[i] - w.max[i]);
                    out(a).total_cmp(&out(b))
                })
                .unwrap_or(0);
            violations.push(Violation {
                constraint: "workspace".into(),
                arm: Some(name),
                amount: super::solution::round6(x[s.workspace]),
                message: format!(
                    "{name} arm: grasp point {} m outside the workspace along {} ({} m, allowed {} to {} m)",
                    metres(x[s.workspace]),
                    ["x", "y", "z"][axis],
                    metres(p[axis]),
                    metres(w.min[axis]),
                    metres(w.max[axis])
                ),
            });
        }
    }
    if let (Some((sep, order)), Some((l, r))) = (pair_slacks, left_right(pairs)) {
        if x[sep] > VIOLATION_TOLERANCE {
            violations.push(Violation {
                constraint: "separation".into(),
                arm: None,
                amount: super::solution::round6(x[sep]),
                message: format!(
                    "grippers {} m apart along the line joining their regions, minimum {} m",
                    metres(problem.min_separation - x[sep]),
                    metres(problem.min_separation)
                ),
            });
        }
        if x[order] > VIOLATION_TOLERANCE {
            violations.push(Violation {
                constraint: "left_of_right".into(),
                arm: None,
                amount: super::solution::round6(x[order]),
                message: match ordering_line(problem, &pairs[l], &pairs[r], l, r) {
                    Some((near, _, _)) if near == r => format!(
                        "arms would cross: right gripper at ({}, {}) m is {} m left of the left arm's line to its region",
                        metres(placed[r][0]),
                        metres(placed[r][1]),
                        metres(x[order])
                    ),
                    _ => format!(
                        "arms would cross: left gripper at ({}, {}) m is {} m right of the right arm's line to its region",
                        metres(placed[l][0]),
                        metres(placed[l][1]),
                        metres(x[order])
                    ),
                },
            });
        }
    }
    (Some(placed), violations, report)
}

fn bad_pairs_report() -> SolverReport {
    SolverReport {
        status: "NotRun: pair names a missing arm or candidate".into(),
        iterations: 0,
        objective: f64::NAN,
        integral: None,
    }
}
