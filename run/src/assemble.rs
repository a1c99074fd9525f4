//! Turns the figures every role produced into one run: the [`Report`] and the traces a run
//! folder is written from. The in-memory bus, the Zenoh launcher and `mergebed collect` all come
//! through here, so they can only differ in what they measured.

use crate::figures::{ProcessFigures, RoleFigures};
use crate::output::{RunData, SampleRow};
use crate::truth::TruthMerger;
use mergebed_common::arrivals::Arrival;
use mergebed_common::external::ExternalCounts;
use mergebed_common::metrics::percentile;
use mergebed_common::model::Model;
use mergebed_common::network::{NetworkCounts, FAULTABLE};
use mergebed_common::report::{
    averages, EventCounts, Fault, InsertionFigures, NetworkFigures, PartitionFigures, PerVehicle,
    Report, RobotFigures, SafetyFigures, Timing,
};
use mergebed_common::safety::{SafetySummary, ViolationClass};
use mergebed_common::scenario::{ControllerKind, Scenario};
use mergebed_coordinator::CoordinatorCounters;
use mergebed_plant::BodyFigures;
use mergebed_protocol::counts::MessageCounts;
use mergebed_protocol::{Clock, Mode, VehicleId};
use mergebed_vehicle::VehicleCounters;
use std::collections::BTreeMap;

/// What a run was, apart from what its processes measured.
pub struct RunInfo {
    pub scenario: Scenario,
    pub mode: Mode,
    pub clock: Clock,
    pub schedule: Vec<Arrival>,
    pub wall_s: f64,
    pub interrupted: bool,
    /// Keep per-sample rows and the QP trace (off for sweeps that write no run folder).
    pub keep_traces: bool,
}

/// Everything a run measured, merged over its processes.
pub struct RunParts {
    pub scenario: Scenario,
    pub mode: Mode,
    pub clock: Clock,
    pub schedule: Vec<Arrival>,
    pub bodies: Vec<BodyFigures>,
    pub vehicles: BTreeMap<VehicleId, VehicleCounters>,
    pub coordinator: CoordinatorCounters,
    pub messages: MessageCounts,
    pub safety: SafetySummary,
    pub qp_us: Vec<f64>,
    pub latency_ms: Vec<f64>,
    pub lateness_ms: Vec<f64>,
    pub sim_time: f64,
    pub wall_s: f64,
    pub interrupted: bool,
    pub stalled: bool,
    pub max_in_zone: usize,
    pub faults: Vec<Fault>,
    pub network: NetworkFigures,
    pub robots: Vec<RobotFigures>,
    pub qp_verify: Option<mergebed_common::qp::QpVerify>,
}

/// One run from the figures of its processes (each counted its own messages).
pub fn from_processes(info: &RunInfo, processes: Vec<ProcessFigures>) -> RunData {
    let messages = MessageCounts::sum(processes.iter().map(|p| &p.counts));
    let mut lateness_ms = Vec::new();
    let mut rtt_ms = Vec::new();
    let mut roles = Vec::with_capacity(processes.len());
    for p in processes {
        lateness_ms.extend(p.lateness_ms);
        rtt_ms.extend(p.control_rtt_ms);
        roles.push(p.role);
    }
    let mut data = from_roles(info, roles, messages, lateness_ms);
    rtt_ms.sort_by(f64::total_cmp);
    data.report.timing.control_rtt_ms_p50 = percentile(&rtt_ms, 50.0);
    data.report.timing.control_rtt_ms_p99 = percentile(&rtt_ms, 99.0);
    data
}

