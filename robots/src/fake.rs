//! A simulated robot as a lab's would behave on the ROS 2 side, so that the bridge under test
//! is the one a lab runs: a unicycle (differential drive) or a kinematic bicycle (Ackermann),
//! with a first-order lag on its speed, acceleration and steering limits, a delay before a
//! command takes effect, and its driver's own command timeout; seen by motion capture at its
//! own rate with Gaussian noise, dropouts and latency, and by odometry with a scale bias.
//! Everything random comes from one seeded generator.

use crate::frame::wrap;
use crate::lowlevel::{Drive, DriveCommand};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Below this speed, m/s, a robot told to stop stands still.
const STOP_DEADBAND: f64 = 0.005;

/// The robot's body and driver.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Body {
    pub drive: Drive,
    /// Time constant of the speed's response to its set-point, s.
    pub speed_lag: f64,
    /// Largest acceleration and deceleration, m/s².
    pub accel_max: f64,
    /// Top speed, m/s.
    pub v_max: f64,
    /// From a command's arrival to its effect, s.
    pub input_delay: f64,
    /// The driver stops the robot when no command came for this long, s (a real driver's own
    /// timeout; `None`: it keeps the last command, as Limo's does).
    pub command_timeout: Option<f64>,
}

/// The robot as motion capture and odometry see it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sensors {
    /// Motion capture rate, Hz.
    pub mocap_hz: f64,
    /// Standard deviation of each position coordinate, m, and of the heading, rad.
    pub position_noise: f64,
    pub heading_noise: f64,
    /// Chance that a frame is lost.
    pub dropout: f64,
    /// From capture to publication, s.
    pub latency: f64,
    /// Odometry's speed is the true one times (1 + this).
    pub odometry_scale_bias: f64,
}

/// The true state, in the track's plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub v: f64,
    /// Ackermann's steering angle (0 for a differential drive).
    pub steer: f64,
}

/// One motion-capture frame: when it was captured, what it says, when it is published.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    pub captured: f64,
    pub published: f64,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// How high above the floor the fake robots' rigid bodies are, m.
const MARKER_HEIGHT: f64 = 0.1;

impl Frame {
    /// The frame as a motion capture driver publishes it: a PoseStamped in the mocap frame
    /// `transform` maps to the track's plane, stamped with its capture time.
    pub fn pose_stamped(
        &self,
        transform: &crate::frame::FrameTransform,
    ) -> crate::msgs::PoseStamped {
        let plane = crate::frame::PlanePose {
            x: self.x,
            y: self.y,
            yaw: self.yaw,
        };
        crate::msgs::PoseStamped {
            header: crate::msgs::Header {
                stamp: crate::msgs::Time::from_secs(self.captured),
                frame_id: "world".into(),
            },
            pose: transform.to_mocap(&plane, MARKER_HEIGHT),
        }
    }
}

/// One simulated robot.
#[derive(Debug, Clone)]
pub struct FakeRobot {
    body: Body,
    sensors: Sensors,
    state: State,
    /// Commands waiting for their effect: (when, what).
    pending: VecDeque<(f64, DriveCommand)>,
    applied: DriveCommand,
    last_command: Option<f64>,
    next_frame: f64,
    rng: ChaCha8Rng,
}

