//! The in-process simulator end to end: determinism, the paper's trends, safety, message
//! accounting, and bad scenario files.

use crate::support::{error_code, load, mergebed_bin, quick, scenario_path, temp_dir};
use mergebed_common::safety::ViolationClass;
use mergebed_common::scenario::Scenario;
use mergebed_protocol::Mode;
use mergebed_sim::bus::{self, SimOptions};
use std::collections::BTreeMap;
use std::process::Command;

/// A CI-sized slice of the Table I scenario: 30 vehicles instead of 100.
fn table1_small() -> Scenario {
    load("table1-sparse.toml")
        .with_overrides(&["arrivals.poisson.count=30".into()])
        .unwrap()
}

#[test]
fn same_seed_same_report_other_seed_other_report() {
    for (s, mode) in [
        (load("lab-5-robots.toml"), Mode::Event),
        (load("lab-5-robots.toml"), Mode::Time),
        (table1_small(), Mode::Event),
    ] {
        let a = bus::run(&s, &quick(mode)).report.deterministic_json();
        let b = bus::run(&s, &quick(mode)).report.deterministic_json();
        assert_eq!(a, b, "{} {mode:?}", s.name);
        let other = s.with_overrides(&["seed=12345".into()]).unwrap();
        let c = bus::run(&other, &quick(mode)).report.deterministic_json();
        assert_ne!(
            a, c,
            "{} {mode:?}: another seed must change the run",
            s.name
        );
    }
}

#[test]
fn table1_trends_hold_on_a_small_slice() {
    let s = table1_small();
    let e = bus::run(&s, &quick(Mode::Event)).report;
    let t = bus::run(&s, &quick(Mode::Time)).report;
    assert_eq!(e.completed, 30);
    assert_eq!(t.completed, 30);
    // Event-triggered solves at most half the QPs, and sends at most half the V2I messages.
    assert!(
        e.qp_solved * 2 <= t.qp_solved,
        "{} vs {}",
        e.qp_solved,
        t.qp_solved
    );
    assert!(e.messages.v2i_sent() * 2 <= t.messages.v2i_sent());
    // ... and keeps the true state safe.
    assert_eq!(e.safety.violations, 0, "{:?}", e.safety);
    assert!(e.safety.min_b_rear.unwrap() >= 0.0 && e.safety.min_b_merge.unwrap() >= 0.0);
    // The price is a little travel time (the paper reports about 0.5 s).
    let cost = e.travel_time_avg.unwrap() - t.travel_time_avg.unwrap();
    assert!((0.0..1.5).contains(&cost), "travel time cost {cost}");
}

#[test]
fn event_triggered_is_safe_over_several_seeds() {
    for name in [
        "lab-5-robots.toml",
        "lab-5-robots-order2.toml",
        "lab-2-robots.toml",
    ] {
        for seed in 1..=4u64 {
            let s = load(name)
                .with_overrides(&[format!("seed={seed}")])
                .unwrap();
            let r = bus::run(&s, &quick(Mode::Event)).report;
            assert_eq!(r.completed, r.vehicles, "{name} seed {seed}");
            assert_eq!(r.safety.violations, 0, "{name} seed {seed}: {:?}", r.safety);
        }
    }
    for seed in [3u64, 9] {
        let s = table1_small()
            .with_overrides(&[format!("seed={seed}")])
            .unwrap();
        let r = bus::run(&s, &quick(Mode::Event)).report;
        assert_eq!(r.safety.violations, 0, "table1 seed {seed}: {:?}", r.safety);
    }
}

