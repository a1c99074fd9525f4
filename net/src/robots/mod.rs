//! `mergebed robots`: a plant whose bodies are ROS 2 robots.
//!
//! On the run's side it is a plant process like any other (the same [`Plant`] role and the
//! same [`crate::roles`] loop: measurements, localization frames, liveliness, lost vehicles,
//! figures). Its bodies are not integrated: each tick takes every robot's latest localization
//! from its bridge ([`RobotBridge`]), and the bridge's motion loop turns the command in force into
//! a speed set-point and a turn for the robot. On the robots' side it is a ROS 2 node over
//! Zenoh ([`ros`]): poses (and odometry) in, drive commands out, an e-stop topic.
//!
//! Zero velocity on every way out: the end of the run, an error, Ctrl-C or SIGTERM (the loop
//! ends and the robots are stopped before the figures are written), a panic (a drop guard).
//! A SIGKILL leaves the robots to their own drivers' command timeouts.

use crate::roles::{self, Lead, PlantArgs};
pub mod fake;
pub mod ros;

use crate::NetArgs;
use mergebed_common::arrivals::Arrival;
use mergebed_common::model::Model;
use mergebed_common::role::{Now, Observation, Role};
use mergebed_plant::{Drive, Fix, Plant, PlantFigures};
use mergebed_protocol::wire::Message;
use mergebed_protocol::{Mode, Rejection, VehicleId};
use mergebed_robots::bridge::{Order, RobotBridge, RobotSetup, RunUp};
use mergebed_robots::command;
use mergebed_robots::config::{RobotSpec, RobotsFile};
use mergebed_robots::lowlevel::DriveCommand;
use mergebed_robots::msgs::{Odometry, PoseStamped};
use mergebed_robots::ros2;
use mergebed_robots::track::{RoadName, Track};
use ros::{unix_now, RosNode, RosPublisher};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// `mergebed robots`'s arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct RobotsArgs {
    /// The robots file: the robots' Zenoh network, the track, each robot's topics and limits.
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// Connect to the robots' Zenoh network here instead of the file's `[zenoh]` (repeatable).
    #[arg(long = "ros-connect", value_name = "ENDPOINT")]
    pub ros_connect: Vec<String>,
    /// Listen for the robots' Zenoh network here instead of the file's `[zenoh]` (repeatable).
    #[arg(long = "ros-listen", value_name = "ENDPOINT")]
    pub ros_listen: Vec<String>,
    #[command(flatten)]
    pub plant: PlantArgs,
}

/// How many zero-velocity commands go to each robot on the way out (one may be lost).
const LAST_STOPS: usize = 3;

/// The bridges of every robot, shared by the plant's tick, the motion loops and the ROS 2
/// subscriptions (each holds the lock only to update or read).
pub(crate) struct Bridges {
    track: Track,
    robots: BTreeMap<VehicleId, Robot>,
}

struct Robot {
    bridge: RobotBridge,
    order: Order,
    /// Its command topic, and the types of subscribers of it that take another type.
    command_topic: String,
    command_key: String,
    other_types: Vec<String>,
}

/// Reads and checks a robots file against the scenario: every robot is a vehicle of the
/// scenario, on the road its vehicle arrives on; the track reaches the scenario's merging point
/// on both roads, and on past it far enough to stop.
pub fn load(
    path: &std::path::Path,
    model: &Model,
    schedule: &[Arrival],
) -> Result<(RobotsFile, Track), String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read the robots file {}: {e}", path.display()))?;
    let file = RobotsFile::from_toml(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let track = Track::new(&file.track, model.length, braking_distance(model))
        .map_err(|e| format!("{}: {e}", path.display()))?;
    for r in &file.robots {
        if !schedule.iter().any(|a| a.vehicle == r.vehicle) {
            return Err(format!(
                "{}: robot {} is vehicle {}, but the scenario has vehicles 1..={}",
                path.display(),
                r.name,
                r.vehicle,
                schedule.len()
            ));
        }
    }
    Ok((file, track))
}

/// How far a robot at the scenario's top speed needs to stop at its braking bound, with a margin
/// for the drive's lag: the track must go on this far past the merging point.
fn braking_distance(model: &Model) -> f64 {
    let v = model.v_max;
    v * v / (2.0 * model.u_min.abs().max(1e-3)) + 0.1
}

