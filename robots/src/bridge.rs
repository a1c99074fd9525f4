//! One robot as its bridge sees it, as a pure state machine on the bridge's clock (UNIX
//! seconds, the clock ROS 2 stamps messages with): poses and odometry in, the plant's order in,
//! a drive command out at every tick of the motion loop, and the figures of the run.
//!
//! - **Localization.** Each pose is put in the track's plane ([`FrameTransform`]) and projected
//!   onto the robot's road ([`Projector`]); the vehicle's state is the latest projection's x
//!   and the speed from odometry (if the robot has it) or from filtered pose differences. A
//!   fix keeps its pose's age.
//! - **Entry.** A robot cannot appear at its origin already moving, as a simulated body does:
//!   it waits behind the origin and runs up at a constant acceleration so that it reaches x = 0
//!   at its scheduled arrival at its arrival speed ([`RunUp`]).
//! - **Low level**, as the paper's robots: at every motion tick the speed set-point is
//!   v* = v + u·ΔT within the scenario's and the robot's limits, and lane keeping turns it
//!   back onto its road's centre line ([`crate::lowlevel`]).
//! - **Safety.** The [`Guard`]'s rules; once one trips, the robot gets zero velocity for the
//!   rest of the run, and the trip is a fault of the report.

use crate::estimate::{self, SpeedFromPoses};
use crate::frame::{FrameTransform, PlanePose};
use crate::guard::{Guard, Trip};
use crate::lowlevel::{self, DriveCommand};
use crate::msgs::{Odometry, PoseStamped};
use crate::track::{Projection, Projector, RoadName, Track};
use mergebed_common::report::{RobotFigures, RobotTrip, Spread};

/// What the plant asks of the robot now.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Order {
    /// Not in the run yet: stand still, or run up to the origin once the run-up is due.
    Wait,
    /// In the control zone: the controller's acceleration in force, m/s².
    Control(f64),
    /// Past the merging point: keep the speed it crossed at.
    Cruise,
    /// Come to rest and stay there.
    Park,
}

/// The entry of a robot into the run: from a standstill behind its origin it accelerates at
/// `accel` from `start` to `v0`, holds `v0` for [`RUN_UP_SETTLE`] (its drive and its speed
/// estimate catch up), and so reaches the origin at `v0` at its arrival.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunUp {
    pub start: f64,
    pub accel: f64,
    pub v0: f64,
}

/// How long a run-up holds its final speed before the origin, s.
pub const RUN_UP_SETTLE: f64 = 0.5;

impl RunUp {
    /// The run-up that reaches the origin at `v0` at `arrival`.
    pub fn to_arrive(arrival: f64, v0: f64, accel: f64) -> RunUp {
        RunUp {
            start: arrival - v0 / accel - RUN_UP_SETTLE,
            accel,
            v0,
        }
    }

    /// How far behind the origin the robot starts, m.
    pub fn distance(&self) -> f64 {
        self.v0 * self.v0 / (2.0 * self.accel) + self.v0 * RUN_UP_SETTLE
    }

    /// The speed the run-up asks for at `now`.
    pub fn speed(&self, now: f64) -> f64 {
        (self.accel * (now - self.start)).clamp(0.0, self.v0)
    }

    /// Where along the road (negative: behind the origin) the run-up has the robot at `now`.
    pub fn position(&self, now: f64) -> f64 {
        let t = (now - self.start).max(0.0);
        let ramp = self.v0 / self.accel;
        let ramped = 0.5 * self.accel * t.min(ramp).powi(2);
        -self.distance() + ramped + self.v0 * (t - ramp).max(0.0)
    }

    /// The set-point that follows the run-up from position `x` at `now`: its speed at `ahead`
    /// (a drive lags its set-point), corrected for the position error.
    pub fn setpoint(&self, ahead: f64, now: f64, x: f64) -> f64 {
        self.speed(ahead) + RUN_UP_GAIN * (self.position(now) - x)
    }
}

/// How far from where it must wait (its run-up distance behind its road's origin) a robot may
/// stand when the run starts, m: its run-up takes up the rest.
pub const START_TOLERANCE: f64 = 0.10;

/// Position gain of the run-up, 1/s: a drive lag of 0.15 s leaves a few millimetres of error.
const RUN_UP_GAIN: f64 = 3.0;

