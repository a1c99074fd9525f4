//! The OCBF QP: solved exactly in closed form ([`solve_exact`], what the roles use by default),
//! or in clarabel ([`QpSolver`], the reference), with one clarabel solver per constraint shape,
//! set up once and updated in place for every later solve of that shape. [`Solver`] is what a
//! vehicle holds: the scenario's choice (`control.solver`), and with `control.verify_qp` the
//! other solver on every QP too, counting where they disagree ([`QpVerify`]).
//!
//! Decision z = (u, e). Cost (u - u_ref)^2 / 2 + lambda e^2, i.e. P = diag(1, 2 lambda),
//! q = (-u_ref, 0). Constraints `A z <= b` in one nonnegative cone, rows in this order, each
//! present only when it applies:
//!
//! | row          | meaning                                   |
//! |--------------|-------------------------------------------|
//! | `rear`       | rear-end CBF (b1), when there is an i_p   |
//! | `merge`      | merging CBF (b2), when there is an i_c    |
//! | `merge_alt`  | second merging row (see `event`)          |
//! | `v_max`      | top speed CBF (b3)                        |
//! | `v_min`      | minimum speed CBF (b4)                    |
//! | `clf`        | soft CLF: coef u - e <= rhs               |
//! | `u_max`      | u <= u_max                                |
//! | `u_min`      | -u <= -u_min                              |
//!
//! A vehicle meets only a handful of shapes (which CBF rows apply), so [`QpSolver`] keeps one
//! clarabel solver per shape: its sparsity pattern never changes, and each solve only updates
//! the numbers. Infeasible QPs: the status is reported and the documented fallback, u = u_min
//! (full braking, what the authors apply), is used.
//!
//! Settings: presolve and zero-dropping are off (in-place updates need them off); equilibration
//! and iterative refinement are off too, because this 2-variable problem is well scaled and they
//! cost a third of the solve time, and the gap/feasibility tolerances are 1e-7 instead of 1e-8,
//! one interior-point iteration less (see the `control` benchmark). The random-QP tests check the
//! accuracy that remains (u within 1e-4 of an independent oracle, rows within 1e-6), at lab and
//! full scale.

use crate::cbf::{ClfRow, UBound};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT,
    SolverStatus,
};
use serde::{Deserialize, Serialize};

pub const ROW_REAR: usize = 0;
pub const ROW_MERGE: usize = 1;
pub const ROW_MERGE_ALT: usize = 2;
pub const ROW_VMAX: usize = 3;
pub const ROW_VMIN: usize = 4;
const CBF_ROWS: usize = 5;
const CBF_NAMES: [&str; CBF_ROWS] = ["rear", "merge", "merge_alt", "v_max", "v_min"];

/// Everything one QP instance depends on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct QpInput {
    pub u_ref: f64,
    pub lambda: f64,
    /// CBF rows in the order above; `None` for a row that does not apply.
    pub cbf: [Option<UBound>; CBF_ROWS],
    pub clf: ClfRow,
    pub u_min: f64,
    pub u_max: f64,
}

/// One row of `A z <= b` as handed to the solver.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct QpRow {
    pub name: &'static str,
    /// (coefficient of u, coefficient of e).
    pub a: [f64; 2],
    pub b: f64,
}

/// The QP exactly as handed to the solver, for the QP trace.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QpMatrices {
    /// Upper triangle of P: [p11, p12, p22].
    pub p: [f64; 3],
    pub q: [f64; 2],
    pub rows: Vec<QpRow>,
}

impl QpInput {
    /// The cost at control `u` with the best slack for it: (u - u_ref)² / 2 + lambda e², with
    /// e = max(0, c u - rhs).
    pub fn cost(&self, u: f64) -> f64 {
        let e = (self.clf.coef_u * u - self.clf.rhs).max(0.0);
        0.5 * (u - self.u_ref).powi(2) + self.lambda * e * e
    }

