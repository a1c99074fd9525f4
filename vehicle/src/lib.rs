//! The vehicle role: the driver of one CAV's controller, as a deterministic state machine with
//! no I/O and no clock.
//!
//! Inputs are wire messages: its measurements, its neighbours' states from the coordinator, its place
//! in the queue, lockstep barriers.
//! Outputs are wire messages (commands to the plant, state reports to the coordinator, lockstep
//! acknowledgements). Drivers only move bytes.
//!
//! The role keeps what the messages say (its latest measurement, its place, its neighbours'
//! latest reports, the emulated network's deliveries) and hands it, at each decision point, to a
//! [`Controller`]: when to solve, what to command and when to report are the controller's
//! business ([`ocbf`]: the paper's event-triggered and time-driven OCBF). The role sends what it
//! decided and counts it. It is finished once the queue drops it (index -1) or the run ends.
//!
//! Lockstep: decisions wait for the coordinator's `Go`, which says how many inputs of this instant
//! to expect, so delivery order never changes a decision. Realtime: the vehicle takes every
//! input the driver has queued, then decides once in [`Role::on_idle`], so that the updates of
//! both neighbours caused by one upstream event lead to one QP, not one per update (which would
//! double at every step down a chain of followers).

pub mod full_throttle;
mod grid;
pub mod idm;
pub mod ocbf;
pub mod remote;

use mergebed_common::controller::{Controller, Decision, Situation, Solve};
use mergebed_common::dynamics::State;
use mergebed_common::external::{ControllerLoss, Entry, ExternalCounts};
use mergebed_common::model::Model;
use mergebed_common::network::{Admit, Edge, NetworkCounts};
use mergebed_common::ocbf::QpRecord;
use mergebed_common::qp::{QpStatus, QpVerify};
use mergebed_common::queue::Place;
use mergebed_common::report::EventCounts;
use mergebed_common::role::{Now, Observation, Role};
use mergebed_common::scenario::ControllerKind;
use mergebed_common::shield::{Shield, ShieldCounts};
use mergebed_protocol::keys::Channel;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{
    Command, ControlReply, IndexUpdate, Measurement, Message, NeighbourUpdate, Sensed, StateReport,
    Sync,
};
use mergebed_protocol::{Clock, Mode, Neighbour, Rejection, VehicleId};
use remote::Remote;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Per-vehicle counters.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct VehicleCounters {
    pub qp_solved: u64,
    pub qp_infeasible: u64,
    /// Infeasible QPs by the constraints that made them so (`QpInput::blocking`).
    pub infeasible_by_constraint: BTreeMap<String, u64>,
    /// Infeasible QPs in the first second after entry, and later.
    pub infeasible_by_phase: BTreeMap<String, u64>,
    /// Infeasible QPs decided on measured states inside the rows' safe set
    /// (`ocbf::in_safe_set`): 0 by construction with the braking-aware rows.
    #[serde(default)]
    pub infeasible_in_safe_set: u64,
    pub qp_failed: u64,
    pub qp_aux: u64,
    pub events: EventCounts,
    pub reports: u64,
    pub commands: u64,
    /// Lockstep, event-triggered: measurements that showed an own event (outside the box of the
    /// last report) and were replaced by a newer one without a `Go` to decide on them. The
    /// coordinator sends `Go` to every vehicle with an own event, so this is 0 unless the
    /// coordinator breaks the protocol; and it can only count when the vehicle also gets its
    /// measurements on `measurement/<vid>` (a plant of the user's own): a mergebed plant sends
    /// them only inside `Go` in lockstep, and a skipped `Go` then skips its measurement too.
    #[serde(default)]
    pub missed_events: u64,
    /// Neighbour updates the network lost on the way here, as the gaps in their sequence
    /// numbers show (each gap makes the next update an event, whatever the cascade rule).
    #[serde(default)]
    pub missed_updates: u64,
    /// Relations taken from a neighbour update because the index update that set them was lost
    /// or late (see `Vehicle::adopt_relation`).
    #[serde(default)]
    pub relations_adopted: u64,
    /// Decisions taken knowing a neighbour but not its state (its update late or lost): the
    /// vehicle brakes instead of solving a QP blind to it.
    #[serde(default)]
    pub unheard_neighbour: u64,
    /// `control.shield`: the commands it passed and what it changed.
    #[serde(default)]
    pub shield: ShieldCounts,
    /// `control.kind = "external"`: its queries and what came of them (absent otherwise).
    #[serde(default, skip_serializing_if = "is_default")]
    pub external: ExternalCounts,
}

fn is_default<T: Default + PartialEq>(t: &T) -> bool {
    *t == T::default()
}

/// What a vehicle measured, handed over at the end of the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VehicleFigures {
    pub id: VehicleId,
    pub counters: VehicleCounters,
    /// Every solve's time as its solver measured it, microseconds (timing figures only).
    pub solve_us: Vec<f64>,
    pub trace: Vec<QpTraceLine>,
    /// Inputs the emulated network lost or delayed on their way here.
    #[serde(default)]
    pub network: NetworkCounts,
    /// With `control.verify_qp`: where the exact solver and clarabel disagreed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qp_verify: Option<QpVerify>,
    /// `control.kind = "external"`: the times no controller answered.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub controller_losses: Vec<ControllerLoss>,
}

/// One line of the QP trace.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QpTraceLine {
    pub t: f64,
    pub tick: Tick,
    pub vehicle: VehicleId,
    pub mode: Mode,
    #[serde(flatten)]
    pub record: QpRecord,
}

/// A lockstep barrier: decide at `tick` once the own measurement of tick `measurement` and
/// these updates of that instant are in.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Barrier {
    tick: Tick,
    measurement: Tick,
    neighbour_updates: u32,
    index_updates: u32,
}

/// The updates received for the instant `tick`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Received {
    tick: Tick,
    neighbour_updates: u32,
    index_updates: u32,
}

/// Who decides: a controller in this process, or one that answers over Zenoh.
enum Decider {
    Local(Box<dyn Controller>),
    Remote(Box<Remote>),
}

impl Decider {
    /// The local controller, which the role keeps informed of each input as it comes (a
    /// remote one learns all of it in each query).
    fn local(&mut self) -> Option<&mut (dyn Controller + 'static)> {
        match self {
            Decider::Local(c) => Some(c.as_mut()),
            Decider::Remote(_) => None,
        }
    }
}

