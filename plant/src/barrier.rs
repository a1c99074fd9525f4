//! Lockstep only: the plant's side of the barrier. At each instant (a sensing tick, or a Delta
//! tick in time-driven runs) it announces its `Instant`; it runs on to the next one only after
//! the coordinator's `Done` and once it holds every command `Done` announces. Apart because
//! realtime has no instants: there commands apply on arrival and ticks follow the wall clock.

use crate::Plant;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{Command, Message};
use mergebed_protocol::{Mode, Rejection, VehicleId};
use std::collections::BTreeMap;

impl Plant {
    fn is_instant(&self, tick: Tick) -> bool {
        let tb = &self.model.timebase;
        tb.is_sensing(tick) || (self.mode == Mode::Time && tb.is_qp(tick))
    }

    /// A command waits for its instant's `Done`; the barrier counts it whether the emulated
    /// network delivered it now or not.
    pub(crate) fn hold(&mut self, c: &Command, delivered: bool) {
        self.held
            .entry(c.vehicle)
            .or_default()
            .push((c.tick, c.u, delivered));
    }

    /// The coordinator's `Done` for the instant in progress. Only this plant's bodies' commands
    /// are waited for: the others go to other plants.
    pub(crate) fn on_done(
        &mut self,
        tick: Tick,
        commands: &[(VehicleId, u32)],
    ) -> Result<(), Rejection> {
        if !self.lockstep || tick != self.tick || self.done.is_some() {
            return Err(Rejection::WrongInstant);
        }
        let mine = commands
            .iter()
            .filter(|(v, _)| self.bodies.contains_key(v))
            .copied()
            .collect();
        self.done = Some((tick, mine));
        Ok(())
    }

    pub(crate) fn emit_instant(&mut self, out: &mut Vec<Message>) {
        let measured = self.measurements(None, out);
        self.finished = self.all_done();
        out.push(self.instant(measured, self.finished));
    }

    /// The vehicles of `expected` (vehicle -> commands announced) whose commands of instant
    /// `tick` are not all in, lost vehicles aside.
    fn commands_missing(&self, tick: Tick, expected: &BTreeMap<VehicleId, u32>) -> Vec<VehicleId> {
        expected
            .iter()
            .filter(|(v, n)| {
                !self.bodies.get(v).is_some_and(|b| b.orphaned)
                    && self
                        .held
                        .get(v)
                        .map_or(0, |cs| cs.iter().filter(|c| c.0 == tick).count())
                        < **n as usize
            })
            .map(|(v, _)| *v)
            .collect()
    }

    /// What the plant's side of the barrier waits for, in words ([`Role::waiting_for`]): the
    /// coordinator's `Done` for the instant it announced, or the commands that `Done` announced.
    ///
    /// [`Role::waiting_for`]: mergebed_common::role::Role::waiting_for
    pub(crate) fn barrier_waits_for(&self) -> Option<String> {
        if !self.lockstep || self.finished {
            return None;
        }
        let Some((tick, expected)) = &self.done else {
            return Some(format!("instant {}: the coordinator's Done", self.tick));
        };
        let missing = self.commands_missing(*tick, expected);
        Some(format!(
            "instant {tick}: the command(s) of vehicle(s) {missing:?} (the Done announced them)"
        ))
    }

    /// Lockstep: once `Done` and its commands are in, apply them and run to the next instant.
    /// A lost vehicle's announced commands are not waited for: they are refused if they still
    /// come (or dropped if they came first), so waiting for them would hold the run for ever.
    pub(crate) fn try_advance(&mut self, out: &mut Vec<Message>) {
        let Some((tick, expected)) = &self.done else {
            return;
        };
        if !self.commands_missing(*tick, expected).is_empty() {
            return;
        }
        let tick = *tick;
        self.done = None;
        // Commands the network delayed to this instant first: they are older.
        self.apply_released(None);
        for (v, commands) in std::mem::take(&mut self.held) {
            // The last command decided at this instant wins (one per vehicle in practice).
            if let Some((t, u, true)) = commands.into_iter().rev().find(|c| c.0 == tick) {
                let c = Command {
                    vehicle: v,
                    tick: t,
                    u,
                    stamp_us: 0,
                };
                self.apply_command(&c, None);
            }
        }
        if self.finished {
            return;
        }
        // Every plant stops at the same instants, so their announcements always agree.
        loop {
            self.integrate();
            if self.is_instant(self.tick) {
                break;
            }
        }
        self.emit_instant(out);
    }
}

#[cfg(test)]
mod tests {
    use crate::testing::*;

    #[test]
    fn lockstep_announces_an_instant_and_advances_only_on_done() {
        let s = scenario(&[]);
        let mut p = lockstep_plant(&s, Mode::Event);
        // Robot 1 arrives at t = 0: measured, announced. The measurement travels inside the
        // Instant only (the coordinator hands it on in the vehicle's Go).
        let out = p.start(None);
        assert_eq!(said(&out), ["Instant0:[1]"]);
        let Message::Sync(Sync::Instant { measured, .. }) = &out[0] else {
            unreachable!()
        };
        assert_eq!((measured[0].vehicle, measured[0].tick), (1, 0));
        // Done for tick 0 with no command to wait for: run to the next sensing tick (2).
        assert_eq!(
            said(&p.handle(&done(0, &[]), None).unwrap()),
            ["Instant2:[1]"]
        );
        assert_eq!(p.tick(), 2);
    }

