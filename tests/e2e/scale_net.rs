//! Many vehicle roles in one process (`mergebed vehicles`, `mergebed run --per-process N`): the
//! same decisions as one process per vehicle, each vehicle still its own identity, and a killed
//! multi-vehicle process loses exactly its vehicles.

use crate::support::{
    comparable, endpoint, error_code, free_port, leftovers, mergebed_bin, report, scenario_path,
    start_run, temp_dir, test_router, wait,
};
use mergebed_common::scenario::Scenario;
use mergebed_protocol::Mode;
use mergebed_sim::bus::{self, SimOptions};
use serde_json::Value;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[test]
fn vehicles_hosted_three_per_process_decide_as_one_per_process() {
    let lab = scenario_path("lab-5-robots.toml");
    let one = temp_dir("per-process-1");
    let three = temp_dir("per-process-3");
    for (dir, per) in [(&one, "1"), (&three, "3")] {
        let port = endpoint(free_port());
        let child = start_run(
            &lab,
            dir,
            &["--mode", "both", "--per-process", per, "--listen", &port],
        );
        assert!(
            wait(child, Duration::from_secs(120)).success(),
            "--per-process {per}"
        );
    }
    for mode in ["event", "time"] {
        let a = report(&one.join(mode));
        let b = report(&three.join(mode));
        assert_eq!(b["completed"], 5, "{mode}");
        assert!(b["lost_vehicles"].as_array().unwrap().is_empty(), "{mode}");
        assert_eq!(comparable(a), comparable(b), "{mode}");
        // One figures file per vehicle, as with one process each (what assemble reads).
        for v in 1..=5 {
            assert!(three
                .join(mode)
                .join(format!("figures/vehicle-{v}.json"))
                .exists());
        }
    }
    // And both equal the in-process simulator.
    let s = Scenario::from_toml(&std::fs::read_to_string(&lab).unwrap()).unwrap();
    let mut o = SimOptions::new(Mode::Event);
    o.keep_traces = false;
    let sim = serde_json::to_value(bus::run(&s, &o).report).unwrap();
    assert_eq!(comparable(sim), comparable(report(&three.join("event"))));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_multi_vehicle_process_loses_all_its_vehicles() {
    use mergebed_protocol::wire::Message;
    let (session, port) = test_router().await;
    // Two vehicles per process: {1, 2}, {3, 4}, {5}. Vehicles 3 (entered at 3 s) and 4 (at
    // 4.6 s) are both in the zone at t = 5 s: kill their process then.
    let seen: Arc<Mutex<bool>> = Arc::default();
    let sink = seen.clone();
    let _sub = session
        .declare_subscriber("mergebed/*/measurement/3")
        .callback(move |sample| {
            if let Ok(Message::Measurement(m)) =
                mergebed_protocol::wire::decode(&sample.payload().to_bytes())
            {
                if m.t >= 5.0 {
                    *sink.lock().unwrap() = true;
                }
            }
        })
        .await
        .unwrap();
    let dir = temp_dir("kill-many");
    let needle = dir.display().to_string();
    let child = start_run(
        &scenario_path("lab-5-robots.toml"),
        &dir,
        &[
            "--clock",
            "realtime",
            "--speed",
            "2",
            "--per-process",
            "2",
            "--connect",
            &endpoint(port),
        ],
    );
    let t0 = Instant::now();
    while !*seen.lock().unwrap() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "vehicle 3 at t = 5 s"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let hosts: Vec<String> = leftovers(&needle)
        .into_iter()
        .filter(|l| l.contains(" vehicles ") && l.contains("--ids 3-4"))
        .collect();
    assert_eq!(hosts.len(), 1, "the process of vehicles 3 and 4: {hosts:?}");
    let pid = hosts[0].split_whitespace().next().unwrap().to_string();
    assert!(Command::new("kill")
        .args(["-9", &pid])
        .status()
        .unwrap()
        .success());
    let status = tokio::task::spawn_blocking(move || wait(child, Duration::from_secs(120)))
        .await
        .unwrap();
    assert!(status.success());
    let r = report(&dir);
    assert_eq!(r["lost_vehicles"], serde_json::json!([3, 4]));
    assert_eq!(r["vehicles"], 5);
    assert!(r["completed"].as_u64().unwrap() >= 3, "{}", r["completed"]);
    assert!(std::fs::read_to_string(dir.join("summary.md"))
        .unwrap()
        .contains("Lost vehicle processes: [3, 4]"));
    let left = leftovers(&needle);
    assert!(left.is_empty(), "left behind: {left:?}");
    session.close().await.unwrap();
}

#[test]
fn each_hosted_vehicle_of_a_secure_run_uses_its_own_certificate() {
    let dir = temp_dir("secure-many");
    let set = dir.join("certs");
    let made = Command::new(mergebed_bin())
        .args(["certs", "--run-id", "many", "--vehicles", "2", "--out"])
        .arg(&set)
        .output()
        .unwrap();
    assert!(made.status.success(), "{made:?}");
    // A secure run with two vehicles per process completes, every link mutual TLS.
    let run = dir.join("run");
    let child = start_run(
        &scenario_path("lab-2-robots.toml"),
        &run,
        &[
            "--per-process",
            "2",
            &format!("--secure={}", set.display()),
            "--listen",
            &format!("tls/127.0.0.1:{}", free_port()),
        ],
    );
    assert!(wait(child, Duration::from_secs(120)).success());
    let r = report(&run);
    assert_eq!(r["completed"], 2);
    assert!(r["lost_vehicles"].as_array().unwrap().is_empty());
    // Without vehicle 2's key the process refuses to start, naming that vehicle's identity:
    // it never borrows vehicle 1's.
    std::fs::remove_file(set.join("vehicle-2.key")).unwrap();
    let out = Command::new(mergebed_bin())
        .args(["vehicles", "--ids", "1-2", "--run-id", "many", "--scenario"])
        .arg(scenario_path("lab-2-robots.toml"))
        .arg(format!("--secure={}", set.display()))
        .args(["--connect", &format!("tls/127.0.0.1:{}", free_port())])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        error_code(&err).as_deref(),
        Some("secure-missing-identity"),
        "{err}"
    );
    assert!(err.contains("vehicle-2.key"), "{err}");
}