pub struct Vehicle {
    id: VehicleId,
    mode: Mode,
    lockstep: bool,
    model: Model,
    decider: Decider,
    /// `control.shield`: every command through the braking-aware rows.
    shield: Option<Shield>,
    /// The first own measurement taken: its entry.
    entry: Option<Measurement>,
    place: Option<Place>,
    own: Option<Measurement>,
    /// Lockstep: the tick of the latest own measurement that reached the process (taken or not:
    /// barriers wait for arrivals, the emulated network decides what is taken).
    arrived_own: Option<Tick>,
    /// `idm`: its sensor's latest reading, which a lockstep decision waits for (the plant sends
    /// it beside the measurement, not inside the coordinator's `Go`).
    sensed: Option<Sensed>,
    /// The emulated network on the measurement, neighbour and index channels.
    edge: Edge,
    /// Realtime: the latest instant of any input that arrived (held inputs come due by it).
    clock: Tick,
    leader: Option<(VehicleId, State)>,
    merge: Option<(VehicleId, State)>,
    /// The sequence number of the latest update taken about each vehicle.
    update_seq: BTreeMap<VehicleId, u32>,
    /// The tick of the measurement last reported and its measured state (the event box
    /// centre).
    last_report: Option<(Tick, State)>,
    /// Realtime: the latest instant of the inputs taken and not yet decided on.
    pending_tick: Option<Tick>,
    u: f64,
    departed: bool,
    /// Lockstep: dropped from the queue; it acknowledges the instant that dropped it, then is
    /// finished (so that what it receives never depends on when its process exits).
    leaving: bool,
    finished: bool,
    barrier: Option<Barrier>,
    received: Received,
    /// Lockstep: the instant of the last `Go` released.
    decided_tick: Option<Tick>,
    last_index_tick: Option<Tick>,
    counters: VehicleCounters,
    trace: Vec<QpTraceLine>,
    keep_trace: bool,
    /// Every solve's time as clarabel measured it, microseconds (timing figures only).
    solve_us: Vec<f64>,
    /// Trace lines already handed out as observations.
    observed: usize,
}

impl Vehicle {
    /// A vehicle under the scenario's controller (`control.kind`): the paper's OCBF,
    /// event-triggered or time-driven by `mode`, unless the scenario names another.
    pub fn new(id: VehicleId, mode: Mode, clock: Clock, model: Model) -> Vehicle {
        let controller: Box<dyn Controller> = match model.controller {
            ControllerKind::Ocbf => Box::new(ocbf::Ocbf::new(mode, clock, &model)),
            ControllerKind::FullThrottle => {
                Box::new(full_throttle::FullThrottle::new(clock, &model))
            }
            ControllerKind::Idm => Box::new(idm::Idm::new(clock, &model)),
            ControllerKind::External => {
                let remote = Remote::new(mode, clock, &model);
                return Vehicle::with_decider(
                    id,
                    mode,
                    clock,
                    model,
                    Decider::Remote(Box::new(remote)),
                );
            }
        };
        Vehicle::with_controller(id, mode, clock, model, controller)
    }

    /// A vehicle under any controller; `mode` is the run's (it labels the QP trace).
    pub fn with_controller(
        id: VehicleId,
        mode: Mode,
        clock: Clock,
        model: Model,
        controller: Box<dyn Controller>,
    ) -> Vehicle {
        Vehicle::with_decider(id, mode, clock, model, Decider::Local(controller))
    }

    fn with_decider(
        id: VehicleId,
        mode: Mode,
        clock: Clock,
        model: Model,
        decider: Decider,
    ) -> Vehicle {
        let edge = Edge::new(
            model.network.clone(),
            &[Channel::Measurement, Channel::Neighbour, Channel::Index],
        );
        Vehicle {
            id,
            mode,
            lockstep: clock.is_lockstep(),
            shield: model.shield.then(|| Shield::new(&model)),
            decider,
            entry: None,
            place: None,
            own: None,
            arrived_own: None,
            sensed: None,
            edge,
            clock: 0,
            leader: None,
            merge: None,
            update_seq: BTreeMap::new(),
            last_report: None,
            pending_tick: None,
            u: 0.0,
            departed: false,
            leaving: false,
            finished: false,
            barrier: None,
            received: Received::default(),
            decided_tick: None,
            last_index_tick: None,
            counters: VehicleCounters::default(),
            trace: Vec::new(),
            keep_trace: true,
            solve_us: Vec::new(),
            observed: 0,
            model,
        }
    }

    /// Keep (default) or skip the QP trace; sweeps that never write it can save the memory.
    pub fn keep_trace(&mut self, keep: bool) {
        self.keep_trace = keep;
    }

    pub fn id(&self) -> VehicleId {
        self.id
    }

    /// Takes one input. In lockstep, the decision comes with the barrier that releases it (and is
    /// returned here); in realtime it waits for [`Role::on_idle`].
    fn ingest(&mut self, message: &Message) -> Result<Vec<Message>, Rejection> {
        let mut out = Vec::new();
        match message {
            Message::Measurement(_) | Message::NeighbourUpdate(_) | Message::Index(_) => {
                self.receive(message)?;
                if !self.lockstep {
                    self.take_released(self.clock);
                }
            }
            Message::Sync(Sync::Go {
                vehicle,
                tick,
                measurement,
                neighbour_updates,
                index_updates,
                own,
            }) => {
                if *vehicle != self.id {
                    return Err(Rejection::NotMine(*vehicle));
                }
                if self.barrier.is_some_and(|b| b.tick >= *tick) {
                    return Err(Rejection::Stale);
                }
                if let Some(m) = own {
                    if m.vehicle != self.id {
                        return Err(Rejection::NotMine(m.vehicle));
                    }
                    if m.tick != *measurement || m.tick > *tick {
                        return Err(Rejection::WrongInstant);
                    }
                    // The measurement the Go carries (lockstep) is taken as if it had come on
                    // its own, emulated network included; a copy of one that already reached
                    // the vehicle on `measurement/<vid>` changes nothing.
                    if self.arrived_own.is_none_or(|t| t < m.tick) {
                        self.receive(&Message::Measurement(*m))?;
                    }
                }
                self.barrier = Some(Barrier {
                    tick: *tick,
                    measurement: *measurement,
                    neighbour_updates: *neighbour_updates,
                    index_updates: *index_updates,
                });
            }
            Message::Sync(Sync::End { .. }) => {
                self.finished = true;
            }
            Message::ControlReply(r) => self.on_control_reply(r, &mut out)?,
            Message::Sensed(s) => {
                if s.vehicle != self.id {
                    return Err(Rejection::NotMine(s.vehicle));
                }
                if self.sensed.is_some_and(|o| o.tick >= s.tick) {
                    return Err(Rejection::Stale);
                }
                self.sensed = Some(*s);
            }
            _ => return Err(Rejection::Unexpected),
        }
        if self.lockstep {
            self.try_release(&mut out);
        }
        Ok(out)
    }

    /// An input reached the process: count it, advance the clock to its instant and hand it to
    /// the emulated network, which delivers it now or later (or never).
    fn receive(&mut self, message: &Message) -> Result<(), Rejection> {
        let tick = self.arrive(message)?;
        self.clock = self.clock.max(tick);
        if self.edge.admit(message) == Admit::Deliver {
            self.take(message)?;
        }
        Ok(())
    }

    /// An input reached the process: check it is addressed here and count it for the lockstep
    /// barrier (whatever the emulated network does with it next). Its instant.
    fn arrive(&mut self, message: &Message) -> Result<Tick, Rejection> {
        match message {
            Message::Measurement(m) => {
                if m.vehicle != self.id {
                    return Err(Rejection::NotMine(m.vehicle));
                }
                self.arrived_own = Some(self.arrived_own.map_or(m.tick, |t| t.max(m.tick)));
                Ok(m.tick)
            }
            Message::NeighbourUpdate(n) => {
                if n.to != self.id {
                    return Err(Rejection::NotMine(n.to));
                }
                self.count_input(n.tick, |r| r.neighbour_updates += 1);
                Ok(n.tick)
            }
            Message::Index(i) => {
                if i.vehicle != self.id {
                    return Err(Rejection::NotMine(i.vehicle));
                }
                self.count_input(i.tick, |r| r.index_updates += 1);
                Ok(i.tick)
            }
            _ => Err(Rejection::Unexpected),
        }
    }

