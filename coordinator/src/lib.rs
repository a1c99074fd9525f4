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

use mergebed_common::dynamics::State;
use mergebed_common::event::{left_box, own_trigger};
use mergebed_common::model::Model;
use mergebed_common::network::{Admit, Edge, NetworkCounts};
use mergebed_common::queue::{Place, PlaceChange, QueueTable};
use mergebed_common::role::{Now, Role};
use mergebed_common::scenario::{ControllerKind, XV};
use mergebed_protocol::keys::Channel;
use mergebed_protocol::timebase::{Tick, Timebase};
use mergebed_protocol::wire::{
    IndexUpdate, Measurement, Message, NeighbourUpdate, StateReport, Sync,
};
use mergebed_protocol::{Clock, Mode, Neighbour, PlantId, Rejection, Road, VehicleId};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CoordinatorCounters {
    pub arrivals: u64,
    pub crossings: u64,
    pub out_of_order_crossings: u64,
    pub reports_routed: u64,
    pub lost_vehicles: Vec<VehicleId>,
    /// Each loss, with when the coordinator saw it and whether the process came back.
    #[serde(default)]
    pub losses: Vec<Loss>,
    /// State reports the network lost on the way here, as the gaps in their sequence numbers
    /// show.
    #[serde(default)]
    pub missed_reports: u64,
    /// Reports made from localization for a vehicle whose report did not come (see
    /// [`Coordinator::report_from_localization`]).
    #[serde(default)]
    pub filled_in: u64,
    /// (tick, vehicle) of each of them: when the coordinator noticed a missing report.
    #[serde(default)]
    pub fill_ins: Vec<(Tick, VehicleId)>,
    /// Reports that came after a newer state of their vehicle had been forwarded (delayed ones,
    /// overtaken by a fill-in): not forwarded.
    #[serde(default)]
    pub superseded: u64,
    /// Reports that came after their vehicle had crossed and left the queue (realtime: it
    /// decided before it heard it had left): taken, not forwarded, not refused.
    #[serde(default)]
    pub after_departure: u64,
}

/// A vehicle process the run lost (its liveliness token went away before its body crossed).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Loss {
    pub vehicle: VehicleId,
    /// The latest measurement tick the coordinator held when the token went away.
    pub detected_tick: Tick,
    /// The tick of the vehicle's last state report before that (none: it never reported).
    pub last_report_tick: Option<Tick>,
    /// The latest measurement tick when its token came up again (it was told to stay out).
    pub back_tick: Option<Tick>,
}

/// What the coordinator measured, handed over at the end of the run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CoordinatorFigures {
    pub counters: CoordinatorCounters,
    /// (decision tick, vehicle) of every state report routed, in arrival order.
    pub reports: Vec<(Tick, VehicleId)>,
    /// State reports the emulated network lost or delayed on their way here.
    #[serde(default)]
    pub network: NetworkCounts,
}

/// Book-keeping of the lockstep instant in progress.
#[derive(Debug, Default)]
struct InstantState {
    tick: Tick,
    plants: BTreeSet<PlantId>,
    started: bool,
    participants: Vec<VehicleId>,
    released: BTreeSet<VehicleId>,
    decided: BTreeSet<VehicleId>,
    /// Decided messages whose reports are not all in yet: vehicle -> (reports, commands).
    waiting: BTreeMap<VehicleId, (u32, u32)>,
    reports: BTreeMap<VehicleId, u32>,
    commands: BTreeMap<VehicleId, u32>,
    neighbour_sent: BTreeMap<VehicleId, u32>,
    index_sent: BTreeMap<VehicleId, u32>,
}

