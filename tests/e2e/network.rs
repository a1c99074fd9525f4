//! The emulated network (`[network]`): loss, delay, jitter and partitions decided by the roles
//! themselves, so that the simulator and a lockstep run over real Zenoh sessions lose and delay
//! exactly the same messages, and a faulty run is still reproducible from its seed.

use crate::support::{
    comparable, endpoint, free_port, load, quick, report, scenario_path, start_run, temp_dir, wait,
};
use mergebed_protocol::Mode;
use mergebed_sim::bus;
use serde_json::Value;
use std::time::Duration;

/// Every kind of fault at once: V2I loss with delay and jitter, late commands, lost
/// measurements, and vehicle 3 cut off from the coordinator for two seconds.
const FAULTS: [&str; 6] = [
    "network.loss=0.1",
    "network.delay_s=0.1",
    "network.jitter_s=0.05",
    "network.channels.command.delay_s=0.05",
    "network.channels.measurement.loss=0.05",
    "network.partitions=[{vehicles=[3],from_s=2,to_s=4}]",
];

fn sim(name: &str, mode: Mode, sets: &[&str]) -> Value {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    let scenario = load(name).with_overrides(&sets).unwrap();
    serde_json::to_value(bus::run(&scenario, &quick(mode)).report).unwrap()
}

fn count(r: &Value, channel: &str, what: &str) -> u64 {
    r["messages"][channel][what].as_u64().unwrap()
}

#[test]
fn lockstep_with_loss_delay_and_a_partition_equals_sim_with_the_same_seed() {
    for (mode, flag) in [(Mode::Event, "event"), (Mode::Time, "time")] {
        let dir = temp_dir(&format!("network-lockstep-{flag}"));
        let mut args = vec![
            "--mode".to_string(),
            flag.into(),
            "--listen".into(),
            endpoint(free_port()),
            "--no-record".into(),
        ];
        for f in FAULTS {
            args.extend(["--set".to_string(), f.to_string()]);
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let child = start_run(&scenario_path("lab-5-robots.toml"), &dir, &args);
        assert!(wait(child, Duration::from_secs(120)).success(), "{flag}");
        let got = report(&dir);
        let want = sim("lab-5-robots.toml", mode, &FAULTS);
        // The faults did happen, on every channel they were set on...
        for channel in ["state", "neighbour", "measurement"] {
            assert!(count(&want, channel, "dropped") > 0, "{flag}: {channel}");
        }
        for channel in ["state", "neighbour", "command"] {
            assert!(count(&want, channel, "delayed") > 0, "{flag}: {channel}");
        }
        assert!(
            want["network"]["partitions"][0]["dropped"]
                .as_u64()
                .unwrap()
                > 0
        );
        // ...and lockstep over Zenoh lost and delayed exactly the same messages.
        assert_eq!(comparable(got), comparable(want), "{flag}");
    }
}

#[test]
fn a_faulty_run_is_reproducible_from_its_network_seed() {
    let run = |seed: u64| {
        let seed = format!("network.seed={seed}");
        comparable(sim(
            "lab-5-robots.toml",
            Mode::Event,
            &["network.loss=0.2", "network.jitter_s=0.1", &seed],
        ))
    };
    let (a, b, c) = (run(1), run(1), run(2));
    assert_eq!(a, b);
    assert_ne!(
        a["messages"], c["messages"],
        "another seed loses other messages"
    );
    // The perfect network is untouched by the model: nothing dropped, nothing delayed.
    let clean = sim("lab-5-robots.toml", Mode::Event, &[]);
    assert_eq!(clean["network"]["perfect"], true);
    for (_, c) in clean["messages"].as_object().unwrap() {
        assert_eq!(
            (c["dropped"].as_u64(), c["delayed"].as_u64()),
            (Some(0), Some(0))
        );
    }
}

#[test]
fn dropped_counts_follow_the_model() {
    // Loss on the state channel only: a binomial count of what arrived there, nothing elsewhere.
    let r = sim(
        "table1-sparse.toml",
        Mode::Time,
        &["network.channels.state.loss=0.1"],
    );
    let (received, dropped) = (
        count(&r, "state", "received"),
        count(&r, "state", "dropped"),
    );
    let expected = received as f64 * 0.1;
    let sd = (received as f64 * 0.1 * 0.9).sqrt();
    assert!(
        (dropped as f64 - expected).abs() < 5.0 * sd,
        "{dropped} of {received} dropped, expected {expected:.0} +- {sd:.0}"
    );
    for channel in ["measurement", "command", "neighbour", "index"] {
        assert_eq!(count(&r, channel, "dropped"), 0, "{channel}");
    }
    // The coordinator sees the losses as gaps in each vehicle's report numbers: every loss but
    // those after a vehicle's last delivered report.
    let missed = r["network"]["missed_reports"].as_u64().unwrap();
    let vehicles = r["vehicles"].as_u64().unwrap();
    assert!(
        missed <= dropped && missed + vehicles >= dropped,
        "{missed} vs {dropped}"
    );

    // A partition of every vehicle over the whole run cuts every report, and says so.
    let all: Vec<String> = (1..=vehicles).map(|v| v.to_string()).collect();
    let cut = format!(
        "network.partitions=[{{vehicles=[{}],from_s=0,to_s=100000,channels=[\"state\"]}}]",
        all.join(",")
    );
    let r = sim("table1-sparse.toml", Mode::Event, &[&cut]);
    let received = count(&r, "state", "received");
    assert!(received > 0);
    assert_eq!(count(&r, "state", "dropped"), received);
    assert_eq!(r["network"]["partitions"][0]["dropped"], received);
    assert_eq!(count(&r, "neighbour", "dropped"), 0);
}

#[test]
fn event_triggered_control_stays_safe_under_v2i_loss_and_recovers_what_was_lost() {
    let r = sim("table1-sparse.toml", Mode::Event, &["network.loss=0.2"]);
    let n = &r["network"];
    assert_eq!(r["completed"], r["vehicles"]);
    assert_eq!(r["safety"]["violations_controller"], 0, "{}", r["safety"]);
    // Every recovery path was exercised: reports filled in from localization, gaps in the
    // updates seen by followers, relations taken from updates when the index update was lost.
    for key in ["filled_in", "missed_updates", "relations_adopted"] {
        assert!(n[key].as_u64().unwrap() > 0, "{key}: {n}");
    }
}

#[test]
fn a_realtime_run_with_faults_finishes_and_counts_them() {
    let dir = temp_dir("network-realtime");
    let port = endpoint(free_port());
    let child = start_run(
        &scenario_path("lab-5-robots.toml"),
        &dir,
        &[
            "--clock",
            "realtime",
            "--speed",
            "4",
            "--listen",
            &port,
            "--no-record",
            "--set",
            "network.loss=0.1",
            "--set",
            "network.delay_s=0.1",
            "--set",
            "network.channels.command.delay_s=0.05",
        ],
    );
    assert!(wait(child, Duration::from_secs(120)).success());
    let r = report(&dir);
    assert_eq!(r["completed"], 5);
    assert!(count(&r, "state", "dropped") > 0);
    assert!(count(&r, "command", "delayed") > 0);
    // A command's latency includes the emulated delay (0.05 s simulated = 12.5 ms at speed 4).
    let p50 = r["timing"]["latency_ms_p50"].as_f64().unwrap();
    assert!(p50 >= 12.0, "latency p50 {p50} ms");
}