    /// Takes an input the network delivered.
    fn take(&mut self, message: &Message) -> Result<(), Rejection> {
        match message {
            Message::Measurement(m) => {
                self.on_measurement(m)?;
                self.note_pending(m.tick);
            }
            Message::NeighbourUpdate(n) => {
                let missed = self.note_update_seq(n);
                self.on_neighbour(n, missed)?;
                // A decision is stamped with the instant of the own measurement it uses: the
                // neighbour's report may come from another plant whose clock runs ahead, and a
                // command stamped with that plant's tick would be refused by this one's.
                if let Some(own) = self.own {
                    self.note_pending(own.tick);
                }
            }
            Message::Index(i) => self.on_index(i)?,
            _ => return Err(Rejection::Unexpected),
        }
        Ok(())
    }

    /// Takes the inputs the emulated network held until instant `now`. One that is no longer of
    /// use (stale, or about a neighbour that changed meanwhile) is simply dropped.
    fn take_released(&mut self, now: Tick) {
        for m in self.edge.release(now) {
            let _ = self.take(&m);
        }
    }

    /// Realtime: decides on everything taken since the last decision (nothing in lockstep).
    fn decide_pending(&mut self) -> Vec<Message> {
        let mut out = Vec::new();
        if self.awaiting_reply() {
            // What came meanwhile is decided on once the answer is in.
            return out;
        }
        if let Some(tick) = self.pending_tick.take() {
            self.decide(tick, &mut out);
        }
        out
    }

    fn note_pending(&mut self, tick: Tick) {
        if !self.lockstep {
            self.pending_tick = Some(self.pending_tick.map_or(tick, |t| t.max(tick)));
        }
    }

    fn count_input(&mut self, tick: Tick, kind: fn(&mut Received)) {
        if tick < self.received.tick {
            // News of an earlier instant than the one being counted: no barrier waits for it.
            return;
        }
        if self.received.tick != tick {
            self.received = Received {
                tick,
                ..Received::default()
            };
        }
        kind(&mut self.received);
    }

    fn on_measurement(&mut self, m: &Measurement) -> Result<(), Rejection> {
        if self.own.is_some_and(|o| o.tick >= m.tick) {
            return Err(Rejection::Stale);
        }
        self.check_decided_on_own();
        self.entry.get_or_insert(*m);
        if let Some(c) = self.decider.local() {
            c.on_measurement(m);
        }
        if m.departed {
            self.departed = true;
        }
        self.own = Some(*m);
        Ok(())
    }

    /// Lockstep: a measurement about to be replaced that the controller should have decided on
    /// (event-triggered: it showed an own event; see [`VehicleCounters::missed_events`]).
    fn check_decided_on_own(&mut self) {
        let Some(prev) = self.own else { return };
        if !self.lockstep || self.finished || self.leaving {
            return;
        }
        let undecided = self.decided_tick.is_none_or(|t| t < prev.tick);
        let anchor = self.last_report.map(|(_, s)| s);
        let me = State::new(prev.x, prev.v);
        let trigger = self
            .decider
            .local()
            .is_some_and(|c| c.missed(prev.tick, me, anchor));
        if undecided && trigger {
            self.counters.missed_events += 1;
        }
    }

    /// Counts the updates about `n.about` lost before `n` (sequence 0: not numbered, as from a
    /// bridge that does not number them); true if any was.
    fn note_update_seq(&mut self, n: &NeighbourUpdate) -> bool {
        if n.seq == 0 {
            return false;
        }
        let last = self.update_seq.insert(n.about, n.seq).unwrap_or(0);
        let missed = n.seq.saturating_sub(last + 1) as u64;
        self.counters.missed_updates += missed;
        missed > 0
    }

    /// A neighbour's new state. `missed`: updates about it were lost before this one, so the
    /// current QP may guard a box that neighbour has long left: re-solve, whatever the cascade
    /// rule says.
    fn on_neighbour(&mut self, n: &NeighbourUpdate, missed: bool) -> Result<(), Rejection> {
        self.adopt_relation(n);
        let place = self.place.ok_or(Rejection::NotANeighbour(n.about))?;
        let state = State::new(n.x, n.v);
        match n.neighbour {
            Neighbour::Leader if place.leader == Some(n.about) => {
                self.leader = Some((n.about, state));
            }
            Neighbour::Merge if place.merge == Some(n.about) => {
                self.merge = Some((n.about, state));
            }
            _ => return Err(Rejection::NotANeighbour(n.about)),
        }
        if let Some(c) = self.decider.local() {
            c.on_neighbour(n.neighbour, state, missed);
        }
        Ok(())
    }

    /// The coordinator addresses updates by its queue table. An update naming a neighbour this
    /// vehicle does not know, sent after the latest index update it took, means that the index
    /// update telling it so was lost (or is late): it takes the relation from the update (a
    /// relation change, so it re-solves) rather than ignore a vehicle it must guard. It never
    /// forgets a neighbour this way: a lost update that removed one only leaves it guarding a
    /// vehicle it no longer needs to.
    fn adopt_relation(&mut self, n: &NeighbourUpdate) {
        let newer = self.last_index_tick.is_none_or(|t| n.tick > t);
        if !newer || self.leaving || self.finished {
            return;
        }
        let mut place = self.place.unwrap_or(Place {
            index: 0,
            leader: None,
            merge: None,
        });
        let slot = match n.neighbour {
            Neighbour::Leader => &mut place.leader,
            Neighbour::Merge => &mut place.merge,
        };
        if *slot == Some(n.about) {
            return;
        }
        *slot = Some(n.about);
        match n.neighbour {
            Neighbour::Leader => self.leader = None,
            Neighbour::Merge => self.merge = None,
        }
        if let Some(c) = self.decider.local() {
            c.on_neighbour_forgotten(n.neighbour);
            c.on_relation_changed();
        }
        self.counters.relations_adopted += 1;
        self.place = Some(place);
    }

    fn on_index(&mut self, i: &IndexUpdate) -> Result<(), Rejection> {
        if self.last_index_tick.is_some_and(|t| t > i.tick) {
            return Err(Rejection::Stale);
        }
        self.last_index_tick = Some(i.tick);
        if i.index < 0 {
            self.place = None;
            if self.lockstep {
                self.leaving = true;
            } else {
                self.finished = true;
            }
            return Ok(());
        }
        let new = Place {
            index: i.index as usize,
            leader: i.leader,
            merge: i.merge,
        };
        if let Some(old) = self.place {
            if old.leader != new.leader || old.merge != new.merge {
                if let Some(c) = self.decider.local() {
                    c.on_relation_changed();
                }
            }
        }
        if self.leader.is_some_and(|(id, _)| Some(id) != new.leader) {
            self.leader = None;
            if let Some(c) = self.decider.local() {
                c.on_neighbour_forgotten(Neighbour::Leader);
            }
        }
        if self.merge.is_some_and(|(id, _)| Some(id) != new.merge) {
            self.merge = None;
            if let Some(c) = self.decider.local() {
                c.on_neighbour_forgotten(Neighbour::Merge);
            }
        }
        self.place = Some(new);
        Ok(())
    }

