//! Lockstep only: the vehicle's side of the barrier. The coordinator's `Go` says how many inputs
//! of the instant to expect; the vehicle decides once all are in, whatever order they came in,
//! and acknowledges with `Decided`. Apart because realtime has no barrier: there the vehicle
//! decides on whatever it has taken when the driver goes idle.

use crate::Vehicle;
use mergebed_common::dynamics::State;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{Measurement, Message, Sync};
use mergebed_protocol::{Rejection, VehicleId};

/// A lockstep barrier: decide at `tick` once the own measurement of tick `measurement` and
/// these updates of that instant are in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Barrier {
    tick: Tick,
    measurement: Tick,
    neighbour_updates: u32,
    index_updates: u32,
}

/// The updates received for the instant `tick`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct Received {
    tick: Tick,
    pub(crate) neighbour_updates: u32,
    pub(crate) index_updates: u32,
}

impl Vehicle {
    /// The coordinator's `Go`: the measurement it carries, if any, is taken as it would be on
    /// its own; the decision waits for the inputs it names.
    pub(crate) fn on_go(
        &mut self,
        vehicle: VehicleId,
        tick: Tick,
        measurement: Tick,
        neighbour_updates: u32,
        index_updates: u32,
        own: Option<&Measurement>,
    ) -> Result<(), Rejection> {
        if vehicle != self.id {
            return Err(Rejection::NotMine(vehicle));
        }
        if self.barrier.is_some_and(|b| b.tick >= tick) {
            return Err(Rejection::Stale);
        }
        if let Some(m) = own {
            if m.vehicle != self.id {
                return Err(Rejection::NotMine(m.vehicle));
            }
            if m.tick != measurement || m.tick > tick {
                return Err(Rejection::WrongInstant);
            }
            // The measurement the Go carries (lockstep) is taken as if it had come on
            // its own, emulated network included; a copy of one that already reached
            // the vehicle on `measurement/<vid>` changes nothing.
            if self.arrived_own.is_none_or(|t| t < m.tick) {
                self.receive(&Message::Measurement(*m))?;
            }
        }
        self.barrier = Some(Barrier {
            tick,
            measurement,
            neighbour_updates,
            index_updates,
        });
        Ok(())
    }

    pub(crate) fn count_input(&mut self, tick: Tick, kind: fn(&mut Received)) {
        if tick < self.received.tick {
            // News of an earlier instant than the one being counted: no barrier waits for it.
            return;
        }
        if self.received.tick != tick {
            self.received = Received {
                tick,
                ..Received::default()
            };
        }
        kind(&mut self.received);
    }

    /// Lockstep: a measurement about to be replaced that the controller should have decided on
    /// (event-triggered: it showed an own event; see
    /// [`VehicleCounters::missed_events`](crate::VehicleCounters::missed_events)).
    pub(crate) fn check_decided_on_own(&mut self) {
        let Some(prev) = self.own else { return };
        if !self.lockstep || self.finished || self.leaving {
            return;
        }
        let undecided = self.decided_tick.is_none_or(|t| t < prev.tick);
        let anchor = self.last_report.map(|(_, s)| s);
        let me = State::new(prev.x, prev.v);
        let trigger = self
            .decider
            .local()
            .is_some_and(|c| c.missed(prev.tick, me, anchor));
        if undecided && trigger {
            self.counters.missed_events += 1;
        }
    }

    pub(crate) fn try_release(&mut self, out: &mut Vec<Message>) {
        let Some(b) = self.barrier else { return };
        let r = self.received;
        let measured = self.arrived_own.is_some_and(|t| t >= b.measurement)
            && (!self.model.controller.senses()
                || self.sensed.is_some_and(|s| s.tick >= b.measurement));
        let updates = if b.neighbour_updates > 0 || b.index_updates > 0 {
            r.tick == b.tick
                && r.neighbour_updates >= b.neighbour_updates
                && r.index_updates >= b.index_updates
        } else {
            true
        };
        let ready = measured && updates;
        if !ready {
            return;
        }
        self.barrier = None;
        self.decided_tick = Some(b.tick);
        self.take_released(b.tick);
        if self.leaving {
            self.finished = true;
            out.push(Message::Sync(Sync::Decided {
                vehicle: self.id,
                tick: b.tick,
                reports: 0,
                commands: 0,
            }));
            return;
        }
        let before = (self.counters.reports, self.counters.commands);
        self.decide(b.tick, out);
        if self.awaiting_reply() {
            // An external controller's answer completes the instant (`on_control_reply`).
            return;
        }
        self.decided(b.tick, before, out);
    }

