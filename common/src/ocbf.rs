//! One OCBF control decision: the time-driven QP, or the event-triggered QP with the sign rule.
//!
//! Pure functions of the measured states; the OCBF controller (`mergebed_vehicle::ocbf`) calls
//! them and the vehicle role holds the result.

use crate::cbf::{
    braking_merge_row, braking_rear_row, clf_row, merge_row, rear_row, speed_max_row,
    speed_min_row, CbfRow,
};
use crate::dynamics::State;
use crate::event::{
    braking_merge_bound, braking_rear_bound, merge_bound, rear_bound, speed_max_bound,
    speed_min_bound, StateBox,
};
use crate::model::Model;
use crate::qp::{
    QpInput, QpSolution, QpStatus, Solver, ROW_MERGE, ROW_MERGE_ALT, ROW_REAR, ROW_VMAX, ROW_VMIN,
};
use crate::reference::Target;
use crate::scenario::CbfRows;
use serde::{Deserialize, Serialize};

/// The states a decision uses for i_p and i_c (their last reports), when they exist.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Neighbours {
    pub leader: Option<State>,
    pub merge: Option<State>,
}

/// Why a QP was solved, for the trace and the counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QpKind {
    /// The time-driven QP (decides the control).
    Time,
    /// The plain QP solved at an event only for the sign of u (auxiliary).
    Sign,
    /// The event QP with the sign rule's single merging row (decides, unless discarded).
    Event,
    /// The event QP with both merging rows, used when the sign rule's solution contradicts its
    /// assumed sign (decides).
    EventBothSigns,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct QpRecord {
    pub kind: QpKind,
    /// Whether this QP's solution is the control applied.
    pub decides: bool,
    pub input: QpInput,
    pub solution: QpSolution,
}

/// The outcome of one decision: the control to hold and every QP solved on the way.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub u: f64,
    pub status: QpStatus,
    pub records: Vec<QpRecord>,
}

fn input_with(rows: [Option<CbfRow>; 5], me: State, target: Target, m: &Model) -> QpInput {
    QpInput {
        u_ref: target.u_ref,
        lambda: m.lambda,
        cbf: rows.map(|r| r.map(|r| r.bound())),
        clf: clf_row(me, target.v_ref, m),
        u_min: m.u_min,
        u_max: m.u_max,
    }
}

/// The plain OCBF QP at the measured states.
///
/// With the braking-aware rows the speed-floor row b4 is left out: it lets the speed decay
/// only exponentially (u >= -k4 v), so near a stop it forbids the braking the rows rely on.
/// Those rows need v_min = 0 (the scenario checks), and a vehicle never reverses.
pub fn plain_input(me: State, nb: &Neighbours, target: Target, m: &Model) -> QpInput {
    let mut rows = [None; 5];
    match m.rows {
        CbfRows::Paper => {
            rows[ROW_REAR] = nb.leader.map(|p| rear_row(me, p, m));
            rows[ROW_MERGE] = nb.merge.map(|c| merge_row(me, c, m));
            rows[ROW_VMIN] = Some(speed_min_row(me, m));
        }
        CbfRows::BrakingAware => {
            rows[ROW_REAR] = nb.leader.map(|p| braking_rear_row(me, p, m));
            rows[ROW_MERGE] = nb.merge.map(|c| braking_merge_row(me, c, m));
        }
    }
    rows[ROW_VMAX] = Some(speed_max_row(me, m));
    input_with(rows, me, target, m)
}

/// How the event QP handles the sign-dependent L_g b2.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MergeRows {
    /// The paper's rule for the given sign of u (true: u >= 0).
    Sign(bool),
    /// Both rows: valid whatever the sign.
    Both,
}

/// The event-triggered QP over the guard boxes around the given states.
pub fn event_input(
    me: State,
    nb: &Neighbours,
    target: Target,
    m: &Model,
    merge_rows: MergeRows,
) -> QpInput {
    let own = StateBox::own(me, m.guard_box(), m);
    let mut rows = [None; 5];
    rows[ROW_VMAX] = Some(speed_max_bound(&own, m));
    if m.rows == CbfRows::BrakingAware {
        // One row per constraint, valid for every u >= u_min: no sign rule (see plain_input
        // for the missing b4).
        rows[ROW_REAR] = nb
            .leader
            .map(|p| braking_rear_bound(&own, &m.guarded_box(p), m));
        rows[ROW_MERGE] = nb
            .merge
            .map(|c| braking_merge_bound(&own, &m.guarded_box(c), m));
        return input_with(rows, me, target, m);
    }
    rows[ROW_REAR] = nb.leader.map(|p| rear_bound(&own, &m.guarded_box(p), m));
    if let Some(c) = nb.merge {
        let bound = merge_bound(&own, &m.guarded_box(c), m);
        match merge_rows {
            MergeRows::Sign(nonnegative) => rows[ROW_MERGE] = Some(bound.row_for_sign(nonnegative)),
            MergeRows::Both => {
                let [a, b] = bound.rows_for_any_sign();
                rows[ROW_MERGE] = Some(a);
                rows[ROW_MERGE_ALT] = Some(b);
            }
        }
    }
    rows[ROW_VMIN] = Some(speed_min_bound(&own, m));
    input_with(rows, me, target, m)
}

