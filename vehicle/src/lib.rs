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

mod barrier;
mod decision;
mod figures;
mod inputs;
mod place;
#[cfg(test)]
mod testing;

pub use figures::{QpTraceLine, VehicleCounters, VehicleFigures};

use barrier::{Barrier, Received};
use mergebed_common::controller::Controller;
use mergebed_common::dynamics::State;
use mergebed_common::model::Model;
use mergebed_common::network::Edge;
use mergebed_common::queue::Place;
use mergebed_common::role::{Now, Observation, Role};
use mergebed_common::scenario::ControllerKind;
use mergebed_common::shield::Shield;
use mergebed_protocol::keys::Channel;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{Measurement, Message, Sensed, Sync};
use mergebed_protocol::{Clock, Mode, Rejection, VehicleId};
use remote::Remote;
use std::collections::BTreeMap;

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
            }) => self.on_go(
                *vehicle,
                *tick,
                *measurement,
                *neighbour_updates,
                *index_updates,
                own.as_ref(),
            )?,
            Message::Sync(Sync::End { .. }) => {
                self.finished = true;
            }
            Message::ControlReply(r) => self.on_control_reply(r, &mut out)?,
            Message::Sensed(s) => self.on_sensed(s)?,
            _ => return Err(Rejection::Unexpected),
        }
        if self.lockstep {
            self.try_release(&mut out);
        }
        Ok(out)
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

    fn observations(&mut self) -> Vec<Observation> {
        self.solve_observations()
    }

    fn figures(&mut self) -> VehicleFigures {
        self.take_figures()
    }
}
