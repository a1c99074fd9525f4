//! The plant role: the bodies of the vehicles it owns, as a deterministic state machine.
//!
//! It spawns each owned vehicle at its scheduled arrival, integrates every body exactly once per
//! tick under the held command, publishes noisy measurements at the sensing rate, and keeps the
//! ground truth: per-tick true states (for the safety monitor, which needs every plant's bodies),
//! the exact crossing time of the merging point, effort and Kamal fuel while in the zone.
//!
//! - A command takes effect at the next tick of the robot's motion loop (every tick unless the
//!   scenario sets `plant.actuation_period`, the paper's DeltaT); with `plant.tracking_lag` the
//!   acceleration actually applied follows it as a first-order lag, as a robot's drive does.
//! - Before the merging point a body follows its last command (a body whose vehicle process died
//!   simply keeps its last command). After it, the zone is over: the body cruises (u = 0) and is
//!   still measured, since it can be a follower's i_p or i_c, until it is `exit_length` past the
//!   merging point, when it is retired.
//! - Lockstep: at each instant (a sensing tick, or a Delta tick in time-driven runs) the plant
//!   publishes its measurements and `Instant`; it advances only after the coordinator's `Done`
//!   and once it holds the commands `Done` announces. Realtime: the driver calls
//!   [`Role::on_tick`] on the wall clock and commands apply on arrival.
//! - A body may be a physical robot ([`Plant::add_robot`], realtime only): the plant does not
//!   integrate it; its state at each tick is the latest localization its driver gave
//!   ([`Plant::fix_robot`]), measured as is (the noise is the motion capture's own), and its
//!   command is read back by the driver ([`Plant::drive_of`]). Everything else (spawning,
//!   crossing, retiring, lost vehicles, figures) is the one code path of simulated bodies.

mod barrier;
mod commands;
mod lifecycle;
mod motion;
mod realtime;
mod robot;
mod sensing;
#[cfg(test)]
mod testing;
mod truth;

pub use lifecycle::STALL_S;
pub use robot::{Drive, Fix};
pub use truth::{BodyFigures, PlantFigures, TruthFrame};

use mergebed_common::arrivals::Arrival;
use mergebed_common::dynamics::State;
use mergebed_common::metrics::Accumulator;
use mergebed_common::model::Model;
use mergebed_common::network::Edge;
use mergebed_common::noise::NoiseSource;
use mergebed_common::queue::QueueTable;
use mergebed_common::role::{Now, Observation, Role};
use mergebed_protocol::keys::Channel;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{Message, Sync};
use mergebed_protocol::{Clock, Mode, PlantId, Rejection, Road, VehicleId};
use std::collections::{BTreeMap, BTreeSet};

struct Body {
    road: Road,
    state: State,
    /// The acceleration applied now.
    u: f64,
    /// The latest command; taken up at the next actuation tick (the robot's motion loop).
    commanded: f64,
    /// The command the drive is tracking (with `plant.tracking_lag`, `u` follows it with a lag).
    target: f64,
    /// Tick of the command in force (commands older than this are stale).
    command_tick: Option<Tick>,
    t0: f64,
    v0: f64,
    t_cross: Option<f64>,
    acc: Accumulator,
    noise: NoiseSource,
    /// `control.kind = "idm"`: its sensor's noise.
    sensor_noise: NoiseSource,
    retired: bool,
    /// Measured at least once as departed: it retires only then, so the coordinator, which
    /// counts a crossing from the first departed measurement, always sees it cross (an
    /// `exit_length` shorter than a sensing period's travel once retired a body unseen, and
    /// left it in the queue for ever).
    measured_departed: bool,
    /// Its vehicle process was lost before the body crossed: it follows `plant.lost_fallback`.
    /// The run waits for it to retire as any body (the truth keeps measuring it), unless it
    /// is parked ([`Body::parked`]): a body braked to a stop would otherwise hold the run for
    /// ever.
    orphaned: bool,
}

impl Body {
    /// At rest (within `v_noise`: a robot's speed is its motion capture's estimate, never
    /// exactly 0) and commanded to stay there: it will never reach its exit.
    fn parked(&self, v_noise: f64) -> bool {
        self.state.v <= v_noise && self.commanded <= 0.0
    }
}

/// A body that is a physical robot.
#[derive(Debug, Clone, Copy)]
struct RobotSlot {
    /// Where its body is retired: its track may end before `exit_length` past the merging point.
    retire_at: f64,
    fix: Option<Fix>,
    /// Its driver stopped it (a guard tripped): it takes no more commands, and the run no
    /// longer waits for it.
    stopped: bool,
}

