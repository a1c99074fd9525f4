//! The robots file (`mergebed robots --config FILE`, `mergebed fake-robots --config FILE`): how
//! the robots' ROS 2 graph is reached, the track in the mocap frame, and per robot its vehicle,
//! topics, types, frame, drive, gains and limits; for the fake robots, their bodies and
//! sensors. TOML; an unknown field or a wrong value is an error naming it.

use crate::fake::{Body, Sensors};
use crate::frame::FrameTransform;
use crate::guard::Limits;
use crate::lowlevel::{Drive, LaneGains};
use crate::ros2::{self, MsgType, Reliability, Transport};
use crate::track::{Gates, TrackSpec};
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;

/// The whole file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotsFile {
    pub transport: TransportSpec,
    pub track: TrackSpec,
    /// How every robot's mocap pose maps to the track's plane (a robot may override it).
    #[serde(default)]
    pub frame: FrameTransform,
    #[serde(default)]
    pub gates: Gates,
    /// A topic whose every sample stops every robot (any type: the payload is not read;
    /// `std_msgs/msg/Empty` under rmw_zenoh).
    #[serde(default)]
    pub estop: Option<String>,
    /// How long, s, the robot plant waits, once the run's other processes are up, for every
    /// robot to be at its start and every command topic to have a subscriber on the robots'
    /// network; then the run is refused, naming what is missing. Absent: the plant's
    /// `--start-timeout` (120 s).
    #[serde(default)]
    pub start_timeout: Option<f64>,
    /// Where the robots' Zenoh network is (a zenoh-bridge-ros2dds or rmw_zenoh router): the
    /// bridge opens a session of its own there, apart from the run's.
    #[serde(default)]
    pub zenoh: ZenohSpec,
    #[serde(rename = "robot")]
    pub robots: Vec<RobotSpec>,
    /// What `mergebed fake-robots` simulates; `mergebed robots` ignores it.
    #[serde(default)]
    pub fake: Option<FakeSpec>,
}

/// How the robots' ROS 2 graph is reached over Zenoh.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TransportSpec {
    /// zenoh-bridge-ros2dds next to the robots' DDS nodes.
    Ros2dds {
        /// The bridge's `namespace` setting (`--namespace`): the bridge puts it, without its
        /// `/`, in front of every topic's key (`/limo3`: DDS `/cmd_vel` is `limo3/cmd_vel`).
        /// The robots' topics in this file are named as on their DDS side.
        #[serde(default = "root")]
        bridge_namespace: String,
    },
    /// rmw_zenoh nodes (Jazzy and later).
    RmwZenoh {
        #[serde(default)]
        domain: u32,
    },
}

fn root() -> String {
    "/".into()
}

impl TransportSpec {
    pub fn transport(&self) -> Transport {
        match self {
            TransportSpec::Ros2dds { bridge_namespace } => Transport::Ros2Dds {
                bridge_namespace: bridge_namespace.clone(),
            },
            TransportSpec::RmwZenoh { domain } => Transport::RmwZenoh { domain: *domain },
        }
    }
}

/// Endpoints of the robots' Zenoh network.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohSpec {
    /// Connect to these (e.g. `tcp/192.168.1.30:7447`, the bridge on the robot).
    #[serde(default)]
    pub connect: Vec<String>,
    /// Listen on these (the robots' side connects).
    #[serde(default)]
    pub listen: Vec<String>,
}

/// A topic mergebed reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InTopic {
    /// Fully qualified (`/vrpn_mocap/limo3/pose`) or relative to the robot's namespace.
    pub topic: String,
    /// How the publisher delivers: mocap drivers publish best effort.
    #[serde(default = "best_effort")]
    pub qos: QosSpec,
}

fn best_effort() -> QosSpec {
    QosSpec::BestEffort
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QosSpec {
    Reliable,
    BestEffort,
}

impl QosSpec {
    pub fn reliability(self) -> Reliability {
        match self {
            QosSpec::Reliable => Reliability::Reliable,
            QosSpec::BestEffort => Reliability::BestEffort,
        }
    }
}

/// The message type of a robot's commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum CommandType {
    Twist,
    TwistStamped,
    AckermannDriveStamped,
}

impl CommandType {
    pub fn msg_type(self) -> &'static MsgType {
        match self {
            CommandType::Twist => &ros2::TWIST,
            CommandType::TwistStamped => &ros2::TWIST_STAMPED,
            CommandType::AckermannDriveStamped => &ros2::ACKERMANN_DRIVE_STAMPED,
        }
    }
}

/// Where and how a robot is commanded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandSpec {
    #[serde(default = "cmd_vel")]
    pub topic: String,
    #[serde(rename = "type")]
    pub kind: CommandType,
    /// The header's frame id, for the stamped types.
    #[serde(default = "base_link")]
    pub frame_id: String,
    #[serde(default = "reliable")]
    pub qos: QosSpec,
}

fn cmd_vel() -> String {
    "cmd_vel".into()
}

fn base_link() -> String {
    "base_link".into()
}

