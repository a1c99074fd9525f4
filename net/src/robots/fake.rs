//! `mergebed fake-robots`: the robots of a robots file, simulated on the ROS 2 side over the
//! same keys and types a lab's robots use, so that the bridge under test (`mergebed robots`) is
//! the one a lab runs.
//!
//! Each robot ([`FakeRobot`]) starts at rest where its bridge expects it (its run-up distance
//! behind its road's origin), takes the bridge's drive commands with its input delay and its
//! driver's own command timeout, and is seen by motion capture (PoseStamped in the mocap frame,
//! the file's axes and unit) at its rate with noise, dropouts and latency, and by odometry when
//! the robot has it. Faults on purpose: `--blackout` silences a robot's motion capture for a
//! while, `--estop-after` fires the e-stop topic. A robot parked past the merging point (told
//! to stand, standing) for [`CARRY_BACK_S`] has finished its run: it is carried back to its
//! start, as a person does between runs (so `mergebed run --mode both` runs twice). One that
//! stopped before it stays where it is. At the end it writes what happened to each
//! robot (`--summary`).

use super::ros::{unix_now, RosNode, RosPublisher};
use crate::NetArgs;
use mergebed_common::arrivals::{self, Arrival};
use mergebed_common::model::Model;
use mergebed_common::scenario::Scenario;
use mergebed_robots::bridge::RunUp;
use mergebed_robots::command;
use mergebed_robots::config::{FakeSpec, RobotsFile};
use mergebed_robots::fake::{FakeRobot, Frame, State};

use mergebed_robots::msgs::{Header, Odometry, Time};
use mergebed_robots::ros2::{self, Reliability};
use mergebed_robots::track::{RoadName, Track};
use serde::Serialize;
use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// `mergebed fake-robots`'s arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct FakeRobotsArgs {
    /// The robots file (its `[fake]` part says what to simulate).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// The scenario the robots will run (their start positions come from its arrivals).
    #[arg(long, value_name = "FILE")]
    pub scenario: PathBuf,
    /// Override any scenario field (repeatable), as for the run.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Stop after this many seconds (default: at Ctrl-C or SIGTERM).
    #[arg(long, value_parser = crate::args::seconds)]
    pub duration: Option<f64>,
    /// Silence robot NAME's motion capture for FOR seconds, AFTER seconds after it first moves
    /// (NAME:AFTER:FOR; repeatable).
    #[arg(long = "blackout", value_name = "NAME:AFTER:FOR", value_parser = blackout)]
    pub blackouts: Vec<Blackout>,
    /// Publish on the file's e-stop topic this many seconds after the first robot moves.
    #[arg(long, value_name = "S", value_parser = crate::args::seconds)]
    pub estop_after: Option<f64>,
    /// Write what happened to each robot into this JSON file at the end.
    #[arg(long, value_name = "FILE")]
    pub summary: Option<PathBuf>,
    /// The robots' Zenoh network: by default listen on the file's `[zenoh] connect` endpoints,
    /// where the bridge connects.
    #[command(flatten)]
    pub net: NetArgs,
}

/// A motion-capture blackout ([`FakeRobotsArgs::blackouts`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Blackout {
    pub robot: String,
    pub after: f64,
    pub duration: f64,
}

fn blackout(text: &str) -> Result<Blackout, String> {
    let parts: Vec<&str> = text.split(':').collect();
    let [robot, after, duration] = parts[..] else {
        return Err(format!(
            "`{text}`: expected NAME:AFTER:FOR, e.g. limo3:1.0:1.0"
        ));
    };
    let num = |s: &str, what: &str| -> Result<f64, String> {
        s.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite() && *v >= 0.0)
            .ok_or_else(|| format!("`{text}`: {what} `{s}` is not a number of seconds"))
    };
    Ok(Blackout {
        robot: robot.to_string(),
        after: num(after, "AFTER")?,
        duration: num(duration, "FOR")?,
    })
}

/// How long a robot parked past the merging point stands before it is carried back to its
/// start, s.
pub const CARRY_BACK_S: f64 = 2.0;

/// What happened to one robot (`--summary`).
#[derive(Debug, Clone, Serialize)]
pub struct FakeSummary {
    pub name: String,
    pub vehicle: u32,
    pub commands: u64,
    pub poses: u64,
    /// When it first moved, and its top speed, m/s.
    pub first_moved: Option<f64>,
    pub v_max: f64,
    /// Its state at the end, in the track's plane.
    pub x: f64,
    pub y: f64,
    pub v: f64,
    /// Its driver's own command timeout stopped it (no command for longer than the limit).
    pub timed_out: bool,
    /// Seconds without a command at the end, and the speed the last one asked for, m/s.
    pub silent_s: Option<f64>,
    pub last_command_speed: Option<f64>,
    /// Times it was carried back to its start after a run.
    pub carried_back: u32,
}

