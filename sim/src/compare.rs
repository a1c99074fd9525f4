//! `mergebed compare`: event-triggered against time-driven on the same arrivals and noise, for
//! one scenario or a sweep of one of its fields (`--alpha LIST` is the sweep of
//! `control.alpha`), tabulated like the paper's Table I, with where the infeasible QPs come from
//! and how the violations divide between the controller and the traffic.

use crate::bus::{self, SimOptions};
use mergebed_common::report::Report;
use mergebed_common::scenario::{Scenario, ScenarioError};
use mergebed_protocol::Mode;
use mergebed_run::output::RunData;
use mergebed_run::plots::{self, Series};
use serde_json::json;
use std::fmt::Write as _;

/// One point of a sweep: the field's value and its pair of runs.
pub struct Pair {
    /// The swept value as given (`-` when nothing is swept).
    pub value: String,
    pub event: RunData,
    pub time: RunData,
}

/// A sweep of one scenario field: `KEY=V1,V2,...`.
#[derive(Debug, Clone, PartialEq)]
pub struct Sweep {
    pub key: String,
    pub values: Vec<String>,
}

/// The longest sweep value: it becomes part of a folder's name.
const SWEEP_VALUE_MAX: usize = 64;

impl std::str::FromStr for Sweep {
    type Err = String;
    fn from_str(s: &str) -> Result<Sweep, String> {
        let (key, values) = s.split_once('=').ok_or_else(|| {
            format!("a sweep is KEY=V1,V2,..., e.g. event.s.v=0.25,0.5; got `{s}`")
        })?;
        let values: Vec<String> = values
            .split(',')
            .map(|v| v.trim().to_string())
            .filter(|v| !v.is_empty())
            .collect();
        if key.trim().is_empty() || values.is_empty() {
            return Err(format!(
                "a sweep needs a key and at least one value; got `{s}`"
            ));
        }
        // Each value names its point's run folder (`alpha-0.1`): it must stay one name inside
        // the output folder, never a path (`..`, `/`, an absolute path).
        for v in &values {
            mergebed_protocol::names::check("a sweep value", v, SWEEP_VALUE_MAX)?;
        }
        Ok(Sweep {
            key: key.trim().to_string(),
            values,
        })
    }
}

/// The scenario at each value of the sweep, validated before anything runs.
pub fn scenarios_for(
    base: &Scenario,
    sweep: Option<&Sweep>,
) -> Result<Vec<(String, Scenario)>, ScenarioError> {
    match sweep {
        None => Ok(vec![("-".to_string(), base.clone())]),
        Some(sw) => sw
            .values
            .iter()
            .map(|v| {
                base.with_overrides(&[format!("{}={v}", sw.key)])
                    .map(|s| (v.clone(), s))
            })
            .collect(),
    }
}

/// Runs every (value, mode) pair, two at a time (one per core). The samples are always kept
/// (Fig. 5 needs them); the QP trace only when `qp_trace`.
pub fn run(scenarios: &[(String, Scenario)], qp_trace: bool) -> Vec<Pair> {
    let jobs: Vec<(&Scenario, SimOptions)> = scenarios
        .iter()
        .flat_map(|(_, s)| {
            [Mode::Event, Mode::Time].map(|mode| {
                let mut opts = SimOptions::new(mode);
                opts.keep_qp_trace = qp_trace;
                (s, opts)
            })
        })
        .collect();
    let mut it = run_all(&jobs).into_iter();
    scenarios
        .iter()
        .map(|(value, _)| Pair {
            value: value.clone(),
            event: it.next().expect("event run"),
            time: it.next().expect("time run"),
        })
        .collect()
}

/// Runs every job on the in-memory bus, as many at a time as there are cores; the results in
/// the jobs' order (each run is deterministic, so the order they finish in changes nothing).
pub fn run_all(jobs: &[(&Scenario, SimOptions)]) -> Vec<RunData> {
    let mut results: Vec<Option<RunData>> = (0..jobs.len()).map(|_| None).collect();
    let workers = std::thread::available_parallelism()
        .map_or(2, |n| n.get())
        .min(jobs.len().max(1));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let slots = std::sync::Mutex::new(&mut results);
    std::thread::scope(|s| {
        for _ in 0..workers {
            s.spawn(|| loop {
                let j = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some((scenario, opts)) = jobs.get(j) else {
                    break;
                };
                let data = bus::run(scenario, opts);
                slots.lock().expect("no panics while holding")[j] = Some(data);
            });
        }
    });
    results
        .into_iter()
        .map(|r| r.expect("every job ran"))
        .collect()
}

