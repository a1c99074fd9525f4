//! The bodies' motion: each tick integrates every body exactly once under its held command
//! (a robot is where its latest fix says), counting effort and fuel up to the merging point.
//! The same in both clocks: only what triggers a tick differs.

use crate::Plant;
use mergebed_common::dynamics::{self, State};

impl Plant {
    /// Integrates one tick (exactly, under each body's held command).
    pub(crate) fn integrate(&mut self) {
        let h = self.model.timebase.dt;
        let t_start = self.model.timebase.time(self.tick);
        let (length, v_max) = (self.model.length, self.model.v_max);
        let retire_at = length + self.model.exit_length;
        let actuate = self.tick.is_multiple_of(self.model.actuation_every);
        let keep = self.model.lag_retention;
        let mut crossed = Vec::new();
        for (id, body) in self.bodies.iter_mut().filter(|(_, b)| !b.retired) {
            if actuate {
                body.target = body.commanded;
            }
            body.u = body.target + (body.u - body.target) * keep;
            let u = if body.t_cross.is_some() { 0.0 } else { body.u };
            let before = body.state;
            let robot = self.robots.get(id);
            // A simulated body moves exactly under u; a robot is where its latest fix says,
            // having moved under u as far as the plant can tell (effort and fuel).
            let (after, pieces, until) = match robot {
                None => {
                    let step = dynamics::step(before, u, h, 0.0, v_max);
                    let until = dynamics::time_to_reach(before, &step, length).unwrap_or(h);
                    (step.state, step.pieces, until)
                }
                Some(r) => {
                    let fix = r.fix.map_or(before, |f| State::new(f.x, f.v));
                    let moved = fix.x - before.x;
                    let until = if fix.x >= length && before.x < length && moved > 0.0 {
                        h * (length - before.x) / moved
                    } else {
                        h
                    };
                    let piece = dynamics::Segment {
                        v0: before.v,
                        u,
                        dt: h,
                    };
                    let none = dynamics::Segment { dt: 0.0, ..piece };
                    (fix, [piece, none], until)
                }
            };
            if body.t_cross.is_none() {
                // Effort and fuel count up to the crossing of the merging point.
                let mut left = until;
                for piece in pieces.iter() {
                    let dt = piece.dt.min(left);
                    if dt > 0.0 {
                        body.acc.add(&dynamics::Segment { dt, ..*piece });
                    }
                    left -= dt;
                }
                if after.x >= length {
                    body.t_cross = Some(t_start + until);
                    crossed.push(*id);
                }
            }
            body.state = after;
            if body.measured_departed && body.state.x >= robot.map_or(retire_at, |r| r.retire_at) {
                body.retired = true;
            }
        }
        if self.bodies.values().any(|b| !b.retired && b.state.v > 0.0) {
            self.last_motion = self.tick + 1;
        }
        // Crossings in id order, as the coordinator and the safety monitor apply them.
        for id in crossed {
            self.queue.depart(id);
        }
        self.tick += 1;
        self.spawn_due();
        self.record_truth();
    }
}

#[cfg(test)]
mod tests {
    use crate::testing::*;

    #[test]
    fn commands_apply_exactly_without_lag_and_lag_behind_with_it() {
        for (overrides, expect_exact) in [(vec![], true), (vec!["plant.tracking_lag=0.2"], false)] {
            let s = scenario(&overrides);
            let mut p = realtime_plant(&s);
            p.start(None);
            let v0 = p.bodies[&1].state.v;
            p.handle(&command(1, 0, 0.6), None).unwrap();
            for _ in 0..6 {
                p.on_tick(None);
            }
            let dt = s.sensing.rate_hz.recip() / 2.0;
            let v = p.bodies[&1].state.v;
            let exact = v0 + 0.6 * 6.0 * dt;
            if expect_exact {
                assert!((v - exact).abs() < 1e-12, "{v} vs {exact}");
            } else {
                // After 0.1 s of a 0.2 s lag, the drive has delivered well under the command.
                assert!(v > v0 && v < exact, "{v} vs {exact}");
            }
        }
    }
}
