//! External controllers over real Zenoh: the Python package in `python/` (its runner, the
//! paper's time-driven OCBF written with cvxopt, and a controller that answers badly on
//! purpose) against `mergebed run`. The Python environment is made here, from PyPI, into the
//! target folder, keyed by python/requirements.txt and the interpreter's version: the README's
//! test command needs nothing installed before it but python3.

use crate::support::{endpoint, free_port, load, report, scenario_path, start_run, temp_dir, wait};
use mergebed_protocol::Mode;
use mergebed_sim::bus::{self, SimOptions};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The virtual environment with python/requirements.txt, made once (pip from PyPI) and reused.
fn venv_python() -> PathBuf {
    static MADE: Mutex<Option<PathBuf>> = Mutex::new(None);
    let mut made = MADE.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(p) = made.as_ref() {
        return p.clone();
    }
    let requirements = repo().join("python/requirements.txt");
    let version = Command::new("python3")
        .arg("-V")
        .output()
        .expect("python3 is needed for the external-controller tests");
    let key = {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        std::fs::read(&requirements).unwrap().hash(&mut h);
        version.stdout.hash(&mut h);
        format!("{:016x}", h.finish())
    };
    let dir = repo().join(format!("target/python-venv-{key}"));
    let python = dir.join("bin/python");
    if !dir.join(".complete").exists() {
        let _ = std::fs::remove_dir_all(&dir);
        let t0 = Instant::now();
        let ok = Command::new("python3")
            .args(["-m", "venv"])
            .arg(&dir)
            .status()
            .unwrap()
            .success();
        assert!(ok, "python3 -m venv {}", dir.display());
        let ok = Command::new(&python)
            .args([
                "-m",
                "pip",
                "install",
                "-q",
                "--disable-pip-version-check",
                "-r",
            ])
            .arg(&requirements)
            .status()
            .unwrap()
            .success();
        assert!(ok, "pip install -r {}", requirements.display());
        std::fs::write(dir.join(".complete"), "").unwrap();
        eprintln!(
            "python: made {} in {:.0} s",
            dir.display(),
            t0.elapsed().as_secs_f64()
        );
    }
    *made = Some(python.clone());
    python
}

/// `python -m mergebed_controller --connect ENDPOINT FILE` (its output to `log`).
fn start_controller(file: &Path, port: u16, log: &Path) -> Child {
    let out = std::fs::File::create(log).unwrap();
    Command::new(venv_python())
        .args(["-m", "mergebed_controller", "--connect", &endpoint(port)])
        .arg(file)
        .env("PYTHONPATH", repo().join("python"))
        .stdin(Stdio::null())
        .stdout(out.try_clone().unwrap())
        .stderr(out)
        .spawn()
        .expect("start the Python controller")
}

/// Stops the controller (SIGTERM: it prints what it served) and returns its output.
fn stop_controller(mut c: Child, log: &Path) -> String {
    let _ = Command::new("kill")
        .args(["-TERM", &c.id().to_string()])
        .status();
    let t0 = Instant::now();
    while c.try_wait().unwrap().is_none() {
        if t0.elapsed() > Duration::from_secs(10) {
            let _ = c.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    std::fs::read_to_string(log).unwrap_or_default()
}

/// `mergebed run` of lab-5, time-driven, in lockstep unless `extra` says otherwise, every vehicle
/// under the Python controller in `file` (relative to the repository); `extra`: more run flags.
/// Fails the test if the run fails; returns its folder and what the controller printed.
fn lab5_under(dir: &Path, file: &str, extra: &[&str]) -> (PathBuf, String) {
    let port = free_port();
    let listen = endpoint(port);
    let mut flags = vec![
        "--mode",
        "time",
        "--controller",
        "external",
        "--listen",
        &listen,
    ];
    flags.extend_from_slice(extra);
    let out = dir.join("run");
    let run = start_run(&scenario_path("lab-5-robots.toml"), &out, &flags);
    let log = dir.join("controller.log");
    let controller = start_controller(&repo().join(file), port, &log);
    let status = wait(run, Duration::from_secs(240));
    let served = stop_controller(controller, &log);
    assert!(status.success(), "{served}");
    (out, served)
}

/// samples.csv as (tick, vehicle) -> u.
fn controls(csv: &str) -> BTreeMap<(u64, u32), f64> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (tick, vehicle, u) = (col("tick"), col("vehicle"), col("u"));
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (
                (f[tick].parse().unwrap(), f[vehicle].parse().unwrap()),
                f[u].parse().unwrap(),
            )
        })
        .collect()
}

