//! What the plant measures, in either clock: each body with its measurement noise (a robot's
//! fix as is), `idm`'s sensor readings beside it, and the plant's `Instant` carrying them. Only
//! where the measurements travel differs between the clocks.

use crate::Plant;
use mergebed_common::dynamics::State;
use mergebed_common::role::Now;
use mergebed_common::sensor::{self, Seen};
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{Echo, Measurement, Message, Sensed, Sync};

impl Plant {
    /// Measures every body (on sensing ticks); `now` stamps them for latency figures.
    pub(crate) fn measurements(&mut self, now: Now, out: &mut Vec<Message>) -> Vec<Measurement> {
        let tick = self.tick;
        let t = self.model.timebase.time(tick);
        let mut measured = Vec::new();
        if !self.model.timebase.is_sensing(tick) {
            return measured;
        }
        for (id, body) in self.bodies.iter_mut().filter(|(_, b)| !b.retired) {
            // A robot's fix is a measurement already, with the motion capture's own noise.
            let m = if self.robots.contains_key(id) {
                body.state
            } else {
                body.noise.measure(body.state)
            };
            let m = Measurement {
                vehicle: *id,
                road: body.road,
                tick,
                t,
                x: m.x,
                v: m.v,
                departed: body.t_cross.is_some(),
                stamp_us: now.unwrap_or(0),
            };
            body.measured_departed |= m.departed;
            // Lockstep: the measurement travels in the instant's `Instant` only, and the
            // coordinator hands it on in the vehicle's next `Go` (PROTOCOL.md, Clocks).
            if !self.lockstep {
                out.push(Message::Measurement(m));
            }
            measured.push(m);
        }
        if self.model.controller.senses() {
            self.sense(tick, &measured, out);
        }
        measured
    }

    /// `idm`: each measured vehicle's sensor reading (`mergebed_common::sensor`), from the true
    /// states of every body of this plant (an `idm` run has one plant), each echo with the
    /// measurement noise; sent beside the measurement, in either clock.
    fn sense(&mut self, tick: Tick, measured: &[Measurement], out: &mut Vec<Message>) {
        let (length, range) = (self.model.length, self.model.idm.range);
        let seen: Vec<Seen> = self
            .bodies
            .iter()
            .filter(|(_, b)| !b.retired)
            .map(|(id, b)| Seen {
                vehicle: *id,
                road: b.road,
                state: b.state,
                departed: b.t_cross.is_some(),
            })
            .collect();
        // Past the merging point too: nothing is controlled there, but a vehicle's lockstep
        // barrier waits for the reading of every measurement, and a measurement may be lost on
        // the way (the emulated network) while its reading comes.
        for m in measured {
            let Some(me) = seen.iter().find(|s| s.vehicle == m.vehicle) else {
                continue;
            };
            let (ahead, beside) = sensor::echoes(me, &seen, length, range);
            let body = self.bodies.get_mut(&m.vehicle).expect("a measured body");
            let mut noisy = |e: Option<Echo>| {
                e.map(|e| {
                    let n = body.sensor_noise.measure(State::new(e.gap, e.v));
                    Echo {
                        gap: n.x,
                        v: n.v.max(0.0),
                    }
                })
            };
            let (ahead, beside) = (noisy(ahead), noisy(beside));
            out.push(Message::Sensed(Sensed {
                vehicle: m.vehicle,
                tick,
                ahead,
                beside,
            }));
        }
    }

    /// This plant's `Instant` at its current tick.
    pub(crate) fn instant(&self, measured: Vec<Measurement>, finished: bool) -> Message {
        Message::Sync(Sync::Instant {
            plant: self.id,
            tick: self.tick,
            measured,
            finished,
        })
    }
}