/// The bridge's fixed facts about one robot.
#[derive(Debug, Clone)]
pub struct RobotSetup {
    pub name: String,
    pub vehicle: u32,
    pub road: RoadName,
    pub transform: FrameTransform,
    pub gates: crate::track::Gates,
    pub drive: lowlevel::Drive,
    pub lane: lowlevel::LaneGains,
    pub limits: crate::guard::Limits,
    /// Speed limits: the scenario's v_min, and the lower of its v_max and the robot's.
    pub v_lo: f64,
    pub v_hi: f64,
    /// The controller's braking bound (to park), m/s² (negative).
    pub u_min: f64,
    /// The motion loop's period ΔT, s.
    pub motion_dt: f64,
    /// How long the robot's drive takes to follow a new speed set-point, s (its run-up is
    /// commanded this far ahead).
    pub drive_lag: f64,
    pub speed_filter_s: f64,
    pub uses_odometry: bool,
    /// Event-triggered runs: the half-widths (x, v) of the box the robot's state must leave
    /// before its controller owes a command (the watchdog's rule, `Guard::observe`).
    pub decision_box: Option<(f64, f64)>,
}

impl RobotSetup {
    /// Robot `spec` of `file` on `road`, under the scenario's speed limits `[v_min, v_max]`
    /// and braking bound `u_min`.
    pub fn of(
        file: &crate::config::RobotsFile,
        spec: &crate::config::RobotSpec,
        road: RoadName,
        v_min: f64,
        v_max: f64,
        u_min: f64,
    ) -> RobotSetup {
        RobotSetup {
            name: spec.name.clone(),
            vehicle: spec.vehicle,
            road,
            transform: spec.frame_in(file),
            gates: file.gates,
            drive: spec.drive,
            lane: spec.lane,
            limits: spec.limits,
            v_lo: v_min,
            v_hi: v_max.min(spec.v_max),
            u_min,
            motion_dt: 1.0 / spec.motion_hz,
            drive_lag: spec.drive_lag,
            speed_filter_s: spec.speed_filter_s,
            uses_odometry: spec.odometry.is_some(),
            decision_box: None,
        }
    }
}

/// The latest pose, as the bridge holds it.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Latest {
    captured: f64,
    plane: PlanePose,
    at: Projection,
}

impl RobotBridge {
    /// The latest pose on the track (the live view draws it), with its capture time (run time).
    pub fn on_track(&self) -> Option<(f64, Projection)> {
        self.latest.map(|l| (self.run_time(l.captured), l.at))
    }
}

/// The localization handed to the plant: position along the road, speed, and the pose's age.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Localized {
    pub x: f64,
    pub v: f64,
    pub age_s: f64,
}

/// One robot's bridge.
#[derive(Debug, Clone)]
pub struct RobotBridge {
    setup: RobotSetup,
    projector: Projector,
    speed: SpeedFromPoses,
    odometry: Option<f64>,
    guard: Guard,
    latest: Option<Latest>,
    run_up: Option<RunUp>,
    /// The last speed set-point sent, m/s (cruising holds it, parking ramps it down).
    setpoint: f64,
    /// Tracking, sampled while the robot is controlled by the run (not while waiting).
    lateral: Vec<f64>,
    speed_pairs: Vec<(f64, f64)>,
    pose_age: Vec<f64>,
    pose_to_command: Vec<f64>,
    /// Positions along the road with their capture times (noise residuals).
    positions: Vec<(f64, f64)>,
    poses: u64,
    rejected_poses: u64,
    trips: Vec<RobotTrip>,
    drive_commands: u64,
    /// Whether a subscriber of the robot's command topic is known on the robots' network (the
    /// net layer tells: a bridge's route token, or an rmw_zenoh graph token). Until it is told,
    /// none is.
    command_subscriber: bool,
    /// Drive commands sent while no subscriber was known: they reached nobody, or at best a
    /// subscriber the tokens had not shown yet.
    drive_commands_unrouted: u64,
    /// The run started (its t = 0) at this bridge time.
    epoch: Option<f64>,
}

