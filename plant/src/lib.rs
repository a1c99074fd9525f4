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

use mergebed_common::arrivals::Arrival;
use mergebed_common::dynamics::{self, State};
use mergebed_common::insertion;
use mergebed_common::metrics::Accumulator;
use mergebed_common::model::Model;
use mergebed_common::network::{Admit, Edge, NetworkCounts};
use mergebed_common::noise::NoiseSource;
use mergebed_common::queue::QueueTable;
use mergebed_common::report::RobotFigures;
use mergebed_common::role::{Now, Observation, Role, TruthBody};
use mergebed_common::safety::TruthSample;
use mergebed_common::scenario::Insertion;
use mergebed_common::sensor::{self, Seen};
use mergebed_protocol::keys::Channel;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{Command, Echo, Measurement, Message, Sensed, Sync};
use mergebed_protocol::{Clock, Mode, PlantId, Rejection, Road, VehicleId};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// One body's truth-side figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BodyFigures {
    pub vehicle: VehicleId,
    pub road: Road,
    pub t0: f64,
    pub v0: f64,
    pub t_cross: Option<f64>,
    pub energy: f64,
    pub fuel: f64,
}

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

/// What a plant measured, handed over at the end of the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantFigures {
    pub id: PlantId,
    pub bodies: Vec<BodyFigures>,
    /// The true state of every body at every tick (the safety monitor merges all plants').
    pub truth: Vec<TruthFrame>,
    /// Realtime: measurement sent -> command applied, ms, per command applied.
    pub latency_ms: Vec<f64>,
    pub last_tick: Tick,
    /// The plant ended the run because nothing had moved for `STALL_S` (see `Plant::stalled`).
    #[serde(default)]
    pub stalled: bool,
    /// Commands the emulated network lost or delayed on their way here.
    #[serde(default)]
    pub network: NetworkCounts,
    /// Its robots, as their bridge measured them (a robot plant's driver fills them in).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub robots: Vec<RobotFigures>,
}

/// Truth of all bodies of this plant at one tick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthFrame {
    pub tick: Tick,
    pub t: f64,
    pub bodies: Vec<(TruthSample, f64)>,
}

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

