//! The distributed system end to end: real `mergebed` processes, real Zenoh sessions on
//! loopback, each test on its own ports.

use crate::support::{
    comparable, endpoint, error_code, free_port, leftovers, mergebed_bin, report, run_command,
    scenario_path, sim_report, start_run, temp_dir, test_router, wait,
};
use mergebed_protocol::Mode;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Child, Command};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The lab scenario in realtime at `speed`, joined to the network by `--listen` or `--connect`.
fn realtime_command(dir: &Path, speed: u32, join: &str, endpoint: &str) -> Command {
    let speed = speed.to_string();
    run_command(
        &scenario_path("lab-5-robots.toml"),
        dir,
        &["--clock", "realtime", "--speed", &speed, join, endpoint],
    )
}

/// Starts [`realtime_command`].
fn start_realtime(dir: &Path, speed: u32, join: &str, endpoint: &str) -> Child {
    realtime_command(dir, speed, join, endpoint)
        .spawn()
        .expect("start mergebed run")
}

fn assert_nothing_left(needle: &str) {
    let left = leftovers(needle);
    assert!(left.is_empty(), "left behind: {left:?}");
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
        // `measurement 0 0` would read as if none were sent: the table says where they went.
        let summary = std::fs::read_to_string(dir.join("summary.md")).unwrap();
        assert!(summary.contains("counted under `sync`"), "{summary}");
    }
}

/// The IDM baseline over Zenoh: its sensor readings travel from the plant beside the
/// measurements (not inside the coordinator's `Go`), and the lockstep barrier waits for them, so
/// the run decides exactly as `sim` does; no vehicle reports (it has a sensor, not V2I).
#[test]
fn an_idm_lockstep_run_equals_sim_and_sends_no_reports() {
    let dir = temp_dir("lockstep-idm");
    let port = free_port();
    let child = start_run(
        &scenario_path("lab-5-robots.toml"),
        &dir,
        &[
            "--mode",
            "time",
            "--controller",
            "idm",
            "--no-record",
            "--listen",
            &endpoint(port),
        ],
    );
    assert!(wait(child, Duration::from_secs(120)).success());
    let got = report(&dir);
    let s = crate::support::load("lab-5-robots.toml")
        .with_overrides(&["control.kind=\"idm\"".to_string()])
        .unwrap();
    let want =
        serde_json::to_value(mergebed_sim::bus::run(&s, &crate::support::quick(Mode::Time)).report)
            .unwrap();
    assert_eq!(comparable(got.clone()), comparable(want));
    assert_eq!(got["completed"], 5);
    assert_eq!(got["messages"]["state"]["sent"], 0);
    assert!(got["messages"]["sensor"]["sent"].as_u64().unwrap() > 0);
}