    fn try_release(&mut self, out: &mut Vec<Message>) {
        let Some(b) = self.barrier else { return };
        let r = self.received;
        let measured = self.arrived_own.is_some_and(|t| t >= b.measurement)
            && (!self.model.controller.senses()
                || self.sensed.is_some_and(|s| s.tick >= b.measurement));
        let updates = if b.neighbour_updates > 0 || b.index_updates > 0 {
            r.tick == b.tick
                && r.neighbour_updates >= b.neighbour_updates
                && r.index_updates >= b.index_updates
        } else {
            true
        };
        let ready = measured && updates;
        if !ready {
            return;
        }
        self.barrier = None;
        self.decided_tick = Some(b.tick);
        self.take_released(b.tick);
        if self.leaving {
            self.finished = true;
            out.push(Message::Sync(Sync::Decided {
                vehicle: self.id,
                tick: b.tick,
                reports: 0,
                commands: 0,
            }));
            return;
        }
        let before = (self.counters.reports, self.counters.commands);
        self.decide(b.tick, out);
        if self.awaiting_reply() {
            // An external controller's answer completes the instant (`on_control_reply`).
            return;
        }
        self.decided(b.tick, before, out);
    }

    /// Lockstep: the instant `tick` is decided, with the reports and commands sent since
    /// `before`.
    fn decided(&mut self, tick: Tick, before: (u64, u64), out: &mut Vec<Message>) {
        out.push(Message::Sync(Sync::Decided {
            vehicle: self.id,
            tick,
            reports: (self.counters.reports - before.0) as u32,
            commands: (self.counters.commands - before.1) as u32,
        }));
    }

    /// A query to an external controller is out.
    fn awaiting_reply(&self) -> bool {
        matches!(&self.decider, Decider::Remote(r) if r.is_awaiting())
    }

    /// What came of the query out: apply its decision at the instant it was asked for (in
    /// lockstep, that instant is then decided).
    fn on_control_reply(
        &mut self,
        reply: &ControlReply,
        out: &mut Vec<Message>,
    ) -> Result<(), Rejection> {
        let Decider::Remote(remote) = &mut self.decider else {
            return Err(Rejection::Unexpected);
        };
        let (asked, decision) = remote.answer(self.id, reply, &self.model)?;
        if self.finished {
            return Ok(());
        }
        let before = (self.counters.reports, self.counters.commands);
        self.apply(asked.tick, &asked.situation, decision, out);
        if self.lockstep {
            self.decided(asked.tick, before, out);
        }
        Ok(())
    }

    /// Hands the controller what the vehicle knows at instant `tick`, and sends and counts what
    /// it decided. Nothing to decide on before the first own measurement, nor once finished.
    fn decide(&mut self, tick: Tick, out: &mut Vec<Message>) {
        let Some(own) = self.own else {
            return;
        };
        if self.finished {
            return;
        }
        let situation = Situation {
            tick,
            own,
            place: self.place,
            leader: self.leader,
            merge: self.merge,
            last_report: self.last_report,
            departed: self.departed,
            // The latest reading (lockstep: of the measurement decided on, which the barrier
            // waited for; realtime: it may trail the measurement by a sensing period, as a
            // real sensor loop's would).
            sensed: self.sensed,
        };
        let decision = match &mut self.decider {
            Decider::Local(c) => c.decide(&situation),
            Decider::Remote(remote) => {
                let entry = self.entry.map(|e| Entry {
                    t: e.t,
                    x: e.x,
                    v: e.v,
                });
                let q = remote.ask(self.id, &situation, entry, self.u);
                out.push(Message::ControlQuery(q));
                return;
            }
        };
        self.apply(tick, &situation, decision, out);
    }

    /// Counts a decision, and sends what it says: its command (through the shield, if on)
    /// and its report.
    fn apply(
        &mut self,
        tick: Tick,
        situation: &Situation,
        decision: Decision,
        out: &mut Vec<Message>,
    ) {
        let own = situation.own;
        self.count(tick, &own, &decision);
        if let Some(u) = decision.command {
            let u = match &self.shield {
                Some(shield) => {
                    let shielded = if situation.neighbour_unheard() {
                        shield.brake(u)
                    } else {
                        shield.filter(u, situation.me(), &situation.neighbours())
                    };
                    self.counters.shield.add(&shielded);
                    shielded.u
                }
                None => u,
            };
            self.command(tick, u, own.stamp_us, out);
        }
        if decision.report {
            self.report(tick, own, out);
        }
    }

    /// The figures of one decision: its events, its QP, its trace.
    fn count(&mut self, tick: Tick, own: &Measurement, decision: &Decision) {
        let c = &mut self.counters;
        c.events.add(&decision.events);
        c.unheard_neighbour += decision.unheard_neighbour as u64;
        let Some(Solve {
            status,
            records,
            infeasible_in_safe_set,
        }) = &decision.solve
        else {
            return;
        };
        c.qp_solved += 1;
        c.qp_aux += records.iter().filter(|r| !r.decides).count() as u64;
        match status {
            QpStatus::Solved => {}
            QpStatus::Infeasible => {
                c.qp_infeasible += 1;
                let deciding = records.iter().find(|r| r.decides);
                let by = match deciding {
                    Some(r) => r
                        .input
                        .blocking()
                        .unwrap_or_else(|| "numerical".to_string()),
                    // An external controller said only that its QP was infeasible.
                    None => "external".to_string(),
                };
                *c.infeasible_by_constraint.entry(by).or_default() += 1;
                let entered = self.entry.map_or(own.t, |e| e.t);
                let phase = if own.t - entered < 1.0 {
                    "first_second"
                } else {
                    "later"
                };
                *c.infeasible_by_phase.entry(phase.into()).or_default() += 1;
                c.infeasible_in_safe_set += *infeasible_in_safe_set as u64;
            }
            QpStatus::Failed => c.qp_failed += 1,
        }
        self.solve_us
            .extend(records.iter().map(|r| r.solution.solve_us));
        if self.keep_trace {
            for record in records {
                self.trace.push(QpTraceLine {
                    t: own.t,
                    tick,
                    vehicle: self.id,
                    mode: self.mode,
                    record: *record,
                });
            }
        }
    }

    /// Holds `u` from now on and tells the plant, answering the measurement stamped `stamp_us`.
    fn command(&mut self, tick: Tick, u: f64, stamp_us: u64, out: &mut Vec<Message>) {
        self.u = u;
        self.counters.commands += 1;
        out.push(Message::Command(Command {
            vehicle: self.id,
            tick,
            u,
            stamp_us,
        }));
    }