#[test]
fn a_multi_vehicle_process_refuses_bad_ids_and_a_shared_recording() {
    let lab = scenario_path("lab-5-robots.toml");
    let common = |ids: &str, extra: &[&str]| {
        let out = Command::new(mergebed_bin())
            .args(["vehicles", "--ids", ids, "--run-id", "x", "--scenario"])
            .arg(&lab)
            .args(["--connect", &endpoint(free_port())])
            .args(extra)
            .stdin(Stdio::null())
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    let (code, err) = common("1-9", &[]);
    assert_eq!(code, Some(2), "{err}");
    assert_eq!(error_code(&err).as_deref(), Some("not-a-member"), "{err}");
    assert!(err.contains("--id 6"), "{err}");
    let (code, err) = common("3-1", &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("low to high"), "{err}");
    let (code, err) = common("1-2", &["--record", "/tmp/one.mcap"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("{id}"), "{err}");
}

/// Runs `mergebed bench ARGS --out DIR`, which must succeed: what it printed and its bench.json.
fn bench(args: &[&str], dir: &std::path::Path) -> (String, Value) {
    let stdout = bench_ok(args, dir);
    let json = std::fs::read_to_string(dir.join("bench.json")).unwrap();
    (stdout, serde_json::from_str(&json).unwrap())
}

/// Runs `mergebed bench ARGS --out DIR`, which must succeed: what it printed.
fn bench_ok(args: &[&str], dir: &std::path::Path) -> String {
    let out = Command::new(mergebed_bin())
        .arg("bench")
        .args(args)
        .arg("--out")
        .arg(dir)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// `mergebed bench` is a measuring tool: here only that it runs on a tiny setting and says what
/// it measured.
#[test]
fn the_bench_runs_on_a_tiny_setting_and_prints_its_figures() {
    let dir = temp_dir("bench");
    let (stdout, v) = bench(
        &["--only", "lockstep", "--quick", "--per-process", "2"],
        &dir,
    );
    assert!(
        stdout.contains("lockstep lab-5: simulated s per wall s"),
        "{stdout}"
    );
    assert!(
        stdout.contains("lockstep table1-sparse (6 vehicles)"),
        "{stdout}"
    );
    assert_eq!(v["per_process"], 2);
    for case in ["lab5", "table1"] {
        let x = &v["lockstep"][case];
        let (sim, wall) = (x["sim_s"].as_f64().unwrap(), x["wall_s"].as_f64().unwrap());
        assert!(sim > 1.0 && wall > 0.0, "{case}: {x}");
        assert!((x["sim_per_wall"].as_f64().unwrap() - sim / wall).abs() < 1e-9);
        assert!(x["cpu_total_s"].as_f64().unwrap() > 0.0, "{case}: {x}");
    }
    // Parts not asked for are not run.
    assert!(v.get("realtime").is_none() && v.get("dense").is_none());
    let bad = Command::new(mergebed_bin())
        .args(["bench", "--only", "fast"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr)
        .contains("lockstep, realtime, dense, sweep or external"));
}

/// `bench --repeat N` runs every part N times and gives each figure's median and spread.
#[test]
fn the_bench_repeats_and_gives_each_figures_median_and_spread() {
    let dir = temp_dir("bench-repeat");
    let out = Command::new(mergebed_bin())
        .args([
            "bench", "--only", "lockstep", "--quick", "--repeat", "2", "--out",
        ])
        .arg(&*dir)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{stdout}");
    let v: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("repeated.json")).unwrap()).unwrap();
    assert!(
        stdout.contains("| figure (2 runs) | median | min | max |"),
        "{stdout}"
    );
    let f = &v["lockstep.lab5.sim_per_wall"];
    let values: Vec<f64> = f["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(values.len(), 2, "{f}");
    let (min, max, median) = (
        f["min"].as_f64().unwrap(),
        f["max"].as_f64().unwrap(),
        f["median"].as_f64().unwrap(),
    );
    assert!(min <= median && median <= max, "{f}");
    assert!(values.iter().all(|x| (min..=max).contains(x)), "{f}");
    for i in [1, 2] {
        assert!(dir.join(format!("run-{i}/bench.json")).exists());
    }
    assert!(dir.join("repeated.md").exists());
}

/// `bench --baseline BIN` runs every part with BIN too, in turns, and gives each figure with the
/// baseline's median and the ratio of the two. The baseline here is a script that notes each
/// call and hands it to mergebed: its runs must be the baseline's, and only those.
#[test]
fn the_bench_runs_a_baseline_binary_in_turns_and_gives_each_figures_ratio() {
    use std::os::unix::fs::PermissionsExt;
    let dir = temp_dir("bench-baseline");
    let calls = dir.join("baseline-calls.txt");
    let script = dir.join("baseline-mergebed");
    std::fs::write(
        &script,
        format!(
            "#!/bin/sh\necho \"$1\" >> '{}'\nexec '{}' \"$@\"\n",
            calls.display(),
            mergebed_bin().display()
        ),
    )
    .unwrap();
    std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).unwrap();
    let script_arg = script.display().to_string();
    let stdout = bench_ok(
        &[
            "--only",
            "lockstep",
            "--quick",
            "--repeat",
            "2",
            "--baseline",
            &script_arg,
        ],
        &dir.join("out"),
    );
    assert!(
        stdout.contains("| baseline median | this / baseline |"),
        "{stdout}"
    );
    // Two rounds of the lockstep part (lab-5 and table1-sparse) with the baseline: 4 runs.
    let called = std::fs::read_to_string(&calls).unwrap();
    assert_eq!(
        called.lines().collect::<Vec<_>>(),
        vec!["run"; 4],
        "{called}"
    );
    let v: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("out/repeated.json")).unwrap())
            .unwrap();
    let f = &v["lockstep.lab5.sim_per_wall"];
    let (this, base) = (
        f["median"].as_f64().unwrap(),
        f["baseline"]["median"].as_f64().unwrap(),
    );
    assert_eq!(f["values"].as_array().unwrap().len(), 2, "{f}");
    assert_eq!(f["baseline"]["values"].as_array().unwrap().len(), 2, "{f}");
    assert!(
        (f["ratio"].as_f64().unwrap() - this / base).abs() < 1e-12,
        "{f}"
    );
    for folder in ["run-1", "run-2", "baseline-1", "baseline-2"] {
        assert!(
            dir.join("out")
                .join(folder)
                .join("lockstep/bench.json")
                .exists(),
            "{folder}"
        );
    }
    // A baseline that is not there is refused before anything runs.
    let bad = Command::new(mergebed_bin())
        .args(["bench", "--only", "lockstep", "--quick", "--baseline"])
        .arg(dir.join("no-such-mergebed"))
        .arg("--out")
        .arg(dir.join("bad"))
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("no-such-mergebed: no such file"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
}