/// `--place coordinator=launcher` (and `plant=launcher`): roles as tasks of the launcher, on
/// its router session. The same decisions as `sim` in both modes, a recording that replays with
/// every member in it, and, interrupted, their figures kept like any process's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn roles_inside_the_launcher_decide_the_same_and_stop_when_told() {
    for (mode, flag, place) in [
        (Mode::Event, "event", "coordinator=launcher,plant=launcher"),
        (Mode::Time, "time", "coordinator=launcher"),
    ] {
        let dir = temp_dir(&format!("in-launcher-{flag}"));
        let child = start_run(
            &scenario_path("lab-5-robots.toml"),
            &dir,
            &[
                "--mode",
                flag,
                "--place",
                place,
                "--listen",
                &endpoint(free_port()),
            ],
        );
        let status = tokio::task::spawn_blocking(move || wait(child, Duration::from_secs(120)))
            .await
            .unwrap();
        assert!(status.success(), "{flag}");
        let got = report(&dir);
        assert_eq!(
            comparable(got),
            comparable(sim_report("lab-5-robots.toml", mode)),
            "{flag}"
        );
        assert!(dir.join("figures/coordinator-0.json").exists());
        if mode == Mode::Event {
            let out = Command::new(mergebed_bin())
                .arg("replay")
                .arg(dir.join("run.mcap"))
                .output()
                .unwrap();
            let stdout = String::from_utf8_lossy(&out.stdout);
            assert!(out.status.success(), "{stdout}");
            assert!(stdout.contains("no difference in 7 member(s)"), "{stdout}");
        }
    }
    // Interrupted mid-run: the launcher stops its own roles as it stops its children.
    let dir = temp_dir("in-launcher-int");
    let needle = dir.display().to_string();
    let r =
        interrupted_realtime_run(&dir, &["--place", "coordinator=launcher,plant=launcher"]).await;
    assert!(r["completed"].as_u64().unwrap() < 5);
    for (file, channel, way) in [
        ("coordinator-0", "sync", "received"),
        ("plant-0", "measurement", "sent"),
    ] {
        let figures: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join(format!("figures/{file}.json"))).unwrap(),
        )
        .unwrap();
        assert!(
            figures["counts"][channel][way].as_u64() > Some(0),
            "{file}'s figures hold what it counted: {figures}"
        );
    }
    assert_nothing_left(&needle);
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
    let (session, port) = test_router().await;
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
    const CHANNELS: [&str; 6] = [
        "measurement",
        "command",
        "state",
        "neighbour",
        "index",
        "sync",
    ];
    // (run id, channel) -> what the run's own report says it sent.
    let mut expected: BTreeMap<(String, String), u64> = BTreeMap::new();
    for (dir, name) in [(&a, "lab-5-robots.toml"), (&b, "lab-5-robots-order2.toml")] {
        let r = report(dir);
        // Each run's report is exactly the simulator's: the other run never leaked in.
        assert_eq!(
            comparable(r.clone()),
            comparable(sim_report(name, Mode::Event))
        );
        let prefix = format!("{}-event-", r["scenario"].as_str().unwrap());
        let id = seen
            .lock()
            .unwrap()
            .keys()
            .map(|(run, _)| run.clone())
            .find(|run| run.starts_with(&prefix))
            .unwrap_or_else(|| panic!("the subscriber never saw run {prefix}*"));
        for channel in CHANNELS {
            let sent = r["messages"][channel]["sent"].as_u64().unwrap();
            expected.insert((id.clone(), channel.to_string()), sent);
        }
    }
    // The subscriber's callback may still be working through the last samples: wait (bounded)
    // until it has seen at least what the reports say, then require exact equality.
    let t0 = Instant::now();
    let counted = loop {
        let now = seen.lock().unwrap().clone();
        let behind = expected
            .iter()
            .any(|(k, sent)| now.get(k).copied().unwrap_or(0) < *sent);
        if !behind || t0.elapsed() > Duration::from_secs(10) {
            break now;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let runs: std::collections::BTreeSet<&String> = counted.keys().map(|(r, _)| r).collect();
    assert_eq!(runs.len(), 2, "two namespaces expected: {runs:?}");
    for ((run, channel), sent) in &expected {
        let got = counted
            .get(&(run.clone(), channel.clone()))
            .copied()
            .unwrap_or(0);
        assert_eq!(
            got, *sent,
            "{run} {channel}: subscriber saw {got}, report says {sent}"
        );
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
    // Every process is a member of the run: none of their messages is refused (a vehicle's
    // first report may overtake the frame that enters it; the coordinator holds it).
    assert!(
        crate::support::refused(&r).is_empty(),
        "{:?}",
        crate::support::refused(&r)
    );
    let p50 = r["timing"]["latency_ms_p50"].as_f64().unwrap();
    let p99 = r["timing"]["latency_ms_p99"].as_f64().unwrap();
    assert!(p50 > 0.0 && p50 <= p99, "{p50} {p99}");
    // Each measurement reaches its vehicle only (not all of them: a vehicle that crossed has
    // left, and its body is measured until it exits); the coordinator takes the localization
    // from the plant's frames (one `Instant` per sensing tick), never from `measurement/<vid>`.
    let m = &r["messages"]["measurement"];
    let (sent, received) = (m["sent"].as_u64(), m["received"].as_u64());
    assert!(received > Some(0) && received <= sent, "{m}");
    let coordinator: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("figures/coordinator-0.json")).unwrap(),
    )
    .unwrap();
    let counts = &coordinator["counts"];
    assert_eq!(counts["measurement"]["received"], 0, "{counts}");
    // lab-5: about 13 s at 30 Hz, a frame on every tick that measured someone.
    assert!(counts["sync"]["received"].as_u64() > Some(200), "{counts}");
}

