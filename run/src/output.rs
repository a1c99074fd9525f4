//! Run folders: `report.json`, `summary.md`, CSV traces, the QP trace and SVG plots.

use mergebed_common::report::Report;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::Message;
use mergebed_protocol::Road;
use mergebed_protocol::VehicleId;
use mergebed_vehicle::QpTraceLine;
use serde::Serialize;
use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::fs;
use std::io::{self, BufWriter, Write};
use std::path::Path;

/// One body at one sensing tick, with its true margins.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SampleRow {
    pub tick: Tick,
    pub t: f64,
    pub vehicle: VehicleId,
    pub road: Road,
    pub x: f64,
    pub v: f64,
    pub u: f64,
    pub b_rear: Option<f64>,
    pub b_merge: Option<f64>,
}

/// Everything one run produced.
pub struct RunData {
    pub report: Report,
    pub qp_trace: Vec<QpTraceLine>,
    pub samples: Vec<SampleRow>,
    /// (decision time, vehicle) of every state report: the solves, i.e. the events.
    pub reports: Vec<(f64, VehicleId)>,
}

/// A progress bar of vehicles crossed, fed with the messages of a run: a vehicle has crossed
/// when the coordinator gives it index 0. Both the bus and the launcher (which listens to the
/// run's index channel) show it; hidden when off or when stderr is not a terminal.
pub struct CrossingProgress {
    bar: Option<indicatif::ProgressBar>,
    crossed: BTreeSet<VehicleId>,
}

impl CrossingProgress {
    pub fn new(show: bool, vehicles: usize) -> CrossingProgress {
        let bar = show.then(|| {
            let pb = indicatif::ProgressBar::new(vehicles as u64);
            pb.set_style(
                indicatif::ProgressStyle::with_template(
                    "{msg} [{bar:40}] {pos}/{len} vehicles crossed",
                )
                .expect("valid template")
                .progress_chars("=> "),
            );
            pb
        });
        CrossingProgress {
            bar,
            crossed: BTreeSet::new(),
        }
    }

    pub fn observe(&mut self, message: &Message) {
        if let (Some(bar), Message::Index(i)) = (&self.bar, message) {
            if i.index == 0 && self.crossed.insert(i.vehicle) {
                bar.set_position(self.crossed.len() as u64);
            }
        }
    }

    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

fn opt(v: Option<f64>) -> String {
    v.map_or(String::new(), |x| format!("{x}"))
}

fn fmt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.digits$}"))
}

/// Writes the whole run folder.
pub fn write_run(dir: &Path, data: &RunData) -> io::Result<()> {
    write_run_brief(dir, data)?;
    write_samples_csv(dir, &data.samples)?;
    write_qp_trace(dir, &data.qp_trace)?;
    crate::plots::write_plots(&dir.join("plots"), data)?;
    Ok(())
}

/// What a sweep keeps of each run unless asked for traces: the report, its summary, the
/// per-vehicle and per-event tables (kilobytes, against tens of megabytes for the per-sample
/// rows, the QP trace and the plots).
pub fn write_run_brief(dir: &Path, data: &RunData) -> io::Result<()> {
    fs::create_dir_all(dir)?;
    write_report(dir, &data.report)?;
    fs::write(dir.join("summary.md"), run_summary(&data.report))?;
    write_vehicles_csv(dir, &data.report)?;
    write_events_csv(dir, &data.reports)?;
    Ok(())
}

pub fn write_report(dir: &Path, report: &Report) -> io::Result<()> {
    fs::create_dir_all(dir)?;
    let json = serde_json::to_string_pretty(report).expect("report serializes");
    fs::write(dir.join("report.json"), json + "\n")
}

fn write_vehicles_csv(dir: &Path, r: &Report) -> io::Result<()> {
    let mut w = BufWriter::new(fs::File::create(dir.join("vehicles.csv"))?);
    writeln!(w, "vehicle,road,t0,v0,t_cross,travel_time,energy,fuel,qp_solved,qp_infeasible,qp_failed,qp_aux,events_own,events_leader,events_merge,min_b_rear,min_b_merge")?;
    for v in &r.per_vehicle {
        writeln!(
            w,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            v.vehicle,
            v.road,
            v.t0,
            v.v0,
            opt(v.t_cross),
            opt(v.travel_time),
            v.energy,
            v.fuel,
            v.qp_solved,
            v.qp_infeasible,
            v.qp_failed,
            v.qp_aux,
            v.events.own,
            v.events.leader,
            v.events.merge,
            opt(v.min_b_rear),
            opt(v.min_b_merge)
        )?;
    }
    w.flush()
}

