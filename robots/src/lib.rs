//! ROS 2 robots as bodies of a mergebed plant, without a ROS installation.
//!
//! A lab's robots speak ROS 2: poses come from motion capture as `geometry_msgs/PoseStamped`,
//! speeds (optionally) as `nav_msgs/Odometry`, and the robots take `geometry_msgs/Twist`,
//! `TwistStamped` or `ackermann_msgs/AckermannDriveStamped`. This crate holds what a mergebed
//! process needs to talk to them over Zenoh, as pure code:
//!
//! - [`msgs`]: those messages, with their ROS field names;
//! - [`cdr`]: their wire form (the 4-byte encapsulation header, then little-endian CDR);
//! - [`ros2`]: the Zenoh key of a topic for zenoh-bridge-ros2dds and for rmw_zenoh, type names
//!   and RIHS01 hashes, rmw_zenoh's attachment and graph tokens;
//! - [`frame`]: a mocap pose in the track's plane (axes, unit, yaw offset);
//! - [`track`]: the roads as line and arc segments, and a pose's projection onto its road;
//! - [`estimate`]: speed from poses, and the localization's real noise;
//! - [`lowlevel`]: the speed set-point from the controller's u, and lane keeping;
//! - [`bridge`]: one robot as its bridge drives it (localization, run-up, low level, figures);
//! - [`guard`]: the bridge's safety rules (watchdog, stale pose, off track, e-stop);
//! - [`fake`]: a simulated robot with its motion capture and odometry (`mergebed fake-robots`);
//! - [`config`]: the robots file.
//!
//! Checked against golden bytes and type hashes from an independent implementation (PyPI's
//! `rosbags`, `scripts/ros2_golden.py`) and against rmw_zenoh's documented key expressions; not
//! against a running ROS 2 system (none can be installed where mergebed is built). See
//! docs/ros2.md.

pub mod bridge;
pub mod cdr;
pub mod command;
pub mod config;
pub mod estimate;
pub mod fake;
pub mod frame;
pub mod guard;
pub mod lowlevel;
pub mod msgs;
pub mod ros2;
pub mod track;
