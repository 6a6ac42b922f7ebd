//! Reference solutions of the assignment and refinement programs, worked out by hand in each
//! test's comments. The cell: reach centres (FR3 shoulders) at (0, +-0.3, 0.333), reach
//! 0.855 m, the table at z = 0 with 2 mm clearance, the workspace box [0, 1] x [-1, 1] x
//! [0, 0.5], a minimum separation of 0.15 m and unit cost weights; the midline is y = 0.

use super::problem::{
    ArmSpec, AssignProblem, BoxSpec, CandidateSpec, CostWeights, ProblemArms, ProblemError, StepSpec,
};
use super::{AssignStatus, solve};
use crate::Arm;
use crate::strategy::Arms;

const LEFT_BASE: [f64; 3] = [0.0, 0.3, 0.333];
const RIGHT_BASE: [f64; 3] = [0.0, -0.3, 0.333];

fn candidate(point: [f64; 3], score: f64, radius: f64) -> CandidateSpec {
    CandidateSpec { point, score, radius, region: None, unreachable: Default::default() }
}

fn problem(arms: Arms, tcp_left: [f64; 3], tcp_right: [f64; 3], candidates: Vec<CandidateSpec>) -> AssignProblem {
    AssignProblem {
        step: StepSpec { id: "grasp".into(), arms, regions: if arms == Arms::Both { 2 } else { 1 }, side: None },
        arms: ProblemArms {
            left: Some(ArmSpec { base: LEFT_BASE, reach: 0.855, tcp: tcp_left }),
            right: Some(ArmSpec { base: RIGHT_BASE, reach: 0.855, tcp: tcp_right }),
        },
        candidates,
        table_z: 0.0,
        workspace: BoxSpec { min: [0.0, -1.0, 0.0], max: [1.0, 1.0, 0.5] },
        min_separation: 0.15,
        table_clearance: 0.002,
        weights: CostWeights::default(),
    }
}

fn assert_close(got: f64, want: f64, tol: f64, what: &str) {
    assert!((got - want).abs() <= tol, "{what}: got {got}, want {want}");
}

fn assert_point(got: [f64; 3], want: [f64; 3], what: &str) {
    for i in 0..3 {
        assert_close(got[i], want[i], 2e-5, what);
    }
}

#[test]
fn both_arms_take_their_own_side() {
    // Left TCP (0.4, 0.25, 0.3) to c0 (0.5, 0.2, 0.02): (0.1, -0.05, -0.28), sqrt(0.0909);
    // right to c1 by symmetry. No crossing, every constraint inactive: the points stay put.
    // Cost = 2 sqrt(0.0909) - 0.9 - 0.8. (Left to c2 would cost 0.48 - 0.3 = 0.18 instead of -0.6.)
    let p = problem(
        Arms::Both,
        [0.4, 0.25, 0.3],
        [0.4, -0.25, 0.3],
        vec![
            candidate([0.5, 0.2, 0.02], 0.9, 0.02),
            candidate([0.5, -0.2, 0.02], 0.8, 0.02),
            candidate([0.7, 0.0, 0.02], 0.3, 0.02),
        ],
    );
    let s = solve(&p).unwrap();
    assert_eq!(s.status, AssignStatus::Solved, "{s:#?}");
    assert_eq!(s.assignment[&Arm::Left].candidate, 0);
    assert_eq!(s.assignment[&Arm::Right].candidate, 1);
    assert_point(s.assignment[&Arm::Left].point, [0.5, 0.2, 0.02], "left point");
    assert_point(s.assignment[&Arm::Right].point, [0.5, -0.2, 0.02], "right point");
    assert_close(s.cost.unwrap(), 2.0 * 0.0909f64.sqrt() - 1.7, 1e-6, "cost");
    assert!(s.violations.is_empty());
    assert_eq!(s.solver.lp.as_ref().unwrap().status, "Solved");
    assert_eq!(s.solver.lp.as_ref().unwrap().integral, Some(true));
    assert_eq!(s.solver.socp.as_ref().unwrap().status, "Solved");
}

