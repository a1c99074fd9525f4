//! Bodies that are physical robots (realtime only: a robot cannot wait for a lockstep
//! barrier). The plant does not integrate them: their drivers give their localization and read
//! back what to do. Apart so that the one code path of simulated bodies stays the rest.

use crate::{Plant, RobotSlot};
use mergebed_protocol::VehicleId;

/// A robot's localization, as its driver estimated it: position along its road and speed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fix {
    pub x: f64,
    pub v: f64,
}

/// What a robot's driver should do with it now.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Drive {
    /// Not in the run yet (its arrival is still to come).
    Waiting,
    /// In the control zone under the acceleration in force.
    Control(f64),
    /// Past the merging point: the zone is over; it cruises.
    Cruise,
    /// Retired, stopped by its driver, or its vehicle was lost under a braking fallback: bring
    /// it to rest and keep it there.
    Park,
}

impl Plant {
    /// Makes the body of `vehicle` a physical robot, retired once it is `retire_at` along its
    /// road. Realtime only: a robot cannot wait for a lockstep barrier.
    pub fn add_robot(&mut self, vehicle: VehicleId, retire_at: f64) -> Result<(), String> {
        if self.lockstep {
            return Err("a robot's body moves on the wall clock: lockstep is not possible".into());
        }
        if !self.owns(vehicle) {
            return Err(format!("vehicle {vehicle} is not this plant's"));
        }
        if retire_at <= self.model.length {
            return Err(format!(
                "vehicle {vehicle}: a robot must be retired past the merging point ({} m), not at {retire_at} m",
                self.model.length
            ));
        }
        self.robots.insert(
            vehicle,
            RobotSlot {
                retire_at,
                fix: None,
                stopped: false,
            },
        );
        Ok(())
    }

    /// The robot's latest localization, taken at the next tick.
    pub fn fix_robot(&mut self, vehicle: VehicleId, fix: Fix) {
        if let Some(r) = self.robots.get_mut(&vehicle) {
            r.fix = Some(fix);
        }
    }

    /// The robot's driver stopped it for good (a guard tripped): from now on its commands are
    /// refused and the run does not wait for it (it is never `completed` unless it already
    /// crossed).
    pub fn robot_stopped(&mut self, vehicle: VehicleId) {
        if let Some(r) = self.robots.get_mut(&vehicle) {
            r.stopped = true;
        }
    }

    /// What the driver of `vehicle`'s robot should do now.
    pub fn drive_of(&self, vehicle: VehicleId) -> Drive {
        let stopped = self.robots.get(&vehicle).is_some_and(|r| r.stopped);
        match self.bodies.get(&vehicle) {
            None => Drive::Waiting,
            Some(b) if b.retired || stopped => Drive::Park,
            Some(b) if b.t_cross.is_some() => Drive::Cruise,
            // A lost vehicle's watchdog braking to a stop: a robot is parked rather than left
            // creeping at a tiny speed.
            Some(b) if b.orphaned && b.commanded <= self.model.u_min => Drive::Park,
            // The latest command: the robot's own motion loop is its actuation.
            Some(b) => Drive::Control(b.commanded),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::*;
    use mergebed_common::dynamics::State;

    #[test]
    fn a_robot_body_is_where_its_fixes_say_and_is_measured_as_is() {
        let s = scenario(&[]);
        let mut lockstep = lockstep_plant(&s, Mode::Event);
        let e = lockstep.add_robot(1, 5.0).unwrap_err();
        assert!(e.contains("lockstep"), "{e}");
        let mut p = realtime_plant(&s);
        assert!(p
            .add_robot(9, 5.0)
            .unwrap_err()
            .contains("not this plant's"));
        assert!(p
            .add_robot(1, 1.0)
            .unwrap_err()
            .contains("past the merging point"));
        p.add_robot(1, 3.5).unwrap();
        assert_eq!(p.drive_of(1), Drive::Waiting);
        // It enters as fast and where it is (its run-up fell a little short).
        p.fix_robot(1, Fix { x: -0.01, v: 0.55 });
        let out = p.start(Some(0));
        let Message::Measurement(m) = &out[0] else {
            panic!("{out:?}")
        };
        assert_eq!((m.x, m.v), (-0.01, 0.55), "no noise is added to a fix");
        p.handle(&command(1, 0, 0.4), None).unwrap();
        assert_eq!(p.drive_of(1), Drive::Control(0.4));
        // Its fixes move it; a tick without a new fix leaves it where it was.
        p.fix_robot(1, Fix { x: 0.2, v: 0.6 });
        p.on_tick(None);
        assert_eq!(p.bodies[&1].state, State::new(0.2, 0.6));
        p.on_tick(None);
        assert_eq!(p.bodies[&1].state, State::new(0.2, 0.6));
        // Crossing: the time is interpolated between the last two fixes.
        let length = p.model.length;
        p.fix_robot(
            1,
            Fix {
                x: length - 0.01,
                v: 0.6,
            },
        );
        p.on_tick(None);
        let t_before = p.model.timebase.time(p.tick);
        p.fix_robot(
            1,
            Fix {
                x: length + 0.01,
                v: 0.6,
            },
        );
        p.on_tick(None);
        let t_cross = p.bodies[&1].t_cross.unwrap();
        let dt = p.model.timebase.dt;
        assert!((t_cross - (t_before + dt / 2.0)).abs() < 1e-9, "{t_cross}");
        assert_eq!(p.drive_of(1), Drive::Cruise);
        // Retired at its own retire point, not exit_length past the merging point.
        p.fix_robot(1, Fix { x: 3.5, v: 0.6 });
        p.on_tick(None);
        assert!(p.bodies[&1].retired);
        assert_eq!(p.drive_of(1), Drive::Park);
    }

    #[test]
    fn a_stopped_robot_refuses_commands_and_the_run_does_not_wait_for_it() {
        let s = scenario(&["arrivals.explicit=[{road=\"main\",t=0.0,v0=0.5}]"]);
        let mut p = realtime_plant(&s);
        p.add_robot(1, 4.0).unwrap();
        p.fix_robot(1, Fix { x: 0.0, v: 0.5 });
        p.start(None);
        p.on_tick(None);
        assert!(!p.is_done());
        p.robot_stopped(1);
        assert_eq!(p.drive_of(1), Drive::Park);
        assert_eq!(
            p.handle(&command(1, 1, 0.1), None),
            Err(Rejection::RobotStopped(1))
        );
        p.on_tick(None);
        assert!(p.is_done(), "a stopped robot holds the run");
        assert!(p.figures().bodies[0].t_cross.is_none());
    }
}
