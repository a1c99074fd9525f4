//! The paper's controllers: OCBF (the unconstrained optimal reference, tracked by a CBF-based
//! QP), event-triggered or time-driven, as two implementations of
//! [`Controller`](mergebed_common::controller::Controller).
//!
//! - Event-triggered ([`Mode::Event`]): the QP is solved at entry, when its leader or merge
//!   neighbour changes, when the own measured state leaves its box (event 1), and when a new
//!   state of the leader (event 2) or of the merge neighbour (event 3) needs it. A new report
//!   from a neighbour means that neighbour re-centred its box (it reports exactly when it
//!   re-solves). Under the paper's rule (`event.cascade = "paper"`) every such update is an
//!   event. Cascade-free (`guarded`, the default): the QP guards each neighbour with its
//!   announced box extended below by a margin, and an update is an event only when the newly
//!   announced box reaches below what the current QP guards; otherwise the current u still
//!   keeps the constraint, and re-solving would only start a chain of re-solves and reports down
//!   the followers. u is held between events. Each solve publishes the measured state it used
//!   (V2I up) and the new command.
//! - Time-driven ([`Mode::Time`]): the QP is solved at entry and at every Delta instant of the
//!   shared grid, with the latest measurement and the latest neighbour reports; each solve
//!   publishes as above.
//! - Past the merging point nothing is controlled (the plant cruises the body), but the vehicle
//!   keeps reporting its state on the same rule, because it can still be a follower's leader or
//!   merge neighbour.

use crate::grid::DeltaGrid;
use mergebed_common::controller::{Controller, Decision, Situation, Solve};
use mergebed_common::dynamics::State;
use mergebed_common::event::{own_trigger, StateBox};
use mergebed_common::model::Model;
use mergebed_common::ocbf::{decide_event, decide_time_driven, in_safe_set};
use mergebed_common::qp::{QpStatus, QpVerify, Solver};
use mergebed_common::reference::Reference;
use mergebed_common::report::EventCounts;
use mergebed_common::scenario::Cascade;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::Measurement;
use mergebed_protocol::{Clock, Mode, Neighbour};

/// What may trigger the next decision.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Triggers {
    entry: bool,
    relation: bool,
    leader: News,
    merge: News,
}

/// What a neighbour's updates since the last decision said. Whether they call for a re-solve
/// also depends on the vehicle's own state (past the merging point, held by its last decision),
/// and that is judged at the decision, on the measurement it decides on: so the order in which
/// an update and the own measurement came in (in lockstep the measurement comes inside the
/// `Go`, after the instant's updates; in realtime both may be in one batch) changes nothing.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct News {
    /// An update came.
    heard: bool,
    /// One of them left the box the current QP guards (or no QP guards the neighbour yet, or
    /// updates about it were lost).
    unguarded: bool,
}

/// OCBF, event-triggered or time-driven.
pub struct Ocbf {
    mode: Mode,
    model: Model,
    solver: Solver,
    /// The unconstrained optimal reference, from the first measurement on.
    reference: Option<Reference>,
    /// The boxes the current QP guards for the leader and the merge neighbour (`None`: that
    /// neighbour was not guarded at the last solve).
    leader_guard: Option<StateBox>,
    merge_guard: Option<StateBox>,
    /// The last QP was infeasible (its fallback is in force).
    last_infeasible: bool,
    /// Time-driven: when to solve.
    grid: DeltaGrid,
    triggers: Triggers,
}

impl Ocbf {
    pub fn new(mode: Mode, clock: Clock, model: &Model) -> Ocbf {
        Ocbf {
            mode,
            solver: Solver::new(model.qp_solver, model.verify_qp),
            model: model.clone(),
            reference: None,
            leader_guard: None,
            merge_guard: None,
            last_infeasible: false,
            grid: DeltaGrid::new(clock),
            triggers: Triggers::default(),
        }
    }

    /// Whether a neighbour's news since the last decision calls for a re-solve now. Past the
    /// merging point nothing is controlled: a neighbour's news changes nothing under
    /// cascade-free triggering (the paper's rule still re-reports). A vehicle held by its last
    /// decision (an infeasible QP's braking fallback, or standing still) has no own events to
    /// look forward to: it must hear about every move of its neighbours, or it would wait for
    /// ever behind one that has long gone (cascade-free triggering keeps safety, and this keeps
    /// progress).
    fn re_solve_for(&self, news: News, s: &Situation) -> bool {
        news.heard
            && match self.model.cascade {
                Cascade::Paper => true,
                Cascade::Guarded => !s.departed && (self.held(s) || news.unguarded),
            }
    }

    /// Its last decision holds it: the QP was infeasible (the fallback brakes), or it stands
    /// still (its box will not move by itself).
    fn held(&self, s: &Situation) -> bool {
        self.last_infeasible || s.own.v <= self.model.noise.v
    }

