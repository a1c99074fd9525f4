//! The coordinator role: the FIFO queue table and V2I routing, as a deterministic state machine.
//!
//! It listens to the localization stream (the measurements inside the plants' `Instant`s: one per
//! lockstep instant, or per realtime sensing tick, the localization frame), indexes CAVs on arrival, re-indexes on each crossing of the merging point, and
//! forwards each state report to the followers it affects (at most two), and to no one else. When a CAV's leader or merge neighbour changes it sends the
//! new neighbour's last known state along with the new index, so that a follower never guards a
//! vehicle it knows nothing about.
//!
//! Lockstep: the coordinator also sequences each instant. When every plant has announced the
//! instant (its `Instant` carries its measurements), it applies arrivals and crossings (in vehicle-id order,
//! so that delivery order never matters), then releases vehicles in dependency order: a vehicle
//! gets `Go` once its leader and merge neighbour have decided and their reports have been
//! forwarded. When all have decided, the plants get `Done` with the number of commands to wait
//! for.
//!
//! A vehicle gets `Go` only when it may have something to decide at the instant (see
//! [`Coordinator::has_work`]): an index or neighbour update of this instant, a Delta instant
//! (time-driven), or (event-triggered) a measurement outside the box of its last report, which
//! the coordinator sees as the vehicle does, from the same measurement and the same report. Any
//! other vehicle would decide nothing: it counts as decided at once, without a message. On most
//! event-triggered instants nobody has anything to decide and the instant costs the plants'
//! `Instant` and one `Done`.

mod barrier;
mod figures;
mod lifecycle;
mod localization;
mod routing;
#[cfg(test)]
mod testing;

pub use figures::{CoordinatorCounters, CoordinatorFigures, Loss};

use barrier::InstantState;
use mergebed_common::dynamics::State;
use mergebed_common::model::Model;
use mergebed_common::network::Edge;
use mergebed_common::queue::QueueTable;
use mergebed_common::role::{Now, Role};
use mergebed_common::scenario::{ControllerKind, XV};
use mergebed_protocol::keys::Channel;
use mergebed_protocol::timebase::{Tick, Timebase};
use mergebed_protocol::wire::{Measurement, Message, StateReport, Sync};
use mergebed_protocol::{Clock, Mode, PlantId, Rejection, Road, VehicleId};
use std::collections::{BTreeMap, BTreeSet};

pub struct Coordinator {
    roads: BTreeMap<VehicleId, Road>,
    lockstep: bool,
    plants: u32,
    queue: QueueTable,
    reports: Vec<(Tick, VehicleId)>,
    seen: BTreeSet<VehicleId>,
    /// Reports of vehicles whose entry the coordinator has not seen yet (realtime: a vehicle's
    /// first report can overtake the plant's frame that enters it), the newest of each; taken
    /// when the vehicle arrives. At most one per vehicle of the schedule.
    early: BTreeMap<VehicleId, StateReport>,
    crossed: BTreeSet<VehicleId>,
    last_report: BTreeMap<VehicleId, StateReport>,
    /// The measurements of the lockstep instant in progress, from the plants' `Instant`s that
    /// are in, not yet applied.
    pending: BTreeMap<VehicleId, Measurement>,
    /// Which plant measures which vehicle, when the run says so (a secure run's certificate
    /// set): a lockstep `Instant` may carry only its own plant's vehicles.
    owners: Option<BTreeMap<VehicleId, PlantId>>,
    /// The lockstep instant in progress; `None` between `Done` and the next `Instant`.
    instant: Option<InstantState>,
    finished_plants: BTreeSet<PlantId>,
    lost: BTreeSet<VehicleId>,
    ended: bool,
    counters: CoordinatorCounters,
    /// Event box half-widths: the coordinator reports for a lost vehicle on the same rule, and
    /// knows which vehicle has an own event at a lockstep instant.
    s: XV,
    mode: Mode,
    timebase: Timebase,
    /// Each vehicle's latest measurement: its tick and the measured state (what it decides on).
    measured: BTreeMap<VehicleId, (Tick, State)>,
    /// Lockstep: each vehicle's latest measurement that no `Go` has carried to it yet (its next
    /// `Go` does).
    undelivered: BTreeMap<VehicleId, Measurement>,
    /// The state each vehicle announced in its latest report (the centre of its event box),
    /// refused or not: the vehicle re-centred its box either way.
    anchors: BTreeMap<VehicleId, State>,
    /// Send `Go` to every participant at every instant (the protocol of earlier builds).
    go_to_everyone: bool,
    /// The emulated network on the state channel.
    edge: Edge,
    /// Fill in lost reports from localization (`network.fill_in`, event-triggered runs).
    fill_in: bool,
    /// The sequence number of the latest report of each vehicle.
    report_seq: BTreeMap<VehicleId, u32>,
    /// Updates sent per (follower, vehicle it is about): their sequence numbers.
    update_seq: BTreeMap<(VehicleId, VehicleId), u32>,
    /// The emulated network may lose or delay something: the coordinator can no longer see
    /// each vehicle's inputs as the vehicle does, so every vehicle gets `Go` at every instant
    /// (and takes what its network held for it then).
    faulty: bool,
}