fn reliable() -> QosSpec {
    QosSpec::Reliable
}

/// One robot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSpec {
    /// The scenario's vehicle this robot is.
    pub vehicle: u32,
    /// Its name (logs, the report).
    pub name: String,
    /// Its ROS namespace, for relative topics (on the robot's DDS side: a bridge's namespace
    /// is the transport's `bridge_namespace`, not this).
    #[serde(default = "root")]
    pub namespace: String,
    pub pose: InTopic,
    #[serde(default)]
    pub odometry: Option<InTopic>,
    pub command: CommandSpec,
    pub drive: Drive,
    /// Its own top speed, m/s (the scenario's v_max applies too).
    pub v_max: f64,
    /// The motion loop's rate, Hz: v* = v + u·ΔT with ΔT = 1/motion_hz (the paper's is five
    /// times the sensing rate).
    pub motion_hz: f64,
    #[serde(default)]
    pub lane: LaneGains,
    /// Overrides the file's `frame` for this robot.
    #[serde(default)]
    pub frame: Option<FrameTransform>,
    #[serde(default)]
    pub limits: Limits,
    /// Time constant of the speed estimate from poses, s (without odometry).
    #[serde(default = "speed_filter")]
    pub speed_filter_s: f64,
    /// The run-up's acceleration, m/s²: the robot waits v0² / (2 run_up) behind its road's
    /// origin and accelerates to reach the origin at its arrival speed at its arrival time.
    #[serde(default = "run_up")]
    pub run_up: f64,
    /// How long its drive takes to follow a new speed set-point (its time constant), s.
    #[serde(default = "drive_lag")]
    pub drive_lag: f64,
}

fn drive_lag() -> f64 {
    0.15
}

fn run_up() -> f64 {
    1.0
}

fn speed_filter() -> f64 {
    0.1
}

/// What `mergebed fake-robots` simulates: one body and one set of sensors for every robot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FakeSpec {
    pub seed: u64,
    pub body: Body,
    pub sensors: Sensors,
    /// The physics step, s.
    #[serde(default = "physics_step")]
    pub step_s: f64,
}

fn physics_step() -> f64 {
    0.002
}

/// A robot's topics, fully qualified.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topics {
    pub pose: String,
    pub odometry: Option<String>,
    pub command: String,
}

impl RobotSpec {
    pub fn topics(&self) -> Result<Topics, String> {
        let q = |t: &str| {
            ros2::qualify(&self.namespace, t).map_err(|e| format!("robot {}: {e}", self.name))
        };
        Ok(Topics {
            pose: q(&self.pose.topic)?,
            odometry: self.odometry.as_ref().map(|o| q(&o.topic)).transpose()?,
            command: q(&self.command.topic)?,
        })
    }

    /// The frame transform in force for this robot.
    pub fn frame_in(&self, file: &RobotsFile) -> FrameTransform {
        self.frame.unwrap_or(file.frame)
    }
}

impl RobotsFile {
    /// Parses and checks a robots file; errors name the field.
    pub fn from_toml(text: &str) -> Result<RobotsFile, String> {
        let file: RobotsFile = toml::from_str(text).map_err(|e| e.to_string())?;
        file.check()?;
        Ok(file)
    }

    /// Everything that can be checked without the scenario.
    pub fn check(&self) -> Result<(), String> {
        if self.robots.is_empty() {
            return Err("no [[robot]]: the file must name at least one robot".into());
        }
        let transport = self.transport.transport();
        let mut vehicles = BTreeSet::new();
        let mut names = BTreeSet::new();
        let mut commands = BTreeSet::new();
        self.frame.check()?;
        for r in &self.robots {
            let who = format!("robot {} (vehicle {})", r.name, r.vehicle);
            if r.vehicle == 0 {
                return Err(format!("{who}: vehicle ids start at 1"));
            }
            if !vehicles.insert(r.vehicle) {
                return Err(format!("{who}: vehicle {} has two robots", r.vehicle));
            }
            if r.name.is_empty() || !names.insert(r.name.clone()) {
                return Err(format!("{who}: robot names must be given and distinct"));
            }
            let topics = r.topics()?;
            for (t, ty) in [
                (&topics.pose, &ros2::POSE_STAMPED),
                (&topics.command, r.command.kind.msg_type()),
            ] {
                transport.key(t, ty).map_err(|e| format!("{who}: {e}"))?;
            }
            if !commands.insert(topics.command.clone()) {
                return Err(format!(
                    "{who}: command topic {} is another robot's",
                    topics.command
                ));
            }
            if let Some(f) = &r.frame {
                f.check().map_err(|e| format!("{who}: {e}"))?;
            }
            r.drive.check().map_err(|e| format!("{who}: {e}"))?;
            r.limits.check().map_err(|e| format!("{who}: {e}"))?;
            let drive_ok = matches!(
                (r.drive, r.command.kind),
                (Drive::Ackermann { .. }, CommandType::AckermannDriveStamped)
                    | (
                        Drive::Differential { .. },
                        CommandType::Twist | CommandType::TwistStamped
                    )
            );
            if !drive_ok {
                return Err(format!(
                    "{who}: a {:?} drive is not commanded with {:?} (Twist or TwistStamped for differential, AckermannDriveStamped for Ackermann)",
                    r.drive, r.command.kind
                ));
            }
            for (what, v) in [
                ("v_max", r.v_max),
                ("motion_hz", r.motion_hz),
                ("speed_filter_s", r.speed_filter_s),
                ("run_up", r.run_up),
                ("drive_lag", r.drive_lag),
            ] {
                if !(v > 0.0 && v.is_finite()) {
                    return Err(format!("{who}: {what} must be a positive number"));
                }
            }
        }
        if let Some(e) = &self.estop {
            ros2::check_fully_qualified(e).map_err(|e| format!("estop: {e}"))?;
        }
        if let Some(t) = self.start_timeout {
            if !(t > 0.0 && t.is_finite()) {
                return Err(format!(
                    "start_timeout = {t}: must be a positive number of seconds"
                ));
            }
        }
        Ok(())
    }