    fn decide_event(&mut self, s: &Situation) -> Decision {
        let me = s.me();
        let own_event = own_trigger(
            Mode::Event,
            &self.model.timebase,
            s.tick,
            s.last_report.map(|(_, r)| r),
            Some(me),
            self.model.s,
        );
        let t = std::mem::take(&mut self.triggers);
        let leader = self.re_solve_for(t.leader, s);
        let merge = self.re_solve_for(t.merge, s);
        if !(own_event || t.entry || t.relation || leader || merge) {
            return Decision::default();
        }
        let mut d = if s.departed {
            Decision::default()
        } else {
            self.solve(s)
        };
        d.events = EventCounts {
            own: own_event as u64,
            leader: leader as u64,
            merge: merge as u64,
            entry: t.entry as u64,
            relation: t.relation as u64,
        };
        d.report = true;
        d
    }

    fn decide_time(&mut self, s: &Situation) -> Decision {
        let due = self.grid.due(s.tick, &self.model);
        let t = std::mem::take(&mut self.triggers);
        if !(due || t.entry) {
            // Keep relation changes for the next Delta instant; neighbour states are simply the
            // latest ones then.
            self.triggers.relation |= t.relation;
            return Decision::default();
        }
        let events = EventCounts {
            entry: t.entry as u64,
            ..EventCounts::default()
        };
        if s.departed && s.reported_this_measurement() {
            // Past the merging point, a body no longer measured has nothing new to report.
            return Decision {
                events,
                ..Decision::default()
            };
        }
        let mut d = if s.departed {
            Decision::default()
        } else {
            self.solve(s)
        };
        d.events = events;
        d.report = true;
        d
    }

    /// One QP (or, blind to a neighbour, braking), guarding the neighbours as they are now.
    fn solve(&mut self, s: &Situation) -> Decision {
        if s.neighbour_unheard() {
            // It knows it has this neighbour but not where it is (the update carrying its state
            // is late or lost): no QP can guard it, so brake until it is heard of, as an
            // infeasible QP's fallback would. The update, when it comes, is an event.
            self.leader_guard = None;
            self.merge_guard = None;
            return Decision {
                command: Some(self.model.u_min),
                unheard_neighbour: true,
                ..Decision::default()
            };
        }
        let reference = self.reference.expect("a measured vehicle has a reference");
        let model = &self.model;
        let me = s.me();
        // What this QP guards for each neighbour, until the next solve.
        self.leader_guard = s.leader.map(|(_, st)| model.guarded_box(st));
        self.merge_guard = s.merge.map(|(_, st)| model.guarded_box(st));
        let target = reference.target(
            s.own.t,
            (model.u_min, model.u_max),
            (model.v_min, model.v_max),
        );
        let nb = s.neighbours();
        let decision = match self.mode {
            Mode::Event => decide_event(&mut self.solver, me, &nb, target, model),
            Mode::Time => decide_time_driven(&mut self.solver, me, &nb, target, model),
        };
        self.last_infeasible = decision.status != QpStatus::Solved;
        let infeasible_in_safe_set =
            decision.status == QpStatus::Infeasible && in_safe_set(me, &nb, model);
        Decision {
            command: Some(decision.u),
            solve: Some(Solve {
                status: decision.status,
                records: decision.records,
                infeasible_in_safe_set,
            }),
            ..Decision::default()
        }
    }
}

impl Controller for Ocbf {
    fn on_measurement(&mut self, m: &Measurement) {
        if self.reference.is_none() {
            // Entry: the reference is computed once, from the first measurement, and never again.
            let model = &self.model;
            let mut v0 = m.v.clamp(model.v_min, model.v_max);
            if model.beta == 0.0 {
                v0 = v0.max(1e-3);
            }
            self.reference = Some(Reference::new(m.t, v0, model.length, model.beta));
            self.triggers.entry = true;
        }
    }

    fn on_neighbour(&mut self, which: Neighbour, state: State, missed: bool) {
        let model = &self.model;
        let unguarded = |guard: &Option<StateBox>| {
            missed || guard.is_none_or(|g| model.needs_resolve(&g, state))
        };
        let (news, u) = match which {
            Neighbour::Leader => (&mut self.triggers.leader, unguarded(&self.leader_guard)),
            Neighbour::Merge => (&mut self.triggers.merge, unguarded(&self.merge_guard)),
        };
        news.heard = true;
        news.unguarded |= u;
    }

    fn on_relation_changed(&mut self) {
        self.triggers.relation = true;
    }

    fn on_neighbour_forgotten(&mut self, which: Neighbour) {
        match which {
            Neighbour::Leader => self.leader_guard = None,
            Neighbour::Merge => self.merge_guard = None,
        }
    }

    fn decide(&mut self, s: &Situation) -> Decision {
        match self.mode {
            Mode::Event => self.decide_event(s),
            Mode::Time => self.decide_time(s),
        }
    }

    /// Event-triggered: the measurement showed an own event (it left the box of the last
    /// report).
    fn missed(&self, tick: Tick, me: State, last_report: Option<State>) -> bool {
        self.mode == Mode::Event
            && own_trigger(
                Mode::Event,
                &self.model.timebase,
                tick,
                last_report,
                Some(me),
                self.model.s,
            )
    }

