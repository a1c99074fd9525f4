//! What the tests of every module build a plant from and feed it: the lab scenario, commands,
//! `Done`s, and a compact view of what came out.

use crate::Plant;
use mergebed_common::model::Model;
use mergebed_common::scenario::Scenario;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::{Clock, VehicleId};

// What the tests of every module name beside these helpers.
pub(crate) use mergebed_common::role::Role;
pub(crate) use mergebed_protocol::wire::{Command, Message, Sync};
pub(crate) use mergebed_protocol::{Mode, Rejection};

pub(crate) fn scenario(overrides: &[&str]) -> Scenario {
    let s = Scenario::from_toml(mergebed_common::testing::LAB2).unwrap();
    s.with_overrides(&overrides.iter().map(|o| o.to_string()).collect::<Vec<_>>())
        .unwrap()
}

pub(crate) fn realtime_plant(s: &Scenario) -> Plant {
    let model = Model::from_scenario(s);
    let schedule = mergebed_common::arrivals::schedule(s);
    Plant::new(0, model, Mode::Event, Clock::Realtime, s.seed, schedule)
}

pub(crate) fn command(vehicle: VehicleId, tick: Tick, u: f64) -> Message {
    Message::Command(Command {
        vehicle,
        tick,
        u,
        stamp_us: 0,
    })
}

pub(crate) fn lockstep_plant(s: &Scenario, mode: Mode) -> Plant {
    let model = Model::from_scenario(s);
    let schedule = mergebed_common::arrivals::schedule(s);
    Plant::new(0, model, mode, Clock::Lockstep, s.seed, schedule)
}

pub(crate) fn done(tick: Tick, commands: &[(VehicleId, u32)]) -> Message {
    Message::Sync(Sync::Done {
        tick,
        commands: commands.to_vec(),
    })
}

/// What came out, compactly: M(vehicle@tick), Instant(tick: measured, finished).
pub(crate) fn said(out: &[Message]) -> Vec<String> {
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