fn write_samples_csv(dir: &Path, rows: &[SampleRow]) -> io::Result<()> {
    let mut w = BufWriter::new(fs::File::create(dir.join("samples.csv"))?);
    writeln!(w, "tick,t,vehicle,road,x,v,u,b_rear,b_merge")?;
    for s in rows {
        writeln!(
            w,
            "{},{},{},{},{},{},{},{},{}",
            s.tick,
            s.t,
            s.vehicle,
            s.road,
            s.x,
            s.v,
            s.u,
            opt(s.b_rear),
            opt(s.b_merge)
        )?;
    }
    w.flush()
}

fn write_events_csv(dir: &Path, reports: &[(f64, VehicleId)]) -> io::Result<()> {
    let mut w = BufWriter::new(fs::File::create(dir.join("events.csv"))?);
    writeln!(w, "t,vehicle")?;
    for (t, v) in reports {
        writeln!(w, "{t},{v}")?;
    }
    w.flush()
}

#[derive(Serialize)]
struct TraceJson<'a> {
    t: f64,
    tick: Tick,
    vehicle: VehicleId,
    mode: &'a str,
    kind: mergebed_common::ocbf::QpKind,
    decides: bool,
    qp: mergebed_common::qp::QpMatrices,
    status: mergebed_common::qp::QpStatus,
    u: f64,
    e: Option<f64>,
    iterations: u32,
    solve_us: f64,
}

fn write_qp_trace(dir: &Path, trace: &[QpTraceLine]) -> io::Result<()> {
    let mut w = BufWriter::new(fs::File::create(dir.join("qp_trace.jsonl"))?);
    for line in trace {
        let s = &line.record.solution;
        let j = TraceJson {
            t: line.t,
            tick: line.tick,
            vehicle: line.vehicle,
            mode: line.mode.name(),
            kind: line.record.kind,
            decides: line.record.decides,
            qp: line.record.input.matrices(),
            status: s.status,
            u: s.u,
            e: s.e,
            iterations: s.iterations,
            solve_us: s.solve_us,
        };
        serde_json::to_writer(&mut w, &j).map_err(io::Error::other)?;
        writeln!(w)?;
    }
    w.flush()
}

