//! The ground-truth safety monitor: true b1 and b2 at every integration step.
//!
//! It is fed the true states of all bodies tick by tick (from one plant, or merged from several)
//! and keeps its own copy of the queue table, replayed from the same arrivals and crossings the
//! coordinator sees, so it knows each CAV's true i_p and i_c. Only CAVs inside the control zone
//! are constrained. A violation is an episode: a (vehicle, constraint) pair whose true margin goes
//! from >= 0 to < 0; the number of violating samples is kept too.

use crate::cbf::{b_merge, b_rear};
use crate::dynamics::State;
use crate::model::Model;
use crate::queue::QueueTable;
use mergebed_protocol::Road;
use mergebed_protocol::VehicleId;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// One body's true state at a tick.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TruthSample {
    pub vehicle: VehicleId,
    pub road: Road,
    pub state: State,
    /// Has crossed the merging point.
    pub departed: bool,
}

/// True margins of one CAV at one tick (`None`: no i_p / no i_c).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Margins {
    pub vehicle: VehicleId,
    pub rear: Option<f64>,
    pub merge: Option<f64>,
}

/// Margins are compared with this tolerance, so that round-off on an active constraint is not
/// counted as a violation.
const TOLERANCE: f64 = 1e-9;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafetySummary {
    pub min_b_rear: Option<f64>,
    pub min_b_merge: Option<f64>,
    pub violations: u64,
    pub violation_samples: u64,
    /// Per vehicle, the smallest true b1 and b2 it had.
    pub per_vehicle: BTreeMap<VehicleId, (Option<f64>, Option<f64>)>,
}

#[derive(Debug, Clone, Default)]
pub struct SafetyMonitor {
    queue: QueueTable,
    seen: BTreeSet<VehicleId>,
    departed: BTreeSet<VehicleId>,
    violating: BTreeSet<(VehicleId, u8)>,
    min_rear: Option<f64>,
    min_merge: Option<f64>,
    violations: u64,
    violation_samples: u64,
    per_vehicle: BTreeMap<VehicleId, (Option<f64>, Option<f64>)>,
}

fn fold_min(slot: &mut Option<f64>, value: f64) {
    *slot = Some(slot.map_or(value, |m| m.min(value)));
}

impl SafetyMonitor {
    pub fn new() -> SafetyMonitor {
        SafetyMonitor::default()
    }

    /// Observes all bodies at one tick; returns the true margins (b1, b2) of every constrained
    /// CAV at this tick. Arrivals at the same tick enter the queue in vehicle-id order (ids are
    /// arrival numbers), as at the coordinator.
    pub fn observe(&mut self, samples: &[TruthSample], m: &Model) -> Vec<Margins> {
        let mut sorted: Vec<&TruthSample> = samples.iter().collect();
        sorted.sort_by_key(|s| s.vehicle);
        for s in &sorted {
            if self.seen.insert(s.vehicle) {
                self.queue.arrive(s.vehicle, s.road);
            }
        }
        for s in &sorted {
            if s.departed && self.departed.insert(s.vehicle) {
                self.queue.depart(s.vehicle);
            }
        }
        let state_of = |id: VehicleId| -> Option<State> {
            sorted.iter().find(|s| s.vehicle == id).map(|s| s.state)
        };
        let mut margins = Vec::new();
        for s in sorted.iter().filter(|s| !s.departed) {
            let Some(place) = self.queue.place(s.vehicle) else {
                continue;
            };
            let rear = place
                .leader
                .and_then(state_of)
                .map(|lead| b_rear(s.state, lead, m));
            let merge = place
                .merge
                .and_then(state_of)
                .map(|other| b_merge(s.state, other, m));
            if let Some(b) = rear {
                self.record(s.vehicle, 0, b);
            }
            if let Some(b) = merge {
                self.record(s.vehicle, 1, b);
            }
            margins.push(Margins {
                vehicle: s.vehicle,
                rear,
                merge,
            });
        }
        margins
    }

    fn record(&mut self, vehicle: VehicleId, constraint: u8, b: f64) {
        let entry = self.per_vehicle.entry(vehicle).or_default();
        if constraint == 0 {
            fold_min(&mut self.min_rear, b);
            fold_min(&mut entry.0, b);
        } else {
            fold_min(&mut self.min_merge, b);
            fold_min(&mut entry.1, b);
        }
        if b < -TOLERANCE {
            self.violation_samples += 1;
            if self.violating.insert((vehicle, constraint)) {
                self.violations += 1;
            }
        } else {
            self.violating.remove(&(vehicle, constraint));
        }
    }

    pub fn summary(&self) -> SafetySummary {
        SafetySummary {
            min_b_rear: self.min_rear,
            min_b_merge: self.min_merge,
            violations: self.violations,
            violation_samples: self.violation_samples,
            per_vehicle: self.per_vehicle.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::Scenario;

    fn model() -> Model {
        let s = Scenario::from_toml(include_str!("../../scenarios/lab-5-robots.toml")).unwrap();
        Model::from_scenario(&s)
    }

    fn body(vehicle: VehicleId, road: Road, x: f64, v: f64) -> TruthSample {
        TruthSample {
            vehicle,
            road,
            state: State::new(x, v),
            departed: false,
        }
    }

    #[test]
    fn counts_episodes_not_samples() {
        let m = model();
        let mut mon = SafetyMonitor::new();
        // b1 of 2 behind 1: gap - 0.18 v - 0.15.
        mon.observe(
            &[body(1, Road::Main, 1.0, 0.5), body(2, Road::Main, 0.0, 0.5)],
            &m,
        );
        mon.observe(
            &[body(1, Road::Main, 1.0, 0.5), body(2, Road::Main, 0.8, 0.5)],
            &m,
        );
        mon.observe(
            &[
                body(1, Road::Main, 1.0, 0.5),
                body(2, Road::Main, 0.85, 0.5),
            ],
            &m,
        );
        mon.observe(
            &[
                body(1, Road::Main, 2.0, 0.5),
                body(2, Road::Main, 0.85, 0.5),
            ],
            &m,
        );
        let s = mon.summary();
        assert_eq!(s.violations, 1);
        assert_eq!(s.violation_samples, 2);
        assert!((s.min_b_rear.unwrap() - (0.15 - 0.09 - 0.15)).abs() < 1e-12);
        assert_eq!(s.min_b_merge, None);
    }

    #[test]
    fn merging_margin_uses_the_other_road() {
        let m = model();
        let mut mon = SafetyMonitor::new();
        mon.observe(
            &[
                body(1, Road::Main, 2.0, 0.5),
                body(2, Road::Merge, 1.0, 0.5),
            ],
            &m,
        );
        let s = mon.summary();
        let expect = 2.0 - 1.0 - 0.18 * 1.0 * 0.5 / 3.04 - 0.15;
        assert!((s.min_b_merge.unwrap() - expect).abs() < 1e-12);
        assert_eq!(s.violations, 0);
    }
}