/// The paper's time-driven OCBF in Python (cvxopt), serving every vehicle of a lockstep lab-5
/// run over real Zenoh, decides as mergebed's own time-driven controller does: the same
/// completions, violations, QPs and reports, and the same control (within 1e-3) at 99% of the
/// samples or more. This checks docs/model.md (the Python is written from it) and the external
/// path at once.
#[test]
fn python_time_driven_ocbf_decides_as_mergebeds_own() {
    let dir = temp_dir("python-ocbf");
    let (out, served) = lab5_under(&dir, "python/examples/ocbf_time.py", &[]);
    assert!(served.contains("served"), "{served}");
    // The recording holds the replies: a replay gives each vehicle the same ones, and it
    // decides the same, with no controller running.
    let replay = Command::new(crate::support::mergebed_bin())
        .arg("replay")
        .arg(out.join("run.mcap"))
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&replay.stdout);
    assert!(replay.status.success(), "{said}");
    assert!(said.contains("no difference in 7 member(s)"), "{said}");

    let got = report(&out);
    let mut opts = SimOptions::new(Mode::Time);
    opts.keep_traces = true;
    let own = bus::run(&load("lab-5-robots.toml"), &opts);
    let want = serde_json::to_value(&own.report).unwrap();
    for key in ["vehicles", "completed", "qp_solved", "qp_infeasible"] {
        assert_eq!(got[key], want[key], "{key}");
    }
    for key in [
        "violations",
        "violations_controller",
        "violations_unavoidable",
    ] {
        assert_eq!(got["safety"][key], want["safety"][key], "safety.{key}");
    }
    assert_eq!(
        got["messages"]["state"]["sent"], want["messages"]["state"]["sent"],
        "reports (V2I up)"
    );
    let ext = &got["external"];
    assert!(ext["queries"].as_u64().unwrap() > 0, "{ext}");
    assert_eq!(ext["queries"], ext["replies"], "{ext}");
    assert_eq!(ext["unanswered"], 0, "{ext}");
    assert!(ext["refused"].as_object().unwrap().is_empty(), "{ext}");

    let schema = crate::record::schema("report.schema.json");
    let wrong = crate::record::violations(&schema, &got);
    assert!(wrong.is_empty(), "{wrong:?}");
    assert!(got["timing"]["control_rtt_ms_p50"].as_f64().unwrap() > 0.0);

    let python = controls(&std::fs::read_to_string(out.join("samples.csv")).unwrap());
    let mergebed: BTreeMap<(u64, u32), f64> = own
        .samples
        .iter()
        .map(|s| ((s.tick, s.vehicle), s.u))
        .collect();
    let (mut same, mut total, mut worst) = (0usize, 0usize, 0.0f64);
    for (k, u) in &mergebed {
        let Some(p) = python.get(k) else { continue };
        total += 1;
        let d = (u - p).abs();
        worst = worst.max(d);
        same += (d <= 1e-3) as usize;
    }
    assert!(
        total >= mergebed.len() * 9 / 10,
        "{total} of {}",
        mergebed.len()
    );
    let share = same as f64 / total as f64;
    eprintln!("python OCBF: {same}/{total} controls within 1e-3 (worst {worst:.2e})");
    assert!(share >= 0.99, "{same}/{total} within 1e-3, worst {worst}");
}

/// A controller that answers badly on purpose (NaN, out of bounds, another vehicle's, an old
/// decision, not JSON, an error) at most decisions: every bad reply is refused and counted by
/// its reason, no such value reaches a plant (every applied control is finite and within the
/// bounds), and the run still completes.
#[test]
fn bad_replies_are_refused_by_reason_and_never_reach_the_plant() {
    let dir = temp_dir("python-bad");
    let (out, _) = lab5_under(&dir, "python/tests/bad_replies.py", &["--no-record"]);
    let got = report(&out);
    assert_eq!(got["completed"], got["vehicles"]);
    let refused = got["external"]["refused"].as_object().unwrap();
    for reason in [
        "not_finite",
        "out_of_bounds",
        "not_mine",
        "old_decision",
        "malformed",
        "schema",
        "error",
    ] {
        assert!(
            refused.get(reason).and_then(|n| n.as_u64()).unwrap_or(0) > 0,
            "{reason} not counted: {refused:?}"
        );
    }
    let (u_min, u_max) = (-2.0, 2.0);
    let applied = controls(&std::fs::read_to_string(out.join("samples.csv")).unwrap());
    assert!(!applied.is_empty());
    for ((tick, v), u) in &applied {
        assert!(
            u.is_finite() && (u_min..=u_max).contains(u),
            "vehicle {v} at tick {tick} held u = {u}"
        );
    }
}