/// Paper-like traffic (pure Poisson entries, some too tight to save): time-driven control is
/// infeasible on about 1% of its QPs, as in Table I. Event-triggered control breaks a constraint
/// it could have kept only where its QP had no admissible answer (the paper's guarantee holds
/// while the QP is feasible): seed 11 has one such episode, a vehicle entering 40 m behind a
/// merging neighbour that stands still, where the merge CBF lets it accelerate at first
/// (L_g b2 = -phi x / L is ~0 near the entry) and braking at u_min comes too late. Held-back
/// (`when-safe`) entries leave nothing unavoidable in either mode.
#[test]
fn paper_like_traffic_time_driven_is_infeasible_event_triggered_fails_only_when_infeasible() {
    for seed in [7u64, 11] {
        let s = load("table1-paper.toml")
            .with_overrides(&[format!("seed={seed}")])
            .unwrap();
        let e = bus::run(&s, &quick(Mode::Event)).report;
        let t = bus::run(&s, &quick(Mode::Time)).report;
        let share = t.qp_infeasible as f64 / t.qp_solved as f64;
        assert!(
            share >= 0.005,
            "seed {seed}: time-driven infeasible {share}"
        );
        assert!(e.qp_solved * 2 <= t.qp_solved, "seed {seed}");
        assert!(
            e.safety.violations_controller * 10 <= t.safety.violations_controller,
            "seed {seed}: {} against {}",
            e.safety.violations_controller,
            t.safety.violations_controller
        );
        for v in e
            .safety
            .violating
            .iter()
            .filter(|v| v.class == ViolationClass::Controller)
        {
            let pv = e
                .per_vehicle
                .iter()
                .find(|p| p.vehicle == v.vehicle)
                .unwrap();
            assert!(pv.qp_infeasible > 0, "seed {seed}: {v:?} with feasible QPs");
        }
        if seed == 7 {
            assert_eq!(e.safety.violations_controller, 0, "{:?}", e.safety);
        }
    }
    let safe = load("table1-paper.toml")
        .with_overrides(&["arrivals.insertion=\"when-safe\"".into()])
        .unwrap();
    for mode in [Mode::Event, Mode::Time] {
        let r = bus::run(&safe, &quick(mode)).report;
        assert_eq!(r.completed, r.vehicles, "{mode:?}");
        assert!(r.insertion.delayed > 0, "{mode:?}: nothing was held back");
        assert_eq!(
            r.safety.violations_unavoidable, 0,
            "{mode:?}: {:?}",
            r.safety
        );
        if mode == Mode::Event {
            assert_eq!(r.safety.violations_controller, 0, "{:?}", r.safety);
        }
    }
}

#[test]
fn two_robot_merge_keeps_the_event_triggered_margin_non_negative() {
    let s = load("lab-2-robots.toml");
    let e = bus::run(&s, &quick(Mode::Event)).report;
    let t = bus::run(&s, &quick(Mode::Time)).report;
    // The merge is tight: both controllers bring the merging margin close to zero...
    assert!(t.safety.min_b_merge.unwrap() < 0.05, "{:?}", t.safety);
    // ... and the event-triggered one never lets it go below.
    assert!(e.safety.min_b_merge.unwrap() >= 0.0, "{:?}", e.safety);
    assert_eq!(e.safety.violations, 0);
}

#[test]
fn time_driven_reports_once_per_delta_and_events_far_less() {
    let s = load("lab-5-robots.toml");
    let data = bus::run(&s, &SimOptions::new(Mode::Time));
    let delta = s.control.delta_t;
    for v in &data.report.per_vehicle {
        let mut times: Vec<f64> = data
            .reports
            .iter()
            .filter(|(t, id)| *id == v.vehicle && *t <= v.t_cross.unwrap())
            .map(|(t, _)| *t)
            .collect();
        times.sort_by(f64::total_cmp);
        // One report at entry, then exactly one per Delta instant.
        for w in times.windows(2) {
            let gap = w[1] - w[0];
            assert!(
                gap > 0.0 && gap <= delta + 1e-9,
                "vehicle {}: gap {gap}",
                v.vehicle
            );
        }
        let span = v.t_cross.unwrap() - v.t0;
        let expect = span / delta;
        assert!(
            (times.len() as f64 - expect).abs() <= 2.0,
            "vehicle {}: {} reports over {span:.2} s",
            v.vehicle,
            times.len()
        );
        // One QP per report while in the zone.
        assert!(v.qp_solved as usize >= times.len() - 1);
    }
    // Every state report is one message in and one out, and nothing is rejected on the bus.
    let m = &data.report.messages;
    assert_eq!(m.state.sent, m.state.received);
    assert_eq!(m.command.sent, data.report.qp_solved);
    for c in [
        &m.measurement,
        &m.command,
        &m.state,
        &m.neighbour,
        &m.index,
        &m.sync,
    ] {
        assert_eq!(c.rejected, 0);
    }
}

