//! Robots: `mergebed run --robots FILE` drives ROS 2 robots over Zenoh, and `mergebed
//! fake-robots` plays them on the same keys and types. Real processes, two Zenoh networks on
//! loopback (the run's, the robots'), the bridge a lab runs.

use crate::support::{mergebed_bin, report, scenario_path, start_run, temp_dir, wait};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The shipped robots file for lab-5, with its robots' network on `port`, over `transport`
/// (`ros2dds` or `rmw_zenoh`), and `edits` (`from`, `to`) applied to its text.
fn robots_file(dir: &Path, port: u16, transport: &str, edits: &[(&str, &str)]) -> PathBuf {
    let mut text = std::fs::read_to_string(scenario_path("lab-robots.toml")).unwrap();
    let connect = "connect = [\"tcp/127.0.0.1:7448\"]";
    assert!(text.contains(connect), "the shipped file's [zenoh] changed");
    text = text.replacen(connect, &format!("connect = [\"tcp/127.0.0.1:{port}\"]"), 1);
    if transport == "rmw_zenoh" {
        let ros2dds = "kind = \"ros2dds\"\nbridge_namespace = \"/\"";
        assert!(text.contains(ros2dds));
        text = text.replacen(ros2dds, "kind = \"rmw_zenoh\"\ndomain = 0", 1);
    }
    for (from, to) in edits {
        assert!(text.contains(from), "{from}");
        text = text.replacen(from, to, 1);
    }
    let path = dir.join("robots.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// A fake-robots process, killed if the test ends without stopping it (a leaked one would keep
/// the test harness's output open, and cargo would wait for it forever).
struct Fake(Option<Child>);

impl Drop for Fake {
    fn drop(&mut self) {
        if let Some(mut child) = self.0.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// `mergebed fake-robots` for `file` on `scenario`, writing its summary into `dir`.
fn start_fake(file: &Path, scenario: &Path, dir: &Path, extra: &[&str]) -> Fake {
    let child = Command::new(mergebed_bin())
        .arg("fake-robots")
        .arg("--config")
        .arg(file)
        .arg("--scenario")
        .arg(scenario)
        .arg("--summary")
        .arg(dir.join("fake.json"))
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .expect("start mergebed fake-robots");
    Fake(Some(child))
}

/// lab-5 with the shipped robots file (over `transport`, `edits` applied) and the fake robots
/// (`fake_extra`) started, in a test folder of its own: what every robot test starts from.
struct Lab5 {
    dir: crate::support::TestDir,
    file: PathBuf,
    scenario: PathBuf,
    fake: Fake,
    out: PathBuf,
}

fn lab5(label: &str, transport: &str, edits: &[(&str, &str)], fake_extra: &[&str]) -> Lab5 {
    let dir = temp_dir(label);
    let port = crate::support::free_port();
    let file = robots_file(&dir, port, transport, edits);
    let scenario = scenario_path("lab-5-robots.toml");
    let fake = start_fake(&file, &scenario, &dir, fake_extra);
    let out = dir.join("run");
    Lab5 {
        dir,
        file,
        scenario,
        fake,
        out,
    }
}

/// Stops the fake robots (SIGTERM) and reads what happened to each.
fn stop_fake(mut fake: Fake, dir: &Path) -> Vec<Value> {
    let child = fake.0.take().expect("a running fake");
    // SAFETY: kill(2) on our own child's pid.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGTERM);
    }
    let status = wait(child, Duration::from_secs(10));
    assert!(status.success(), "fake-robots: {status}");
    let text = std::fs::read_to_string(dir.join("fake.json")).unwrap();
    serde_json::from_str::<Vec<Value>>(&text).unwrap()
}

/// The run of lab-5 with vehicle 3 a fake robot over `transport`: its report and the fake's
/// summary of the robot.
fn lab5_with_a_robot(label: &str, transport: &str, extra: &[&str]) -> (Value, Value) {
    let Lab5 {
        dir,
        file,
        scenario,
        fake,
        out,
    } = lab5(label, transport, &[], &[]);
    let mut args = vec!["--robots", file.to_str().unwrap()];
    args.extend(extra);
    let run = start_run(&scenario, &out, &args);
    let status = wait(run, Duration::from_secs(90));
    let summary = stop_fake(fake, &dir);
    assert!(status.success(), "run: {status}");
    // The robot plant's figures (plant 1: after the simulated plant 0) follow their schema.
    let figures: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("figures/plant-1.json")).unwrap())
            .unwrap();
    assert_eq!(figures["role"]["plant"]["robots"][0]["name"], "limo3");
    let schema = crate::record::schema("figures.schema.json");
    assert_eq!(
        crate::record::violations(&schema, &figures),
        Vec::<String>::new()
    );
    (report(&out), summary[0].clone())
}

/// A report with robots follows the report's schema.
fn assert_schema(r: &Value) {
    let schema = crate::record::schema("report.schema.json");
    assert_eq!(crate::record::violations(&schema, r), Vec::<String>::new());
}

/// What every run with a robot that went well shows.
fn assert_completed_safely(r: &Value, robot: &Value) {
    assert_schema(r);
    assert_eq!(r["completed"], 5, "{}", r["per_vehicle"]);
    assert_eq!(r["safety"]["violations"], 0, "{}", r["safety"]);
    // With robots the shield is on unless the scenario says otherwise.
    assert_eq!(r["params"]["control"]["shield"], true);
    assert!(
        r["shield"]["commands"].as_u64().unwrap() > 0,
        "{}",
        r["shield"]
    );
    let robots = r["robots"].as_array().expect("robots in the report");
    assert_eq!(robots.len(), 1);
    let me = &robots[0];
    assert_eq!(me["vehicle"], 3);
    assert!(me["trips"].as_array().unwrap().is_empty(), "{me}");
    let lateral = &me["lateral_error_m"];
    assert!(lateral["samples"].as_u64().unwrap() > 100, "{me}");
    // Lane keeping holds the robot within a few centimetres of its centre line.
    assert!(lateral["p99"].as_f64().unwrap() < 0.05, "{me}");
    assert!(me["pose_age_ms"]["p50"].as_f64().unwrap() < 50.0, "{me}");
    assert!(me["noise_rms_m"].as_f64().is_some(), "{me}");
    // The fake robot's route token was there before the robot plant opened: no command went
    // out unrouted.
    assert!(me["drive_commands"].as_u64().unwrap() > 100, "{me}");
    assert_eq!(me["drive_commands_unrouted"], 0, "{me}");
    // The robot drove, and the bridge's last word to it was a stop.
    assert!(robot["commands"].as_u64().unwrap() > 100, "{robot}");
    assert!(robot["v_max"].as_f64().unwrap() > 0.3, "{robot}");
    assert_eq!(
        robot["last_command_speed"].as_f64().unwrap(),
        0.0,
        "{robot}"
    );
    assert_eq!(robot["v"].as_f64().unwrap(), 0.0, "{robot}");
}

#[test]
fn lab5_runs_with_a_fake_robot_over_ros2dds_keys() {
    let (r, robot) = lab5_with_a_robot("robots-ros2dds", "ros2dds", &["--mode", "time"]);
    assert_completed_safely(&r, &robot);
    assert_eq!(r["mode"], "time");
}

#[test]
fn lab5_runs_with_a_fake_robot_over_rmw_zenoh_keys() {
    let (r, robot) = lab5_with_a_robot("robots-rmw", "rmw_zenoh", &[]);
    assert_completed_safely(&r, &robot);
}

/// With wheel odometry (nav_msgs/Odometry, 3 % scale bias on the fake), the speed comes from it.
#[test]
fn lab5_runs_with_a_robot_that_has_odometry() {
    let pose = "pose = { topic = \"/vrpn_mocap/limo3/pose\", qos = \"best_effort\" }";
    let odometry = format!("{pose}\nodometry = {{ topic = \"odom\", qos = \"reliable\" }}");
    let Lab5 {
        dir,
        file,
        scenario,
        fake,
        out,
    } = lab5("robots-odom", "ros2dds", &[(pose, &odometry)], &[]);
    let run = start_run(&scenario, &out, &["--robots", file.to_str().unwrap()]);
    let status = wait(run, Duration::from_secs(90));
    let summary = stop_fake(fake, &dir);
    assert!(status.success(), "run: {status}");
    let r = report(&out);
    assert_completed_safely(&r, &summary[0]);
    // Achieved speed is odometry's, 3 % above the truth the set-points were driven to.
    let me = &r["robots"][0];
    let (c, a) = (
        me["speed_commanded_mean"].as_f64().unwrap(),
        me["speed_achieved_mean"].as_f64().unwrap(),
    );
    assert!(a > c * 1.005, "commanded {c}, achieved {a}: {me}");
}

/// A secure run with a robot: the robot plant joins the run over mutual TLS as `plant-1` of the
/// run's fresh certificate set (the robots' own network is the lab's, apart from it).
#[test]
fn a_secure_run_takes_the_robot_plant_in() {
    let (r, robot) = lab5_with_a_robot("robots-secure", "ros2dds", &["--secure"]);
    assert_completed_safely(&r, &robot);
    assert!(
        crate::support::refused(&r).is_empty(),
        "{:?}",
        crate::support::refused(&r)
    );
}

/// A fault run: lab-5 with the robot as vehicle 5 (the last one: a robot stopped in the zone
/// is still an obstacle there, and would hold up whoever follows it), `fake_extra` faults on
/// the fake side, `edits` to the robots file. The run must complete for the other vehicles.
fn faulty(label: &str, edits: &[(&str, &str)], fake_extra: &[&str]) -> (Value, Value) {
    let mut edits = edits.to_vec();
    edits.push(("vehicle = 3", "vehicle = 5"));
    let Lab5 {
        dir,
        file,
        scenario,
        fake,
        out,
    } = lab5(label, "ros2dds", &edits, fake_extra);
    let run = start_run(&scenario, &out, &["--robots", file.to_str().unwrap()]);
    let status = wait(run, Duration::from_secs(90));
    let summary = stop_fake(fake, &dir);
    assert!(status.success(), "run: {status}");
    (report(&out), summary[0].clone())
}

/// The report's one robot fault, of `kind`; the other four vehicles completed, and the robot
/// was stopped.
fn one_robot_fault(r: &Value, robot: &Value, kind: &str) -> Value {
    assert_schema(r);
    let faults = r["faults"].as_array().unwrap();
    assert_eq!(faults.len(), 1, "{faults:?}");
    assert_eq!(faults[0]["kind"], kind, "{faults:?}");
    assert_eq!(faults[0]["vehicle"], 5);
    // Everyone else went through; the stopped robot is not `completed`.
    let done: Vec<u64> = r["per_vehicle"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|v| !v["travel_time"].is_null())
        .map(|v| v["vehicle"].as_u64().unwrap())
        .collect();
    assert_eq!(done, [1, 2, 3, 4], "{}", r["per_vehicle"]);
    assert_eq!(robot["v"].as_f64().unwrap(), 0.0, "{robot}");
    assert_eq!(
        robot["last_command_speed"].as_f64().unwrap(),
        0.0,
        "{robot}"
    );
    faults[0].clone()
}

#[test]
fn stale_motion_capture_stops_the_robot_and_the_run_goes_on() {
    // One second without poses, 2 s after the robot starts its run-up (in the zone).
    let (r, robot) = faulty("robots-stale", &[], &["--blackout", "limo3:2.0:1.0"]);
    let f = one_robot_fault(&r, &robot, "robot_stale_pose");
    assert!(f["detail"].as_str().unwrap().contains("ms old"), "{f}");
}

#[test]
fn the_estop_topic_stops_the_robot_and_the_run_goes_on() {
    let (r, robot) = faulty("robots-estop", &[], &["--estop-after", "2.0"]);
    let f = one_robot_fault(&r, &robot, "robot_estop");
    assert!(f["detail"].as_str().unwrap().contains("/estop"), "{f}");
}

/// A controller that goes silent while alive (its vehicle process frozen with SIGSTOP, its
/// token kept by a long lease): once a command is due (at the robot's entry, an event), the
/// watchdog stops the robot after its 0.5 s command timeout. Event-triggered silences inside the
/// event box are no fault (`guard.rs` tests both).
#[test]
fn the_watchdog_stops_a_robot_whose_controller_goes_silent() {
    let Lab5 {
        dir,
        file,
        scenario,
        fake,
        out,
    } = lab5(
        "robots-watchdog",
        "ros2dds",
        &[("vehicle = 3", "vehicle = 5")],
        &[],
    );
    let run = start_run(
        &scenario,
        &out,
        &[
            "--robots",
            file.to_str().unwrap(),
            "--set",
            "network.lease_s=30",
        ],
    );
    // This run's vehicle 5 (other tests run lab-5 at the same time): the run id names the
    // launcher's pid.
    let run_id = format!("-{}-", run.id());
    let vehicle = wait_for_process(&["vehicle", "--id", "5"], Some(&run_id));
    // Vehicle 5 enters at 5.4 s of the run, which starts within a few seconds of its process:
    // frozen from 4 s to 14 s after it appeared, it is silent when its robot enters.
    std::thread::sleep(Duration::from_secs(4));
    // SAFETY: kill(2) on a process this test's run started.
    unsafe {
        libc::kill(vehicle, libc::SIGSTOP);
    }
    std::thread::sleep(Duration::from_secs(10));
    // SAFETY: as above.
    unsafe {
        libc::kill(vehicle, libc::SIGCONT);
    }
    let status = wait(run, Duration::from_secs(90));
    let summary = stop_fake(fake, &dir);
    assert!(status.success(), "run: {status}");
    let f = one_robot_fault(&report(&out), &summary[0], "robot_watchdog");
    assert!(f["detail"].as_str().unwrap().contains("no command"), "{f}");
}

#[test]
fn a_killed_bridge_leaves_the_robot_to_its_own_timeout() {
    let Lab5 {
        dir,
        file,
        scenario,
        fake,
        out,
    } = lab5("robots-kill", "ros2dds", &[], &[]);
    let run = start_run(&scenario, &out, &["--robots", file.to_str().unwrap()]);
    // Wait until the robot drives (its run-up starts at 2.2 s of the run), then SIGKILL the
    // bridge: nothing of it runs again, no last stop is sent.
    let bridge = wait_for_process(&["robots", file.to_str().unwrap()], None);
    std::thread::sleep(Duration::from_secs(5));
    // SAFETY: kill(2) on a process this test's run started.
    unsafe {
        libc::kill(bridge, libc::SIGKILL);
    }
    // The robot's driver stops it after its own 0.5 s timeout.
    std::thread::sleep(Duration::from_secs(2));
    let summary = stop_fake(fake, &dir);
    let robot = &summary[0];
    assert!(
        robot["v_max"].as_f64().unwrap() > 0.3,
        "it never drove: {robot}"
    );
    // Its last command asked it to move: only its own timeout stopped it.
    assert!(
        robot["last_command_speed"].as_f64().unwrap() > 0.1,
        "{robot}"
    );
    assert!(robot["timed_out"].as_bool().unwrap(), "{robot}");
    assert_eq!(robot["v"].as_f64().unwrap(), 0.0, "{robot}");
    // The run cannot finish without its robot plant: it ends at once with what it measured.
    let status = wait(run, Duration::from_secs(30));
    assert_eq!(
        status.code(),
        Some(crate::support::INTERRUPTED),
        "an interrupted run says so: {status}"
    );
    let r = report(&out);
    assert_eq!(r["interrupted"], true);
}

/// Waits (at most 60 s) for [`process_with`] to find its process.
fn wait_for_process(words: &[&str], part: Option<&str>) -> i32 {
    let t0 = Instant::now();
    loop {
        if let Some(pid) = process_with(words, part) {
            return pid;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "no process with {words:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A process whose arguments include every one of `words`, and one containing `part` if given.
fn process_with(words: &[&str], part: Option<&str>) -> Option<i32> {
    for entry in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmdline
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if words.iter().all(|w| args.iter().any(|a| a == w))
            && part.is_none_or(|p| args.iter().any(|a| a.contains(p)))
        {
            return Some(pid);
        }
    }
    None
}

/// `run --external-plant IDS`: the launcher leaves those vehicles to a plant it does not start,
/// prints the command line that joins it, and takes its figures over Zenoh. Started from that
/// very line (a simulated plant here, as a hand-written bridge would be), the lockstep run is
/// the simulator's, bit for bit.
#[test]
fn an_outside_plant_joins_a_normal_run_from_the_printed_command_line() {
    use std::io::{BufRead, BufReader};
    let dir = temp_dir("robots-external");
    let out = dir.join("run");
    let mut run = crate::support::run_command(
        &scenario_path("lab-5-robots.toml"),
        &out,
        &["--external-plant", "3", "--timeout", "60"],
    )
    .stderr(Stdio::piped())
    .spawn()
    .expect("start mergebed run");
    let stderr = BufReader::new(run.stderr.take().unwrap());
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in stderr.lines().map_while(Result::ok) {
            eprintln!("{line}");
            let _ = tx.send(line);
        }
    });
    let t0 = Instant::now();
    let printed = loop {
        let line = rx
            .recv_timeout(Duration::from_secs(30).saturating_sub(t0.elapsed()))
            .expect("the launcher prints how to start the outside plant");
        if let Some(rest) = line.trim().strip_prefix("mergebed plant ") {
            break rest.to_string();
        }
    };
    assert!(
        printed.contains("--id 1 ") && printed.contains("--vehicles 3"),
        "{printed}"
    );
    assert!(!printed.contains("--figures"), "{printed}");
    let mut plant = Command::new(mergebed_bin())
        .arg("plant")
        .args(printed.split_whitespace())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let status = wait(run, Duration::from_secs(90));
    let plant_status = plant.wait().unwrap();
    assert!(
        status.success() && plant_status.success(),
        "{status} / {plant_status}"
    );
    assert_eq!(
        crate::support::comparable(report(&out)),
        crate::support::comparable(crate::support::sim_report(
            "lab-5-robots.toml",
            mergebed_protocol::Mode::Event
        ))
    );
}

/// The live view draws the robot where its motion capture sees it: `/scene` carries a
/// `robot/3` entity once the robot has poses.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_live_scene_shows_the_robot_on_the_track() {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let Lab5 {
        dir,
        file,
        scenario,
        fake,
        out,
    } = lab5("robots-live", "ros2dds", &[], &[]);
    let addr = format!("127.0.0.1:{}", crate::support::free_port());
    let run = start_run(
        &scenario,
        &out,
        &[
            "--robots",
            file.to_str().unwrap(),
            "--foxglove",
            &addr,
            "--no-record",
        ],
    );
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    let mut ws = crate::support::foxglove_client(&addr, deadline).await;
    let mut seen = false;
    while !seen {
        let frame = match tokio::time::timeout_at(deadline, ws.next()).await {
            Ok(Some(Ok(f))) => f,
            other => panic!("no robot in the scene before the stream ended: {other:?}"),
        };
        match frame {
            Message::Text(t) => {
                let v: Value = serde_json::from_str(t.as_str()).unwrap();
                if v["op"] != "advertise" {
                    continue;
                }
                let scene: Vec<Value> = v["channels"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .filter(|c| c["topic"] == "/scene")
                    .map(|c| serde_json::json!({"id": 1, "channelId": c["id"]}))
                    .collect();
                if !scene.is_empty() {
                    let op = serde_json::json!({"op": "subscribe", "subscriptions": scene});
                    ws.send(Message::Text(op.to_string().into())).await.unwrap();
                }
            }
            // A SceneUpdate in protobuf: the entity's id and label are plain strings in it.
            Message::Binary(b) => {
                let has = |needle: &[u8]| b.windows(needle.len()).any(|w| w == needle);
                seen = has(b"robot/3") && has(b"robot 3 (");
            }
            _ => {}
        }
    }
    drop(ws);
    let status = tokio::task::spawn_blocking(move || wait(run, Duration::from_secs(90)))
        .await
        .unwrap();
    stop_fake(fake, &dir);
    assert!(status.success(), "{status}");
}

