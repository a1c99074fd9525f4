//! The paper's Fig. 5: a merging margin over time, event-triggered against time-driven, both
//! as it truly was and as the lab would have plotted it from its localization.
//!
//! The measured margin is rebuilt exactly, not estimated: the plant draws each vehicle's noise
//! from a stream seeded by the run seed and the vehicle id, one draw per sensing sample, and the
//! run folder's samples are those sensing samples of the true state. Replaying the stream over
//! them gives back the very measurements the plant took (in realtime sent on `measurement/<vid>`,
//! in lockstep inside the barrier's `Instant` and `Go`).

use crate::output::{RunData, SampleRow};
use crate::plots::{self, Series};
use mergebed_common::cbf::b_merge;
use mergebed_common::dynamics::State;
use mergebed_common::model::Model;
use mergebed_common::noise::NoiseSource;
use mergebed_common::queue::QueueTable;
use mergebed_common::scenario::Scenario;
use mergebed_protocol::VehicleId;
use std::collections::BTreeMap;

/// The vehicle whose true merging margin got smallest in `data` (the tightest merge).
pub fn tightest_merge(data: &RunData) -> Option<VehicleId> {
    data.report
        .per_vehicle
        .iter()
        .filter_map(|v| v.min_b_merge.map(|b| (v.vehicle, b)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(v, _)| v)
}

/// The merging margin of `vehicle` at every sensing sample, true and measured: (t, true, measured).
pub fn merge_margin(
    scenario: &Scenario,
    data: &RunData,
    vehicle: VehicleId,
) -> Vec<(f64, f64, f64)> {
    let model = Model::from_scenario(scenario);
    let mut ticks: BTreeMap<u64, Vec<&SampleRow>> = BTreeMap::new();
    for row in &data.samples {
        ticks.entry(row.tick).or_default().push(row);
    }
    let mut noise: BTreeMap<VehicleId, NoiseSource> = BTreeMap::new();
    let mut queue = QueueTable::new();
    let mut departed = std::collections::BTreeSet::new();
    let mut out = Vec::new();
    for rows in ticks.values_mut() {
        rows.sort_by_key(|r| r.vehicle);
        let mut measured: BTreeMap<VehicleId, (State, State)> = BTreeMap::new();
        for r in rows.iter() {
            let truth = State::new(r.x, r.v);
            let source = noise.entry(r.vehicle).or_insert_with(|| {
                queue.arrive(r.vehicle, r.road);
                NoiseSource::new(scenario.seed, r.vehicle, model.noise)
            });
            measured.insert(r.vehicle, (truth, source.measure(truth)));
        }
        for r in rows.iter() {
            if r.x >= model.length && departed.insert(r.vehicle) {
                queue.depart(r.vehicle);
            }
        }
        let Some(&(me_true, me_measured)) = measured.get(&vehicle) else {
            continue;
        };
        if me_true.x >= model.length {
            continue;
        }
        let Some(other) = queue.place(vehicle).and_then(|p| p.merge) else {
            continue;
        };
        let Some(&(other_true, other_measured)) = measured.get(&other) else {
            continue;
        };
        let t = rows[0].t;
        out.push((
            t,
            b_merge(me_true, other_true, &model),
            b_merge(me_measured, other_measured, &model),
        ));
    }
    out
}

/// The Fig. 5 plot (SVG) and a line for the summary: the tightest merge of the time-driven run,
/// in both runs, true and measured.
pub fn figure5(scenario: &Scenario, event: &RunData, time: &RunData) -> Option<(String, String)> {
    let vehicle = tightest_merge(time).or_else(|| tightest_merge(event))?;
    let mut series = Vec::new();
    let mut minima = Vec::new();
    for (name, data) in [("event-triggered", event), ("time-driven", time)] {
        let m = merge_margin(scenario, data, vehicle);
        let min = |f: fn(&(f64, f64, f64)) -> f64| m.iter().map(f).fold(f64::INFINITY, f64::min);
        minima.push((name, min(|p| p.1), min(|p| p.2)));
        series.push(Series::new(
            format!("{name}, true"),
            m.iter().map(|p| (p.0, p.1)).collect(),
        ));
        series.push(Series::new(
            format!("{name}, measured"),
            m.iter().map(|p| (p.0, p.2)).collect(),
        ));
    }
    let svg = plots::margins(
        &format!(
            "{}: merging margin b2 of vehicle {vehicle}, true and as measured",
            scenario.name
        ),
        "b2 (m)",
        &series,
    );
    let text = format!(
        "Fig. 5 view (merge_margin.svg), vehicle {vehicle}: min b2 {}.",
        minima
            .iter()
            .map(|(n, t, m)| format!("{n} true {t:.4} m, measured {m:.4} m"))
            .collect::<Vec<_>>()
            .join("; ")
    );
    Some((svg, text))
}