/// A short Markdown summary of one run; every number comes from the report.
pub fn run_summary(r: &Report) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# {} ({} mode, {} clock, seed {})\n",
        r.scenario,
        r.mode.name(),
        r.clock.name(),
        r.seed
    );
    let _ = writeln!(s, "| figure | value |\n|---|---|");
    let mut rows: Vec<(&str, String)> = vec![
        ("alpha", format!("{}", r.alpha)),
        ("CBF rows", r.params.control.rows.name().to_string()),
        (
            "vehicles completed",
            format!("{} / {}", r.completed, r.vehicles),
        ),
        (
            "most vehicles in the zone at once",
            r.max_in_zone.to_string(),
        ),
        ("travel time avg (s)", fmt(r.travel_time_avg, 3)),
        ("avg integral u^2/2", fmt(r.energy_avg, 3)),
        ("fuel avg (mL)", fmt(r.fuel_avg, 3)),
        ("QPs solved", r.qp_solved.to_string()),
        (
            "QPs infeasible (on states inside the safe set)",
            format!("{} ({})", r.qp_infeasible, r.qp_infeasible_in_safe_set),
        ),
        ("auxiliary QPs (sign of u)", r.qp_aux.to_string()),
        (
            "events own / leader / merge",
            format!(
                "{} / {} / {}",
                r.events.own, r.events.leader, r.events.merge
            ),
        ),
        ("min true b1 (m)", fmt(r.safety.min_b_rear, 4)),
        ("min true b2 (m)", fmt(r.safety.min_b_merge, 4)),
        (
            "true safety violations (controller + unavoidable)",
            format!(
                "{} ({} + {})",
                r.safety.violations,
                r.safety.violations_controller,
                r.safety.violations_unavoidable
            ),
        ),
        (
            "QP solve p50 / p99 (us)",
            format!(
                "{} / {}",
                fmt(r.timing.qp_us_p50, 2),
                fmt(r.timing.qp_us_p99, 2)
            ),
        ),
        ("wall time (s)", format!("{:.2}", r.timing.wall_s)),
    ];
    if let Some(q) = &r.qp_verify {
        rows.push((
            "QPs cross-checked, exact vs clarabel",
            format!(
                "{}: {} status and {} u mismatches (max |du| {:.1e}), {} where clarabel failed",
                q.checked, q.status_mismatch, q.u_mismatch, q.max_du, q.clarabel_failed
            ),
        ));
    }
    if r.timing.latency_ms_p50.is_some() {
        rows.push((
            "latency measurement -> command applied p50 / p99 (ms)",
            format!(
                "{} / {}",
                fmt(r.timing.latency_ms_p50, 2),
                fmt(r.timing.latency_ms_p99, 2)
            ),
        ));
        rows.push((
            "tick lateness p99 (ms)",
            fmt(r.timing.tick_lateness_ms_p99, 2),
        ));
    }
    for (k, v) in rows {
        let _ = writeln!(s, "| {k} | {v} |");
    }
    let _ = writeln!(
        s,
        "\n| channel | sent | received | bytes | rejected |\n|---|---|---|---|---|"
    );
    for (name, c) in r.messages.by_name() {
        let reasons: Vec<String> = c
            .rejected_by_reason
            .iter()
            .map(|(why, n)| format!("{n} {why}"))
            .collect();
        let rejected = if reasons.is_empty() {
            c.rejected.to_string()
        } else {
            format!("{} ({})", c.rejected, reasons.join(", "))
        };
        let _ = writeln!(
            s,
            "| {name} | {} | {} | {} | {rejected} |",
            c.sent, c.received, c.bytes
        );
    }
    if r.clock == mergebed_protocol::Clock::Lockstep && r.messages.measurement.sent == 0 {
        let _ = writeln!(
            s,
            "\nIn lockstep the measurements travel inside the barrier (each plant's `Instant` to \
             the coordinator, then each vehicle's `Go`), so they are counted under `sync`: \
             `measurement` carries none."
        );
    }
    if !r.safety.violating.is_empty() {
        let _ = writeln!(
            s,
            "\n| violating vehicle | constraint | with | from (s) | to (s) | min b (m) | class |\n|---|---|---|---|---|---|---|"
        );
        for v in &r.safety.violating {
            let _ = writeln!(
                s,
                "| {} | {:?} | {} | {:.2} | {:.2} | {:.3} | {:?} |",
                v.vehicle, v.constraint, v.neighbour, v.t_start, v.t_end, v.min_b, v.class
            );
        }
    }
    if r.interrupted {
        let _ = writeln!(
            s,
            "\nThe run was interrupted: these figures are what was measured until then."
        );
    }
    if !r.lost_vehicles.is_empty() {
        let _ = writeln!(s, "\nLost vehicle processes: {:?}", r.lost_vehicles);
        let m = |b: Option<f64>| b.map_or("-".to_string(), |b| format!("{b:.3}"));
        for f in &r.faults {
            let heard = f.last_report_t.map_or("no report before".to_string(), |t| {
                format!("last report at {t:.2} s")
            });
            let back = f.back_t.map_or(String::new(), |t| {
                format!(", back at {t:.2} s and kept out")
            });
            let _ = writeln!(
                s,
                "- vehicle {} lost at {:.2} s ({heard}{back}); its body: {}; until {:.2} s its min true b1 / b2 {} / {} m, everyone else's min {} m",
                f.vehicle,
                f.detected_t,
                f.fallback.map_or("stopped", |f| f.name()),
                f.until_t,
                m(f.min_b_rear),
                m(f.min_b_merge),
                m(f.min_b_others)
            );
        }
    }
    if !r.network.perfect {
        let n = &r.network;
        let per_channel: Vec<String> = r
            .messages
            .by_name()
            .filter(|(_, c)| c.dropped + c.delayed > 0)
            .map(|(name, c)| format!("{name} {} dropped, {} delayed", c.dropped, c.delayed))
            .collect();
        let _ = writeln!(
            s,
            "\nEmulated network (seed {}): {}. Reports missed {}, filled in from localization {}, superseded {}; neighbour updates missed {}; relations adopted {}; decisions with an unheard neighbour {}.",
            n.seed,
            if per_channel.is_empty() { "nothing dropped or delayed".to_string() } else { per_channel.join("; ") },
            n.missed_reports,
            n.filled_in,
            n.superseded,
            n.missed_updates,
            n.relations_adopted,
            n.unheard_neighbour
        );
        let m = |b: Option<f64>| b.map_or("-".to_string(), |b| format!("{b:.3}"));
        for p in &n.partitions {
            let _ = writeln!(
                s,
                "- partition of vehicles {:?} from {:.2} s to {:.2} s ({}): {} messages cut; {}; their min true b1 / b2 {} / {} m, everyone else's min {} m",
                p.vehicles,
                p.from_s,
                p.to_s,
                p.channels.join(", "),
                p.dropped,
                p.detected_s.map_or("no report was due".to_string(), |t| format!(
                    "a missing report first noticed at {t:.2} s, {} filled in from localization",
                    p.filled_in
                )),
                m(p.min_b_rear),
                m(p.min_b_merge),
                m(p.min_b_others)
            );
        }
    }
    s
}
