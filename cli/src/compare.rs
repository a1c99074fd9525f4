//! `mergebed compare`: event-triggered against time-driven on the same arrivals and noise, for
//! one or several alphas, tabulated like the paper's Table I.

use crate::bus::{self, SimOptions};
use crate::output::RunData;
use mergebed_common::report::Report;
use mergebed_common::scenario::{Scenario, ScenarioError};
use mergebed_protocol::Mode;
use serde_json::json;
use std::fmt::Write as _;

/// One alpha's pair of runs.
pub struct Pair {
    pub alpha: f64,
    pub event: RunData,
    pub time: RunData,
}

/// The scenario at each alpha (`--set control.alpha=..`), validated before anything runs.
pub fn scenarios_for(base: &Scenario, alphas: &[f64]) -> Result<Vec<Scenario>, ScenarioError> {
    if alphas.is_empty() {
        return Ok(vec![base.clone()]);
    }
    alphas
        .iter()
        .map(|a| base.with_overrides(&[format!("control.alpha={a}")]))
        .collect()
}

/// Runs every (alpha, mode) pair, two at a time (one per core).
pub fn run(scenarios: &[Scenario], keep_traces: bool) -> Vec<Pair> {
    let jobs: Vec<(usize, Mode)> = (0..scenarios.len())
        .flat_map(|i| [(i, Mode::Event), (i, Mode::Time)])
        .collect();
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
                let Some(&(i, mode)) = jobs.get(j) else { break };
                let mut opts = SimOptions::new(mode);
                opts.keep_traces = keep_traces;
                let data = bus::run(&scenarios[i], &opts);
                slots.lock().expect("no panics while holding")[j] = Some(data);
            });
        }
    });
    let mut it = results.into_iter().map(|r| r.expect("every job ran"));
    scenarios
        .iter()
        .map(|s| Pair {
            alpha: s.alpha(),
            event: it.next().expect("event run"),
            time: it.next().expect("time run"),
        })
        .collect()
}

fn f(v: Option<f64>, d: usize) -> String {
    v.map_or("-".into(), |x| format!("{x:.d$}"))
}

fn pct(a: u64, b: u64) -> String {
    if b == 0 {
        "-".into()
    } else {
        format!("{:.0}%", 100.0 * a as f64 / b as f64)
    }
}

/// The Table-I-shaped comparison (event-triggered / time-driven in every cell).
pub fn table(pairs: &[Pair]) -> String {
    let mut s = String::new();
    if let Some(p) = pairs.first() {
        let r = &p.event.report;
        let _ = writeln!(
            s,
            "# {}: event-triggered / time-driven (seed {}, {} vehicles)\n",
            r.scenario, r.seed, r.vehicles
        );
    }
    let _ = writeln!(s, "| alpha | completed | travel time (s) | avg u^2/2 | fuel (mL) | QPs solved | infeasible QPs | true violations | min b1 / min b2 (m) | V2I messages sent |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
    for p in pairs {
        let (e, t): (&Report, &Report) = (&p.event.report, &p.time.report);
        let _ = writeln!(
            s,
            "| {} | {} / {} | {} / {} | {} / {} | {} / {} | {} ({}) / {} | {} / {} | {} / {} | {} , {} / {} , {} | {} ({}) / {} |",
            p.alpha,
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
            t.qp_infeasible,
            e.safety.violations,
            t.safety.violations,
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
        "\nV2I messages: commands + state reports + neighbour updates + index updates (measurements and lockstep sync not counted).\nAuxiliary sign-of-u QPs (event-triggered only, not in \"QPs solved\"): {}.",
        pairs
            .iter()
            .map(|p| format!("alpha {}: {}", p.alpha, p.event.report.qp_aux))
            .collect::<Vec<_>>()
            .join(", ")
    );
    s
}

/// The ratios file of `compare`.
pub fn ratios(pairs: &[Pair]) -> serde_json::Value {
    let ratio = |a: f64, b: f64| if b == 0.0 { None } else { Some(a / b) };
    let rows: Vec<serde_json::Value> = pairs
        .iter()
        .map(|p| {
            let (e, t) = (&p.event.report, &p.time.report);
            json!({
                "alpha": p.alpha,
                "qp_solved": ratio(e.qp_solved as f64, t.qp_solved as f64),
                "qp_infeasible": ratio(e.qp_infeasible as f64, t.qp_infeasible as f64),
                "infeasible_reduction": ratio(t.qp_infeasible as f64 - e.qp_infeasible as f64, t.qp_infeasible as f64),
                "v2i_messages": ratio(e.messages.v2i_sent() as f64, t.messages.v2i_sent() as f64),
                "state_reports": ratio(e.messages.state.sent as f64, t.messages.state.sent as f64),
                "travel_time_delta_s": match (e.travel_time_avg, t.travel_time_avg) { (Some(a), Some(b)) => Some(a - b), _ => None },
                "energy": match (e.energy_avg, t.energy_avg) { (Some(a), Some(b)) => ratio(a, b), _ => None },
                "fuel": match (e.fuel_avg, t.fuel_avg) { (Some(a), Some(b)) => ratio(a, b), _ => None },
                "violations": { "event": e.safety.violations, "time": t.safety.violations },
            })
        })
        .collect();
    json!({ "pairs": rows })
}