    /// The rows of `A z <= b` in solver order (no allocation: the hot path reads these).
    pub fn rows(&self) -> impl Iterator<Item = QpRow> + '_ {
        let cbf = self.cbf.iter().zip(CBF_NAMES).filter_map(|(bound, name)| {
            bound.map(|b| QpRow {
                name,
                a: [b.a, 0.0],
                b: b.r,
            })
        });
        cbf.chain([
            QpRow {
                name: "clf",
                a: [self.clf.coef_u, -1.0],
                b: self.clf.rhs,
            },
            QpRow {
                name: "u_max",
                a: [1.0, 0.0],
                b: self.u_max,
            },
            QpRow {
                name: "u_min",
                a: [-1.0, 0.0],
                b: -self.u_min,
            },
        ])
    }

    /// Which constraints make this QP infeasible, as a label for the report: `rear`, `merge`,
    /// `speed` (b3/b4), or several joined by `+`. With one decision variable that matters (u;
    /// the CLF is soft), each CBF row is a half-line for u. A row whose half-line misses
    /// [u_min, u_max] is infeasible on its own; when none is but together they are, the rows
    /// that set the tightest upper and lower limits conflict with each other. `None` when the
    /// rows are feasible together (a QP reported infeasible then failed for numerical reasons).
    pub fn blocking(&self) -> Option<String> {
        let group = |row: usize| match row {
            ROW_REAR => "rear",
            ROW_MERGE | ROW_MERGE_ALT => "merge",
            _ => "speed",
        };
        let tol = 1e-9;
        let (mut lo, mut hi) = (self.u_min, self.u_max);
        let (mut lo_row, mut hi_row) = (None, None);
        let mut alone = std::collections::BTreeSet::new();
        for (row, bound) in self.cbf.iter().enumerate() {
            let Some(b) = bound else { continue };
            // a u <= r.
            let (row_lo, row_hi) = if b.a > 0.0 {
                (f64::NEG_INFINITY, b.r / b.a)
            } else if b.a < 0.0 {
                (b.r / b.a, f64::INFINITY)
            } else if b.r >= -tol {
                (f64::NEG_INFINITY, f64::INFINITY)
            } else {
                (f64::INFINITY, f64::NEG_INFINITY)
            };
            if row_lo > self.u_max + tol || row_hi < self.u_min - tol || row_lo > row_hi {
                alone.insert(group(row));
            }
            if row_lo > lo {
                (lo, lo_row) = (row_lo, Some(row));
            }
            if row_hi < hi {
                (hi, hi_row) = (row_hi, Some(row));
            }
        }
        if alone.is_empty() && lo > hi + tol {
            alone.extend(lo_row.map(group));
            alone.extend(hi_row.map(group));
        }
        (!alone.is_empty()).then(|| alone.into_iter().collect::<Vec<_>>().join("+"))
    }

    /// Upper triangle of P: [p11, p12, p22].
    fn p(&self) -> [f64; 3] {
        [1.0, 0.0, 2.0 * self.lambda]
    }

    fn q(&self) -> [f64; 2] {
        [-self.u_ref, 0.0]
    }

    pub fn matrices(&self) -> QpMatrices {
        QpMatrices {
            p: self.p(),
            q: self.q(),
            rows: self.rows().collect(),
        }
    }

    /// Which CBF rows apply, as a bit mask: the solver's shape key.
    fn shape(&self) -> u8 {
        self.cbf
            .iter()
            .enumerate()
            .filter(|(_, b)| b.is_some())
            .fold(0, |m, (i, _)| m | 1 << i)
    }

    /// The interval every u-only row leaves for u, `(lo, hi, empty)`: `empty` when a row
    /// `0 u <= r` has `r` below `-tol`.
    pub fn u_interval(&self, tol: f64) -> (f64, f64, bool) {
        let (mut lo, mut hi, mut empty) = (f64::NEG_INFINITY, f64::INFINITY, false);
        for b in self.u_bounds() {
            if b.a > 0.0 {
                hi = hi.min(b.r / b.a);
            } else if b.a < 0.0 {
                lo = lo.max(b.r / b.a);
            } else if b.r < -tol {
                empty = true;
            }
        }
        (lo, hi, empty)
    }

    /// Every u-only row as `a u <= r` (CBF rows that apply and the control bounds).
    pub fn u_bounds(&self) -> impl Iterator<Item = UBound> + '_ {
        self.cbf.iter().flatten().copied().chain([
            UBound {
                a: 1.0,
                r: self.u_max,
            },
            UBound {
                a: -1.0,
                r: -self.u_min,
            },
        ])
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum QpStatus {
    Solved,
    Infeasible,
    Failed,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct QpSolution {
    pub status: QpStatus,
    /// The control to apply: the solution when solved, the fallback u_min otherwise.
    pub u: f64,
    /// The CLF slack (`None` when not solved).
    pub e: Option<f64>,
    pub iterations: u32,
    /// Solve time as clarabel measured it, microseconds.
    pub solve_us: f64,
}

/// One set-up solver and its update scratch.
struct ShapeSolver {
    shape: u8,
    solver: DefaultSolver<f64>,
    /// A's nonzeros in CSC order: column u (every row), then column e (the CLF row).
    a_nz: Vec<f64>,
    b: Vec<f64>,
    p_nz: Vec<f64>,
    q: Vec<f64>,
}

/// Reusable clarabel solvers, one per constraint shape.
pub struct QpSolver {
    shapes: Vec<ShapeSolver>,
    settings: DefaultSettings<f64>,
}

impl Default for QpSolver {
    fn default() -> Self {
        Self::new()
    }
}

fn csc(m: &QpMatrices) -> (CscMatrix<f64>, CscMatrix<f64>, Vec<f64>) {
    let n = m.rows.len();
    let clf = m
        .rows
        .iter()
        .position(|r| r.name == "clf")
        .expect("clf row");
    let p = CscMatrix::new(2, 2, vec![0, 1, 3], vec![0, 0, 1], m.p.to_vec());
    let mut rowval: Vec<usize> = (0..n).collect();
    rowval.push(clf);
    let a = CscMatrix::new(n, 2, vec![0, n, n + 1], rowval, a_values(m));
    let b = m.rows.iter().map(|r| r.b).collect();
    (p, a, b)
}

fn a_values(m: &QpMatrices) -> Vec<f64> {
    let mut nz: Vec<f64> = m.rows.iter().map(|r| r.a[0]).collect();
    nz.push(m.rows.iter().find(|r| r.name == "clf").expect("clf row").a[1]);
    nz
}

impl QpSolver {
    pub fn new() -> QpSolver {
        Self::with_settings(Self::default_settings())
    }

    /// The settings mergebed uses (see the module documentation).
    pub fn default_settings() -> DefaultSettings<f64> {
        DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .input_sparse_dropzeros(false)
            .equilibrate_enable(false)
            .iterative_refinement_enable(false)
            .tol_gap_abs(1e-7)
            .tol_gap_rel(1e-7)
            .tol_feas(1e-7)
            .build()
            .expect("valid clarabel settings")
    }

    /// A solver with explicit settings (benchmarks compare variants with this).
    pub fn with_settings(settings: DefaultSettings<f64>) -> QpSolver {
        QpSolver {
            shapes: Vec::new(),
            settings,
        }
    }

    fn solver_for(&mut self, input: &QpInput) -> Option<&mut DefaultSolver<f64>> {
        let shape = input.shape();
        let pos = match self.shapes.iter().position(|s| s.shape == shape) {
            Some(pos) => {
                let s = &mut self.shapes[pos];
                for ((a, b), row) in s.a_nz.iter_mut().zip(s.b.iter_mut()).zip(input.rows()) {
                    *a = row.a[0];
                    *b = row.b;
                }
                *s.a_nz.last_mut().expect("clf entry") = -1.0;
                s.p_nz.copy_from_slice(&input.p());
                s.q.copy_from_slice(&input.q());
                if s.solver.update_data(&s.p_nz, &s.q, &s.a_nz, &s.b).is_err() {
                    self.shapes.remove(pos);
                    return self.solver_for(input);
                }
                pos
            }
            None => {
                let m = &input.matrices();
                let (p, a, b) = csc(m);
                let cones = [NonnegativeConeT(m.rows.len())];
                let solver =
                    DefaultSolver::new(&p, &m.q, &a, &b, &cones, self.settings.clone()).ok()?;
                self.shapes.push(ShapeSolver {
                    shape,
                    solver,
                    a_nz: a_values(m),
                    b,
                    p_nz: m.p.to_vec(),
                    q: m.q.to_vec(),
                });
                self.shapes.len() - 1
            }
        };
        Some(&mut self.shapes[pos].solver)
    }

    /// Solves one instance.
    pub fn solve(&mut self, input: &QpInput) -> QpSolution {
        let Some(solver) = self.solver_for(input) else {
            return QpSolution {
                status: QpStatus::Failed,
                u: input.u_min,
                e: None,
                iterations: 0,
                solve_us: 0.0,
            };
        };
        solver.solve();
        let sol = &solver.solution;
        let status = match sol.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => QpStatus::Solved,
            SolverStatus::PrimalInfeasible | SolverStatus::AlmostPrimalInfeasible => {
                QpStatus::Infeasible
            }
            _ => QpStatus::Failed,
        };
        let (u, e) = match status {
            QpStatus::Solved => (sol.x[0].clamp(input.u_min, input.u_max), Some(sol.x[1])),
            _ => (input.u_min, None),
        };
        QpSolution {
            status,
            u,
            e,
            iterations: sol.iterations,
            solve_us: sol.solve_time * 1e6,
        }
    }
}