#[test]
fn one_arm_prefers_its_own_side_over_a_better_score() {
    // Right arm only. c0 (0.5, 0.1): travel |(0.05, 0.35, -0.18)| = sqrt(0.1574) = 0.39674,
    // minus 0.9, plus crossing 0.1 (left of the midline) = -0.40326.
    // c1 (0.45, -0.25): travel 0.18, minus 0.7 = -0.52: c1 wins.
    let p = problem(
        Arms::Right,
        [0.4, 0.25, 0.3],
        [0.45, -0.25, 0.2],
        vec![candidate([0.5, 0.1, 0.02], 0.9, 0.02), candidate([0.45, -0.25, 0.02], 0.7, 0.02)],
    );
    let s = solve(&p).unwrap();
    assert_eq!(s.status, AssignStatus::Solved);
    assert_eq!(s.assignment.keys().copied().collect::<Vec<_>>(), vec![Arm::Right]);
    assert_eq!(s.assignment[&Arm::Right].candidate, 1);
    assert_close(s.cost.unwrap(), 0.18 - 0.7, 1e-6, "cost");
}

#[test]
fn either_arm_picks_the_cheaper_arm() {
    // One candidate (0.5, -0.05, 0.02), score 0.6.
    // Left from (0.3, 0.4, 0.3): sqrt(0.04 + 0.2025 + 0.0784) = 0.56648, crossing 0.05: 0.01648.
    // Right from (0.5, -0.2, 0.2): sqrt(0.0225 + 0.0324) = 0.23431: -0.36569. Right acts.
    let p = problem(Arms::Either, [0.3, 0.4, 0.3], [0.5, -0.2, 0.2], vec![candidate([0.5, -0.05, 0.02], 0.6, 0.02)]);
    let s = solve(&p).unwrap();
    assert_eq!(s.status, AssignStatus::Solved);
    assert_eq!(s.assignment.len(), 1);
    assert_eq!(s.assignment[&Arm::Right].candidate, 0);
    assert_close(s.cost.unwrap(), 0.0549f64.sqrt() - 0.6, 1e-6, "cost");
}

#[test]
fn either_arm_falls_back_to_the_arm_that_reaches() {
    // The right TCP is next to c0 but the right shoulder is moved 0.9 m away (beyond reach):
    // the pair is excluded and the left arm takes it.
    let mut p = problem(Arms::Either, [0.3, 0.4, 0.3], [0.5, -0.1, 0.1], vec![candidate([0.5, 0.1, 0.02], 0.6, 0.02)]);
    if let Some(right) = p.arms.right.as_mut() {
        right.base = [0.5, -1.0, 0.02];
    }
    let s = solve(&p).unwrap();
    assert_eq!(s.status, AssignStatus::Solved, "{s:#?}");
    assert_eq!(s.assignment.keys().copied().collect::<Vec<_>>(), vec![Arm::Left]);
}

#[test]
fn a_pair_whose_naive_assignment_would_cross_is_uncrossed() {
    // The TCPs are crossed: left at y = -0.05, right at y = +0.05, candidates A (y = 0.2) and
    // B (y = -0.2), equal scores. Each arm's nearest candidate (the naive choice) crosses:
    // left -> B, right -> A, travel 0.17 each, crossing 0.2 each: 0.34 - 1 + 0.4 = -0.26.
    // Uncrossed: travel sqrt(0.25^2 + 0.08^2) = sqrt(0.0689) each: 2 sqrt(0.0689) - 1 = -0.47502.
    let (tl, tr) = ([0.5, -0.05, 0.1], [0.5, 0.05, 0.1]);
    let cands = vec![candidate([0.5, 0.2, 0.02], 0.5, 0.02), candidate([0.5, -0.2, 0.02], 0.5, 0.02)];
    let nearest = |tcp: [f64; 3]| {
        (0..2)
            .min_by(|&a, &b| {
                let d = |c: usize| (0..3).map(|i| (cands[c].point[i] - tcp[i]).powi(2)).sum::<f64>();
                d(a).total_cmp(&d(b))
            })
            .unwrap()
    };
    assert_eq!((nearest(tl), nearest(tr)), (1, 0), "the naive assignment crosses");
    let p = problem(Arms::Both, tl, tr, cands);
    let s = solve(&p).unwrap();
    assert_eq!(s.status, AssignStatus::Solved);
    assert_eq!((s.assignment[&Arm::Left].candidate, s.assignment[&Arm::Right].candidate), (0, 1));
    assert!(s.assignment[&Arm::Left].point[1] > s.assignment[&Arm::Right].point[1]);
    assert_close(s.cost.unwrap(), 2.0 * 0.0689f64.sqrt() - 1.0, 1e-6, "cost");

    // Without the crossing penalty the crossed pair is cheaper (-0.66), and the refinement's
    // hard no-crossing constraint rejects it. Both regions are equally far from their
    // shoulders, so the left point is held to the right arm's line from (0, -0.3) to
    // (0.5, 0.2), normal (-1, 1)/sqrt 2: the left centre (0.5, -0.2) lies
    // (-0.5 + 0.1)/sqrt 2 = -0.28284 from it, and its disc brings it 0.02 closer: 0.26284.
    let mut free = p.clone();
    free.weights.crossing = 0.0;
    let s = solve(&free).unwrap();
    assert_eq!(s.status, AssignStatus::Infeasible);
    assert!(s.assignment.is_empty());
    assert_eq!(s.violations.len(), 1, "{:?}", s.violations);
    assert_eq!(s.violations[0].constraint, "left_of_right");
    assert_close(s.violations[0].amount, 0.4 / 2f64.sqrt() - 0.02, 1e-5, "ordering violation");
    assert_eq!(s.solver.socp.as_ref().unwrap().status, "PrimalInfeasible");
}

