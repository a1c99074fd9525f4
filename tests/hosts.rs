//! Runs spread over machines: `mergebed host` agents and `mergebed run --hosts`, with two
//! "machines" made of network namespaces joined by a veth pair (the tests run as root; if the
//! namespaces cannot be made, they fail saying so), and `mergebed collect`. Real processes,
//! real sockets; every wait bounded.

mod support;
use mergebed::net::host::{HostReply, HostRequest, Process, SpawnRequest, HOST_PROTOCOL};
use mergebed_protocol::keys::HostKeys;
use mergebed_protocol::{Clock, Mode};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use support::{
    comparable, endpoint, free_port, leftovers, load, mergebed_bin, report, scenario_path,
    sim_report, temp_dir, test_router, text, wait,
};

/// Runs `ip ARGS`; the error names the command and what it printed.
fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("cannot run `ip {}`: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "`ip {}` failed: {}",
            args.join(" "),
            text(&out.stderr).trim()
        ))
    }
}

/// Two "machines": network namespaces A and B, joined by a veth pair, with 10.231.N.1 in A and
/// 10.231.N.2 in B (addresses only inside them). Every process left in them is killed and both
/// are deleted on drop, also when the test panics.
struct TwoHosts {
    a: String,
    b: String,
    dev_b: String,
    addr_a: String,
}

impl TwoHosts {
    fn new(tag: &str, subnet: u8) -> TwoHosts {
        let pid = std::process::id() % 100_000;
        let hosts = TwoHosts {
            a: format!("mergebed-{tag}-{pid}-a"),
            b: format!("mergebed-{tag}-{pid}-b"),
            dev_b: format!("mb{tag}{pid}b"),
            addr_a: format!("10.231.{subnet}.1"),
        };
        let dev_a = format!("mb{tag}{pid}a");
        let addr_b = format!("10.231.{subnet}.2");
        let (a, b) = (hosts.a.as_str(), hosts.b.as_str());
        let steps: Vec<Vec<&str>> = vec![
            vec!["netns", "add", a],
            vec!["netns", "add", b],
            vec![
                "link",
                "add",
                &dev_a,
                "netns",
                a,
                "type",
                "veth",
                "peer",
                "name",
                &hosts.dev_b,
                "netns",
                b,
            ],
        ];
        let addr_a = format!("{}/24", hosts.addr_a);
        let addr_b = format!("{addr_b}/24");
        let more: Vec<Vec<&str>> = vec![
            vec!["-n", a, "addr", "add", &addr_a, "dev", &dev_a],
            vec!["-n", b, "addr", "add", &addr_b, "dev", &hosts.dev_b],
            vec!["-n", a, "link", "set", &dev_a, "up"],
            vec!["-n", b, "link", "set", &hosts.dev_b, "up"],
            vec!["-n", a, "link", "set", "lo", "up"],
            vec!["-n", b, "link", "set", "lo", "up"],
        ];
        for step in steps.iter().chain(&more) {
            if let Err(e) = ip(step) {
                panic!(
                    "cannot make the two network namespaces this test needs (it must run as root \
                     with `ip netns` available): {e}"
                );
            }
        }
        hosts
    }

