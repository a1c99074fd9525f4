//! Secure runs end to end: real `mergebed` processes, real mutual TLS on loopback, the router's
//! access rules. Each test has its own ports, run id and certificate set.
//!
//! Where a test must be connected before the run starts (a rogue, a monitor), the router is the
//! test's own session, opened with the library's `open_session` and `Secure` (the code path of
//! the launcher's router), and the run joins it with `--connect`.

use crate::support::{error_code, free_port, mergebed_bin, scenario_path, temp_dir};
use mergebed_common::scenario::Scenario;
use mergebed_net::secure::{denials, Identity, Secure};
use mergebed_net::{open_session, NetArgs};
use mergebed_protocol::keys::{Channel, Keys};
use mergebed_protocol::wire::{
    self, Command, Measurement, Message, NeighbourUpdate, StateReport, Sync,
};
use mergebed_protocol::{Mode, Neighbour, Road};
use mergebed_sim::bus::{self, SimOptions};
use serde_json::Value;
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command as Process, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

fn tls(port: u16) -> String {
    format!("tls/127.0.0.1:{port}")
}

/// `mergebed run SCENARIO --out OUT EXTRA...`, stderr captured.
struct Run {
    child: Child,
    stderr: Option<std::thread::JoinHandle<String>>,
}

fn start_run(scenario: &str, out: &Path, extra: &[&str]) -> Run {
    let mut child = Process::new(mergebed_bin())
        .arg("run")
        .arg(scenario_path(scenario))
        .arg("--out")
        .arg(out)
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start mergebed run");
    let mut pipe = child.stderr.take().unwrap();
    let stderr = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = pipe.read_to_string(&mut s);
        s
    });
    Run {
        child,
        stderr: Some(stderr),
    }
}

impl Run {
    /// Ctrl-C, so that the launcher stops its children too; then kill after a grace period.
    fn stop(&mut self) {
        let pid = self.child.id().to_string();
        let _ = Process::new("kill").args(["-INT", &pid]).status();
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(15) {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
    }

    /// Waits (bounded) for the run to exit; its exit status and stderr.
    fn wait(mut self, limit: Duration) -> (std::process::ExitStatus, String) {
        let t0 = Instant::now();
        let status = loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                break status;
            }
            if t0.elapsed() > limit {
                self.stop();
                panic!("mergebed run did not finish within {limit:?}");
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let stderr = self.stderr.take().unwrap().join().unwrap();
        (status, stderr)
    }
}

impl Drop for Run {
    /// A test that fails before its run ends leaves no process behind.
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            self.stop();
        }
    }
}

fn report(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap()
}

/// Everything but the wall-clock figures.
fn without_timing(mut v: Value) -> Value {
    v.as_object_mut().unwrap().remove("timing");
    v
}

/// The simulator's report, minus what a Zenoh run differs in (as tests/e2e/zenoh.rs compares).
fn sim_comparable(name: &str, plants: u32) -> Value {
    let text = std::fs::read_to_string(scenario_path(name)).unwrap();
    let s = Scenario::from_toml(&text).unwrap();
    let mut o = SimOptions::new(Mode::Event);
    o.keep_traces = false;
    o.plants = plants;
    comparable(serde_json::to_value(bus::run(&s, &o).report).unwrap())
}

fn comparable(v: Value) -> Value {
    let mut v = without_timing(v);
    let map = v.as_object_mut().unwrap();
    map.remove("clock");
    map["messages"].as_object_mut().unwrap().remove("sync");
    v
}

