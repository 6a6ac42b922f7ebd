//! A small builder for the conic programs handed to Clarabel (interior-point solver for
//! `min 1/2 x'Px + q'x  s.t.  Ax + s = b, s in K`): rows are added cone by cone as
//! `(coefficients, b)`, so that each constraint reads as `b - a'x` in its cone, and the solve
//! returns Clarabel's status and solution as data.

use super::solution::SolverReport;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};

/// One row of `A` (sparse: variable index, coefficient) and its entry of `b`.
pub(crate) type Row = (Vec<(usize, f64)>, f64);

/// A conic program under construction.
pub(crate) struct ConeProgram {
    n: usize,
    p_diag: Vec<f64>,
    q: Vec<f64>,
    rows: Vec<Row>,
    cones: Vec<SupportedConeT<f64>>,
}

/// What Clarabel returned.
pub(crate) struct ConeSolution {
    pub status: SolverStatus,
    pub x: Vec<f64>,
    pub report: SolverReport,
}

impl ConeSolution {
    pub fn solved(&self) -> bool {
        matches!(self.status, SolverStatus::Solved | SolverStatus::AlmostSolved)
    }

    pub fn infeasible(&self) -> bool {
        matches!(self.status, SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible)
    }
}

impl ConeProgram {
    /// `n` variables, zero objective.
    pub fn new(n: usize) -> Self {
        Self { n, p_diag: vec![0.0; n], q: vec![0.0; n], rows: Vec::new(), cones: Vec::new() }
    }

    /// Add `weight * x_i^2` (a diagonal term of 1/2 x'Px with P_ii = 2 weight) and `linear * x_i`.
    pub fn add_objective(&mut self, i: usize, weight: f64, linear: f64) {
        self.p_diag[i] += 2.0 * weight;
        self.q[i] += linear;
    }

    /// Rows `a'x = b`.
    pub fn equal(&mut self, rows: Vec<Row>) {
        self.push(rows, SupportedConeT::ZeroConeT)
    }

    /// Rows `a'x <= b`.
    pub fn at_most(&mut self, rows: Vec<Row>) {
        self.push(rows, SupportedConeT::NonnegativeConeT)
    }

    /// One second-order cone: with `s_i = b_i - a_i'x`, `s_0 >= |(s_1, ..)|`.
    pub fn second_order(&mut self, rows: Vec<Row>) {
        self.push(rows, SupportedConeT::SecondOrderConeT)
    }

    fn push(&mut self, rows: Vec<Row>, cone: fn(usize) -> SupportedConeT<f64>) {
        if rows.is_empty() {
            return;
        }
        self.cones.push(cone(rows.len()));
        self.rows.extend(rows);
    }

    /// Solve with Clarabel; `precise` tightens the gap tolerances from 1e-8 to 1e-11, which a
    /// least-squares objective needs for micrometre-accurate points (an objective error e
    /// moves the point by about sqrt(e)). Construction errors (which would be a bug in the
    /// builder) are reported as a status string rather than a panic.
    pub fn solve(self, precise: bool) -> ConeSolution {
        let m = self.rows.len();
        let (mut ii, mut jj, mut vv) = (Vec::new(), Vec::new(), Vec::new());
        for (r, (coefficients, _)) in self.rows.iter().enumerate() {
            for &(j, v) in coefficients {
                ii.push(r);
                jj.push(j);
                vv.push(v);
            }
        }
        let a = CscMatrix::new_from_triplets(m, self.n, ii, jj, vv);
        let diag: Vec<usize> = (0..self.n).filter(|&i| self.p_diag[i] != 0.0).collect();
        let pv: Vec<f64> = diag.iter().map(|&i| self.p_diag[i]).collect();
        let p = CscMatrix::new_from_triplets(self.n, self.n, diag.clone(), diag, pv);
        let b: Vec<f64> = self.rows.iter().map(|(_, b)| *b).collect();
        let failed = |status: String| ConeSolution {
            status: SolverStatus::NumericalError,
            x: Vec::new(),
            report: SolverReport { status, iterations: 0, objective: f64::NAN, integral: None },
        };
        let settings = match DefaultSettingsBuilder::default()
            .verbose(false)
            .max_iter(100)
            .tol_gap_abs(if precise { 1e-11 } else { 1e-8 })
            .tol_gap_rel(if precise { 1e-11 } else { 1e-8 })
            .build()
        {
            Ok(s) => s,
            Err(e) => return failed(format!("SettingsError: {e}")),
        };
        let mut solver = match DefaultSolver::new(&p, &self.q, &a, &b, &self.cones, settings) {
            Ok(s) => s,
            Err(e) => return failed(format!("BadInput: {e}")),
        };
        solver.solve();
        let s = &solver.solution;
        ConeSolution {
            status: s.status,
            x: s.x.clone(),
            report: SolverReport {
                status: format!("{:?}", s.status),
                iterations: s.iterations,
                objective: s.obj_val,
                integral: None,
            },
        }
    }
}