/// The pids of the run's `role` processes (`plant`, `vehicle`) with `--id id`.
fn pids_of(needle: &str, role: &str, id: u32) -> Vec<String> {
    let id = id.to_string();
    leftovers(needle)
        .into_iter()
        .filter(|l| {
            let words: Vec<&str> = l.split_whitespace().collect();
            let is_role = words.get(2) == Some(&role);
            is_role && words.windows(2).any(|w| w[0] == "--id" && w[1] == id)
        })
        .filter_map(|l| l.split_whitespace().next().map(str::to_string))
        .collect()
}

/// Subscribes to `key` on `session`; the returned flag is set by the first sample whose key
/// and payload pass `want`.
async fn first_sample(
    session: &zenoh::Session,
    key: &str,
    want: impl Fn(&str, &[u8]) -> bool + Send + Sync + 'static,
) -> (Arc<Mutex<Option<String>>>, zenoh::pubsub::Subscriber<()>) {
    let seen: Arc<Mutex<Option<String>>> = Arc::default();
    let sink = seen.clone();
    let sub = session
        .declare_subscriber(key)
        .callback(move |sample| {
            let k = sample.key_expr().as_str();
            let mut slot = sink.lock().unwrap();
            if slot.is_none() && want(k, &sample.payload().to_bytes()) {
                *slot = Some(k.to_string());
            }
        })
        .await
        .unwrap();
    (seen, sub)
}