pub(crate) fn f(v: Option<f64>, d: usize) -> String {
    v.map_or("-".into(), |x| format!("{x:.d$}"))
}

pub(crate) fn pct(a: u64, b: u64) -> String {
    if b == 0 {
        "-".into()
    } else {
        format!("{:.0}%", 100.0 * a as f64 / b as f64)
    }
}

pub(crate) fn share(a: u64, b: u64) -> String {
    if b == 0 {
        "-".into()
    } else {
        format!("{:.2}%", 100.0 * a as f64 / b as f64)
    }
}

/// `3 (1 + 2)`: all violations (controller + unavoidable).
pub(crate) fn violations(r: &Report) -> String {
    format!(
        "{} ({} + {})",
        r.safety.violations, r.safety.violations_controller, r.safety.violations_unavoidable
    )
}

/// `merge 9, rear+speed 1`.
fn breakdown(map: &std::collections::BTreeMap<String, u64>) -> String {
    if map.is_empty() {
        return "-".into();
    }
    map.iter()
        .map(|(k, n)| format!("{k} {n}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The Table-I-shaped comparison (event-triggered / time-driven in every cell), then where the
/// infeasible QPs come from, then what event-triggered control did on this traffic.
pub fn table(key: &str, pairs: &[Pair]) -> String {
    let mut s = String::new();
    if let Some(p) = pairs.first() {
        let r = &p.event.report;
        let _ = writeln!(
            s,
            "# {}: event-triggered / time-driven (seed {}, {} vehicles)\n",
            r.scenario, r.seed, r.vehicles
        );
    }
    let _ = writeln!(s, "| {key} | completed | travel time (s) | avg u^2/2 | fuel (mL) | QPs solved | infeasible QPs (share) | true violations (controller + unavoidable) | min b1 / min b2 (m) | V2I messages sent |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
    for p in pairs {
        let (e, t): (&Report, &Report) = (&p.event.report, &p.time.report);
        let _ = writeln!(
            s,
            "| {} | {} / {} | {} / {} | {} / {} | {} / {} | {} ({}) / {} | {} ({}) / {} ({}) | {} / {} | {} , {} / {} , {} | {} ({}) / {} |",
            p.value,
            e.completed,
            t.completed,
            f(e.travel_time_avg, 2),
            f(t.travel_time_avg, 2),
            f(e.energy_avg, 2),
            f(t.energy_avg, 2),
            f(e.fuel_avg, 2),
            f(t.fuel_avg, 2),
            e.qp_solved,
            pct(e.qp_solved, t.qp_solved),
            t.qp_solved,
            e.qp_infeasible,
            share(e.qp_infeasible, e.qp_solved),
            t.qp_infeasible,
            share(t.qp_infeasible, t.qp_solved),
            violations(e),
            violations(t),
            f(e.safety.min_b_rear, 3),
            f(e.safety.min_b_merge, 3),
            f(t.safety.min_b_rear, 3),
            f(t.safety.min_b_merge, 3),
            e.messages.v2i_sent(),
            pct(e.messages.v2i_sent(), t.messages.v2i_sent()),
            t.messages.v2i_sent(),
        );
    }
    let _ = writeln!(
        s,
        "\n## Where the infeasible QPs come from\n\n| {key} | mode | by constraint | first second after entry / later | on states inside the safe set |\n|---|---|---|---|---|"
    );
    for p in pairs {
        for (name, r) in [("event", &p.event.report), ("time", &p.time.report)] {
            let phase = |k: &str| r.qp_infeasible_by_phase.get(k).copied().unwrap_or(0);
            let _ = writeln!(
                s,
                "| {} | {name} | {} | {} / {} | {} |",
                p.value,
                breakdown(&r.qp_infeasible_by_constraint),
                phase("first_second"),
                phase("later"),
                r.qp_infeasible_in_safe_set
            );
        }
    }
    s.push_str(&network_section(key, pairs));
    let _ = writeln!(s, "\n## What event-triggered control did on this traffic\n");
    for p in pairs {
        let _ = writeln!(s, "- {}", verdict(key, p));
    }
    let _ = writeln!(
        s,
        "\nV2I messages: commands + state reports + neighbour updates + index updates (measurements and sync not counted). A violation is `unavoidable` when even braking at u_min from entry breaks it, given what the neighbour actually did; otherwise it is the controller's.\nAuxiliary sign-of-u QPs (event-triggered only, not in \"QPs solved\"): {}.",
        pairs
            .iter()
            .map(|p| format!("{key} {}: {}", p.value, p.event.report.qp_aux))
            .collect::<Vec<_>>()
            .join(", ")
    );
    s
}

/// The emulated network's faults and what the roles did about them, when any was configured.
fn network_section(key: &str, pairs: &[Pair]) -> String {
    let faulty = |r: &Report| !r.network.perfect;
    if !pairs
        .iter()
        .any(|p| faulty(&p.event.report) || faulty(&p.time.report))
    {
        return String::new();
    }
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\n## The network: faults, and what the roles did about them\n\n| {key} | mode | dropped (state / neighbour / index / measurement / command) | delayed | reports missed / filled in / superseded | updates missed | relations adopted | unheard neighbour |\n|---|---|---|---|---|---|---|---|"
    );
    for p in pairs {
        for (name, r) in [("event", &p.event.report), ("time", &p.time.report)] {
            let m = &r.messages;
            let n = &r.network;
            let delayed: u64 = m.by_name().map(|(_, c)| c.delayed).sum();
            let _ = writeln!(
                s,
                "| {} | {name} | {} / {} / {} / {} / {} | {delayed} | {} / {} / {} | {} | {} | {} |",
                p.value,
                m.state.dropped,
                m.neighbour.dropped,
                m.index.dropped,
                m.measurement.dropped,
                m.command.dropped,
                n.missed_reports,
                n.filled_in,
                n.superseded,
                n.missed_updates,
                n.relations_adopted,
                n.unheard_neighbour,
            );
        }
    }
    for p in pairs {
        for part in &p.event.report.network.partitions {
            let _ = writeln!(
                s,
                "- {key} {}: partition of vehicles {:?} from {} s to {} s ({}): {} messages cut",
                p.value,
                part.vehicles,
                part.from_s,
                part.to_s,
                part.channels.join(", "),
                part.dropped
            );
        }
    }
    let _ = writeln!(
        s,
        "\nA lost report is filled in by the coordinator from localization a sensing period later (`network.fill_in`); a lost neighbour update is seen as a gap in its sequence numbers when the next one comes, and makes that one an event; a lost index update is recovered from the next neighbour update. What a follower guarded between a lost update and the next one is not guaranteed: the true violations above are the evidence (docs/model.md, \"On a lossy network\")."
    );
    s
}

/// One sentence per point, from the numbers: QPs and infeasible QPs against time-driven.
fn verdict(key: &str, p: &Pair) -> String {
    let (e, t) = (&p.event.report, &p.time.report);
    let infeasible = if t.qp_infeasible == 0 && e.qp_infeasible == 0 {
        "neither mode had an infeasible QP".to_string()
    } else if e.qp_infeasible <= t.qp_infeasible {
        format!(
            "{} infeasible QPs against {} ({:.0}% fewer)",
            e.qp_infeasible,
            t.qp_infeasible,
            100.0 * (t.qp_infeasible - e.qp_infeasible) as f64 / t.qp_infeasible.max(1) as f64
        )
    } else {
        format!(
            "{} infeasible QPs against {} (more, not fewer: {} of them in the first second after entry)",
            e.qp_infeasible,
            t.qp_infeasible,
            e.qp_infeasible_by_phase
                .get("first_second")
                .copied()
                .unwrap_or(0)
        )
    };
    format!(
        "{key} {}: event-triggered solved {} of time-driven's QPs, sent {} of its V2I messages; {infeasible}; violations {} against {} (controller + unavoidable); travel time {:+.2} s.",
        p.value,
        pct(e.qp_solved, t.qp_solved),
        pct(e.messages.v2i_sent(), t.messages.v2i_sent()),
        violations(e),
        violations(t),
        e.travel_time_avg.unwrap_or(0.0) - t.travel_time_avg.unwrap_or(0.0),
    )
}

/// Which mode's report of a compare point.
type Pick = fn(&Pair) -> &Report;
/// A count read off a report.
type Count = fn(&Report) -> u64;

/// The trade-off of a sweep over a numeric field, as SVG files: QPs solved, infeasible QPs,
/// violations by class and travel time against the swept value, both modes. Empty when a value
/// is not a number.
pub fn sweep_plots(key: &str, pairs: &[Pair]) -> Vec<(String, String)> {
    let xs: Option<Vec<f64>> = pairs.iter().map(|p| p.value.parse::<f64>().ok()).collect();
    let Some(xs) = xs else {
        return Vec::new();
    };
    let curve = |name: &str, f: &dyn Fn(&Report) -> Option<f64>, pick: Pick| {
        Series::new(
            name,
            xs.iter()
                .zip(pairs)
                .filter_map(|(x, p)| f(pick(p)).map(|y| (*x, y)))
                .collect(),
        )
    };
    let modes: [(&str, Pick); 2] = [
        ("event-triggered", |p| &p.event.report),
        ("time-driven", |p| &p.time.report),
    ];
    let both = |f: &dyn Fn(&Report) -> Option<f64>| {
        modes
            .iter()
            .map(|(name, pick)| curve(name, f, *pick))
            .collect::<Vec<_>>()
    };
    let classes: [(&str, Count); 2] = [
        ("controller", |r| r.safety.violations_controller),
        ("unavoidable", |r| r.safety.violations_unavoidable),
    ];
    let violations = modes
        .iter()
        .flat_map(|(mode, pick)| {
            classes.iter().map(move |(class, count)| {
                curve(
                    &format!("{mode}, {class}"),
                    &|r| Some(count(r) as f64),
                    *pick,
                )
            })
        })
        .collect::<Vec<_>>();
    vec![
        (
            "sweep_qps.svg".into(),
            plots::curves(
                "QPs solved",
                key,
                "QPs",
                &both(&|r| Some(r.qp_solved as f64)),
            ),
        ),
        (
            "sweep_infeasible.svg".into(),
            plots::curves(
                "infeasible QPs",
                key,
                "QPs",
                &both(&|r| Some(r.qp_infeasible as f64)),
            ),
        ),
        (
            "sweep_violations.svg".into(),
            plots::curves("true violations by class", key, "episodes", &violations),
        ),
        (
            "sweep_travel_time.svg".into(),
            plots::curves(
                "average travel time",
                key,
                "s",
                &both(&|r| r.travel_time_avg),
            ),
        ),
    ]
}

/// The ratios file of `compare`.
pub fn ratios(key: &str, pairs: &[Pair]) -> serde_json::Value {
    let ratio = |a: f64, b: f64| if b == 0.0 { None } else { Some(a / b) };
    let rows: Vec<serde_json::Value> = pairs
        .iter()
        .map(|p| {
            let (e, t) = (&p.event.report, &p.time.report);
            json!({
                "key": key,
                "value": p.value,
                "alpha": e.alpha,
                "qp_solved": ratio(e.qp_solved as f64, t.qp_solved as f64),
                "qp_infeasible": ratio(e.qp_infeasible as f64, t.qp_infeasible as f64),
                "infeasible_reduction": ratio(t.qp_infeasible as f64 - e.qp_infeasible as f64, t.qp_infeasible as f64),
                "v2i_messages": ratio(e.messages.v2i_sent() as f64, t.messages.v2i_sent() as f64),
                "state_reports": ratio(e.messages.state.sent as f64, t.messages.state.sent as f64),
                "travel_time_delta_s": match (e.travel_time_avg, t.travel_time_avg) { (Some(a), Some(b)) => Some(a - b), _ => None },
                "energy": match (e.energy_avg, t.energy_avg) { (Some(a), Some(b)) => ratio(a, b), _ => None },
                "fuel": match (e.fuel_avg, t.fuel_avg) { (Some(a), Some(b)) => ratio(a, b), _ => None },
                "violations": {
                    "event": { "controller": e.safety.violations_controller, "unavoidable": e.safety.violations_unavoidable },
                    "time": { "controller": t.safety.violations_controller, "unavoidable": t.safety.violations_unavoidable },
                },
            })
        })
        .collect();
    json!({ "pairs": rows })
}

#[cfg(test)]
mod tests {
    use super::Sweep;
    use std::str::FromStr;

    /// A sweep value names a run folder: a path in it is refused before anything runs.
    #[test]
    fn a_sweep_value_is_a_name_never_a_path() {
        let ok = Sweep::from_str("control.rows=paper,braking-aware").unwrap();
        assert_eq!(ok.values, ["paper", "braking-aware"]);
        assert!(Sweep::from_str("control.alpha=0.1,-0.5,1e-3").is_ok());
        for bad in [
            "description=..",
            "description=../../etc",
            "description=a/b",
            "description=/tmp/x",
        ] {
            let e = Sweep::from_str(bad).unwrap_err();
            assert!(e.contains("a sweep value"), "{bad}: {e}");
        }
    }
}