pub struct Plant {
    id: PlantId,
    model: Model,
    mode: Mode,
    lockstep: bool,
    seed: u64,
    /// Owned arrivals not yet spawned, in id (arrival) order.
    pending: Vec<Arrival>,
    /// Every owned vehicle.
    owned: BTreeSet<VehicleId>,
    /// The queue table of this plant's bodies (FIFO by entry), for `when-safe` insertion.
    queue: QueueTable,
    bodies: BTreeMap<VehicleId, Body>,
    tick: Tick,
    /// Commands received for the instant in progress (lockstep), by vehicle, with whether the
    /// emulated network delivered them now (the barrier counts them all).
    held: BTreeMap<VehicleId, Vec<(Tick, f64, bool)>>,
    /// The emulated network on the command channel.
    edge: Edge,
    /// `Done` received and waiting for its commands.
    done: Option<(Tick, BTreeMap<VehicleId, u32>)>,
    truth: Vec<TruthFrame>,
    finished: bool,
    /// Realtime: measurement sent -> command applied, ms.
    latency_ms: Vec<f64>,
    /// Owned vehicles whose process was lost.
    lost: BTreeSet<VehicleId>,
    /// Truth frames already handed out as observations.
    observed: usize,
    /// The last tick at which some body moved.
    last_motion: Tick,
    /// Owned vehicles whose bodies are physical robots.
    robots: BTreeMap<VehicleId, RobotSlot>,
}

impl Plant {
    /// `schedule`: the arrivals this plant owns (a subset of the run's schedule).
    pub fn new(
        id: PlantId,
        model: Model,
        mode: Mode,
        clock: Clock,
        seed: u64,
        schedule: Vec<Arrival>,
    ) -> Plant {
        let edge = Edge::new(model.network.clone(), &[Channel::Command]);
        Plant {
            id,
            model,
            mode,
            lockstep: clock.is_lockstep(),
            seed,
            owned: schedule.iter().map(|a| a.vehicle).collect(),
            pending: schedule,
            queue: QueueTable::new(),
            bodies: BTreeMap::new(),
            tick: 0,
            held: BTreeMap::new(),
            edge,
            done: None,
            truth: Vec::new(),
            finished: false,
            latency_ms: Vec::new(),
            lost: BTreeSet::new(),
            last_motion: 0,
            observed: 0,
            robots: BTreeMap::new(),
        }
    }

    pub fn tick(&self) -> Tick {
        self.tick
    }

    pub fn owns(&self, vehicle: VehicleId) -> bool {
        self.owned.contains(&vehicle)
    }

    fn on_message(&mut self, message: &Message, now: Now) -> Result<Vec<Message>, Rejection> {
        let mut out = Vec::new();
        match message {
            Message::Command(c) => self.on_command(message, c, now)?,
            Message::Sync(Sync::Done { tick, commands }) => self.on_done(*tick, commands)?,
            Message::Sync(Sync::End { .. }) => {
                self.finished = true;
            }
            _ => return Err(Rejection::Unexpected),
        }
        if self.lockstep {
            self.try_advance(&mut out);
        }
        Ok(out)
    }
}

impl Role for Plant {
    type Figures = PlantFigures;

    /// The first instant: spawn what arrives at tick 0, measure, and (lockstep) announce it.
    fn start(&mut self, now: Now) -> Vec<Message> {
        let mut out = Vec::new();
        self.spawn_due();
        self.record_truth();
        if self.lockstep {
            self.emit_instant(&mut out);
        } else {
            self.localize(now, &mut out);
        }
        out
    }

    fn handle(&mut self, message: &Message, now: Now) -> Result<Vec<Message>, Rejection> {
        self.on_message(message, now)
    }

    fn on_tick(&mut self, now: Now) -> Vec<Message> {
        self.step(now)
    }

    fn peer_lost(&mut self, vehicle: VehicleId) -> Vec<Message> {
        self.vehicle_lost(vehicle);
        // The instant may have been waiting for nothing but the lost vehicle's commands.
        let mut out = Vec::new();
        if self.lockstep {
            self.try_advance(&mut out);
        }
        out
    }

    fn is_done(&self) -> bool {
        self.finished
    }

    fn observations(&mut self) -> Vec<Observation> {
        self.truth_observations()
    }

    fn waiting_for(&self) -> Option<String> {
        self.barrier_waits_for()
    }

    fn figures(&mut self) -> PlantFigures {
        PlantFigures {
            id: self.id,
            bodies: self.body_figures(),
            truth: std::mem::take(&mut self.truth),
            latency_ms: self.latency_ms.clone(),
            last_tick: self.tick,
            stalled: self.stalled(),
            network: self.edge.counts().clone(),
            robots: Vec::new(),
        }
    }
}