#[test]
fn a_target_out_of_reach_is_explained() {
    // Right arm only, raised table at z = 0.3. The candidate (0.95, -0.3, 0.333) lies level
    // with the shoulder, 0.95 m in front of it; its disc (r = 0.02) comes to 0.93 m, which is
    // 0.075 m beyond the 0.855 m reach. The strict program is infeasible; the elastic one
    // moves the point to the disc's near edge (0.93, -0.3, 0.333).
    let mut p =
        problem(Arms::Right, [0.3, 0.3, 0.5], [0.5, -0.3, 0.5], vec![candidate([0.95, -0.3, 0.333], 0.9, 0.02)]);
    p.table_z = 0.3;
    p.workspace = BoxSpec { min: [0.0, -1.0, 0.3], max: [1.0, 1.0, 0.8] };
    let s = solve(&p).unwrap();
    assert_eq!(s.status, AssignStatus::Infeasible, "{s:#?}");
    assert!(s.assignment.is_empty());
    assert_eq!(s.solver.lp.as_ref().unwrap().status, "PrimalInfeasible");
    assert_eq!(s.solver.elastic_lp.as_ref().unwrap().status, "Solved");
    assert_eq!(s.violations.len(), 1, "{:?}", s.violations);
    let v = &s.violations[0];
    assert_eq!((v.constraint.as_str(), v.arm), ("reach", Some(Arm::Right)));
    assert_close(v.amount, 0.075, 1e-5, "reach violation");
    assert_eq!(v.message, "right arm: target 0.93 m from its base, reach 0.855 m");
    assert_point(s.closest[&Arm::Right].point, [0.93, -0.3, 0.333], "closest point");
}

#[test]
fn regions_closer_than_the_minimum_separation() {
    // Regions 0.1 m apart along y with radius 0.02: at most 0.1 + 2 * 0.02 = 0.14 m apart,
    // 0.01 m short of 0.15. The elastic program pushes each point 0.02 m outwards.
    let cands = |r| vec![candidate([0.5, 0.05, 0.02], 0.9, r), candidate([0.5, -0.05, 0.02], 0.9, r)];
    let p = problem(Arms::Both, [0.4, 0.25, 0.3], [0.4, -0.25, 0.3], cands(0.02));
    let s = solve(&p).unwrap();
    assert_eq!(s.status, AssignStatus::Infeasible);
    assert_eq!(s.violations.len(), 1, "{:?}", s.violations);
    assert_eq!(s.violations[0].constraint, "separation");
    assert_eq!(s.violations[0].arm, None);
    assert_close(s.violations[0].amount, 0.01, 1e-5, "separation violation");
    assert_eq!(s.violations[0].message, "grippers 0.14 m apart along the line joining their regions, minimum 0.15 m");
    assert_point(s.closest[&Arm::Left].point, [0.5, 0.07, 0.02], "left closest");
    assert_point(s.closest[&Arm::Right].point, [0.5, -0.07, 0.02], "right closest");

    // With radius 0.03 it fits: least squares splits the missing 0.05 m evenly, 0.025 m each.
    let p = problem(Arms::Both, [0.4, 0.25, 0.3], [0.4, -0.25, 0.3], cands(0.03));
    let s = solve(&p).unwrap();
    assert_eq!(s.status, AssignStatus::Solved);
    assert_point(s.assignment[&Arm::Left].point, [0.5, 0.075, 0.02], "left refined");
    assert_point(s.assignment[&Arm::Right].point, [0.5, -0.075, 0.02], "right refined");
    assert_close(s.assignment[&Arm::Left].shift, 0.025, 2e-5, "left shift");
}