struct Sim {
    robot: FakeRobot,
    name: String,
    vehicle: u32,
    /// Frames captured, waiting for their publication time.
    queue: VecDeque<Frame>,
    commands: u64,
    last_command_speed: Option<f64>,
    poses: u64,
    first_moved: Option<f64>,
    v_max: f64,
    blackout: Option<(f64, f64)>,
    /// Where it starts, and how to make it again (body, sensors, seed).
    start: State,
    make: (
        mergebed_robots::fake::Body,
        mergebed_robots::fake::Sensors,
        u64,
    ),
    road: RoadName,
    /// Since when it has been parked past the merging point.
    parked_since: Option<f64>,
    carried_back: u32,
}

impl Sim {
    /// Carries a robot back to its start once it has been parked past the merging point (told
    /// to stand, standing) for [`CARRY_BACK_S`]: a fresh robot of the next seed, with nothing
    /// pending (the counts of the summary go on over every run).
    fn carry_back_if_done(&mut self, now: f64, track: &Track) {
        let st = self.robot.state();
        let told_to_stand = self.last_command_speed.is_some_and(|v| v == 0.0);
        let along = track.road(self.road).project([st.x, st.y], None, 0.0).s;
        let parked =
            self.first_moved.is_some() && st.v == 0.0 && told_to_stand && along > track.merge;
        if !parked {
            self.parked_since = None;
            return;
        }
        let since = *self.parked_since.get_or_insert(now);
        if now - since >= CARRY_BACK_S {
            self.carried_back += 1;
            let (body, sensors, seed) = self.make;
            self.robot = FakeRobot::new(
                body,
                sensors,
                self.start,
                seed + u64::from(self.carried_back),
            );
            self.queue.clear();
            self.first_moved = None;
            self.parked_since = None;
        }
    }
}

/// `mergebed fake-robots`, in phases: the scenario and the robots file ([`read`]), the fakes on
/// the robots' network ([`Fakes::open`]), the loop that steps them on the wall clock and
/// publishes what their sensors give ([`Fakes::step`], [`Fakes::publish`]), and the summary.
pub async fn fake_robots(args: FakeRobotsArgs) -> Result<(), String> {
    let (file, track, schedule) = read(&args)?;
    let Some(fake) = file.fake.clone() else {
        return Err(format!(
            "{}: no [fake] part: it says what `mergebed fake-robots` simulates",
            args.config.display()
        ));
    };
    for b in &args.blackouts {
        if !file.robots.iter().any(|r| r.name == b.robot) {
            return Err(format!(
                "--blackout: no robot named `{}` in the file",
                b.robot
            ));
        }
    }
    let net = if args.net.listen.is_empty() && args.net.connect.is_empty() {
        NetArgs {
            listen: file.zenoh.connect.clone(),
            ..args.net.clone()
        }
    } else {
        args.net.clone()
    };
    let fakes = Fakes::open(&args, &file, &track, &schedule, &fake, &net).await?;
    if args.estop_after.is_some() && fakes.estop.is_none() {
        return Err("--estop-after: the robots file names no estop topic".into());
    }
    eprintln!(
        "fake robots: {} robot(s) on the robots' Zenoh network ({})",
        file.robots.len(),
        if net.listen.is_empty() {
            format!("connecting to {}", net.connect.join(", "))
        } else {
            format!("listening on {}", net.listen.join(", "))
        }
    );

    let started = unix_now();
    let end = args.duration.map(|d| started + d);
    let mut last = started;
    let mut step = tokio::time::interval(Duration::from_secs_f64(fake.step_s));
    step.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut next_odometry = started;
    let mut estop_sent = false;
    let stop = crate::shutdown_signal();
    tokio::pin!(stop);
    loop {
        tokio::select! {
            _ = step.tick() => {}
            _ = &mut stop => break,
        }
        let now = unix_now();
        if end.is_some_and(|e| now >= e) {
            break;
        }
        let odometry_due = now >= next_odometry;
        let seen = fakes.step(&track, last, now, odometry_due);
        if odometry_due {
            next_odometry = now + 0.02;
        }
        last = now;
        fakes.publish(&file, now, &seen).await;
        if let (Some(after), Some(moved), Some(p), false) =
            (args.estop_after, seen.first_moved, &fakes.estop, estop_sent)
        {
            if now >= moved + after {
                // std_msgs/msg/Empty: one byte of padding member after the header.
                let _ = p.put(vec![0, 1, 0, 0, 0]).await;
                estop_sent = true;
                eprintln!("fake robots: e-stop published");
            }
        }
    }
    let summaries = fakes.summaries(started, unix_now());
    if let Some(path) = &args.summary {
        let json = serde_json::to_vec_pretty(&summaries).expect("summaries serialize");
        std::fs::write(path, json).map_err(|e| format!("{}: {e}", path.display()))?;
    }
    crate::close(&fakes.node.session).await;
    Ok(())
}