    /// The robot of vehicle `v`.
    pub fn robot(&self, v: u32) -> Option<&RobotSpec> {
        self.robots.iter().find(|r| r.vehicle == v)
    }

    /// The vehicles the robots are, in order.
    pub fn vehicles(&self) -> Vec<u32> {
        let mut v: Vec<u32> = self.robots.iter().map(|r| r.vehicle).collect();
        v.sort_unstable();
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LAB: &str = mergebed_common::testing::LAB_ROBOTS;

    #[test]
    fn the_shipped_lab_file_parses_and_matches_lab_5() {
        let f = RobotsFile::from_toml(LAB).unwrap();
        assert_eq!(f.vehicles(), vec![3]);
        let r = f.robot(3).unwrap();
        let t = r.topics().unwrap();
        assert_eq!(t.pose, "/vrpn_mocap/limo3/pose");
        assert_eq!(t.command, "/limo3/cmd_vel");
        assert_eq!(
            f.transport
                .transport()
                .key(&t.command, &ros2::TWIST)
                .unwrap(),
            "limo3/cmd_vel"
        );
        // lab-5-robots.toml's merging point, with the exit the file gives.
        crate::track::Track::new(&f.track, 3.04, 1.0).unwrap();
        assert!(f.fake.is_some());
    }

    /// A robot behind a bridge started with `--namespace /limo3`: its DDS topics are
    /// `/cmd_vel` and `/vrpn_mocap/limo3/pose`, and its keys the bridge's namespace then those.
    /// (Before the rule was put right, this file was refused: the pose topic was "not under the
    /// bridge's namespace".)
    #[test]
    fn a_bridge_namespace_goes_in_front_of_every_key() {
        let text = LAB
            .replacen(
                "bridge_namespace = \"/\"",
                "bridge_namespace = \"/limo3\"",
                1,
            )
            .replacen("\nnamespace = \"/limo3\"\n", "\nnamespace = \"/\"\n", 1);
        let f = RobotsFile::from_toml(&text).unwrap();
        let t = f.robot(3).unwrap().topics().unwrap();
        assert_eq!(t.command, "/cmd_vel");
        let transport = f.transport.transport();
        assert_eq!(
            transport.key(&t.command, &ros2::TWIST).unwrap(),
            "limo3/cmd_vel"
        );
        assert_eq!(
            transport.key(&t.pose, &ros2::POSE_STAMPED).unwrap(),
            "limo3/vrpn_mocap/limo3/pose"
        );
        let e = RobotsFile::from_toml(&text.replacen(
            "bridge_namespace = \"/limo3\"",
            "bridge_namespace = \"limo3\"",
            1,
        ))
        .unwrap_err();
        assert!(e.contains("must start with `/`"), "{e}");
    }

    #[test]
    fn wrong_files_are_named() {
        let bad = |from: &str, to: &str| {
            assert!(LAB.contains(from), "{from}");
            RobotsFile::from_toml(&LAB.replacen(from, to, 1)).unwrap_err()
        };
        let e = bad("motion_hz = 150.0", "motion_hz = 150.0\nspeed = 3");
        assert!(e.contains("unknown field `speed`"), "{e}");
        let e = bad("vehicle = 3", "vehicle = 0");
        assert!(e.contains("vehicle ids start at 1"), "{e}");
        let e = bad("type = \"Twist\"", "type = \"AckermannDriveStamped\"");
        assert!(e.contains("is not commanded with"), "{e}");
        let e = bad("motion_hz = 150.0", "motion_hz = 0.0");
        assert!(e.contains("motion_hz"), "{e}");
        let e = bad("namespace = \"/limo3\"", "namespace = \"limo3\"");
        assert!(e.contains("must start with `/`"), "{e}");
        let e = bad(
            "estop = \"/estop\"",
            "estop = \"/estop\"\nstart_timeout = -1.0",
        );
        assert!(e.contains("start_timeout = -1"), "{e}");
    }
}
