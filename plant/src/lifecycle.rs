//! A body's life, in either clock: it enters at its scheduled arrival (or, when safe, once its
//! entry is viable), follows a watchdog once its vehicle process is lost, and retires past its
//! exit; the run ends when no body is left to wait for, or nothing moves any more.

use crate::{Body, Plant};
use mergebed_common::arrivals::Arrival;
use mergebed_common::dynamics::State;
use mergebed_common::insertion;
use mergebed_common::metrics::Accumulator;
use mergebed_common::noise::NoiseSource;
use mergebed_common::scenario::Insertion;
use mergebed_protocol::{Road, VehicleId};
use std::collections::BTreeSet;

/// Simulated seconds without any motion after which a plant declares its run stalled.
pub const STALL_S: f64 = 60.0;

impl Plant {
    /// Spawns the arrivals that are due. As scheduled: every one whose instant has come. When
    /// safe: in arrival order, each once its entry is viable against the bodies it would follow
    /// (`insertion::viable`); one that is not holds back the later arrivals on its road.
    pub(crate) fn spawn_due(&mut self) {
        let when_safe = self.model.insertion == Insertion::WhenSafe;
        let mut blocked: BTreeSet<Road> = BTreeSet::new();
        let mut waiting = Vec::new();
        for a in std::mem::take(&mut self.pending) {
            if a.tick > self.tick || blocked.contains(&a.road) {
                waiting.push(a);
                continue;
            }
            // A held-back entry waits for a sensing tick, as scheduled ones do: a body that
            // appeared between two samples would move under no command until its first one
            // (and could leave the viable set it entered in).
            if when_safe && (!self.model.timebase.is_sensing(self.tick) || !self.entry_viable(&a)) {
                blocked.insert(a.road);
                waiting.push(a);
                continue;
            }
            self.spawn(a);
        }
        self.pending = waiting;
    }

    fn entry_viable(&self, a: &Arrival) -> bool {
        let mut queue = self.queue.clone();
        queue.arrive(a.vehicle, a.road);
        let place = queue.place(a.vehicle).expect("just arrived");
        let state = |v: Option<VehicleId>| v.and_then(|v| self.bodies.get(&v)).map(|b| b.state);
        insertion::viable(
            State::new(0.0, a.v0),
            state(place.leader),
            state(place.merge),
            &self.model,
        )
    }

    fn spawn(&mut self, a: Arrival) {
        let t = self.model.timebase.time(self.tick);
        let orphaned = self.lost.contains(&a.vehicle);
        let commanded = if orphaned {
            self.watchdog_command().unwrap_or(0.0)
        } else {
            0.0
        };
        self.queue.arrive(a.vehicle, a.road);
        // A robot enters where and as fast as it is (its run-up aimed at (0, v0)).
        let state = match self.robots.get(&a.vehicle).and_then(|r| r.fix) {
            Some(f) => State::new(f.x, f.v),
            None => State::new(0.0, a.v0),
        };
        self.bodies.insert(
            a.vehicle,
            Body {
                road: a.road,
                state,
                u: 0.0,
                commanded,
                target: 0.0,
                command_tick: None,
                t0: t,
                v0: a.v0,
                t_cross: None,
                acc: Accumulator::default(),
                noise: NoiseSource::new(self.seed, a.vehicle, self.model.noise),
                sensor_noise: NoiseSource::sensor(self.seed, a.vehicle, self.model.noise),
                retired: false,
                measured_departed: false,
                orphaned,
            },
        );
    }

    pub(crate) fn all_done(&self) -> bool {
        let stopped = |v: &VehicleId| self.robots.get(v).is_some_and(|r| r.stopped);
        let settled = self.pending.is_empty()
            && self.bodies.iter().all(|(v, b)| {
                b.retired || (b.orphaned && b.parked(self.model.noise.v)) || stopped(v)
            });
        settled || self.stalled()
    }

    /// Nothing has moved for `STALL_S` of simulated time and no arrival is still to come: the
    /// run cannot progress (every body left stands still, e.g. held behind a body that stopped
    /// for good), so the plant ends it rather than run for ever; the report says so.
    pub(crate) fn stalled(&self) -> bool {
        let quiet = self.tick.saturating_sub(self.last_motion) as f64 * self.model.timebase.dt;
        quiet >= STALL_S && self.pending.iter().all(|a| a.tick <= self.tick)
    }

    /// What the watchdog of a lost vehicle's body commands (`None`: its last command stays).
    fn watchdog_command(&self) -> Option<f64> {
        self.model.lost_fallback.command(self.model.u_min)
    }