/// Simulated seconds without any motion after which a plant declares its run stalled.
pub const STALL_S: f64 = 60.0;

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

    pub fn tick(&self) -> Tick {
        self.tick
    }

    pub fn owns(&self, vehicle: VehicleId) -> bool {
        self.owned.contains(&vehicle)
    }

    fn is_instant(&self, tick: Tick) -> bool {
        let tb = &self.model.timebase;
        tb.is_sensing(tick) || (self.mode == Mode::Time && tb.is_qp(tick))
    }

    /// Spawns the arrivals that are due. As scheduled: every one whose instant has come. When
    /// safe: in arrival order, each once its entry is viable against the bodies it would follow
    /// (`insertion::viable`); one that is not holds back the later arrivals on its road.
    fn spawn_due(&mut self) {
        let when_safe = self.model.insertion == Insertion::WhenSafe;
        let mut blocked: BTreeSet<Road> = BTreeSet::new();
        let mut waiting = Vec::new();
        for a in std::mem::take(&mut self.pending) {
            if a.tick > self.tick || blocked.contains(&a.road) {
                waiting.push(a);
                continue;
            }
            // A held-back entry waits for a sensing tick, as scheduled ones do: a body that
            // appeared between two samples would move under no command until its first one
            // (and could leave the viable set it entered in).
            if when_safe && (!self.model.timebase.is_sensing(self.tick) || !self.entry_viable(&a)) {
                blocked.insert(a.road);
                waiting.push(a);
                continue;
            }
            self.spawn(a);
        }
        self.pending = waiting;
    }

    fn entry_viable(&self, a: &Arrival) -> bool {
        let mut queue = self.queue.clone();
        queue.arrive(a.vehicle, a.road);
        let place = queue.place(a.vehicle).expect("just arrived");
        let state = |v: Option<VehicleId>| v.and_then(|v| self.bodies.get(&v)).map(|b| b.state);
        insertion::viable(
            State::new(0.0, a.v0),
            state(place.leader),
            state(place.merge),
            &self.model,
        )
    }

    fn spawn(&mut self, a: Arrival) {
        let t = self.model.timebase.time(self.tick);
        let orphaned = self.lost.contains(&a.vehicle);
        let commanded = if orphaned {
            self.watchdog_command().unwrap_or(0.0)
        } else {
            0.0
        };
        self.queue.arrive(a.vehicle, a.road);
        // A robot enters where and as fast as it is (its run-up aimed at (0, v0)).
        let state = match self.robots.get(&a.vehicle).and_then(|r| r.fix) {
            Some(f) => State::new(f.x, f.v),
            None => State::new(0.0, a.v0),
        };
        self.bodies.insert(
            a.vehicle,
            Body {
                road: a.road,
                state,
                u: 0.0,
                commanded,
                target: 0.0,
                command_tick: None,
                t0: t,
                v0: a.v0,
                t_cross: None,
                acc: Accumulator::default(),
                noise: NoiseSource::new(self.seed, a.vehicle, self.model.noise),
                sensor_noise: NoiseSource::sensor(self.seed, a.vehicle, self.model.noise),
                retired: false,
                measured_departed: false,
                orphaned,
            },
        );
    }

    fn all_done(&self) -> bool {
        let stopped = |v: &VehicleId| self.robots.get(v).is_some_and(|r| r.stopped);
        let settled = self.pending.is_empty()
            && self.bodies.iter().all(|(v, b)| {
                b.retired || (b.orphaned && b.parked(self.model.noise.v)) || stopped(v)
            });
        settled || self.stalled()
    }

    /// Nothing has moved for `STALL_S` of simulated time and no arrival is still to come: the
    /// run cannot progress (every body left stands still, e.g. held behind a body that stopped
    /// for good), so the plant ends it rather than run for ever; the report says so.
    fn stalled(&self) -> bool {
        let quiet = self.tick.saturating_sub(self.last_motion) as f64 * self.model.timebase.dt;
        quiet >= STALL_S && self.pending.iter().all(|a| a.tick <= self.tick)
    }

    /// What the watchdog of a lost vehicle's body commands (`None`: its last command stays).
    fn watchdog_command(&self) -> Option<f64> {
        self.model.lost_fallback.command(self.model.u_min)
    }

    /// The process of an owned vehicle went away (liveliness).
    fn vehicle_lost(&mut self, vehicle: VehicleId) {
        if !self.owns(vehicle) {
            return;
        }
        self.lost.insert(vehicle);
        let watchdog = self.watchdog_command();
        if let Some(b) = self.bodies.get_mut(&vehicle) {
            if b.t_cross.is_none() {
                b.orphaned = true;
                if let Some(u) = watchdog {
                    b.commanded = u;
                }
            }
        }
    }

    /// Integrates one tick (exactly, under each body's held command).
    fn integrate(&mut self) {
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

    fn record_truth(&mut self) {
        let bodies: Vec<(TruthSample, f64)> = self
            .bodies
            .iter()
            .filter(|(_, b)| !b.retired)
            .map(|(id, b)| {
                (
                    TruthSample {
                        vehicle: *id,
                        road: b.road,
                        state: b.state,
                        departed: b.t_cross.is_some(),
                    },
                    if b.t_cross.is_some() { 0.0 } else { b.u },
                )
            })
            .collect();
        self.truth.push(TruthFrame {
            tick: self.tick,
            t: self.model.timebase.time(self.tick),
            bodies,
        });
    }

    /// Measures every body (on sensing ticks); `now` stamps them for latency figures.
    fn measurements(&mut self, now: Now, out: &mut Vec<Message>) -> Vec<Measurement> {
        let tick = self.tick;
        let t = self.model.timebase.time(tick);
        let mut measured = Vec::new();
        if !self.model.timebase.is_sensing(tick) {
            return measured;
        }
        for (id, body) in self.bodies.iter_mut().filter(|(_, b)| !b.retired) {
            // A robot's fix is a measurement already, with the motion capture's own noise.
            let m = if self.robots.contains_key(id) {
                body.state
            } else {
                body.noise.measure(body.state)
            };
            let m = Measurement {
                vehicle: *id,
                road: body.road,
                tick,
                t,
                x: m.x,
                v: m.v,
                departed: body.t_cross.is_some(),
                stamp_us: now.unwrap_or(0),
            };
            body.measured_departed |= m.departed;
            // Lockstep: the measurement travels in the instant's `Instant` only, and the
            // coordinator hands it on in the vehicle's next `Go` (PROTOCOL.md, Clocks).
            if !self.lockstep {
                out.push(Message::Measurement(m));
            }
            measured.push(m);
        }
        if self.model.controller.senses() {
            self.sense(tick, &measured, out);
        }
        measured
    }

    /// `idm`: each measured vehicle's sensor reading (`mergebed_common::sensor`), from the true
    /// states of every body of this plant (an `idm` run has one plant), each echo with the
    /// measurement noise; sent beside the measurement, in either clock.
    fn sense(&mut self, tick: Tick, measured: &[Measurement], out: &mut Vec<Message>) {
        let (length, range) = (self.model.length, self.model.idm.range);
        let seen: Vec<Seen> = self
            .bodies
            .iter()
            .filter(|(_, b)| !b.retired)
            .map(|(id, b)| Seen {
                vehicle: *id,
                road: b.road,
                state: b.state,
                departed: b.t_cross.is_some(),
            })
            .collect();
        // Past the merging point too: nothing is controlled there, but a vehicle's lockstep
        // barrier waits for the reading of every measurement, and a measurement may be lost on
        // the way (the emulated network) while its reading comes.
        for m in measured {
            let Some(me) = seen.iter().find(|s| s.vehicle == m.vehicle) else {
                continue;
            };
            let (ahead, beside) = sensor::echoes(me, &seen, length, range);
            let body = self.bodies.get_mut(&m.vehicle).expect("a measured body");
            let mut noisy = |e: Option<Echo>| {
                e.map(|e| {
                    let n = body.sensor_noise.measure(State::new(e.gap, e.v));
                    Echo {
                        gap: n.x,
                        v: n.v.max(0.0),
                    }
                })
            };
            let (ahead, beside) = (noisy(ahead), noisy(beside));
            out.push(Message::Sensed(Sensed {
                vehicle: m.vehicle,
                tick,
                ahead,
                beside,
            }));
        }
    }

    fn emit_instant(&mut self, out: &mut Vec<Message>) {
        let measured = self.measurements(None, out);
        self.finished = self.all_done();
        out.push(self.instant(measured, self.finished));
    }

    /// This plant's `Instant` at its current tick.
    fn instant(&self, measured: Vec<Measurement>, finished: bool) -> Message {
        Message::Sync(Sync::Instant {
            plant: self.id,
            tick: self.tick,
            measured,
            finished,
        })
    }

    /// Realtime, on a sensing tick: each measurement for its vehicle, then the same measurements
    /// in one `Instant` (the localization frame) for the coordinator. The vehicles' messages go
    /// first: they are the ones a decision waits for.
    fn localize(&mut self, now: Now, out: &mut Vec<Message>) {
        let measured = self.measurements(now, out);
        if !measured.is_empty() {
            out.push(self.instant(measured, false));
        }
    }

    /// Realtime: advance one tick on the driver's clock; returns, on a sensing tick, the
    /// measurements and the localization frame ([`Plant::localize`]), and a final `Instant`
    /// saying `finished` once every body is retired and none is to come (the coordinator ends
    /// the run when every plant has said so).
    fn step(&mut self, now: Now) -> Vec<Message> {
        let mut out = Vec::new();
        if self.finished || self.lockstep {
            return out;
        }
        self.apply_released(now);
        self.integrate();
        self.localize(now, &mut out);
        if self.all_done() {
            self.finished = true;
            out.push(self.instant(Vec::new(), true));
        }
        out
    }

    fn on_message(&mut self, message: &Message, now: Now) -> Result<Vec<Message>, Rejection> {
        let mut out = Vec::new();
        match message {
            Message::Command(c) => {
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
                    self.held
                        .entry(c.vehicle)
                        .or_default()
                        .push((c.tick, c.u, delivered));
                } else if delivered {
                    self.apply_command(c, now);
                }
            }
            Message::Sync(Sync::Done { tick, commands }) => {
                if !self.lockstep || *tick != self.tick || self.done.is_some() {
                    return Err(Rejection::WrongInstant);
                }
                let mine = commands
                    .iter()
                    .filter(|(v, _)| self.bodies.contains_key(v))
                    .copied()
                    .collect();
                self.done = Some((*tick, mine));
            }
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

    /// Lockstep: once `Done` and its commands are in, apply them and run to the next instant.
    /// A lost vehicle's announced commands are not waited for: they are refused if they still
    /// come (or dropped if they came first), so waiting for them would hold the run for ever.
    fn try_advance(&mut self, out: &mut Vec<Message>) {
        let Some((tick, expected)) = &self.done else {
            return;
        };
        let complete = expected.iter().all(|(v, n)| {
            self.bodies.get(v).is_some_and(|b| b.orphaned)
                || self
                    .held
                    .get(v)
                    .map_or(0, |cs| cs.iter().filter(|c| c.0 == *tick).count())
                    >= *n as usize
        });
        if !complete {
            return;
        }
        let tick = *tick;
        self.done = None;
        // Commands the network delayed to this instant first: they are older.
        self.apply_released(None);
        for (v, commands) in std::mem::take(&mut self.held) {
            // The last command decided at this instant wins (one per vehicle in practice).
            if let Some((t, u, true)) = commands.into_iter().rev().find(|c| c.0 == tick) {
                let c = Command {
                    vehicle: v,
                    tick: t,
                    u,
                    stamp_us: 0,
                };
                self.apply_command(&c, None);
            }
        }
        if self.finished {
            return;
        }
        // Every plant stops at the same instants, so their announcements always agree.
        loop {
            self.integrate();
            if self.is_instant(self.tick) {
                break;
            }
        }
        self.emit_instant(out);
    }

    /// A command takes effect (unless its vehicle was lost or a newer one is in force).
    fn apply_command(&mut self, c: &Command, now: Now) {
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
    fn apply_released(&mut self, now: Now) {
        for m in self.edge.release(self.tick) {
            if let Message::Command(c) = m {
                self.apply_command(&c, now);
            }
        }
    }

    /// Truth-side figures of every body spawned so far.
    fn body_figures(&self) -> Vec<BodyFigures> {
        self.bodies
            .iter()
            .map(|(id, b)| BodyFigures {
                vehicle: *id,
                road: b.road,
                t0: b.t0,
                v0: b.v0,
                t_cross: b.t_cross,
                energy: b.acc.effort,
                fuel: b.acc.fuel,
            })
            .collect()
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

    /// The truth frames recorded since the last call.
    fn observations(&mut self) -> Vec<Observation> {
        let from = self.observed.min(self.truth.len());
        self.observed = self.truth.len();
        self.truth[from..]
            .iter()
            .map(|f| Observation::Truth {
                tick: f.tick,
                t: f.t,
                bodies: f
                    .bodies
                    .iter()
                    .map(|(s, u)| TruthBody {
                        vehicle: s.vehicle,
                        road: s.road,
                        x: s.state.x,
                        v: s.state.v,
                        u: *u,
                        departed: s.departed,
                    })
                    .collect(),
            })
            .collect()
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

#[cfg(test)]
mod tests {
    use super::*;
    use mergebed_common::scenario::Scenario;

    fn scenario(overrides: &[&str]) -> Scenario {
        let s = Scenario::from_toml(mergebed_common::testing::LAB2).unwrap();
        s.with_overrides(&overrides.iter().map(|o| o.to_string()).collect::<Vec<_>>())
            .unwrap()
    }

    fn realtime_plant(s: &Scenario) -> Plant {
        let model = Model::from_scenario(s);
        let schedule = mergebed_common::arrivals::schedule(s);
        Plant::new(0, model, Mode::Event, Clock::Realtime, s.seed, schedule)
    }

    fn command(vehicle: VehicleId, tick: Tick, u: f64) -> Message {
        Message::Command(Command {
            vehicle,
            tick,
            u,
            stamp_us: 0,
        })
    }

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

    // --- Lockstep: instants, Done and the commands it announces. ---

    fn lockstep_plant(s: &Scenario, mode: Mode) -> Plant {
        let model = Model::from_scenario(s);
        let schedule = mergebed_common::arrivals::schedule(s);
        Plant::new(0, model, mode, Clock::Lockstep, s.seed, schedule)
    }

    fn done(tick: Tick, commands: &[(VehicleId, u32)]) -> Message {
        Message::Sync(Sync::Done {
            tick,
            commands: commands.to_vec(),
        })
    }

    /// What came out, compactly: M(vehicle@tick), Instant(tick: measured, finished).
    fn said(out: &[Message]) -> Vec<String> {
        out.iter()
            .map(|m| match m {
                Message::Measurement(m) => format!("M{}@{}", m.vehicle, m.tick),
                Message::Sync(Sync::Instant {
                    tick,
                    measured,
                    finished,
                    ..
                }) => format!(
                    "Instant{tick}:{:?}{}",
                    measured.iter().map(|m| m.vehicle).collect::<Vec<_>>(),
                    if *finished { "!" } else { "" }
                ),
                other => format!("{other:?}"),
            })
            .collect()
    }

    #[test]
    fn lockstep_announces_an_instant_and_advances_only_on_done() {
        let s = scenario(&[]);
        let mut p = lockstep_plant(&s, Mode::Event);
        // Robot 1 arrives at t = 0: measured, announced. The measurement travels inside the
        // Instant only (the coordinator hands it on in the vehicle's Go).
        let out = p.start(None);
        assert_eq!(said(&out), ["Instant0:[1]"]);
        let Message::Sync(Sync::Instant { measured, .. }) = &out[0] else {
            unreachable!()
        };
        assert_eq!((measured[0].vehicle, measured[0].tick), (1, 0));
        // Done for tick 0 with no command to wait for: run to the next sensing tick (2).
        assert_eq!(
            said(&p.handle(&done(0, &[]), None).unwrap()),
            ["Instant2:[1]"]
        );
        assert_eq!(p.tick(), 2);
    }

    #[test]
    fn done_waits_for_the_commands_it_announces() {
        let s = scenario(&[]);
        let mut p = lockstep_plant(&s, Mode::Event);
        p.start(None);
        // Done says vehicle 1 sent one command at tick 0: nothing moves until it is in.
        assert!(p.handle(&done(0, &[(1, 1)]), None).unwrap().is_empty());
        assert_eq!(p.tick(), 0);
        let out = p.handle(&command(1, 0, 0.5), None).unwrap();
        assert_eq!(said(&out), ["Instant2:[1]"]);
        // The command was applied over the two ticks: exact ZOH integration.
        let dt = 1.0 / 60.0;
        let v = p.bodies[&1].state.v;
        assert!((v - (0.6 + 0.5 * 2.0 * dt)).abs() < 1e-12, "{v}");
    }

    #[test]
    fn time_driven_instants_include_the_delta_grid() {
        let s = scenario(&[]);
        let mut p = lockstep_plant(&s, Mode::Time);
        p.start(None);
        // Sensing every 2 ticks, Delta every 3: instants 2, 3, 4, 6, ...; tick 3 measures nothing.
        let ticks: Vec<String> = (0..4)
            .map(|_| {
                let t = p.tick();
                said(&p.handle(&done(t, &[]), None).unwrap()).join(" ")
            })
            .collect();
        assert_eq!(
            ticks,
            [
                "Instant2:[1]",
                "Instant3:[]",
                "Instant4:[1]",
                "Instant6:[1]"
            ]
        );
    }

    #[test]
    fn lockstep_refuses_a_done_of_another_instant_and_a_second_done() {
        let s = scenario(&[]);
        let mut p = lockstep_plant(&s, Mode::Event);
        p.start(None);
        assert_eq!(
            p.handle(&done(4, &[]), None).unwrap_err(),
            Rejection::WrongInstant
        );
        assert!(p.handle(&done(0, &[(1, 1)]), None).unwrap().is_empty());
        assert_eq!(
            p.handle(&done(0, &[]), None).unwrap_err(),
            Rejection::WrongInstant
        );
        // A command from the future (tick 8 > the plant's 0) is refused, not held.
        assert_eq!(
            p.handle(&command(1, 8, 0.1), None).unwrap_err(),
            Rejection::Stale
        );
    }

    #[test]
    fn the_last_instant_says_finished() {
        // Short road, one robot: it is retired L + exit_length past its origin.
        let s = scenario(&["road.length=0.2", "road.exit_length=0.0"]);
        let mut p = lockstep_plant(&s, Mode::Event);
        let mut out = p.start(None);
        for _ in 0..1000 {
            if p.is_done() {
                break;
            }
            let t = p.tick();
            out = p.handle(&done(t, &[]), None).unwrap();
        }
        assert!(p.is_done(), "the plant never finished");
        let last = said(&out);
        assert!(last.last().unwrap().ends_with('!'), "{last:?}");
        let f = p.figures();
        assert_eq!(f.bodies.len(), 2);
        assert!(f.bodies.iter().all(|b| b.t_cross.is_some()));
    }

    /// Runs a lockstep plant to its end with no command, collecting every measurement; the
    /// vehicles in `lose` are lost at tick 0. Bounded: fails after 100,000 instants.
    fn run_to_the_end(p: &mut Plant, lose: &[VehicleId]) -> Vec<Measurement> {
        let mut seen = Vec::new();
        let mut collect = |out: &[Message]| {
            for m in out {
                if let Message::Sync(Sync::Instant { measured, .. }) = m {
                    seen.extend(measured.iter().copied());
                }
            }
        };
        collect(&p.start(None));
        for v in lose {
            collect(&p.peer_lost(*v));
        }
        for _ in 0..100_000 {
            if p.is_done() {
                return seen;
            }
            let t = p.tick();
            let out = p.handle(&done(t, &[]), None).unwrap();
            collect(&out);
        }
        panic!("the plant never finished");
    }

    #[test]
    fn a_lost_vehicles_announced_command_is_not_waited_for() {
        let s = scenario(&[]);
        let mut p = lockstep_plant(&s, Mode::Event);
        p.start(None);
        // Done says vehicle 1 sent a command at tick 0; then its process is lost, and the
        // command, still on its way, is refused when it comes. The plant once waited for it for
        // ever; it moves on as soon as the vehicle is lost.
        assert!(p.handle(&done(0, &[(1, 1)]), None).unwrap().is_empty());
        assert_eq!(said(&p.peer_lost(1)), ["Instant2:[1]"]);
        assert_eq!(
            p.handle(&command(1, 0, 0.5), None),
            Err(Rejection::VehicleLost(1))
        );
        // Also when the command came first: held, then dropped with the vehicle.
        let mut p = lockstep_plant(&s, Mode::Event);
        p.start(None);
        p.handle(&command(1, 0, 0.5), None).unwrap();
        p.vehicle_lost(1);
        let v = p.bodies[&1].state.v;
        assert_eq!(
            said(&p.handle(&done(0, &[(1, 1)]), None).unwrap()),
            ["Instant2:[1]"]
        );
        assert_eq!(
            p.bodies[&1].state.v, v,
            "a lost vehicle's command was applied"
        );
    }

    #[test]
    fn every_body_is_measured_departed_before_it_retires() {
        // A sensing period's travel (about 2 cm) is far longer than this exit: once, a body went
        // from before the merging point to retired between two samples, never measured as
        // departed, so the coordinator never took it out of the queue.
        let s = scenario(&["road.length=0.2", "road.exit_length=0.0"]);
        let mut p = lockstep_plant(&s, Mode::Event);
        let seen = run_to_the_end(&mut p, &[]);
        for v in [1, 2] {
            assert!(
                seen.iter().any(|m| m.vehicle == v && m.departed),
                "vehicle {v} retired unseen"
            );
        }
        assert!(p.figures().bodies.iter().all(|b| b.t_cross.is_some()));
    }

    #[test]
    fn a_lost_body_is_measured_until_it_leaves() {
        // Vehicle 2 (the later one) is lost at once: under hold-speed its body drives on. The
        // plant once finished when vehicle 1 retired, and the truth stopped with it, body 2
        // still on the road; now the run lasts until body 2 leaves too.
        let s = scenario(&["road.length=0.5", "road.exit_length=0.1"]);
        let mut p = lockstep_plant(&s, Mode::Event);
        run_to_the_end(&mut p, &[2]);
        assert!(p.bodies[&2].orphaned && p.bodies[&2].retired);
        let last = p
            .truth
            .iter()
            .rev()
            .find(|f| f.bodies.iter().any(|(b, _)| b.vehicle == 2));
        let (body, _) = last
            .unwrap()
            .bodies
            .iter()
            .find(|(b, _)| b.vehicle == 2)
            .unwrap();
        assert!(body.departed && body.state.x >= 0.5, "{body:?}");
        // A lost body braked to a stop is not waited for: the run still ends.
        let s = scenario(&["plant.lost_fallback=\"brake\""]);
        let mut p = lockstep_plant(&s, Mode::Event);
        run_to_the_end(&mut p, &[2]);
        assert!(p.bodies[&2].parked(0.0) && !p.bodies[&2].retired);
    }

    #[test]
    fn realtime_measures_on_sensing_ticks_with_the_wall_clock_stamp() {
        let s = scenario(&[]);
        let mut p = realtime_plant(&s);
        // Each measurement for its vehicle, then all of them in the frame for the coordinator.
        assert_eq!(said(&p.start(Some(7))), ["M1@0", "Instant0:[1]"]);
        assert!(p.on_tick(Some(20)).is_empty(), "tick 1 is no sensing tick");
        let out = p.on_tick(Some(40));
        let Message::Measurement(m) = &out[0] else {
            panic!("{out:?}")
        };
        assert_eq!((m.tick, m.stamp_us), (2, 40));
        // A command answering it 1.5 ms later is applied and timed.
        let answer = Message::Command(Command {
            vehicle: 1,
            tick: 2,
            u: 0.1,
            stamp_us: 40,
        });
        p.handle(&answer, Some(1540)).unwrap();
        assert_eq!(p.figures().latency_ms, vec![1.5]);
    }

    #[test]
    fn a_run_where_nothing_moves_any_more_ends_as_stalled() {
        // One robot, braked to a stop in the zone and held there.
        let s = scenario(&["arrivals.explicit=[{road=\"main\",t=0.0,v0=0.5}]"]);
        let mut p = realtime_plant(&s);
        p.start(None);
        p.handle(&command(1, 0, -2.0), None).unwrap();
        let dt = s.sensing.rate_hz.recip() / 2.0;
        let mut ticks = 0u64;
        while !p.is_done() && ticks < 10_000 {
            p.on_tick(None);
            ticks += 1;
        }
        let f = p.figures();
        assert!(p.is_done() && f.stalled, "after {ticks} ticks");
        // Stopped within 0.25 s, then a minute of stillness.
        let t = ticks as f64 * dt;
        assert!((STALL_S..STALL_S + 1.0).contains(&t), "{t}");
        assert!(f.bodies[0].t_cross.is_none());
    }

    #[test]
    fn a_lost_vehicles_body_follows_its_watchdog_and_refuses_late_commands() {
        for (fallback, expect) in [
            ("hold-speed", "same speed"),
            ("hold-command", "slower"),
            ("brake", "slowest"),
        ] {
            let s = scenario(&[&format!("plant.lost_fallback=\"{fallback}\"")]);
            let mut p = realtime_plant(&s);
            p.start(None);
            p.handle(&command(1, 0, -0.5), None).unwrap();
            p.on_tick(None);
            p.peer_lost(1);
            let v_lost = p.bodies[&1].state.v;
            for _ in 0..6 {
                p.on_tick(None);
            }
            let v = p.bodies[&1].state.v;
            let dt = s.sensing.rate_hz.recip() / 2.0;
            let braked = |u: f64| (v_lost + u * 6.0 * dt).max(0.0);
            match expect {
                "same speed" => assert_eq!(v, v_lost, "{fallback}"),
                "slower" => assert!((v - braked(-0.5)).abs() < 1e-12, "{fallback}: {v}"),
                _ => assert!(
                    (v - braked(s.limits.u_min)).abs() < 1e-12,
                    "{fallback}: {v}"
                ),
            }
            assert_eq!(
                p.handle(&command(1, 7, 1.0), None),
                Err(Rejection::VehicleLost(1)),
                "{fallback}"
            );
        }
    }

    #[test]
    fn a_held_back_entry_enters_on_a_sensing_tick_once_viable() {
        // Robot 2 is scheduled 0.1 s behind a slow robot 1, much faster: not viable then.
        let s = scenario(&[
            "arrivals.insertion=\"when-safe\"",
            "arrivals.explicit=[{road=\"main\",t=0.0,v0=0.2},{road=\"main\",t=0.1,v0=1.0}]",
        ]);
        let mut p = realtime_plant(&s);
        p.start(None);
        let scheduled = p.model.timebase.tick_at_or_after(0.1);
        let mut ticks = 0;
        while !p.bodies.contains_key(&2) && ticks < 2_000 {
            p.on_tick(None);
            ticks += 1;
        }
        assert!(p.bodies.contains_key(&2), "never entered");
        assert!(p.tick > scheduled, "entered at once, at tick {}", p.tick);
        assert!(p.model.timebase.is_sensing(p.tick), "tick {}", p.tick);
        let (me, leader) = (p.bodies[&2].state, p.bodies[&1].state);
        assert!(insertion::viable(me, Some(leader), None, &p.model));
    }

    // --- Robots: bodies the plant does not integrate. ---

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
