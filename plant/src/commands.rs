//! The commands of the vehicles, in either clock: a command is checked on arrival and taken up
//! at once in realtime; in lockstep it is held for its instant (`barrier`). Either way it
//! takes effect here, so that both clocks apply it alike.

use crate::Plant;
use mergebed_common::network::Admit;
use mergebed_common::role::Now;
use mergebed_protocol::wire::{Command, Message};
use mergebed_protocol::Rejection;

impl Plant {
    /// A vehicle's command as it reached the process.
    pub(crate) fn on_command(
        &mut self,
        message: &Message,
        c: &Command,
        now: Now,
    ) -> Result<(), Rejection> {
        let body = self
            .bodies
            .get_mut(&c.vehicle)
            .ok_or(Rejection::NotMine(c.vehicle))?;
        if body.orphaned {
            return Err(Rejection::VehicleLost(c.vehicle));
        }
        if self.robots.get(&c.vehicle).is_some_and(|r| r.stopped) {
            return Err(Rejection::RobotStopped(c.vehicle));
        }
        // Two commands of one instant are fine (the later wins); an older one is not. A
        // command can never answer a measurement this plant has not taken yet.
        if body.command_tick.is_some_and(|t| t > c.tick) || c.tick > self.tick {
            return Err(Rejection::Stale);
        }
        let delivered = self.edge.admit(message) == Admit::Deliver;
        if self.lockstep {
            self.hold(c, delivered);
        } else if delivered {
            self.apply_command(c, now);
        }
        Ok(())
    }

    /// A command takes effect (unless its vehicle was lost or a newer one is in force).
    pub(crate) fn apply_command(&mut self, c: &Command, now: Now) {
        let Some(body) = self.bodies.get_mut(&c.vehicle).filter(|b| !b.orphaned) else {
            return;
        };
        if body.command_tick.is_some_and(|t| t > c.tick) {
            return;
        }
        body.command_tick = Some(c.tick);
        body.commanded = c.u.clamp(self.model.u_min, self.model.u_max);
        if let Some(now) = now {
            self.latency_ms
                .push(now.saturating_sub(c.stamp_us) as f64 / 1000.0);
        }
    }

    /// Applies the commands the emulated network held until now.
    pub(crate) fn apply_released(&mut self, now: Now) {
        for m in self.edge.release(self.tick) {
            if let Message::Command(c) = m {
                self.apply_command(&c, now);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::testing::*;

    #[test]
    fn commands_for_other_plants_and_stale_commands_are_rejected() {
        let s = scenario(&[]);
        let mut p = realtime_plant(&s);
        p.start(None);
        assert_eq!(
            p.handle(&command(9, 0, 1.0), None),
            Err(Rejection::NotMine(9))
        );
        for _ in 0..4 {
            p.on_tick(None);
        }
        p.handle(&command(1, 4, 1.0), None).unwrap();
        assert_eq!(p.handle(&command(1, 2, -1.0), None), Err(Rejection::Stale));
    }
}