    /// The process of an owned vehicle went away (liveliness).
    pub(crate) fn vehicle_lost(&mut self, vehicle: VehicleId) {
        if !self.owns(vehicle) {
            return;
        }
        self.lost.insert(vehicle);
        let watchdog = self.watchdog_command();
        if let Some(b) = self.bodies.get_mut(&vehicle) {
            if b.t_cross.is_none() {
                b.orphaned = true;
                if let Some(u) = watchdog {
                    b.commanded = u;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;
    use mergebed_protocol::wire::Measurement;

    /// Runs a lockstep plant to its end with no command, collecting every measurement; the
    /// vehicles in `lose` are lost at tick 0. Bounded: fails after 100,000 instants.
    fn run_to_the_end(p: &mut Plant, lose: &[VehicleId]) -> Vec<Measurement> {
        let mut seen = Vec::new();
        let mut collect = |out: &[Message]| {
            for m in out {
                if let Message::Sync(Sync::Instant { measured, .. }) = m {
                    seen.extend(measured.iter().copied());
                }
            }
        };
        collect(&p.start(None));
        for v in lose {
            collect(&p.peer_lost(*v));
        }
        for _ in 0..100_000 {
            if p.is_done() {
                return seen;
            }
            let t = p.tick();
            let out = p.handle(&done(t, &[]), None).unwrap();
            collect(&out);
        }
        panic!("the plant never finished");
    }

    #[test]
    fn every_body_is_measured_departed_before_it_retires() {
        // A sensing period's travel (about 2 cm) is far longer than this exit: once, a body went
        // from before the merging point to retired between two samples, never measured as
        // departed, so the coordinator never took it out of the queue.
        let s = scenario(&["road.length=0.2", "road.exit_length=0.0"]);
        let mut p = lockstep_plant(&s, Mode::Event);
        let seen = run_to_the_end(&mut p, &[]);
        for v in [1, 2] {
            assert!(
                seen.iter().any(|m| m.vehicle == v && m.departed),
                "vehicle {v} retired unseen"
            );
        }
        assert!(p.figures().bodies.iter().all(|b| b.t_cross.is_some()));
    }

    #[test]
    fn a_lost_body_is_measured_until_it_leaves() {
        // Vehicle 2 (the later one) is lost at once: under hold-speed its body drives on. The
        // plant once finished when vehicle 1 retired, and the truth stopped with it, body 2
        // still on the road; now the run lasts until body 2 leaves too.
        let s = scenario(&["road.length=0.5", "road.exit_length=0.1"]);
        let mut p = lockstep_plant(&s, Mode::Event);
        run_to_the_end(&mut p, &[2]);
        assert!(p.bodies[&2].orphaned && p.bodies[&2].retired);
        let last = p
            .truth
            .iter()
            .rev()
            .find(|f| f.bodies.iter().any(|(b, _)| b.vehicle == 2));
        let (body, _) = last
            .unwrap()
            .bodies
            .iter()
            .find(|(b, _)| b.vehicle == 2)
            .unwrap();
        assert!(body.departed && body.state.x >= 0.5, "{body:?}");
        // A lost body braked to a stop is not waited for: the run still ends.
        let s = scenario(&["plant.lost_fallback=\"brake\""]);
        let mut p = lockstep_plant(&s, Mode::Event);
        run_to_the_end(&mut p, &[2]);
        assert!(p.bodies[&2].parked(0.0) && !p.bodies[&2].retired);
    }

    #[test]
    fn a_run_where_nothing_moves_any_more_ends_as_stalled() {
        // One robot, braked to a stop in the zone and held there.
        let s = scenario(&["arrivals.explicit=[{road=\"main\",t=0.0,v0=0.5}]"]);
        let mut p = realtime_plant(&s);
        p.start(None);
        p.handle(&command(1, 0, -2.0), None).unwrap();
        let dt = s.sensing.rate_hz.recip() / 2.0;
        let mut ticks = 0u64;
        while !p.is_done() && ticks < 10_000 {
            p.on_tick(None);
            ticks += 1;
        }
        let f = p.figures();
        assert!(p.is_done() && f.stalled, "after {ticks} ticks");
        // Stopped within 0.25 s, then a minute of stillness.
        let t = ticks as f64 * dt;
        assert!((STALL_S..STALL_S + 1.0).contains(&t), "{t}");
        assert!(f.bodies[0].t_cross.is_none());
    }

    #[test]
    fn a_lost_vehicles_body_follows_its_watchdog_and_refuses_late_commands() {
        for (fallback, expect) in [
            ("hold-speed", "same speed"),
            ("hold-command", "slower"),
            ("brake", "slowest"),
        ] {
            let s = scenario(&[&format!("plant.lost_fallback=\"{fallback}\"")]);
            let mut p = realtime_plant(&s);
            p.start(None);
            p.handle(&command(1, 0, -0.5), None).unwrap();
            p.on_tick(None);
            p.peer_lost(1);
            let v_lost = p.bodies[&1].state.v;
            for _ in 0..6 {
                p.on_tick(None);
            }
            let v = p.bodies[&1].state.v;
            let dt = s.sensing.rate_hz.recip() / 2.0;
            let braked = |u: f64| (v_lost + u * 6.0 * dt).max(0.0);
            match expect {
                "same speed" => assert_eq!(v, v_lost, "{fallback}"),
                "slower" => assert!((v - braked(-0.5)).abs() < 1e-12, "{fallback}: {v}"),
                _ => assert!(
                    (v - braked(s.limits.u_min)).abs() < 1e-12,
                    "{fallback}: {v}"
                ),
            }
            assert_eq!(
                p.handle(&command(1, 7, 1.0), None),
                Err(Rejection::VehicleLost(1)),
                "{fallback}"
            );
        }
    }

    #[test]
    fn a_held_back_entry_enters_on_a_sensing_tick_once_viable() {
        // Robot 2 is scheduled 0.1 s behind a slow robot 1, much faster: not viable then.
        let s = scenario(&[
            "arrivals.insertion=\"when-safe\"",
            "arrivals.explicit=[{road=\"main\",t=0.0,v0=0.2},{road=\"main\",t=0.1,v0=1.0}]",
        ]);
        let mut p = realtime_plant(&s);
        p.start(None);
        let scheduled = p.model.timebase.tick_at_or_after(0.1);
        let mut ticks = 0;
        while !p.bodies.contains_key(&2) && ticks < 2_000 {
            p.on_tick(None);
            ticks += 1;
        }
        assert!(p.bodies.contains_key(&2), "never entered");
        assert!(p.tick > scheduled, "entered at once, at tick {}", p.tick);
        assert!(p.model.timebase.is_sensing(p.tick), "tick {}", p.tick);
        let (me, leader) = (p.bodies[&2].state, p.bodies[&1].state);
        assert!(insertion::viable(me, Some(leader), None, &p.model));
    }
}