    #[test]
    fn done_waits_for_the_commands_it_announces() {
        let s = scenario(&[]);
        let mut p = lockstep_plant(&s, Mode::Event);
        p.start(None);
        // Done says vehicle 1 sent one command at tick 0: nothing moves until it is in.
        assert!(p.handle(&done(0, &[(1, 1)]), None).unwrap().is_empty());
        assert_eq!(p.tick(), 0);
        let out = p.handle(&command(1, 0, 0.5), None).unwrap();
        assert_eq!(said(&out), ["Instant2:[1]"]);
        // The command was applied over the two ticks: exact ZOH integration.
        let dt = 1.0 / 60.0;
        let v = p.bodies[&1].state.v;
        assert!((v - (0.6 + 0.5 * 2.0 * dt)).abs() < 1e-12, "{v}");
    }

    #[test]
    fn the_plant_names_what_its_barrier_waits_for() {
        let s = scenario(&[]);
        let mut p = lockstep_plant(&s, Mode::Event);
        p.start(None);
        let waits = |p: &crate::Plant| p.waiting_for().unwrap_or_default();
        assert_eq!(waits(&p), "instant 0: the coordinator's Done");
        p.handle(&done(0, &[(1, 1)]), None).unwrap();
        assert_eq!(
            waits(&p),
            "instant 0: the command(s) of vehicle(s) [1] (the Done announced them)"
        );
        p.handle(&command(1, 0, 0.5), None).unwrap();
        assert_eq!(waits(&p), "instant 2: the coordinator's Done");
        // Realtime has no barrier.
        assert_eq!(realtime_plant(&s).waiting_for(), None);
    }

    #[test]
    fn time_driven_instants_include_the_delta_grid() {
        let s = scenario(&[]);
        let mut p = lockstep_plant(&s, Mode::Time);
        p.start(None);
        // Sensing every 2 ticks, Delta every 3: instants 2, 3, 4, 6, ...; tick 3 measures nothing.
        let ticks: Vec<String> = (0..4)
            .map(|_| {
                let t = p.tick();
                said(&p.handle(&done(t, &[]), None).unwrap()).join(" ")
            })
            .collect();
        assert_eq!(
            ticks,
            [
                "Instant2:[1]",
                "Instant3:[]",
                "Instant4:[1]",
                "Instant6:[1]"
            ]
        );
    }

    #[test]
    fn lockstep_refuses_a_done_of_another_instant_and_a_second_done() {
        let s = scenario(&[]);
        let mut p = lockstep_plant(&s, Mode::Event);
        p.start(None);
        assert_eq!(
            p.handle(&done(4, &[]), None).unwrap_err(),
            Rejection::WrongInstant
        );
        assert!(p.handle(&done(0, &[(1, 1)]), None).unwrap().is_empty());
        assert_eq!(
            p.handle(&done(0, &[]), None).unwrap_err(),
            Rejection::WrongInstant
        );
        // A command from the future (tick 8 > the plant's 0) is refused, not held.
        assert_eq!(
            p.handle(&command(1, 8, 0.1), None).unwrap_err(),
            Rejection::Stale
        );
    }

    #[test]
    fn the_last_instant_says_finished() {
        // Short road, one robot: it is retired L + exit_length past its origin.
        let s = scenario(&["road.length=0.2", "road.exit_length=0.0"]);
        let mut p = lockstep_plant(&s, Mode::Event);
        let mut out = p.start(None);
        for _ in 0..1000 {
            if p.is_done() {
                break;
            }
            let t = p.tick();
            out = p.handle(&done(t, &[]), None).unwrap();
        }
        assert!(p.is_done(), "the plant never finished");
        let last = said(&out);
        assert!(last.last().unwrap().ends_with('!'), "{last:?}");
        let f = p.figures();
        assert_eq!(f.bodies.len(), 2);
        assert!(f.bodies.iter().all(|b| b.t_cross.is_some()));
    }

    #[test]
    fn a_lost_vehicles_announced_command_is_not_waited_for() {
        let s = scenario(&[]);
        let mut p = lockstep_plant(&s, Mode::Event);
        p.start(None);
        // Done says vehicle 1 sent a command at tick 0; then its process is lost, and the
        // command, still on its way, is refused when it comes. The plant once waited for it for
        // ever; it moves on as soon as the vehicle is lost.
        assert!(p.handle(&done(0, &[(1, 1)]), None).unwrap().is_empty());
        assert_eq!(said(&p.peer_lost(1)), ["Instant2:[1]"]);
        assert_eq!(
            p.handle(&command(1, 0, 0.5), None),
            Err(Rejection::VehicleLost(1))
        );
        // Also when the command came first: held, then dropped with the vehicle.
        let mut p = lockstep_plant(&s, Mode::Event);
        p.start(None);
        p.handle(&command(1, 0, 0.5), None).unwrap();
        p.vehicle_lost(1);
        let v = p.bodies[&1].state.v;
        assert_eq!(
            said(&p.handle(&done(0, &[(1, 1)]), None).unwrap()),
            ["Instant2:[1]"]
        );
        assert_eq!(
            p.bodies[&1].state.v, v,
            "a lost vehicle's command was applied"
        );
    }
}