/// The bridge of robot `spec`, vehicle of arrival `a`, under a controller of `mode`.
fn bridge_of(
    file: &RobotsFile,
    spec: &RobotSpec,
    a: &Arrival,
    model: &Model,
    mode: Mode,
) -> RobotBridge {
    let road = RoadName::from(a.road);
    let mut setup = RobotSetup::of(file, spec, road, model.v_min, model.v_max, model.u_min);
    // An event-triggered vehicle decides when its measured state leaves the box of half-width
    // s around its last decision's; the guard box adds the noise and one sensing period, and
    // the noise once more covers the gap between its measurement and the bridge's estimate.
    setup.decision_box = (mode == Mode::Event).then(|| {
        let g = model.guard_box();
        (g.x + model.noise.x, g.v + model.noise.v)
    });
    RobotBridge::new(setup)
}

/// How long before the run's t = 0 the robots must start rolling: the longest run-up that would
/// otherwise begin before it.
pub fn lead_s(file: &RobotsFile, schedule: &[Arrival]) -> f64 {
    file.robots
        .iter()
        .filter_map(|r| {
            let a = schedule.iter().find(|a| a.vehicle == r.vehicle)?;
            Some(-RunUp::to_arrive(a.t, a.v0, r.run_up).start)
        })
        .fold(0.0, f64::max)
}

/// The plant role with robots for bodies: every call goes to the one [`Plant`], with the
/// robots' localizations handed in before a tick and their orders read out after every call.
pub struct RobotPlant {
    plant: Plant,
    bridges: Arc<Mutex<Bridges>>,
    /// Per robot, the capture time of the last pose handed out as an observation.
    shown: BTreeMap<VehicleId, f64>,
}

impl RobotPlant {
    fn lock(&self) -> std::sync::MutexGuard<'_, Bridges> {
        self.bridges.lock().expect("bridges lock")
    }

    /// Before a tick: the plant takes each robot's latest fix, and learns of robots whose
    /// guard stopped them.
    fn localize(&mut self) {
        let now = unix_now();
        let bridges = self.bridges.clone();
        let mut b = bridges.lock().expect("bridges lock");
        for (v, r) in b.robots.iter_mut() {
            if !r.bridge.may_drive() {
                self.plant.robot_stopped(*v);
            }
            if let Some(l) = r.bridge.localized(now) {
                self.plant.fix_robot(*v, Fix { x: l.x, v: l.v });
            }
        }
    }

    /// After a call: what each robot is to do now.
    fn orders(&mut self) {
        let bridges = self.bridges.clone();
        let mut b = bridges.lock().expect("bridges lock");
        for (v, r) in b.robots.iter_mut() {
            r.order = match self.plant.drive_of(*v) {
                Drive::Waiting => Order::Wait,
                Drive::Control(u) => Order::Control(u),
                Drive::Cruise => Order::Cruise,
                Drive::Park => Order::Park,
            };
        }
    }
}

impl Role for RobotPlant {
    type Figures = PlantFigures;

    fn start(&mut self, now: Now) -> Vec<Message> {
        self.localize();
        let out = self.plant.start(now);
        self.orders();
        out
    }

    fn handle(&mut self, message: &Message, now: Now) -> Result<Vec<Message>, Rejection> {
        if let Message::Command(c) = message {
            if let Some(r) = self.lock().robots.get_mut(&c.vehicle) {
                r.bridge.on_command(unix_now());
            }
        }
        let out = self.plant.handle(message, now);
        self.orders();
        out
    }

    fn on_tick(&mut self, now: Now) -> Vec<Message> {
        self.localize();
        let out = self.plant.on_tick(now);
        self.orders();
        out
    }

    /// A robot whose controller goes away before its crossing is stopped; after it, its
    /// vehicle process leaving is the normal end.
    fn peer_lost(&mut self, vehicle: VehicleId) -> Vec<Message> {
        let needed = matches!(
            self.plant.drive_of(vehicle),
            Drive::Waiting | Drive::Control(_)
        );
        let robot = match self.lock().robots.get_mut(&vehicle) {
            Some(r) if needed => {
                r.bridge.controller_lost(unix_now());
                true
            }
            _ => false,
        };
        if robot {
            self.plant.robot_stopped(vehicle);
        }
        let out = self.plant.peer_lost(vehicle);
        self.orders();
        out
    }

    fn peer_back(&mut self, vehicle: VehicleId) -> Vec<Message> {
        self.plant.peer_back(vehicle)
    }

    fn on_idle(&mut self) -> Vec<Message> {
        self.plant.on_idle()
    }