#[test]
fn splitting_the_plant_changes_nothing() {
    let s = load("lab-5-robots-order2.toml");
    for mode in [Mode::Event, Mode::Time] {
        let one = bus::run(&s, &quick(mode)).report.deterministic_json();
        let mut o = quick(mode);
        o.plants = 2;
        let mut two = bus::run(&s, &o).report.deterministic_json();
        // Sync traffic depends on the number of plants; everything else must not.
        let strip = |v: &mut serde_json::Value| {
            v["messages"].as_object_mut().unwrap().remove("sync");
        };
        let mut one = one;
        strip(&mut one);
        strip(&mut two);
        assert_eq!(one, two, "{mode:?}");
    }
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(12))]
    /// The bus's central claim: the lockstep protocol makes every decision independent of the
    /// order in which messages from different senders arrive. Scramble that order (per-sender
    /// order kept, as on a Zenoh link) and the report must not change by a bit.
    #[test]
    fn delivery_order_between_senders_never_changes_the_report(
        seed in proptest::prelude::any::<u64>(),
        time_driven in proptest::prelude::any::<bool>(),
        two_plants in proptest::prelude::any::<bool>(),
    ) {
        let s = load("lab-5-robots-order2.toml");
        let mut o = quick(if time_driven { Mode::Time } else { Mode::Event });
        o.plants = if two_plants { 2 } else { 1 };
        let fifo = bus::run(&s, &o).report.deterministic_json();
        o.shuffle = Some(seed);
        let shuffled = bus::run(&s, &o).report.deterministic_json();
        proptest::prop_assert_eq!(fifo, shuffled);
    }
}

