//! One control decision: the time-driven QP, or the event-triggered QP with the sign rule.
//!
//! Pure functions of the measured states; the vehicle role calls them and holds the result.

use crate::cbf::{clf_row, merge_row, rear_row, speed_max_row, speed_min_row, CbfRow};
use crate::dynamics::State;
use crate::event::{merge_bound, rear_bound, speed_max_bound, speed_min_bound, StateBox};
use crate::model::Model;
use crate::qp::{
    QpInput, QpSolution, QpStatus, Solver, ROW_MERGE, ROW_MERGE_ALT, ROW_REAR, ROW_VMAX, ROW_VMIN,
};
use crate::reference::Target;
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
pub fn plain_input(me: State, nb: &Neighbours, target: Target, m: &Model) -> QpInput {
    let mut rows = [None; 5];
    rows[ROW_REAR] = nb.leader.map(|p| rear_row(me, p, m));
    rows[ROW_MERGE] = nb.merge.map(|c| merge_row(me, c, m));
    rows[ROW_VMAX] = Some(speed_max_row(me, m));
    rows[ROW_VMIN] = Some(speed_min_row(me, m));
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
    rows[ROW_VMAX] = Some(speed_max_bound(&own, m));
    rows[ROW_VMIN] = Some(speed_min_bound(&own, m));
    input_with(rows, me, target, m)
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
/// the two-row form that is valid for either sign decides instead.
pub fn decide_event(
    solver: &mut Solver,
    me: State,
    nb: &Neighbours,
    target: Target,
    m: &Model,
) -> Decision {
    let mut records = Vec::with_capacity(3);
    let assumed_nonnegative = if nb.merge.is_some() {
        let plain = plain_input(me, nb, target, m);
        let sol = solver.solve(&plain);
        records.push(record(QpKind::Sign, false, plain, sol));
        sol.u >= 0.0
    } else {
        // Without a merging row nothing depends on the sign.
        true
    };
    let input = event_input(me, nb, target, m, MergeRows::Sign(assumed_nonnegative));
    let sol = solver.solve(&input);
    let consistent = nb.merge.is_none() || (sol.u >= 0.0) == assumed_nonnegative;
    if sol.status == QpStatus::Solved && consistent || sol.status == QpStatus::Failed {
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
    use crate::cbf::{b_merge, b_rear};
    use crate::scenario::{Minima, Scenario};
    use proptest::prelude::*;

    fn model(minima: Minima) -> Model {
        let s = Scenario::from_toml(include_str!("../../scenarios/lab-5-robots.toml")).unwrap();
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