    /// Lockstep: the instant `tick` is decided, with the reports and commands sent since
    /// `before`.
    pub(crate) fn decided(&mut self, tick: Tick, before: (u64, u64), out: &mut Vec<Message>) {
        out.push(Message::Sync(Sync::Decided {
            vehicle: self.id,
            tick,
            reports: (self.counters.reports - before.0) as u32,
            commands: (self.counters.commands - before.1) as u32,
        }));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;
    use mergebed_common::model::Model;
    use mergebed_protocol::wire::Sensed;

    #[test]
    fn an_idm_vehicle_decides_in_lockstep_only_with_its_sensor_reading_and_never_reports() {
        let s = mergebed_common::testing::lab5()
            .with_overrides(&["control.kind=\"idm\"".to_string()])
            .unwrap();
        let sensed = |tick, gap: f64| {
            Message::Sensed(Sensed {
                vehicle: 2,
                tick,
                ahead: Some(mergebed_protocol::wire::Echo { gap, v: 0.2 }),
                beside: None,
            })
        };
        for sensed_first in [false, true] {
            let mut v = Vehicle::new(2, Mode::Time, Clock::Lockstep, Model::from_scenario(&s));
            let mut inputs = vec![index(0, 1, Some(1)), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)];
            if sensed_first {
                inputs.insert(0, sensed(0, 0.3));
                let out = feed(&mut v, &inputs);
                assert_eq!(kinds(&out), ["C", "D0/1"]);
                let Message::Command(c) = &out[0] else {
                    unreachable!()
                };
                // 0.3 m behind a slower robot: the IDM brakes.
                assert!(c.u < 0.0, "{}", c.u);
            } else {
                assert!(
                    feed(&mut v, &inputs).is_empty(),
                    "no decision without the reading"
                );
                assert_eq!(kinds(&feed(&mut v, &[sensed(0, 0.3)])), ["C", "D0/1"]);
            }
            // Another vehicle's reading, or an old one, is refused.
            let other = Message::Sensed(Sensed {
                vehicle: 3,
                tick: 2,
                ahead: None,
                beside: None,
            });
            assert_eq!(v.handle(&other, None), Err(Rejection::NotMine(3)));
            assert_eq!(v.handle(&sensed(0, 1.0), None), Err(Rejection::Stale));
        }
    }

