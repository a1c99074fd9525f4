//! The controller of one vehicle, as a trait: what a vehicle process knows goes in, what to do
//! comes out, with no I/O and no clock (like [`crate::role::Role`]).
//!
//! The vehicle role (`mergebed-vehicle`) is the driver of any controller: it takes the messages
//! (its measurements, its neighbours' reports as the coordinator routed them, its place in the
//! queue, the lockstep barriers), keeps what they say, and at each decision point hands the
//! controller a [`Situation`]. The controller answers with a [`Decision`]: the control to hold,
//! whether to publish its state now (V2I), and the QPs it solved, for the figures. When to
//! decide and when to report is the controller's business: event-triggered and time-driven OCBF
//! are two implementations (`mergebed_vehicle::ocbf`). A controller never sees ground truth.
//!
//! Between decisions the driver forwards what arrives through the `on_*` hooks, in arrival
//! order, so a controller can judge each input as it comes (the event-triggered OCBF checks
//! each neighbour update against the box its current QP guards).

use crate::dynamics::State;
use crate::ocbf::{Neighbours, QpRecord};
use crate::qp::{QpStatus, QpVerify};
use crate::queue::Place;
use crate::report::EventCounts;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{Measurement, Sensed};
use mergebed_protocol::{Neighbour, VehicleId};

/// What the vehicle knows at a decision point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Situation {
    /// The instant decided at: the command answers it.
    pub tick: Tick,
    /// The latest own measurement taken (the one decided on).
    pub own: Measurement,
    /// Its place in the queue: index, leader (i_p) and merge neighbour (i_c) by id.
    pub place: Option<Place>,
    /// The latest report of the leader and of the merge neighbour the place names.
    pub leader: Option<(VehicleId, State)>,
    pub merge: Option<(VehicleId, State)>,
    /// The own measured state it last reported (V2I), and that measurement's tick.
    pub last_report: Option<(Tick, State)>,
    /// Past the merging point: nothing is controlled any more (the plant cruises the body); a
    /// controller may still report, since followers may use the vehicle as a neighbour.
    pub departed: bool,
    /// What its own sensor saw with the measurement decided on (`control.kind = "idm"` only:
    /// the plant sends none otherwise).
    pub sensed: Option<Sensed>,
}

impl Situation {
    /// What a vehicle knows with nothing but its own measurement `own` (decided on at its
    /// tick): no place in the queue, no neighbour's report, no report of its own, no reading.
    pub fn measured(own: Measurement) -> Situation {
        Situation {
            tick: own.tick,
            own,
            place: None,
            leader: None,
            merge: None,
            last_report: None,
            departed: own.departed,
            sensed: None,
        }
    }

    /// The own measured state.
    pub fn me(&self) -> State {
        State::new(self.own.x, self.own.v)
    }

    /// The neighbours' latest reported states, as the OCBF rows and the shield take them.
    pub fn neighbours(&self) -> Neighbours {
        Neighbours {
            leader: self.leader.map(|(_, s)| s),
            merge: self.merge.map(|(_, s)| s),
        }
    }

    /// It already reported the measurement it decides on (past the merging point, a body no
    /// longer measured has nothing new to report).
    pub fn reported_this_measurement(&self) -> bool {
        self.last_report
            .is_some_and(|(tick, _)| tick == self.own.tick)
    }

    /// Its place names a leader or a merge neighbour it has no report of.
    pub fn neighbour_unheard(&self) -> bool {
        self.place.is_some_and(|p| {
            (p.leader.is_some() && self.leader.is_none())
                || (p.merge.is_some() && self.merge.is_none())
        })
    }
}

/// A QP solved at a decision, and what the figures say about it.
#[derive(Debug, Clone, PartialEq)]
pub struct Solve {
    /// The deciding QP's outcome.
    pub status: QpStatus,
    /// Every QP solved on the way (one of them decides).
    pub records: Vec<QpRecord>,
    /// Infeasible on measured states inside its rows' safe set (see
    /// `ocbf::in_safe_set`).
    pub infeasible_in_safe_set: bool,
}

/// What a controller decided.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Decision {
    /// The control to hold from now on (`None`: the one in force stays, and no command is
    /// sent).
    pub command: Option<f64>,
    /// Publish the own state now (a state report, V2I up).
    pub report: bool,
    /// Why it decided: the events and re-solves it counts.
    pub events: EventCounts,
    /// The QP that set `command`, if one did.
    pub solve: Option<Solve>,
    /// It braked because its place names a neighbour it has no report of.
    pub unheard_neighbour: bool,
}

/// A vehicle's controller: see the module doc.
pub trait Controller: Send {
    /// An own measurement was taken (before any decision on it).
    fn on_measurement(&mut self, _m: &Measurement) {}

    /// A neighbour's report was taken. `missed`: reports about it were lost before this one.
    fn on_neighbour(&mut self, _which: Neighbour, _state: State, _missed: bool) {}

    /// Its leader or merge neighbour changed: a new place in the queue, or a relation taken
    /// from an update.
    fn on_relation_changed(&mut self) {}

    /// The vehicle in slot `which` changed: what it knew of the old one is gone.
    fn on_neighbour_forgotten(&mut self, _which: Neighbour) {}

    /// Decides at a decision point (lockstep: each released barrier; realtime: after each
    /// batch of inputs).
    fn decide(&mut self, s: &Situation) -> Decision;

    /// Lockstep: whether a measurement replaced without a decision on it should have been
    /// decided on (the figures count such misses); `last_report` as in [`Situation`].
    fn missed(&self, _tick: Tick, _me: State, _last_report: Option<State>) -> bool {
        false
    }

    /// Where its solver and a cross-check disagreed (`control.verify_qp`).
    fn qp_verify(&self) -> Option<QpVerify> {
        None
    }
}