impl FakeRobot {
    pub fn new(body: Body, sensors: Sensors, start: State, seed: u64) -> FakeRobot {
        FakeRobot {
            body,
            sensors,
            state: start,
            pending: VecDeque::new(),
            applied: DriveCommand::STOP,
            last_command: None,
            next_frame: 0.0,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    pub fn state(&self) -> State {
        self.state
    }

    /// How long no command has come, s (`None`: none ever came).
    pub fn silent_for(&self, now: f64) -> Option<f64> {
        self.last_command.map(|c| now - c)
    }

    /// Whether the driver's own command timeout holds the robot stopped now.
    pub fn timed_out(&self, now: f64) -> bool {
        match (self.body.command_timeout, self.last_command) {
            (Some(limit), Some(last)) => now - last > limit,
            _ => false,
        }
    }

    /// A command arrived at `now`.
    pub fn command(&mut self, now: f64, cmd: DriveCommand) {
        self.pending.push_back((now + self.body.input_delay, cmd));
        self.last_command = Some(now);
    }

    /// Advances the body from `now` by `dt`.
    pub fn step(&mut self, now: f64, dt: f64) {
        while let Some(&(at, cmd)) = self.pending.front() {
            if at > now {
                break;
            }
            self.applied = cmd;
            self.pending.pop_front();
        }
        if let (Some(limit), Some(last)) = (self.body.command_timeout, self.last_command) {
            if now - last > limit {
                self.applied = DriveCommand::STOP;
            }
        }
        let b = &self.body;
        let target = self.applied.speed.clamp(0.0, b.v_max);
        let accel = ((target - self.state.v) / b.speed_lag).clamp(-b.accel_max, b.accel_max);
        let s = &mut self.state;
        s.v = (s.v + accel * dt).clamp(0.0, b.v_max);
        // Told to stop, a drive holds still below its deadband instead of creeping on.
        if target == 0.0 && s.v < STOP_DEADBAND {
            s.v = 0.0;
        }
        let omega = match b.drive {
            Drive::Differential { omega_max } => self.applied.omega.clamp(-omega_max, omega_max),
            Drive::Ackermann {
                wheelbase,
                steer_max,
            } => {
                s.steer = self.applied.steer.clamp(-steer_max, steer_max);
                s.v * s.steer.tan() / wheelbase
            }
        };
        // Exact for a constant turn rate over the step.
        if omega.abs() < 1e-9 {
            s.x += s.v * dt * s.yaw.cos();
            s.y += s.v * dt * s.yaw.sin();
        } else {
            let yaw1 = s.yaw + omega * dt;
            s.x += s.v / omega * (yaw1.sin() - s.yaw.sin());
            s.y -= s.v / omega * (yaw1.cos() - s.yaw.cos());
            s.yaw = wrap(yaw1);
        }
    }

    /// A standard normal draw (Box-Muller on the seeded generator).
    fn normal(&mut self) -> f64 {
        let u1: f64 = self.rng.random_range(f64::MIN_POSITIVE..1.0);
        let u2: f64 = self.rng.random_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    /// The motion-capture frame due by `now`, if one is (and was not dropped).
    pub fn mocap(&mut self, now: f64) -> Option<Frame> {
        if now < self.next_frame {
            return None;
        }
        self.next_frame += 1.0 / self.sensors.mocap_hz;
        if self.next_frame <= now {
            // Fell behind (a stalled caller): the camera does not catch up with old frames.
            self.next_frame = now + 1.0 / self.sensors.mocap_hz;
        }
        let lost = self.rng.random_range(0.0..1.0) < self.sensors.dropout;
        let (nx, ny, nh) = (self.normal(), self.normal(), self.normal());
        if lost {
            return None;
        }
        let s = self.sensors;
        Some(Frame {
            captured: now,
            published: now + s.latency,
            x: self.state.x + s.position_noise * nx,
            y: self.state.y + s.position_noise * ny,
            yaw: wrap(self.state.yaw + s.heading_noise * nh),
        })
    }

    /// What odometry says the speed is.
    pub fn odometry_speed(&self) -> f64 {
        self.state.v * (1.0 + self.sensors.odometry_scale_bias)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body() -> Body {
        Body {
            drive: Drive::Differential { omega_max: 2.0 },
            speed_lag: 0.2,
            accel_max: 2.0,
            v_max: 1.0,
            input_delay: 0.05,
            command_timeout: Some(0.5),
        }
    }

    fn sensors() -> Sensors {
        Sensors {
            mocap_hz: 100.0,
            position_noise: 0.001,
            heading_noise: 0.005,
            dropout: 0.1,
            latency: 0.01,
            odometry_scale_bias: 0.03,
        }
    }

    fn at_rest() -> State {
        State {
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
            v: 0.0,
            steer: 0.0,
        }
    }

    #[test]
    fn the_speed_lags_its_set_point_and_the_command_waits_its_delay() {
        let mut r = FakeRobot::new(body(), sensors(), at_rest(), 1);
        r.command(
            0.0,
            DriveCommand {
                speed: 0.5,
                omega: 0.0,
                steer: 0.0,
            },
        );
        let dt = 0.001;
        let mut t = 0.0;
        while t < 0.049 {
            r.step(t, dt);
            t += dt;
        }
        assert_eq!(r.state().v, 0.0, "not before the input delay");
        // Keep commanding (the driver's timeout would stop it otherwise).
        while t < 1.05 {
            if (t * 1000.0).round() as i64 % 100 == 0 {
                r.command(
                    t,
                    DriveCommand {
                        speed: 0.5,
                        omega: 0.0,
                        steer: 0.0,
                    },
                );
            }
            r.step(t, dt);
            t += dt;
        }
        // Five time constants after the delay: within 1% of the set-point.
        assert!((r.state().v - 0.5).abs() < 0.005, "{:?}", r.state());
        assert!((r.odometry_speed() - 0.5 * 1.03).abs() < 0.01);
    }

    #[test]
    fn its_own_timeout_stops_it_when_commands_stop() {
        let mut r = FakeRobot::new(
            body(),
            sensors(),
            State {
                v: 0.5,
                ..at_rest()
            },
            1,
        );
        r.command(
            0.0,
            DriveCommand {
                speed: 0.5,
                omega: 0.0,
                steer: 0.0,
            },
        );
        let mut t = 0.0;
        while t < 2.0 {
            r.step(t, 0.001);
            t += 0.001;
        }
        assert_eq!(r.state().v, 0.0);
    }

    #[test]
    fn a_bicycle_turns_at_v_tan_delta_over_l() {
        let mut b = body();
        b.drive = Drive::Ackermann {
            wheelbase: 0.2,
            steer_max: 0.5,
        };
        b.input_delay = 0.0;
        b.command_timeout = None;
        let mut r = FakeRobot::new(
            b,
            sensors(),
            State {
                v: 0.4,
                ..at_rest()
            },
            1,
        );
        r.command(
            0.0,
            DriveCommand {
                speed: 0.4,
                omega: 0.0,
                steer: 0.1,
            },
        );
        let mut t = 0.0;
        for _ in 0..1000 {
            r.step(t, 0.001);
            t += 0.001;
        }
        let rate = 0.4 * 0.1f64.tan() / 0.2;
        assert!((r.state().yaw - rate).abs() < 1e-3, "{:?}", r.state());
    }

    #[test]
    fn mocap_is_seeded_noisy_late_and_drops_frames() {
        let run = |seed| {
            let mut r = FakeRobot::new(body(), sensors(), at_rest(), seed);
            (0..1000)
                .filter_map(|k| r.mocap(f64::from(k) * 0.001))
                .collect::<Vec<_>>()
        };
        let a = run(7);
        assert_eq!(a, run(7), "same seed, same frames");
        assert_ne!(a, run(8));
        // 100 Hz over 1 s, about 10% dropped.
        assert!((80..=97).contains(&a.len()), "{}", a.len());
        assert!(a
            .iter()
            .all(|f| (f.published - f.captured - 0.01).abs() < 1e-12));
        let rms = (a.iter().map(|f| f.x * f.x).sum::<f64>() / a.len() as f64).sqrt();
        assert!(rms > 0.0005 && rms < 0.002, "{rms}");
    }
}