    #[test]
    fn lockstep_decides_when_the_barrier_is_complete_whatever_the_order() {
        let inputs = [index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)];
        for order in [[0, 1, 2], [2, 0, 1], [1, 2, 0], [2, 1, 0]] {
            let mut v = vehicle(Mode::Event, Clock::Lockstep);
            let mut out = Vec::new();
            for (n, &i) in order.iter().enumerate() {
                let got = v.handle(&inputs[i], None).unwrap();
                if n < 2 {
                    assert!(
                        got.is_empty(),
                        "{order:?}: decided before the barrier filled"
                    );
                }
                out.extend(got);
            }
            // Entry: one QP, its command, the report of the state it used, the acknowledgement.
            assert_eq!(kinds(&out), ["C", "R", "D1/1"], "{order:?}");
            let Message::Command(c) = &out[0] else {
                unreachable!()
            };
            assert_eq!((c.vehicle, c.tick), (2, 0));
        }
    }

    #[test]
    fn a_go_that_carries_the_measurement_decides_on_it_as_if_it_had_come_alone() {
        // The same instants, the measurement once on its own and once inside the Go.
        let alone = [
            vec![index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
            vec![meas(2, 2, 0.3, 0.5), go(2, 2, 0, 0)],
        ];
        let inside = [
            vec![index(0, 1, None), go_with(0, meas(2, 0, 0.0, 0.5), 0, 1)],
            vec![go_with(2, meas(2, 2, 0.3, 0.5), 0, 0)],
        ];
        let mut a = vehicle(Mode::Event, Clock::Lockstep);
        let mut b = vehicle(Mode::Event, Clock::Lockstep);
        for (x, y) in alone.iter().zip(&inside) {
            let (x, y) = (feed(&mut a, x), feed(&mut b, y));
            assert_eq!(x, y);
            assert!(kinds(&x).contains(&"C".to_string()), "{x:?}");
        }
        // A copy of a measurement already in changes nothing; one of another instant than the
        // Go names, or of another vehicle, is refused with the Go.
        let mut c = vehicle(Mode::Event, Clock::Lockstep);
        feed(&mut c, &[index(0, 1, None), meas(2, 0, 0.0, 0.5)]);
        let out = feed(&mut c, &[go_with(0, meas(2, 0, 0.0, 0.5), 0, 1)]);
        assert_eq!(kinds(&out), ["C", "R", "D1/1"]);
        let Message::Sync(Sync::Go { own, .. }) = go_with(2, meas(2, 2, 0.3, 0.5), 0, 0) else {
            unreachable!()
        };
        let wrong = |measurement, vehicle| {
            let mut m = own.unwrap();
            m.vehicle = vehicle;
            Message::Sync(Sync::Go {
                vehicle: 2,
                tick: 2,
                measurement,
                neighbour_updates: 0,
                index_updates: 0,
                own: Some(m),
            })
        };
        assert_eq!(c.handle(&wrong(1, 2), None), Err(Rejection::WrongInstant));
        assert_eq!(c.handle(&wrong(2, 3), None), Err(Rejection::NotMine(3)));
    }

    #[test]
    fn a_go_without_expected_inputs_releases_at_once() {
        let mut v = vehicle(Mode::Event, Clock::Lockstep);
        feed(
            &mut v,
            &[index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
        );
        // Instant 2: measured, still inside its box: no event, nothing but the acknowledgement.
        let out = feed(&mut v, &[meas(2, 2, 0.02, 0.5), go(2, 2, 0, 0)]);
        assert_eq!(kinds(&out), ["D0/0"]);
        // A Go at an instant that does not measure it decides on the measurement it names.
        let out = feed(&mut v, &[go(4, 2, 0, 0)]);
        assert_eq!(kinds(&out), ["D0/0"]);
    }

    #[test]
    fn a_go_waits_for_the_measurement_it_names_even_from_an_earlier_instant() {
        let mut v = vehicle(Mode::Time, Clock::Lockstep);
        feed(
            &mut v,
            &[index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
        );
        // Tick 2 measured it without a Go (nothing to decide then); the Go of the Delta instant
        // 3 names that measurement and arrives first: the vehicle waits for it.
        assert!(feed(&mut v, &[go(3, 2, 0, 0)]).is_empty());
        let out = feed(&mut v, &[meas(2, 2, 0.01, 0.5)]);
        assert_eq!(kinds(&out), ["C", "R", "D1/1"]);
        let Message::StateReport(r) = &out[1] else {
            unreachable!()
        };
        assert_eq!(
            (r.tick, r.x),
            (3, 0.01),
            "decided at 3 on the measurement of 2"
        );
    }

    #[test]
    fn an_own_event_replaced_without_a_go_is_counted_as_missed() {
        let s = model().s;
        let mut v = vehicle(Mode::Event, Clock::Lockstep);
        feed(
            &mut v,
            &[index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
        );
        // Inside the box, no Go: fine. Outside the box, no Go, then replaced: missed.
        feed(&mut v, &[meas(2, 2, 0.5 * s.x, 0.5)]);
        feed(&mut v, &[meas(2, 4, 0.5 * s.x, 0.5)]);
        assert_eq!(v.figures().counters.missed_events, 0);
        feed(&mut v, &[meas(2, 6, 2.0 * s.x, 0.5)]);
        feed(&mut v, &[meas(2, 8, 2.0 * s.x, 0.5), go(8, 8, 0, 0)]);
        assert_eq!(v.figures().counters.missed_events, 1);
        // Decided on: nothing missed.
        feed(&mut v, &[meas(2, 10, 2.0 * s.x, 0.5)]);
        assert_eq!(v.figures().counters.missed_events, 1);
    }

    #[test]
    fn lockstep_dropped_it_acknowledges_that_instant_then_is_done() {
        let mut v = vehicle(Mode::Event, Clock::Lockstep);
        feed(
            &mut v,
            &[index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
        );
        // Dropped at instant 30, whose measurement is still on its way: not done yet.
        assert!(feed(&mut v, &[index(30, -1, None)]).is_empty());
        assert!(!v.is_done());
        let out = feed(&mut v, &[go(30, 30, 0, 1), meas(2, 30, 4.0, 0.5)]);
        assert_eq!(kinds(&out), ["D0/0"], "it decides nothing");
        assert!(v.is_done());
    }
}
