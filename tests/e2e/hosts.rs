//! Runs spread over machines: `mergebed host` agents and `mergebed run --hosts`, with two
//! "machines" made of network namespaces joined by a veth pair (the tests run as root; if the
//! namespaces cannot be made, they fail saying so), and `mergebed collect`. Real processes,
//! real sockets; every wait bounded.

use crate::support::{
    comparable, endpoint, error_code, free_port, leftovers, load, mergebed_bin, report,
    scenario_path, sim_report, temp_dir, test_router, text, wait,
};
use mergebed_protocol::host::{
    HostReply, HostRequest, Process, Refusal, SpawnRequest, HOST_PROTOCOL,
};
use mergebed_protocol::keys::HostKeys;
use mergebed_protocol::{Clock, Mode};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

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

/// What a cut test watches of a run from outside it: the latest simulated time the plant
/// measured, and when (wall clock) each vehicle's liveliness token went away.
#[derive(Clone, Default)]
struct Watched {
    t: Arc<Mutex<f64>>,
    gone: Arc<Mutex<Vec<(String, SystemTime)>>>,
}

impl Watched {
    fn saw_time(&self, t: f64) {
        let mut now = self.t.lock().unwrap();
        *now = now.max(t);
    }

    fn saw_gone(&self, key: String, at: SystemTime) {
        self.gone.lock().unwrap().push((key, at));
    }

    fn now(&self) -> f64 {
        *self.t.lock().unwrap()
    }
}

/// A zenoh session watching run `run` (`*`: any): measurements for the time, vehicle tokens for
/// the losses.
async fn watch(
    session: &zenoh::Session,
    run: &str,
    watched: &Watched,
) -> Vec<Box<dyn std::any::Any>> {
    use mergebed_protocol::wire::{decode, Message};
    let w = watched.clone();
    let sub = session
        .declare_subscriber(format!("mergebed/{run}/measurement/*"))
        .callback(move |s| {
            if let Ok(Message::Measurement(m)) = decode(&s.payload().to_bytes()) {
                w.saw_time(m.t);
            }
        })
        .await
        .unwrap();
    let w = watched.clone();
    let tokens = session
        .liveliness()
        .declare_subscriber(format!("mergebed/{run}/alive/vehicle/*"))
        .callback(move |s| {
            if s.kind() == zenoh::sample::SampleKind::Delete {
                w.saw_gone(s.key_expr().as_str().to_string(), SystemTime::now());
            }
        })
        .await
        .unwrap();
    vec![Box::new(sub), Box::new(tokens)]
}