    fn report(&mut self, tick: Tick, m: Measurement, out: &mut Vec<Message>) {
        self.last_report = Some((m.tick, State::new(m.x, m.v)));
        self.counters.reports += 1;
        out.push(Message::StateReport(StateReport {
            vehicle: self.id,
            tick,
            seq: self.counters.reports as u32,
            t: m.t,
            x: m.x,
            v: m.v,
        }));
    }
}

impl Role for Vehicle {
    type Figures = VehicleFigures;

    /// A vehicle publishes nothing until its first measurement.
    fn start(&mut self, _now: Now) -> Vec<Message> {
        Vec::new()
    }

    fn handle(&mut self, message: &Message, _now: Now) -> Result<Vec<Message>, Rejection> {
        self.ingest(message)
    }

    fn on_idle(&mut self) -> Vec<Message> {
        self.decide_pending()
    }

    /// Dropped from the queue or told the run ended: the process may exit.
    fn is_done(&self) -> bool {
        self.finished
    }

    /// The deciding QPs solved since the last call (from the QP trace: none without it).
    fn observations(&mut self) -> Vec<Observation> {
        let from = self.observed.min(self.trace.len());
        self.observed = self.trace.len();
        self.trace[from..]
            .iter()
            .filter(|l| l.record.decides)
            .map(|l| Observation::Solve {
                vehicle: l.vehicle,
                tick: l.tick,
                t: l.t,
                status: l.record.solution.status,
                u: l.record.solution.u,
                iterations: l.record.solution.iterations,
            })
            .collect()
    }