/// Is the vehicle in the safe set of the rows in use, as far as its states tell: b1, b2 >= 0
/// with the paper's rows, h1, h2 >= 0 with the braking-aware ones. Inside it the braking-aware
/// QP is feasible by construction (the event QP too, since its boxes then meet the set), so an
/// infeasible QP there is the paper's rows' doing.
pub fn in_safe_set(me: State, nb: &Neighbours, m: &Model) -> bool {
    use crate::cbf::{b_merge, b_rear, h_merge, h_rear};
    type Margin = fn(State, State, &Model) -> f64;
    let (rear, merge): (Margin, Margin) = match m.rows {
        CbfRows::Paper => (b_rear, b_merge),
        CbfRows::BrakingAware => (h_rear, h_merge),
    };
    // A measured position before the origin (noise at entry) counts as the origin, as the
    // event QP's box does.
    let me = State::new(me.x.max(0.0), me.v);
    nb.leader.is_none_or(|p| rear(me, p, m) >= 0.0)
        && nb.merge.is_none_or(|c| merge(me, c, m) >= 0.0)
}

fn record(kind: QpKind, decides: bool, input: QpInput, solution: QpSolution) -> QpRecord {
    QpRecord {
        kind,
        decides,
        input,
        solution,
    }
}

/// Time-driven: one plain QP.
pub fn decide_time_driven(
    solver: &mut Solver,
    me: State,
    nb: &Neighbours,
    target: Target,
    m: &Model,
) -> Decision {
    let input = plain_input(me, nb, target, m);
    let solution = solver.solve(&input);
    Decision {
        u: solution.u,
        status: solution.status,
        records: vec![record(QpKind::Time, true, input, solution)],
    }
}