/// One run from its roles' figures and the message counts of the whole run.
pub fn from_roles(
    info: &RunInfo,
    roles: Vec<RoleFigures>,
    messages: MessageCounts,
    lateness_ms: Vec<f64>,
) -> RunData {
    let mut messages = messages;
    let model = Model::from_scenario(&info.scenario);
    let mut merger = TruthMerger::new(info.keep_traces, model.timebase.sense_every);
    let mut bodies = Vec::new();
    let mut latency_ms = Vec::new();
    let mut last_tick = 0;
    let mut stalled = false;
    let mut vehicles = BTreeMap::new();
    let mut qp_us = Vec::new();
    let mut qp_trace = Vec::new();
    let mut coordinator = CoordinatorCounters::default();
    let mut reports = Vec::new();
    let mut network = NetworkCounts::default();
    let mut robots = Vec::new();
    let mut qp_verify: Option<mergebed_common::qp::QpVerify> = None;
    let mut controller_losses = Vec::new();
    for role in roles {
        match role {
            RoleFigures::Plant(p) => {
                network.add(&p.network);
                robots.extend(p.robots);
                bodies.extend(p.bodies);
                merger.add(p.truth);
                latency_ms.extend(p.latency_ms);
                last_tick = last_tick.max(p.last_tick);
                stalled |= p.stalled;
            }
            RoleFigures::Coordinator(c) => {
                network.add(&c.network);
                coordinator = c.counters;
                reports = c.reports;
            }
            RoleFigures::Vehicle(v) => {
                network.add(&v.network);
                if let Some(q) = &v.qp_verify {
                    qp_verify.get_or_insert_with(Default::default).add(q);
                }
                qp_us.extend(v.solve_us);
                controller_losses.extend(v.controller_losses.iter().map(|l| (v.id, *l)));
                if info.keep_traces {
                    qp_trace.extend(v.trace);
                }
                vehicles.insert(v.id, v.counters);
            }
        }
    }
    // Each loss is watched from its detection to the body's crossing (or the end of the run).
    let end = model.timebase.time(last_tick);
    let crossing = |v: VehicleId| {
        bodies
            .iter()
            .find(|b: &&BodyFigures| b.vehicle == v)
            .and_then(|b| b.t_cross)
            .unwrap_or(end)
    };
    for l in &coordinator.losses {
        let from = model.timebase.time(l.detected_tick);
        merger.watch(l.vehicle, from, crossing(l.vehicle).max(from));
    }
    // Each partition is watched over its window, for each vehicle it cuts off.
    let partitions = &info.scenario.network.partitions;
    for p in partitions {
        for v in &p.vehicles {
            merger.watch(*v, p.from_s, p.to_s);
        }
    }
    // Each time an external controller did not answer, from then until it answered again (or
    // the body crossed).
    controller_losses.sort_by_key(|(v, l)| (l.detected_tick, *v));
    for (v, l) in &controller_losses {
        let from = model.timebase.time(l.detected_tick);
        let to = l.back_tick.map_or(crossing(*v), |t| model.timebase.time(t));
        merger.watch(*v, from, to.max(from));
    }
    merger.observe_all(&model);
    let (loss_windows, rest) = merger.windows.split_at(coordinator.losses.len());
    let cut_off: usize = partitions.iter().map(|p| p.vehicles.len()).sum();
    let (partition_windows, controller_windows) = rest.split_at(cut_off);
    let mut partition_windows = partition_windows.iter();
    let partitions = partitions
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let windows: Vec<_> = partition_windows.by_ref().take(p.vehicles.len()).collect();
            let min = |f: &dyn Fn(&crate::truth::MarginWindow) -> Option<f64>| {
                windows.iter().filter_map(|w| f(w)).reduce(f64::min)
            };
            let cut = |(tick, v): &&(u64, VehicleId)| {
                let t = model.timebase.time(*tick);
                p.vehicles.contains(v) && t >= p.from_s && t <= p.to_s + 1e-9
            };
            let fill_ins: Vec<&(u64, VehicleId)> =
                coordinator.fill_ins.iter().filter(cut).collect();
            PartitionFigures {
                detected_s: fill_ins.first().map(|(tick, _)| model.timebase.time(*tick)),
                filled_in: fill_ins.len() as u64,
                vehicles: p.vehicles.clone(),
                from_s: p.from_s,
                to_s: p.to_s,
                channels: p.channels().iter().map(|c| c.name().to_string()).collect(),
                dropped: network.partitions.get(&i).copied().unwrap_or(0),
                min_b_rear: min(&|w| w.own_rear),
                min_b_merge: min(&|w| w.own_merge),
                min_b_others: min(&|w| w.others),
            }
        })
        .collect();
    for (name, f) in &network.channels {
        if let Some(c) = FAULTABLE.into_iter().find(|c| c.name() == name) {
            let count = messages.get_mut(c);
            count.dropped += f.dropped;
            count.delayed += f.delayed;
        }
    }
    let network = NetworkFigures {
        perfect: model.network.is_perfect(),
        seed: model.network.seed,
        partitions,
        missed_reports: coordinator.missed_reports,
        missed_updates: vehicles.values().map(|c| c.missed_updates).sum(),
        relations_adopted: vehicles.values().map(|c| c.relations_adopted).sum(),
        filled_in: coordinator.filled_in,
        unheard_neighbour: vehicles.values().map(|c| c.unheard_neighbour).sum(),
        superseded: coordinator.superseded,
    };
    // A vehicle without its process or its controller: the body follows the fallback; its
    // margins are those of the window watched for it.
    let lost = |kind: &str, vehicle, w: &crate::truth::MarginWindow, last_report_t, back_t| Fault {
        kind: kind.into(),
        vehicle,
        detected_t: w.from,
        last_report_t,
        back_t,
        fallback: Some(model.lost_fallback),
        detail: None,
        until_t: w.to,
        min_b_rear: w.own_rear,
        min_b_merge: w.own_merge,
        min_b_others: w.others,
    };
    let mut faults: Vec<Fault> = coordinator
        .losses
        .iter()
        .zip(loss_windows)
        .map(|(l, w)| {
            let time = |t: Option<u64>| t.map(|t| model.timebase.time(t));
            lost(
                "vehicle_lost",
                l.vehicle,
                w,
                time(l.last_report_tick),
                time(l.back_tick),
            )
        })
        .collect();
    for ((v, l), w) in controller_losses.iter().zip(controller_windows) {
        let back_t = l.back_tick.map(|t| model.timebase.time(t));
        faults.push(lost("controller_lost", *v, w, None, back_t));
    }
    // A robot its bridge stopped: a fault of its own kind (its margins are in the run's).
    robots.sort_by_key(|r: &RobotFigures| r.vehicle);
    for r in &robots {
        for trip in &r.trips {
            faults.push(Fault {
                kind: format!("robot_{}", trip.kind),
                vehicle: r.vehicle,
                detected_t: trip.t,
                last_report_t: None,
                back_t: None,
                fallback: None,
                detail: Some(format!("{}: {}", r.name, trip.detail)),
                until_t: model.timebase.time(last_tick),
                min_b_rear: None,
                min_b_merge: None,
                min_b_others: None,
            });
        }
    }
    // A vehicle process that left no figures was lost too, even if liveliness missed it.
    for a in &info.schedule {
        if !vehicles.contains_key(&a.vehicle) && !coordinator.lost_vehicles.contains(&a.vehicle) {
            coordinator.lost_vehicles.push(a.vehicle);
        }
    }
    coordinator.lost_vehicles.sort_unstable();
    let parts = RunParts {
        scenario: info.scenario.clone(),
        mode: info.mode,
        clock: info.clock,
        schedule: info.schedule.clone(),
        bodies,
        vehicles,
        coordinator,
        messages,
        safety: merger.monitor().summary(),
        qp_us,
        latency_ms,
        lateness_ms,
        sim_time: model.timebase.time(last_tick),
        wall_s: info.wall_s,
        interrupted: info.interrupted,
        stalled,
        max_in_zone: merger.max_in_zone,
        faults,
        network,
        robots,
        qp_verify,
    };
    let reports = reports
        .into_iter()
        .map(|(tick, v)| (model.timebase.time(tick), v))
        .collect();
    run_data(&parts, qp_trace, std::mem::take(&mut merger.rows), reports)
}