impl Coordinator {
    /// `roads`: every vehicle of the run and its road (from the schedule); `plants`: how many
    /// plant processes announce instants in lockstep; `mode` and `model` (its event boxes and
    /// tick grid): the vehicles' decision rule, for [`Coordinator::vehicle_lost`] and
    /// [`Coordinator::has_work`].
    pub fn new(
        roads: BTreeMap<VehicleId, Road>,
        plants: u32,
        clock: Clock,
        mode: Mode,
        model: &Model,
    ) -> Coordinator {
        Coordinator {
            roads,
            lockstep: clock.is_lockstep(),
            plants,
            queue: QueueTable::new(),
            reports: Vec::new(),
            seen: BTreeSet::new(),
            early: BTreeMap::new(),
            crossed: BTreeSet::new(),
            last_report: BTreeMap::new(),
            pending: BTreeMap::new(),
            owners: None,
            instant: None,
            finished_plants: BTreeSet::new(),
            lost: BTreeSet::new(),
            ended: false,
            counters: CoordinatorCounters::default(),
            s: model.s,
            mode,
            timebase: model.timebase,
            measured: BTreeMap::new(),
            undelivered: BTreeMap::new(),
            anchors: BTreeMap::new(),
            // Skipping a vehicle's Go needs the vehicle's own trigger rule, which the coordinator
            // knows for OCBF only: any other controller decides at every instant.
            go_to_everyone: model.controller != ControllerKind::Ocbf,
            edge: Edge::new(model.network.clone(), &[Channel::State]),
            fill_in: model.network.fill_in && mode == Mode::Event,
            report_seq: BTreeMap::new(),
            update_seq: BTreeMap::new(),
            faulty: !model.network.is_perfect(),
        }
    }

    fn on_message(&mut self, message: &Message) -> Result<Vec<Message>, Rejection> {
        let mut out = Vec::new();
        match message {
            Message::StateReport(r) => self.on_report(message, r, &mut out)?,
            Message::Sync(Sync::Instant {
                plant,
                tick,
                measured,
                finished,
            }) => {
                self.check_instant(*plant, *tick, measured)?;
                if !self.lockstep {
                    return self.on_frame(*plant, *tick, measured, *finished);
                }
                self.on_instant(*plant, *tick, measured, *finished)?;
            }
            Message::Sync(Sync::Decided {
                vehicle,
                tick,
                reports,
                commands,
            }) => self.on_decided(*vehicle, *tick, *reports, *commands)?,
            // A `Measurement` included: the measurements come inside the plants' `Instant`s, in
            // either clock (the coordinator does not subscribe to `measurement/<vid>`).
            _ => return Err(Rejection::Unexpected),
        }
        if self.lockstep {
            self.advance(&mut out);
        }
        Ok(out)
    }
}

impl Role for Coordinator {
    type Figures = CoordinatorFigures;

    /// The coordinator speaks only in answer to the plants' measurements and instants.
    fn start(&mut self, _now: Now) -> Vec<Message> {
        Vec::new()
    }

    fn handle(&mut self, message: &Message, _now: Now) -> Result<Vec<Message>, Rejection> {
        self.on_message(message)
    }

    fn peer_lost(&mut self, vehicle: VehicleId) -> Vec<Message> {
        self.vehicle_lost(vehicle)
    }

    /// A lost vehicle's process is back (it froze, or its link was cut, longer than the lease):
    /// it stays out. Its body is under the plant's watchdog and the coordinator reports for it,
    /// so it is told it has left the queue (index -1), and it stops.
    fn peer_back(&mut self, vehicle: VehicleId) -> Vec<Message> {
        self.vehicle_back(vehicle)
    }

    /// The run is over (every plant finished).
    fn is_done(&self) -> bool {
        self.ended
    }

    fn waiting_for(&self) -> Option<String> {
        self.barrier_waits_for()
    }

    fn figures(&mut self) -> CoordinatorFigures {
        CoordinatorFigures {
            counters: self.counters.clone(),
            reports: self.reports.clone(),
            network: self.edge.counts().clone(),
        }
    }
}
