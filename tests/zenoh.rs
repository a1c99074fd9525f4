//! The distributed system end to end: real `mergebed` processes, real Zenoh sessions on
//! loopback, each test on its own ports.

use mergebed::bus::{self, SimOptions};
use mergebed_common::scenario::Scenario;
use mergebed_protocol::Mode;
mod support;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use support::{mergebed_bin, scenario_path, temp_dir};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

fn start_run(scenario: &Path, out: &Path, extra: &[&str]) -> Child {
    Command::new(mergebed_bin())
        .arg("run")
        .arg(scenario)
        .arg("--out")
        .arg(out)
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .expect("start mergebed run")
}

fn wait(mut child: Child, limit: Duration) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            panic!("mergebed run did not finish within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn report(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap()
}

/// The report minus what may differ between a Zenoh run and the bus: timing, the clock name,
/// and the lockstep sync traffic.
fn comparable(mut v: Value) -> Value {
    let map = v.as_object_mut().unwrap();
    map.remove("timing");
    map.remove("clock");
    map["messages"].as_object_mut().unwrap().remove("sync");
    v
}

fn sim_report(name: &str, mode: Mode) -> Value {
    let text = std::fs::read_to_string(scenario_path(name)).unwrap();
    let s = Scenario::from_toml(&text).unwrap();
    let mut o = SimOptions::new(mode);
    o.keep_traces = false;
    serde_json::to_value(bus::run(&s, &o).report).unwrap()
}