    fn qp_verify(&self) -> Option<QpVerify> {
        self.solver.verify()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mergebed_common::queue::Place;
    use mergebed_protocol::{Road, VehicleId};

    use mergebed_common::testing::lab5_model as model;

    fn measurement(tick: Tick, x: f64, v: f64) -> Measurement {
        Measurement {
            vehicle: 2,
            road: Road::Main,
            tick,
            t: tick as f64 / 60.0,
            x,
            v,
            departed: false,
            stamp_us: 0,
        }
    }

    /// Vehicle 2 behind leader 1 at `leader`, last reported at `last_report`.
    fn situation(
        tick: Tick,
        own: Measurement,
        leader: State,
        last_report: Option<(Tick, State)>,
    ) -> Situation {
        Situation {
            tick,
            own,
            place: Some(Place {
                index: 1,
                leader: Some(1 as VehicleId),
                merge: None,
            }),
            leader: Some((1, leader)),
            merge: None,
            last_report,
            departed: false,
            sensed: None,
        }
    }

    fn entered(c: &mut Ocbf, leader: State) -> (Measurement, Decision) {
        let m = measurement(0, 0.0, 0.5);
        c.on_measurement(&m);
        c.on_neighbour(Neighbour::Leader, leader, false);
        let d = c.decide(&situation(0, m, leader, None));
        (m, d)
    }

    #[test]
    fn event_triggered_solves_at_entry_and_then_only_on_an_event() {
        let m = model();
        let mut c = Ocbf::new(Mode::Event, Clock::Lockstep, &m);
        let leader = State::new(2.0, 0.5);
        let (m0, d) = entered(&mut c, leader);
        assert!(d.command.is_some() && d.report);
        assert_eq!((d.events.entry, d.events.leader), (1, 1));
        assert_eq!(d.solve.as_ref().unwrap().status, QpStatus::Solved);
        let reported = Some((0, State::new(m0.x, m0.v)));
        // Inside its box, no news: nothing to decide.
        let inside = measurement(2, 0.5 * m.s.x, 0.5);
        c.on_measurement(&inside);
        assert_eq!(
            c.decide(&situation(2, inside, leader, reported)),
            Decision::default()
        );
        // Out of its box: event 1.
        let out = measurement(4, 1.5 * m.s.x, 0.5);
        c.on_measurement(&out);
        let d = c.decide(&situation(4, out, leader, reported));
        assert_eq!((d.events.own, d.report), (1, true));
        assert!(d.command.is_some());
    }

    #[test]
    fn cascade_free_a_leader_inside_the_guarded_box_is_no_event_one_below_it_is() {
        let m = model();
        assert_eq!(m.cascade, Cascade::Guarded);
        let mut c = Ocbf::new(Mode::Event, Clock::Lockstep, &m);
        let leader = State::new(2.0, 0.5);
        let (m0, _) = entered(&mut c, leader);
        let reported = Some((0, State::new(m0.x, m0.v)));
        let own = measurement(2, 0.0, 0.5);
        c.on_measurement(&own);
        // The leader re-reports where it was: the current QP still guards it.
        c.on_neighbour(Neighbour::Leader, leader, false);
        assert_eq!(
            c.decide(&situation(2, own, leader, reported)),
            Decision::default()
        );
        // Far behind where it was guarded: event 2.
        let back = State::new(1.0, 0.1);
        c.on_neighbour(Neighbour::Leader, back, false);
        let d = c.decide(&situation(2, own, back, reported));
        assert_eq!((d.events.leader, d.report), (1, true));
        // Lost updates about it: an event whatever the state says.
        c.on_neighbour(Neighbour::Leader, back, true);
        let d = c.decide(&situation(
            2,
            own,
            back,
            Some((2, State::new(own.x, own.v))),
        ));
        assert_eq!(d.events.leader, 1);
    }

    #[test]
    fn time_driven_solves_on_the_delta_grid_and_braking_blind_to_an_unheard_neighbour() {
        let m = model();
        let mut c = Ocbf::new(Mode::Time, Clock::Lockstep, &m);
        let leader = State::new(2.0, 0.5);
        let (m0, d) = entered(&mut c, leader);
        assert_eq!((d.events.entry, d.report), (1, true));
        let reported = Some((0, State::new(m0.x, m0.v)));
        let own = measurement(2, 0.01, 0.5);
        c.on_measurement(&own);
        // Sensing every 2 ticks, QPs every 3: nothing at 2, a QP at 3.
        assert_eq!(
            c.decide(&situation(2, own, leader, reported)),
            Decision::default()
        );
        let d = c.decide(&situation(3, own, leader, reported));
        assert!(d.solve.is_some() && d.report);
        // Its place names a leader it has no report of: it brakes, no QP.
        let mut blind = situation(6, own, leader, reported);
        blind.leader = None;
        let d = c.decide(&blind);
        assert_eq!((d.command, d.unheard_neighbour), (Some(m.u_min), true));
        assert!(d.solve.is_none());
    }
}