/// The report plus the traces. The QP trace is put in (instant, vehicle) order, whatever order
/// the roles' figures came in.
fn run_data(
    parts: &RunParts,
    mut qp_trace: Vec<mergebed_vehicle::QpTraceLine>,
    samples: Vec<SampleRow>,
    reports: Vec<(f64, VehicleId)>,
) -> RunData {
    qp_trace.sort_by(|a, b| a.tick.cmp(&b.tick).then(a.vehicle.cmp(&b.vehicle)));
    RunData {
        report: report(parts),
        qp_trace,
        samples,
        reports,
    }
}

/// Sums counts keyed by name.
fn merged<'a>(maps: impl Iterator<Item = &'a BTreeMap<String, u64>>) -> BTreeMap<String, u64> {
    let mut out = BTreeMap::new();
    for m in maps {
        for (k, n) in m {
            *out.entry(k.clone()).or_default() += n;
        }
    }
    out
}

pub fn report(p: &RunParts) -> Report {
    let timebase = Model::from_scenario(&p.scenario).timebase;
    let bodies: BTreeMap<VehicleId, &BodyFigures> =
        p.bodies.iter().map(|b| (b.vehicle, b)).collect();
    let default_counters = VehicleCounters::default();
    let per_vehicle: Vec<PerVehicle> = p
        .schedule
        .iter()
        .map(|a| {
            let body = bodies.get(&a.vehicle);
            let c = p.vehicles.get(&a.vehicle).unwrap_or(&default_counters);
            let margins = p
                .safety
                .per_vehicle
                .get(&a.vehicle)
                .copied()
                .unwrap_or((None, None));
            let t_cross = body.and_then(|b| b.t_cross);
            PerVehicle {
                vehicle: a.vehicle,
                road: a.road,
                t0: body.map_or(a.t, |b| b.t0),
                insertion_delay_s: body.map_or(0.0, |b| (b.t0 - timebase.time(a.tick)).max(0.0)),
                v0: a.v0,
                t_cross,
                travel_time: body.and_then(|b| b.t_cross.map(|tc| tc - b.t0)),
                energy: body.map_or(0.0, |b| b.energy),
                fuel: body.map_or(0.0, |b| b.fuel),
                qp_solved: c.qp_solved,
                qp_infeasible: c.qp_infeasible,
                qp_failed: c.qp_failed,
                qp_aux: c.qp_aux,
                events: c.events,
                min_b_rear: margins.0,
                min_b_merge: margins.1,
            }
        })
        .collect();
    let (travel_time_avg, energy_avg, fuel_avg) = averages(&per_vehicle);
    let mut events = EventCounts::default();
    for c in p.vehicles.values() {
        events.add(&c.events);
    }
    let sum = |f: fn(&VehicleCounters) -> u64| p.vehicles.values().map(f).sum::<u64>();
    let ms = |v: &[f64], q: f64| percentile(v, q);
    Report {
        scenario: p.scenario.name.clone(),
        scenario_hash: p.scenario.hash(),
        params: p.scenario.clone(),
        alpha: p.scenario.alpha(),
        seed: p.scenario.seed,
        mode: p.mode,
        clock: p.clock,
        version: env!("CARGO_PKG_VERSION").to_string(),
        vehicles: p.schedule.len(),
        completed: per_vehicle
            .iter()
            .filter(|v| v.travel_time.is_some())
            .count(),
        max_in_zone: p.max_in_zone,
        travel_time_avg,
        energy_avg,
        fuel_avg,
        qp_solved: sum(|c| c.qp_solved),
        qp_infeasible: sum(|c| c.qp_infeasible),
        qp_infeasible_by_constraint: merged(
            p.vehicles.values().map(|c| &c.infeasible_by_constraint),
        ),
        qp_infeasible_by_phase: merged(p.vehicles.values().map(|c| &c.infeasible_by_phase)),
        qp_infeasible_in_safe_set: sum(|c| c.infeasible_in_safe_set),
        qp_failed: sum(|c| c.qp_failed),
        qp_aux: sum(|c| c.qp_aux),
        events,
        messages: p.messages.clone(),
        v2i_sent: p.messages.v2i_sent(),
        insertion: InsertionFigures {
            delayed: per_vehicle
                .iter()
                .filter(|v| v.insertion_delay_s > 1e-9)
                .count() as u64,
            max_delay_s: per_vehicle
                .iter()
                .map(|v| v.insertion_delay_s)
                .fold(0.0, f64::max),
        },
        safety: SafetyFigures {
            min_b_rear: p.safety.min_b_rear,
            min_b_merge: p.safety.min_b_merge,
            violations: p.safety.episodes.len() as u64,
            violations_controller: p.safety.count(ViolationClass::Controller),
            violations_unavoidable: p.safety.count(ViolationClass::Unavoidable),
            violation_samples: p.safety.violation_samples,
            violating: p.safety.episodes.clone(),
        },
        lost_vehicles: p.coordinator.lost_vehicles.clone(),
        faults: p.faults.clone(),
        robots: p.robots.clone(),
        qp_verify: p.qp_verify,
        shield: p.scenario.control.shield.unwrap_or(false).then(|| {
            let mut all = mergebed_common::shield::ShieldCounts::default();
            for c in p.vehicles.values() {
                all.merge(&c.shield);
            }
            mergebed_common::report::ShieldFigures::of(&all)
        }),
        external: (p.scenario.control.kind == ControllerKind::External).then(|| {
            let mut all = ExternalCounts::default();
            for c in p.vehicles.values() {
                all.add(&c.external);
            }
            all
        }),
        network: p.network.clone(),
        out_of_order_crossings: p.coordinator.out_of_order_crossings,
        sim_time: p.sim_time,
        interrupted: p.interrupted,
        stalled: p.stalled,
        per_vehicle,
        timing: Timing {
            qp_us_p50: ms(&p.qp_us, 50.0),
            qp_us_p99: ms(&p.qp_us, 99.0),
            latency_ms_p50: ms(&p.latency_ms, 50.0),
            latency_ms_p99: ms(&p.latency_ms, 99.0),
            tick_lateness_ms_p99: ms(&p.lateness_ms, 99.0),
            control_rtt_ms_p50: None,
            control_rtt_ms_p99: None,
            wall_s: p.wall_s,
        },
    }
}
