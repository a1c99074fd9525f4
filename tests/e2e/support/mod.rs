//! Helpers shared by the end-to-end tests in this folder (test targets of the `mergebed`
//! package, so that `cargo test` builds the binary they start).

#![allow(dead_code)] // each test file uses its own subset

use mergebed_common::scenario::Scenario;
use mergebed_protocol::Mode;
use mergebed_sim::bus::{self, SimOptions};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The `mergebed` binary cargo built for this test run.
/// The exit code of a run that was interrupted (`mergebed --help`, "Exit codes"); an error is 2.
pub const INTERRUPTED: i32 = 3;

pub fn mergebed_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_mergebed"))
}

/// The repository's scenario folder.
pub fn scenario_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../scenarios")
        .join(name)
}

/// A test's own temporary folder: removed when the test passes (when the folder is dropped
/// outside a panic), kept and named on stderr when it fails, so that what the failed run wrote
/// can be read.
pub struct TestDir {
    path: PathBuf,
}

impl TestDir {
    /// The folder of a fixture that several tests share for the whole run (a recording made
    /// once): kept, as no one test owns it.
    pub fn shared(self) -> PathBuf {
        let path = self.path.clone();
        std::mem::forget(self);
        path
    }
}

impl std::ops::Deref for TestDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<Path> for TestDir {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<std::ffi::OsStr> for TestDir {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.path.as_os_str()
    }
}