    fn is_done(&self) -> bool {
        self.plant.is_done()
    }

    /// The plant's truth, and each robot's pose on the track when it has a new one.
    fn observations(&mut self) -> Vec<Observation> {
        let mut out = self.plant.observations();
        let b = self.bridges.lock().expect("bridges lock");
        for (v, r) in &b.robots {
            let Some((t, at)) = r.bridge.on_track() else {
                continue;
            };
            if self.shown.get(v).is_some_and(|s| *s >= t) {
                continue;
            }
            self.shown.insert(*v, t);
            out.push(Observation::Robot {
                vehicle: *v,
                t,
                road: at.road.into(),
                x: at.x,
                lateral: at.lateral,
                heading_error: at.heading_error,
            });
        }
        out
    }

    /// The plant's figures with the robots'. A run that did not finish was stopped (Ctrl-C,
    /// SIGTERM, or the launcher's timeout): every robot still driven is e-stopped first.
    fn figures(&mut self) -> PlantFigures {
        let finished = self.plant.is_done();
        let mut f = self.plant.figures();
        let now = unix_now();
        let mut b = self.lock();
        for r in b.robots.values_mut() {
            if !finished {
                r.bridge
                    .estop(now, "the bridge was stopped before the run ended");
            }
            r.order = Order::Park;
        }
        f.robots = b.robots.values().map(|r| r.bridge.figures()).collect();
        f
    }
}

/// Each robot's command publisher and message type.
struct Outlet {
    vehicle: VehicleId,
    publisher: Arc<RosPublisher>,
    kind: mergebed_robots::config::CommandType,
    frame_id: String,
    motion_hz: f64,
}

impl Outlet {
    fn stop_sample(&self) -> Vec<u8> {
        command::encode(self.kind, &self.frame_id, unix_now(), DriveCommand::STOP)
    }
}

/// Stops every robot when dropped (a panic unwinding through the driver).
struct StopOnDrop(Vec<Arc<RosPublisher>>, Vec<Vec<u8>>);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        for (p, s) in self.0.iter().zip(&self.1) {
            p.put_now(s.clone());
        }
    }
}

/// Which way the robots' graph is reached, for what a refusal tells to check.
#[derive(Clone, Copy)]
enum Via {
    Bridge,
    RmwZenoh,
}

impl Via {
    fn what_to_check(self) -> &'static str {
        match self {
            Via::Bridge => {
                "zenoh-bridge-ros2dds routes a topic to DDS only once it has discovered a reader \
                 of it, and only for ROS 2 nodes announced on ros_discovery_info (a Humble robot \
                 needs ROS_DISTRO=humble in the bridge's environment); on the robot, `ros2 topic \
                 info -v` the topic should show the driver's subscription, and the robots \
                 file's bridge_namespace must be the bridge's --namespace"
            }
            Via::RmwZenoh => {
                "under rmw_zenoh its subscription must be in the graph (`ros2 topic info -v` the \
                 topic), on the robots file's domain, with the type mergebed sends"
            }
        }
    }
}

/// What a robot whose command topic has no known subscriber lacks.
fn no_subscriber(r: &Robot) -> String {
    let mut why = format!(
        "no subscriber of robot {}'s command topic {} (Zenoh key {})",
        r.bridge.setup().name,
        r.command_topic,
        r.command_key
    );
    if !r.other_types.is_empty() {
        why.push_str(&format!(
            " of the type it is sent (there are subscribers of {})",
            r.other_types.join(", ")
        ));
    }
    why
}