/// Not a test: the watcher of a secure cut test, run inside namespace A (the only place the
/// run's TLS router can be reached) as its own process by [`watch_from_a`], with the run's
/// `monitor` certificate. It prints `t <s>` as the simulated time moves on and `gone <key> <unix
/// ns>` when a vehicle's token goes, for at most 120 s.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "a helper process of the secure cut test, started inside a network namespace"]
async fn watcher_inside_namespace_a() {
    let (Ok(connect), Ok(certs)) = (
        std::env::var("MERGEBED_WATCH_CONNECT"),
        std::env::var("MERGEBED_WATCH_CERTS"),
    ) else {
        return;
    };
    use mergebed_net::secure::{Identity, Secure};
    let monitor = Secure::load(Path::new(&certs), Identity::Monitor).unwrap();
    let net = mergebed_net::NetArgs {
        connect: vec![connect],
        ..Default::default()
    };
    let config = mergebed_net::session_config(&net, Some(&monitor), 1.0).unwrap();
    let session = zenoh::open(config).await.unwrap();
    let watched = Watched::default();
    let _subs = watch(&session, monitor.policy().run_id(), &watched).await;
    println!("watching");
    let (mut shown_t, mut shown_gone) = (0.0, 0);
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(120) {
        let t = watched.now();
        if t > shown_t {
            println!("t {t}");
            shown_t = t;
        }
        let gone = watched.gone.lock().unwrap().clone();
        for (key, at) in &gone[shown_gone..] {
            let ns = at
                .duration_since(SystemTime::UNIX_EPOCH)
                .unwrap()
                .as_nanos();
            println!("gone {key} {ns}");
        }
        shown_gone = gone.len();
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

/// Starts [`watcher_inside_namespace_a`] in namespace `ns` (this test binary, run again), and
/// feeds what it prints into `watched`.
fn watch_from_a(ns: &str, connect: &str, certs: &Path, watched: &Watched) -> Child {
    let mut child = Command::new("ip")
        .args(["netns", "exec", ns])
        .arg(std::env::current_exe().unwrap())
        .args([
            "--ignored",
            "--exact",
            "hosts::watcher_inside_namespace_a",
            "--nocapture",
        ])
        .env("MERGEBED_WATCH_CONNECT", connect)
        .env("MERGEBED_WATCH_CERTS", certs)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the watcher in A");
    let out = child.stdout.take().unwrap();
    let w = watched.clone();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            let words: Vec<&str> = line.split_whitespace().collect();
            match words.as_slice() {
                ["watching"] => {
                    let _ = ready_tx.send(());
                }
                ["t", t] => w.saw_time(t.parse().unwrap()),
                ["gone", key, ns] => w.saw_gone(
                    key.to_string(),
                    SystemTime::UNIX_EPOCH + Duration::from_nanos(ns.parse().unwrap()),
                ),
                // The helper's own test harness (and a panic's message, if it fails).
                _ => eprintln!("  watcher | {line}"),
            }
        }
    });
    ready_rx
        .recv_timeout(Duration::from_secs(30))
        .expect("the watcher in A did not join the run");
    child
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cut_link_is_detected_within_the_lease_and_the_run_still_ends_cleanly() {
    cut_link(false).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cut_link_is_detected_within_the_lease_in_a_secure_run_too() {
    cut_link(true).await;
}

/// Cuts host B off for 2 s in the middle of a realtime run of lab-5 with B's vehicles, and
/// checks that each vehicle behind the cut is reported lost within the lease, on the wall clock
/// and in the run's time, and that the run ends cleanly. `secure`: mutual TLS and the access
/// rules, with the agent and the watcher under their own identities.
async fn cut_link(secure: bool) {
    let net = TwoHosts::new(if secure { "cs" } else { "ct" }, if secure { 4 } else { 2 });
    let dir = temp_dir(if secure {
        "hosts-cut-secure"
    } else {
        "hosts-cut"
    });
    let run_id = format!("cut-{}", std::process::id());
    let set = secure.then(|| secure_set(&dir, &run_id, "lab-5-robots.toml", &net.addr_a));
    let proto = if secure { "tls" } else { "tcp" };
    let listen = format!("{proto}/{}:7447", net.addr_a);
    // Without TLS the test watches the run through a unix socket of the launcher's router: a
    // file, so reachable from outside the namespaces. A secure router speaks TLS only, so then
    // the watcher is a process in A with the run's monitor certificate.
    let sock = dir.join("zenoh.sock");
    let watch_ep = format!("unixsock-stream/{}", sock.display());
    let work = dir.join("work");
    let mut agent_args = vec![
        "host".to_string(),
        "--connect".into(),
        listen.clone(),
        "--name".into(),
        "b".into(),
        "--work".into(),
        work.display().to_string(),
    ];
    if let Some((_, b_certs)) = &set {
        agent_args.extend(["--secure".into(), b_certs.display().to_string()]);
    }
    let agent_args: Vec<&str> = agent_args.iter().map(String::as_str).collect();
    let mut agent = net
        .mergebed(&net.b, &agent_args)
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the agent in B");
    let agent_log = Lines::of(&mut agent);
    agent_log.wait_for("host b: joining", Duration::from_secs(30));
    let out = dir.join("run");
    let mut run_args = vec![
        "run".to_string(),
        scenario_path("lab-5-robots.toml").display().to_string(),
        "--clock".into(),
        "realtime".into(),
        "--listen".into(),
        listen.clone(),
        "--hosts".into(),
        "b".into(),
        "--no-record".into(),
        "--out".into(),
        out.display().to_string(),
    ];
    match &set {
        Some((certs, _)) => run_args.push(format!("--secure={}", certs.display())),
        None => run_args.extend(["--listen".into(), watch_ep.clone()]),
    }
    let run_args: Vec<&str> = run_args.iter().map(String::as_str).collect();
    let run = net
        .mergebed(&net.a, &run_args)
        .spawn()
        .expect("start the launcher in A");
    let watched = Watched::default();
    let mut watcher = None;
    let mut session = None;
    let mut _subs = Vec::new();
    match &set {
        Some((certs, _)) => {
            agent_log.wait_for("host b: ready", Duration::from_secs(30));
            let connect = format!("tls/{}:7447", net.addr_a);
            watcher = Some(watch_from_a(&net.a, &connect, certs, &watched));
        }
        None => {
            let t0 = Instant::now();
            while !sock.exists() {
                assert!(t0.elapsed() < Duration::from_secs(30), "no router socket");
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            let mut config = zenoh::Config::default();
            for (k, v) in [
                ("mode", r#""client""#.to_string()),
                ("connect/endpoints", format!(r#"["{watch_ep}"]"#)),
                ("scouting/multicast/enabled", "false".into()),
                ("scouting/gossip/enabled", "false".into()),
            ] {
                config.insert_json5(k, &v).unwrap();
            }
            let s = zenoh::open(config).await.unwrap();
            // When each vehicle's liveliness token went away, on the wall clock: what the
            // coordinator (a client of the same router) hears, measured without the run's own
            // clocks, which the router's stalls would stretch too.
            _subs = watch(&s, "*", &watched).await;
            session = Some(s);
        }
    }
    // Mid-run (the lab run takes about 13 s): cut B off for 2 s.
    let t0 = Instant::now();
    while watched.now() < 4.0 {
        assert!(
            t0.elapsed() < Duration::from_secs(40),
            "the run did not reach t = 4 s"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    ip(&["-n", &net.b, "link", "set", &net.dev_b, "down"]).unwrap();
    let wall_cut = SystemTime::now();
    let t_cut = watched.now();
    // The cut itself (not a wait for a condition): two leases long.
    tokio::time::sleep(Duration::from_secs(2)).await;
    ip(&["-n", &net.b, "link", "set", &net.dev_b, "up"]).unwrap();
    let status = tokio::task::spawn_blocking(move || wait(run, Duration::from_secs(60)))
        .await
        .unwrap();
    drop(_subs);
    if let Some(s) = session {
        s.close().await.unwrap();
    }
    if let Some(mut w) = watcher {
        let _ = w.kill();
        let _ = w.wait();
    }
    assert!(status.success(), "the run ends by itself");
    let r = report(&out);
    assert_eq!(r["interrupted"], false);
    // The vehicles still in the run at the cut were behind it. The router hears nothing from
    // them after the cut, so each lease (1 s, the default `network.lease_s`) runs out at most
    // 1 s after the cut: that is the bound. The slack is for scheduling on a loaded machine;
    // measured 0.75 to 1.00 s (30 vehicles, 6 runs). With zenoh's default linger (10 s; see
    // vendor/LINGER.md) some came at 2.05 s, when the link came back: the router's receive
    // threads were blocked in close() on the first dead links.
    const DETECTED_WITHIN_S: f64 = 1.0 + 0.25;
    let faults = r["faults"].as_array().unwrap();
    assert!(!faults.is_empty(), "no fault reported: {}", r["faults"]);
    let gone = watched.gone.lock().unwrap().clone();
    for f in faults {
        assert_eq!(f["kind"], "vehicle_lost", "{f}");
        let v = f["vehicle"].as_u64().unwrap();
        // On the wall clock, as the coordinator's router saw the token go.
        let token = format!("/alive/vehicle/{v}");
        let (_, at) = gone
            .iter()
            .find(|(key, _)| key.ends_with(&token))
            .unwrap_or_else(|| panic!("vehicle {v} is reported lost but its token never went"));
        let wall = at
            .duration_since(wall_cut)
            .unwrap_or_default()
            .as_secs_f64();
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

/// A refusal's code, and its reason (to print).
fn refused(reply: HostReply) -> (Refusal, String) {
    match reply {
        HostReply::Refused { code, reason } => (code, reason),
        other => panic!("expected a refusal, got {other:?}"),
    }
}

/// Asserts that `reply` is a refusal with `code`.
#[track_caller]
fn refused_as(reply: HostReply, code: Refusal) {
    let (got, reason) = refused(reply);
    assert_eq!(got, code, "{reason}");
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
        credentials: vec![],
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
    // Without --secure it says who can use it, and it listens on nothing (it was given only
    // --connect).
    assert!(
        log.all().contains("NOT SECURE: anyone who reaches"),
        "{}",
        log.all()
    );
    assert_eq!(listening_ports(agent_pid), Vec::<u16>::new());
    let sentinels = [dir.join("sentinel"), dir.join("work/sentinel")];
    for f in &sentinels {
        std::fs::write(f, "keep me").unwrap();
    }

    // The request that once wiped the work folder's parent: a launcher token for run `..`, then
    // a spawn request of run `..` with the scenario's right hash. Refused by name, and nothing
    // is removed.
    let _dotdot = session
        .liveliness()
        .declare_token(mergebed_protocol::keys::Keys::new("..").launcher())
        .await
        .unwrap();
    let traversal = spawn_request("..", vec![Process::Vehicle { id: 1 }]);
    refused_as(
        ask(
            &session,
            &name,
            serde_json::to_vec(&HostRequest::Spawn(traversal)).unwrap(),
        )
        .await,
        Refusal::BadRequest,
    );
    for f in &sentinels {
        assert!(f.exists(), "{} was removed", f.display());
    }
    // A launcher token alone is not a launcher: nobody confirms the request.
    let _rogue_token = session
        .liveliness()
        .declare_token(mergebed_protocol::keys::Keys::new("rogue-run").launcher())
        .await
        .unwrap();
    let rogue = spawn_request("rogue-run", vec![Process::Vehicle { id: 1 }]);
    refused_as(
        ask(
            &session,
            &name,
            serde_json::to_vec(&HostRequest::Spawn(rogue)).unwrap(),
        )
        .await,
        Refusal::NoLauncher,
    );

    // Malformed: not JSON, an unknown role, a field that is no part of a request, a vehicle
    // the scenario lacks, a scenario that does not parse, a run id that is no key chunk.
    refused_as(
        ask(&session, &name, b"rm -rf /".to_vec()).await,
        Refusal::Malformed,
    );
    refused_as(
        ask(&session, &name, br#"{"exec": {"run_id": "r"}}"#.to_vec()).await,
        Refusal::Malformed,
    );
    let mut v = serde_json::to_value(HostRequest::Spawn(spawn_request("r", vec![]))).unwrap();
    v["spawn"]["processes"] = serde_json::json!([{"role": "robot", "id": 1}]);
    refused_as(
        ask(&session, &name, serde_json::to_vec(&v).unwrap()).await,
        Refusal::Malformed,
    );
    v["spawn"]["processes"] = serde_json::json!([{"role": "vehicle", "id": 1}]);
    v["spawn"]["command"] = serde_json::json!("sh -c 'touch /tmp/owned'");
    refused_as(
        ask(&session, &name, serde_json::to_vec(&v).unwrap()).await,
        Refusal::Malformed,
    );
    let bad = [
        (
            spawn_request("r", vec![Process::Vehicle { id: 42 }]),
            Refusal::NotAMember,
        ),
        (
            SpawnRequest {
                scenario: "[road\nlength = ".into(),
                ..spawn_request("r", vec![Process::Vehicle { id: 1 }])
            },
            Refusal::BadScenario,
        ),
        (
            spawn_request("a/b", vec![Process::Vehicle { id: 1 }]),
            Refusal::BadRequest,
        ),
        // Valid, but no launcher of that run is alive.
        (
            spawn_request("nobody", vec![Process::Vehicle { id: 1 }]),
            Refusal::NoLauncher,
        ),
    ];
    for (req, code) in bad {
        let payload = serde_json::to_vec(&HostRequest::Spawn(req)).unwrap();
        refused_as(ask(&session, &name, payload).await, code);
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
    let (code, reason) = refused(
        ask(
            &session,
            &name,
            serde_json::to_vec(&HostRequest::Spawn(intruder)).unwrap(),
        )
        .await,
    );
    // The reason names the run it serves (data, not prose).
    assert!(
        code == Refusal::Busy && reason.contains(&run_id),
        "{reason}"
    );
    let stop = HostRequest::Stop {
        run_id: "intruder".into(),
    };
    refused_as(
        ask(&session, &name, serde_json::to_vec(&stop).unwrap()).await,
        Refusal::Busy,
    );
    // Nor can a session that is not the run's launcher stop it: the launcher does not confirm.
    let stop = HostRequest::Stop {
        run_id: run_id.clone(),
    };
    refused_as(
        ask(&session, &name, serde_json::to_vec(&stop).unwrap()).await,
        Refusal::NotConfirmed,
    );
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
    assert_eq!(error_code(&err).as_deref(), Some("agent-busy"), "{err}");
    assert!(
        err.contains(&format!("host {name} refused the run")),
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
    assert_eq!(
        code.code(),
        Some(crate::support::INTERRUPTED),
        "an interrupted run exits 3"
    );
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
    for f in &sentinels {
        assert!(f.exists(), "{} was removed", f.display());
        std::fs::remove_file(f).unwrap();
    }
    let left = leftovers(&needle);
    assert!(left.is_empty(), "left behind: {left:?}");
    session.close().await.unwrap();
}

/// The TCP ports process `pid` listens on (its sockets in LISTEN state, in its namespace).
fn listening_ports(pid: u32) -> Vec<u16> {
    let inodes: Vec<String> = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .flatten()
        .filter_map(|e| std::fs::read_link(e.path()).ok())
        .filter_map(|t| {
            let t = t.to_string_lossy().into_owned();
            t.strip_prefix("socket:[")
                .and_then(|r| r.strip_suffix(']'))
                .map(String::from)
        })
        .collect();
    let mut ports = Vec::new();
    for table in ["tcp", "tcp6"] {
        let text = std::fs::read_to_string(format!("/proc/{pid}/net/{table}")).unwrap_or_default();
        for row in text.lines().skip(1) {
            let cols: Vec<&str> = row.split_whitespace().collect();
            if cols.len() > 9 && cols[3] == "0A" && inodes.iter().any(|i| i == cols[9]) {
                let port = cols[1].rsplit(':').next().unwrap();
                ports.push(u16::from_str_radix(port, 16).unwrap());
            }
        }
    }
    ports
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
    collect_assembles_a_hand_started_run(false);
}

/// The same run, secure: collect is the router as the set's `launcher`, each role connects
/// with its own identity.
#[test]
fn collect_assembles_a_hand_started_secure_run_over_zenoh() {
    collect_assembles_a_hand_started_run(true);
}

fn collect_assembles_a_hand_started_run(secure: bool) {
    let dir = temp_dir(if secure {
        "hosts-collect-secure"
    } else {
        "hosts-collect"
    });
    let port = free_port();
    let scenario = scenario_path("lab-2-robots.toml");
    let s = scenario.to_str().unwrap();
    let run_id = format!("collect-{}-{secure}", std::process::id());
    let ep = if secure {
        format!("tls/127.0.0.1:{port}")
    } else {
        endpoint(port)
    };
    let set = dir.join("certs");
    let mut secure_args: Vec<String> = Vec::new();
    if secure {
        let o = Command::new(mergebed_bin())
            .args(["certs", "--run-id", &run_id, "--scenario", s, "--out"])
            .arg(&set)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", text(&o.stderr));
        secure_args = vec!["--secure".into(), set.display().to_string()];
    }
    let role = |role: &str| -> Vec<String> {
        let mut v = vec![
            role.into(),
            "--run-id".into(),
            run_id.clone(),
            "--scenario".into(),
            s.into(),
        ];
        v.extend(secure_args.iter().cloned());
        v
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
    let mut collect_args = vec![
        "collect",
        "--run-id",
        &run_id,
        "--scenario",
        s,
        "--timeout",
        "60",
        "--listen",
        &ep,
    ];
    collect_args.extend(secure_args.iter().map(String::as_str));
    collect_args.push("--out");
    let mut collect = start(&collect_args, &[&out]);
    let log = Lines::of(&mut collect);
    log.wait_for("listening for its figures", Duration::from_secs(30));
    let connect = ["--connect", &ep];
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
    if secure {
        // A set of another run is refused before anything opens.
        let o = Command::new(mergebed_bin())
            .args([
                "collect",
                "--run-id",
                "other-run",
                "--scenario",
                s,
                "--secure",
            ])
            .arg(&set)
            .args(["--listen", &ep, "--timeout", "1"])
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2));
        assert_eq!(
            error_code(&text(&o.stderr)).as_deref(),
            Some("secure-wrong-run"),
            "{}",
            text(&o.stderr)
        );
        return;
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
    assert_eq!(error_code(&err).as_deref(), Some("agents-missing"), "{err}");
    assert!(err.contains("no agent of b, c joined within 1 s"), "{err}");
    // Bad hosts and placements are refused before anything starts.
    // (`local` is refused by the command line's parser, which prints no code.)
    for (hosts, place, what) in [
        ("b,c", "vehicle-9=b", "error[not-a-member]"),
        ("b,c", "plant=z", "error[bad-placement]"),
        ("b,c", "plant=b,plant-0=b", "error[bad-placement]"),
        ("b,b", "plant=b", "error[bad-placement]"),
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

/// `mergebed certs --run-id RUN --scenario lab-2-robots.toml --hosts b --san SAN` into
/// `dir/certs`, and the files machine b needs (the CA, the manifest, host-b's certificate and
/// key, nothing else) in `dir/b-certs`: the two folders.
fn secure_set(dir: &Path, run_id: &str, scenario: &str, san: &str) -> (PathBuf, PathBuf) {
    let set = dir.join("certs");
    let out = Command::new(mergebed_bin())
        .args(["certs", "--run-id", run_id, "--hosts", "b", "--san", san])
        .arg("--scenario")
        .arg(scenario_path(scenario))
        .arg("--out")
        .arg(&set)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    let b = dir.join("b-certs");
    std::fs::create_dir_all(&b).unwrap();
    for f in ["ca.pem", "manifest.json", "host-b.pem", "host-b.key"] {
        std::fs::copy(set.join(f), b.join(f)).unwrap();
    }
    (set, b)
}

/// Whether host `name` answers a request (any reply at all) from `session` within 3 s.
async fn answers(session: &zenoh::Session, name: &str, request: &HostRequest) -> bool {
    let Ok(replies) = session
        .get(HostKeys::new(name).request())
        .payload(serde_json::to_vec(request).unwrap())
        .timeout(Duration::from_secs(3))
        .await
    else {
        return false;
    };
    let mut any = false;
    while let Ok(r) = replies.recv_async().await {
        any |= r.result().is_ok();
    }
    any
}

/// A secure agent on loopback, behind a router of the run's access rules (a `zenohd`-like
/// router this test holds, with the launcher's identity). Sessions without a certificate, and
/// with a vehicle's, cannot make the agent start or remove anything, nor pose as the run's
/// launcher; then a secure `run --hosts b` through that router (launcher and processes its
/// clients, each under its own identity) equals the simulator.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_secure_agent_obeys_only_the_launcher() {
    use mergebed_net::secure::{Identity, Secure};
    use mergebed_net::{session_config, NetArgs};
    let dir = temp_dir("hosts-secure");
    let needle = dir.display().to_string();
    let run_id = format!("secure-hosts-{}", std::process::id());
    let (set, b_certs) = secure_set(&dir, &run_id, "lab-2-robots.toml", "127.0.0.1");
    let port = free_port();
    let ep = format!("tls/127.0.0.1:{port}");
    let router_args = NetArgs {
        listen: vec![ep.clone()],
        ..Default::default()
    };
    let launcher = Secure::load(&set, Identity::Launcher).unwrap();
    let router = zenoh::open(session_config(&router_args, Some(&launcher), 1.0).unwrap())
        .await
        .unwrap();
    let sentinels = [dir.join("sentinel"), dir.join("work/sentinel")];
    std::fs::create_dir_all(dir.join("work")).unwrap();
    for f in &sentinels {
        std::fs::write(f, "keep me").unwrap();
    }
    let mut agent = Command::new(mergebed_bin())
        .args(["host", "--connect", &ep, "--name", "b", "--secure"])
        .arg(&b_certs)
        .arg("--work")
        .arg(dir.join("work"))
        .stdin(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let log = Lines::of(&mut agent);
    log.wait_for("host b: ready", Duration::from_secs(30));
    assert!(
        log.all().contains("secure: mutual TLS as host-b"),
        "{}",
        log.all()
    );
    let agent_pid = agent.id();

    let s = load("lab-2-robots.toml");
    let spawn = |run: &str| {
        HostRequest::Spawn(SpawnRequest {
            scenario: s.to_toml(),
            scenario_hash: s.hash(),
            ..spawn_request(run, vec![Process::Vehicle { id: 1 }])
        })
    };
    // No certificate: the router's TLS refuses the session (or, were it let in, nothing it asks
    // is answered).
    let mut bare = zenoh::Config::default();
    for (k, v) in [
        ("mode", r#""client""#.to_string()),
        ("connect/endpoints", format!(r#"["{ep}"]"#)),
        ("connect/timeout_ms", "2000".into()),
        ("scouting/multicast/enabled", "false".into()),
        ("transport/link/protocols", r#"["tls"]"#.into()),
        (
            "transport/link/tls/root_ca_certificate",
            format!("{:?}", set.join("ca.pem").display().to_string()),
        ),
    ] {
        bare.insert_json5(k, &v).unwrap();
    }
    if let Ok(rogue) = zenoh::open(bare).await {
        assert!(!answers(&rogue, "b", &spawn(&run_id)).await);
        rogue.close().await.unwrap();
    }
    // A vehicle's certificate: in, but it may not ask an agent anything, hold the launcher's
    // token or answer for the launcher.
    // What the router refuses from here on: the vehicle's messages below, exactly.
    let mark = mergebed_net::secure::denials::seen().len();
    let vehicle = Secure::load(&set, Identity::Vehicle(1)).unwrap();
    let client = NetArgs {
        connect: vec![ep.clone()],
        ..Default::default()
    };
    let rogue = zenoh::open(session_config(&client, Some(&vehicle), 1.0).unwrap())
        .await
        .unwrap();
    let keys = mergebed_protocol::keys::Keys::new(&run_id);
    let _token = rogue.liveliness().declare_token(keys.launcher()).await;
    let _confirm = rogue
        .declare_queryable(keys.launcher_confirm())
        .callback(|q| {
            use zenoh::Wait;
            let _ = q.reply(q.key_expr().clone(), "sent").wait();
        })
        .await;
    for request in [
        spawn(&run_id),
        spawn(".."),
        HostRequest::Stop {
            run_id: run_id.clone(),
        },
        HostRequest::Status {
            run_id: run_id.clone(),
        },
    ] {
        assert!(!answers(&rogue, "b", &request).await, "{request:?}");
    }
    assert!(children_of(agent_pid).is_empty(), "{}", log.all());
    assert!(!log.all().contains("refused a request"), "{}", log.all());
    // The router refused each: the TLS session without a certificate, then the vehicle's
    // launcher token, its confirmation queryable and its four requests.
    let seen = mergebed_net::secure::denials::seen().join("\n");
    for what in [
        "peer sent no certificates",
        "Liveliness Token (ingress) on mergebed/",
        "Declare Queryable (ingress) on mergebed/",
        "vehicle-1)+Transport(Tls)",
        "Query (ingress) on mergebed-host/b/request",
    ] {
        assert!(seen.contains(what), "{what} not in:\n{seen}");
    }
    // Exactly those six, each counted once: the denials are read off zenoh's TRACE lines, so a
    // zenoh whose wording (or number of cached permission lines) changed fails here instead of
    // quietly counting something else.
    let acl_since = |mark: usize| -> Vec<String> {
        mergebed_net::secure::denials::seen()[mark..]
            .iter()
            .filter(|l| l.starts_with("access denied"))
            .cloned()
            .collect()
    };
    let denied = acl_since(mark);
    let kinds: Vec<usize> = [
        "Liveliness Token (ingress)",
        "Declare Queryable (ingress)",
        "Query (ingress) on mergebed-host/b/request",
    ]
    .iter()
    .map(|k| denied.iter().filter(|l| l.contains(k)).count())
    .collect();
    assert_eq!((denied.len(), kinds), (6, vec![1, 1, 4]), "{denied:#?}");
    let mark = mergebed_net::secure::denials::seen().len();
    for f in &sentinels {
        assert!(f.exists(), "{} was removed", f.display());
    }
    rogue.close().await.unwrap();

    // The real launcher, a client of the same router: the run goes through, every process
    // under its own identity.
    let out = dir.join("run");
    let run = Command::new(mergebed_bin())
        .arg("run")
        .arg(scenario_path("lab-2-robots.toml"))
        .args(["--connect", &ep, "--hosts", "b", "--no-record"])
        .arg(format!("--secure={}", set.display()))
        .arg("--out")
        .arg(&out)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    assert!(
        wait(run, Duration::from_secs(60)).success(),
        "{}",
        log.all()
    );
    assert_eq!(
        comparable(report(&out)),
        comparable(sim_report("lab-2-robots.toml", Mode::Event))
    );
    // The launcher, the agent and each process had every right they used.
    let denied = acl_since(mark);
    assert!(denied.is_empty(), "the real run was refused: {denied:#?}");
    let all = log.all();
    assert!(
        all.contains("secure): started vehicle 1, vehicle 2"),
        "{all}"
    );
    for f in &sentinels {
        assert!(f.exists(), "{} was removed", f.display());
        std::fs::remove_file(f).unwrap();
    }
    assert!(terminate(agent, Duration::from_secs(15)).success());
    router.close().await.unwrap();
    let left = leftovers(&needle);
    assert!(left.is_empty(), "left behind: {left:?}");
}

#[test]
fn a_secure_lockstep_run_over_two_hosts_equals_sim() {
    let net = TwoHosts::new("sl", 3);
    let dir = temp_dir("hosts-secure-lockstep");
    let run_id = format!("secure-two-{}", std::process::id());
    let (set, b_certs) = secure_set(&dir, &run_id, "lab-5-robots.toml", &net.addr_a);
    let listen = format!("tls/{}:7447", net.addr_a);
    let mut agent = net
        .mergebed(
            &net.b,
            &[
                "host",
                "--connect",
                &listen,
                "--name",
                "b",
                "--secure",
                b_certs.to_str().unwrap(),
                "--work",
                dir.join("work").to_str().unwrap(),
            ],
        )
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the agent in B");
    let agent_log = Lines::of(&mut agent);
    let out = dir.join("run");
    let run = net
        .mergebed(
            &net.a,
            &[
                "run",
                scenario_path("lab-5-robots.toml").to_str().unwrap(),
                "--listen",
                &listen,
                "--hosts",
                "b",
                &format!("--secure={}", set.display()),
                "--out",
                out.to_str().unwrap(),
            ],
        )
        .spawn()
        .expect("start the launcher in A");
    assert!(
        wait(run, Duration::from_secs(60)).success(),
        "{}",
        agent_log.all()
    );
    assert_eq!(
        comparable(report(&out)),
        comparable(sim_report("lab-5-robots.toml", Mode::Event))
    );
    let log = agent_log.all();
    assert!(
        log.contains("secure): started vehicle 1, vehicle 2, vehicle 3, vehicle 4, vehicle 5"),
        "{log}"
    );
    // The recording holds B's processes too, and replays.
    let replay = Command::new(mergebed_bin())
        .arg("replay")
        .arg(out.join("run.mcap"))
        .output()
        .unwrap();
    let said = text(&replay.stdout);
    assert!(replay.status.success(), "{said}");
    assert!(said.contains("no difference in 7 member(s)"), "{said}");
    let agent_pid = agent.id();
    assert!(TwoHosts::settle(&net.b, &[agent_pid], Duration::from_secs(10)).is_empty());
    assert!(terminate(agent, Duration::from_secs(15)).success());
}

/// A router of the test's own on `port` that serves TLS with `identity`'s certificate of `set`
/// and enforces nothing (what an attacker holding that identity's files would run), counting
/// what reaches it: liveliness tokens, publications and queries (a launcher's spawn request to
/// agent b would be one).
struct FakeRouter {
    session: zenoh::Session,
    seen: Arc<Mutex<Vec<String>>>,
    _subs: (
        zenoh::pubsub::Subscriber<()>,
        zenoh::pubsub::Subscriber<()>,
        zenoh::query::Queryable<()>,
    ),
}

impl FakeRouter {
    async fn serve(set: &Path, identity: &str, port: u16) -> FakeRouter {
        let json = |p: PathBuf| serde_json::to_string(&p.display().to_string()).unwrap();
        let mut config = zenoh::Config::default();
        for (k, v) in [
            ("mode", r#""router""#.to_string()),
            ("listen/endpoints", format!(r#"["tls/127.0.0.1:{port}"]"#)),
            ("scouting/multicast/enabled", "false".into()),
            ("scouting/gossip/enabled", "false".into()),
            ("transport/link/protocols", r#"["tls"]"#.into()),
            (
                "transport/link/tls/root_ca_certificate",
                json(set.join("ca.pem")),
            ),
            ("transport/link/tls/enable_mtls", "true".into()),
            (
                "transport/link/tls/listen_certificate",
                json(set.join(format!("{identity}.pem"))),
            ),
            (
                "transport/link/tls/listen_private_key",
                json(set.join(format!("{identity}.key"))),
            ),
        ] {
            config.insert_json5(k, &v).unwrap();
        }
        let session = zenoh::open(config).await.unwrap();
        let seen: Arc<Mutex<Vec<String>>> = Arc::default();
        let (a, b, c) = (seen.clone(), seen.clone(), seen.clone());
        let tokens = session
            .liveliness()
            .declare_subscriber("**")
            .callback(move |s| a.lock().unwrap().push(format!("token {}", s.key_expr())))
            .await
            .unwrap();
        let puts = session
            .declare_subscriber("**")
            .callback(move |s| b.lock().unwrap().push(format!("put {}", s.key_expr())))
            .await
            .unwrap();
        let queries = session
            .declare_queryable("mergebed-host/**")
            .callback(move |q| c.lock().unwrap().push(format!("query {}", q.key_expr())))
            .await
            .unwrap();
        FakeRouter {
            session,
            seen,
            _subs: (tokens, puts, queries),
        }
    }

    fn seen(&self) -> Vec<String> {
        self.seen.lock().unwrap().clone()
    }
}

/// Only the set's router can serve TLS to the run's members. An attacker who holds machine c's
/// agent files (or agent b's, the coordinator's, a vehicle's, the monitor's) and sits where the
/// others connect serves TLS with that certificate: the launcher (whose spawn request would
/// carry every vehicle's private key), agent b and a role process each refuse it at TLS, and
/// nothing of theirs reaches it. The control: the same fake router with the set's router
/// certificate is joined by the agent, so what the test watches would show a connection.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_certificate_but_the_sets_router_can_pose_as_the_router() {
    let dir = temp_dir("hosts-pose");
    let run_id = format!("pose-{}", std::process::id());
    let scenario = scenario_path("lab-2-robots.toml");
    let set = dir.join("certs");
    let o = Command::new(mergebed_bin())
        .args(["certs", "--run-id", &run_id, "--hosts", "b,c", "--out"])
        .arg(&set)
        .arg("--scenario")
        .arg(&scenario)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(
        text(&o.stdout).contains("router: launcher"),
        "{}",
        text(&o.stdout)
    );
    let agent = |ep: &str, work: PathBuf| {
        let mut child = Command::new(mergebed_bin())
            .args(["host", "--connect", ep, "--name", "b", "--secure"])
            .arg(&set)
            .arg("--work")
            .arg(work)
            .stdin(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let log = Lines::of(&mut child);
        (child, log)
    };

    // Each poser at once: a client gives up on a router it cannot reach after 30 s.
    let mut attempts = Vec::new();
    for poser in ["host-c", "host-b", "coordinator", "vehicle-1", "monitor"] {
        let port = free_port();
        let ep = format!("tls/127.0.0.1:{port}");
        let fake = FakeRouter::serve(&set, poser, port).await;
        let launcher = Command::new(mergebed_bin())
            .arg("run")
            .arg(&scenario)
            .args(["--connect", &ep, "--hosts", "b", "--hosts-timeout", "3"])
            .arg(format!("--secure={}", set.display()))
            .args(["--no-record", "--out"])
            .arg(dir.join(format!("run-{poser}")))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let vehicle = Command::new(mergebed_bin())
            .args(["vehicle", "--run-id", &run_id, "--id", "1", "--scenario"])
            .arg(&scenario)
            .args(["--connect", &ep, "--secure"])
            .arg(&set)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let agent = agent(&ep, dir.join(format!("work-{poser}")));
        attempts.push((poser, fake, launcher, vehicle, agent));
    }
    for (poser, fake, launcher, vehicle, (agent_child, agent_log)) in attempts {
        // The launcher and the vehicle give up; the agent keeps trying (it waits for its
        // launcher as long as it takes) and is stopped.
        assert!(
            !wait(launcher, Duration::from_secs(90)).success(),
            "{poser}: the launcher ran"
        );
        assert!(
            !wait(vehicle, Duration::from_secs(90)).success(),
            "{poser}: the vehicle ran"
        );
        assert!(
            !agent_log.all().contains("host b: ready"),
            "{poser}: agent b joined the fake router:\n{}",
            agent_log.all()
        );
        assert!(terminate(agent_child, Duration::from_secs(15)).success());
        assert_eq!(
            fake.seen(),
            Vec::<String>::new(),
            "{poser} posed as the router"
        );
        fake.session.close().await.unwrap();
    }

    // The control: with the router's own certificate, the agent joins and its token shows.
    let port = free_port();
    let ep = format!("tls/127.0.0.1:{port}");
    let fake = FakeRouter::serve(&set, "launcher", port).await;
    let (agent_child, agent_log) = agent(&ep, dir.join("work-control"));
    agent_log.wait_for("host b: ready", Duration::from_secs(30));
    let t0 = Instant::now();
    while !fake
        .seen()
        .iter()
        .any(|s| s == "token mergebed-host/b/alive")
    {
        assert!(t0.elapsed() < Duration::from_secs(10), "{:?}", fake.seen());
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(terminate(agent_child, Duration::from_secs(15)).success());
    fake.session.close().await.unwrap();
}

/// A spawn request of `scenario` (its text and hash) for `processes` of run `run_id`.
fn spawn_of(
    run_id: &str,
    scenario: &mergebed_common::scenario::Scenario,
    processes: Vec<Process>,
) -> HostRequest {
    HostRequest::Spawn(SpawnRequest {
        scenario: scenario.to_toml(),
        scenario_hash: scenario.hash(),
        ..spawn_request(run_id, processes)
    })
}

/// An agent states its bounds and refuses what is over them, each naming the bound: processes
/// (`--max-processes`), a request's and a scenario's size, a scenario's vehicles, names that
/// read as options, and the request rate. Nothing starts.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_refuses_what_is_over_its_bounds() {
    let (session, port) = test_router().await;
    let dir = temp_dir("hosts-bounds");
    let name = format!("bounds-{}", std::process::id());
    let mut agent = Command::new(mergebed_bin())
        .args(["host", "--connect", &endpoint(port), "--name", &name])
        .args(["--max-processes", "2", "--work"])
        .arg(dir.join("work"))
        .stdin(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let log = Lines::of(&mut agent);
    log.wait_for(&format!("host {name}: ready"), Duration::from_secs(30));
    let agent_pid = agent.id();
    let lab = load("lab-5-robots.toml");
    let reason = |request: &HostRequest| {
        let session = session.clone();
        let name = name.clone();
        let payload = serde_json::to_vec(request).unwrap();
        async move { refused(ask(&session, &name, payload).await) }
    };

    let three = (1..=3).map(|id| Process::Vehicle { id }).collect();
    let (code, r) = reason(&spawn_of("r", &lab, three)).await;
    assert_eq!(code, Refusal::TooManyProcesses, "{r}");
    // A scenario of a million vehicles is refused without making a million arrivals.
    let million = load("table1-paper.toml")
        .with_overrides(&["arrivals.poisson.count=1000000".into()])
        .unwrap();
    let t0 = Instant::now();
    let (code, r) = reason(&spawn_of("r", &million, vec![Process::Vehicle { id: 1 }])).await;
    assert_eq!(code, Refusal::TooLarge, "{r}");
    assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
    // 1.5 MiB of scenario (a comment), then a request of over 8 MiB.
    let mut big = spawn_request("r", vec![Process::Vehicle { id: 1 }]);
    big.scenario = format!("{}\n#{}\n", lab.to_toml(), "x".repeat(3 << 19));
    let (code, r) = reason(&HostRequest::Spawn(big)).await;
    assert!(code == Refusal::TooLarge && r.contains("scenario"), "{r}");
    // Just over the agent's bound (zenoh itself drops anything past 9 MiB on the agent's links).
    let (code, r) = refused(ask(&session, &name, vec![b' '; (8 << 20) + 1000]).await);
    assert!(code == Refusal::TooLarge && r.contains("8388608"), "{r}");
    // A run id that would read as an option on the children's command lines.
    let r = reason(&spawn_of(
        "--secure",
        &lab,
        vec![Process::Vehicle { id: 1 }],
    ))
    .await;
    assert_eq!(r.0, Refusal::BadRequest, "{}", r.1);
    assert!(
        children_of(agent_pid).is_empty(),
        "a refused request started something"
    );
    // So is such a host name, at the command line.
    let o = Command::new(mergebed_bin())
        .args(["host", "--connect", &endpoint(port), "--name=-x"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        text(&o.stderr).contains("starts with `-`"),
        "{}",
        text(&o.stderr)
    );

    // The rate: a burst of status requests, as fast as they go; past the burst they are
    // refused, and a second later the agent answers again.
    let status = serde_json::to_vec(&HostRequest::Status { run_id: "r".into() }).unwrap();
    let mut too_many = 0;
    for _ in 0..60 {
        if let HostReply::Refused { code, .. } = ask(&session, &name, status.clone()).await {
            too_many += (code == Refusal::TooManyRequests) as u32;
        }
    }
    assert!(
        too_many > 0,
        "60 requests in a burst, none refused for the rate"
    );
    tokio::time::sleep(Duration::from_secs(2)).await;
    refused_as(ask(&session, &name, status).await, Refusal::NoSuchRun);
    assert!(terminate(agent, Duration::from_secs(15)).success());
    session.close().await.unwrap();
}

/// `setpriv` as `uid` (its own group, no others): the command for another local user.
fn as_user(uid: u32, program: &Path) -> Command {
    let mut cmd = Command::new("setpriv");
    cmd.args([
        &format!("--reuid={uid}"),
        &format!("--regid={uid}"),
        "--clear-groups",
        "--",
    ])
    .arg(program);
    cmd
}

/// Two local users on one machine: A (uid 4242) plants folders with a symlink to a private file
/// of B (uid 4243), where B's agent once wrote (the old default `$TMPDIR/mergebed-host-<name>`,
/// or a `--work` folder A made). B's agent refuses A's folder; without `--work` it works in a
/// private folder of its own, serves a spawn there, and B's file is untouched.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_never_writes_through_another_users_folder() {
    let (session, port) = test_router().await;
    let dir = temp_dir("hosts-two-users");
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let (a, b) = (4242u32, 4243u32);
    // A shared, sticky, world-writable folder (a /tmp), and mergebed where both may run it.
    let shared = dir.join("tmp");
    std::fs::create_dir_all(&shared).unwrap();
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    std::fs::set_permissions(&shared, std::fs::Permissions::from_mode(0o1777)).unwrap();
    let bin = dir.join("mergebed");
    std::fs::copy(mergebed_bin(), &bin).unwrap();
    let home_b = dir.join("home-b");
    std::fs::create_dir_all(&home_b).unwrap();
    let victim = home_b.join("authorized_keys");
    std::fs::write(&victim, "B's own line\n").unwrap();
    for p in [&home_b, &victim] {
        std::os::unix::fs::chown(p, Some(b), Some(b)).unwrap();
    }
    std::fs::set_permissions(&home_b, std::fs::Permissions::from_mode(0o700)).unwrap();
    std::fs::set_permissions(&victim, std::fs::Permissions::from_mode(0o600)).unwrap();
    // A plants the old default folder and a folder to hand B as --work, each with run `evil`'s
    // scenario a link to B's file.
    for planted in ["mergebed-host-b", "work-for-b"] {
        let evil = shared.join(planted).join("evil");
        let o = Command::new("setpriv")
            .args([
                &format!("--reuid={a}"),
                &format!("--regid={a}"),
                "--clear-groups",
                "sh",
                "-c",
            ])
            .arg(format!(
                "mkdir -p '{}' && ln -s '{}' '{}/scenario.toml'",
                evil.display(),
                victim.display(),
                evil.display()
            ))
            .output()
            .unwrap();
        assert!(o.status.success(), "user A: {}", text(&o.stderr));
        assert_eq!(std::fs::metadata(&evil).unwrap().uid(), a);
    }

    // B's agent, given A's folder: refused, naming the owner.
    let o = as_user(b, &bin)
        .args([
            "host",
            "--connect",
            &endpoint(port),
            "--name",
            "b",
            "--work",
        ])
        .arg(shared.join("work-for-b"))
        .env("HOME", &home_b)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = text(&o.stderr);
    assert_eq!(error_code(&err).as_deref(), Some("unsafe-folder"), "{err}");
    // It names the owner (data, not prose).
    assert!(err.contains(&format!("uid {a}")), "{err}");

    // B's agent with the defaults (TMPDIR the shared folder A planted): its own folder.
    let mut agent = as_user(b, &bin)
        .args(["host", "--connect", &endpoint(port), "--name", "b"])
        .env("HOME", &home_b)
        .env("TMPDIR", &shared)
        .env_remove("XDG_RUNTIME_DIR")
        .stdin(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let log = Lines::of(&mut agent);
    log.wait_for("host b: ready", Duration::from_secs(30));
    let work = home_b.join(".local/state/mergebed/host-b");
    let meta = std::fs::metadata(&work).unwrap();
    assert_eq!((meta.uid(), meta.permissions().mode() & 0o777), (b, 0o700));

    // A peer (anyone, without --secure) starts run `evil` as its own launcher.
    let keys = mergebed_protocol::keys::Keys::new("evil");
    let _token = session
        .liveliness()
        .declare_token(keys.launcher())
        .await
        .unwrap();
    let sent = mergebed_net::host_client::SentRequests::default();
    let _confirm = sent.confirm(&session, &keys).await.unwrap();
    let lab = load("lab-5-robots.toml");
    let spawn = spawn_of("evil", &lab, vec![Process::Vehicle { id: 1 }]);
    let reply =
        mergebed_net::host_client::ask(&session, "b", &spawn, &sent, Duration::from_secs(10))
            .await
            .unwrap();
    assert!(matches!(reply, HostReply::Accepted { .. }), "{reply:?}");
    let written = work.join("evil/scenario.toml");
    assert_eq!(std::fs::read_to_string(&written).unwrap(), lab.to_toml());
    assert_eq!(
        std::fs::metadata(work.join("evil"))
            .unwrap()
            .permissions()
            .mode()
            & 0o777,
        0o700
    );
    let stop = HostRequest::Stop {
        run_id: "evil".into(),
    };
    let reply =
        mergebed_net::host_client::ask(&session, "b", &stop, &sent, Duration::from_secs(10))
            .await
            .unwrap();
    assert!(matches!(reply, HostReply::Stopping { .. }), "{reply:?}");
    log.wait_for("run evil is over", Duration::from_secs(30));
    assert!(!work.join("evil").exists(), "the run's folder outlived it");
    assert!(terminate(agent, Duration::from_secs(15)).success());
    // B's file is as it was; A's planted links are still links, never followed.
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "B's own line\n");
    for planted in ["mergebed-host-b", "work-for-b"] {
        let link = shared.join(planted).join("evil/scenario.toml");
        assert!(std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink());
    }
    session.close().await.unwrap();
}
