//! Deciding, in either clock: the role hands the controller (local, or external over Zenoh)
//! what the vehicle knows, then sends and counts what it decided. Only when a decision is
//! taken differs: at a lockstep `Go` (`barrier`), or in realtime once the driver is idle.

use crate::{Decider, Vehicle};
use mergebed_common::controller::{Decision, Situation};
use mergebed_common::dynamics::State;
use mergebed_common::external::Entry;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{Command, ControlReply, Measurement, Message, StateReport};
use mergebed_protocol::Rejection;

impl Vehicle {
    /// Realtime: decides on everything taken since the last decision (nothing in lockstep).
    pub(crate) fn decide_pending(&mut self) -> Vec<Message> {
        let mut out = Vec::new();
        if self.awaiting_reply() {
            // What came meanwhile is decided on once the answer is in.
            return out;
        }
        if let Some(tick) = self.pending_tick.take() {
            self.decide(tick, &mut out);
        }
        out
    }

    pub(crate) fn note_pending(&mut self, tick: Tick) {
        if !self.lockstep {
            self.pending_tick = Some(self.pending_tick.map_or(tick, |t| t.max(tick)));
        }
    }

    /// A query to an external controller is out.
    pub(crate) fn awaiting_reply(&self) -> bool {
        matches!(&self.decider, Decider::Remote(r) if r.is_awaiting())
    }

    /// What came of the query out: apply its decision at the instant it was asked for (in
    /// lockstep, that instant is then decided).
    pub(crate) fn on_control_reply(
        &mut self,
        reply: &ControlReply,
        out: &mut Vec<Message>,
    ) -> Result<(), Rejection> {
        let Decider::Remote(remote) = &mut self.decider else {
            return Err(Rejection::Unexpected);
        };
        let (asked, decision) = remote.answer(self.id, reply, &self.model)?;
        if self.finished {
            return Ok(());
        }
        let before = (self.counters.reports, self.counters.commands);
        self.apply(asked.tick, &asked.situation, decision, out);
        if self.lockstep {
            self.decided(asked.tick, before, out);
        }
        Ok(())
    }

    /// Hands the controller what the vehicle knows at instant `tick`, and sends and counts what
    /// it decided. Nothing to decide on before the first own measurement, nor once finished.
    pub(crate) fn decide(&mut self, tick: Tick, out: &mut Vec<Message>) {
        let Some(own) = self.own else {
            return;
        };
        if self.finished {
            return;
        }
        let situation = Situation {
            tick,
            own,
            place: self.place,
            leader: self.leader,
            merge: self.merge,
            last_report: self.last_report,
            departed: self.departed,
            // The latest reading (lockstep: of the measurement decided on, which the barrier
            // waited for; realtime: it may trail the measurement by a sensing period, as a
            // real sensor loop's would).
            sensed: self.sensed,
        };
        let decision = match &mut self.decider {
            Decider::Local(c) => c.decide(&situation),
            Decider::Remote(remote) => {
                let entry = self.entry.map(|e| Entry {
                    t: e.t,
                    x: e.x,
                    v: e.v,
                });
                let q = remote.ask(self.id, &situation, entry, self.u);
                out.push(Message::ControlQuery(q));
                return;
            }
        };
        self.apply(tick, &situation, decision, out);
    }

    /// Counts a decision, and sends what it says: its command (through the shield, if on)
    /// and its report.
    fn apply(
        &mut self,
        tick: Tick,
        situation: &Situation,
        decision: Decision,
        out: &mut Vec<Message>,
    ) {
        let own = situation.own;
        self.count(tick, &own, &decision);
        if let Some(u) = decision.command {
            let u = match &self.shield {
                Some(shield) => {
                    let shielded = if situation.neighbour_unheard() {
                        shield.brake(u)
                    } else {
                        shield.filter(u, situation.me(), &situation.neighbours())
                    };
                    self.counters.shield.add(&shielded);
                    shielded.u
                }
                None => u,
            };
            self.command(tick, u, own.stamp_us, out);
        }
        if decision.report {
            self.report(tick, own, out);
        }
    }