/// The scenario (with `--set`), the robots file checked against it, and its schedule.
fn read(args: &FakeRobotsArgs) -> Result<(RobotsFile, Track, Vec<Arrival>), String> {
    let text = std::fs::read_to_string(&args.scenario)
        .map_err(|e| format!("cannot read scenario file {}: {e}", args.scenario.display()))?;
    let scenario = Scenario::from_toml(&text)
        .and_then(|s| s.with_overrides(&args.set))
        .map_err(|e| format!("{}: {e}", args.scenario.display()))?;
    let model = Model::from_scenario(&scenario);
    let schedule = arrivals::schedule(&scenario);
    let (file, track) = super::load(&args.config, &model, &schedule)?;
    Ok((file, track, schedule))
}

/// The fake robots on the robots' network: each one's simulation (shared with its command
/// subscription), its pose and odometry publishers, and the e-stop publisher.
struct Fakes {
    node: RosNode,
    sims: Arc<Mutex<Vec<Sim>>>,
    pose_out: Vec<Arc<RosPublisher>>,
    odometry_out: Vec<Option<Arc<RosPublisher>>>,
    estop: Option<Arc<RosPublisher>>,
}

/// What one step of the fakes gave: the motion capture frames now published (by robot), the
/// odometry speeds due (by robot), and when the first robot first moved.
struct Seen {
    frames: Vec<(usize, Frame)>,
    odometry: Vec<(usize, f64)>,
    first_moved: Option<f64>,
}

impl Fakes {
    /// Each robot at rest where its bridge expects it (its run-up distance behind its road's
    /// origin), its topics declared as a robot behind zenoh-bridge-ros2dds shows them.
    async fn open(
        args: &FakeRobotsArgs,
        file: &RobotsFile,
        track: &Track,
        schedule: &[Arrival],
        fake: &FakeSpec,
        net: &NetArgs,
    ) -> Result<Fakes, String> {
        let mut node =
            RosNode::open(&file.zenoh, net, file.transport.transport(), "fake_robots").await?;
        let mut sims = Vec::new();
        let mut pose_out: Vec<Arc<RosPublisher>> = Vec::new();
        let mut odometry_out: Vec<Option<Arc<RosPublisher>>> = Vec::new();
        let shared: Arc<Mutex<Vec<Sim>>> = Arc::new(Mutex::new(Vec::new()));
        for (i, r) in file.robots.iter().enumerate() {
            let a = schedule
                .iter()
                .find(|a| a.vehicle == r.vehicle)
                .expect("load checked it");
            let road = RoadName::from(a.road);
            let behind = RunUp::to_arrive(a.t, a.v0, r.run_up).distance();
            let (p, heading) = track.road(road).at(-behind);
            let start = State {
                x: p[0],
                y: p[1],
                yaw: heading,
                v: 0.0,
                steer: 0.0,
            };
            let seed = fake.seed ^ (u64::from(r.vehicle) << 32);
            sims.push(Sim {
                robot: FakeRobot::new(fake.body, fake.sensors, start, seed),
                name: r.name.clone(),
                vehicle: r.vehicle,
                queue: VecDeque::new(),
                commands: 0,
                last_command_speed: None,
                poses: 0,
                first_moved: None,
                v_max: 0.0,
                blackout: args
                    .blackouts
                    .iter()
                    .find(|b| b.robot == r.name)
                    .map(|b| (b.after, b.duration)),
                start,
                make: (fake.body, fake.sensors, seed),
                road,
                parked_since: None,
                carried_back: 0,
            });
            let topics = r.topics()?;
            pose_out.push(
                node.publisher(&topics.pose, &ros2::POSE_STAMPED, r.pose.qos.reliability())
                    .await?,
            );
            odometry_out.push(match (&topics.odometry, &r.odometry) {
                (Some(t), Some(o)) => Some(
                    node.publisher(t, &ros2::ODOMETRY, o.qos.reliability())
                        .await?,
                ),
                _ => None,
            });
            let kind = r.command.kind;
            let s = shared.clone();
            node.subscribe(
                &topics.command,
                kind.msg_type(),
                r.command.qos.reliability(),
                move |bytes| {
                    // A driver drops what it cannot read, as a ROS node does.
                    if let Ok(cmd) = command::decode(kind, bytes) {
                        let mut s = s.lock().expect("robots lock");
                        let sim = &mut s[i];
                        sim.robot.command(unix_now(), cmd);
                        sim.commands += 1;
                        sim.last_command_speed = Some(cmd.speed);
                    }
                },
            )
            .await?;
            // As a robot behind a real zenoh-bridge-ros2dds shows it: the bridge's route token
            // for the command topic, which the run waits for before it starts.
            node.declare_bridge_route(&topics.command, kind.msg_type())
                .await?;
        }
        *shared.lock().expect("robots lock") = sims;
        let estop = match &file.estop {
            Some(t) => Some(
                node.publisher(t, &ros2::EMPTY, Reliability::Reliable)
                    .await?,
            ),
            None => None,
        };
        Ok(Fakes {
            node,
            sims: shared,
            pose_out,
            odometry_out,
            estop,
        })
    }