/// How far apart the two solvers' u may be and still agree, m/s²: clarabel stops at a gap of
/// 1e-7, which on flat objectives (u_ref far outside a narrow interval) leaves u off by up to
/// about 5e-4 (`qp` tests, 20,000 random QPs).
pub const VERIFY_U_TOL: f64 = 1e-3;

/// Where the exact solver and clarabel disagreed over a run (`control.verify_qp`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct QpVerify {
    /// QPs solved by both.
    pub checked: u64,
    /// One said infeasible, the other solved it.
    pub status_mismatch: u64,
    /// clarabel failed (neither solved nor infeasible) where the exact solver answered.
    pub clarabel_failed: u64,
    /// Both solved, with u more than [`VERIFY_U_TOL`] apart.
    pub u_mismatch: u64,
    /// Both solved, and the exact solver's cost was above clarabel's at a u inside the rows
    /// (the exact answer is the optimum: this would be a bug in it).
    pub exact_worse: u64,
    /// The largest |u_exact - u_clarabel| where both solved.
    pub max_du: f64,
}

impl QpVerify {
    pub fn add(&mut self, o: &QpVerify) {
        self.checked += o.checked;
        self.status_mismatch += o.status_mismatch;
        self.clarabel_failed += o.clarabel_failed;
        self.u_mismatch += o.u_mismatch;
        self.exact_worse += o.exact_worse;
        self.max_du = self.max_du.max(o.max_du);
    }

