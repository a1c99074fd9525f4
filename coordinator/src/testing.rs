//! What the tests of every module feed the coordinator: measurements, reports, instants, and a
//! realtime lab to feed them to.

use crate::Coordinator;
use mergebed_common::model::Model;
use mergebed_common::scenario::XV;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{Measurement, Message, StateReport, Sync};
use mergebed_protocol::{PlantId, VehicleId};

// What the tests of every module name beside these helpers.
pub(crate) use mergebed_common::role::Role;
pub(crate) use mergebed_protocol::{Clock, Mode, Neighbour, Road};

pub(crate) fn meas(vehicle: VehicleId, road: Road, tick: Tick, departed: bool) -> Message {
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

pub(crate) fn report(vehicle: VehicleId, tick: Tick) -> Message {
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
pub(crate) fn model() -> Model {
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
pub(crate) fn lab() -> Coordinator {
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

pub(crate) fn neighbour_updates(out: &[Message]) -> Vec<(VehicleId, VehicleId, Neighbour)> {
    out.iter()
        .filter_map(|m| match m {
            Message::NeighbourUpdate(n) => Some((n.to, n.about, n.neighbour)),
            _ => None,
        })
        .collect()
}

/// Realtime: plant 0's localization frame of one measurement (`meas` / `at`).
pub(crate) fn frame(m: Message) -> Message {
    let Message::Measurement(x) = m else {
        panic!("not a measurement: {m:?}")
    };
    instant(x.tick, &[m], false)
}

/// Plant 0's `Instant`, carrying these measurements (`meas` / `meas_at` messages).
pub(crate) fn instant(tick: Tick, measured: &[Message], finished: bool) -> Message {
    instant_of(0, tick, measured, finished)
}

pub(crate) fn instant_of(
    plant: PlantId,
    tick: Tick,
    measured: &[Message],
    finished: bool,
) -> Message {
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