/// `mergebed certs ...` into a new folder under `dir`.
fn certs(dir: &Path, name: &str, args: &[&str]) -> PathBuf {
    let out = dir.join(name);
    let o = Process::new(mergebed_bin())
        .arg("certs")
        .arg("--out")
        .arg(&out)
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "mergebed certs: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

/// The test's own secure router, with the launcher's identity of the set in `dir`.
async fn router(dir: &Path, port: u16) -> zenoh::Session {
    let secure = Secure::load(dir, Identity::Launcher).unwrap();
    let net = NetArgs {
        listen: vec![tls(port)],
        ..NetArgs::default()
    };
    open_session(&net, Some(&secure), 1.0).await.unwrap()
}

/// A client of the router on `port` holding `identity`'s credentials from `dir`.
async fn client(dir: &Path, identity: Identity, port: u16) -> zenoh::Session {
    let secure = Secure::load(dir, identity).unwrap();
    let net = NetArgs {
        connect: vec![tls(port)],
        ..NetArgs::default()
    };
    open_session(&net, Some(&secure), 1.0).await.unwrap()
}

/// A zenoh client configured by hand (no mergebed checks), giving up after 3 s.
fn raw_client(endpoint: &str, tls_keys: &[(&str, String)]) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    let mut set = |k: &str, v: &str| c.insert_json5(k, v).unwrap();
    set("mode", r#""client""#);
    set("connect/endpoints", &format!(r#"["{endpoint}"]"#));
    set("connect/timeout_ms", "3000");
    set("listen/endpoints", "[]");
    set("scouting/multicast/enabled", "false");
    set("scouting/gossip/enabled", "false");
    for (k, v) in tls_keys {
        set(&format!("transport/link/tls/{k}"), v);
    }
    c
}

fn path_json(p: PathBuf) -> String {
    serde_json::to_string(&p.display().to_string()).unwrap()
}

/// Refusals the test process's router printed that concern `needle`.
fn refusals_about(needle: &str) -> Vec<String> {
    denials::seen()
        .into_iter()
        .filter(|l| l.contains(needle))
        .collect()
}

/// Waits (bounded) until `f` holds.
async fn until(what: &str, limit: Duration, f: impl Fn() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(t0.elapsed() < limit, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[test]
fn a_secure_lockstep_run_equals_the_insecure_one() {
    let dir = temp_dir("secure-equal");
    let plain = start_run(
        "lab-5-robots.toml",
        &dir.join("plain"),
        &["--listen", &format!("tcp/127.0.0.1:{}", free_port())],
    );
    let (status, _) = plain.wait(Duration::from_secs(120));
    assert!(status.success());
    // `--secure` alone: a fresh set in the run folder; the launcher is the TLS router.
    let secure = start_run(
        "lab-5-robots.toml",
        &dir.join("secure"),
        &["--secure", "--listen", &tls(free_port())],
    );
    let (status, stderr) = secure.wait(Duration::from_secs(120));
    assert!(status.success(), "{stderr}");
    assert_eq!(
        without_timing(report(&dir.join("secure"))),
        without_timing(report(&dir.join("plain")))
    );
    // The run's own processes were never refused anything.
    assert!(
        stderr.contains("secure run: mutual TLS on tls/127.0.0.1:"),
        "{stderr}"
    );
    assert!(!stderr.contains("mergebed router:"), "{stderr}");
    // The fresh set: every identity, private keys readable by their owner only, no CA key.
    let set = dir.join("secure/certs");
    let manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(set.join("manifest.json")).unwrap()).unwrap();
    let names: Vec<&str> = manifest["identities"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i["name"].as_str().unwrap())
        .collect();
    for id in [
        "launcher",
        "coordinator",
        "plant-0",
        "vehicle-1",
        "vehicle-5",
        "monitor",
    ] {
        assert!(names.contains(&id), "{id} in {names:?}");
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(set.join(format!("{id}.key")))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o077, 0, "{id}.key is private");
    }
    assert!(!set.join("ca.key").exists());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_without_a_certificate_or_from_another_ca_cannot_connect() {
    let dir = temp_dir("secure-gate");
    let ours = certs(&dir, "ours", &["--run-id", "gate", "--vehicles", "2"]);
    let theirs = certs(&dir, "theirs", &["--run-id", "gate", "--vehicles", "2"]);
    let port = free_port();
    let router = router(&ours, port).await;
    let key = "mergebed/gate/command/1";
    let got: Arc<Mutex<Vec<Vec<u8>>>> = Arc::default();
    let sink = got.clone();
    let _sub = router
        .declare_subscriber(key)
        .callback(move |s| {
            sink.lock()
                .unwrap()
                .push(s.payload().to_bytes().into_owned())
        })
        .await
        .unwrap();

    let ca = ("root_ca_certificate", path_json(ours.join("ca.pem")));
    let mtls = ("enable_mtls", "true".to_string());
    let with_cert = |set: &Path, id: &str| {
        vec![
            ca.clone(),
            mtls.clone(),
            (
                "connect_certificate",
                path_json(set.join(format!("{id}.pem"))),
            ),
            (
                "connect_private_key",
                path_json(set.join(format!("{id}.key"))),
            ),
        ]
    };
    let refused = [
        // Plain TCP to the TLS port.
        (
            "plain tcp",
            raw_client(&format!("tcp/127.0.0.1:{port}"), &[]),
        ),
        // TLS that trusts the router, but shows no certificate.
        (
            "no certificate",
            raw_client(&tls(port), std::slice::from_ref(&ca)),
        ),
        // A vehicle certificate of another CA (same run id, same name).
        (
            "another CA",
            raw_client(&tls(port), &with_cert(&theirs, "vehicle-1")),
        ),
    ];
    let before = denials::count();
    let attempts = refused
        .into_iter()
        .map(|(what, config)| async move { (what, zenoh::open(config).await.map(|s| s.zid())) });
    for (what, result) in futures_join(attempts).await {
        assert!(result.is_err(), "{what}: connected");
    }
    // The router said so (a TLS handshake it did not accept, for both TLS attempts).
    let tls_refusals = denials::seen()
        .into_iter()
        .filter(|l| l.starts_with("TLS connection refused"))
        .count();
    assert!(denials::count() >= before + 2, "{:?}", denials::seen());
    assert!(tls_refusals >= 2, "{:?}", denials::seen());

    // A vehicle certificate may not serve as the router: a client refuses it.
    let fake_port = free_port();
    let mut fake = zenoh::Config::default();
    for (k, v) in [
        ("mode", r#""router""#.to_string()),
        ("listen/endpoints", format!(r#"["{}"]"#, tls(fake_port))),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
        (
            "transport/link/tls/root_ca_certificate",
            path_json(ours.join("ca.pem")),
        ),
        ("transport/link/tls/enable_mtls", "true".into()),
        (
            "transport/link/tls/listen_certificate",
            path_json(ours.join("vehicle-2.pem")),
        ),
        (
            "transport/link/tls/listen_private_key",
            path_json(ours.join("vehicle-2.key")),
        ),
    ] {
        fake.insert_json5(k, &v).unwrap();
    }
    let fake = zenoh::open(fake).await.unwrap();
    let to_fake = raw_client(&tls(fake_port), &with_cert(&ours, "coordinator"));
    assert!(
        zenoh::open(to_fake).await.is_err(),
        "a vehicle posed as router"
    );
    fake.close().await.unwrap();

    // The control: the right certificate connects and its message arrives, so the refusals
    // above are the certificates', not a broken router.
    let good = zenoh::open(raw_client(&tls(port), &with_cert(&ours, "vehicle-1")))
        .await
        .unwrap();
    good.put(key, vec![7u8]).await.unwrap();
    until("vehicle 1's command", Duration::from_secs(10), || {
        got.lock().unwrap().as_slice() == [vec![7u8]]
    })
    .await;
    good.close().await.unwrap();
    router.close().await.unwrap();
}

/// Awaits every future, concurrently.
async fn futures_join<F>(fs: impl IntoIterator<Item = F>) -> Vec<F::Output>
where
    F: std::future::Future + Send + 'static,
    F::Output: Send + 'static,
{
    let handles: Vec<_> = fs.into_iter().map(tokio::spawn).collect();
    let mut out = Vec::new();
    for h in handles {
        out.push(h.await.unwrap());
    }
    out
}

/// Subscribes `session` to `keys`; every sample delivered comes out of the receiver as (key,
/// payload), for as long as the subscribers are kept.
async fn samples_of(
    session: &zenoh::Session,
    keys: impl IntoIterator<Item = String>,
) -> (
    tokio::sync::mpsc::UnboundedReceiver<(String, Vec<u8>)>,
    Vec<zenoh::pubsub::Subscriber<()>>,
) {
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    let mut subs = Vec::new();
    for key in keys {
        let tx = tx.clone();
        subs.push(
            session
                .declare_subscriber(key)
                .callback(move |s| {
                    let _ = tx.send((
                        s.key_expr().as_str().to_string(),
                        s.payload().to_bytes().into_owned(),
                    ));
                })
                .await
                .unwrap(),
        );
    }
    (rx, subs)
}

/// A certificate set for a two-plant lab-5 run with a fresh run id: (run id, set, `--secure=`).
fn two_plant_set(dir: &Path, name: &str) -> (String, PathBuf, String) {
    let run_id = format!("{name}-{}", std::process::id());
    let lab = scenario_path("lab-5-robots.toml").display().to_string();
    let set = certs(
        dir,
        "certs",
        &["--run-id", &run_id, "--scenario", &lab, "--plants", "2"],
    );
    let set_arg = format!("--secure={}", set.display());
    (run_id, set, set_arg)
}

/// The rogue's next sample, `None` once the run ends; bounded: 60 s of silence or 120 s since
/// `t0` fail the test.
async fn next_before_end(
    rx: &mut tokio::sync::mpsc::UnboundedReceiver<(String, Vec<u8>)>,
    t0: Instant,
) -> Option<(String, Vec<u8>)> {
    let next = tokio::time::timeout(Duration::from_secs(60), rx.recv()).await;
    let (key, bytes) = next.expect("the run went quiet").unwrap();
    assert!(t0.elapsed() < Duration::from_secs(120));
    (!key.ends_with("/sync/end")).then_some((key, bytes))
}

/// Publishes a forged message on its key, to remote subscribers only (a forged end must not end
/// the rogue's own loop).
async fn forge(rogue: &zenoh::Session, keys: &Keys, message: &Message) {
    rogue
        .put(keys.of(message), wire::encode(message))
        .allowed_destination(zenoh::sample::Locality::Remote)
        .await
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rogue_holding_vehicle_2s_certificate_changes_nothing() {
    let dir = temp_dir("secure-rogue");
    let (run_id, set, set_arg) = two_plant_set(&dir, "rogue");

    // The unattacked run: the launcher is the router.
    let clean = start_run(
        "lab-5-robots.toml",
        &dir.join("clean"),
        &[&set_arg, "--plants", "2", "--listen", &tls(free_port())],
    );
    let (status, stderr) = clean.wait(Duration::from_secs(120));
    assert!(status.success(), "{stderr}");

    // The attacked run: the test's router, the rogue connected before the run starts.
    let port = free_port();
    let router = router(&set, port).await;
    let rogue = client(&set, Identity::Vehicle(2), port).await;
    let keys = Keys::new(&run_id);
    let root = keys.root().to_string();
    // Its own inputs (vehicle 2's `Go`s, which carry its measurements in lockstep, and the end)
    // are delivered; vehicle 3's are not.
    let (mut rx, subs) = samples_of(
        &rogue,
        [
            format!("{root}/sync/go/2"),
            format!("{root}/sync/go/3"),
            format!("{root}/sync/end"),
        ],
    )
    .await;
    let run = start_run(
        "lab-5-robots.toml",
        &dir.join("attacked"),
        &[&set_arg, "--plants", "2", "--connect", &tls(port)],
    );
    // On each of vehicle 2's `Go`s (up to 30), forge vehicle 3's command and state report, a
    // neighbour update for it, and the coordinator's end of the run.
    let mut seen_2 = 0;
    let mut seen_3 = 0;
    let mut attacks = 0;
    let mut last = None;
    let t0 = Instant::now();
    loop {
        let Some((key, bytes)) = next_before_end(&mut rx, t0).await else {
            break;
        };
        if key.ends_with("/sync/go/3") {
            seen_3 += 1;
            continue;
        }
        seen_2 += 1;
        let Ok(Message::Sync(Sync::Go { own, .. })) = wire::decode(&bytes) else {
            panic!("vehicle 2's Go does not decode");
        };
        last = own.or(last);
        let Some(m) = last else { continue };
        if attacks >= 30 {
            continue;
        }
        let forged = [
            Message::Command(Command {
                vehicle: 3,
                tick: m.tick,
                u: -9.0,
                stamp_us: 0,
            }),
            Message::StateReport(StateReport {
                vehicle: 3,
                tick: m.tick,
                seq: 1,
                t: m.t,
                x: m.x + 1.0,
                v: 0.0,
            }),
            Message::NeighbourUpdate(NeighbourUpdate {
                to: 3,
                about: 2,
                neighbour: Neighbour::Leader,
                tick: m.tick,
                seq: 1,
                t: m.t,
                x: m.x - 50.0,
                v: 0.0,
            }),
            Message::Sync(Sync::End { tick: m.tick }),
        ];
        for f in &forged {
            forge(&rogue, &keys, f).await;
        }
        attacks += 1;
    }
    let (status, stderr) = run.wait(Duration::from_secs(120));
    assert!(status.success(), "{stderr}");
    assert!(attacks >= 5, "the rogue attacked {attacks} times only");
    assert_eq!(seen_3, 0, "the rogue read vehicle 3's Go");
    assert!(seen_2 > 0);

    // Nothing it forged reached anyone: the attacked run is the clean run.
    let attacked = report(&dir.join("attacked"));
    assert_eq!(
        without_timing(attacked.clone()),
        without_timing(report(&dir.join("clean")))
    );
    // Commands, reports and neighbour updates have one receiver each: every one received was
    // sent by the run, and no role had anything to refuse.
    for channel in ["command", "state", "neighbour"] {
        let c = &attacked["messages"][channel];
        assert_eq!(c["received"], c["sent"], "{channel}: {c}");
    }
    for channel in [
        "measurement",
        "command",
        "state",
        "neighbour",
        "index",
        "sync",
    ] {
        let c = &attacked["messages"][channel];
        assert_eq!(c["rejected"], 0, "{channel}: {c}");
    }
    assert_eq!(comparable(attacked), sim_comparable("lab-5-robots.toml", 2));
    // The router refused each forgery, and the eavesdropping subscription, naming vehicle 2.
    for what in [
        format!("Put (ingress) on {root}/command/3"),
        format!("Put (ingress) on {root}/state/3"),
        format!("Put (ingress) on {root}/neighbour/3"),
        format!("Put (ingress) on {root}/sync/end"),
        format!("Subscriber (ingress) on {root}/sync/go/3"),
    ] {
        let lines = refusals_about(&what);
        assert!(
            !lines.is_empty(),
            "no refusal of {what}: {:?}",
            denials::seen()
        );
        assert!(
            lines
                .iter()
                .any(|l| l.contains("vehicle-2") || l.contains("cached")),
            "{lines:?}"
        );
    }
    assert!(refusals_about(&format!("Put (ingress) on {root}/command/3")).len() >= attacks);
    drop(subs);
    rogue.close().await.unwrap();
    router.close().await.unwrap();
}

/// In lockstep the measurements travel inside the plants' `Instant`s, which the router's rules
/// cannot look into: a session holding plant 1's certificate may publish on
/// `sync/instant/1`, but the coordinator refuses an `Instant` there that measures plant 0's
/// vehicle 1. Without that check a forged `Instant` would count as plant 1's and start (or
/// misplace) an instant, and the run would differ or stall.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rogue_plant_cannot_measure_another_plants_vehicle() {
    let dir = temp_dir("secure-rogue-plant");
    let (run_id, set, set_arg) = two_plant_set(&dir, "rogue-plant");
    let port = free_port();
    let router = router(&set, port).await;
    // Round robin over two plants: vehicle 1 is plant 0's.
    let rogue = client(&set, Identity::Plant(1), port).await;
    let keys = Keys::new(&run_id);
    let root = keys.root();
    let (mut rx, subs) = samples_of(
        &rogue,
        [format!("{root}/sync/done"), format!("{root}/sync/end")],
    )
    .await;
    let run = start_run(
        "lab-5-robots.toml",
        &dir.join("attacked"),
        &[&set_arg, "--plants", "2", "--connect", &tls(port)],
    );
    // After each `Done` (up to 30), an `Instant` of plant 1 for each of the next two ticks (the
    // next instant is one of them), measuring vehicle 1.
    let mut attacks = 0;
    let t0 = Instant::now();
    loop {
        let Some((_, bytes)) = next_before_end(&mut rx, t0).await else {
            break;
        };
        let Ok(Message::Sync(Sync::Done { tick, .. })) = wire::decode(&bytes) else {
            panic!("a Done does not decode");
        };
        if attacks >= 30 {
            continue;
        }
        for tick in [tick + 1, tick + 2] {
            let forged = Message::Sync(Sync::Instant {
                plant: 1,
                tick,
                measured: vec![Measurement {
                    vehicle: 1,
                    road: Road::Main,
                    tick,
                    t: tick as f64 / 60.0,
                    x: 0.0,
                    v: 0.0,
                    departed: false,
                    stamp_us: 0,
                }],
                finished: false,
            });
            forge(&rogue, &keys, &forged).await;
            attacks += 1;
        }
    }
    let (status, stderr) = run.wait(Duration::from_secs(120));
    assert!(status.success(), "{stderr}");
    assert!(attacks >= 10, "the rogue attacked {attacks} times only");
    let attacked = report(&dir.join("attacked"));
    // Every forgery reached the coordinator and was refused as not plant 1's to measure ...
    let sync = &attacked["messages"]["sync"];
    assert_eq!(sync["rejected"], attacks, "{sync}");
    assert_eq!(sync["rejected_by_reason"]["not_mine"], attacks, "{sync}");
    // ... and changed nothing: the run is the simulator's.
    assert_eq!(comparable(attacked), sim_comparable("lab-5-robots.toml", 2));
    // Its recording replays: the replayed coordinator refuses the forgeries too (the header
    // keeps the plant owners).
    let replay = Process::new(mergebed_bin())
        .arg("replay")
        .arg(dir.join("attacked").join("run.mcap"))
        .output()
        .unwrap();
    assert!(
        replay.status.success(),
        "{}",
        String::from_utf8_lossy(&replay.stdout)
    );
    drop(subs);
    rogue.close().await.unwrap();
    router.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_monitor_counts_every_message_and_cannot_publish() {
    let dir = temp_dir("secure-monitor");
    let run_id = format!("monitor-{}", std::process::id());
    let lab = scenario_path("lab-5-robots.toml").display().to_string();
    let set = certs(&dir, "certs", &["--run-id", &run_id, "--scenario", &lab]);
    let port = free_port();
    let router = router(&set, port).await;
    let monitor = client(&set, Identity::Monitor, port).await;
    let keys = Keys::new(&run_id);
    let root = keys.root().to_string();
    let seen: Arc<Mutex<BTreeMap<Channel, u64>>> = Arc::default();
    let sink = seen.clone();
    let run_keys = keys.clone();
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<()>();
    let _sub = monitor
        .declare_subscriber(keys.everything())
        .callback(move |s| {
            if let Some(c) = run_keys.channel_of(s.key_expr().as_str()) {
                *sink.lock().unwrap().entry(c).or_default() += 1;
                let _ = tx.send(());
            }
        })
        .await
        .unwrap();
    let alive: Arc<Mutex<u64>> = Arc::default();
    let a = alive.clone();
    let _tokens = monitor
        .liveliness()
        .declare_subscriber(keys.liveliness_all())
        .callback(move |s| {
            if s.kind() == zenoh::sample::SampleKind::Put {
                *a.lock().unwrap() += 1;
            }
        })
        .await
        .unwrap();
    // A second monitor session tries to take part (so the first never counts its own puts).
    let meddler = client(&set, Identity::Monitor, port).await;

    let run = start_run(
        "lab-5-robots.toml",
        &dir.join("run"),
        &[
            &format!("--secure={}", set.display()),
            "--connect",
            &tls(port),
        ],
    );
    tokio::time::timeout(Duration::from_secs(60), rx.recv())
        .await
        .expect("the monitor saw nothing")
        .unwrap();
    let end = Message::Sync(Sync::End { tick: 1 });
    let command = Message::Command(Command {
        vehicle: 1,
        tick: 1,
        u: 5.0,
        stamp_us: 0,
    });
    for m in [&end, &command] {
        meddler.put(keys.of(m), wire::encode(m)).await.unwrap();
    }
    let token = meddler
        .liveliness()
        .declare_token(format!("{root}/alive/vehicle/1"))
        .await
        .unwrap();
    let (status, stderr) = tokio::task::spawn_blocking(move || run.wait(Duration::from_secs(120)))
        .await
        .unwrap();
    assert!(status.success(), "{stderr}");
    let r = report(&dir.join("run"));
    // The meddling changed nothing.
    assert_eq!(
        comparable(r.clone()),
        sim_comparable("lab-5-robots.toml", 1)
    );
    // Every message of the run, as the report counts them, and nothing more.
    until(
        "the monitor's last messages",
        Duration::from_secs(10),
        || {
            seen.lock()
                .unwrap()
                .get(&Channel::Sync)
                .copied()
                .unwrap_or(0)
                >= r["messages"]["sync"]["sent"].as_u64().unwrap()
        },
    )
    .await;
    let seen = seen.lock().unwrap().clone();
    // (`control` is absent from a run without external controllers: 0 sent.)
    for c in Channel::ALL {
        let sent = r["messages"][c.name()]["sent"].as_u64().unwrap_or(0);
        assert_eq!(seen.get(&c).copied().unwrap_or(0), sent, "{c}");
    }
    // Everyone's liveliness token (coordinator, plant, five vehicles), not the meddler's.
    assert_eq!(*alive.lock().unwrap(), 7);
    for what in [
        format!("Put (ingress) on {root}/sync/end"),
        format!("Put (ingress) on {root}/command/1"),
        format!("Liveliness Token (ingress) on {root}/alive/vehicle/1"),
    ] {
        assert!(
            !refusals_about(&what).is_empty(),
            "no refusal of {what}: {:?}",
            denials::seen()
        );
    }
    drop(token);
    meddler.close().await.unwrap();
    monitor.close().await.unwrap();
    router.close().await.unwrap();
}

#[test]
fn secure_mode_cannot_be_half_configured() {
    let dir = temp_dir("secure-cli");
    let set = certs(&dir, "certs", &["--run-id", "cli", "--vehicles", "5"]);
    let lab = scenario_path("lab-5-robots.toml");
    // `expect`: the error's code, or for the two errors nobody branches on, its text.
    let fails = |args: &[&str], expect: &str| {
        let o = Process::new(mergebed_bin()).args(args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        match error_code(&err) {
            Some(code) => assert_eq!(code, expect, "{args:?}: {err}"),
            None => assert!(
                err.contains(expect),
                "{args:?}: expected `{expect}` in: {err}"
            ),
        }
    };
    let s = set.display().to_string();
    let l = lab.display().to_string();
    let role = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = [
            "--scenario",
            &l,
            "--secure",
            &s,
            "--connect",
            "tls/127.0.0.1:1",
        ]
        .iter()
        .map(|x| x.to_string())
        .collect();
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    let with = |cmd: &str, extra: &[&str]| -> Vec<String> {
        let mut v = vec![cmd.to_string()];
        v.extend(role(extra));
        v
    };
    let run = |v: Vec<String>, expect: &str| {
        let refs: Vec<&str> = v.iter().map(String::as_str).collect();
        fails(&refs, expect);
    };
    run(
        with("vehicle", &["--run-id", "cli", "--id", "6"]),
        "secure-missing-identity",
    );
    run(
        with("vehicle", &["--run-id", "other", "--id", "1"]),
        "secure-wrong-run",
    );
    run(
        with("coordinator", &["--run-id", "cli", "--plants", "2"]),
        "secure-wrong-run",
    );
    run(
        with("plant", &["--run-id", "cli", "--vehicles", "1,2"]),
        "not-its-vehicles",
    );
    std::fs::rename(set.join("vehicle-2.key"), dir.join("moved.key")).unwrap();
    run(
        with("vehicle", &["--run-id", "cli", "--id", "2"]),
        "secure-missing-identity",
    );
    fails(
        &[
            "vehicle",
            "--run-id",
            "cli",
            "--scenario",
            &l,
            "--secure",
            &s,
            "--id",
            "1",
            "--connect",
            "tcp/127.0.0.1:1",
        ],
        "secure-link",
    );
    fails(
        &[
            "vehicle",
            "--run-id",
            "cli",
            "--scenario",
            &l,
            "--secure",
            &s,
            "--id",
            "1",
            "--listen",
            "tls/127.0.0.1:1",
        ],
        "secure-link",
    );
    fails(
        &[
            "vehicle",
            "--run-id",
            "cli",
            "--scenario",
            &l,
            "--secure",
            &s,
            "--id",
            "1",
            "--connect",
            "tls/10.1.2.3:1",
        ],
        "secure-link",
    );
    let out = dir.join("out").display().to_string();
    fails(
        &[
            "run",
            &l,
            "--out",
            &out,
            "--secure",
            "--connect",
            "tls/127.0.0.1:1",
        ],
        "secure-link",
    );
    let none = format!("--secure={}", dir.join("none").display());
    fails(&["run", &l, "--out", &out, &none], "secure-bad-set");
    fails(&["run", "--out", &out, "--secure", &s], "write --secure=");
    assert!(
        !dir.join("out").exists(),
        "nothing is written for a refused run"
    );
    fails(
        &["certs", "--run-id", "x", "--out", &s, "--vehicles", "2"],
        "not empty",
    );
}
