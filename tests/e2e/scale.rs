//! Scale: lockstep barriers that skip the vehicles with nothing to decide, many vehicle roles
//! in one process, the crowd scenario.

use crate::support::{load, quick, scenario_path};
use mergebed_common::scenario::Scenario;
use mergebed_protocol::Mode;
use mergebed_sim::bus;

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

/// The most intervals [t0, t_cross) that overlap: vehicles in the zone at once, from the
/// per-vehicle report (an independent count of what `max_in_zone` counts from the true states).
fn overlap(r: &mergebed_common::report::Report) -> usize {
    let mut edges: Vec<(f64, i32)> = Vec::new();
    for v in &r.per_vehicle {
        edges.push((v.t0, 1));
        edges.push((v.t_cross.expect("every vehicle crossed"), -1));
    }
    // At equal times a crossing comes before an entry.
    edges.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let (mut now, mut most) = (0i32, 0i32);
    for (_, d) in edges {
        now += d;
        most = most.max(now);
    }
    most as usize
}

#[test]
fn max_in_zone_counts_the_bodies_between_entry_and_the_merging_point() {
    // lab-5: vehicle 1 crosses at ~3.96 s, before vehicle 5 enters at 5.4 s, when 2, 3 and 4
    // are still in the zone: four at once.
    let r = bus::run(&load("lab-5-robots.toml"), &quick(Mode::Event)).report;
    assert_eq!(r.max_in_zone, 4);
    assert_eq!(r.max_in_zone, overlap(&r));
    // Two robots, and a third that enters long after both crossed: two at once.
    let text = std::fs::read_to_string(scenario_path("lab-2-robots.toml")).unwrap();
    let three = text.replace(
        "  { road = \"merge\", t = 0.3, v0 = 0.8 },\n",
        "  { road = \"merge\", t = 0.3, v0 = 0.8 },\n  { road = \"main\", t = 20.0, v0 = 0.6 },\n",
    );
    assert_ne!(text, three, "the lab-2 arrivals changed: update this test");
    let r = bus::run(&Scenario::from_toml(&three).unwrap(), &quick(Mode::Event)).report;
    assert_eq!((r.vehicles, r.completed), (3, 3));
    assert_eq!(r.max_in_zone, 2);
    assert_eq!(r.max_in_zone, overlap(&r));
}

#[test]
fn crowd_puts_more_than_a_hundred_vehicles_in_the_zone_at_once() {
    let s = load("crowd.toml");
    s.check_plants(1).unwrap();
    assert!(
        s.check_plants(2).is_err(),
        "when-safe insertion needs one plant"
    );
    let r = bus::run(&s, &quick(Mode::Event)).report;
    assert!(r.max_in_zone >= 100, "max_in_zone {}", r.max_in_zone);
    assert_eq!(r.completed, r.vehicles);
    assert_eq!(
        r.safety.violations_controller, 0,
        "{:?}",
        r.safety.violating
    );
    assert!(!r.stalled);
}