/// A Zenoh router of the test's own on `port` (scouting off), for runs to `--connect` to.
async fn test_router(port: u16) -> zenoh::Session {
    let mut config = zenoh::Config::default();
    for (key, value) in [
        ("mode", r#""router""#.to_string()),
        ("listen/endpoints", format!(r#"["{}"]"#, endpoint(port))),
        ("scouting/multicast/enabled", "false".to_string()),
        ("scouting/gossip/enabled", "false".to_string()),
    ] {
        config.insert_json5(key, &value).unwrap();
    }
    zenoh::open(config).await.unwrap()
}

/// The lab scenario in realtime at `speed`, joined to the network by `--listen` or `--connect`.
fn start_realtime(dir: &Path, speed: u32, join: &str, endpoint: &str) -> Child {
    let speed = speed.to_string();
    start_run(
        &scenario_path("lab-5-robots.toml"),
        dir,
        &["--clock", "realtime", "--speed", &speed, join, endpoint],
    )
}

fn assert_nothing_left(needle: &str) {
    let left = leftovers(needle);
    assert!(left.is_empty(), "left behind: {left:?}");
}

/// Processes still running whose command line mentions `needle`.
fn leftovers(needle: &str) -> Vec<String> {
    let out = Command::new("ps")
        .args(["-eo", "pid,args"])
        .output()
        .unwrap();
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.contains(needle) && l.contains("mergebed") && !l.contains(" ps "))
        .map(str::to_string)
        .collect()
}

#[test]
fn lockstep_run_equals_sim_in_both_modes() {
    for (mode, flag) in [(Mode::Event, "event"), (Mode::Time, "time")] {
        let dir = temp_dir(&format!("lockstep-{flag}"));
        let port = free_port();
        let child = start_run(
            &scenario_path("lab-5-robots.toml"),
            &dir,
            &["--mode", flag, "--listen", &endpoint(port)],
        );
        assert!(wait(child, Duration::from_secs(120)).success());
        let got = report(&dir);
        assert_eq!(got["clock"], "lockstep");
        assert_eq!(
            comparable(got),
            comparable(sim_report("lab-5-robots.toml", mode)),
            "{flag}"
        );
        for f in [
            "summary.md",
            "samples.csv",
            "qp_trace.jsonl",
            "plots/b_merge.svg",
        ] {
            assert!(dir.join(f).exists(), "{f}");
        }
    }
}

#[test]
fn split_plants_give_the_same_lockstep_report() {
    let dir = temp_dir("split");
    let child = start_run(
        &scenario_path("lab-5-robots-order2.toml"),
        &dir,
        &["--plants", "2", "--listen", &endpoint(free_port())],
    );
    assert!(wait(child, Duration::from_secs(120)).success());
    assert_eq!(
        comparable(report(&dir)),
        comparable(sim_report("lab-5-robots-order2.toml", Mode::Event))
    );
}

/// A router of the test's own, a subscriber on every run key, then two runs at once on it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_independent_subscriber_counts_what_the_runs_report_and_runs_do_not_mix() {
    let port = free_port();
    let session = test_router(port).await;
    // (run id, channel) -> messages seen.
    let seen: Arc<Mutex<BTreeMap<(String, String), u64>>> = Arc::default();
    let sink = seen.clone();
    let _sub = session
        .declare_subscriber("mergebed/**")
        .callback(move |sample| {
            let parts: Vec<&str> = sample.key_expr().as_str().split('/').collect();
            if parts.len() >= 3 {
                *sink
                    .lock()
                    .unwrap()
                    .entry((parts[1].to_string(), parts[2].to_string()))
                    .or_default() += 1;
            }
        })
        .await
        .unwrap();

    let a = temp_dir("mix-a");
    let b = temp_dir("mix-b");
    let connect = endpoint(port);
    let ra = start_run(
        &scenario_path("lab-5-robots.toml"),
        &a,
        &["--connect", &connect],
    );
    let rb = start_run(
        &scenario_path("lab-5-robots-order2.toml"),
        &b,
        &["--connect", &connect],
    );
    let (sa, sb) = tokio::task::spawn_blocking(move || {
        (
            wait(ra, Duration::from_secs(180)),
            wait(rb, Duration::from_secs(180)),
        )
    })
    .await
    .unwrap();
    assert!(sa.success() && sb.success());
    tokio::time::sleep(Duration::from_millis(500)).await;

    let seen = seen.lock().unwrap().clone();
    let runs: Vec<String> = seen
        .keys()
        .map(|(r, _)| r.clone())
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    assert_eq!(runs.len(), 2, "two namespaces expected: {runs:?}");
    for (dir, name) in [(&a, "lab-5-robots.toml"), (&b, "lab-5-robots-order2.toml")] {
        let r = report(dir);
        // Each run's report is exactly the simulator's: the other run never leaked in.
        assert_eq!(
            comparable(r.clone()),
            comparable(sim_report(name, Mode::Event))
        );
        let prefix = format!("{}-event-", r["scenario"].as_str().unwrap());
        let id = runs
            .iter()
            .find(|id| id.starts_with(&prefix))
            .unwrap()
            .clone();
        for channel in [
            "measurement",
            "command",
            "state",
            "neighbour",
            "index",
            "sync",
        ] {
            let counted = seen
                .get(&(id.clone(), channel.to_string()))
                .copied()
                .unwrap_or(0);
            let sent = r["messages"][channel]["sent"].as_u64().unwrap();
            assert_eq!(
                counted, sent,
                "{name} {channel}: subscriber saw {counted}, report says {sent}"
            );
        }
    }
    session.close().await.unwrap();
}

#[test]
fn a_realtime_run_completes_safely_with_latency_figures() {
    let dir = temp_dir("realtime");
    let child = start_realtime(&dir, 3, "--listen", &endpoint(free_port()));
    assert!(wait(child, Duration::from_secs(120)).success());
    let r = report(&dir);
    assert_eq!(r["clock"], "realtime");
    assert_eq!(r["completed"], 5);
    assert_eq!(r["safety"]["violations"], 0, "{}", r["safety"]);
    let p50 = r["timing"]["latency_ms_p50"].as_f64().unwrap();
    let p99 = r["timing"]["latency_ms_p99"].as_f64().unwrap();
    assert!(p50 > 0.0 && p50 <= p99, "{p50} {p99}");
}

fn pids_of(needle: &str, role_and_id: &str) -> Vec<String> {
    leftovers(needle)
        .into_iter()
        .filter(|l| l.contains(role_and_id))
        .filter_map(|l| l.split_whitespace().next().map(str::to_string))
        .collect()
}

#[test]
fn a_killed_vehicle_is_reported_lost_and_the_run_still_finishes() {
    let dir = temp_dir("kill");
    let needle = dir.display().to_string();
    let child = start_realtime(&dir, 2, "--listen", &endpoint(free_port()));
    // Vehicle 3 arrives at t = 3 s, i.e. 1.5 s of wall time at speed 2; kill it just after.
    std::thread::sleep(Duration::from_millis(2500));
    let pids = pids_of(&needle, "--id 3");
    assert_eq!(pids.len(), 1, "vehicle 3's process: {pids:?}");
    assert!(Command::new("kill")
        .args(["-9", &pids[0]])
        .status()
        .unwrap()
        .success());
    let status = wait(child, Duration::from_secs(120));
    assert!(status.success());
    let r = report(&dir);
    assert_eq!(r["lost_vehicles"], serde_json::json!([3]));
    // The others were not held up, and the lost body kept going under its last command.
    assert_eq!(r["vehicles"], 5);
    assert!(r["completed"].as_u64().unwrap() >= 4);
    assert!(std::fs::read_to_string(dir.join("summary.md"))
        .unwrap()
        .contains("Lost vehicle processes: [3]"));
    assert_nothing_left(&needle);
}

#[test]
fn ctrl_c_stops_every_child_and_writes_the_partial_report() {
    let dir = temp_dir("ctrlc");
    let needle = dir.display().to_string();
    let child = start_realtime(&dir, 1, "--listen", &endpoint(free_port()));
    // Long enough for the run to assemble and start even on a busy machine; the run itself
    // lasts 13 s of wall time, so it is still far from done.
    std::thread::sleep(Duration::from_millis(5000));
    let pid = child.id().to_string();
    assert!(Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .unwrap()
        .success());
    let status = wait(child, Duration::from_secs(60));
    assert!(!status.success(), "an interrupted run exits non-zero");
    let r = report(&dir);
    assert_eq!(r["interrupted"], true);
    assert!(
        r["qp_solved"].as_u64().unwrap() > 0,
        "what was measured is kept"
    );
    assert!(r["completed"].as_u64().unwrap() < 5);
    std::thread::sleep(Duration::from_millis(300));
    assert_nothing_left(&needle);
}

/// Junk on a run's keys is dropped and counted, never a crash.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_payloads_are_rejected_and_counted() {
    use mergebed_protocol::wire::{encode, Command as Cmd, Measurement, Message};
    let port = free_port();
    let session = test_router(port).await;
    let root: Arc<Mutex<Option<String>>> = Arc::default();
    let found = root.clone();
    let _sub = session
        .declare_subscriber("mergebed/*/measurement/**")
        .callback(move |s| {
            let mut r = found.lock().unwrap();
            if r.is_none() {
                let parts: Vec<&str> = s.key_expr().as_str().split('/').collect();
                *r = Some(format!("{}/{}", parts[0], parts[1]));
            }
        })
        .await
        .unwrap();
    let dir = temp_dir("junk");
    let child = start_realtime(&dir, 2, "--connect", &endpoint(port));
    let t0 = Instant::now();
    let root = loop {
        if let Some(r) = root.lock().unwrap().clone() {
            break r;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the run never started"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let mut wrong_version = encode(&Message::Command(Cmd {
        vehicle: 1,
        tick: 0,
        u: 0.0,
        stamp_us: 0,
    }));
    wrong_version[0] = 99;
    let mut unknown_kind = wrong_version.clone();
    unknown_kind[0] = 1;
    unknown_kind[2] = 42;
    let unknown_vehicle = encode(&Message::Command(Cmd {
        vehicle: 999,
        tick: 0,
        u: 1.0,
        stamp_us: 0,
    }));
    let stale = encode(&Message::Measurement(Measurement {
        vehicle: 1,
        road: mergebed_protocol::Road::Main,
        tick: 0,
        t: 0.0,
        x: 0.0,
        v: 0.0,
        departed: false,
        stamp_us: 0,
    }));
    let junk: Vec<(String, Vec<u8>)> = vec![
        (format!("{root}/command/1"), vec![1, 2, 3]),
        (format!("{root}/command/1"), wrong_version),
        (format!("{root}/command/1"), unknown_kind),
        (format!("{root}/command/1"), unknown_vehicle),
        (format!("{root}/measurement/1"), stale.clone()),
        (format!("{root}/state/2"), b"not bincode at all".to_vec()),
        (format!("{root}/neighbour/3"), vec![0xff; 64]),
        (format!("{root}/index/4"), vec![]),
    ];
    tokio::time::sleep(Duration::from_millis(700)).await;
    for (key, bytes) in &junk {
        session.put(key.clone(), bytes.clone()).await.unwrap();
    }
    let status = tokio::task::spawn_blocking(move || wait(child, Duration::from_secs(120)))
        .await
        .unwrap();
    assert!(status.success());
    let r = report(&dir);
    assert_eq!(r["completed"], 5);
    assert_eq!(r["safety"]["violations"], 0);
    let rejected = |c: &str| r["messages"][c]["rejected"].as_u64().unwrap();
    assert_eq!(rejected("command"), 4, "{}", r["messages"]);
    assert!(rejected("measurement") >= 1);
    assert!(rejected("state") >= 1);
    assert!(rejected("neighbour") >= 1);
    assert!(rejected("index") >= 1);
    session.close().await.unwrap();
}

#[test]
fn a_wrong_scenario_is_refused_before_any_process_starts() {
    let dir = temp_dir("wrong");
    let out = Command::new(mergebed_bin())
        .args(["run", scenario_path("lab-5-robots.toml").to_str().unwrap()])
        .args(["--set", "limits.u_min=3", "--out"])
        .arg(dir.join("out"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("limits.u_min"));
    assert!(!dir.join("out").exists());
}

#[test]
fn a_run_over_a_unix_socket_equals_sim_too() {
    let dir = temp_dir("unixsock");
    let sock = dir.join("zenoh.sock");
    let endpoint = format!("unixsock-stream/{}", sock.display());
    let child = start_run(
        &scenario_path("lab-2-robots.toml"),
        &dir.join("out"),
        &["--listen", &endpoint],
    );
    assert!(wait(child, Duration::from_secs(120)).success());
    assert_eq!(
        comparable(report(&dir.join("out"))),
        comparable(sim_report("lab-2-robots.toml", Mode::Event))
    );
}