    /// Steps every robot from `last` to `now`: its motion, a carry back once its run is over,
    /// its motion capture (dark in a blackout) and, when `odometry_due`, its odometry.
    fn step(&self, track: &Track, last: f64, now: f64, odometry_due: bool) -> Seen {
        let mut frames: Vec<(usize, Frame)> = Vec::new();
        let mut odometry: Vec<(usize, f64)> = Vec::new();
        let mut s = self.sims.lock().expect("robots lock");
        for (i, sim) in s.iter_mut().enumerate() {
            sim.robot.step(last, now - last);
            sim.carry_back_if_done(now, track);
            let st = sim.robot.state();
            if st.v > 0.0 && sim.first_moved.is_none() {
                sim.first_moved = Some(now);
            }
            sim.v_max = sim.v_max.max(st.v);
            if let Some(f) = sim.robot.mocap(now) {
                let dark = match (sim.blackout, sim.first_moved) {
                    (Some((after, dur)), Some(m)) => now >= m + after && now < m + after + dur,
                    _ => false,
                };
                if !dark {
                    sim.queue.push_back(f);
                }
            }
            while sim.queue.front().is_some_and(|f| f.published <= now) {
                frames.push((i, sim.queue.pop_front().expect("front")));
                sim.poses += 1;
            }
            if odometry_due {
                odometry.push((i, sim.robot.odometry_speed()));
            }
        }
        let first_moved = s.iter().filter_map(|s| s.first_moved).reduce(f64::min);
        Seen {
            frames,
            odometry,
            first_moved,
        }
    }

    /// Publishes a step's frames (PoseStamped in each robot's mocap frame) and odometry.
    async fn publish(&self, file: &RobotsFile, now: f64, seen: &Seen) {
        for (i, f) in &seen.frames {
            let r = &file.robots[*i];
            let msg = f.pose_stamped(&r.frame_in(file));
            let _ = self.pose_out[*i]
                .put(mergebed_robots::cdr::encode(&msg))
                .await;
        }
        for (i, v) in &seen.odometry {
            if let Some(p) = &self.odometry_out[*i] {
                let mut msg = Odometry {
                    header: Header {
                        stamp: Time::from_secs(now),
                        frame_id: "odom".into(),
                    },
                    child_frame_id: "base_link".into(),
                    ..Odometry::default()
                };
                msg.twist.twist.linear.x = *v;
                let _ = p.put(mergebed_robots::cdr::encode(&msg)).await;
            }
        }
    }

    /// What happened to each robot (`--summary`), times from `started`.
    fn summaries(&self, started: f64, now: f64) -> Vec<FakeSummary> {
        self.sims
            .lock()
            .expect("robots lock")
            .iter()
            .map(|s| {
                let st = s.robot.state();
                FakeSummary {
                    name: s.name.clone(),
                    vehicle: s.vehicle,
                    commands: s.commands,
                    poses: s.poses,
                    first_moved: s.first_moved.map(|t| t - started),
                    v_max: s.v_max,
                    x: st.x,
                    y: st.y,
                    v: st.v,
                    timed_out: s.robot.timed_out(now),
                    silent_s: s.robot.silent_for(now),
                    last_command_speed: s.last_command_speed,
                    carried_back: s.carried_back,
                }
            })
            .collect()
    }
}