impl RobotBridge {
    pub fn new(setup: RobotSetup) -> RobotBridge {
        let mut guard = Guard::new(setup.limits);
        if let Some(half) = setup.decision_box {
            guard.expect_decisions_outside(half);
        }
        RobotBridge {
            projector: Projector::new(Some(setup.road), setup.gates),
            speed: SpeedFromPoses::new(setup.speed_filter_s),
            guard,
            setup,
            odometry: None,
            latest: None,
            run_up: None,
            setpoint: 0.0,
            lateral: Vec::new(),
            speed_pairs: Vec::new(),
            pose_age: Vec::new(),
            pose_to_command: Vec::new(),
            positions: Vec::new(),
            poses: 0,
            rejected_poses: 0,
            trips: Vec::new(),
            drive_commands: 0,
            command_subscriber: false,
            drive_commands_unrouted: 0,
            epoch: None,
        }
    }

    pub fn setup(&self) -> &RobotSetup {
        &self.setup
    }

    /// What the robots' network now shows: a subscriber of the command topic, or none.
    pub fn set_command_subscriber(&mut self, known: bool) {
        self.command_subscriber = known;
    }

    pub fn command_subscriber(&self) -> bool {
        self.command_subscriber
    }

    /// One more drive command goes out (every [`RobotBridge::motion_tick`] sends one).
    fn sent(&mut self) {
        self.drive_commands += 1;
        if !self.command_subscriber {
            self.drive_commands_unrouted += 1;
        }
    }

    /// The run's t = 0 is `epoch` on the bridge's clock; the robot runs up to arrive at its
    /// scheduled `arrival` (run time) at `v0`.
    pub fn schedule(&mut self, epoch: f64, arrival: f64, v0: f64, accel: f64) {
        self.epoch = Some(epoch);
        self.run_up = Some(RunUp::to_arrive(epoch + arrival, v0, accel));
    }

    pub fn run_up(&self) -> Option<RunUp> {
        self.run_up
    }

    /// Why the robot may not start `run_up` yet (`None`: it may): no pose on its road, or not
    /// within [`START_TOLERANCE`] of where it must wait.
    pub fn not_at_start(&self, run_up: &RunUp) -> Option<String> {
        let name = &self.setup.name;
        let wait_at = -run_up.distance();
        match self.latest {
            None => Some(format!("{name} (no pose on its road yet)")),
            Some(l) if (l.at.x - wait_at).abs() > START_TOLERANCE => Some(format!(
                "{name} (at {:.2} m along its road; it must wait at {wait_at:.2} m)",
                l.at.x
            )),
            Some(_) => None,
        }
    }

    fn run_time(&self, now: f64) -> f64 {
        self.epoch.map_or(0.0, |e| now - e)
    }

    fn trip(&mut self, now: f64, trip: Option<Trip>) -> Option<RobotTrip> {
        let (kind, detail) = describe(&trip?);
        let record = RobotTrip {
            t: self.run_time(now),
            kind: kind.into(),
            detail,
        };
        self.trips.push(record.clone());
        Some(record)
    }

    /// A motion-capture pose arrived at `now`. Returns a trip it caused (off the road's gates
    /// or out of the arena).
    pub fn on_pose(&mut self, now: f64, pose: &PoseStamped, track: &Track) -> Option<RobotTrip> {
        self.poses += 1;
        let captured = pose.header.stamp.as_secs();
        let plane = self.setup.transform.apply(&pose.pose);
        if self.latest.is_some_and(|l| captured <= l.captured) {
            return None;
        }
        // Out of the arena matters once the robot is driven (as off the road does).
        let at = self.guard_driving().then_some((plane.x, plane.y));
        let arena = self.guard.on_pose(now, captured, at);
        if arena.is_some() {
            return self.trip(now, arena);
        }
        match self.projector.project(track, &plane) {
            Ok(at) => {
                self.latest = Some(Latest {
                    captured,
                    plane,
                    at,
                });
                self.speed.update(captured, at.x);
                if self.guard_driving() {
                    self.positions.push((captured, at.x));
                    self.lateral.push(at.lateral.abs());
                }
                None
            }
            Err(why) => {
                self.rejected_poses += 1;
                // Off the road matters only once the robot is being driven; a robot carried
                // to its start is not tripped by it.
                if self.guard_driving() {
                    let why = format!("{why:?}");
                    let t = self.guard.off_track(now, why);
                    self.trip(now, t)
                } else {
                    None
                }
            }
        }
    }