/// Event-triggered: the sign of u from a plain QP (only needed when there is a merging row),
/// then the event QP with the paper's sign rule; if its solution contradicts the assumed sign,
/// the two-row form that is valid for either sign decides instead. The braking-aware rows hold
/// for either sign: one event QP decides.
pub fn decide_event(
    solver: &mut Solver,
    me: State,
    nb: &Neighbours,
    target: Target,
    m: &Model,
) -> Decision {
    let mut records = Vec::with_capacity(3);
    let sign_free = nb.merge.is_none() || m.rows == CbfRows::BrakingAware;
    let assumed_nonnegative = if !sign_free {
        let plain = plain_input(me, nb, target, m);
        let sol = solver.solve(&plain);
        records.push(record(QpKind::Sign, false, plain, sol));
        sol.u >= 0.0
    } else {
        // Nothing depends on the sign.
        true
    };
    let input = event_input(me, nb, target, m, MergeRows::Sign(assumed_nonnegative));
    let sol = solver.solve(&input);
    let consistent = sign_free || (sol.u >= 0.0) == assumed_nonnegative;
    // (The braking-aware rows have no other form to try.)
    let final_form = m.rows == CbfRows::BrakingAware;
    if final_form || sol.status == QpStatus::Solved && consistent || sol.status == QpStatus::Failed
    {
        records.push(record(QpKind::Event, true, input, sol));
        return Decision {
            u: sol.u,
            status: sol.status,
            records,
        };
    }
    records.push(record(QpKind::Event, false, input, sol));
    let both = event_input(me, nb, target, m, MergeRows::Both);
    let sol = solver.solve(&both);
    records.push(record(QpKind::EventBothSigns, true, both, sol));
    Decision {
        u: sol.u,
        status: sol.status,
        records,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cbf::{b_merge, b_rear, h_merge, h_rear};
    use crate::scenario::{Minima, Scenario};
    use proptest::prelude::*;

    fn model(minima: Minima) -> Model {
        let s = crate::testing::lab5();
        let mut m = Model::from_scenario(&s);
        m.minima = minima;
        m
    }

    fn paper_cascade(mut m: Model) -> Model {
        m.cascade = crate::scenario::Cascade::Paper;
        m.guard_margin = crate::scenario::XV { x: 0.0, v: 0.0 };
        m
    }

    fn in_box(c: State, f: (f64, f64), m: &Model, own: bool) -> State {
        let h = m.guard_box();
        // A neighbour anywhere in the region the follower guards for it.
        let b = if own {
            StateBox::own(c, h, m)
        } else {
            m.guarded_box(c)
        };
        State::new(
            b.x.lo + f.0 * (b.x.hi - b.x.lo),
            b.v.lo + f.1 * (b.v.hi - b.v.lo),
        )
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(1500))]
        /// The paper's theorem: for any states in the boxes around x_i(t_k), x_ip(t_k),
        /// x_ic(t_k) that lie in the safe set, the event QP's u satisfies the original CBF rows.
        /// The neighbours' boxes are those the follower guards (announced, or extended below
        /// by the guard margin under cascade-free triggering).
        #[test]
        fn event_qp_control_satisfies_original_rows_anywhere_in_the_boxes(
            xi in 0.0f64..3.0, vi in 0.0f64..1.0,
            dp in 0.7f64..2.5, vp in 0.0f64..1.0,
            dc in 0.5f64..2.5, vc in 0.0f64..1.0,
            u_ref in -2.0f64..2.0, v_ref in 0.0f64..1.0,
            fr in proptest::array::uniform6(0.0f64..=1.0),
            joint in proptest::bool::ANY,
            paper in proptest::bool::ANY,
        ) {
            let m = model(if joint { Minima::Joint } else { Minima::ComponentWise });
            let m = if paper { paper_cascade(m) } else { m };
            let me = State::new(xi, vi);
            let nb = Neighbours {
                leader: Some(State::new(xi + dp, vp)),
                merge: Some(State::new(xi + dc, vc)),
            };
            let mut solver = Solver::new(m.qp_solver, true);
            let d = decide_event(&mut solver, me, &nb, Target { u_ref, v_ref }, &m);
            // Exactly one QP decides.
            prop_assert_eq!(d.records.iter().filter(|r| r.decides).count(), 1);
            if d.status != QpStatus::Solved {
                return Ok(());
            }
            let y = in_box(me, (fr[0], fr[1]), &m, true);
            let p = in_box(nb.leader.unwrap(), (fr[2], fr[3]), &m, false);
            let c = in_box(nb.merge.unwrap(), (fr[4], fr[5]), &m, false);
            let tol = 1e-6;
            if b_rear(y, p, &m) >= 0.0 {
                prop_assert!(rear_row(y, p, &m).value(d.u) >= -tol);
            }
            if b_merge(y, c, &m) >= 0.0 {
                prop_assert!(merge_row(y, c, &m).value(d.u) >= -tol, "merge row");
            }
            prop_assert!(speed_max_row(y, &m).value(d.u) >= -tol);
            prop_assert!(speed_min_row(y, &m).value(d.u) >= -tol);
        }
    }

    fn braking_model(paper_scale: bool) -> Model {
        let toml = if paper_scale {
            crate::testing::TABLE1_PAPER
        } else {
            crate::testing::LAB5
        };
        let s = Scenario::from_toml(toml)
            .unwrap()
            .with_overrides(&["control.rows=braking-aware".to_string()])
            .unwrap();
        Model::from_scenario(&s)
    }

    /// Neighbours scaled to the model: positions as fractions of L ahead of `me`.
    fn scaled(m: &Model, f: [f64; 6]) -> (State, Neighbours) {
        let me = State::new(f[0] * m.length, f[1] * m.v_max);
        let nb = Neighbours {
            leader: Some(State::new(me.x + f[2] * m.length, f[3] * m.v_max)),
            merge: Some(State::new(me.x + f[4] * m.length, f[5] * m.v_max)),
        };
        (me, nb)
    }

    proptest! {
        // About half the random states are outside a safe set and are skipped.
        #![proptest_config(ProptestConfig {
            cases: 3000,
            max_global_rejects: 50_000,
            ..ProptestConfig::default()
        })]

        /// Feasible by construction, time-driven: wherever the state is in the safe set of the
        /// braking-aware rows (h1, h2 >= 0), the QP with its input bounds has a solution.
        #[test]
        fn braking_aware_time_driven_qp_is_feasible_in_the_safe_set(
            paper_scale in proptest::bool::ANY,
            f in proptest::array::uniform6(0.0f64..=1.0),
            u_ref in -6.0f64..4.0, fref in 0.0f64..=1.0,
        ) {
            let m = braking_model(paper_scale);
            let f = [f[0] * 1.1, f[1], f[2] * 0.5, f[3], f[4] * 0.5 - 0.05, f[5]];
            let (me, nb) = scaled(&m, f);
            let (p, c) = (nb.leader.unwrap(), nb.merge.unwrap());
            prop_assume!(h_rear(me, p, &m) >= 0.0 && h_merge(me, c, &m) >= 0.0);
            let target = Target { u_ref, v_ref: fref * m.v_max };
            let d = decide_time_driven(&mut Solver::new(m.qp_solver, true), me, &nb, target, &m);
            prop_assert_eq!(d.status, QpStatus::Solved);
            prop_assert!(d.u >= m.u_min - 1e-12 && d.u <= m.u_max + 1e-12);
            prop_assert!(braking_rear_row(me, p, &m).value(d.u) >= -1e-9);
            prop_assert!(braking_merge_row(me, c, &m).value(d.u) >= -1e-9);
        }

        /// Feasible by construction, event-triggered: wherever each guarded box meets the safe
        /// set, the event QP has a solution, and its u keeps every state of the boxes that is in
        /// the safe set (the braking-aware rows at that state hold).
        #[test]
        fn braking_aware_event_qp_is_feasible_and_guards_the_boxes(
            paper_scale in proptest::bool::ANY,
            f in proptest::array::uniform6(0.0f64..=1.0),
            // Box corners and edges as often as their insides: where the worst cases sit.
            fr in proptest::array::uniform6(prop_oneof![Just(0.0f64), Just(1.0f64), 0.0f64..=1.0]),
            u_ref in -6.0f64..4.0, fref in 0.0f64..=1.0,
        ) {
            let m = braking_model(paper_scale);
            let f = [f[0] * 1.1, f[1], f[2] * 0.5, f[3], f[4] * 0.5 - 0.05, f[5]];
            let (me, nb) = scaled(&m, f);
            let (p, c) = (nb.leader.unwrap(), nb.merge.unwrap());
            let own = StateBox::own(me, m.guard_box(), &m);
            let (pb, cb) = (m.guarded_box(p), m.guarded_box(c));
            let best_me = State::new(own.x.lo, own.v.lo);
            prop_assume!(h_rear(best_me, State::new(pb.x.hi, pb.v.hi), &m) >= 0.0);
            prop_assume!(h_merge(best_me, State::new(cb.x.hi, cb.v.hi), &m) >= 0.0);
            let target = Target { u_ref, v_ref: fref * m.v_max };
            let d = decide_event(&mut Solver::new(m.qp_solver, true), me, &nb, target, &m);
            prop_assert_eq!(d.records.len(), 1, "one event QP, no sign QP");
            prop_assert_eq!(d.status, QpStatus::Solved);
            let y = in_box(me, (fr[0], fr[1]), &m, true);
            let yp = in_box(p, (fr[2], fr[3]), &m, false);
            let yc = in_box(c, (fr[4], fr[5]), &m, false);
            if h_rear(y, yp, &m) >= 0.0 {
                prop_assert!(braking_rear_row(y, yp, &m).value(d.u) >= -1e-9, "rear");
            }
            if h_merge(y, yc, &m) >= 0.0 {
                prop_assert!(braking_merge_row(y, yc, &m).value(d.u) >= -1e-9, "merge");
            }
            prop_assert!(speed_max_row(y, &m).value(d.u) >= -1e-9);
        }
    }

    #[test]
    fn braking_aware_rows_need_no_speed_floor() {
        let bad = crate::testing::table1_paper().with_overrides(&[
            "control.rows=braking-aware".to_string(),
            "limits.v_min=1".to_string(),
        ]);
        let e = bad.unwrap_err().to_string();
        assert!(e.contains("control.rows") && e.contains("v_min"), "{e}");
    }

    #[test]
    fn no_merging_partner_needs_no_sign_solve() {
        let m = model(Minima::Joint);
        let mut solver = Solver::new(m.qp_solver, true);
        let nb = Neighbours {
            leader: Some(State::new(2.0, 0.5)),
            merge: None,
        };
        let d = decide_event(
            &mut solver,
            State::new(0.5, 0.5),
            &nb,
            Target {
                u_ref: 0.3,
                v_ref: 0.6,
            },
            &m,
        );
        assert_eq!(d.records.len(), 1);
        assert_eq!(d.records[0].kind, QpKind::Event);
        assert_eq!(d.status, QpStatus::Solved);
    }
}