#[test]
fn a_candidate_below_the_table_is_explained() {
    // z = -0.01 with the clearance plane at 0.002: 0.012 m too low; and 0.01 m below the
    // workspace floor z = 0 (less the 0.1 mm a grasp may rise above its candidate point).
    let p = problem(Arms::Left, [0.4, 0.25, 0.3], [0.4, -0.25, 0.3], vec![candidate([0.5, 0.2, -0.01], 0.9, 0.02)]);
    let s = solve(&p).unwrap();
    assert_eq!(s.status, AssignStatus::Infeasible);
    let named: Vec<_> = s.violations.iter().map(|v| (v.constraint.as_str(), v.arm)).collect();
    assert_eq!(named, vec![("table", Some(Arm::Left)), ("workspace", Some(Arm::Left))]);
    assert_close(s.violations[0].amount, 0.012, 1e-6, "table violation");
    assert_eq!(
        s.violations[0].message,
        "left arm: candidate 0 is at z = -0.01 m, below the table clearance z = 0.002 m"
    );
    assert_close(s.violations[1].amount, 0.0099, 1e-5, "workspace violation");
    // Inside the workspace, only the table is violated.
    let mut p = p;
    p.workspace.min[2] = -0.05;
    let s = solve(&p).unwrap();
    assert_eq!(s.violations.len(), 1, "{:?}", s.violations);
    assert_eq!(s.violations[0].constraint, "table");
}

#[test]
fn two_arms_never_share_a_region() {
    let mut cands = vec![candidate([0.5, 0.2, 0.02], 0.9, 0.02), candidate([0.5, -0.2, 0.02], 0.8, 0.02)];
    for c in &mut cands {
        c.region = Some(4);
    }
    let s = solve(&problem(Arms::Both, [0.4, 0.25, 0.3], [0.4, -0.25, 0.3], cands.clone())).unwrap();
    assert_eq!(s.status, AssignStatus::Infeasible);
    assert_eq!(s.violations[0].constraint, "regions");
    assert_eq!(s.violations[0].message, "step needs candidates from 2 distinct regions, found 1");
    assert!(s.solver.lp.is_none(), "nothing to solve");
    // A third candidate in another region: the left arm (higher score on its side) keeps region 4.
    cands.push(CandidateSpec { region: Some(7), ..candidate([0.6, -0.25, 0.02], 0.5, 0.02) });
    let s = solve(&problem(Arms::Both, [0.4, 0.25, 0.3], [0.4, -0.25, 0.3], cands)).unwrap();
    assert_eq!(s.status, AssignStatus::Solved);
    assert_eq!((s.assignment[&Arm::Left].candidate, s.assignment[&Arm::Right].candidate), (0, 2));
}

#[test]
fn ties_are_broken_by_candidate_order() {
    let c = candidate([0.5, -0.2, 0.02], 0.5, 0.02);
    for _ in 0..3 {
        let s = solve(&problem(Arms::Right, [0.4, 0.25, 0.3], [0.4, -0.25, 0.3], vec![c.clone(), c.clone()])).unwrap();
        assert_eq!(s.status, AssignStatus::Solved);
        assert_eq!(s.assignment[&Arm::Right].candidate, 0);
        assert_eq!(s.solver.lp.as_ref().unwrap().integral, Some(true));
    }
    // Either arm at equal cost (mirror image): the left arm goes first.
    let s =
        solve(&problem(Arms::Either, [0.4, 0.1, 0.3], [0.4, -0.1, 0.3], vec![candidate([0.5, 0.0, 0.02], 0.5, 0.02)]))
            .unwrap();
    assert_eq!(s.assignment.keys().copied().collect::<Vec<_>>(), vec![Arm::Left]);
}

#[test]
fn no_candidates_is_an_answer_not_an_error() {
    let s = solve(&problem(Arms::Left, [0.4, 0.25, 0.3], [0.4, -0.25, 0.3], Vec::new())).unwrap();
    assert_eq!(s.status, AssignStatus::Infeasible);
    assert_eq!(s.violations[0].constraint, "candidates");
}