    /// `mergebed ARGS` inside namespace `ns` (`ip netns exec` execs it: the child's pid is the
    /// mergebed process's).
    fn mergebed(&self, ns: &str, args: &[&str]) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", ns])
            .arg(mergebed_bin())
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null());
        c
    }

    /// The processes in namespace `ns`.
    fn pids(ns: &str) -> Vec<u32> {
        let out = Command::new("ip")
            .args(["netns", "pids", ns])
            .output()
            .expect("ip netns pids");
        text(&out.stdout)
            .split_whitespace()
            .filter_map(|p| p.parse().ok())
            .collect()
    }

    /// Waits (at most `limit`) until the processes of `ns` are exactly `keep`; what is there.
    fn settle(ns: &str, keep: &[u32], limit: Duration) -> Vec<u32> {
        let t0 = Instant::now();
        loop {
            let mut now = Self::pids(ns);
            now.retain(|p| !keep.contains(p));
            if now.is_empty() || t0.elapsed() > limit {
                return now;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for TwoHosts {
    fn drop(&mut self) {
        for ns in [&self.a, &self.b] {
            for pid in Self::pids(ns) {
                let _ = Command::new("kill").args(["-9", &pid.to_string()]).status();
            }
            let _ = ip(&["netns", "del", ns]);
        }
    }
}

/// The command line of process `pid` (empty once it is gone).
fn cmdline(pid: u32) -> String {
    std::fs::read(format!("/proc/{pid}/cmdline"))
        .map(|b| text(&b).replace('\0', " "))
        .unwrap_or_default()
}

/// A child's stderr, read line by line on a thread, kept for the test.
#[derive(Clone, Default)]
struct Lines(Arc<Mutex<Vec<String>>>);

impl Lines {
    fn of(child: &mut Child) -> Lines {
        let lines = Lines::default();
        let sink = lines.0.clone();
        let err = child.stderr.take().expect("stderr piped");
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                eprintln!("  | {line}");
                sink.lock().unwrap().push(line);
            }
        });
        lines
    }

    fn all(&self) -> String {
        self.0.lock().unwrap().join("\n")
    }

    /// Waits (at most `limit`) for a line containing `needle`.
    fn wait_for(&self, needle: &str, limit: Duration) {
        let t0 = Instant::now();
        while !self.all().contains(needle) {
            assert!(
                t0.elapsed() < limit,
                "no line with `{needle}` within {limit:?}; got:\n{}",
                self.all()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// Sends SIGTERM to `child` and waits (bounded) for it; its exit status.
fn terminate(child: Child, limit: Duration) -> std::process::ExitStatus {
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    wait(child, limit)
}

#[test]
fn a_lockstep_run_over_two_hosts_equals_sim_in_both_modes() {
    let net = TwoHosts::new("ls", 1);
    let dir = temp_dir("hosts-lockstep");
    let listen = format!("tcp/{}:7447", net.addr_a);
    let work = dir.join("work");
    let mut agent = net
        .mergebed(
            &net.b,
            &[
                "host",
                "--connect",
                &listen,
                "--name",
                "b",
                "--work",
                work.to_str().unwrap(),
            ],
        )
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the agent in B");
    let agent_log = Lines::of(&mut agent);
    let out = dir.join("run");
    let t0 = Instant::now();
    let run = net
        .mergebed(
            &net.a,
            &[
                "run",
                scenario_path("lab-5-robots.toml").to_str().unwrap(),
                "--mode",
                "both",
                "--listen",
                &listen,
                "--hosts",
                "b",
                "--out",
                out.to_str().unwrap(),
            ],
        )
        .spawn()
        .expect("start the launcher in A");
    assert!(wait(run, Duration::from_secs(60)).success());
    eprintln!(
        "run --hosts b, both modes: {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    for (mode, name) in [(Mode::Event, "event"), (Mode::Time, "time")] {
        let got = report(&out.join(name));
        assert_eq!(got["clock"], "lockstep");
        assert_eq!(
            comparable(got),
            comparable(sim_report("lab-5-robots.toml", mode)),
            "{name}"
        );
        for v in 1..=5 {
            assert!(out
                .join(name)
                .join(format!("figures/vehicle-{v}.json"))
                .exists());
        }
    }
    // The recording holds every process, those of B too (their agent sent them back), and
    // replays to the same decisions.
    let replay = Command::new(mergebed_bin())
        .arg("replay")
        .arg(out.join("event/run.mcap"))
        .output()
        .unwrap();
    let said = text(&replay.stdout);
    assert!(replay.status.success(), "{said}");
    assert!(said.contains("no difference in 7 member(s)"), "{said}");
    assert!(said.contains("vehicle 5:"), "{said}");
    // The vehicles ran in B, under the agent, one run after the other.
    let log = agent_log.all();
    assert_eq!(
        log.matches("started vehicle 1, vehicle 2, vehicle 3, vehicle 4, vehicle 5")
            .count(),
        2,
        "{log}"
    );
    assert!(TwoHosts::settle(&net.a, &[], Duration::from_secs(10)).is_empty());
    let agent_pid = agent.id();
    assert!(TwoHosts::settle(&net.b, &[agent_pid], Duration::from_secs(10)).is_empty());
    assert!(terminate(agent, Duration::from_secs(15)).success());
    let left = TwoHosts::settle(&net.b, &[], Duration::from_secs(10));
    assert!(left.is_empty(), "left in B: {left:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cut_link_is_detected_within_the_lease_and_the_run_still_ends_cleanly() {
    use mergebed_protocol::wire::{decode, Message};
    let net = TwoHosts::new("ct", 2);
    let dir = temp_dir("hosts-cut");
    let listen = format!("tcp/{}:7447", net.addr_a);
    // The test watches the run through a unix socket of the launcher's router: a file, so
    // reachable from outside the namespaces.
    let sock = dir.join("zenoh.sock");
    let watch = format!("unixsock-stream/{}", sock.display());
    let work = dir.join("work");
    let mut agent = net
        .mergebed(
            &net.b,
            &[
                "host",
                "--connect",
                &listen,
                "--name",
                "b",
                "--work",
                work.to_str().unwrap(),
            ],
        )
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the agent in B");
    let agent_log = Lines::of(&mut agent);
    agent_log.wait_for("host b: joining", Duration::from_secs(30));
    let out = dir.join("run");
    let run = net
        .mergebed(
            &net.a,
            &[
                "run",
                scenario_path("lab-5-robots.toml").to_str().unwrap(),
                "--clock",
                "realtime",
                "--listen",
                &listen,
                "--listen",
                &watch,
                "--hosts",
                "b",
                "--no-record",
                "--out",
                out.to_str().unwrap(),
            ],
        )
        .spawn()
        .expect("start the launcher in A");
    // The latest simulated time the plant published.
    let t_now: Arc<Mutex<f64>> = Arc::default();
    let t0 = Instant::now();
    while !sock.exists() {
        assert!(t0.elapsed() < Duration::from_secs(30), "no router socket");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut config = zenoh::Config::default();
    for (k, v) in [
        ("mode", r#""client""#.to_string()),
        ("connect/endpoints", format!(r#"["{watch}"]"#)),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
    ] {
        config.insert_json5(k, &v).unwrap();
    }
    let session = zenoh::open(config).await.unwrap();
    let sink = t_now.clone();
    let _sub = session
        .declare_subscriber("mergebed/*/measurement/*")
        .callback(move |s| {
            if let Ok(Message::Measurement(m)) = decode(&s.payload().to_bytes()) {
                let mut t = sink.lock().unwrap();
                *t = t.max(m.t);
            }
        })
        .await
        .unwrap();
    // When each vehicle's liveliness token went away, on the wall clock: what the coordinator
    // (a client of the same router) hears, measured without the run's own clocks, which the
    // router's stalls would stretch too.
    let gone: Arc<Mutex<Vec<(String, Instant)>>> = Arc::default();
    let gone_sink = gone.clone();
    let _tokens = session
        .liveliness()
        .declare_subscriber("mergebed/*/alive/vehicle/*")
        .callback(move |s| {
            if s.kind() == zenoh::sample::SampleKind::Delete {
                let key = s.key_expr().as_str().to_string();
                gone_sink.lock().unwrap().push((key, Instant::now()));
            }
        })
        .await
        .unwrap();
    // Mid-run (the lab run takes about 13 s): cut B off for 2 s.
    let t0 = Instant::now();
    while *t_now.lock().unwrap() < 4.0 {
        assert!(
            t0.elapsed() < Duration::from_secs(40),
            "the run did not reach t = 4 s"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    ip(&["-n", &net.b, "link", "set", &net.dev_b, "down"]).unwrap();
    let wall_cut = Instant::now();
    let t_cut = *t_now.lock().unwrap();
    // The cut itself (not a wait for a condition): two leases long.
    tokio::time::sleep(Duration::from_secs(2)).await;
    ip(&["-n", &net.b, "link", "set", &net.dev_b, "up"]).unwrap();
    let status = tokio::task::spawn_blocking(move || wait(run, Duration::from_secs(60)))
        .await
        .unwrap();
    session.close().await.unwrap();
    assert!(status.success(), "the run ends by itself");
    let r = report(&out);
    assert_eq!(r["interrupted"], false);
    // The vehicles still in the run at the cut were behind it. The router hears nothing from
    // them after the cut, so each lease (1 s, the default `network.lease_s`) runs out at most
    // 1 s after the cut: that is the bound. The slack is for scheduling on a loaded machine;
    // measured 0.75 to 1.00 s (30 vehicles, 6 runs). Before the TCP linger fix
    // (.cargo/config.toml) some came at 2.05 s, when the link came back: the router's receive
    // threads were blocked in close() on the first dead links.
    const DETECTED_WITHIN_S: f64 = 1.0 + 0.25;
    let faults = r["faults"].as_array().unwrap();
    assert!(!faults.is_empty(), "no fault reported: {}", r["faults"]);
    let gone = gone.lock().unwrap().clone();
    for f in faults {
        assert_eq!(f["kind"], "vehicle_lost", "{f}");
        let v = f["vehicle"].as_u64().unwrap();
        // On the wall clock, as the coordinator's router saw the token go.
        let token = format!("/alive/vehicle/{v}");
        let (_, at) = gone
            .iter()
            .find(|(key, _)| key.ends_with(&token))
            .unwrap_or_else(|| panic!("vehicle {v} is reported lost but its token never went"));
        let wall = at.saturating_duration_since(wall_cut).as_secs_f64();
        // In the run's time, as the report says.
        let after = f["detected_t"].as_f64().unwrap() - t_cut;
        eprintln!("vehicle {v} lost {wall:.2} s after the cut (wall clock), {after:.2} s in the run's time at t = {t_cut:.2}");
        for d in [wall, after] {
            assert!(
                (0.0..=DETECTED_WITHIN_S).contains(&d),
                "vehicle {v} detected {d:.2} s after the cut (wall {wall:.2} s, run {after:.2} s): {f}"
            );
        }
    }
    let lost: Vec<u64> = faults
        .iter()
        .map(|f| f["vehicle"].as_u64().unwrap())
        .collect();
    assert_eq!(
        r["lost_vehicles"].as_array().unwrap().len(),
        lost.len(),
        "{}",
        r["lost_vehicles"]
    );
    let summary = std::fs::read_to_string(out.join("summary.md")).unwrap();
    for v in &lost {
        assert!(
            summary.contains(&format!("- vehicle {v} lost at")),
            "{summary}"
        );
    }
    // The agent stopped them when the launcher went away, and brought their figures back
    // once the link was up again.
    assert!(
        agent_log.all().contains("its launcher went away"),
        "{}",
        agent_log.all()
    );
    for v in &lost {
        assert!(
            out.join(format!("figures/vehicle-{v}.json")).exists(),
            "vehicle {v}"
        );
    }
    // Nothing left behind: A is empty, B holds only the agent, then nothing.
    let left = TwoHosts::settle(&net.a, &[], Duration::from_secs(10));
    assert!(
        left.is_empty(),
        "left in A: {:?}",
        left.iter().map(|p| cmdline(*p)).collect::<Vec<_>>()
    );
    let agent_pid = agent.id();
    let left = TwoHosts::settle(&net.b, &[agent_pid], Duration::from_secs(10));
    assert!(
        left.is_empty(),
        "left in B: {:?}",
        left.iter().map(|p| cmdline(*p)).collect::<Vec<_>>()
    );
    assert!(terminate(agent, Duration::from_secs(15)).success());
    assert!(TwoHosts::settle(&net.b, &[], Duration::from_secs(10)).is_empty());
}

/// Sends `payload` to host `name`'s request key; its reply.
async fn ask(session: &zenoh::Session, name: &str, payload: Vec<u8>) -> HostReply {
    let replies = session
        .get(HostKeys::new(name).request())
        .payload(payload)
        .timeout(Duration::from_secs(5))
        .await
        .unwrap();
    let reply = replies.recv_async().await.expect("a reply");
    serde_json::from_slice(&reply.result().expect("an ok reply").payload().to_bytes()).unwrap()
}

fn refused(reply: HostReply) -> String {
    match reply {
        HostReply::Refused { reason } => reason,
        other => panic!("expected a refusal, got {other:?}"),
    }
}

fn spawn_request(run_id: &str, processes: Vec<Process>) -> SpawnRequest {
    let s = load("lab-5-robots.toml");
    SpawnRequest {
        protocol: HOST_PROTOCOL,
        wire_protocol: mergebed_protocol::wire::PROTOCOL_VERSION,
        run_id: run_id.into(),
        scenario: s.to_toml(),
        scenario_hash: s.hash(),
        mode: Mode::Event,
        clock: Clock::Realtime,
        speed: 1.0,
        plants: 1,
        processes,
        monitor: false,
        record: false,
    }
}

/// The agent's children (processes whose parent it is).
fn children_of(pid: u32) -> Vec<String> {
    let out = Command::new("pgrep")
        .args(["-P", &pid.to_string()])
        .output()
        .unwrap();
    text(&out.stdout)
        .split_whitespace()
        .map(String::from)
        .collect()
}

/// An agent named `name` on loopback (joining the router on `port`, working in `dir/work`),
/// once it says it is ready, with its log.
fn start_agent(port: u16, dir: &Path, name: &str) -> (Child, Lines) {
    let mut agent = Command::new(mergebed_bin())
        .args([
            "host",
            "--connect",
            &endpoint(port),
            "--name",
            name,
            "--work",
        ])
        .arg(dir.join("work"))
        .stdin(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let log = Lines::of(&mut agent);
    log.wait_for(&format!("host {name}: ready"), Duration::from_secs(30));
    (agent, log)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_refuses_bad_requests_and_a_second_launcher() {
    let (session, port) = test_router().await;
    let dir = temp_dir("hosts-refuse");
    let name = format!("refuse-{}", std::process::id());
    let needle = dir.display().to_string();
    let (agent, log) = start_agent(port, &dir, &name);
    let agent_pid = agent.id();

    // Malformed: not JSON, an unknown role, a field that is no part of a request, a vehicle
    // the scenario lacks, a scenario that does not parse, a run id that is no key chunk.
    let reason = refused(ask(&session, &name, b"rm -rf /".to_vec()).await);
    assert!(reason.starts_with("malformed request"), "{reason}");
    let reason = refused(ask(&session, &name, br#"{"exec": {"run_id": "r"}}"#.to_vec()).await);
    assert!(reason.contains("unknown variant `exec`"), "{reason}");
    let mut v = serde_json::to_value(HostRequest::Spawn(spawn_request("r", vec![]))).unwrap();
    v["spawn"]["processes"] = serde_json::json!([{"role": "robot", "id": 1}]);
    let reason = refused(ask(&session, &name, serde_json::to_vec(&v).unwrap()).await);
    assert!(reason.contains("unknown variant `robot`"), "{reason}");
    v["spawn"]["processes"] = serde_json::json!([{"role": "vehicle", "id": 1}]);
    v["spawn"]["command"] = serde_json::json!("sh -c 'touch /tmp/owned'");
    let reason = refused(ask(&session, &name, serde_json::to_vec(&v).unwrap()).await);
    assert!(reason.contains("unknown field `command`"), "{reason}");
    let bad = [
        (
            spawn_request("r", vec![Process::Vehicle { id: 42 }]),
            "vehicle 42",
        ),
        (
            SpawnRequest {
                scenario: "[road\nlength = ".into(),
                ..spawn_request("r", vec![Process::Vehicle { id: 1 }])
            },
            "the scenario",
        ),
        (
            spawn_request("a/b", vec![Process::Vehicle { id: 1 }]),
            "run id",
        ),
        // Valid, but no launcher of that run is alive.
        (
            spawn_request("nobody", vec![Process::Vehicle { id: 1 }]),
            "no launcher",
        ),
    ];
    for (req, what) in bad {
        let payload = serde_json::to_vec(&HostRequest::Spawn(req)).unwrap();
        let reason = refused(ask(&session, &name, payload).await);
        assert!(reason.contains(what), "{what}: {reason}");
    }
    assert!(
        children_of(agent_pid).is_empty(),
        "a refused request started something"
    );

    // A first launcher takes the agent (realtime, ~13 s of run).
    let first_out = dir.join("first");
    let mut first = Command::new(mergebed_bin())
        .args(["run"])
        .arg(scenario_path("lab-5-robots.toml"))
        .args([
            "--clock",
            "realtime",
            "--connect",
            &endpoint(port),
            "--hosts",
            &name,
        ])
        .args(["--no-record", "--out"])
        .arg(&first_out)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let first_log = Lines::of(&mut first);
    log.wait_for("started vehicle 1", Duration::from_secs(30));
    let all = log.all();
    let run_id = all
        .lines()
        .find_map(|l| {
            l.split("run ")
                .nth(1)
                .filter(|_| l.contains("started vehicle 1"))
        })
        .and_then(|rest| rest.split_whitespace().next())
        .unwrap()
        .to_string();

    // Another run cannot take it over, nor stop it.
    let intruder = spawn_request("intruder", vec![Process::Vehicle { id: 1 }]);
    let reason = refused(
        ask(
            &session,
            &name,
            serde_json::to_vec(&HostRequest::Spawn(intruder)).unwrap(),
        )
        .await,
    );
    assert!(
        reason.contains("busy") && reason.contains(&run_id),
        "{reason}"
    );
    let stop = HostRequest::Stop {
        run_id: "intruder".into(),
    };
    let reason = refused(ask(&session, &name, serde_json::to_vec(&stop).unwrap()).await);
    assert!(reason.contains("another run is refused"), "{reason}");
    // Nor can a second real launcher: it fails, naming the host and why, and starts nothing.
    let second = Command::new(mergebed_bin())
        .args(["run"])
        .arg(scenario_path("lab-2-robots.toml"))
        .args([
            "--clock",
            "realtime",
            "--connect",
            &endpoint(port),
            "--hosts",
            &name,
        ])
        .args(["--no-record", "--out"])
        .arg(dir.join("second"))
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert_eq!(second.status.code(), Some(2));
    let err = text(&second.stderr);
    assert!(
        err.contains(&format!("host {name} refused the run")) && err.contains("busy"),
        "{err}"
    );
    // The first run is untouched: Ctrl-C on its launcher stops it, here and on the host.
    let status = match ask(
        &session,
        &name,
        serde_json::to_vec(&HostRequest::Status {
            run_id: run_id.clone(),
        })
        .unwrap(),
    )
    .await
    {
        HostReply::Status { running, .. } => running,
        other => panic!("{other:?}"),
    };
    assert_eq!(status.len(), 5, "{status:?}");
    let _ = Command::new("kill")
        .args(["-INT", &first.id().to_string()])
        .status();
    let code = tokio::task::spawn_blocking(move || wait(first, Duration::from_secs(40)))
        .await
        .unwrap();
    assert!(!code.success(), "an interrupted run exits non-zero");
    assert_eq!(
        report(&first_out)["interrupted"],
        true,
        "{}",
        first_log.all()
    );
    assert!(log.all().contains("its launcher asked"), "{}", log.all());
    let t0 = Instant::now();
    while !children_of(agent_pid).is_empty() && t0.elapsed() < Duration::from_secs(10) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(children_of(agent_pid).is_empty());
    // The exits are kept for the launcher after the run.
    match ask(
        &session,
        &name,
        serde_json::to_vec(&HostRequest::Status { run_id }).unwrap(),
    )
    .await
    {
        HostReply::Status { exits, running, .. } => {
            assert!(running.is_empty());
            assert_eq!(exits.len(), 5);
            assert!(exits
                .iter()
                .all(|e| e.stopped.is_some() && e.figures.len() == 1));
        }
        other => panic!("{other:?}"),
    }
    assert!(terminate(agent, Duration::from_secs(15)).success());
    let left = leftovers(&needle);
    assert!(left.is_empty(), "left behind: {left:?}");
    session.close().await.unwrap();
}

/// Spawns `mergebed ARGS` with stdout discarded and stderr piped.
fn start(args: &[&str], extra: &[&Path]) -> Child {
    Command::new(mergebed_bin())
        .args(args)
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

#[test]
fn collect_assembles_a_hand_started_run_over_zenoh() {
    let dir = temp_dir("hosts-collect");
    let port = free_port();
    let scenario = scenario_path("lab-2-robots.toml");
    let s = scenario.to_str().unwrap();
    let run_id = format!("collect-{}", std::process::id());
    let role = |role: &str| -> Vec<String> {
        vec![
            role.into(),
            "--run-id".into(),
            run_id.clone(),
            "--scenario".into(),
            s.into(),
        ]
    };
    let with = |mut v: Vec<String>, more: &[&str]| -> Vec<String> {
        v.extend(more.iter().map(|x| x.to_string()));
        v
    };
    let spawn = |v: Vec<String>| {
        let args: Vec<&str> = v.iter().map(String::as_str).collect();
        start(&args, &[])
    };
    // collect is the router: it outlives the run, so nothing the processes publish at their
    // end is lost with a router that exits with them.
    let out: PathBuf = dir.join("run");
    let mut collect = start(
        &[
            "collect",
            "--run-id",
            &run_id,
            "--scenario",
            s,
            "--timeout",
            "60",
            "--listen",
            &endpoint(port),
            "--out",
        ],
        &[&out],
    );
    let log = Lines::of(&mut collect);
    log.wait_for("listening for its figures", Duration::from_secs(30));
    let connect = ["--connect", &endpoint(port)];
    let coordinator = spawn(with(role("coordinator"), &connect));
    let plant = spawn(with(role("plant"), &connect));
    let v1 = spawn(with(with(role("vehicle"), &["--id", "1"]), &connect));
    let v2 = spawn(with(with(role("vehicle"), &["--id", "2"]), &connect));
    for c in [coordinator, plant, v1, v2] {
        assert!(wait(c, Duration::from_secs(60)).success());
    }
    assert!(
        wait(collect, Duration::from_secs(30)).success(),
        "{}",
        log.all()
    );
    assert_eq!(
        comparable(report(&out)),
        comparable(sim_report("lab-2-robots.toml", Mode::Event))
    );
    for f in ["coordinator-0", "plant-0", "vehicle-1", "vehicle-2"] {
        assert!(out.join(format!("figures/{f}.json")).exists(), "{f}");
    }

    // No run of that id: a clear error after the timeout, naming the run.
    let none = Command::new(mergebed_bin())
        .args(["collect", "--run-id", "nothing-here", "--scenario", s])
        .args([
            "--timeout",
            "1",
            "--listen",
            &endpoint(free_port()),
            "--out",
        ])
        .arg(dir.join("none"))
        .output()
        .unwrap();
    assert_eq!(none.status.code(), Some(2));
    assert!(
        text(&none.stderr).contains("no figures of run nothing-here's coordinator"),
        "{}",
        text(&none.stderr)
    );
}

#[test]
fn run_hosts_names_the_agents_that_never_came() {
    let dir = temp_dir("hosts-missing");
    let out = Command::new(mergebed_bin())
        .args(["run"])
        .arg(scenario_path("lab-2-robots.toml"))
        .args(["--listen", &endpoint(free_port()), "--hosts", "b,c"])
        .args(["--hosts-timeout", "1", "--no-record", "--out"])
        .arg(dir.join("out"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = text(&out.stderr);
    assert!(err.contains("no agent of b, c joined within 1 s"), "{err}");
    // Bad hosts and placements are refused before anything starts.
    for (hosts, place, what) in [
        ("b,c", "vehicle-9=b", "vehicle-9"),
        ("b,c", "plant=z", "host `z`"),
        ("b,c", "plant=b,plant-0=b", "placed twice"),
        ("b,b", "plant=b", "listed twice"),
        ("b,local", "plant=b", "`local` is taken"),
    ] {
        let out = Command::new(mergebed_bin())
            .args(["run"])
            .arg(scenario_path("lab-2-robots.toml"))
            .args(["--listen", &endpoint(free_port()), "--hosts", hosts])
            .args(["--place", place, "--no-record", "--out"])
            .arg(dir.join("bad"))
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{place}");
        assert!(
            text(&out.stderr).contains(what),
            "{hosts} {place}: {}",
            text(&out.stderr)
        );
        assert!(
            !dir.join("bad").exists(),
            "{hosts} {place}: wrote a run folder"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_launcher_killed_by_sigkill_has_its_hosts_stop_their_processes() {
    let (session, port) = test_router().await;
    let dir = temp_dir("hosts-sigkill");
    let name = format!("orphan-{}", std::process::id());
    let needle = dir.display().to_string();
    let (agent, log) = start_agent(port, &dir, &name);
    let mut run = Command::new(mergebed_bin())
        .args(["run"])
        .arg(scenario_path("lab-5-robots.toml"))
        .args([
            "--clock",
            "realtime",
            "--connect",
            &endpoint(port),
            "--hosts",
            &name,
        ])
        .args(["--no-record", "--out"])
        .arg(dir.join("run"))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    log.wait_for("started vehicle 1", Duration::from_secs(30));
    let agent_pid = agent.id();
    assert_eq!(children_of(agent_pid).len(), 5);
    run.kill().unwrap(); // SIGKILL: the launcher tells nobody.
    run.wait().unwrap();
    log.wait_for("its launcher went away", Duration::from_secs(10));
    let t0 = Instant::now();
    while !children_of(agent_pid).is_empty() && t0.elapsed() < Duration::from_secs(15) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(children_of(agent_pid).is_empty(), "{}", log.all());
    log.wait_for("is over", Duration::from_secs(5));
    assert!(terminate(agent, Duration::from_secs(15)).success());
    let left = leftovers(&needle);
    assert!(left.is_empty(), "left behind: {left:?}");
    session.close().await.unwrap();
}
