//! Realtime only: the driver's wall clock advances the plant one tick at a time, commands apply
//! on arrival, and each sensing tick's measurements go straight to their vehicles. Apart so
//! that nothing a lockstep run does passes through here.

use crate::Plant;
use mergebed_common::role::Now;
use mergebed_protocol::wire::Message;

impl Plant {
    /// Realtime, on a sensing tick: each measurement for its vehicle, then the same measurements
    /// in one `Instant` (the localization frame) for the coordinator. The vehicles' messages go
    /// first: they are the ones a decision waits for.
    pub(crate) fn localize(&mut self, now: Now, out: &mut Vec<Message>) {
        let measured = self.measurements(now, out);
        if !measured.is_empty() {
            out.push(self.instant(measured, false));
        }
    }

    /// Realtime: advance one tick on the driver's clock; returns, on a sensing tick, the
    /// measurements and the localization frame ([`Plant::localize`]), and a final `Instant`
    /// saying `finished` once every body is retired and none is to come (the coordinator ends
    /// the run when every plant has said so).
    pub(crate) fn step(&mut self, now: Now) -> Vec<Message> {
        let mut out = Vec::new();
        if self.finished || self.lockstep {
            return out;
        }
        self.apply_released(now);
        self.integrate();
        self.localize(now, &mut out);
        if self.all_done() {
            self.finished = true;
            out.push(self.instant(Vec::new(), true));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use crate::testing::*;

    #[test]
    fn realtime_measures_on_sensing_ticks_with_the_wall_clock_stamp() {
        let s = scenario(&[]);
        let mut p = realtime_plant(&s);
        // Each measurement for its vehicle, then all of them in the frame for the coordinator.
        assert_eq!(said(&p.start(Some(7))), ["M1@0", "Instant0:[1]"]);
        assert!(p.on_tick(Some(20)).is_empty(), "tick 1 is no sensing tick");
        let out = p.on_tick(Some(40));
        let Message::Measurement(m) = &out[0] else {
            panic!("{out:?}")
        };
        assert_eq!((m.tick, m.stamp_us), (2, 40));
        // A command answering it 1.5 ms later is applied and timed.
        let answer = Message::Command(Command {
            vehicle: 1,
            tick: 2,
            u: 0.1,
            stamp_us: 40,
        });
        p.handle(&answer, Some(1540)).unwrap();
        assert_eq!(p.figures().latency_ms, vec![1.5]);
    }
}