    fn guard_driving(&self) -> bool {
        self.guard.is_driving()
    }

    /// Wheel odometry arrived: its forward speed.
    pub fn on_odometry(&mut self, odometry: &Odometry) {
        if self.setup.uses_odometry {
            self.odometry = Some(odometry.twist.twist.linear.x);
        }
    }

    /// A command for this robot's vehicle came from its controller.
    pub fn on_command(&mut self, now: f64) {
        self.guard.on_command(now);
    }

    /// The e-stop topic fired, or the bridge is stopping (`source` says which).
    pub fn estop(&mut self, now: f64, source: &str) -> Option<RobotTrip> {
        let t = self.guard.estop(now, source);
        self.trip(now, t)
    }

    /// The robot's controller is gone (its vehicle process was lost).
    pub fn controller_lost(&mut self, now: f64) -> Option<RobotTrip> {
        let t = self.guard.controller_lost(now);
        self.trip(now, t)
    }

    /// Whether the robot may still be driven.
    pub fn may_drive(&self) -> bool {
        self.guard.may_drive()
    }

    /// The speed estimate, m/s.
    pub fn speed(&self) -> Option<f64> {
        self.odometry.or(self.speed.speed())
    }

    /// The localization for the plant at `now`, if there is a pose.
    pub fn localized(&mut self, now: f64) -> Option<Localized> {
        let l = self.latest?;
        let age_s = now - l.captured;
        if self.guard_driving() {
            self.pose_age.push(age_s * 1000.0);
        }
        Some(Localized {
            x: l.at.x,
            v: self.speed().unwrap_or(0.0).max(0.0),
            age_s,
        })
    }

    /// One tick of the motion loop at `now` under the plant's `order`: the guard's clocks, then
    /// the drive command. A trip is returned once, when it happens.
    pub fn motion_tick(
        &mut self,
        now: f64,
        order: Order,
        track: &Track,
    ) -> (DriveCommand, Option<RobotTrip>) {
        let run_up = self.run_up.filter(|r| now >= r.start);
        let driving = !matches!(order, Order::Wait) || run_up.is_some();
        if driving {
            self.guard.start_driving();
        }
        self.guard
            .under_control(now, matches!(order, Order::Control(_)));
        if let (Some(l), Some(v)) = (self.latest, self.speed()) {
            self.guard.observe(now, l.at.x, v);
        }
        let t = self.guard.on_tick(now);
        let tripped = self.trip(now, t);
        if !self.guard.may_drive() {
            self.setpoint = 0.0;
            self.sent();
            return (DriveCommand::STOP, tripped);
        }
        let s = &self.setup;
        let v = self.speed().unwrap_or(0.0).max(0.0);
        let x = self.latest.map(|l| l.at.x);
        let setpoint = match order {
            Order::Wait => match (run_up, x) {
                (Some(r), Some(x)) => r
                    .setpoint(now + s.motion_dt + s.drive_lag, now, x)
                    .clamp(0.0, s.v_hi),
                _ => 0.0,
            },
            Order::Control(u) => {
                let w = lowlevel::SETPOINT_WINDOW;
                let next = lowlevel::speed_setpoint(self.setpoint, u, s.motion_dt, s.v_lo, s.v_hi);
                next.clamp((v - w).max(0.0), v + w)
            }
            Order::Cruise => self.setpoint,
            Order::Park => (self.setpoint + s.u_min * s.motion_dt).max(0.0),
        };
        if let Order::Control(_) = order {
            self.speed_pairs.push((setpoint, v));
        }
        self.setpoint = setpoint;
        let Some(l) = self.latest else {
            self.sent();
            return (
                DriveCommand {
                    speed: setpoint,
                    ..DriveCommand::STOP
                },
                tripped,
            );
        };
        // Behind the origin (the run-up) the road is its first piece's straight extension.
        let curvature = track.road(s.road).curvature(l.at.x.max(0.0));
        let (omega, steer) = lowlevel::lane_keeping(
            &s.drive,
            &s.lane,
            l.at.lateral,
            l.at.heading_error,
            setpoint.max(v),
            curvature,
        );
        if driving {
            self.pose_to_command.push((now - l.captured) * 1000.0);
        }
        self.sent();
        (
            DriveCommand {
                speed: setpoint,
                omega,
                steer,
            },
            tripped,
        )
    }