/// The controller goes away mid-run: each vehicle still deciding sees no controller, which is a
/// `controller_lost` fault in the report, and its body follows `plant.lost_fallback`.
#[test]
fn a_controller_that_goes_away_is_a_fault_and_the_fallback_takes_over() {
    let dir = temp_dir("python-gone");
    let port = free_port();
    let run = start_run(
        &scenario_path("lab-5-robots.toml"),
        &dir.join("run"),
        &[
            "--mode",
            "time",
            "--clock",
            "realtime",
            "--speed",
            "2",
            "--controller",
            "external",
            "--set",
            "plant.lost_fallback=\"hold-speed\"",
            "--no-record",
            "--listen",
            &endpoint(port),
        ],
    );
    let log = dir.join("controller.log");
    let controller = start_controller(&repo().join("python/examples/ocbf_time.py"), port, &log);
    // Lab-5 lasts about 9 s of simulated time: leave the controller 3 s of wall time (6 s
    // simulated, the run starts once every vehicle's controller answered).
    let t0 = Instant::now();
    while !std::fs::read_to_string(&log)
        .unwrap_or_default()
        .contains("serving")
    {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "controller never started"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_secs(3));
    let served = stop_controller(controller, &log);
    let status = wait(run, Duration::from_secs(240));
    assert!(status.success(), "{served}");
    let got = report(&dir.join("run"));
    let faults: Vec<&serde_json::Value> = got["faults"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f["kind"] == "controller_lost")
        .collect();
    assert!(!faults.is_empty(), "{}", got["faults"]);
    for f in &faults {
        assert_eq!(f["fallback"], "hold-speed", "{f}");
        assert!(f["back_t"].is_null(), "{f}");
    }
    assert!(got["external"]["unanswered"].as_u64().unwrap() > 0);
}

/// The minimal non-OCBF example (python/examples/hold_gap.py) runs through the shield: every
/// vehicle completes, and the report counts what the shield did to its commands.
#[test]
fn the_minimal_python_baseline_runs_shielded() {
    let dir = temp_dir("python-hold-gap");
    let (out, _) = lab5_under(
        &dir,
        "python/examples/hold_gap.py",
        &["--shield", "--no-record"],
    );
    let got = report(&out);
    assert_eq!(got["completed"], got["vehicles"]);
    assert!(
        got["shield"]["commands"].as_u64().unwrap() > 0,
        "{}",
        got["shield"]
    );
    assert_eq!(got["external"]["queries"], got["external"]["replies"]);
}