impl Drop for TestDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("test failed: its folder is kept at {}", self.path.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// A fresh temporary folder for one test (see [`TestDir`]).
pub fn temp_dir(label: &str) -> TestDir {
    let path = std::env::temp_dir().join(format!("mergebed-test-{label}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&path);
    std::fs::create_dir_all(&path).expect("create temp dir");
    TestDir { path }
}

#[test]
fn a_test_folder_goes_when_its_test_passes_and_stays_when_it_fails() {
    let passed = temp_dir("support-passed");
    std::fs::write(passed.join("f"), "x").unwrap();
    let path = passed.to_path_buf();
    drop(passed);
    assert!(!path.exists(), "{} is left behind", path.display());
    let failed = std::panic::catch_unwind(|| {
        let dir = temp_dir("support-failed");
        let path = dir.to_path_buf();
        std::fs::write(dir.join("f"), "x").unwrap();
        // Hand the path out through the panic, as a failing test does with its folder.
        std::panic::panic_any(path)
    })
    .unwrap_err();
    let path = failed.downcast::<PathBuf>().unwrap();
    assert!(path.join("f").exists(), "a failed test's folder is kept");
    std::fs::remove_dir_all(*path).unwrap();
}

/// A TCP port free on loopback now (below the ephemeral range: see `net::free_port`).
pub fn free_port() -> u16 {
    mergebed_net::free_port().unwrap()
}

/// A report without what a Zenoh run may differ in from `sim`: timing, the clock, the sync
/// channel (lockstep's barriers; the in-process bus needs none).
pub fn comparable(mut v: Value) -> Value {
    let map = v.as_object_mut().unwrap();
    map.remove("timing");
    map.remove("clock");
    map["messages"].as_object_mut().unwrap().remove("sync");
    v
}

/// A repository scenario, validated.
pub fn load(name: &str) -> Scenario {
    let text = std::fs::read_to_string(scenario_path(name)).unwrap();
    Scenario::from_toml(&text).unwrap()
}

/// Simulator options for `mode` without the per-sample traces (the tests read the report).
pub fn quick(mode: Mode) -> SimOptions {
    let mut o = SimOptions::new(mode);
    o.keep_traces = false;
    o
}

/// The in-process simulator's report of a repository scenario, as JSON.
pub fn sim_report(name: &str, mode: Mode) -> Value {
    serde_json::to_value(bus::run(&load(name), &quick(mode)).report).unwrap()
}

/// A TCP endpoint on loopback.
pub fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// A Zenoh router of the test's own on a free loopback port (scouting off), for runs to
/// `--connect` to, and that port. A port free when checked can still be taken before zenoh binds
/// it (seen twice in full-suite runs): the router then says who holds it, on stderr, and tries
/// another, at most five.
pub async fn test_router() -> (zenoh::Session, u16) {
    let mut last = String::new();
    for _ in 0..5 {
        let port = free_port();
        let mut config = zenoh::Config::default();
        for (key, value) in [
            ("mode", r#""router""#.to_string()),
            ("listen/endpoints", format!(r#"["{}"]"#, endpoint(port))),
            ("scouting/multicast/enabled", "false".to_string()),
            ("scouting/gossip/enabled", "false".to_string()),
        ] {
            config.insert_json5(key, &value).unwrap();
        }
        match zenoh::open(config).await {
            Ok(session) => return (session, port),
            Err(e) => {
                let held = std::process::Command::new("ss")
                    .args(["-tanp"])
                    .output()
                    .map(|o| {
                        String::from_utf8_lossy(&o.stdout)
                            .lines()
                            .filter(|l| l.contains(&format!(":{port} ")))
                            .collect::<Vec<_>>()
                            .join("\n")
                    })
                    .unwrap_or_default();
                eprintln!("test router: port {port} refused ({e}); sockets on it:\n{held}");
                last = e.to_string();
            }
        }
    }
    panic!("no test router on five free ports: {last}");
}

/// The command `mergebed run SCENARIO --out OUT EXTRA...` (stdout discarded, stderr inherited),
/// for a test to add to (its environment, say) before it starts it.
pub fn run_command(scenario: &Path, out: &Path, extra: &[&str]) -> Command {
    let mut cmd = Command::new(mergebed_bin());
    cmd.arg("run")
        .arg(scenario)
        .arg("--out")
        .arg(out)
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::null());
    cmd
}

/// Starts [`run_command`].
pub fn start_run(scenario: &Path, out: &Path, extra: &[&str]) -> Child {
    run_command(scenario, out, extra)
        .spawn()
        .expect("start mergebed run")
}

/// Waits for `child` at most `limit`; kills it and fails the test after that.
pub fn wait(mut child: Child, limit: Duration) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            panic!("mergebed did not finish within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A run folder's report.json.
pub fn report(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap()
}

/// A process's output as text.
/// The stable code of the last error a mergebed process printed (`error[CODE]: ...`; see
/// docs/errors.md), if it printed one with a code.
pub fn error_code(stderr: &str) -> Option<String> {
    stderr
        .lines()
        .rev()
        .find_map(|l| l.strip_prefix("error[")?.split_once("]: "))
        .map(|(code, _)| code.to_string())
}

pub fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// mergebed processes still running whose command line mentions `needle`.
pub fn leftovers(needle: &str) -> Vec<String> {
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

/// What the run's processes refused, per channel and reason (`"state.not_in_queue": 4`): in a
/// run of legitimate members only, nothing.
pub fn refused(report: &Value) -> std::collections::BTreeMap<String, u64> {
    let mut out = std::collections::BTreeMap::new();
    for (channel, counts) in report["messages"].as_object().unwrap() {
        if let Some(reasons) = counts["rejected_by_reason"].as_object() {
            for (why, n) in reasons {
                out.insert(format!("{channel}.{why}"), n.as_u64().unwrap());
            }
        }
    }
    out
}

/// A Foxglove WebSocket client (subprotocol `foxglove.sdk.v1`) of the live view on `addr`,
/// retried until the server answers (it comes up before the run's processes) or `deadline`.
pub async fn foxglove_client(
    addr: &str,
    deadline: tokio::time::Instant,
) -> tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>> {
    use tokio_tungstenite::tungstenite::{client::IntoClientRequest, http::HeaderValue};
    loop {
        let mut req = format!("ws://{addr}").into_client_request().unwrap();
        req.headers_mut().insert(
            "sec-websocket-protocol",
            HeaderValue::from_static("foxglove.sdk.v1"),
        );
        match tokio_tungstenite::connect_async(req).await {
            Ok((ws, _)) => return ws,
            Err(e) => {
                assert!(
                    tokio::time::Instant::now() < deadline,
                    "no Foxglove server on {addr}: {e}"
                );
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    }
}