    /// No disagreement but clarabel's own failures.
    pub fn agreed(&self) -> bool {
        self.status_mismatch == 0 && self.u_mismatch == 0 && self.exact_worse == 0
    }

    fn compare(&mut self, input: &QpInput, exact: &QpSolution, clarabel: &QpSolution) {
        self.checked += 1;
        match (exact.status, clarabel.status) {
            (_, QpStatus::Failed) => self.clarabel_failed += 1,
            (QpStatus::Solved, QpStatus::Solved) => {
                let du = (exact.u - clarabel.u).abs();
                self.max_du = self.max_du.max(du);
                if du > VERIFY_U_TOL {
                    self.u_mismatch += 1;
                }
                // Only against a clarabel answer inside the rows: an interior-point solution
                // may sit a hair outside them, where the cost is lower.
                let (lo, hi, _) = input.u_interval(1e-9);
                let (ce, cc) = (input.cost(exact.u), input.cost(clarabel.u));
                let inside = (lo..=hi).contains(&clarabel.u);
                if inside && ce > cc + 1e-9 * (1.0 + cc.abs()) {
                    self.exact_worse += 1;
                }
            }
            (a, b) if a == b => {}
            _ => self.status_mismatch += 1,
        }
    }
}

/// The QP solver a vehicle holds: the scenario's backend, and with `verify` the other one on
/// every QP too (the chosen one's answer is used).
pub struct Solver {
    backend: crate::scenario::QpBackend,
    clarabel: QpSolver,
    verify: Option<QpVerify>,
}