/// Waits (at most `limit`) until `flag` holds a value; returns it.
async fn wait_until(flag: &Mutex<Option<String>>, limit: Duration, what: &str) -> String {
    let t0 = Instant::now();
    loop {
        if let Some(v) = flag.lock().unwrap().clone() {
            return v;
        }
        assert!(t0.elapsed() < limit, "{what}: not seen within {limit:?}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_vehicle_is_reported_lost_and_the_run_still_finishes() {
    use mergebed_protocol::wire::Message;
    let (session, port) = test_router().await;
    // Kill vehicle 3 two seconds after its entry (t = 3 s). Its body's watchdog holds its speed
    // (`plant.lost_fallback = "hold-speed"`, the default), so it drives through and does not
    // stop the vehicles behind it, whatever it was commanding when it died.
    let (entered, _sub) = first_sample(&session, "mergebed/*/measurement/3", |_, bytes| {
        matches!(mergebed_protocol::wire::decode(bytes), Ok(Message::Measurement(m)) if m.t >= 5.0)
    })
    .await;
    let dir = temp_dir("kill");
    let needle = dir.display().to_string();
    let child = start_realtime(&dir, 2, "--connect", &endpoint(port));
    wait_until(&entered, Duration::from_secs(60), "vehicle 3 at t = 5 s").await;
    let pids = pids_of(&needle, "vehicle", 3);
    assert_eq!(pids.len(), 1, "vehicle 3's process: {pids:?}");
    assert!(Command::new("kill")
        .args(["-9", &pids[0]])
        .status()
        .unwrap()
        .success());
    let status = tokio::task::spawn_blocking(move || wait(child, Duration::from_secs(120)))
        .await
        .unwrap();
    assert!(status.success());
    let r = report(&dir);
    assert_eq!(r["lost_vehicles"], serde_json::json!([3]));
    let f = &r["faults"][0];
    assert_eq!(f["vehicle"], 3, "{f}");
    assert!(f["detected_t"].as_f64().unwrap() >= 5.0, "{f}");
    assert!(f["back_t"].is_null(), "{f}");
    // The others were not held up, and the lost body kept going under its watchdog.
    assert_eq!(r["vehicles"], 5);
    assert!(r["completed"].as_u64().unwrap() >= 4);
    assert!(std::fs::read_to_string(dir.join("summary.md"))
        .unwrap()
        .contains("Lost vehicle processes: [3]"));
    assert_nothing_left(&needle);
    session.close().await.unwrap();
}

/// A vehicle process frozen for 3 s (SIGSTOP: its connection stays open, it just goes silent,
/// as behind a cut link) is lost after the 1 s lease (Zenoh's default of 10 s would not notice
/// it): its body's watchdog takes over and the run goes on. When it wakes up it stays out: the
/// coordinator tells it it has left the queue and it exits cleanly, writing its figures.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frozen_vehicle_is_lost_after_the_lease_and_stays_out_when_it_wakes() {
    use mergebed_protocol::wire::Message;
    let (session, port) = test_router().await;
    let (entered, _sub) = first_sample(&session, "mergebed/*/measurement/3", |_, bytes| {
        matches!(mergebed_protocol::wire::decode(bytes), Ok(Message::Measurement(m)) if m.t >= 4.0)
    })
    .await;
    let dir = temp_dir("freeze");
    let needle = dir.display().to_string();
    let child = start_realtime(&dir, 1, "--connect", &endpoint(port));
    wait_until(&entered, Duration::from_secs(60), "vehicle 3 at t = 4 s").await;
    let pids = pids_of(&needle, "vehicle", 3);
    assert_eq!(pids.len(), 1, "vehicle 3's process: {pids:?}");
    let signal = |sig: &str| {
        assert!(Command::new("kill")
            .args([sig, &pids[0]])
            .status()
            .unwrap()
            .success());
    };
    signal("-STOP");
    // The freeze itself (not a wait for a condition): three leases long.
    tokio::time::sleep(Duration::from_secs(3)).await;
    signal("-CONT");
    let status = tokio::task::spawn_blocking(move || wait(child, Duration::from_secs(120)))
        .await
        .unwrap();
    assert!(status.success());
    let r = report(&dir);
    assert_eq!(
        r["lost_vehicles"],
        serde_json::json!([3]),
        "{}",
        r["lost_vehicles"]
    );
    assert!(r["completed"].as_u64().unwrap() >= 4);
    // The fault in the report: seen after the freeze began, the body held its speed, the
    // process came back later and was kept out.
    let f = &r["faults"][0];
    assert_eq!(f["vehicle"], 3, "{f}");
    assert_eq!(f["fallback"], "hold-speed", "{f}");
    let detected = f["detected_t"].as_f64().unwrap();
    assert!(detected >= 4.0, "{f}");
    assert!(f["back_t"].as_f64().unwrap() > detected, "{f}");
    assert!(f["until_t"].as_f64().unwrap() >= detected, "{f}");
    assert!(std::fs::read_to_string(dir.join("summary.md"))
        .unwrap()
        .contains("- vehicle 3 lost at"));
    // Vehicle 3 stopped on its own once told it was out, and wrote what it measured.
    assert!(dir.join("figures/vehicle-3.json").exists());
    assert_nothing_left(&needle);
    session.close().await.unwrap();
}

/// A lockstep barrier held up for a long while says what it waits for, and goes on when it can:
/// vehicle 2 is frozen (SIGSTOP) with a lease long enough that it is not lost, and after 15 to
/// 30 s of silence the coordinator names it; thawed, it decides and the run completes as usual.
#[test]
fn a_held_up_lockstep_barrier_names_what_it_waits_for_and_goes_on() {
    use std::io::BufRead;
    let dir = temp_dir("held-up");
    let needle = dir.display().to_string();
    let mut child = run_command(
        &scenario_path("lab-5-robots.toml"),
        &dir,
        &[
            "--set",
            "network.lease_s=60",
            "--set",
            "road.length=600",
            "--no-record",
            "--listen",
            &endpoint(free_port()),
        ],
    )
    .stderr(std::process::Stdio::piped())
    .spawn()
    .unwrap();
    let lines: Arc<Mutex<Vec<String>>> = Arc::default();
    let sink = lines.clone();
    let stderr = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            sink.lock().unwrap().push(line);
        }
    });
    let t0 = Instant::now();
    let pid = loop {
        let pids = pids_of(&needle, "vehicle", 2);
        if let [pid] = pids.as_slice() {
            break pid.clone();
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "vehicle 2 never started"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let signal = |sig: &str| {
        assert!(Command::new("kill")
            .args([sig, &pid])
            .status()
            .unwrap()
            .success());
    };
    signal("-STOP");
    let said = |lines: &Arc<Mutex<Vec<String>>>| {
        lines
            .lock()
            .unwrap()
            .iter()
            .find(|l| {
                l.starts_with("coordinator: nothing has come for ")
                    && l.contains(" s; waiting for instant")
            })
            .cloned()
    };
    let t0 = Instant::now();
    let notice = loop {
        if let Some(line) = said(&lines) {
            break line;
        }
        if t0.elapsed() > Duration::from_secs(45) {
            signal("-CONT");
            panic!("no notice in 45 s: {:?}", lines.lock().unwrap());
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    signal("-CONT");
    assert!(
        notice.contains("the Decided of vehicle(s) [2] (their Go was sent)"),
        "{notice}"
    );
    assert!(wait(child, Duration::from_secs(120)).success());
    reader.join().unwrap();
    let r = report(&dir);
    assert_eq!(r["completed"], 5, "{r}");
    assert!(r["lost_vehicles"].as_array().unwrap().is_empty(), "{r}");
}

/// The lab scenario in realtime, joined to a router of the test's own, interrupted (SIGINT)
/// once a vehicle has decided something, so that there is something to keep. It must exit
/// non-zero and say it was interrupted; its partial report is returned.
async fn interrupted_realtime_run(dir: &Path, extra: &[&str]) -> serde_json::Value {
    let (session, port) = test_router().await;
    let (decided, _sub) = first_sample(&session, "mergebed/*/command/**", |_, _| true).await;
    let connect = endpoint(port);
    let mut args = vec!["--clock", "realtime", "--connect", &connect];
    args.extend_from_slice(extra);
    let child = start_run(&scenario_path("lab-5-robots.toml"), dir, &args);
    wait_until(&decided, Duration::from_secs(60), "a first command").await;
    let pid = child.id().to_string();
    assert!(Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .unwrap()
        .success());
    let status = tokio::task::spawn_blocking(move || wait(child, Duration::from_secs(60)))
        .await
        .unwrap();
    assert_eq!(
        status.code(),
        Some(crate::support::INTERRUPTED),
        "an interrupted run exits 3"
    );
    session.close().await.unwrap();
    let r = report(dir);
    assert_eq!(r["interrupted"], true);
    r
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ctrl_c_stops_every_child_and_writes_the_partial_report() {
    let dir = temp_dir("ctrlc");
    let needle = dir.display().to_string();
    let r = interrupted_realtime_run(&dir, &[]).await;
    assert!(
        r["qp_solved"].as_u64().unwrap() > 0,
        "what was measured is kept"
    );
    // The run lasts 13 s of wall time at speed 1: it was far from done.
    assert!(r["completed"].as_u64().unwrap() < 5);
    // The launcher waited for its children: none is left once it has exited.
    assert_nothing_left(&needle);
}

/// Junk on a run's keys is dropped and counted, never a crash.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_payloads_are_rejected_and_counted() {
    use mergebed_protocol::wire::{encode, Command as Cmd, Measurement, Message};
    let (session, port) = test_router().await;
    // The run has started, and vehicle 1 holds a measurement of its own, once a measurement of
    // vehicle 1 at tick 2 or later is on the network.
    let (seen, _sub) = first_sample(&session, "mergebed/*/measurement/1", |_, bytes| {
        matches!(mergebed_protocol::wire::decode(bytes), Ok(Message::Measurement(m)) if m.tick >= 2)
    })
    .await;
    let dir = temp_dir("junk");
    let child = start_realtime(&dir, 2, "--connect", &endpoint(port));
    let key = wait_until(&seen, Duration::from_secs(60), "the run's start").await;
    let parts: Vec<&str> = key.split('/').collect();
    let root = format!("{}/{}", parts[0], parts[1]);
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
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        error_code(&err).as_deref(),
        Some("scenario-invalid"),
        "{err}"
    );
    assert!(err.contains("field `limits.u_min`"), "{err}");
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_launcher_killed_by_sigkill_leaves_no_process_behind() {
    let (session, port) = test_router().await;
    let (started, _sub) = first_sample(&session, "mergebed/*/measurement/**", |_, _| true).await;
    let dir = temp_dir("sigkill");
    let needle = dir.display().to_string();
    let mut child = start_realtime(&dir, 1, "--connect", &endpoint(port));
    wait_until(&started, Duration::from_secs(60), "the run's start").await;
    assert_eq!(
        leftovers(&needle).len(),
        8,
        "the launcher and its 7 children"
    );
    child.kill().unwrap(); // SIGKILL: the launcher cannot forward anything.
    child.wait().unwrap();
    // Each child is told by the kernel that its parent died, and stops.
    let t0 = Instant::now();
    while !leftovers(&needle).is_empty() && t0.elapsed() < Duration::from_secs(20) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_nothing_left(&needle);
    session.close().await.unwrap();
}

/// The names of the threads of process `pid` that zenoh's runtimes run on (`rx-0`, `tx-0`,
/// `app-0`, ...: zenoh names them after their runtime), sorted.
fn zenoh_threads(pid: &str) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(format!("/proc/{pid}/task"))
        .map(|d| {
            d.filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("comm")).ok())
                .map(|n| n.trim().to_string())
                .filter(|n| {
                    ["app-", "rx-", "tx-", "net-", "acc-"]
                        .iter()
                        .any(|p| n.starts_with(p))
                })
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}

/// CPU time (clock ticks, user + system) of each thread of `pid`, by thread name.
fn cpu_by_thread(pid: &str) -> Vec<(String, u64)> {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return Vec::new();
    };
    tasks
        .filter_map(|t| {
            let stat = std::fs::read_to_string(t.ok()?.path().join("stat")).ok()?;
            // pid (comm) state ppid ... utime stime: the 12th and 13th fields after the name.
            let (name, rest) = stat.split_once(" (")?.1.rsplit_once(") ")?;
            let f: Vec<&str> = rest.split_whitespace().collect();
            let ticks = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
            Some((name.to_string(), ticks))
        })
        .collect()
}

/// A client role process runs its role's task on zenoh's thread, so a message it takes and the
/// answer it publishes wake no other thread: in a lockstep run the vehicles' work, reading,
/// deciding and writing, is all on zenoh's app threads (its worker, and the threads tokio hands
/// the worker to when zenoh blocks in place), and mergebed's own threads (the main one, the
/// runtime's workers) stay idle. (Before, the role's task on mergebed's main thread took about
/// two fifths of each vehicle's CPU.)
#[test]
fn the_vehicles_work_runs_on_zenohs_thread() {
    let dir = temp_dir("on-zenoh");
    let needle = dir.display().to_string();
    let lab = scenario_path("lab-5-robots.toml");
    let mut cmd = run_command(&lab, &dir, &["--set", "road.length=60", "--no-record"]);
    cmd.env_remove("ZENOH_RUNTIME");
    let mut child = cmd.spawn().unwrap();
    // The latest reading of each vehicle process's threads before it exits (bounded in time).
    let t0 = Instant::now();
    let mut last: BTreeMap<String, Vec<(String, u64)>> = BTreeMap::new();
    while t0.elapsed() < Duration::from_secs(60) && child.try_wait().unwrap().is_none() {
        for v in 1..=5 {
            for pid in pids_of(&needle, "vehicle", v) {
                let now = cpu_by_thread(&pid);
                if !now.is_empty() {
                    last.insert(pid, now);
                }
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(wait(child, Duration::from_secs(120)).success());
    let threads: Vec<&(String, u64)> = last.values().flatten().collect();
    let on = |zenoh: bool| -> u64 {
        threads
            .iter()
            .filter(|(n, _)| n.starts_with("app-") == zenoh)
            .map(|(_, t)| t)
            .sum()
    };
    let (zenoh, ours) = (on(true), on(false));
    assert!(zenoh >= 10, "too little CPU seen to tell: {last:?}");
    assert!(ours * 4 <= zenoh, "the vehicles' CPU by thread: {last:?}");
}

/// Runs lab-5 in realtime with `env` added to the launcher's environment and returns the zenoh
/// threads of the launcher and of vehicle 1's process, read while both run, once `ready` holds
/// for them (zenoh starts a runtime's threads when it first uses it) or after 30 s.
fn threads_of_a_run(
    label: &str,
    env: &[(&str, &str)],
    ready: impl Fn(&[String], &[String]) -> bool,
) -> (Vec<String>, Vec<String>) {
    let dir = temp_dir(label);
    let needle = dir.display().to_string();
    let mut cmd = realtime_command(&dir, 2, "--listen", &endpoint(free_port()));
    cmd.env_remove("ZENOH_RUNTIME");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let child = cmd.spawn().unwrap();
    let launcher = child.id().to_string();
    // The vehicle's zenoh threads start with its session; the launcher's transmit thread with
    // its first link. Read both once the vehicle has its session (bounded).
    let t0 = Instant::now();
    let (mut of_launcher, mut of_vehicle) = (Vec::new(), Vec::new());
    while t0.elapsed() < Duration::from_secs(30) {
        if let Some(pid) = pids_of(&needle, "vehicle", 1).first() {
            of_vehicle = zenoh_threads(pid);
            of_launcher = zenoh_threads(&launcher);
            if of_vehicle.iter().any(|n| n.starts_with("app-"))
                && of_launcher.iter().any(|n| n.starts_with("tx-"))
                && ready(&of_launcher, &of_vehicle)
            {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(wait(child, Duration::from_secs(120)).success());
    assert_eq!(report(&dir)["completed"], 5);
    (of_launcher, of_vehicle)
}

/// A client process (here a vehicle) runs all of zenoh on one thread, so a message wakes one
/// zenoh thread of it; the launcher, the run's router, keeps a transmit thread of its own (its receive
/// task may wait for room in a transmit queue, which only that thread makes). The launcher's
/// layout is not passed on to its children. A layout the user sets in ZENOH_RUNTIME is kept,
/// in the launcher and in every child.
#[test]
fn each_process_runs_zenoh_on_the_threads_its_part_needs() {
    let (launcher, vehicle) = threads_of_a_run("threads", &[], |_, _| true);
    // Every runtime is handed over to app. (An app-1 and on may be there too: zenoh names the
    // threads of a runtime's blocking pool, e.g. of an address lookup, as it names its workers.)
    assert!(
        vehicle.iter().all(|n| n.starts_with("app-")) && !vehicle.is_empty(),
        "vehicle 1's zenoh threads: {vehicle:?}"
    );
    assert!(
        launcher.contains(&"tx-0".to_string()),
        "launcher: {launcher:?}"
    );
    assert!(
        launcher.contains(&"app-0".to_string()),
        "launcher: {launcher:?}"
    );
    assert!(
        !launcher.iter().any(|n| n.starts_with("rx-")),
        "launcher: {launcher:?}"
    );

    let user = "(rx: (worker_threads: 3))";
    let rx = |names: &[String]| names.iter().filter(|n| n.starts_with("rx-")).count();
    let (launcher, vehicle) =
        threads_of_a_run("threads-user", &[("ZENOH_RUNTIME", user)], |l, v| {
            rx(l) >= 3 && rx(v) >= 3
        });
    for (who, names) in [("launcher", &launcher), ("vehicle 1", &vehicle)] {
        assert_eq!(rx(names), 3, "{who} keeps the user's layout: {names:?}");
    }
}

/// A plant that waits for the run to assemble counts what reaches it meanwhile: received, and
/// refused as `before_start` (none dropped uncounted). Hand-started roles on a test
/// router; vehicle 2 starts only after three stray commands reached the waiting plant.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_waiting_plant_counts_what_comes_before_the_run() {
    use mergebed_protocol::wire::{encode, Command as Cmd, Message};
    let (router, port) = test_router().await;
    let dir = temp_dir("before-start");
    let figures = dir.join("figures");
    let run_id = format!("before-start-{}", std::process::id());
    let scenario = crate::support::scenario_path("lab-2-robots.toml");
    let role = |extra: &[&str]| {
        let mut c = Command::new(crate::support::mergebed_bin());
        c.args(extra)
            .args([
                "--run-id",
                &run_id,
                "--connect",
                &crate::support::endpoint(port),
            ])
            .arg("--scenario")
            .arg(&scenario)
            .arg("--figures")
            .arg(&figures)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null());
        c.spawn().unwrap()
    };
    // The plant subscribes, then declares its token, then waits: once the token is up, what
    // it is sent reaches it during the wait.
    let keys = mergebed_protocol::keys::Keys::new(&run_id);
    let plant_token = keys.liveliness(mergebed_protocol::keys::Member::Plant(0));
    let seen = router
        .liveliness()
        .declare_subscriber(&plant_token)
        .await
        .unwrap();
    let plant = role(&["plant"]);
    let coordinator = role(&["coordinator"]);
    let v1 = role(&["vehicle", "--id", "1"]);
    let sample = tokio::time::timeout(Duration::from_secs(30), seen.recv_async())
        .await
        .expect("the plant's token within 30 s")
        .unwrap();
    assert_eq!(sample.key_expr().as_str(), plant_token);
    let stray_command = Message::Command(Cmd {
        vehicle: 1,
        tick: 0,
        u: 0.5,
        stamp_us: 0,
    });
    let stray = encode(&stray_command);
    for _ in 0..3 {
        router
            .put(keys.of(&stray_command), stray.clone())
            .await
            .unwrap();
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let v2 = role(&["vehicle", "--id", "2"]);
    for c in [plant, coordinator, v1, v2] {
        let status = tokio::task::spawn_blocking(move || wait(c, Duration::from_secs(60)))
            .await
            .unwrap();
        assert!(status.success());
    }
    let text = std::fs::read_to_string(figures.join("plant-0.json")).unwrap();
    let f: serde_json::Value = serde_json::from_str(&text).unwrap();
    let command = &f["counts"]["command"];
    assert_eq!(
        command["rejected_by_reason"]["before_start"], 3,
        "{command}"
    );
    assert!(command["received"].as_u64().unwrap() >= 3, "{command}");
    router.close().await.unwrap();
}