    fn figures(&mut self) -> VehicleFigures {
        let mut counters = self.counters.clone();
        if let Decider::Remote(r) = &self.decider {
            counters.external = r.counts.clone();
        }
        VehicleFigures {
            id: self.id,
            counters,
            solve_us: self.solve_us.clone(),
            trace: std::mem::take(&mut self.trace),
            network: self.edge.counts().clone(),
            qp_verify: self.decider.local().and_then(|c| c.qp_verify()),
            controller_losses: match &self.decider {
                Decider::Remote(r) => r.losses.clone(),
                Decider::Local(_) => Vec::new(),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    //! Feed messages, assert exactly what comes out (smoltcp style).

    use super::*;
    use mergebed_common::scenario::Cascade;
    use mergebed_protocol::Road;

    use mergebed_common::testing::lab5_model as model;

    fn vehicle(mode: Mode, clock: Clock) -> Vehicle {
        Vehicle::new(2, mode, clock, model())
    }

    fn meas(vehicle: VehicleId, tick: Tick, x: f64, v: f64) -> Message {
        Message::Measurement(Measurement {
            vehicle,
            road: Road::Main,
            tick,
            t: tick as f64 / 60.0,
            x,
            v,
            departed: false,
            stamp_us: 0,
        })
    }

    fn index(tick: Tick, index: i32, leader: Option<VehicleId>) -> Message {
        Message::Index(IndexUpdate {
            vehicle: 2,
            tick,
            index,
            leader,
            merge: None,
        })
    }

    fn leader_state(tick: Tick, x: f64, v: f64) -> Message {
        Message::NeighbourUpdate(NeighbourUpdate {
            to: 2,
            about: 1,
            neighbour: Neighbour::Leader,
            tick,
            seq: 0,
            t: tick as f64 / 60.0,
            x,
            v,
        })
    }

    fn go(tick: Tick, measurement: Tick, neighbour_updates: u32, index_updates: u32) -> Message {
        Message::Sync(Sync::Go {
            vehicle: 2,
            tick,
            measurement,
            neighbour_updates,
            index_updates,
            own: None,
        })
    }

    /// A `Go` that carries the measurement it names (`meas` message), as the coordinator sends.
    fn go_with(tick: Tick, own: Message, neighbour_updates: u32, index_updates: u32) -> Message {
        let Message::Measurement(m) = own else {
            unreachable!()
        };
        Message::Sync(Sync::Go {
            vehicle: 2,
            tick,
            measurement: m.tick,
            neighbour_updates,
            index_updates,
            own: Some(m),
        })
    }

    /// Lockstep tick 0: vehicle 2 enters behind leader 1 (2 m ahead, both at 0.5 m/s) and may
    /// decide.
    fn entry_behind_leader() -> [Message; 4] {
        [
            index(0, 2, Some(1)),
            leader_state(0, 2.0, 0.5),
            meas(2, 0, 0.0, 0.5),
            go(0, 0, 1, 1),
        ]
    }

    /// The kinds of what came out, in order: C(ommand), R(eport), D(ecided r/c).
    fn kinds(out: &[Message]) -> Vec<String> {
        out.iter()
            .map(|m| match m {
                Message::Command(_) => "C".to_string(),
                Message::StateReport(_) => "R".to_string(),
                Message::Sync(Sync::Decided {
                    reports, commands, ..
                }) => format!("D{reports}/{commands}"),
                other => format!("{other:?}"),
            })
            .collect()
    }

    fn feed(v: &mut Vehicle, inputs: &[Message]) -> Vec<Message> {
        let mut out = Vec::new();
        for m in inputs {
            out.extend(v.handle(m, None).unwrap());
        }
        out
    }

    #[test]
    fn an_idm_vehicle_decides_in_lockstep_only_with_its_sensor_reading_and_never_reports() {
        let s = mergebed_common::testing::lab5()
            .with_overrides(&["control.kind=\"idm\"".to_string()])
            .unwrap();
        let sensed = |tick, gap: f64| {
            Message::Sensed(Sensed {
                vehicle: 2,
                tick,
                ahead: Some(mergebed_protocol::wire::Echo { gap, v: 0.2 }),
                beside: None,
            })
        };
        for sensed_first in [false, true] {
            let mut v = Vehicle::new(2, Mode::Time, Clock::Lockstep, Model::from_scenario(&s));
            let mut inputs = vec![index(0, 1, Some(1)), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)];
            if sensed_first {
                inputs.insert(0, sensed(0, 0.3));
                let out = feed(&mut v, &inputs);
                assert_eq!(kinds(&out), ["C", "D0/1"]);
                let Message::Command(c) = &out[0] else {
                    unreachable!()
                };
                // 0.3 m behind a slower robot: the IDM brakes.
                assert!(c.u < 0.0, "{}", c.u);
            } else {
                assert!(
                    feed(&mut v, &inputs).is_empty(),
                    "no decision without the reading"
                );
                assert_eq!(kinds(&feed(&mut v, &[sensed(0, 0.3)])), ["C", "D0/1"]);
            }
            // Another vehicle's reading, or an old one, is refused.
            let other = Message::Sensed(Sensed {
                vehicle: 3,
                tick: 2,
                ahead: None,
                beside: None,
            });
            assert_eq!(v.handle(&other, None), Err(Rejection::NotMine(3)));
            assert_eq!(v.handle(&sensed(0, 1.0), None), Err(Rejection::Stale));
        }
    }

    #[test]
    fn lockstep_decides_when_the_barrier_is_complete_whatever_the_order() {
        let inputs = [index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)];
        for order in [[0, 1, 2], [2, 0, 1], [1, 2, 0], [2, 1, 0]] {
            let mut v = vehicle(Mode::Event, Clock::Lockstep);
            let mut out = Vec::new();
            for (n, &i) in order.iter().enumerate() {
                let got = v.handle(&inputs[i], None).unwrap();
                if n < 2 {
                    assert!(
                        got.is_empty(),
                        "{order:?}: decided before the barrier filled"
                    );
                }
                out.extend(got);
            }
            // Entry: one QP, its command, the report of the state it used, the acknowledgement.
            assert_eq!(kinds(&out), ["C", "R", "D1/1"], "{order:?}");
            let Message::Command(c) = &out[0] else {
                unreachable!()
            };
            assert_eq!((c.vehicle, c.tick), (2, 0));
        }
    }

    #[test]
    fn a_go_that_carries_the_measurement_decides_on_it_as_if_it_had_come_alone() {
        // The same instants, the measurement once on its own and once inside the Go.
        let alone = [
            vec![index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
            vec![meas(2, 2, 0.3, 0.5), go(2, 2, 0, 0)],
        ];
        let inside = [
            vec![index(0, 1, None), go_with(0, meas(2, 0, 0.0, 0.5), 0, 1)],
            vec![go_with(2, meas(2, 2, 0.3, 0.5), 0, 0)],
        ];
        let mut a = vehicle(Mode::Event, Clock::Lockstep);
        let mut b = vehicle(Mode::Event, Clock::Lockstep);
        for (x, y) in alone.iter().zip(&inside) {
            let (x, y) = (feed(&mut a, x), feed(&mut b, y));
            assert_eq!(x, y);
            assert!(kinds(&x).contains(&"C".to_string()), "{x:?}");
        }
        // A copy of a measurement already in changes nothing; one of another instant than the
        // Go names, or of another vehicle, is refused with the Go.
        let mut c = vehicle(Mode::Event, Clock::Lockstep);
        feed(&mut c, &[index(0, 1, None), meas(2, 0, 0.0, 0.5)]);
        let out = feed(&mut c, &[go_with(0, meas(2, 0, 0.0, 0.5), 0, 1)]);
        assert_eq!(kinds(&out), ["C", "R", "D1/1"]);
        let Message::Sync(Sync::Go { own, .. }) = go_with(2, meas(2, 2, 0.3, 0.5), 0, 0) else {
            unreachable!()
        };
        let wrong = |measurement, vehicle| {
            let mut m = own.unwrap();
            m.vehicle = vehicle;
            Message::Sync(Sync::Go {
                vehicle: 2,
                tick: 2,
                measurement,
                neighbour_updates: 0,
                index_updates: 0,
                own: Some(m),
            })
        };
        assert_eq!(c.handle(&wrong(1, 2), None), Err(Rejection::WrongInstant));
        assert_eq!(c.handle(&wrong(2, 3), None), Err(Rejection::NotMine(3)));
    }

    #[test]
    fn a_go_without_expected_inputs_releases_at_once() {
        let mut v = vehicle(Mode::Event, Clock::Lockstep);
        feed(
            &mut v,
            &[index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
        );
        // Instant 2: measured, still inside its box: no event, nothing but the acknowledgement.
        let out = feed(&mut v, &[meas(2, 2, 0.02, 0.5), go(2, 2, 0, 0)]);
        assert_eq!(kinds(&out), ["D0/0"]);
        // A Go at an instant that does not measure it decides on the measurement it names.
        let out = feed(&mut v, &[go(4, 2, 0, 0)]);
        assert_eq!(kinds(&out), ["D0/0"]);
    }

    #[test]
    fn a_go_waits_for_the_measurement_it_names_even_from_an_earlier_instant() {
        let mut v = vehicle(Mode::Time, Clock::Lockstep);
        feed(
            &mut v,
            &[index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
        );
        // Tick 2 measured it without a Go (nothing to decide then); the Go of the Delta instant
        // 3 names that measurement and arrives first: the vehicle waits for it.
        assert!(feed(&mut v, &[go(3, 2, 0, 0)]).is_empty());
        let out = feed(&mut v, &[meas(2, 2, 0.01, 0.5)]);
        assert_eq!(kinds(&out), ["C", "R", "D1/1"]);
        let Message::StateReport(r) = &out[1] else {
            unreachable!()
        };
        assert_eq!(
            (r.tick, r.x),
            (3, 0.01),
            "decided at 3 on the measurement of 2"
        );
    }

    #[test]
    fn an_own_event_replaced_without_a_go_is_counted_as_missed() {
        let s = model().s;
        let mut v = vehicle(Mode::Event, Clock::Lockstep);
        feed(
            &mut v,
            &[index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
        );
        // Inside the box, no Go: fine. Outside the box, no Go, then replaced: missed.
        feed(&mut v, &[meas(2, 2, 0.5 * s.x, 0.5)]);
        feed(&mut v, &[meas(2, 4, 0.5 * s.x, 0.5)]);
        assert_eq!(v.figures().counters.missed_events, 0);
        feed(&mut v, &[meas(2, 6, 2.0 * s.x, 0.5)]);
        feed(&mut v, &[meas(2, 8, 2.0 * s.x, 0.5), go(8, 8, 0, 0)]);
        assert_eq!(v.figures().counters.missed_events, 1);
        // Decided on: nothing missed.
        feed(&mut v, &[meas(2, 10, 2.0 * s.x, 0.5)]);
        assert_eq!(v.figures().counters.missed_events, 1);
    }

    /// A controller of the test's own: commands `u` and reports at every decision, and notes
    /// what the driver told it.
    struct Scripted {
        u: f64,
        seen: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
    }

    impl Controller for Scripted {
        fn on_measurement(&mut self, m: &Measurement) {
            self.seen.lock().unwrap().push(format!("M{}", m.tick));
        }
        fn on_neighbour(&mut self, which: Neighbour, state: State, missed: bool) {
            self.seen.lock().unwrap().push(format!(
                "N{which:?}@{}{}",
                state.x,
                if missed { "!" } else { "" }
            ));
        }
        fn on_relation_changed(&mut self) {
            self.seen.lock().unwrap().push("relation".into());
        }
        fn decide(&mut self, s: &Situation) -> Decision {
            self.seen.lock().unwrap().push(format!(
                "decide@{} on M{} leader {:?} reported {:?}",
                s.tick,
                s.own.tick,
                s.leader.map(|(id, _)| id),
                s.last_report.map(|(t, _)| t)
            ));
            Decision {
                command: Some(self.u),
                report: true,
                ..Decision::default()
            }
        }
    }

    #[test]
    fn the_role_drives_any_controller_and_sends_what_it_decides() {
        let seen = std::sync::Arc::default();
        let controller = Box::new(Scripted {
            u: 0.25,
            seen: std::sync::Arc::clone(&seen),
        });
        let mut v = Vehicle::with_controller(2, Mode::Event, Clock::Lockstep, model(), controller);
        let out = feed(
            &mut v,
            &[
                index(0, 2, Some(1)),
                leader_state(0, 2.0, 0.5),
                meas(2, 0, 0.0, 0.5),
                go(0, 0, 1, 1),
            ],
        );
        assert_eq!(kinds(&out), ["C", "R", "D1/1"]);
        let Message::Command(c) = &out[0] else {
            unreachable!()
        };
        assert_eq!((c.vehicle, c.tick, c.u), (2, 0, 0.25));
        // The next decision knows what it reported; no QP was solved, none is counted.
        feed(&mut v, &[meas(2, 2, 0.01, 0.5), go(2, 2, 0, 0)]);
        assert_eq!(
            *seen.lock().unwrap(),
            [
                "NLeader@2",
                "M0",
                "decide@0 on M0 leader Some(1) reported None",
                "M2",
                "decide@2 on M2 leader Some(1) reported Some(0)",
            ]
        );
        let f = v.figures();
        assert_eq!((f.counters.commands, f.counters.reports), (2, 2));
        assert_eq!((f.counters.qp_solved, f.trace.len()), (0, 0));
    }

    #[test]
    fn event_mode_solves_only_on_events() {
        let mut v = vehicle(Mode::Event, Clock::Lockstep);
        feed(
            &mut v,
            &[index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
        );
        let s = model().s;
        // Just inside the box around the last report (x = 0, v = 0.5): no event.
        let out = feed(&mut v, &[meas(2, 2, 0.9 * s.x, 0.5), go(2, 2, 0, 0)]);
        assert_eq!(kinds(&out), ["D0/0"]);
        // On its edge: event 1 (own state), one QP, re-centred box.
        let out = feed(&mut v, &[meas(2, 4, s.x, 0.5), go(4, 4, 0, 0)]);
        assert_eq!(kinds(&out), ["C", "R", "D1/1"]);
        assert_eq!(v.counters.events.own, 1);
        // A new state of its leader is event 2.
        let out = feed(
            &mut v,
            &[
                index(6, 2, Some(1)),
                leader_state(6, 2.0, 0.5),
                meas(2, 6, s.x, 0.5),
                go(6, 6, 1, 1),
            ],
        );
        assert_eq!(kinds(&out), ["C", "R", "D1/1"]);
        assert_eq!(v.counters.events.leader, 1);
        assert_eq!(v.counters.events.relation, 1, "the leader changed");
        assert_eq!(v.counters.qp_solved, 3);
    }

    #[test]
    fn time_driven_solves_at_every_delta_instant_and_only_there() {
        let mut v = vehicle(Mode::Time, Clock::Lockstep);
        feed(
            &mut v,
            &[index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
        );
        let qp_every = model().timebase.qp_every;
        assert_eq!(qp_every, 3);
        // Sensing every 2 ticks, QPs every 3: tick 2 is not a QP instant, tick 3 is.
        let out = feed(&mut v, &[meas(2, 2, 0.01, 0.5), go(2, 2, 0, 0)]);
        assert_eq!(kinds(&out), ["D0/0"]);
        let out = feed(&mut v, &[go(3, 2, 0, 0)]);
        assert_eq!(kinds(&out), ["C", "R", "D1/1"]);
    }

    #[test]
    fn realtime_takes_every_queued_input_then_decides_once() {
        let mut v = vehicle(Mode::Event, Clock::Realtime);
        for m in [
            index(0, 2, Some(1)),
            meas(2, 0, 0.0, 0.5),
            leader_state(0, 2.0, 0.5),
        ] {
            assert!(
                v.handle(&m, Some(5)).unwrap().is_empty(),
                "realtime waits for idle"
            );
        }
        assert_eq!(kinds(&v.on_idle()), ["C", "R"]);
        assert_eq!(v.counters.qp_solved, 1);
        // Nothing new: idle again decides nothing.
        assert!(v.on_idle().is_empty());
        // Two updates of a slowing leader in one batch: one QP.
        v.handle(&leader_state(2, 2.1, 0.4), None).unwrap();
        v.handle(&leader_state(4, 2.2, 0.3), None).unwrap();
        assert_eq!(kinds(&v.on_idle()), ["C", "R"]);
        assert_eq!(v.counters.qp_solved, 2);
    }

    #[test]
    fn cascade_free_a_vehicle_standing_still_hears_every_move_of_its_leader() {
        let mut v = vehicle(Mode::Event, Clock::Lockstep);
        feed(
            &mut v,
            &[
                index(0, 2, Some(1)),
                leader_state(0, 0.5, 0.0),
                meas(2, 0, 0.0, 0.0),
                go(0, 0, 1, 1),
            ],
        );
        assert_eq!(v.counters.qp_solved, 1);
        // It stands still (its own box never moves); the leader moves on: it must re-solve,
        // or it would wait for ever.
        feed(
            &mut v,
            &[
                leader_state(2, 0.8, 0.5),
                meas(2, 2, 0.0, 0.0),
                go(2, 2, 1, 0),
            ],
        );
        assert_eq!(v.counters.qp_solved, 2);
    }

    #[test]
    fn cascade_free_a_leader_moving_on_needs_no_resolve_under_the_papers_rule_it_does() {
        for (cascade, solves) in [(Cascade::Guarded, 1), (Cascade::Paper, 2)] {
            let mut m = model();
            m.cascade = cascade;
            m.guard_margin = match cascade {
                Cascade::Paper => mergebed_common::scenario::XV { x: 0.0, v: 0.0 },
                Cascade::Guarded => m.guard_margin,
            };
            let mut v = Vehicle::new(2, Mode::Event, Clock::Lockstep, m);
            feed(&mut v, &entry_behind_leader());
            // The leader re-centred its box further on, at the same speed.
            let out = feed(
                &mut v,
                &[
                    leader_state(2, 2.3, 0.5),
                    meas(2, 2, 0.01, 0.5),
                    go(2, 2, 1, 0),
                ],
            );
            assert_eq!(
                v.counters.qp_solved,
                solves,
                "{cascade:?}: {:?}",
                kinds(&out)
            );
            // The first report of a neighbour always counts (nothing was guarded yet).
            assert_eq!(v.counters.events.leader, solves, "{cascade:?}");
        }
    }

    #[test]
    fn a_neighbours_update_is_judged_on_the_measurement_decided_on_whatever_came_first() {
        // Past the merging point (cascade-free rule) a leader's news calls for nothing. The
        // instant's measurement that says so may come before the update or after it (in
        // lockstep it comes inside the Go, after the instant's updates): the same decision.
        let own = |departed: bool| {
            let Message::Measurement(mut m) = meas(2, 2, 0.01, 0.5) else {
                unreachable!()
            };
            m.departed = departed;
            Message::Measurement(m)
        };
        let update = leader_state(2, 2.6, 0.1);
        for departed in [false, true] {
            let mut decisions = Vec::new();
            for lockstep_order in [
                vec![own(departed), update.clone(), go(2, 2, 1, 0)],
                vec![update.clone(), go_with(2, own(departed), 1, 0)],
            ] {
                let mut v = vehicle(Mode::Event, Clock::Lockstep);
                feed(&mut v, &entry_behind_leader());
                let out = feed(&mut v, &lockstep_order);
                decisions.push((kinds(&out), v.counters.events.leader));
            }
            for realtime_batch in [
                [own(departed), update.clone()],
                [update.clone(), own(departed)],
            ] {
                let mut v = vehicle(Mode::Event, Clock::Realtime);
                // Realtime: the same inputs without the Go.
                feed(&mut v, &entry_behind_leader()[..3]);
                v.on_idle();
                feed(&mut v, &realtime_batch);
                let out = v.on_idle();
                decisions.push((kinds(&out), v.counters.events.leader));
            }
            let (lockstep, realtime) = decisions.split_at(2);
            assert_eq!(
                lockstep[0], lockstep[1],
                "departed {departed}: {decisions:?}"
            );
            assert_eq!(
                realtime[0], realtime[1],
                "departed {departed}: {decisions:?}"
            );
            // The update left what the QP guards: before the merging point it is an event
            // (a QP and its report), past it nothing.
            let expected = if departed { 1 } else { 2 };
            assert_eq!(
                lockstep[0].1, expected,
                "departed {departed}: {decisions:?}"
            );
            assert_eq!(
                realtime[0].1, expected,
                "departed {departed}: {decisions:?}"
            );
        }
    }

    fn numbered(message: Message, seq: u32) -> Message {
        match message {
            Message::NeighbourUpdate(n) => Message::NeighbourUpdate(NeighbourUpdate { seq, ..n }),
            other => other,
        }
    }

    #[test]
    fn a_gap_in_the_update_numbers_makes_the_next_update_an_event() {
        // As in the cascade-free test above, the leader moving on needs no re-solve: unless
        // updates about it were lost in between (then the QP guarded a box it may have left).
        for (seq, solves, missed) in [(2, 1, 0), (5, 2, 3)] {
            let mut v = vehicle(Mode::Event, Clock::Lockstep);
            feed(
                &mut v,
                &[
                    index(0, 2, Some(1)),
                    numbered(leader_state(0, 2.0, 0.5), 1),
                    meas(2, 0, 0.0, 0.5),
                    go(0, 0, 1, 1),
                ],
            );
            feed(
                &mut v,
                &[
                    numbered(leader_state(2, 2.3, 0.5), seq),
                    meas(2, 2, 0.01, 0.5),
                    go(2, 2, 1, 0),
                ],
            );
            assert_eq!(v.counters.qp_solved, solves, "seq {seq}");
            assert_eq!(v.counters.missed_updates, missed, "seq {seq}");
        }
    }

    #[test]
    fn an_update_about_an_unknown_neighbour_after_a_lost_index_update_sets_the_relation() {
        let mut v = vehicle(Mode::Event, Clock::Lockstep);
        feed(
            &mut v,
            &[index(0, 2, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
        );
        assert_eq!(v.counters.qp_solved, 1);
        // The index update of tick 2 naming leader 1 was lost; its state update came.
        let out = feed(
            &mut v,
            &[
                leader_state(2, 2.0, 0.5),
                meas(2, 2, 0.01, 0.5),
                go(2, 2, 1, 0),
            ],
        );
        assert_eq!(v.counters.relations_adopted, 1);
        assert_eq!(v.counters.qp_solved, 2, "{:?}", kinds(&out));
        assert_eq!(v.leader.map(|(id, _)| id), Some(1));
        // An update older than the latest index update taken changes no relation.
        let mut w = vehicle(Mode::Event, Clock::Lockstep);
        feed(
            &mut w,
            &[index(4, 2, None), meas(2, 4, 0.0, 0.5), go(4, 4, 0, 1)],
        );
        assert!(w.handle(&leader_state(2, 2.0, 0.5), None).is_err());
        assert_eq!(w.counters.relations_adopted, 0);
    }

    #[test]
    fn a_command_carries_the_tick_of_the_own_measurement_it_answers() {
        let mut v = vehicle(Mode::Event, Clock::Realtime);
        v.handle(&index(0, 2, Some(1)), None).unwrap();
        v.handle(&meas(2, 10, 0.0, 0.5), None).unwrap();
        // The leader's report comes from a plant whose clock runs ahead (tick 40).
        v.handle(&leader_state(40, 2.0, 0.5), None).unwrap();
        let out = v.on_idle();
        let Message::Command(c) = &out[0] else {
            panic!("{out:?}")
        };
        assert_eq!(c.tick, 10);
    }

    #[test]
    fn inputs_it_cannot_use_are_refused_with_the_reason() {
        let mut v = vehicle(Mode::Event, Clock::Lockstep);
        feed(&mut v, &[index(4, 1, None), meas(2, 4, 0.0, 0.5)]);
        let r = |v: &mut Vehicle, m: Message| v.handle(&m, None).unwrap_err();
        assert_eq!(r(&mut v, meas(3, 6, 0.0, 0.5)), Rejection::NotMine(3));
        assert_eq!(r(&mut v, meas(2, 2, 0.0, 0.5)), Rejection::Stale);
        assert_eq!(r(&mut v, meas(2, 4, 0.0, 0.5)), Rejection::Stale);
        // Vehicle 1 is not its leader (it has none yet).
        assert_eq!(
            r(&mut v, leader_state(4, 2.0, 0.5)),
            Rejection::NotANeighbour(1)
        );
        // Strictly older only: a second index update of the same instant is taken.
        assert_eq!(r(&mut v, index(2, 1, None)), Rejection::Stale);
        assert!(v.handle(&index(4, 1, None), None).is_ok());
        let command = Message::Command(Command {
            vehicle: 2,
            tick: 4,
            u: 0.0,
            stamp_us: 0,
        });
        assert_eq!(r(&mut v, command).reason(), "unexpected_kind");
    }

    #[test]
    fn dropped_from_the_queue_it_is_done() {
        let mut v = vehicle(Mode::Event, Clock::Realtime);
        v.handle(&index(0, 1, None), None).unwrap();
        assert!(!v.is_done());
        v.handle(&index(30, -1, None), None).unwrap();
        assert!(v.is_done());
        let f = v.figures();
        assert_eq!(f.id, 2);
    }

    #[test]
    fn lockstep_dropped_it_acknowledges_that_instant_then_is_done() {
        let mut v = vehicle(Mode::Event, Clock::Lockstep);
        feed(
            &mut v,
            &[index(0, 1, None), meas(2, 0, 0.0, 0.5), go(0, 0, 0, 1)],
        );
        // Dropped at instant 30, whose measurement is still on its way: not done yet.
        assert!(feed(&mut v, &[index(30, -1, None)]).is_empty());
        assert!(!v.is_done());
        let out = feed(&mut v, &[go(30, 30, 0, 1), meas(2, 30, 4.0, 0.5)]);
        assert_eq!(kinds(&out), ["D0/0"], "it decides nothing");
        assert!(v.is_done());
    }

    #[test]
    fn past_the_merging_point_it_reports_but_never_commands() {
        let mut v = vehicle(Mode::Event, Clock::Realtime);
        v.handle(&index(0, 1, None), None).unwrap();
        v.handle(&meas(2, 0, 0.0, 0.5), None).unwrap();
        assert_eq!(kinds(&v.on_idle()), ["C", "R"]);
        let mut crossed = meas(2, 2, 3.5, 0.5);
        if let Message::Measurement(m) = &mut crossed {
            m.departed = true;
        }
        v.handle(&crossed, None).unwrap();
        // Left its box (x moved 3.5 m): it reports, so followers see it, but solves nothing.
        assert_eq!(kinds(&v.on_idle()), ["R"]);
        assert_eq!(v.counters.qp_solved, 1);
    }
}
