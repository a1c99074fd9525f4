//! The one interface every role state machine offers its drivers.
//!
//! A role (plant, coordinator, vehicle) has no sockets, no clock and no runtime. A driver feeds it
//! inputs and publishes what it answers, nothing more; so the in-memory bus, the Zenoh processes
//! and a replay of a recording are each one small loop over these calls (the shape of
//! quinn-proto's `Connection`, driven by `quinn`).
//!
//! Calls, in the order a driver makes them:
//! - [`Role::start`] once, when the run begins (every process is up);
//! - [`Role::handle`] for each input message, in arrival order;
//! - [`Role::on_idle`] when the driver has handed over every input that was waiting (realtime: a
//!   vehicle decides once on everything it took, rather than once per input);
//! - [`Role::on_tick`] at each tick of the driver's wall clock (realtime plants integrate);
//! - [`Role::peer_lost`] when a vehicle's process goes away;
//! - [`Role::is_done`] to know when to stop, then [`Role::figures`] for what it measured.
//!
//! A driver that records a run or shows it live also takes [`Role::observations`] after a call:
//! what the role saw that its messages do not carry (a plant's ground truth, a vehicle's QP
//! outcomes). Whether anyone takes them changes nothing the role decides.
//!
//! `now` is the driver's wall clock, microseconds since the process started, in realtime runs
//! only (`None` in lockstep and in the simulator). It feeds latency figures and nothing else: no
//! decision may depend on it, which is what keeps lockstep runs bit-exact.

use crate::qp::QpStatus;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::Message;
use mergebed_protocol::{Rejection, Road, VehicleId};
use serde::{Deserialize, Serialize};

/// Wall-clock microseconds (realtime only); see the module documentation.
pub type Now = Option<u64>;

/// One body's true state at a tick, as a plant holds it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthBody {
    pub vehicle: VehicleId,
    pub road: Road,
    pub x: f64,
    pub v: f64,
    /// The acceleration applied over the tick that ended here (0 once departed).
    pub u: f64,
    /// Has crossed the merging point.
    pub departed: bool,
}

/// What a role saw that its wire messages do not carry, for recordings and live views only
/// (never on the V2I channels, never counted in a run's figures).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Observation {
    /// A plant's ground truth at one tick: every body it holds.
    Truth {
        tick: Tick,
        t: f64,
        bodies: Vec<TruthBody>,
    },
    /// A robot's pose on its road, as its bridge localized it (`mergebed robots`): live views
    /// draw the robot where it really is, off the centre line and turned.
    Robot {
        vehicle: VehicleId,
        /// Capture time of the pose, run time, s.
        t: f64,
        road: Road,
        /// Along its road, m.
        x: f64,
        /// Off its centre line (positive left), m.
        lateral: f64,
        /// Its heading minus the road's, rad.
        heading_error: f64,
    },
    /// A vehicle's QP that decided a command.
    Solve {
        vehicle: VehicleId,
        tick: Tick,
        t: f64,
        status: QpStatus,
        u: f64,
        iterations: u32,
    },
}

pub trait Role {
    /// What the role measured, handed over at the end of the run.
    type Figures;

    /// The run begins: what the role publishes first.
    fn start(&mut self, now: Now) -> Vec<Message>;

    /// One input message: what to publish in answer, or why it was refused (the driver counts
    /// the refusal by reason and goes on).
    fn handle(&mut self, message: &Message, now: Now) -> Result<Vec<Message>, Rejection>;

    /// Every waiting input has been handed over.
    fn on_idle(&mut self) -> Vec<Message> {
        Vec::new()
    }

    /// One tick of the driver's wall clock went by (realtime).
    fn on_tick(&mut self, now: Now) -> Vec<Message> {
        let _ = now;
        Vec::new()
    }

    /// The process of `vehicle` went away (its liveliness token was withdrawn).
    fn peer_lost(&mut self, vehicle: VehicleId) -> Vec<Message> {
        let _ = vehicle;
        Vec::new()
    }

    /// The liveliness token of `vehicle` is up (at start, or again after it was lost: a frozen
    /// process or a cut link that came back).
    fn peer_back(&mut self, vehicle: VehicleId) -> Vec<Message> {
        let _ = vehicle;
        Vec::new()
    }

    /// Nothing more to do: the driver may stop and collect the figures.
    fn is_done(&self) -> bool;

    /// What the role measured so far (also after an interrupted run).
    fn figures(&mut self) -> Self::Figures;

    /// What happened inside the role since the last call that its messages do not show (see
    /// [`Observation`]). None by default.
    fn observations(&mut self) -> Vec<Observation> {
        Vec::new()
    }
}