/// The run stopped before its end (here by the launcher's `--timeout`, which sends every process
/// SIGTERM, as Ctrl-C does): the bridge stops its robot with a last zero-velocity command, and
/// the report says so with a `robot_estop` fault and the partial figures.
#[test]
fn a_run_stopped_early_stops_the_robot_and_says_so() {
    let Lab5 {
        dir,
        file,
        scenario,
        fake,
        out,
    } = lab5("robots-sigterm", "ros2dds", &[], &[]);
    // Robot 3 runs up from 1.7 s and is in the zone from 3 s: stopped at about 5 s.
    let run = start_run(
        &scenario,
        &out,
        &["--robots", file.to_str().unwrap(), "--timeout", "6"],
    );
    let status = wait(run, Duration::from_secs(60));
    // The robot brakes through its drive's lag: at rest well within a second.
    std::thread::sleep(Duration::from_millis(1500));
    let summary = stop_fake(fake, &dir);
    assert_eq!(
        status.code(),
        Some(crate::support::INTERRUPTED),
        "an interrupted run says so: {status}"
    );
    let r = report(&out);
    assert_eq!(r["interrupted"], true);
    assert_schema(&r);
    let faults = r["faults"].as_array().unwrap();
    assert!(
        faults
            .iter()
            .any(|f| f["kind"] == "robot_estop" && f["vehicle"] == 3),
        "{faults:?}"
    );
    let robot = &summary[0];
    assert!(
        robot["v_max"].as_f64().unwrap() > 0.3,
        "it never drove: {robot}"
    );
    assert_eq!(
        robot["last_command_speed"].as_f64().unwrap(),
        0.0,
        "{robot}"
    );
    assert_eq!(robot["v"].as_f64().unwrap(), 0.0, "{robot}");
}