#[test]
fn bad_scenario_files_are_refused_naming_the_field() {
    let dir = temp_dir("bad-scenario");
    let good = std::fs::read_to_string(scenario_path("lab-5-robots.toml")).unwrap();
    let cases = [
        ("u_min = -2.0", "u_min = 1.0", "limits.u_min"),
        ("v_max = 1.0", "v_max = 0.0", "limits.v_max"),
        ("alpha = 0.05", "alpha = 1.5", "control.alpha"),
        (
            "s = { x = 0.10, v = 0.03 }",
            "s = { x = 0.001, v = 0.03 }",
            "event.s.x",
        ),
        ("phi = 0.18", "phi = 0.18\nphy = 2", "safety.phy"),
    ];
    for (from, to, field) in cases {
        // An unknown key is no scenario at all; a value out of range, an invalid one.
        let code = if field == "safety.phy" {
            "scenario-unreadable"
        } else {
            "scenario-invalid"
        };
        assert!(
            good.contains(from),
            "lab-5-robots.toml no longer has `{from}`"
        );
        let path = dir.join("bad.toml");
        std::fs::write(&path, good.replace(from, to)).unwrap();
        let out = Command::new(mergebed_bin())
            .args(["sim", path.to_str().unwrap(), "--out"])
            .arg(dir.join("out"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{to}: {err}");
        assert_eq!(error_code(&err).as_deref(), Some(code), "{to}: {err}");
        // The field, as the scenario names it.
        assert!(
            err.contains(&format!("field `{field}`")),
            "{to}: stderr does not name {field}: {err}"
        );
        assert!(
            !dir.join("out").exists(),
            "nothing may start for a bad scenario"
        );
    }
    // A wrong override is refused the same way: a value out of range, and (lab-5 has fixed
    // arrivals) half a table of Poisson arrivals, which is no scenario.
    for (set, code) in [
        ("control.alpha=1.5", "scenario-invalid"),
        ("arrivals.poisson.rate_main=-1", "scenario-unreadable"),
    ] {
        let out = Command::new(mergebed_bin())
            .args(["sim", scenario_path("lab-5-robots.toml").to_str().unwrap()])
            .args(["--set", set])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{set}: {err}");
        assert_eq!(error_code(&err).as_deref(), Some(code), "{set}: {err}");
    }
    let out = Command::new(mergebed_bin())
        .args(["sim", "/nonexistent/scenario.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/scenario.toml"));
}

/// The rows of the first Markdown table in `table`, keyed by their first cell, each a map
/// header -> cell.
fn table_rows(table: &str) -> BTreeMap<String, BTreeMap<String, String>> {
    let cells = |line: &str| -> Vec<String> {
        line.trim()
            .trim_matches('|')
            .split('|')
            .map(|c| c.trim().to_string())
            .collect()
    };
    let mut lines = table
        .lines()
        .skip_while(|l| !l.trim_start().starts_with('|'))
        .take_while(|l| l.trim_start().starts_with('|'));
    let header = cells(lines.next().expect("a table header"));
    lines
        .skip(1) // the |---| line
        .map(|l| {
            let row: BTreeMap<String, String> = header.iter().cloned().zip(cells(l)).collect();
            (row[&header[0]].clone(), row)
        })
        .collect()
}

/// `mergebed compare` of lab-5 with `args`, into `dir`, which must succeed; its table (summary.md)
/// and the table's rows by their first cell.
fn compare_lab5(
    args: &[&str],
    dir: &std::path::Path,
) -> (String, BTreeMap<String, BTreeMap<String, String>>) {
    let out = Command::new(mergebed_bin())
        .args([
            "compare",
            scenario_path("lab-5-robots.toml").to_str().unwrap(),
        ])
        .args(args)
        .arg("--out")
        .arg(dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let table = std::fs::read_to_string(dir.join("summary.md")).unwrap();
    let rows = table_rows(&table);
    (table, rows)
}

#[test]
fn compare_writes_the_table_and_every_run_folder() {
    let dir = temp_dir("compare");
    let (table, rows) = compare_lab5(&["--alpha", "0.05,0.1", "--trace"], &dir);
    assert_eq!(rows.len(), 2, "{table}");
    for alpha in ["0.05", "0.1"] {
        for mode in ["event", "time"] {
            let run = dir.join(format!("alpha-{alpha}")).join(mode);
            let report: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(run.join("report.json")).unwrap())
                    .unwrap();
            assert_eq!(report["mode"], mode);
            assert_eq!(
                report["params"]["control"]["alpha"]
                    .as_f64()
                    .unwrap()
                    .to_string(),
                alpha
            );
            // The table's QP counts come from these reports: "ET (pct) / TD" in its column.
            let row = &rows[alpha];
            let qps = &row["QPs solved"];
            let (et, td) = qps.split_once(" / ").unwrap();
            let cell = if mode == "event" {
                et.split_whitespace().next().unwrap()
            } else {
                td
            };
            assert_eq!(cell, report["qp_solved"].to_string(), "{row:?}");
            // So do its V2I counts: report.json's `v2i_sent`, the four channels the controllers
            // cause (the plant's measurements and the barrier's sync are not V2I).
            let sent = |c: &str| report["messages"][c]["sent"].as_u64().unwrap();
            let v2i = report["v2i_sent"].as_u64().unwrap();
            assert_eq!(
                v2i,
                sent("command") + sent("state") + sent("neighbour") + sent("index")
            );
            assert!(v2i > 0 && sent("sync") > 0);
            let v2i_cells = &row["V2I messages sent"];
            let (et, td) = v2i_cells.split_once(" / ").unwrap();
            let cell = if mode == "event" {
                et.split_whitespace().next().unwrap()
            } else {
                td
            };
            assert_eq!(cell, v2i.to_string(), "{row:?}");
            for f in [
                "summary.md",
                "vehicles.csv",
                "samples.csv",
                "events.csv",
                "qp_trace.jsonl",
            ] {
                assert!(run.join(f).exists(), "{f}");
            }
            for p in [
                "b_rear.svg",
                "b_merge.svg",
                "position.svg",
                "speed_control.svg",
                "events.svg",
            ] {
                let svg = std::fs::read_to_string(run.join("plots").join(p)).unwrap();
                assert!(svg.starts_with("<svg") && !svg.contains("NaN"), "{p}");
            }
            let first = std::fs::read_to_string(run.join("qp_trace.jsonl")).unwrap();
            let line: serde_json::Value =
                serde_json::from_str(first.lines().next().unwrap()).unwrap();
            for key in ["t", "vehicle", "mode", "qp", "status", "u", "solve_us"] {
                assert!(line.get(key).is_some(), "qp trace line lacks {key}");
            }
        }
    }
    assert!(dir.join("ratios.json").exists());
}

/// Without `--trace` a sweep keeps each run's report and tables only, and its figures are the
/// traced run's. Swept here: the braking-aware rows, which need no sign QP and are never
/// infeasible on a state inside their safe set.
#[test]
fn compare_without_trace_keeps_the_reports_and_sweeps_the_rows() {
    let dir = temp_dir("compare-rows");
    let traced = temp_dir("compare-rows-traced");
    for (out_dir, trace) in [(&dir, false), (&traced, true)] {
        let mut cmd = Command::new(mergebed_bin());
        cmd.args([
            "compare",
            scenario_path("lab-5-robots.toml").to_str().unwrap(),
            "--sweep",
            "control.rows=paper,braking-aware",
        ]);
        if trace {
            cmd.arg("--trace");
        }
        let out = cmd.arg("--out").arg(out_dir).output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let report = |base: &std::path::Path, rows: &str, mode: &str| -> serde_json::Value {
        let path = base
            .join(format!("rows-{rows}"))
            .join(mode)
            .join("report.json");
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
    };
    for rows in ["paper", "braking-aware"] {
        for mode in ["event", "time"] {
            let run = dir.join(format!("rows-{rows}")).join(mode);
            for f in ["report.json", "summary.md", "vehicles.csv", "events.csv"] {
                assert!(run.join(f).exists(), "{f}");
            }
            for f in ["samples.csv", "qp_trace.jsonl", "plots"] {
                assert!(!run.join(f).exists(), "{f} written without --trace");
            }
            let (brief, full) = (report(&dir, rows, mode), report(&traced, rows, mode));
            assert_eq!(brief["params"]["control"]["rows"], rows);
            for key in [
                "qp_solved",
                "qp_infeasible",
                "messages",
                "safety",
                "per_vehicle",
            ] {
                assert_eq!(brief[key], full[key], "{rows} {mode}: {key}");
            }
            if rows == "braking-aware" {
                assert_eq!(brief["qp_infeasible_in_safe_set"], 0, "{mode}");
                if mode == "event" {
                    assert_eq!(brief["qp_aux"], 0, "no sign QPs");
                }
            }
        }
    }
    assert!(report(&dir, "paper", "event")["qp_aux"].as_u64().unwrap() > 0);
}

/// Samples where two vehicles truly collide: the true gap to the leader (b1 + phi v + delta) or
/// to the merge neighbour (b2 + phi v x / L + delta) below zero, outside every unavoidable
/// episode (an entry closer than any control could keep apart, the same for every controller).
fn collisions(data: &mergebed_run::output::RunData, s: &Scenario) -> Vec<String> {
    use mergebed_common::safety::Constraint;
    let (phi, delta, length) = (s.safety.phi, s.safety.delta, s.road.length);
    let unavoidable = |vehicle, constraint, t: f64| {
        data.report.safety.violating.iter().any(|e| {
            e.vehicle == vehicle
                && e.constraint == constraint
                && e.class == ViolationClass::Unavoidable
                && (e.t_start - 1e-9..=e.t_end + 1e-9).contains(&t)
        })
    };
    let mut out = Vec::new();
    for r in &data.samples {
        let gaps = [
            (Constraint::Rear, r.b_rear.map(|b| b + phi * r.v + delta)),
            (
                Constraint::Merge,
                r.b_merge.map(|b| b + phi * r.v * r.x / length + delta),
            ),
        ];
        for (constraint, gap) in gaps {
            if let Some(g) = gap.filter(|g| *g < 0.0) {
                if !unavoidable(r.vehicle, constraint, r.t) {
                    out.push(format!(
                        "vehicle {} {constraint:?} gap {g:.3} m at t = {:.2}",
                        r.vehicle, r.t
                    ));
                }
            }
        }
    }
    out
}

/// The shield (`control.shield`) wraps a deliberately unsafe controller, always full throttle.
/// Alone, on paper-like traffic, it drives vehicles into each other; shielded, none collide, and
/// its controller violations (sampled-data ones, between two decisions) are no more than
/// time-driven OCBF's on the same traffic. On the lab's 5 robots full throttle alone collides
/// with nothing: at v_max = 1 m/s the schedule keeps them apart (a result, not a tuning).
#[test]
fn the_shield_keeps_a_full_throttle_controller_from_colliding() {
    for (name, collides_alone) in [("table1-paper.toml", true), ("lab-5-robots.toml", false)] {
        let s = load(name);
        let with = |sets: &[&str]| {
            let sets: Vec<String> = sets.iter().map(|x| x.to_string()).collect();
            bus::run(
                &s.with_overrides(&sets).unwrap(),
                &SimOptions::new(Mode::Time),
            )
        };
        let alone = with(&["control.kind=full-throttle"]);
        let shielded = with(&["control.kind=full-throttle", "control.shield=true"]);
        let ocbf = with(&[]);
        let crashes = collisions(&alone, &s);
        assert_eq!(!crashes.is_empty(), collides_alone, "{name}: {crashes:?}");
        assert!(alone.report.shield.is_none());
        let crashes = collisions(&shielded, &s);
        assert!(crashes.is_empty(), "{name}, shielded: {crashes:?}");
        let shield = shielded
            .report
            .shield
            .expect("a shielded run reports its shield");
        assert!(shield.commands > 0 && shield.change_max <= s.limits.u_max - s.limits.u_min);
        if collides_alone {
            assert!(shield.changed > 0, "{name}: the shield never acted");
        }
        let (sv, ov) = (
            shielded.report.safety.violations_controller,
            ocbf.report.safety.violations_controller,
        );
        assert!(
            sv <= ov,
            "{name}: shielded full throttle {sv} controller violations, OCBF {ov}"
        );
        assert_eq!(
            shielded.report.completed, shielded.report.vehicles,
            "{name}"
        );
    }
}

/// `compare --controllers`: a row per controller on the same traffic, each from its own run
/// folder's report; a name that is no controller is refused naming the choices.
#[test]
fn compare_puts_controllers_side_by_side() {
    let dir = temp_dir("compare-controllers");
    let (table, rows) = compare_lab5(
        &["--controllers", "ocbf-event,ocbf-time,full-throttle+shield"],
        &dir,
    );
    assert_eq!(rows.len(), 3, "{table}");
    let report = |folder: &str| -> serde_json::Value {
        let text = std::fs::read_to_string(dir.join(folder).join("report.json")).unwrap();
        serde_json::from_str(&text).unwrap()
    };
    for (name, folder, mode) in [
        ("ocbf-event", "ocbf-event", "event"),
        ("ocbf-time", "ocbf-time", "time"),
        ("full-throttle+shield", "full-throttle-shield", "time"),
    ] {
        let r = report(folder);
        assert_eq!(r["mode"], mode, "{name}");
        let row = &rows[name];
        let v2i = r["messages"]["command"]["sent"].as_u64().unwrap()
            + r["messages"]["state"]["sent"].as_u64().unwrap()
            + r["messages"]["neighbour"]["sent"].as_u64().unwrap()
            + r["messages"]["index"]["sent"].as_u64().unwrap();
        let cell = &row["V2I messages sent"];
        assert!(
            cell.starts_with(&format!("{v2i} (")),
            "{name}: {cell} vs {v2i}"
        );
        assert_eq!(row["completed"], r["completed"].to_string(), "{name}");
    }
    let ft = report("full-throttle-shield");
    assert_eq!(ft["params"]["control"]["kind"], "full-throttle");
    assert_eq!(ft["qp_solved"], 0);
    assert_eq!(rows["full-throttle+shield"]["QPs solved"], "-");
    assert!(ft["shield"]["commands"].as_u64().unwrap() > 0);
    assert!(
        rows["full-throttle+shield"]["shield: changed / commands (max, mean change)"]
            .contains(&format!("/ {} (", ft["shield"]["commands"]))
    );
    // The paper's saving, read off the rows.
    let qps = |name: &str| rows[name]["QPs solved"].parse::<u64>().unwrap();
    assert!(qps("ocbf-event") < qps("ocbf-time"), "{table}");

    let bad = Command::new(mergebed_bin())
        .args([
            "compare",
            scenario_path("lab-5-robots.toml").to_str().unwrap(),
        ])
        .args(["--controllers", "ocbf-event,mpc"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("`mpc` is not a controller"), "{err}");
}

/// A controller with its own rule is given every instant its run stops at: in lockstep the
/// coordinator skips a vehicle's `Go` only by OCBF's rule, so for any other controller it sends
/// it every instant. Full throttle decides on the Delta grid, which only a time-driven run
/// stops at: it is refused with `--mode event`, naming the field and the fix.
#[test]
fn a_non_ocbf_controller_decides_by_its_own_rule_and_needs_its_grid() {
    let s = load("lab-5-robots.toml")
        .with_overrides(&["control.kind=full-throttle".into()])
        .unwrap();
    let e = s.check_mode(Mode::Event).unwrap_err();
    assert_eq!(
        (e.code(), e.field.as_str()),
        ("scenario-unsupported", "control.kind")
    );
    assert!(e.message.contains("--mode time"), "{e}");
    let out = Command::new(mergebed_bin())
        .args(["sim", scenario_path("lab-5-robots.toml").to_str().unwrap()])
        .args([
            "--controller",
            "full-throttle",
            "--mode",
            "both",
            "--no-record",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert_eq!(
        error_code(&String::from_utf8_lossy(&out.stderr)).as_deref(),
        Some("scenario-unsupported"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // On its grid: one command per Delta instant from entry to the merging point, per vehicle.
    let time = bus::run(&s, &quick(Mode::Time)).report;
    let delta = s.control.delta_t;
    let expected: f64 = time
        .per_vehicle
        .iter()
        .filter_map(|v| v.travel_time)
        .map(|t| (t / delta).floor())
        .sum();
    let sent = time.messages.command.sent as f64;
    assert!(
        (sent - expected).abs() <= 2.0 * time.vehicles as f64,
        "{sent} commands, {expected} Delta instants"
    );
}

/// The IDM baseline on table1-paper (time-driven grid, the vehicle's own sensor, no V2I): every
/// vehicle crosses, none by the controller's fault, and it is refused with the shield, which
/// needs V2I reports it never sends.
#[test]
fn the_idm_baseline_drives_on_its_sensor_alone() {
    let s = load("table1-paper.toml")
        .with_overrides(&["control.kind=\"idm\"".to_string()])
        .unwrap();
    let r = serde_json::to_value(bus::run(&s, &quick(Mode::Time)).report).unwrap();
    assert_eq!(r["completed"], r["vehicles"]);
    assert_eq!(r["safety"]["violations_controller"], 0, "{}", r["safety"]);
    assert_eq!(r["messages"]["state"]["sent"], 0);
    assert_eq!(r["messages"]["neighbour"]["sent"], 0);
    assert!(r["messages"]["sensor"]["sent"].as_u64().unwrap() > 0);
    assert_eq!(r["qp_solved"], 0);
    let e = load("table1-paper.toml")
        .with_overrides(&[
            "control.kind=\"idm\"".to_string(),
            "control.shield=true".to_string(),
        ])
        .unwrap_err();
    assert_eq!(
        (e.code(), e.field.as_str()),
        ("scenario-invalid", "control.shield")
    );
    let e = s.check_mode(Mode::Event).unwrap_err();
    assert_eq!(
        (e.code(), e.field.as_str()),
        ("scenario-unsupported", "control.kind")
    );
    let e = s.check_plants(2).unwrap_err();
    assert_eq!(
        (e.code(), e.field.as_str()),
        ("scenario-unsupported", "control.kind")
    );
}