impl InstantState {
    /// Counts what this instant sent to each vehicle: its `Go` says how many to wait for.
    fn count_sent(&mut self, messages: &[Message]) {
        for m in messages {
            match m {
                Message::NeighbourUpdate(n) => *self.neighbour_sent.entry(n.to).or_default() += 1,
                Message::Index(i) => *self.index_sent.entry(i.vehicle).or_default() += 1,
                _ => {}
            }
        }
    }
}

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

    /// Which plant owns which vehicle (a secure run's certificate set, `mergebed certs
    /// --owner`). The measurements come inside the plants' `Instant`s (in either clock), which
    /// the router's access rules cannot look into: an `Instant` that measures a vehicle of
    /// another plant is refused whole, the plant's other vehicles with it. Without it, any plant
    /// may measure any vehicle, once per instant.
    pub fn set_owners(&mut self, owners: Option<BTreeMap<VehicleId, PlantId>>) {
        self.owners = owners;
    }

    /// Lockstep: send `Go` to every vehicle of the queue at every instant, as earlier builds
    /// did, whether it has something to decide or not. Only for tests that check that skipping
    /// the vehicles with nothing to decide changes no decision.
    pub fn go_to_everyone(&mut self, on: bool) {
        self.go_to_everyone = on;
    }

    /// Whether `vehicle` may decide something at the lockstep instant `st`: it is sent an index
    /// or neighbour update at this instant, or the instant is on the Delta grid (time-driven),
    /// or (event-triggered) its latest measurement lies outside the box of its latest report
    /// (its own event): the vehicle's own rule, [`own_trigger`]. A vehicle for which none holds has no
    /// trigger: its decision would be to do nothing, so it needs no `Go`.
    ///
    /// The last instant (every plant finished) is the exception: everyone acknowledges it, so
    /// that each vehicle holds all its measurements before `End` and what it receives never
    /// depends on delivery order.
    fn has_work(&self, st: &InstantState, vehicle: VehicleId) -> bool {
        if self.go_to_everyone
            || self.faulty
            || self.finished_plants.len() as u32 == self.plants
            || st.index_sent.contains_key(&vehicle)
            || st.neighbour_sent.contains_key(&vehicle)
        {
            return true;
        }
        own_trigger(
            self.mode,
            &self.timebase,
            st.tick,
            self.anchors.get(&vehicle).copied(),
            self.measured.get(&vehicle).map(|(_, now)| *now),
            self.s,
        )
    }

    fn on_message(&mut self, message: &Message) -> Result<Vec<Message>, Rejection> {
        let mut out = Vec::new();
        match message {
            Message::StateReport(r) => {
                if !self.roads.contains_key(&r.vehicle) {
                    return Err(Rejection::UnknownVehicle(r.vehicle));
                }
                // Once lost, the coordinator reports for the vehicle from localization; a
                // report of the process itself (back after a freeze or a cut link) would
                // contradict those.
                if self.lost.contains(&r.vehicle) {
                    return Err(Rejection::VehicleLost(r.vehicle));
                }
                // The barrier counts a report once it reached the process, whatever the
                // emulated network does with it.
                if let Some(i) = self.instant.as_mut() {
                    *i.reports.entry(r.vehicle).or_default() += 1;
                }
                if self.edge.admit(message) == Admit::Deliver {
                    let routed = self.take_report(r, r.tick)?;
                    if let Some(i) = self.instant.as_mut() {
                        i.count_sent(&routed);
                    }
                    out.extend(routed);
                }
            }
            Message::Sync(Sync::Instant {
                plant,
                tick,
                measured,
                finished,
            }) => {
                if *plant >= self.plants {
                    return Err(Rejection::UnknownPlant(*plant));
                }
                // An instant that measures a vehicle outside the run, or at another instant,
                // cannot be right: refuse it whole.
                if let Some(m) = measured
                    .iter()
                    .find(|m| !self.roads.contains_key(&m.vehicle))
                {
                    return Err(Rejection::UnknownVehicle(m.vehicle));
                }
                if measured.iter().any(|m| m.tick != *tick) {
                    return Err(Rejection::WrongInstant);
                }
                // A vehicle is measured by its own plant only, and once per instant: a second
                // measurement (another plant's, or a copy) would make the instant depend on
                // which `Instant` came last.
                let mut once = BTreeSet::new();
                if let Some(m) = measured.iter().find(|m| {
                    let owned = self
                        .owners
                        .as_ref()
                        .is_none_or(|o| o.get(&m.vehicle) == Some(plant));
                    !owned || !once.insert(m.vehicle) || self.pending.contains_key(&m.vehicle)
                }) {
                    return Err(Rejection::NotMine(m.vehicle));
                }
                if !self.lockstep {
                    // Realtime: a localization frame (the plant's measurements of one sensing
                    // tick), or the plant's announcement that it finished (once), or both.
                    let again = *finished && self.finished_plants.contains(plant);
                    if again || (measured.is_empty() && !*finished) {
                        return Err(Rejection::WrongInstant);
                    }
                    out.extend(self.take_measurements(measured, *tick));
                    out.extend(self.release_reports(self.latest_tick()));
                    if *finished {
                        self.finished_plants.insert(*plant);
                        if self.finished_plants.len() as u32 == self.plants && !self.ended {
                            self.ended = true;
                            out.push(Message::Sync(Sync::End { tick: *tick }));
                        }
                    }
                    return Ok(out);
                }
                let instant = self.instant.get_or_insert_with(|| InstantState {
                    tick: *tick,
                    ..InstantState::default()
                });
                if instant.tick != *tick || instant.started {
                    return Err(Rejection::WrongInstant);
                }
                instant.plants.insert(*plant);
                for m in measured {
                    self.pending.insert(m.vehicle, *m);
                }
                if *finished {
                    self.finished_plants.insert(*plant);
                }
            }
            Message::Sync(Sync::Decided {
                vehicle,
                tick,
                reports,
                commands,
            }) => match self.instant.as_mut() {
                Some(i) if i.started && i.tick == *tick => {
                    i.waiting.insert(*vehicle, (*reports, *commands));
                }
                _ => return Err(Rejection::WrongInstant),
            },
            // A `Measurement` included: the measurements come inside the plants' `Instant`s, in
            // either clock (the coordinator does not subscribe to `measurement/<vid>`).
            _ => return Err(Rejection::Unexpected),
        }
        if self.lockstep {
            self.advance(&mut out);
        }
        Ok(out)
    }

    /// A vehicle process went away (liveliness): never wait for it again. A process that leaves
    /// after the queue dropped it (or after the run ended) simply finished and is not lost. Its body keeps going
    /// under its last command in the plant. From then on the coordinator reports for it from the
    /// localization stream, on the vehicle's own event rule (a new report whenever the measured
    /// state leaves the box around the last one), so that its followers never guard a ghost
    /// frozen at its last report.
    fn vehicle_lost(&mut self, vehicle: VehicleId) -> Vec<Message> {
        let mut out = Vec::new();
        let finished =
            self.ended || (self.seen.contains(&vehicle) && !self.queue.contains(vehicle));
        if self.roads.contains_key(&vehicle) && !finished && self.lost.insert(vehicle) {
            self.counters.lost_vehicles.push(vehicle);
            self.counters.losses.push(Loss {
                vehicle,
                detected_tick: self.latest_tick(),
                last_report_tick: self.last_report.get(&vehicle).map(|r| r.tick),
                back_tick: None,
            });
            if self.lockstep {
                self.advance(&mut out);
            }
        }
        out
    }

    /// The latest measurement tick the coordinator holds (its notion of now).
    fn latest_tick(&self) -> Tick {
        self.measured.values().map(|(t, _)| *t).max().unwrap_or(0)
    }

    /// Moves the lockstep instant forward as far as the inputs allow.
    fn advance(&mut self, out: &mut Vec<Message>) {
        if self.ended {
            return;
        }
        let Some(mut st) = self.instant.take() else {
            return;
        };
        if !st.started {
            // A plant that said it finished announces no more instants.
            let all_plants = (0..self.plants)
                .all(|p| st.plants.contains(&p) || self.finished_plants.contains(&p));
            if !all_plants {
                self.instant = Some(st);
                return;
            }
            let tick = st.tick;
            // In vehicle-id order, whichever plant's `Instant` came first.
            let measurements: Vec<Measurement> =
                std::mem::take(&mut self.pending).into_values().collect();
            st.started = true;
            for m in &measurements {
                self.undelivered.insert(m.vehicle, *m);
            }
            let mut sent = self.take_measurements(&measurements, tick);
            sent.extend(self.release_reports(tick));
            st.count_sent(&sent);
            // A vehicle dropped from the queue at this instant still takes part in it (it
            // decides nothing, then leaves): its process must not leave while messages of the
            // instant are on their way to it, or what it receives would depend on timing.
            let dropped = sent.iter().filter_map(|m| match m {
                Message::Index(i) if i.index < 0 => Some(i.vehicle),
                _ => None,
            });
            let mut participants: BTreeSet<VehicleId> = self.queue.ids().into_iter().collect();
            participants.extend(dropped);
            st.participants = participants
                .into_iter()
                .filter(|v| !self.lost.contains(v))
                .collect();
            out.extend(sent);
        }
        // Decided vehicles whose reports are all in.
        let ready: Vec<VehicleId> = st
            .waiting
            .iter()
            .filter(|(v, (r, _))| st.reports.get(v).copied().unwrap_or(0) >= *r)
            .map(|(v, _)| *v)
            .collect();
        for v in ready {
            let (_, commands) = st.waiting.remove(&v).expect("listed");
            st.decided.insert(v);
            if commands > 0 {
                st.commands.insert(v, commands);
            }
        }
        // Lost vehicles count as decided.
        st.decided.extend(
            st.participants
                .iter()
                .filter(|v| self.lost.contains(v))
                .copied(),
        );
        self.release(&mut st, out);
        if st.participants.iter().all(|v| st.decided.contains(v)) {
            let tick = st.tick;
            if self.finished_plants.len() as u32 == self.plants {
                self.ended = true;
                out.push(Message::Sync(Sync::End { tick }));
            } else {
                out.push(Message::Sync(Sync::Done {
                    tick,
                    commands: st.commands.iter().map(|(v, c)| (*v, *c)).collect(),
                }));
            }
        } else {
            self.instant = Some(st);
        }
    }

    /// Sends `Go` to every participant whose leader and merge neighbour have decided, if it has
    /// something to decide ([`Coordinator::has_work`]); one that has not counts as decided at
    /// once, which may release its followers in turn.
    fn release(&mut self, st: &mut InstantState, out: &mut Vec<Message>) {
        loop {
            let mut skipped = false;
            let candidates: Vec<VehicleId> = st
                .participants
                .iter()
                .filter(|v| !st.released.contains(v) && !self.lost.contains(v))
                .copied()
                .collect();
            for v in candidates {
                // A vehicle no longer in the queue (dropped at this instant) depends on nobody.
                let leaders_done = self.queue.place(v).is_none_or(|place| {
                    [place.leader, place.merge]
                        .iter()
                        .flatten()
                        .all(|l| st.decided.contains(l) || self.lost.contains(l))
                });
                if !leaders_done {
                    continue;
                }
                st.released.insert(v);
                if !self.has_work(st, v) {
                    st.decided.insert(v);
                    skipped = true;
                    continue;
                }
                out.push(Message::Sync(Sync::Go {
                    vehicle: v,
                    tick: st.tick,
                    // Every vehicle of the queue was measured at least once (it arrived so).
                    measurement: self.measured.get(&v).map_or(st.tick, |(t, _)| *t),
                    neighbour_updates: st.neighbour_sent.get(&v).copied().unwrap_or(0),
                    index_updates: st.index_sent.get(&v).copied().unwrap_or(0),
                    own: self.undelivered.remove(&v),
                }));
            }
            if !skipped {
                return;
            }
        }
    }

    /// What the localization stream of one instant causes: arrivals and crossings, then reports
    /// on behalf of lost vehicles.
    fn take_measurements(&mut self, measurements: &[Measurement], tick: Tick) -> Vec<Message> {
        let previous: Vec<Option<(Tick, State)>> = measurements
            .iter()
            .map(|m| {
                self.measured
                    .insert(m.vehicle, (m.tick, State::new(m.x, m.v)))
            })
            .collect();
        let mut out = self.apply_lifecycle(measurements, tick);
        for (m, previous) in measurements.iter().zip(previous) {
            out.extend(self.report_from_localization(m, previous));
        }
        out
    }

    /// Arrivals (first measurement) and crossings (first departed measurement), in vehicle-id
    /// order, arrivals first.
    fn apply_lifecycle(&mut self, measurements: &[Measurement], tick: Tick) -> Vec<Message> {
        let mut out = Vec::new();
        let mut sorted: Vec<&Measurement> = measurements.iter().collect();
        sorted.sort_by_key(|m| m.vehicle);
        let mut changes = Vec::new();
        let mut entered = Vec::new();
        for m in &sorted {
            if self.seen.insert(m.vehicle) {
                let road = self.roads[&m.vehicle];
                self.counters.arrivals += 1;
                changes.extend(self.queue.arrive(m.vehicle, road));
                entered.push(m.vehicle);
            }
        }
        for m in &sorted {
            if m.departed && self.crossed.insert(m.vehicle) {
                self.counters.crossings += 1;
                if self.queue.is_out_of_order(m.vehicle) {
                    self.counters.out_of_order_crossings += 1;
                }
                changes.extend(self.queue.depart(m.vehicle));
            }
        }
        // Several changes can concern one vehicle; send its final place once.
        let mut last: BTreeMap<VehicleId, Option<Place>> = BTreeMap::new();
        for c in changes {
            match c {
                PlaceChange::Moved(v, p) => {
                    last.insert(v, Some(p));
                }
                PlaceChange::Dropped(v) => {
                    last.insert(v, None);
                }
            }
        }
        for (v, place) in last {
            if self.lost.contains(&v) {
                continue;
            }
            let (index, leader, merge) = match place {
                Some(p) => (p.index as i32, p.leader, p.merge),
                None => (-1, None, None),
            };
            // A vehicle dropped and re-added in one batch cannot happen: ids arrive once.
            out.push(Message::Index(IndexUpdate {
                vehicle: v,
                tick,
                index,
                leader,
                merge,
            }));
            for (about, neighbour) in [(leader, Neighbour::Leader), (merge, Neighbour::Merge)] {
                let Some(about) = about else { continue };
                if let Some(r) = self.last_report.get(&about).copied() {
                    out.push(self.update(v, neighbour, &r, tick));
                }
            }
        }
        // The reports that came before their vehicles' entries, now that they are in.
        for v in entered {
            if let Some(r) = self.early.remove(&v) {
                out.extend(self.take_report(&r, tick).unwrap_or_default());
            }
        }
        out
    }

    /// Reports for a vehicle from the localization stream, on its own event rule, when its own
    /// report cannot be counted on:
    /// - its process was lost: whenever its measured state `m` leaves the box around the last
    ///   state forwarded for it;
    /// - fill-in (event-triggered, `network.fill_in`): its `previous` measurement had already
    ///   left that box, so it should have reported on it, and no report came in the sensing
    ///   period since (lost, or held by the network). Its followers would otherwise guard a box
    ///   it has left until its next report gets through; with the fill-in they are at most one
    ///   sensing period late. On a perfect network this never fires in lockstep (every report
    ///   of an instant is in before the next), and in realtime only for a report more than a
    ///   sensing period late.
    fn report_from_localization(
        &mut self,
        m: &Measurement,
        previous: Option<(Tick, State)>,
    ) -> Vec<Message> {
        if !self.queue.contains(m.vehicle) {
            return Vec::new();
        }
        let last = self.last_report.get(&m.vehicle);
        let outside = |s: State| last.is_none_or(|r| left_box(State::new(r.x, r.v), s, self.s));
        let due = if self.lost.contains(&m.vehicle) {
            outside(State::new(m.x, m.v))
        } else if self.fill_in {
            // Never reported at all (its first report was lost): due as well.
            previous.is_some_and(|(tick, s)| last.is_none_or(|r| r.tick < tick) && outside(s))
        } else {
            false
        };
        if !due {
            return Vec::new();
        }
        if !self.lost.contains(&m.vehicle) {
            self.counters.filled_in += 1;
            self.counters.fill_ins.push((m.tick, m.vehicle));
        }
        self.route(
            &StateReport {
                vehicle: m.vehicle,
                tick: m.tick,
                seq: 0,
                t: m.t,
                x: m.x,
                v: m.v,
            },
            m.tick,
        )
    }

    /// A vehicle's report as the network delivers it: the centre of its event box, forwarded
    /// to its followers stamped with instant `at` (later than its own when it was delayed:
    /// followers count updates by the instant they are sent at).
    fn take_report(&mut self, r: &StateReport, at: Tick) -> Result<Vec<Message>, Rejection> {
        if !self.seen.contains(&r.vehicle) {
            // Not refused: its vehicle is in the run and decided on a measurement the plant
            // sent before its frame; it is taken as soon as that frame enters the vehicle.
            if self.early.get(&r.vehicle).is_none_or(|e| e.tick <= r.tick) {
                self.early.insert(r.vehicle, *r);
            }
            return Ok(Vec::new());
        }
        self.anchors.insert(r.vehicle, State::new(r.x, r.v));
        if r.seq > 0 {
            let last = self.report_seq.insert(r.vehicle, r.seq).unwrap_or(0);
            self.counters.missed_reports += r.seq.saturating_sub(last + 1) as u64;
        }
        if !self.queue.contains(r.vehicle) {
            if self.crossed.contains(&r.vehicle) {
                self.counters.after_departure += 1;
                return Ok(Vec::new());
            }
            return Err(Rejection::NotInQueue(r.vehicle));
        }
        if self
            .last_report
            .get(&r.vehicle)
            .is_some_and(|l| l.tick > r.tick)
        {
            self.counters.superseded += 1;
            return Ok(Vec::new());
        }
        self.reports.push((r.tick, r.vehicle));
        Ok(self.route(r, at))
    }

    /// The reports the emulated network held until instant `now`, forwarded now. One that can
    /// no longer be used (its vehicle left the queue, or was lost, meanwhile) is dropped.
    fn release_reports(&mut self, now: Tick) -> Vec<Message> {
        let mut out = Vec::new();
        for m in self.edge.release(now) {
            if let Message::StateReport(r) = m {
                if !self.lost.contains(&r.vehicle) {
                    out.extend(self.take_report(&r, now).unwrap_or_default());
                }
            }
        }
        out
    }

    /// Forwards a state report to the followers it affects, as news of instant `at`.
    fn route(&mut self, r: &StateReport, at: Tick) -> Vec<Message> {
        self.last_report.insert(r.vehicle, *r);
        self.counters.reports_routed += 1;
        let mut out = Vec::new();
        for (to, neighbour) in self.queue.affected_by(r.vehicle) {
            if self.lost.contains(&to) {
                continue;
            }
            out.push(self.update(to, neighbour, r, at));
        }
        out
    }

    /// The update telling `to` the state of `r.vehicle`, its `neighbour`, numbered in the
    /// stream of updates about that vehicle to that follower.
    fn update(
        &mut self,
        to: VehicleId,
        neighbour: Neighbour,
        r: &StateReport,
        at: Tick,
    ) -> Message {
        let seq = self.update_seq.entry((to, r.vehicle)).or_default();
        *seq += 1;
        Message::NeighbourUpdate(NeighbourUpdate {
            to,
            about: r.vehicle,
            neighbour,
            tick: at,
            seq: *seq,
            t: r.t,
            x: r.x,
            v: r.v,
        })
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
        if !self.lost.contains(&vehicle) || self.ended {
            return Vec::new();
        }
        let tick = self.latest_tick();
        if let Some(l) = self
            .counters
            .losses
            .iter_mut()
            .rev()
            .find(|l| l.vehicle == vehicle && l.back_tick.is_none())
        {
            l.back_tick = Some(tick);
        }
        vec![Message::Index(IndexUpdate {
            vehicle,
            tick,
            index: -1,
            leader: None,
            merge: None,
        })]
    }

    /// The run is over (every plant finished).
    fn is_done(&self) -> bool {
        self.ended
    }

    fn figures(&mut self) -> CoordinatorFigures {
        CoordinatorFigures {
            counters: self.counters.clone(),
            reports: self.reports.clone(),
            network: self.edge.counts().clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meas(vehicle: VehicleId, road: Road, tick: Tick, departed: bool) -> Message {
        Message::Measurement(Measurement {
            vehicle,
            road,
            tick,
            t: 0.0,
            x: 0.0,
            v: 0.5,
            departed,
            stamp_us: 0,
        })
    }

    fn report(vehicle: VehicleId, tick: Tick) -> Message {
        Message::StateReport(StateReport {
            vehicle,
            tick,
            seq: 0,
            t: 0.0,
            x: 1.0,
            v: 0.5,
        })
    }

    /// The lab model: event boxes s = (0.25 m, 0.05 m/s), 30 Hz, Delta = 0.05 s (one tick is
    /// 1/60 s: sensing every 2 ticks, Delta every 3).
    fn model() -> Model {
        let text = mergebed_common::testing::LAB5;
        // The paper's box, whatever the lab file uses: the tests below are written for it.
        let s = mergebed_common::scenario::Scenario::from_toml(text)
            .unwrap()
            .with_overrides(&["event.s.x=0.25".into(), "event.s.v=0.05".into()])
            .unwrap();
        let m = Model::from_scenario(&s);
        assert_eq!(m.s, XV { x: 0.25, v: 0.05 });
        m
    }

    /// Realtime (no barriers): main 1, 2, 5 and merge 3, 4.
    fn lab() -> Coordinator {
        use Road::*;
        let roads = [(1, Main), (2, Main), (3, Merge), (4, Merge), (5, Main)];
        let mut c = Coordinator::new(
            roads.into_iter().collect(),
            1,
            Clock::Realtime,
            Mode::Event,
            &model(),
        );
        for (id, road) in roads {
            c.handle(&frame(meas(id, road, id as Tick, false)), None)
                .unwrap();
        }
        c
    }

    fn neighbour_updates(out: &[Message]) -> Vec<(VehicleId, VehicleId, Neighbour)> {
        out.iter()
            .filter_map(|m| match m {
                Message::NeighbourUpdate(n) => Some((n.to, n.about, n.neighbour)),
                _ => None,
            })
            .collect()
    }

    /// A realtime coordinator of vehicles 1 and 2, both on the main road.
    fn two_on_main() -> Coordinator {
        Coordinator::new(
            [(1, Road::Main), (2, Road::Main)].into_iter().collect(),
            1,
            Clock::Realtime,
            Mode::Event,
            &model(),
        )
    }

    /// Realtime: a vehicle's first report can overtake the plant's frame that enters it. It is
    /// held, not refused, and routed once the frame comes.
    #[test]
    fn a_report_before_its_vehicles_entry_is_held_until_the_frame() {
        use Road::*;
        let mut c = two_on_main();
        c.handle(&frame(meas(1, Main, 1, false)), None).unwrap();
        // Vehicle 2's report comes first, then the frame that enters it: vehicle 2 is 1's
        // follower, so nothing routes it yet.
        assert_eq!(c.handle(&report(2, 3), None).unwrap(), vec![]);
        c.handle(&frame(meas(2, Main, 3, false)), None).unwrap();
        assert_eq!(c.last_report.get(&2).map(|r| r.tick), Some(3));
        // Vehicle 1 is in: its report goes to its follower 2 at once.
        let out = c.handle(&report(1, 4), None).unwrap();
        assert_eq!(neighbour_updates(&out), vec![(2, 1, Neighbour::Leader)]);
        // Once 1 crossed and left the queue (when 2 crossed too), a report of it that comes
        // late is taken, not forwarded, not refused.
        c.handle(&frame(meas(1, Main, 5, true)), None).unwrap();
        c.handle(&frame(meas(2, Main, 6, true)), None).unwrap();
        assert_eq!(c.handle(&report(1, 7), None).unwrap(), vec![]);
        assert_eq!(c.counters.after_departure, 1);
    }

    /// The follower whose leader's report came before the leader's own entry gets it with the
    /// leader's place, as soon as both are in.
    #[test]
    fn a_held_report_reaches_the_followers_when_its_vehicle_enters() {
        use Road::*;
        let mut c = two_on_main();
        assert_eq!(c.handle(&report(1, 2), None).unwrap(), vec![]);
        let out = c
            .handle(
                &instant(
                    3,
                    &[meas(1, Main, 3, false), meas(2, Main, 3, false)],
                    false,
                ),
                None,
            )
            .unwrap();
        assert!(
            neighbour_updates(&out).contains(&(2, 1, Neighbour::Leader)),
            "{out:?}"
        );
    }

    #[test]
    fn a_report_reaches_exactly_the_followers_it_affects() {
        let mut c = lab();
        let out = c.handle(&report(2, 10), None).unwrap();
        assert_eq!(
            neighbour_updates(&out),
            vec![(3, 2, Neighbour::Merge), (5, 2, Neighbour::Leader)]
        );
        let out = c.handle(&report(4, 10), None).unwrap();
        assert_eq!(neighbour_updates(&out), vec![(5, 4, Neighbour::Merge)]);
        assert!(neighbour_updates(&c.handle(&report(5, 10), None).unwrap()).is_empty());
    }

    #[test]
    fn arrivals_and_crossings_send_places_and_the_new_neighbours_state() {
        let mut c = lab();
        c.handle(&report(1, 10), None).unwrap();
        c.handle(&report(2, 10), None).unwrap();
        // 1 crosses: everyone moves up; 3's merge neighbour stays 2, 2 keeps its leader 1 (now index 0).
        let out = c
            .handle(&frame(meas(1, Road::Main, 20, true)), None)
            .unwrap();
        let places: Vec<(VehicleId, i32)> = out
            .iter()
            .filter_map(|m| match m {
                Message::Index(i) => Some((i.vehicle, i.index)),
                _ => None,
            })
            .collect();
        assert_eq!(places, vec![(1, 0), (2, 1), (3, 2), (4, 3), (5, 4)]);
        // Index updates re-send the current neighbours' last reports.
        assert!(neighbour_updates(&out).contains(&(2, 1, Neighbour::Leader)));
        assert!(neighbour_updates(&out).contains(&(3, 2, Neighbour::Merge)));
        // 2 crosses: 1 is dropped (index -1).
        let out = c
            .handle(&frame(meas(2, Road::Main, 30, true)), None)
            .unwrap();
        assert!(out
            .iter()
            .any(|m| matches!(m, Message::Index(i) if i.vehicle == 1 && i.index == -1)));
        // 1 crossed and left: its late report is taken, not forwarded, not refused.
        assert!(neighbour_updates(&c.handle(&report(1, 31), None).unwrap()).is_empty());
        assert_eq!(c.counters.after_departure, 1);
        assert!(matches!(
            c.handle(&frame(meas(99, Road::Main, 31, false)), None),
            Err(Rejection::UnknownVehicle(99))
        ));
        // The localization comes in frames only: a measurement on its own is not for it.
        assert!(matches!(
            c.handle(&meas(1, Road::Main, 32, false), None),
            Err(Rejection::Unexpected)
        ));
    }

    #[test]
    fn the_coordinator_reports_for_a_lost_vehicle_from_localization() {
        let mut c = lab();
        c.handle(&report(4, 10), None).unwrap();
        c.peer_lost(4);
        // Within the box of its last report (x = 1.0): nothing; beyond it: 5 hears about 4.
        let at = |x: f64| {
            Message::Measurement(Measurement {
                vehicle: 4,
                road: Road::Merge,
                tick: 20,
                t: 1.0,
                x,
                v: 0.5,
                departed: false,
                stamp_us: 0,
            })
        };
        assert!(neighbour_updates(&c.handle(&frame(at(1.1)), None).unwrap()).is_empty());
        let out = c.handle(&frame(at(1.3)), None).unwrap();
        assert_eq!(neighbour_updates(&out), vec![(5, 4, Neighbour::Merge)]);
    }

    #[test]
    fn a_report_that_did_not_come_is_filled_in_from_localization() {
        let at = |tick: Tick, x: f64| {
            Message::Measurement(Measurement {
                vehicle: 4,
                road: Road::Merge,
                tick,
                t: tick as f64 / 60.0,
                x,
                v: 0.5,
                departed: false,
                stamp_us: 0,
            })
        };
        let reported = |tick: Tick, x: f64| {
            Message::StateReport(StateReport {
                vehicle: 4,
                tick,
                seq: 0,
                t: tick as f64 / 60.0,
                x,
                v: 0.5,
            })
        };
        let mut c = lab();
        c.handle(&reported(10, 1.0), None).unwrap();
        // Measured outside the box of its report: it has a sensing period to report on it.
        assert!(neighbour_updates(&c.handle(&frame(at(20, 1.3)), None).unwrap()).is_empty());
        // Its report came in time: nothing to fill in.
        c.handle(&reported(20, 1.3), None).unwrap();
        assert!(neighbour_updates(&c.handle(&frame(at(22, 1.35)), None).unwrap()).is_empty());
        // Outside again, and no report came: the next measurement fills it in.
        assert!(neighbour_updates(&c.handle(&frame(at(24, 1.6)), None).unwrap()).is_empty());
        let out = c.handle(&frame(at(26, 1.65)), None).unwrap();
        assert_eq!(neighbour_updates(&out), vec![(5, 4, Neighbour::Merge)]);
        assert_eq!(c.figures().counters.filled_in, 1);
        // The late report, older than what was forwarded, is not forwarded.
        assert!(c.handle(&reported(24, 1.6), None).unwrap().is_empty());
        assert_eq!(c.figures().counters.superseded, 1);

        // Without `network.fill_in`, followers wait for the vehicle's own next report.
        let mut m = model();
        m.network.fill_in = false;
        let roads = [(4, Road::Merge), (5, Road::Main)];
        let mut c = Coordinator::new(
            roads.into_iter().collect(),
            1,
            Clock::Realtime,
            Mode::Event,
            &m,
        );
        c.handle(&frame(meas(4, Road::Merge, 1, false)), None)
            .unwrap();
        c.handle(&frame(meas(5, Road::Main, 2, false)), None)
            .unwrap();
        c.handle(&reported(10, 1.0), None).unwrap();
        for (tick, x) in [(20, 1.3), (22, 1.35), (24, 1.6), (26, 1.65)] {
            assert!(neighbour_updates(&c.handle(&frame(at(tick, x)), None).unwrap()).is_empty());
        }
        assert_eq!(c.figures().counters.filled_in, 0);
    }

    #[test]
    fn realtime_frames_are_checked_like_lockstep_instants() {
        use Road::{Main, Merge};
        let mut c = lab();
        // Two measurements of one vehicle in one frame, one of another tick, an empty frame
        // that does not finish: refused whole.
        let twice = instant(
            40,
            &[meas(1, Main, 40, false), meas(1, Main, 40, false)],
            false,
        );
        assert!(matches!(c.handle(&twice, None), Err(Rejection::NotMine(1))));
        let mixed = instant(
            40,
            &[meas(1, Main, 40, false), meas(2, Main, 38, false)],
            false,
        );
        assert!(matches!(
            c.handle(&mixed, None),
            Err(Rejection::WrongInstant)
        ));
        assert!(matches!(
            c.handle(&instant(40, &[], false), None),
            Err(Rejection::WrongInstant)
        ));
        // With the plant owners of a secure run, a frame measuring another plant's vehicle.
        c.set_owners(Some(
            [(1, 0), (2, 0), (3, 1), (4, 1), (5, 0)]
                .into_iter()
                .collect(),
        ));
        let forged = instant_of(0, 40, &[meas(3, Merge, 40, false)], false);
        assert!(matches!(
            c.handle(&forged, None),
            Err(Rejection::NotMine(3))
        ));
        // A frame may also finish; a second `finished` from the same plant is refused.
        assert!(c
            .handle(&instant(50, &[meas(1, Main, 50, true)], true), None)
            .is_ok());
        assert!(matches!(
            c.handle(&instant(52, &[], true), None),
            Err(Rejection::WrongInstant)
        ));
    }

    #[test]
    fn a_lost_vehicle_that_comes_back_stays_out() {
        let mut c = lab();
        c.handle(&report(4, 10), None).unwrap();
        // Its token at start: nothing to say.
        assert!(c.peer_back(4).is_empty());
        c.peer_lost(4);
        // Back (a freeze or a cut link longer than the lease): its reports are refused, and it
        // is told it has left the queue.
        assert_eq!(
            c.handle(&report(4, 30), None),
            Err(Rejection::VehicleLost(4))
        );
        let out = c.peer_back(4);
        assert!(
            matches!(out.as_slice(), [Message::Index(i)] if i.vehicle == 4 && i.index == -1),
            "{out:?}"
        );
        assert_eq!(c.figures().counters.lost_vehicles, vec![4]);
        let losses = &c.figures().counters.losses;
        assert_eq!(losses.len(), 1);
        assert_eq!(losses[0].last_report_tick, Some(10));
        assert!(losses[0].back_tick.is_some());
    }

    // --- Lockstep: the barrier protocol, fed message by message. ---

    fn lockstep_in(mode: Mode, roads: &[(VehicleId, Road)]) -> Coordinator {
        let roads = roads.iter().copied().collect();
        Coordinator::new(roads, 1, Clock::Lockstep, mode, &model())
    }

    fn lockstep(roads: &[(VehicleId, Road)]) -> Coordinator {
        lockstep_in(Mode::Event, roads)
    }

    /// Realtime: plant 0's localization frame of one measurement (`meas` / `at`).
    fn frame(m: Message) -> Message {
        let Message::Measurement(x) = m else {
            panic!("not a measurement: {m:?}")
        };
        instant(x.tick, &[m], false)
    }

    /// Plant 0's `Instant`, carrying these measurements (`meas` / `meas_at` messages).
    fn instant(tick: Tick, measured: &[Message], finished: bool) -> Message {
        instant_of(0, tick, measured, finished)
    }

    fn instant_of(plant: PlantId, tick: Tick, measured: &[Message], finished: bool) -> Message {
        let measured = measured
            .iter()
            .map(|m| match m {
                Message::Measurement(m) => *m,
                other => panic!("not a measurement: {other:?}"),
            })
            .collect();
        Message::Sync(Sync::Instant {
            plant,
            tick,
            measured,
            finished,
        })
    }

    fn decided(vehicle: VehicleId, tick: Tick, reports: u32, commands: u32) -> Message {
        Message::Sync(Sync::Decided {
            vehicle,
            tick,
            reports,
            commands,
        })
    }

    /// What came out, compactly: I(vehicle, index), N(to, about), G(vehicle: neighbour updates,
    /// index updates), Done(commands), End.
    fn said(out: &[Message]) -> Vec<String> {
        out.iter()
            .map(|m| match m {
                Message::Index(i) => format!("I{}:{}", i.vehicle, i.index),
                Message::NeighbourUpdate(n) => format!("N{}<{}", n.to, n.about),
                Message::Sync(Sync::Go {
                    vehicle,
                    neighbour_updates,
                    index_updates,
                    ..
                }) => format!("G{vehicle}:{neighbour_updates}/{index_updates}"),
                Message::Sync(Sync::Done { commands, .. }) => format!("Done{commands:?}"),
                Message::Sync(Sync::End { tick }) => format!("End{tick}"),
                other => format!("{other:?}"),
            })
            .collect()
    }

    fn feed(c: &mut Coordinator, inputs: &[Message]) -> Vec<String> {
        let mut out = Vec::new();
        for m in inputs {
            out.extend(c.handle(m, None).unwrap());
        }
        said(&out)
    }

    #[test]
    fn an_instant_starts_once_every_plant_is_in_and_releases_leaders_first() {
        use Road::Main;
        // Two plants: 1 is plant 0's, 2 plant 1's.
        let roads = [(1, Main), (2, Main)].into_iter().collect();
        let mut c = Coordinator::new(roads, 2, Clock::Lockstep, Mode::Event, &model());
        let plant_1 = instant_of(1, 0, &[meas(2, Main, 0, false)], false);
        assert!(feed(&mut c, &[plant_1]).is_empty());
        // Both plants in: arrivals get their places (in id order, whichever plant came
        // first); 1 has no leader and may decide; 2 waits.
        assert_eq!(
            feed(&mut c, &[instant(0, &[meas(1, Main, 0, false)], false)]),
            ["I1:1", "I2:2", "G1:0/1"]
        );
        // 1 reports (forwarded to its follower 2) and decides: now 2 may go, expecting that
        // neighbour update and its index update.
        assert_eq!(feed(&mut c, &[report(1, 0)]), ["N2<1"]);
        assert_eq!(feed(&mut c, &[decided(1, 0, 1, 1)]), ["G2:1/1"]);
        assert_eq!(
            feed(&mut c, &[report(2, 0), decided(2, 0, 1, 1)]),
            ["Done[(1, 1), (2, 1)]"]
        );
    }

    #[test]
    fn an_instant_may_measure_only_its_own_plants_vehicles_each_once() {
        use Road::Main;
        let roads: BTreeMap<VehicleId, Road> = [(1, Main), (2, Main)].into_iter().collect();
        let two_plants =
            || Coordinator::new(roads.clone(), 2, Clock::Lockstep, Mode::Event, &model());
        // With the owners known (a secure run), plant 0 cannot measure plant 1's vehicle 2.
        let mut c = two_plants();
        c.set_owners(Some([(1, 0), (2, 1)].into_iter().collect()));
        let forged = instant_of(
            0,
            0,
            &[meas(1, Main, 0, false), meas(2, Main, 0, false)],
            false,
        );
        assert_eq!(c.handle(&forged, None), Err(Rejection::NotMine(2)));
        // Refused whole: plant 0's instant is still to come, and then the instant runs.
        assert!(feed(
            &mut c,
            &[instant_of(1, 0, &[meas(2, Main, 0, false)], false)]
        )
        .is_empty());
        assert_eq!(
            feed(
                &mut c,
                &[instant_of(0, 0, &[meas(1, Main, 0, false)], false)]
            ),
            ["I1:1", "I2:2", "G1:0/1"]
        );
        // Without owners any plant may measure any vehicle, but only once per instant.
        let mut c = two_plants();
        feed(
            &mut c,
            &[instant_of(1, 0, &[meas(2, Main, 0, false)], false)],
        );
        let twice = instant_of(
            0,
            0,
            &[meas(1, Main, 0, false), meas(2, Main, 0, false)],
            false,
        );
        assert_eq!(c.handle(&twice, None), Err(Rejection::NotMine(2)));
        let copy = instant_of(
            0,
            0,
            &[meas(1, Main, 0, false), meas(1, Main, 0, false)],
            false,
        );
        assert_eq!(c.handle(&copy, None), Err(Rejection::NotMine(1)));
    }

    #[test]
    fn a_decision_counts_only_once_its_reports_are_in() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main), (2, Main)]);
        feed(
            &mut c,
            &[instant(
                0,
                &[meas(1, Main, 0, false), meas(2, Main, 0, false)],
                false,
            )],
        );
        // Decided arrives before the report it announces: 2 must not be released yet.
        assert!(feed(&mut c, &[decided(1, 0, 1, 1)]).is_empty());
        assert_eq!(feed(&mut c, &[report(1, 0)]), ["N2<1", "G2:1/1"]);
    }

    #[test]
    fn the_last_instant_of_the_last_plant_ends_the_run() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main)]);
        feed(&mut c, &[instant(0, &[meas(1, Main, 0, false)], false)]);
        // 1 reports at x = 1 m: a measurement at x = 0 is outside its box (an own event).
        assert_eq!(
            feed(&mut c, &[report(1, 0), decided(1, 0, 1, 1)]),
            ["Done[(1, 1)]"]
        );
        feed(&mut c, &[instant(2, &[meas(1, Main, 2, false)], true)]);
        assert_eq!(feed(&mut c, &[decided(1, 2, 0, 0)]), ["End2"]);
        assert!(c.is_done());
    }

    #[test]
    fn everyone_acknowledges_the_last_instant_even_with_nothing_to_decide() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main)]);
        feed(&mut c, &[instant(0, &[meas(1, Main, 0, false)], false)]);
        assert_eq!(feed(&mut c, &[decided(1, 0, 0, 0)]), ["Done[]"]);
        // 1 never reported (no box): nothing to decide at tick 2, no Go.
        let Message::Measurement(measurement_2) = meas(1, Main, 2, false) else {
            unreachable!()
        };
        assert_eq!(
            feed(&mut c, &[instant(2, &[meas(1, Main, 2, false)], false)]),
            ["Done[]"]
        );
        // The last instant (not measuring 1): 1 goes, on its measurement of tick 2, so that it
        // holds it before End.
        let last = c.handle(&instant(4, &[], true), None).unwrap();
        assert_eq!(
            last,
            [Message::Sync(Sync::Go {
                vehicle: 1,
                tick: 4,
                measurement: 2,
                neighbour_updates: 0,
                index_updates: 0,
                // Tick 2 had no Go for 1: this one carries the measurement it names.
                own: Some(measurement_2),
            })]
        );
        assert_eq!(feed(&mut c, &[decided(1, 4, 0, 0)]), ["End4"]);
        assert!(c.is_done());
    }

    fn meas_at(vehicle: VehicleId, tick: Tick, x: f64) -> Message {
        Message::Measurement(Measurement {
            vehicle,
            road: Road::Main,
            tick,
            t: 0.0,
            x,
            v: 0.5,
            departed: false,
            stamp_us: 0,
        })
    }

    #[test]
    fn event_triggered_only_vehicles_with_something_to_decide_get_go() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main), (2, Main)]);
        // Vehicle 1 below skips a report it owes (to show who goes): no fill-in for it here.
        c.fill_in = false;
        // Tick 0: both arrive (index updates: both go, in order) and report at x = 1 m.
        feed(
            &mut c,
            &[instant(0, &[meas_at(1, 0, 1.0), meas_at(2, 0, 1.0)], false)],
        );
        feed(&mut c, &[report(1, 0), decided(1, 0, 1, 1)]);
        assert_eq!(
            feed(&mut c, &[report(2, 0), decided(2, 0, 1, 1)]),
            ["Done[(1, 1), (2, 1)]"]
        );
        // Tick 2: both inside their boxes (|x - 1| < 0.25): no Go, the instant is done at once.
        assert_eq!(
            feed(
                &mut c,
                &[instant(2, &[meas_at(1, 2, 1.2), meas_at(2, 2, 0.9)], false)]
            ),
            ["Done[]"]
        );
        // Tick 4: 1 leaves its box (own event), 2 does not: only 1 goes.
        assert_eq!(
            feed(
                &mut c,
                &[instant(
                    4,
                    &[meas_at(1, 4, 1.25), meas_at(2, 4, 1.0)],
                    false
                )]
            ),
            ["G1:0/0"]
        );
        // 1 decides without reporting: 2 still has nothing to decide.
        assert_eq!(feed(&mut c, &[decided(1, 4, 0, 1)]), ["Done[(1, 1)]"]);
        // Tick 6: 1 (still outside) reports; its follower 2 hears of it, so 2 goes too.
        assert_eq!(
            feed(
                &mut c,
                &[instant(6, &[meas_at(1, 6, 1.3), meas_at(2, 6, 1.0)], false)]
            ),
            ["G1:0/0"]
        );
        assert_eq!(feed(&mut c, &[report(1, 6)]), ["N2<1"]);
        assert_eq!(feed(&mut c, &[decided(1, 6, 1, 1)]), ["G2:1/0"]);
        assert_eq!(feed(&mut c, &[decided(2, 6, 0, 0)]), ["Done[(1, 1)]"]);
    }

    #[test]
    fn time_driven_everyone_goes_on_delta_instants_and_nobody_between() {
        use Road::Main;
        let mut c = lockstep_in(Mode::Time, &[(1, Main), (2, Main)]);
        feed(
            &mut c,
            &[instant(0, &[meas_at(1, 0, 1.0), meas_at(2, 0, 1.0)], false)],
        );
        feed(&mut c, &[decided(1, 0, 0, 0)]);
        assert_eq!(feed(&mut c, &[decided(2, 0, 0, 0)]), ["Done[]"]);
        // Tick 2: a sensing instant off the Delta grid (every 3 ticks).
        assert_eq!(
            feed(
                &mut c,
                &[instant(2, &[meas_at(1, 2, 1.0), meas_at(2, 2, 1.0)], false)]
            ),
            ["Done[]"]
        );
        // Tick 3: on the grid, not a sensing instant: both go, leader first.
        assert_eq!(feed(&mut c, &[instant(3, &[], false)]), ["G1:0/0"]);
        assert_eq!(feed(&mut c, &[decided(1, 3, 0, 1)]), ["G2:0/0"]);
    }

    #[test]
    fn go_to_everyone_restores_the_earlier_protocol() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main)]);
        c.go_to_everyone(true);
        feed(&mut c, &[instant(0, &[meas(1, Main, 0, false)], false)]);
        feed(&mut c, &[decided(1, 0, 0, 0)]);
        assert_eq!(
            feed(&mut c, &[instant(2, &[meas(1, Main, 2, false)], false)]),
            ["G1:0/0"]
        );
    }

    #[test]
    fn a_lost_vehicle_never_holds_the_instant() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main), (2, Main)]);
        feed(
            &mut c,
            &[instant(
                0,
                &[meas(1, Main, 0, false), meas(2, Main, 0, false)],
                false,
            )],
        );
        // 1's process dies before deciding: it counts as decided, so its follower goes.
        assert_eq!(said(&c.peer_lost(1)), ["G2:0/1"]);
        assert_eq!(feed(&mut c, &[decided(2, 0, 0, 0)]), ["Done[]"]);
        assert_eq!(c.figures().counters.lost_vehicles, vec![1]);
    }

    #[test]
    fn a_vehicle_dropped_at_an_instant_still_acknowledges_it() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main), (2, Main)]);
        feed(
            &mut c,
            &[instant(
                0,
                &[meas(1, Main, 0, false), meas(2, Main, 0, false)],
                false,
            )],
        );
        feed(&mut c, &[decided(1, 0, 0, 0), decided(2, 0, 0, 0)]);
        // 1 crosses at tick 2, 2 at tick 4: 1 (then at index 0) is dropped at tick 4.
        feed(
            &mut c,
            &[instant(
                2,
                &[meas(1, Main, 2, true), meas(2, Main, 2, false)],
                false,
            )],
        );
        feed(&mut c, &[decided(1, 2, 0, 0), decided(2, 2, 0, 0)]);
        let out = feed(
            &mut c,
            &[instant(
                4,
                &[meas(1, Main, 4, true), meas(2, Main, 4, true)],
                false,
            )],
        );
        assert_eq!(out, ["I1:-1", "I2:0", "G1:0/1", "G2:0/1"]);
        // The instant waits for the dropped vehicle too.
        assert!(feed(&mut c, &[decided(2, 4, 0, 0)]).is_empty());
        assert_eq!(feed(&mut c, &[decided(1, 4, 0, 0)]), ["Done[]"]);
    }

    #[test]
    fn barrier_messages_that_cannot_be_right_are_refused_with_the_reason() {
        use Road::Main;
        let mut c = lockstep(&[(1, Main)]);
        let refuse = |c: &mut Coordinator, m: Message| c.handle(&m, None).unwrap_err();
        let from_plant_5 = Message::Sync(Sync::Instant {
            plant: 5,
            tick: 0,
            measured: vec![],
            finished: false,
        });
        assert_eq!(refuse(&mut c, from_plant_5), Rejection::UnknownPlant(5));
        // An instant measuring a vehicle outside the run, or at another tick: refused whole.
        let (one, nine) = (meas(1, Main, 0, false), meas(9, Main, 0, false));
        assert_eq!(
            refuse(&mut c, instant(0, &[one.clone(), nine], false)),
            Rejection::UnknownVehicle(9)
        );
        assert_eq!(
            refuse(&mut c, instant(0, &[meas(1, Main, 2, false)], false)),
            Rejection::WrongInstant
        );
        // Lockstep takes the measurements from the instants, not from the localization stream.
        assert_eq!(refuse(&mut c, one.clone()), Rejection::Unexpected);
        feed(&mut c, &[instant(0, &[meas(1, Main, 0, false)], false)]);
        assert_eq!(
            refuse(&mut c, instant(0, &[one], false)),
            Rejection::WrongInstant
        );
        assert_eq!(refuse(&mut c, decided(1, 7, 0, 0)), Rejection::WrongInstant);
        let command = Message::Command(mergebed_protocol::wire::Command {
            vehicle: 1,
            tick: 0,
            u: 0.0,
            stamp_us: 0,
        });
        assert_eq!(refuse(&mut c, command), Rejection::Unexpected);
        // None of this disturbed the instant.
        assert_eq!(feed(&mut c, &[decided(1, 0, 0, 0)]), ["Done[]"]);
    }
}
