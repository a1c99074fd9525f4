//! Helpers shared by the end-to-end tests in this folder (test targets of the `mergebed`
//! package, so that `cargo test` builds the binary they start).

#![allow(dead_code)] // each test file uses its own subset

use mergebed::bus::{self, SimOptions};
use mergebed_common::scenario::Scenario;
use mergebed_protocol::Mode;
use serde_json::Value;
use std::path::PathBuf;

/// The `mergebed` binary cargo built for this test run.
pub fn mergebed_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_mergebed"))
}

/// The repository's scenario folder.
pub fn scenario_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../scenarios")
        .join(name)
}

/// A fresh temporary folder for one test.
pub fn temp_dir(label: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("mergebed-test-{label}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create temp dir");
    dir
}

/// A TCP port free on loopback now.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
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

/// The in-process simulator's report of a repository scenario, as JSON.
pub fn sim_report(name: &str, mode: Mode) -> Value {
    let text = std::fs::read_to_string(scenario_path(name)).unwrap();
    let s = Scenario::from_toml(&text).unwrap();
    let mut o = SimOptions::new(mode);
    o.keep_traces = false;
    serde_json::to_value(bus::run(&s, &o).report).unwrap()
}
