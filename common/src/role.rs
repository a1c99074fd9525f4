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
//! Each call is also a value, [`Call`], with one [`Call::apply`]: every driver makes its calls
//! through it, and a recording keeps them as they were made.
//!
//! A driver that records a run or shows it live also takes [`Role::observations`] after a call:
//! what the role saw that its messages do not carry (a plant's ground truth, a vehicle's QP
//! outcomes). Whether anyone takes them changes nothing the role decides.
//!
//! `now` is the driver's wall clock, microseconds since the process started, in realtime runs
//! only (`None` in lockstep and in the simulator). It feeds latency figures and nothing else: no
//! decision may depend on it, which is what keeps lockstep runs bit-exact.

use crate::qp::QpStatus;
use mergebed_protocol::keys::Channel;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{self, Message};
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

    /// Lockstep: what the role waits for before the run can go on, in words, if it waits for
    /// anything in particular. A driver says it when nothing has come for a long while, so that
    /// a barrier that lost a message names the message. None by default.
    fn waiting_for(&self) -> Option<String> {
        None
    }
}

/// One call a driver makes on a role, as a value: the in-memory bus, the Zenoh driver and a
/// replay each make a `Call`, [`Call::apply`] it, publish what it gave and (when recording)
/// keep the call. Recordings keep it in this form (`mergebed_record::feed`; PROTOCOL.md,
/// "Recordings"): the variants' order is their number there.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Call {
    /// [`Role::start`].
    Start,
    /// One payload as received on `channel`: decoded (or refused) as every driver decodes it,
    /// then handed to [`Role::handle`].
    Input { channel: Channel, payload: Vec<u8> },
    /// [`Role::on_idle`]: the batch of waiting inputs is over.
    Idle,
    /// [`Role::on_tick`].
    Tick,
    /// [`Role::peer_lost`].
    PeerLost { vehicle: VehicleId },
    /// The driver stopped; `done` is what [`Role::is_done`] said then (false: interrupted).
    /// Applying it calls nothing.
    Stop { done: bool },
    /// [`Role::peer_back`] (last, so that the earlier variants keep their numbers in
    /// recordings).
    PeerBack { vehicle: VehicleId },
}

/// What a call gave.
#[derive(Debug)]
pub struct Applied {
    /// The input as decoded (`None` when it did not decode, or the call was no input).
    pub input: Option<Message>,
    /// What the role answered, or why the input was refused (by the wire or by the role).
    pub result: Result<Vec<Message>, Rejection>,
}

impl Call {
    /// Makes this call on `role` (`now` as in [`Role`]): the one place a call becomes a method
    /// of the role, and an input's bytes a message.
    pub fn apply<R: Role + ?Sized>(&self, role: &mut R, now: Now) -> Applied {
        let answer = |out| Applied {
            input: None,
            result: Ok(out),
        };
        match self {
            Call::Start => answer(role.start(now)),
            Call::Input { channel, payload } => match wire::decode_for(*channel, payload) {
                Ok(m) => Applied {
                    result: role.handle(&m, now),
                    input: Some(m),
                },
                Err(why) => Applied {
                    input: None,
                    result: Err(why),
                },
            },
            Call::Idle => answer(role.on_idle()),
            Call::Tick => answer(role.on_tick(now)),
            Call::PeerLost { vehicle } => answer(role.peer_lost(*vehicle)),
            Call::PeerBack { vehicle } => answer(role.peer_back(*vehicle)),
            Call::Stop { .. } => answer(Vec::new()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mergebed_protocol::wire::Command;

    /// Says which method each call reached.
    #[derive(Default)]
    struct Said(Vec<String>);

    impl Role for Said {
        type Figures = ();
        fn start(&mut self, now: Now) -> Vec<Message> {
            self.0.push(format!("start {now:?}"));
            Vec::new()
        }
        fn handle(&mut self, m: &Message, now: Now) -> Result<Vec<Message>, Rejection> {
            self.0.push(format!("handle {now:?}"));
            Ok(vec![m.clone()])
        }
        fn on_idle(&mut self) -> Vec<Message> {
            self.0.push("idle".into());
            Vec::new()
        }
        fn on_tick(&mut self, now: Now) -> Vec<Message> {
            self.0.push(format!("tick {now:?}"));
            Vec::new()
        }
        fn peer_lost(&mut self, v: VehicleId) -> Vec<Message> {
            self.0.push(format!("lost {v}"));
            Vec::new()
        }
        fn peer_back(&mut self, v: VehicleId) -> Vec<Message> {
            self.0.push(format!("back {v}"));
            Vec::new()
        }
        fn is_done(&self) -> bool {
            false
        }
        fn figures(&mut self) {}
    }

    #[test]
    fn each_call_reaches_its_method_and_an_input_is_decoded_on_its_channel() {
        let command = Message::Command(Command {
            vehicle: 2,
            tick: 7,
            u: -0.5,
            stamp_us: 0,
        });
        let bytes = wire::encode(&command);
        let mut role = Said::default();
        let calls = [
            Call::Start,
            Call::Input {
                channel: Channel::Command,
                payload: bytes.clone(),
            },
            Call::Idle,
            Call::Tick,
            Call::PeerLost { vehicle: 3 },
            Call::PeerBack { vehicle: 3 },
            Call::Stop { done: false },
        ];
        let mut outputs = Vec::new();
        for call in &calls {
            let applied = call.apply(&mut role, Some(5));
            outputs.push(applied.result.unwrap().len());
            assert_eq!(applied.input.is_some(), matches!(call, Call::Input { .. }));
        }
        assert_eq!(
            role.0,
            [
                "start Some(5)",
                "handle Some(5)",
                "idle",
                "tick Some(5)",
                "lost 3",
                "back 3"
            ]
        );
        assert_eq!(outputs, [0, 1, 0, 0, 0, 0, 0]);

        // On another channel, or not a message at all: refused before the role sees it.
        let wrong = Call::Input {
            channel: Channel::Measurement,
            payload: bytes,
        };
        let applied = wrong.apply(&mut role, None);
        assert!(matches!(applied.result, Err(Rejection::WrongChannel)));
        assert!(applied.input.is_none());
        let junk = Call::Input {
            channel: Channel::Command,
            payload: vec![1, 2, 3],
        };
        assert!(junk.apply(&mut role, None).result.is_err());
        assert_eq!(role.0.len(), 6, "no refused input reached the role");
    }
}