/// A run whose robot's command topic has no subscriber on the robots' network is refused
/// within the robots file's start_timeout, with the topic named and what to check. The fake
/// robot plays limo3 on `/limo3/cmd_vel`; the run's file sends on `/limo3/cmd_vel_nobody`.
#[test]
fn a_robot_without_a_command_subscriber_is_refused_with_its_topic() {
    let Lab5 {
        dir,
        file: _,
        scenario,
        fake,
        out,
    } = lab5("robots-unrouted", "ros2dds", &[], &[]);
    let theirs = std::fs::read_to_string(dir.join("robots.toml")).unwrap();
    let mine = theirs
        .replacen("topic = \"cmd_vel\"", "topic = \"cmd_vel_nobody\"", 1)
        .replacen(
            "estop = \"/estop\"",
            "estop = \"/estop\"\nstart_timeout = 4.0",
            1,
        );
    assert_ne!(mine, theirs);
    let file = dir.join("robots-unrouted.toml");
    std::fs::write(&file, mine).unwrap();
    let log = dir.join("run.stderr");
    let t0 = Instant::now();
    let run = crate::support::run_command(&scenario, &out, &["--robots", file.to_str().unwrap()])
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("start mergebed run");
    let status = wait(run, Duration::from_secs(60));
    let took = t0.elapsed();
    let summary = stop_fake(fake, &dir);
    assert!(
        !status.success(),
        "a run with no command subscriber starts: {status}"
    );
    let err = std::fs::read_to_string(&log).unwrap();
    assert!(
        err.contains("no subscriber of robot limo3's command topic /limo3/cmd_vel_nobody (Zenoh key limo3/cmd_vel_nobody)")
            && err.contains("within 4 s: is the robot's driver running?"),
        "{err}"
    );
    // Not at its start is not the reason: the fake robot is where it must wait.
    assert!(!err.contains("robots not at their start"), "{err}");
    assert!(took < Duration::from_secs(40), "refused after {took:?}");
    // Nothing drove the robot.
    assert_eq!(summary[0]["commands"], 0, "{}", summary[0]);
}