/// A query as a vehicle builds it follows docs/schemas/controller-query.schema.json, and a
/// reply the Python package writes follows controller-reply.schema.json.
#[test]
fn queries_and_replies_follow_their_json_schemas() {
    use mergebed_common::controller::Situation;
    use mergebed_common::dynamics::State;
    use mergebed_common::external::{ControllerModel, Entry, Query};
    use mergebed_common::model::Model;
    use mergebed_common::queue::Place;
    use mergebed_protocol::wire::Measurement;
    use mergebed_protocol::{Clock, Road};
    let m = Model::from_scenario(&load("lab-5-robots.toml"));
    let cm = ControllerModel::of(&m);
    let own = Measurement {
        vehicle: 4,
        road: Road::Merge,
        tick: 30,
        t: 0.5,
        x: 0.4,
        v: 0.6,
        departed: false,
        stamp_us: 0,
    };
    let full = Situation {
        tick: 30,
        own,
        place: Some(Place {
            index: 3,
            leader: Some(3),
            merge: Some(2),
        }),
        leader: Some((3, State::new(0.9, 0.5))),
        merge: Some((2, State::new(1.2, 0.7))),
        last_report: Some((28, State::new(0.39, 0.6))),
        departed: false,
        sensed: None,
    };
    let empty = Situation {
        place: None,
        leader: None,
        merge: None,
        last_report: None,
        ..full
    };
    let schema = crate::record::schema("controller-query.schema.json");
    for (s, entry) in [
        (
            full,
            Some(Entry {
                t: 0.2,
                x: 0.0,
                v: 0.6,
            }),
        ),
        (empty, None),
    ] {
        let q = Query::new(4, 9, Mode::Event, Clock::Realtime, &s, entry, -0.5, &cm).to_json();
        let v: serde_json::Value = serde_json::from_str(&q).unwrap();
        let wrong = crate::record::violations(&schema, &v);
        assert!(wrong.is_empty(), "{wrong:?}: {q}");
    }
    let reply = Command::new(venv_python())
        .args([
            "-c",
            "from mergebed_controller import *\n\
             q = parse_query(open(0, 'rb').read())\n\
             print(encode_reply(q, Reply(u=0.25, report=True, qp='solved')).decode())",
        ])
        .env("PYTHONPATH", repo().join("python"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .and_then(|mut c| {
            use std::io::Write;
            let q = Query::new(4, 9, Mode::Time, Clock::Lockstep, &full, None, 0.0, &cm);
            c.stdin.take().unwrap().write_all(q.to_json().as_bytes())?;
            c.wait_with_output()
        })
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&reply.stdout).unwrap();
    let wrong =
        crate::record::violations(&crate::record::schema("controller-reply.schema.json"), &v);
    assert!(wrong.is_empty(), "{wrong:?}: {v}");
    assert_eq!(
        (v["vehicle"].as_u64(), v["decision"].as_u64()),
        (Some(4), Some(9))
    );
}

/// A secure run (mutual TLS, the router's access rules) with the Python controller under its
/// own identity, `controller`, whose only rights are the vehicles' decision queries: the run
/// decides as the insecure one does, and the router refused nothing.
#[test]
fn a_secure_run_takes_the_python_controller_under_its_own_identity() {
    let dir = temp_dir("python-secure");
    let port = free_port();
    let out = dir.join("run");
    let run = start_run(
        &scenario_path("lab-5-robots.toml"),
        &out,
        &[
            "--mode",
            "time",
            "--controller",
            "external",
            "--no-record",
            "--secure",
            "--listen",
            &format!("tls/localhost:{port}"),
        ],
    );
    // `--secure` alone makes the set in the run folder before it starts anything.
    let manifest = out.join("certs/manifest.json");
    let t0 = Instant::now();
    while !manifest.exists() {
        assert!(t0.elapsed() < Duration::from_secs(60), "no certificate set");
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(200));
    let log = dir.join("controller.log");
    let file = std::fs::File::create(&log).unwrap();
    let controller = Command::new(venv_python())
        .args(["-m", "mergebed_controller", "--secure"])
        .arg(out.join("certs"))
        .args(["--connect", &format!("tls/localhost:{port}")])
        .arg(repo().join("python/examples/ocbf_time.py"))
        .env("PYTHONPATH", repo().join("python"))
        .stdin(Stdio::null())
        .stdout(file.try_clone().unwrap())
        .stderr(file)
        .spawn()
        .unwrap();
    let status = wait(run, Duration::from_secs(240));
    let served = stop_controller(controller, &log);
    assert!(status.success(), "{served}");
    let got = report(&out);
    let own = crate::support::sim_report("lab-5-robots.toml", Mode::Time);
    assert_eq!(got["completed"], own["completed"]);
    assert_eq!(got["qp_solved"], own["qp_solved"], "mergebed's own QPs");
    assert_eq!(got["external"]["queries"], got["external"]["replies"]);
    assert!(
        crate::support::refused(&got).is_empty(),
        "{:?}",
        crate::support::refused(&got)
    );
}

/// The runner takes its files from the set's own folder only: a manifest edited to point at a
/// file elsewhere (another run's key, a file of the user's) is refused before anything connects,
/// naming the file and the name, as `Manifest::read` refuses it for mergebed's own roles.
#[test]
fn the_runner_refuses_a_planted_manifest() {
    let dir = temp_dir("python-planted");
    let set = dir.join("certs");
    let o = Command::new(crate::support::mergebed_bin())
        .args(["certs", "--run-id", "planted", "--scenario"])
        .arg(scenario_path("lab-5-robots.toml"))
        .arg("--out")
        .arg(&set)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let path = set.join("manifest.json");
    let good = std::fs::read_to_string(&path).unwrap();
    for (from, to) in [
        ("\"ca\": \"ca.pem\"", "\"ca\": \"../ca.pem\""),
        ("\"key\": \"controller.key\"", "\"key\": \"/etc/passwd\""),
        (
            "\"cert\": \"controller.pem\"",
            "\"cert\": \"sub/controller.pem\"",
        ),
    ] {
        assert!(good.contains(from), "{from} in {good}");
        std::fs::write(&path, good.replace(from, to)).unwrap();
        let out = Command::new(venv_python())
            .args(["-m", "mergebed_controller", "--secure"])
            .arg(&set)
            .args(["--connect", "tls/localhost:1"])
            .arg(repo().join("python/examples/hold_gap.py"))
            .env("PYTHONPATH", repo().join("python"))
            .stdin(Stdio::null())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        let (_, name) = to.split_once(": ").unwrap();
        assert!(!out.status.success(), "{to}: {err}");
        assert!(
            err.contains("manifest.json") && err.contains(name.trim_matches('"')),
            "{to}: {err}"
        );
    }
}