    /// The figures of the run.
    pub fn figures(&self) -> RobotFigures {
        let errors: Vec<f64> = self.speed_pairs.iter().map(|(c, a)| a - c).collect();
        let mean = |f: fn(&(f64, f64)) -> f64| {
            (!self.speed_pairs.is_empty()).then(|| {
                self.speed_pairs.iter().map(f).sum::<f64>() / self.speed_pairs.len() as f64
            })
        };
        let noise = estimate::residuals(&self.positions, 5);
        RobotFigures {
            name: self.setup.name.clone(),
            vehicle: self.setup.vehicle,
            truth: "motion capture (the bridge's localization of the robot)".into(),
            lateral_error_m: Spread::of(&self.lateral),
            speed_error_m_s: Spread::of(&errors),
            speed_commanded_mean: mean(|p| p.0),
            speed_achieved_mean: mean(|p| p.1),
            pose_age_ms: Spread::of(&self.pose_age),
            pose_to_command_ms: Spread::of(&self.pose_to_command),
            noise_rms_m: noise.as_ref().map(|r| r.rms),
            noise_p99_m: noise.as_ref().map(|r| r.p99),
            poses: self.poses,
            rejected_poses: self.rejected_poses,
            drive_commands: self.drive_commands,
            drive_commands_unrouted: self.drive_commands_unrouted,
            trips: self.trips.clone(),
        }
    }
}