/// `mergebed robots`, in phases: the robots' bridges beside the plant ([`bridges_of`]), the
/// robots' ROS 2 node with every topic wired ([`open_node`]), a motion loop per robot
/// ([`motion_loops`]), the lead-in that holds the run's start until every robot is routed and in
/// place ([`lead_in`]), then the plant's loop; zero velocity on every way out.
pub async fn robots(args: RobotsArgs) -> Result<(), crate::Error> {
    let p = &args.plant;
    if p.role.clock.is_lockstep() {
        return Err(
            "--clock lockstep: robots move on the wall clock; a robot plant runs --clock realtime"
                .into(),
        );
    }
    if p.role.speed != 1.0 {
        return Err(format!(
            "--speed {}: robots move in real time; a robot plant runs at --speed 1",
            p.role.speed
        )
        .into());
    }
    let (prepared, mut cast, owned) = roles::prepare_plant(&p.role, p.id, &p.vehicles)?;
    let model = prepared.spec.model().clone();
    let (file, track) = load(&args.config, &model, prepared.spec.schedule())?;
    let bridges = bridges_of(&args, &file, track, &owned, &model, &mut cast.role)?;
    let (node, outlets) = open_node(&args, &file, &bridges).await?;
    let _guard = StopOnDrop(
        outlets.iter().map(|o| o.publisher.clone()).collect(),
        outlets.iter().map(Outlet::stop_sample).collect(),
    );
    say_where_they_wait(&file, &owned, &bridges);
    let running = Arc::new(std::sync::atomic::AtomicBool::new(true));
    let loops = motion_loops(&outlets, &bridges, &running);
    let lead = lead_in(&file, &owned, &bridges, p.role.start_timeout);
    let cast = cast.map(|plant| RobotPlant {
        plant,
        bridges: bridges.clone(),
        shown: BTreeMap::new(),
    });
    let result = roles::serve_robot_plant(p.role.clone(), prepared, cast, lead).await;

    // Zero velocity, whatever happened.
    running.store(false, std::sync::atomic::Ordering::Relaxed);
    for l in &loops {
        l.abort();
    }
    for _ in 0..LAST_STOPS {
        for o in &outlets {
            let _ = o.publisher.put(o.stop_sample()).await;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    crate::close(&node.session).await;
    result
}

/// Every robot of the file as a body of `plant` and a bridge: each must be a vehicle this plant
/// owns; it retires where its road (or the scenario's exit) ends, short of its stopping distance.
fn bridges_of(
    args: &RobotsArgs,
    file: &RobotsFile,
    track: Track,
    owned: &[Arrival],
    model: &Model,
    plant: &mut Plant,
) -> Result<Arc<Mutex<Bridges>>, String> {
    let owned_ids: Vec<VehicleId> = owned.iter().map(|a| a.vehicle).collect();
    let mut robots = BTreeMap::new();
    for r in &file.robots {
        let Some(a) = owned.iter().find(|a| a.vehicle == r.vehicle) else {
            return Err(format!(
                "{}: robot {} is vehicle {}, which this plant does not own (it owns {owned_ids:?}: \
                 give --vehicles)",
                args.config.display(),
                r.name,
                r.vehicle
            ));
        };
        let road = track.road(RoadName::from(a.road));
        let retire_at =
            (model.length + model.exit_length).min(road.length() - braking_distance(model));
        plant.add_robot(r.vehicle, retire_at)?;
        let command_topic = r.topics()?.command;
        let command_key = file
            .transport
            .transport()
            .key(&command_topic, r.command.kind.msg_type())
            .map_err(|e| format!("robot {}: {e}", r.name))?;
        robots.insert(
            r.vehicle,
            Robot {
                bridge: bridge_of(file, r, a, model, args.plant.role.mode),
                order: Order::Wait,
                command_topic,
                command_key,
                other_types: Vec::new(),
            },
        );
    }
    Ok(Arc::new(Mutex::new(Bridges { track, robots })))
}

/// The robots' side: a ROS 2 node on the robots' Zenoh network, each robot's pose (and
/// odometry) into its bridge, a watch on who subscribes to its command topic, its command
/// publisher, and the e-stop topic.
async fn open_node(
    args: &RobotsArgs,
    file: &RobotsFile,
    bridges: &Arc<Mutex<Bridges>>,
) -> Result<(RosNode, Vec<Outlet>), String> {
    let overrides = NetArgs {
        connect: args.ros_connect.clone(),
        listen: args.ros_listen.clone(),
        ..NetArgs::default()
    };
    let node_name = format!("mergebed_robots_{}", args.plant.id);
    let mut node = RosNode::open(
        &file.zenoh,
        &overrides,
        file.transport.transport(),
        &node_name,
    )
    .await?;
    let mut outlets = Vec::new();
    for r in &file.robots {
        let topics = r.topics()?;
        let v = r.vehicle;
        let b = bridges.clone();
        node.subscribe(
            &topics.pose,
            &ros2::POSE_STAMPED,
            r.pose.qos.reliability(),
            move |bytes| {
                let Ok(pose) = mergebed_robots::cdr::decode::<PoseStamped>(bytes) else {
                    return;
                };
                let mut b = b.lock().expect("bridges lock");
                let Bridges { track, robots } = &mut *b;
                if let Some(r) = robots.get_mut(&v) {
                    r.bridge.on_pose(unix_now(), &pose, track);
                }
            },
        )
        .await?;
        if let (Some(odom), Some(o)) = (&topics.odometry, &r.odometry) {
            let b = bridges.clone();
            node.subscribe(odom, &ros2::ODOMETRY, o.qos.reliability(), move |bytes| {
                if let Ok(odometry) = mergebed_robots::cdr::decode::<Odometry>(bytes) {
                    if let Some(r) = b.lock().expect("bridges lock").robots.get_mut(&v) {
                        r.bridge.on_odometry(&odometry);
                    }
                }
            })
            .await?;
        }
        let publisher = node
            .publisher(
                &topics.command,
                r.command.kind.msg_type(),
                r.command.qos.reliability(),
            )
            .await?;
        // Whether anything drives the robot from this topic: the bridge's route token (or
        // the rmw_zenoh graph's subscription token), watched for the whole run. The run starts
        // only once it is there; commands sent without it are counted.
        let b = bridges.clone();
        node.watch_subscribers(&topics.command, r.command.kind.msg_type(), move |subs| {
            if let Some(r) = b.lock().expect("bridges lock").robots.get_mut(&v) {
                let (was, now) = (r.bridge.command_subscriber(), subs.matching > 0);
                r.bridge.set_command_subscriber(now);
                r.other_types = subs.other_types;
                // Losing it mid-run is news (the driver or the bridge went away); its coming is
                // what the start waits for.
                if was && !now {
                    eprintln!(
                        "robots: {}: its command topic {} has no subscriber any more: its commands reach nobody (counted in the report)",
                        r.bridge.setup().name,
                        r.command_topic
                    );
                } else if !was && now {
                    eprintln!(
                        "robots: {}: its command topic {} has a subscriber",
                        r.bridge.setup().name,
                        r.command_topic
                    );
                }
            }
        })
        .await?;
        outlets.push(Outlet {
            vehicle: v,
            publisher,
            kind: r.command.kind,
            frame_id: r.command.frame_id.clone(),
            motion_hz: r.motion_hz,
        });
    }
    if let Some(topic) = &file.estop {
        let b = bridges.clone();
        let source = format!("e-stop topic {topic}");
        node.subscribe(
            topic,
            &ros2::EMPTY,
            ros2::Reliability::Reliable,
            move |_| {
                let now = unix_now();
                for r in b.lock().expect("bridges lock").robots.values_mut() {
                    r.bridge.estop(now, &source);
                }
            },
        )
        .await?;
    }
    Ok((node, outlets))
}

/// Tells the user where each robot must wait, and how it will run up.
fn say_where_they_wait(file: &RobotsFile, owned: &[Arrival], bridges: &Mutex<Bridges>) {
    let b = bridges.lock().expect("bridges lock");
    for r in &file.robots {
        let Some(a) = owned.iter().find(|a| a.vehicle == r.vehicle) else {
            continue;
        };
        let run_up = RunUp::to_arrive(a.t, a.v0, r.run_up);
        let (start, heading) = b.track.road(RoadName::from(a.road)).at(0.0);
        eprintln!(
            "robot {} (vehicle {}): waits {:.2} m behind its road's origin ({:.3}, {:.3}), heading {:.1} degrees, and runs up at {} m/s² to arrive at t = {:.2} s at {:.2} m/s",
            r.name,
            r.vehicle,
            run_up.distance(),
            start[0],
            start[1],
            heading.to_degrees(),
            r.run_up,
            a.t,
            a.v0
        );
    }
}

/// The motion loops: one per robot at its own rate, until `running` goes false.
fn motion_loops(
    outlets: &[Outlet],
    bridges: &Arc<Mutex<Bridges>>,
    running: &Arc<std::sync::atomic::AtomicBool>,
) -> Vec<tokio::task::JoinHandle<()>> {
    let mut loops = Vec::new();
    for o in outlets {
        let (b, running) = (bridges.clone(), running.clone());
        let (v, publisher, kind, frame_id) =
            (o.vehicle, o.publisher.clone(), o.kind, o.frame_id.clone());
        let period = Duration::from_secs_f64(1.0 / o.motion_hz);
        loops.push(tokio::spawn(async move {
            let mut tick = tokio::time::interval(period);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            while running.load(std::sync::atomic::Ordering::Relaxed) {
                tick.tick().await;
                let now = unix_now();
                let sample = {
                    let mut b = b.lock().expect("bridges lock");
                    let Bridges { track, robots } = &mut *b;
                    let Some(r) = robots.get_mut(&v) else { break };
                    let (cmd, _) = r.bridge.motion_tick(now, r.order, track);
                    command::encode(kind, &frame_id, now, cmd)
                };
                let _ = publisher.put(sample).await;
            }
        }));
    }
    loops
}

/// The lead-in: once everyone else is up, it waits (at most the file's start timeout, else
/// `start_timeout`) until every robot's command topic has a subscriber and its motion capture
/// sees it where it must wait, then sets the run's t = 0 `lead` seconds ahead and schedules every
/// robot's run-up against it.
fn lead_in(
    file: &RobotsFile,
    owned: &[Arrival],
    bridges: &Arc<Mutex<Bridges>>,
    start_timeout: f64,
) -> Lead {
    let lead = lead_s(file, owned);
    let runups: Vec<(VehicleId, f64, f64, f64)> = file
        .robots
        .iter()
        .filter_map(|r| {
            let a = owned.iter().find(|a| a.vehicle == r.vehicle)?;
            Some((r.vehicle, a.t, a.v0, r.run_up))
        })
        .collect();
    let b = bridges.clone();
    let wait_s = file.start_timeout.unwrap_or(start_timeout);
    let via = match file.transport.transport() {
        ros2::Transport::Ros2Dds { .. } => Via::Bridge,
        ros2::Transport::RmwZenoh { .. } => Via::RmwZenoh,
    };
    Box::new(move || {
        Box::pin(async move {
            // No robot is driven before its motion capture sees it where it must wait, nor
            // before something on the robots' network takes its commands.
            let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(wait_s);
            let mut told = String::new();
            loop {
                let (unrouted, not_ready) = not_yet(&b, &runups);
                if unrouted.is_empty() && not_ready.is_empty() {
                    break;
                }
                let names: Vec<&str> = not_ready.iter().map(|(n, _)| n.as_str()).collect();
                let names = format!("{} {}", names.join(","), unrouted.join(","));
                let why: Vec<&str> = not_ready.iter().map(|(_, w)| w.as_str()).collect();
                let why = why.join(", ");
                if tokio::time::Instant::now() >= deadline {
                    let mut refusals = Vec::new();
                    if !unrouted.is_empty() {
                        refusals.push(format!(
                            "{} on the robots' Zenoh network within {wait_s} s: is the robot's driver running? {}",
                            unrouted.join("; "),
                            via.what_to_check()
                        ));
                    }
                    if !not_ready.is_empty() {
                        refusals.push(format!(
                            "robots not at their start within {wait_s} s: {why}; check the motion capture topics, the robots' Zenoh network and the track (`ros2 topic echo` the pose), and place each robot where it must wait"
                        ));
                    }
                    return Err(refusals.join("; and "));
                }
                if names != told {
                    if !unrouted.is_empty() {
                        eprintln!("robots: still {}", unrouted.join("; "));
                    }
                    if !not_ready.is_empty() {
                        eprintln!("robots: waiting for {why}");
                    }
                    told = names;
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            let epoch = unix_now() + lead;
            {
                let mut b = b.lock().expect("bridges lock");
                for (v, t, v0, accel) in &runups {
                    if let Some(r) = b.robots.get_mut(v) {
                        r.bridge.schedule(epoch, *t, *v0, *accel);
                    }
                }
            }
            if lead > 0.0 {
                eprintln!("robots: rolling; the run starts in {lead:.2} s");
            }
            tokio::time::sleep(Duration::from_secs_f64(lead.max(0.0))).await;
            Ok(())
        })
    })
}

/// What still holds the start: the robots whose command topic has no subscriber (why, for
/// each), and those not where they must wait (name, why).
fn not_yet(
    bridges: &Mutex<Bridges>,
    runups: &[(VehicleId, f64, f64, f64)],
) -> (Vec<String>, Vec<(String, String)>) {
    let b = bridges.lock().expect("bridges lock");
    let unrouted = runups
        .iter()
        .filter_map(|(v, ..)| {
            let r = b.robots.get(v)?;
            (!r.bridge.command_subscriber()).then(|| no_subscriber(r))
        })
        .collect();
    let not_ready = runups
        .iter()
        .filter_map(|(v, t, v0, accel)| {
            let r = b.robots.get(v)?;
            let run_up = RunUp::to_arrive(*t, *v0, *accel);
            let why = r.bridge.not_at_start(&run_up)?;
            Some((r.bridge.setup().name.clone(), why))
        })
        .collect();
    (unrouted, not_ready)
}