#[test]
fn malformed_problems_name_the_field() {
    let good = problem(Arms::Both, [0.4, 0.25, 0.3], [0.4, -0.25, 0.3], vec![candidate([0.5, 0.2, 0.02], 0.9, 0.02)]);
    let field = |p: &AssignProblem| match solve(p) {
        Err(ProblemError::Invalid { field, .. }) => field,
        other => panic!("expected invalid, got {other:?}"),
    };
    let mut p = good.clone();
    p.step.regions = 1;
    assert_eq!(field(&p), "step.regions");
    let mut p = good.clone();
    p.arms.right = None;
    assert_eq!(field(&p), "arms.right");
    let mut p = good.clone();
    p.candidates[0].radius = -0.01;
    assert_eq!(field(&p), "candidates[0].radius");
    let mut p = good.clone();
    p.workspace.min[2] = 0.7;
    assert_eq!(field(&p), "workspace.min.z");
    let mut p = good;
    p.candidates[0].point[1] = f64::NAN;
    assert_eq!(field(&p), "candidates[0]");
    let err = super::parse_problem(r#"{"step": {"id": "s", "arms": "both", "regions": "two"}}"#).unwrap_err();
    assert!(err.to_string().contains("at `step.regions`"), "{err}");
}

#[test]
fn checked_in_schema_equals_the_generated_one() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../schemas/assign-problem.schema.json");
    let on_disk = std::fs::read_to_string(&path).unwrap();
    assert!(
        on_disk == super::json_schema(),
        "{} is stale: regenerate it with `agdo assign --schema > schemas/assign-problem.schema.json`",
        path.display()
    );
}

#[test]
fn regions_one_behind_the_other_on_one_side_are_not_a_crossing() {
    // Both regions on the robot's right (y about -0.26), one near (x = 0.31), one far
    // (x = 0.66), as when both arms take the right edge of a towel. The left arm takes the near
    // one, the right arm the far one: seen from above the left arm's line (0, 0.3) -> near
    // region stays clear of the right arm's line (0, -0.3) -> far region, so the step is
    // feasible although the left gripper ends 0.01 m right (-y) of the right gripper.
    let near = candidate([0.31, -0.26, 0.02], 0.5, 0.01);
    let far = candidate([0.66, -0.25, 0.02], 0.5, 0.01);
    let p = problem(Arms::Both, [0.3, 0.1, 0.3], [0.6, -0.2, 0.3], vec![near, far]);
    let s = solve(&p).unwrap();
    assert_eq!(s.status, AssignStatus::Solved, "{s:#?}");
    assert_eq!((s.assignment[&Arm::Left].candidate, s.assignment[&Arm::Right].candidate), (0, 1));
    // The same pair with the far region moved in front of the left arm's path crosses.
    let crossing = candidate([0.31, -0.24, 0.02], 0.5, 0.01);
    let mut q = p.clone();
    q.candidates = vec![candidate([0.66, -0.30, 0.02], 0.5, 0.01), crossing];
    q.weights.crossing = 0.0;
    let s = solve(&q).unwrap();
    if s.status == AssignStatus::Solved {
        let (l, r) = (s.assignment[&Arm::Left].point, s.assignment[&Arm::Right].point);
        // Whichever pair was chosen, the near point is on its own side of the far arm's line.
        let left_near = l[0] < r[0];
        let (b, c, pnt, sign) = if left_near { ([0.0, -0.3], r, l, 1.0) } else { ([0.0, 0.3], l, r, -1.0) };
        let d = [c[0] - b[0], c[1] - b[1]];
        let side = sign * (d[0] * (pnt[1] - b[1]) - d[1] * (pnt[0] - b[0]));
        assert!(side >= -1e-6, "crossing accepted: {s:#?}");
    }
}

#[test]
fn a_solution_a_few_thousandths_short_of_an_assignment_is_that_assignment() {
    // Two assignments costing within the tie break of each other: Clarabel stopped there.
    assert!(super::assign::integral(&[0.995_886, 0.004_114, 0.004_114, 0.995_886]));
    assert!(!super::assign::integral(&[0.5, 0.5, 0.5, 0.5]));
    assert!(!super::assign::integral(&[0.9, 0.1, 0.1, 0.9]));
}

#[test]
fn a_failed_solver_says_which_program_failed_and_how() {
    use super::solution::{AssignSolution, AssignTimings, SolverReport, SolverReports};
    let report =
        |status: &str, integral| SolverReport { status: status.into(), iterations: 9, objective: 0.0, integral };
    let failed = |solver| AssignSolution {
        step: "grasp".into(),
        status: AssignStatus::SolverFailed,
        assignment: Default::default(),
        cost: None,
        violations: Vec::new(),
        closest: Default::default(),
        solver,
        timings_ms: AssignTimings::default(),
    };
    let between = failed(SolverReports { lp: Some(report("Solved", Some(false))), ..Default::default() });
    assert!(
        between.explanation().contains("assignment program's solution lies between assignments"),
        "{}",
        between.explanation()
    );
    let stopped = failed(SolverReports {
        lp: Some(report("Solved", Some(true))),
        socp: Some(report("MaxIterations", None)),
        ..Default::default()
    });
    assert_eq!(stopped.explanation(), "the refinement program was not solved (Clarabel: MaxIterations)");
}