/// A trip's kind and what it saw, for the report.
fn describe(trip: &Trip) -> (&'static str, String) {
    match trip {
        Trip::Watchdog { silent_s } => (
            "watchdog",
            format!("no command from the controller for {silent_s:.2} s"),
        ),
        Trip::StalePose { age_s } if *age_s < 0.0 => {
            ("stale_pose", "no pose at all while driven".into())
        }
        Trip::StalePose { age_s } => (
            "stale_pose",
            format!("the latest pose was {:.0} ms old", age_s * 1000.0),
        ),
        Trip::OffTrack { why } => ("off_track", why.clone()),
        Trip::EStop { source } => ("estop", source.clone()),
        Trip::ControllerLost { silent_s } => (
            "controller_lost",
            match silent_s {
                Some(s) => {
                    format!("its vehicle process went away, {s:.2} s after its last command")
                }
                None => "its vehicle process went away before any command".into(),
            },
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RobotsFile;
    use crate::fake::{FakeRobot, State};

    const LAB: &str = mergebed_common::testing::LAB_ROBOTS;

    /// The lab file's robot (vehicle 3, on the ramp) and its fake, closed through the frame
    /// transform, the projection and the bridge, on one simulated clock: physics at the fake's
    /// step, motion capture at its rate with its noise, dropouts and latency, the motion loop
    /// at the robot's rate.
    struct Loop {
        file: RobotsFile,
        track: Track,
        bridge: RobotBridge,
        robot: FakeRobot,
        frames: Vec<crate::fake::Frame>,
        now: f64,
        next_motion: f64,
        /// The controller commands this often (`None`: it is silent).
        command_every: Option<f64>,
        next_command: f64,
        /// Motion capture delivers nothing.
        dark: bool,
    }

    impl Loop {
        fn new(arrival: f64, v0: f64) -> Loop {
            assert!(
                arrival >= v0 + RUN_UP_SETTLE + 0.2,
                "poses first, then the run-up"
            );
            let file = RobotsFile::from_toml(LAB).unwrap();
            let track = Track::new(&file.track, 3.04, 0.35).unwrap();
            let spec = file.robot(3).unwrap().clone();
            let setup = RobotSetup::of(&file, &spec, RoadName::Ramp, 0.0, 1.0, -2.0);
            let mut bridge = RobotBridge::new(setup);
            bridge.schedule(100.0, arrival, v0, spec.run_up);
            let behind = bridge.run_up().unwrap().distance();
            let (p, yaw) = track.ramp.at(-behind);
            let fake = file.fake.clone().unwrap();
            let start = State {
                x: p[0],
                y: p[1],
                yaw,
                v: 0.0,
                steer: 0.0,
            };
            Loop {
                robot: FakeRobot::new(fake.body, fake.sensors, start, 5),
                file,
                track,
                bridge,
                frames: Vec::new(),
                now: 100.0,
                next_motion: 100.0,
                command_every: None,
                next_command: 100.0,
                dark: false,
            }
        }

        /// Runs until `until` (bridge time) under the order `order` gives at each motion tick.
        fn run(&mut self, until: f64, order: &dyn Fn(f64) -> Order) {
            let step = self.file.fake.as_ref().unwrap().step_s;
            while self.now < until {
                self.robot.step(self.now, step);
                self.now += step;
                if let Some(f) = self.robot.mocap(self.now) {
                    if !self.dark {
                        self.frames.push(f);
                    }
                }
                if let Some(every) = self.command_every {
                    if self.now >= self.next_command {
                        self.bridge.on_command(self.now);
                        self.next_command = self.now + every;
                    }
                }
                let transform = self.bridge.setup().transform;
                let due: Vec<_> = self
                    .frames
                    .iter()
                    .filter(|f| f.published <= self.now)
                    .copied()
                    .collect();
                self.frames.retain(|f| f.published > self.now);
                for f in due {
                    let msg = f.pose_stamped(&transform);
                    self.bridge.on_pose(self.now, &msg, &self.track);
                }
                if self.now >= self.next_motion {
                    let (cmd, _) = self
                        .bridge
                        .motion_tick(self.now, order(self.now), &self.track);
                    self.robot.command(self.now, cmd);
                    self.next_motion += self.bridge.setup().motion_dt;
                }
            }
        }
    }

    #[test]
    fn the_run_up_brings_the_robot_to_its_origin_at_its_arrival_at_its_speed() {
        let mut l = Loop::new(3.0, 0.8);
        let run_up = l.bridge.run_up().unwrap();
        assert!(l.bridge.not_at_start(&run_up).unwrap().contains("no pose"));
        l.run(100.1, &|_| Order::Wait);
        assert_eq!(
            l.bridge.not_at_start(&run_up),
            None,
            "the fake starts where it must wait"
        );
        // Standing still until its run-up (0.8 s at 1 m/s², then 0.5 s at 0.8 m/s, from
        // 0.72 m behind the origin).
        l.run(101.6, &|_| Order::Wait);
        assert!(l.robot.state().v < 1e-9, "{:?}", l.robot.state());
        l.run(103.0, &|_| Order::Wait);
        let fix = l.bridge.localized(l.now).unwrap();
        assert!(
            fix.x.abs() < 0.03,
            "at its arrival it is {:.3} m from the origin",
            fix.x
        );
        assert!((fix.v - 0.8).abs() < 0.05, "at {:.3} m/s", fix.v);
        assert!(l.bridge.may_drive());
    }

    /// Commands computed while the robots' network shows no subscriber of the command topic
    /// are counted apart, and only those.
    #[test]
    fn commands_without_a_known_subscriber_are_counted() {
        let mut l = Loop::new(3.0, 0.8);
        l.run(100.1, &|_| Order::Wait);
        let before = l.bridge.figures();
        assert!(before.drive_commands > 0);
        assert_eq!(
            before.drive_commands_unrouted, before.drive_commands,
            "nothing was known yet"
        );
        l.bridge.set_command_subscriber(true);
        l.run(100.3, &|_| Order::Wait);
        let routed = l.bridge.figures();
        assert!(routed.drive_commands > before.drive_commands);
        assert_eq!(
            routed.drive_commands_unrouted,
            before.drive_commands_unrouted
        );
        l.bridge.set_command_subscriber(false);
        l.run(100.4, &|_| Order::Wait);
        let lost = l.bridge.figures();
        assert!(lost.drive_commands > routed.drive_commands);
        assert_eq!(
            lost.drive_commands_unrouted - routed.drive_commands_unrouted,
            lost.drive_commands - routed.drive_commands
        );
    }

    #[test]
    fn control_accelerates_lane_keeping_holds_the_curve_and_park_stops() {
        let mut l = Loop::new(1.2, 0.5);
        l.command_every = Some(0.1);
        l.run(101.2, &|_| Order::Wait);
        // Through the ramp's arc under u = 0.5 for 2 s: faster, and on its line.
        l.run(103.2, &|_| Order::Control(0.5));
        let fix = l.bridge.localized(l.now).unwrap();
        let v = l.robot.state().v;
        assert!(v > 0.75 && v <= 1.0, "{v} ({fix:?})");
        assert!(fix.x > 1.6, "into the arc: {fix:?}");
        let f = l.bridge.figures();
        assert!(
            f.lateral_error_m.max.unwrap() < 0.05,
            "{:?}",
            f.lateral_error_m
        );
        assert!(f.trips.is_empty(), "{:?}", f.trips);
        // Parked: the set-point falls at the braking bound (-2 m/s²), so from 1 m/s the robot
        // is at rest within 0.5 s and its drive's lag.
        l.run(104.2, &|_| Order::Park);
        assert_eq!(l.bridge.setpoint, 0.0);
        assert!(l.robot.state().v < 0.02, "{:?}", l.robot.state());
        // The speed followed its set-points (the drive lags 0.15 s behind them).
        let f = l.bridge.figures();
        assert!(
            f.speed_error_m_s.p50.unwrap().abs() < 0.1,
            "{:?}",
            f.speed_error_m_s
        );
    }

    /// The robot of `Loop::new(1.2, 0.5)` driven as the run would: waiting (its run-up) until
    /// its entry at 1.2 s, then under control.
    fn entered(t: f64) -> Order {
        if t < 101.2 {
            Order::Wait
        } else {
            Order::Control(0.0)
        }
    }

    #[test]
    fn a_stale_pose_stops_the_robot_for_good_and_says_why() {
        let mut l = Loop::new(1.2, 0.5);
        l.command_every = Some(0.1);
        l.run(101.7, &entered);
        assert!(l.bridge.may_drive() && l.robot.state().v > 0.4);
        // The camera goes dark for a second: within the pose timeout (0.2 s) and the drive's
        // lag the robot is at rest.
        l.dark = true;
        l.run(102.7, &entered);
        assert!(!l.bridge.may_drive());
        assert!(l.robot.state().v < 1e-9, "{:?}", l.robot.state());
        let trips = l.bridge.figures().trips;
        assert_eq!(trips.len(), 1, "{trips:?}");
        assert_eq!(trips[0].kind, "stale_pose");
        assert!(trips[0].detail.contains("ms old"), "{}", trips[0].detail);
        assert!((trips[0].t - 1.9).abs() < 0.02, "{trips:?}");
        // Poses come back: it stays stopped, and the trip is reported once.
        l.dark = false;
        l.run(103.7, &|_| Order::Control(1.0));
        assert!(l.robot.state().v < 1e-9);
        assert_eq!(l.bridge.figures().trips.len(), 1);
    }

    #[test]
    fn the_watchdog_counts_only_under_control() {
        // Commands every 0.1 s: never; cruising past the merging point, none are due.
        let mut l = Loop::new(1.2, 0.5);
        l.command_every = Some(0.1);
        l.run(101.7, &entered);
        l.command_every = None;
        l.run(103.0, &|_| Order::Cruise);
        assert!(l.bridge.may_drive(), "{:?}", l.bridge.figures().trips);
        // Under control and silent for longer than the timeout (0.5 s): stopped, counted from
        // its entry (its run-up had no commands either, and needed none).
        let mut l = Loop::new(1.2, 0.5);
        l.run(102.0, &entered);
        let trips = l.bridge.figures().trips;
        assert_eq!(trips.len(), 1, "{trips:?}");
        assert_eq!(trips[0].kind, "watchdog");
        assert!((trips[0].t - 1.7).abs() < 0.02, "{trips:?}");
        // The e-stop.
        let mut l = Loop::new(1.2, 0.5);
        l.command_every = Some(0.1);
        l.run(101.5, &entered);
        let t = l.bridge.estop(l.now, "e-stop topic /estop").unwrap();
        assert_eq!(
            (t.kind.as_str(), t.detail.as_str()),
            ("estop", "e-stop topic /estop")
        );
        l.run(102.5, &entered);
        assert!(l.robot.state().v < 1e-9);
    }
}