impl Solver {
    pub fn new(backend: crate::scenario::QpBackend, verify: bool) -> Solver {
        Solver {
            backend,
            clarabel: QpSolver::new(),
            verify: verify.then(QpVerify::default),
        }
    }

    pub fn solve(&mut self, input: &QpInput) -> QpSolution {
        use crate::scenario::QpBackend;
        let Some(counts) = &mut self.verify else {
            return match self.backend {
                QpBackend::Exact => solve_exact(input),
                QpBackend::Clarabel => self.clarabel.solve(input),
            };
        };
        let exact = solve_exact(input);
        let clarabel = self.clarabel.solve(input);
        counts.compare(input, &exact, &clarabel);
        match self.backend {
            QpBackend::Exact => exact,
            QpBackend::Clarabel => clarabel,
        }
    }

    /// The disagreements so far (`None` without verification).
    pub fn verify(&self) -> Option<QpVerify> {
        self.verify
    }
}

/// The same QP solved exactly, without clarabel. Every row but the CLF constrains u alone, so
/// the rows make an interval [lo, hi] for u (empty: infeasible); for a given u the best slack is
/// e = max(0, c u - rhs) (c the CLF row's coefficient), which leaves a convex piecewise
/// quadratic in u. Its unconstrained minimum is u_ref where the CLF holds there, else
/// (u_ref + 2 lambda c rhs) / (1 + 2 lambda c^2); clamped to the interval, that is the optimum.
/// About a hundred floating-point operations: the reference solver stays clarabel, and tests
/// (and `control.verify_qp`, on every QP of a run) cross-check the two.
pub fn solve_exact(input: &QpInput) -> QpSolution {
    let started = std::time::Instant::now();
    let tol = 1e-9;
    let (lo, hi, empty) = input.u_interval(tol);
    if empty || lo > hi + tol {
        return QpSolution {
            status: QpStatus::Infeasible,
            u: input.u_min,
            e: None,
            iterations: 0,
            solve_us: started.elapsed().as_secs_f64() * 1e6,
        };
    }
    let (c, rhs) = (input.clf.coef_u, input.clf.rhs);
    let free = if c * input.u_ref - rhs <= 0.0 {
        input.u_ref
    } else {
        (input.u_ref + 2.0 * input.lambda * c * rhs) / (1.0 + 2.0 * input.lambda * c * c)
    };
    // max then min: within the tolerance lo may exceed hi by a hair (clamp would panic).
    let u = free.max(lo).min(hi);
    QpSolution {
        status: QpStatus::Solved,
        u,
        e: Some((c * u - rhs).max(0.0)),
        iterations: 0,
        solve_us: started.elapsed().as_secs_f64() * 1e6,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Independent oracle: the u-rows make an interval; the e-part is solved in closed form.
    /// For fixed u the best e is max(0, coef u - rhs); minimize over a fine grid of the interval
    /// then refine with golden-section (the objective in u is convex).
    fn oracle(input: &QpInput) -> Option<(f64, f64)> {
        let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
        for b in input.u_bounds() {
            if b.a > 0.0 {
                hi = hi.min(b.r / b.a);
            } else if b.a < 0.0 {
                lo = lo.max(b.r / b.a);
            } else if b.r < 0.0 {
                return None;
            }
        }
        if lo > hi + 1e-9 {
            return None;
        }
        let cost = |u: f64| {
            let e = (input.clf.coef_u * u - input.clf.rhs).max(0.0);
            0.5 * (u - input.u_ref).powi(2) + input.lambda * e * e
        };
        let (mut a, mut b) = (lo, hi.max(lo));
        for _ in 0..200 {
            let m1 = a + (b - a) * 0.381_966;
            let m2 = a + (b - a) * 0.618_034;
            if cost(m1) <= cost(m2) {
                b = m2
            } else {
                a = m1
            }
        }
        let u = 0.5 * (a + b);
        Some((u, cost(u)))
    }

    fn random_input(rng: &mut ChaCha8Rng) -> QpInput {
        let mut cbf = [None; CBF_ROWS];
        for slot in cbf.iter_mut() {
            if rng.random_bool(0.7) {
                let a: f64 = rng.random_range(-2.0..2.0);
                *slot = Some(UBound {
                    a,
                    r: rng.random_range(-3.0..3.0),
                });
            }
        }
        QpInput {
            u_ref: rng.random_range(-3.0..3.0),
            lambda: 10.0,
            cbf,
            clf: ClfRow {
                coef_u: rng.random_range(-2.0..2.0),
                rhs: -rng.random_range(0.0..3.0),
            },
            u_min: -2.0,
            u_max: 2.0,
        }
    }

    /// The exact solver against clarabel and the golden-section oracle, on random QPs of every
    /// shape: the same verdict wherever the interval is not degenerate, and the same u.
    #[test]
    fn the_exact_solver_agrees_with_clarabel_on_random_qps() {
        let mut rng = ChaCha8Rng::seed_from_u64(24);
        let mut solver = QpSolver::new();
        let (mut solved, mut infeasible, mut worst) = (0, 0, 0.0f64);
        let mut clarabel_failed = 0;
        for _ in 0..20_000 {
            let input = random_input(&mut rng);
            let (lo, hi, _) = input.u_interval(1e-9);
            if (lo - hi).abs() < 1e-6 {
                continue; // on the edge of feasibility either verdict is right
            }
            let exact = solve_exact(&input);
            let reference = solver.solve(&input);
            // The oracle is the truth; clarabel now and then fails on a feasible QP (its
            // fallback, u_min, is full braking), which the exact solver never does.
            let truth = oracle(&input).map_or(QpStatus::Infeasible, |_| QpStatus::Solved);
            assert_eq!(exact.status, truth, "{input:?}");
            if reference.status == QpStatus::Failed {
                clarabel_failed += 1;
                continue;
            }
            assert_eq!(exact.status, reference.status, "{input:?}");
            match exact.status {
                QpStatus::Solved => {
                    solved += 1;
                    let cost = |u: f64| {
                        let e = (input.clf.coef_u * u - input.clf.rhs).max(0.0);
                        0.5 * (u - input.u_ref).powi(2) + input.lambda * e * e
                    };
                    // No worse than clarabel, whose interior point stops at its gap and
                    // feasibility tolerances (a row may be crossed by ~1e-7, which lowers the
                    // cost a hair): on flat objectives its u can be off by a few 1e-4.
                    let c = cost(reference.u);
                    assert!(cost(exact.u) <= c + 1e-6 * (1.0 + c), "{input:?}");
                    let off = (exact.u - reference.u).abs();
                    worst = worst.max(off);
                    assert!(off < 1e-3, "{input:?}: {exact:?} {reference:?}");
                    let (u, _) = oracle(&input).unwrap();
                    assert!(
                        (exact.u - u).abs() < 1e-6,
                        "{input:?}: {exact:?} oracle {u}"
                    );
                }
                _ => infeasible += 1,
            }
        }
        eprintln!(
            "{solved} solved, {infeasible} infeasible, clarabel failed on {clarabel_failed}; \
             largest |u - clarabel's u| {worst:.1e}"
        );
        assert!(
            solved > 2_000 && infeasible > 2_000,
            "{solved} {infeasible}"
        );
    }

    #[test]
    fn random_qps_are_optimal_feasible_or_reported_infeasible() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut solver = QpSolver::new();
        let (mut solved, mut infeasible) = (0, 0);
        for case in 0..2000 {
            let input = random_input(&mut rng);
            let got = solver.solve(&input);
            match oracle(&input) {
                None => {
                    assert_eq!(got.status, QpStatus::Infeasible, "case {case}: {input:?}");
                    assert_eq!(got.u, input.u_min, "fallback is u_min");
                    infeasible += 1;
                }
                Some((u_star, cost_star)) => {
                    assert_eq!(got.status, QpStatus::Solved, "case {case}: {input:?}");
                    for b in input.u_bounds() {
                        assert!(b.a * got.u <= b.r + 1e-6, "case {case}: row violated");
                    }
                    assert!(input.clf.coef_u * got.u - got.e.unwrap() <= input.clf.rhs + 1e-6);
                    let e = (input.clf.coef_u * got.u - input.clf.rhs).max(0.0);
                    let cost = 0.5 * (got.u - input.u_ref).powi(2) + input.lambda * e * e;
                    assert!(
                        cost <= cost_star + 1e-6 * (1.0 + cost_star.abs()),
                        "case {case}"
                    );
                    assert!(
                        (got.u - u_star).abs() < 1e-4,
                        "case {case}: {} vs {u_star}",
                        got.u
                    );
                    solved += 1;
                }
            }
        }
        assert!(
            solved > 300 && infeasible > 300,
            "{solved} solved, {infeasible} infeasible"
        );
    }

    #[test]
    fn random_full_scale_qps_are_accurate() {
        // Full-scale magnitudes: rhs up to hundreds, u in [-5.886, 3.924].
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let mut solver = QpSolver::new();
        for case in 0..1000 {
            let mut input = random_input(&mut rng);
            input.u_min = -5.886;
            input.u_max = 3.924;
            for b in input.cbf.iter_mut().flatten() {
                b.r *= 60.0;
            }
            input.clf.coef_u *= 20.0;
            input.clf.rhs *= 400.0;
            let got = solver.solve(&input);
            match oracle(&input) {
                None => assert_eq!(got.status, QpStatus::Infeasible, "case {case}"),
                Some((u_star, _)) => {
                    assert_eq!(got.status, QpStatus::Solved, "case {case}: {input:?}");
                    assert!(
                        (got.u - u_star).abs() < 1e-4,
                        "case {case}: {} vs {u_star}",
                        got.u
                    );
                }
            }
        }
    }

    /// A QP with no CBF row and a slack CLF row: only the bounds [-2, 2] constrain u.
    fn unconstrained(u_ref: f64) -> QpInput {
        QpInput {
            u_ref,
            lambda: 10.0,
            cbf: [None; CBF_ROWS],
            clf: ClfRow {
                coef_u: 0.0,
                rhs: 0.0,
            },
            u_min: -2.0,
            u_max: 2.0,
        }
    }

    #[test]
    fn unconstrained_solution_is_u_ref() {
        let mut solver = QpSolver::new();
        let input = unconstrained(0.7);
        let s = solver.solve(&input);
        assert_eq!(s.status, QpStatus::Solved);
        assert!((s.u - 0.7).abs() < 1e-6);
    }

    #[test]
    fn an_infeasible_qp_names_the_constraints_that_make_it_so() {
        let mut solver = QpSolver::new();
        let base = unconstrained(0.0);
        // a u <= r: the rear row asks u <= -3, beyond braking: infeasible on its own.
        let mut rear = base;
        rear.cbf[ROW_REAR] = Some(UBound { a: 1.0, r: -3.0 });
        assert_eq!(solver.solve(&rear).status, QpStatus::Infeasible);
        assert_eq!(rear.blocking().as_deref(), Some("rear"));
        // Merge asks u <= -1, v_min asks u >= -0.5: each fine alone, not together.
        let mut pair = base;
        pair.cbf[ROW_MERGE] = Some(UBound { a: 1.0, r: -1.0 });
        pair.cbf[ROW_VMIN] = Some(UBound { a: -1.0, r: 0.5 });
        assert_eq!(solver.solve(&pair).status, QpStatus::Infeasible);
        assert_eq!(pair.blocking().as_deref(), Some("merge+speed"));
        // No authority (a = 0) and a negative margin: infeasible whatever u.
        let mut stuck = base;
        stuck.cbf[ROW_MERGE_ALT] = Some(UBound { a: 0.0, r: -0.1 });
        assert_eq!(stuck.blocking().as_deref(), Some("merge"));
        // Feasible rows: nothing blocks.
        let mut fine = base;
        fine.cbf[ROW_REAR] = Some(UBound { a: 1.0, r: 1.0 });
        assert_eq!(solver.solve(&fine).status, QpStatus::Solved);
        assert_eq!(fine.blocking(), None);
    }

    #[test]
    fn verification_counts_each_kind_of_disagreement() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // Its optimum is u = 0.5 (the CLF row never binds).
        let mut input = random_input(&mut rng);
        input.u_ref = 0.5;
        input.clf.coef_u = 0.0;
        input.clf.rhs = 1.0;
        input.cbf = [None; CBF_ROWS];
        (input.u_min, input.u_max) = (-2.0, 2.0);
        let sol = |status, u| QpSolution {
            status,
            u,
            e: None,
            iterations: 0,
            solve_us: 0.0,
        };
        let mut v = QpVerify::default();
        v.compare(
            &input,
            &sol(QpStatus::Solved, 0.5),
            &sol(QpStatus::Solved, 0.5004),
        );
        assert!(v.agreed() && v.u_mismatch == 0 && (v.max_du - 4e-4).abs() < 1e-12);
        v.compare(
            &input,
            &sol(QpStatus::Solved, 0.5),
            &sol(QpStatus::Solved, 0.6),
        );
        assert_eq!((v.u_mismatch, v.exact_worse), (1, 0));
        v.compare(
            &input,
            &sol(QpStatus::Solved, 0.6),
            &sol(QpStatus::Solved, 0.5),
        );
        assert_eq!((v.u_mismatch, v.exact_worse), (2, 1));
        v.compare(
            &input,
            &sol(QpStatus::Solved, 0.5),
            &sol(QpStatus::Failed, -2.0),
        );
        assert_eq!(v.clarabel_failed, 1);
        v.compare(
            &input,
            &sol(QpStatus::Infeasible, -2.0),
            &sol(QpStatus::Solved, 0.1),
        );
        assert_eq!(v.status_mismatch, 1);
        v.compare(
            &input,
            &sol(QpStatus::Infeasible, -2.0),
            &sol(QpStatus::Infeasible, -2.0),
        );
        assert_eq!((v.checked, v.status_mismatch), (6, 1));
        assert!(!v.agreed());
        // A whole solver: the exact answer is used, both are counted.
        let mut solver = Solver::new(crate::scenario::QpBackend::Exact, true);
        for _ in 0..500 {
            let input = random_input(&mut rng);
            let (got, want) = (solver.solve(&input), solve_exact(&input));
            assert_eq!((got.status, got.u, got.e), (want.status, want.u, want.e));
        }
        let counts = solver.verify().unwrap();
        assert_eq!(counts.checked, 500);
        assert!(counts.agreed(), "{counts:?}");
    }
}