/// The bench's sweep part times `mergebed compare` over 4 and 20 points as a user runs it, and
/// counts what it wrote (reports, not traces).
#[test]
fn the_bench_times_compare_sweeps_and_counts_their_bytes() {
    let dir = temp_dir("bench-sweep");
    let (stdout, v) = bench(&["--only", "sweep", "--quick"], &dir);
    for (case, points) in [("compare-4", 4), ("compare-20", 20)] {
        let x = &v["sweep"][case];
        assert_eq!(x["points"], points, "{x}");
        assert!(x["wall_s"].as_f64().unwrap() > 0.0, "{x}");
        assert!(x["bytes"].as_u64().unwrap() > 0, "{x}");
        assert!(x["qp_us_p50"].as_f64().is_some(), "{x}");
        let run = dir.join(case).join("out").join("alpha-0.1").join("event");
        if points == 4 {
            assert!(run.join("report.json").exists());
            assert!(
                !run.join("qp_trace.jsonl").exists(),
                "a sweep writes no traces"
            );
        }
    }
    assert!(
        stdout.contains("compare table1-paper, 20 alphas"),
        "{stdout}"
    );
    assert!(v.get("lockstep").is_none());
}

/// The bench's realtime part measures the crowd in both deployments: one process per vehicle,
/// and hosted (`--crowd-hosted`), each a run of its own with that many vehicle processes.
#[test]
fn the_bench_measures_the_realtime_crowd_per_process_and_hosted() {
    let dir = temp_dir("bench-realtime");
    let (stdout, v) = bench(
        &["--only", "realtime", "--quick", "--crowd-hosted", "4"],
        &dir,
    );
    for label in ["one process per vehicle", "4 vehicles per process"] {
        assert!(
            stdout.contains(&format!("realtime crowd ({label}): latency")),
            "{stdout}"
        );
    }
    for (case, per_process, processes) in [("realtime", 1, 8), ("realtime_hosted", 4, 2)] {
        let x = &v[case];
        assert_eq!(x["per_process"], per_process, "{case}: {x}");
        assert_eq!(x["vehicle_processes"], processes, "{case}: {x}");
        assert_eq!(x["completed"], 8, "{case}: {x}");
        // Every member is legitimate: nothing of theirs may be refused.
        assert_eq!(x["refused"], serde_json::json!({}), "{case}: {x}");
        assert!(x["latency_ms_p99"].as_f64().unwrap() > 0.0, "{case}: {x}");
    }
}