    /// Holds `u` from now on and tells the plant, answering the measurement stamped `stamp_us`.
    fn command(&mut self, tick: Tick, u: f64, stamp_us: u64, out: &mut Vec<Message>) {
        self.u = u;
        self.counters.commands += 1;
        out.push(Message::Command(Command {
            vehicle: self.id,
            tick,
            u,
            stamp_us,
        }));
    }

    fn report(&mut self, tick: Tick, m: Measurement, out: &mut Vec<Message>) {
        self.last_report = Some((m.tick, State::new(m.x, m.v)));
        self.counters.reports += 1;
        out.push(Message::StateReport(StateReport {
            vehicle: self.id,
            tick,
            seq: self.counters.reports as u32,
            t: m.t,
            x: m.x,
            v: m.v,
        }));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;
    use mergebed_common::controller::Controller;
    use mergebed_protocol::Neighbour;

    /// A controller of the test's own: commands `u` and reports at every decision, and notes
    /// what the driver told it.
    struct Scripted {
        u: f64,
        seen: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
    }

    impl Controller for Scripted {
        fn on_measurement(&mut self, m: &Measurement) {
            self.seen.lock().unwrap().push(format!("M{}", m.tick));
        }
        fn on_neighbour(&mut self, which: Neighbour, state: State, missed: bool) {
            self.seen.lock().unwrap().push(format!(
                "N{which:?}@{}{}",
                state.x,
                if missed { "!" } else { "" }
            ));
        }
        fn on_relation_changed(&mut self) {
            self.seen.lock().unwrap().push("relation".into());
        }
        fn decide(&mut self, s: &Situation) -> Decision {
            self.seen.lock().unwrap().push(format!(
                "decide@{} on M{} leader {:?} reported {:?}",
                s.tick,
                s.own.tick,
                s.leader.map(|(id, _)| id),
                s.last_report.map(|(t, _)| t)
            ));
            Decision {
                command: Some(self.u),
                report: true,
                ..Decision::default()
            }
        }
    }

    #[test]
    fn the_role_drives_any_controller_and_sends_what_it_decides() {
        let seen = std::sync::Arc::default();
        let controller = Box::new(Scripted {
            u: 0.25,
            seen: std::sync::Arc::clone(&seen),
        });
        let mut v = Vehicle::with_controller(2, Mode::Event, Clock::Lockstep, model(), controller);
        let out = feed(
            &mut v,
            &[
                index(0, 2, Some(1)),
                leader_state(0, 2.0, 0.5),
                meas(2, 0, 0.0, 0.5),
                go(0, 0, 1, 1),
            ],
        );
        assert_eq!(kinds(&out), ["C", "R", "D1/1"]);
        let Message::Command(c) = &out[0] else {
            unreachable!()
        };
        assert_eq!((c.vehicle, c.tick, c.u), (2, 0, 0.25));
        // The next decision knows what it reported; no QP was solved, none is counted.
        feed(&mut v, &[meas(2, 2, 0.01, 0.5), go(2, 2, 0, 0)]);
        assert_eq!(
            *seen.lock().unwrap(),
            [
                "NLeader@2",
                "M0",
                "decide@0 on M0 leader Some(1) reported None",
                "M2",
                "decide@2 on M2 leader Some(1) reported Some(0)",
            ]
        );
        let f = v.figures();
        assert_eq!((f.counters.commands, f.counters.reports), (2, 2));
        assert_eq!((f.counters.qp_solved, f.trace.len()), (0, 0));
    }

    #[test]
    fn event_mode_solves_only_on_events() {
        let mut v = vehicle(Mode::Event, Clock::Lockstep);
        feed(
            &mut v,
            &[index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
        );
        let s = model().s;
        // Just inside the box around the last report (x = 0, v = 0.5): no event.
        let out = feed(&mut v, &[meas(2, 2, 0.9 * s.x, 0.5), go(2, 2, 0, 0)]);
        assert_eq!(kinds(&out), ["D0/0"]);
        // On its edge: event 1 (own state), one QP, re-centred box.
        let out = feed(&mut v, &[meas(2, 4, s.x, 0.5), go(4, 4, 0, 0)]);
        assert_eq!(kinds(&out), ["C", "R", "D1/1"]);
        assert_eq!(v.counters.events.own, 1);
        // A new state of its leader is event 2.
        let out = feed(
            &mut v,
            &[
                index(6, 2, Some(1)),
                leader_state(6, 2.0, 0.5),
                meas(2, 6, s.x, 0.5),
                go(6, 6, 1, 1),
            ],
        );
        assert_eq!(kinds(&out), ["C", "R", "D1/1"]);
        assert_eq!(v.counters.events.leader, 1);
        assert_eq!(v.counters.events.relation, 1, "the leader changed");
        assert_eq!(v.counters.qp_solved, 3);
    }

    #[test]
    fn time_driven_solves_at_every_delta_instant_and_only_there() {
        let mut v = vehicle(Mode::Time, Clock::Lockstep);
        feed(
            &mut v,
            &[index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
        );
        let qp_every = model().timebase.qp_every;
        assert_eq!(qp_every, 3);
        // Sensing every 2 ticks, QPs every 3: tick 2 is not a QP instant, tick 3 is.
        let out = feed(&mut v, &[meas(2, 2, 0.01, 0.5), go(2, 2, 0, 0)]);
        assert_eq!(kinds(&out), ["D0/0"]);
        let out = feed(&mut v, &[go(3, 2, 0, 0)]);
        assert_eq!(kinds(&out), ["C", "R", "D1/1"]);
    }

    #[test]
    fn realtime_takes_every_queued_input_then_decides_once() {
        let mut v = vehicle(Mode::Event, Clock::Realtime);
        for m in [
            index(0, 2, Some(1)),
            meas(2, 0, 0.0, 0.5),
            leader_state(0, 2.0, 0.5),
        ] {
            assert!(
                v.handle(&m, Some(5)).unwrap().is_empty(),
                "realtime waits for idle"
            );
        }
        assert_eq!(kinds(&v.on_idle()), ["C", "R"]);
        assert_eq!(v.counters.qp_solved, 1);
        // Nothing new: idle again decides nothing.
        assert!(v.on_idle().is_empty());
        // Two updates of a slowing leader in one batch: one QP.
        v.handle(&leader_state(2, 2.1, 0.4), None).unwrap();
        v.handle(&leader_state(4, 2.2, 0.3), None).unwrap();
        assert_eq!(kinds(&v.on_idle()), ["C", "R"]);
        assert_eq!(v.counters.qp_solved, 2);
    }

    #[test]
    fn a_command_carries_the_tick_of_the_own_measurement_it_answers() {
        let mut v = vehicle(Mode::Event, Clock::Realtime);
        v.handle(&index(0, 2, Some(1)), None).unwrap();
        v.handle(&meas(2, 10, 0.0, 0.5), None).unwrap();
        // The leader's report comes from a plant whose clock runs ahead (tick 40).
        v.handle(&leader_state(40, 2.0, 0.5), None).unwrap();
        let out = v.on_idle();
        let Message::Command(c) = &out[0] else {
            panic!("{out:?}")
        };
        assert_eq!(c.tick, 10);
    }

    #[test]
    fn past_the_merging_point_it_reports_but_never_commands() {
        let mut v = vehicle(Mode::Event, Clock::Realtime);
        v.handle(&index(0, 1, None), None).unwrap();
        v.handle(&meas(2, 0, 0.0, 0.5), None).unwrap();
        assert_eq!(kinds(&v.on_idle()), ["C", "R"]);
        let mut crossed = meas(2, 2, 3.5, 0.5);
        if let Message::Measurement(m) = &mut crossed {
            m.departed = true;
        }
        v.handle(&crossed, None).unwrap();
        // Left its box (x moved 3.5 m): it reports, so followers see it, but solves nothing.
        assert_eq!(kinds(&v.on_idle()), ["R"]);
        assert_eq!(v.counters.qp_solved, 1);
    }
}
