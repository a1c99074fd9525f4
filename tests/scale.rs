//! Scale: lockstep barriers that skip the vehicles with nothing to decide, many vehicle roles
//! in one process, the crowd scenario.

use mergebed::bus::{self, SimOptions};
use mergebed_common::scenario::Scenario;
use mergebed_protocol::Mode;
mod support;
use support::scenario_path;

fn load(name: &str) -> Scenario {
    let text = std::fs::read_to_string(scenario_path(name)).unwrap();
    Scenario::from_toml(&text).unwrap()
}

fn quick(mode: Mode) -> SimOptions {
    let mut o = SimOptions::new(mode);
    o.keep_traces = false;
    o
}

/// Dense traffic, small enough for CI: 16 vehicles, 0.6 veh/s per road, 1 s minimum headway
/// (followers and merges interact at most instants, so chains of `Go` are long).
fn dense_small() -> Scenario {
    load("table1-sparse.toml")
        .with_overrides(&[
            "arrivals.poisson.count=16".into(),
            "arrivals.poisson.rate_main=0.6".into(),
            "arrivals.poisson.rate_merge=0.6".into(),
            "arrivals.poisson.min_headway=1.0".into(),
        ])
        .unwrap()
}

/// The report without its sync channel (the only figure skipping may change).
fn without_sync(mut v: serde_json::Value) -> serde_json::Value {
    v["messages"].as_object_mut().unwrap().remove("sync");
    v
}

#[test]
fn skipping_vehicles_with_nothing_to_decide_changes_no_decision() {
    for (s, plants) in [
        (load("lab-5-robots-order2.toml"), 1),
        (load("lab-2-robots.toml"), 1),
        (dense_small(), 1),
        (dense_small(), 2),
    ] {
        for mode in [Mode::Event, Mode::Time] {
            let mut o = quick(mode);
            o.plants = plants;
            let skipping = bus::run(&s, &o).report;
            o.go_to_everyone = true;
            let everyone = bus::run(&s, &o).report;
            let what = format!("{} {mode:?} plants={plants}", s.name);
            assert_eq!(
                without_sync(skipping.deterministic_json()),
                without_sync(everyone.deterministic_json()),
                "{what}"
            );
            // The point of it: fewer barrier messages. How many fewer depends on how often a
            // vehicle has something to decide: on the lab runs (s = (0.10, 0.03) on a 3 m road)
            // own events are frequent and skipping saves ~40%; on the full-scale road they are
            // rare and it saves more than half.
            let (a, b) = (skipping.messages.sync.sent, everyone.messages.sync.sent);
            assert!(a < b, "{what}: sync {a} against {b}");
            if mode == Mode::Event {
                let factor = if s.name.starts_with("lab-") { 1.5 } else { 2.0 };
                assert!(
                    factor * (a as f64) < b as f64,
                    "{what}: sync {a} against {b}"
                );
            }
        }
    }
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(8))]
    /// The skipped instants leave some deliveries unordered by any barrier (a measurement nobody
    /// waited for); scrambling the order between senders on dense traffic still changes nothing.
    #[test]
    fn dense_traffic_delivery_order_never_changes_the_report(
        seed in proptest::prelude::any::<u64>(),
        time_driven in proptest::prelude::any::<bool>(),
        two_plants in proptest::prelude::any::<bool>(),
    ) {
        let s = dense_small();
        let mut o = quick(if time_driven { Mode::Time } else { Mode::Event });
        o.plants = if two_plants { 2 } else { 1 };
        let fifo = bus::run(&s, &o).report.deterministic_json();
        o.shuffle = Some(seed);
        let shuffled = bus::run(&s, &o).report.deterministic_json();
        proptest::prop_assert_eq!(fifo, shuffled);
    }
}
