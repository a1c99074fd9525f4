//! Feed messages, assert exactly what comes out (smoltcp style).

use crate::Vehicle;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{IndexUpdate, Measurement, NeighbourUpdate, Sync};
use mergebed_protocol::{Neighbour, Road, VehicleId};

// What the tests of every module name beside these helpers.
pub(crate) use mergebed_common::role::Role;
pub(crate) use mergebed_protocol::wire::Message;
pub(crate) use mergebed_protocol::{Clock, Mode};

pub(crate) use mergebed_common::testing::lab5_model as model;

pub(crate) fn vehicle(mode: Mode, clock: Clock) -> Vehicle {
    Vehicle::new(2, mode, clock, model())
}

pub(crate) fn meas(vehicle: VehicleId, tick: Tick, x: f64, v: f64) -> Message {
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

pub(crate) fn index(tick: Tick, index: i32, leader: Option<VehicleId>) -> Message {
    Message::Index(IndexUpdate {
        vehicle: 2,
        tick,
        index,
        leader,
        merge: None,
    })
}

pub(crate) fn leader_state(tick: Tick, x: f64, v: f64) -> Message {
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

pub(crate) fn go(
    tick: Tick,
    measurement: Tick,
    neighbour_updates: u32,
    index_updates: u32,
) -> Message {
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
pub(crate) fn go_with(
    tick: Tick,
    own: Message,
    neighbour_updates: u32,
    index_updates: u32,
) -> Message {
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
pub(crate) fn entry_behind_leader() -> [Message; 4] {
    [
        index(0, 2, Some(1)),
        leader_state(0, 2.0, 0.5),
        meas(2, 0, 0.0, 0.5),
        go(0, 0, 1, 1),
    ]
}

/// The kinds of what came out, in order: C(ommand), R(eport), D(ecided r/c).
pub(crate) fn kinds(out: &[Message]) -> Vec<String> {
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

pub(crate) fn feed(v: &mut Vehicle, inputs: &[Message]) -> Vec<Message> {
    let mut out = Vec::new();
    for m in inputs {
        out.extend(v.handle(m, None).unwrap());
    }
    out
}
