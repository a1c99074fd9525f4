//! The ground-truth safety monitor: true b1 and b2 at every integration step, and every
//! violation classified.
//!
//! It is fed the true states of all bodies tick by tick (from one plant, or merged from several)
//! and keeps its own copy of the queue table, replayed from the same arrivals and crossings the
//! coordinator sees, so it knows each CAV's true leader and merge neighbour. Only CAVs inside the
//! control zone are constrained. A violation is an episode: a (vehicle, constraint) pair whose
//! true margin goes from >= 0 to < 0, until it is >= 0 again; the number of violating samples is
//! kept too.
//!
//! **Classes.** An episode is `unavoidable` when no admissible control of that vehicle could have
//! kept the constraint, given what its neighbour actually did: b1 and b2 both decrease with the
//! vehicle's own position and speed, and braking at u_min from its entry makes both as small as
//! any admissible control can, at every instant (a vehicle never reverses). So the monitor
//! replays each vehicle from its entry state under u_min, tick by tick, against its neighbours'
//! true states; if that replay violates the constraint during the episode, the episode was
//! unavoidable (typically: an entry too close behind a slower leader, or too soon after a faster
//! merge neighbour). Otherwise the controller could have kept it: `controller`. The replay is
//! the ideal double integrator: a plant with a drive lag or a slower actuation loop brakes later,
//! so with those the `unavoidable` count is a lower bound.

use crate::cbf::{b_merge, b_rear};
use crate::dynamics::{self, State};
use crate::model::Model;
use crate::queue::QueueTable;
use mergebed_protocol::{Road, VehicleId};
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

/// True margins of one CAV at one tick (`None`: no leader / no merge neighbour).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Margins {
    pub vehicle: VehicleId,
    pub rear: Option<f64>,
    pub merge: Option<f64>,
}

/// Margins are compared with this tolerance, so that round-off on an active constraint is not
/// counted as a violation.
const TOLERANCE: f64 = 1e-9;

/// Which safety constraint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Constraint {
    /// b1, with the leader.
    Rear,
    /// b2, with the merge neighbour.
    Merge,
}

/// Could any admissible control have kept the constraint?
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ViolationClass {
    /// Braking at u_min from entry would have kept it: the controller let it go.
    Controller,
    /// Even braking at u_min from entry violates it.
    Unavoidable,
}

/// One violation episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Violation {
    pub vehicle: VehicleId,
    pub constraint: Constraint,
    /// The neighbour the constraint is about.
    pub neighbour: VehicleId,
    /// First violating instant, s.
    pub t_start: f64,
    /// Last violating instant, s.
    pub t_end: f64,
    /// The smallest true margin during the episode, m.
    pub min_b: f64,
    pub class: ViolationClass,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafetySummary {
    pub min_b_rear: Option<f64>,
    pub min_b_merge: Option<f64>,
    pub violation_samples: u64,
    pub episodes: Vec<Violation>,
    /// Per vehicle, the smallest true b1 and b2 it had.
    pub per_vehicle: BTreeMap<VehicleId, (Option<f64>, Option<f64>)>,
}

impl SafetySummary {
    pub fn count(&self, class: ViolationClass) -> u64 {
        self.episodes.iter().filter(|e| e.class == class).count() as u64
    }
}

#[derive(Debug, Clone, Default)]
pub struct SafetyMonitor {
    queue: QueueTable,
    seen: BTreeSet<VehicleId>,
    departed: BTreeSet<VehicleId>,
    /// Each vehicle replayed from its entry under u_min.
    braking: BTreeMap<VehicleId, State>,
    /// Open episodes: index into `episodes`.
    open: BTreeMap<(VehicleId, Constraint), usize>,
    episodes: Vec<Violation>,
    min_rear: Option<f64>,
    min_merge: Option<f64>,
    violation_samples: u64,
    per_vehicle: BTreeMap<VehicleId, (Option<f64>, Option<f64>)>,
}

fn fold_min(slot: &mut Option<f64>, value: f64) {
    *slot = Some(slot.map_or(value, |m| m.min(value)));
}

/// One observation of a constraint: its true margin, and the margin of the braking replay.
struct Observed {
    vehicle: VehicleId,
    constraint: Constraint,
    neighbour: VehicleId,
    t: f64,
    b: f64,
    b_braking: f64,
}

impl SafetyMonitor {
    pub fn new() -> SafetyMonitor {
        SafetyMonitor::default()
    }

    /// Observes all bodies at one tick (every tick, in order; `t` is its time); returns the true
    /// margins (b1, b2) of every constrained CAV at this tick. Arrivals at the same tick enter
    /// the queue in vehicle-id order (ids are arrival numbers), as at the coordinator.
    pub fn observe(&mut self, t: f64, samples: &[TruthSample], m: &Model) -> Vec<Margins> {
        let mut sorted: Vec<&TruthSample> = samples.iter().collect();
        sorted.sort_by_key(|s| s.vehicle);
        for s in &sorted {
            if self.seen.insert(s.vehicle) {
                self.queue.arrive(s.vehicle, s.road);
                self.braking.insert(s.vehicle, s.state);
            } else if let Some(b) = self.braking.get_mut(&s.vehicle) {
                *b = dynamics::step(*b, m.u_min, m.timebase.dt, 0.0, m.v_max).state;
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
        let mut observed = Vec::new();
        for s in sorted.iter().filter(|s| !s.departed) {
            let Some(place) = self.queue.place(s.vehicle) else {
                continue;
            };
            let braking = self.braking[&s.vehicle];
            let mut margin = |neighbour: Option<VehicleId>,
                              constraint: Constraint,
                              b: fn(State, State, &Model) -> f64| {
                let id = neighbour?;
                let other = state_of(id)?;
                let value = b(s.state, other, m);
                observed.push(Observed {
                    vehicle: s.vehicle,
                    constraint,
                    neighbour: id,
                    t,
                    b: value,
                    b_braking: b(braking, other, m),
                });
                Some(value)
            };
            let rear = margin(place.leader, Constraint::Rear, b_rear);
            let merge = margin(place.merge, Constraint::Merge, b_merge);
            margins.push(Margins {
                vehicle: s.vehicle,
                rear,
                merge,
            });
        }
        for o in observed {
            self.record(o);
        }
        margins
    }

    fn record(&mut self, o: Observed) {
        let entry = self.per_vehicle.entry(o.vehicle).or_default();
        match o.constraint {
            Constraint::Rear => {
                fold_min(&mut self.min_rear, o.b);
                fold_min(&mut entry.0, o.b);
            }
            Constraint::Merge => {
                fold_min(&mut self.min_merge, o.b);
                fold_min(&mut entry.1, o.b);
            }
        }
        let key = (o.vehicle, o.constraint);
        if o.b >= -TOLERANCE {
            self.open.remove(&key);
            return;
        }
        self.violation_samples += 1;
        let unavoidable = o.b_braking < -TOLERANCE;
        let n = *self.open.entry(key).or_insert_with(|| {
            self.episodes.push(Violation {
                vehicle: o.vehicle,
                constraint: o.constraint,
                neighbour: o.neighbour,
                t_start: o.t,
                t_end: o.t,
                min_b: o.b,
                class: ViolationClass::Controller,
            });
            self.episodes.len() - 1
        });
        let e = &mut self.episodes[n];
        e.t_end = o.t;
        e.min_b = e.min_b.min(o.b);
        if unavoidable {
            e.class = ViolationClass::Unavoidable;
        }
    }

    pub fn summary(&self) -> SafetySummary {
        SafetySummary {
            min_b_rear: self.min_rear,
            min_b_merge: self.min_merge,
            violation_samples: self.violation_samples,
            episodes: self.episodes.clone(),
            per_vehicle: self.per_vehicle.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::testing::lab5_model as model;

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
            0.0,
            &[body(1, Road::Main, 1.0, 0.5), body(2, Road::Main, 0.0, 0.5)],
            &m,
        );
        mon.observe(
            0.0,
            &[body(1, Road::Main, 1.0, 0.5), body(2, Road::Main, 0.8, 0.5)],
            &m,
        );
        mon.observe(
            0.0,
            &[
                body(1, Road::Main, 1.0, 0.5),
                body(2, Road::Main, 0.85, 0.5),
            ],
            &m,
        );
        mon.observe(
            0.0,
            &[
                body(1, Road::Main, 2.0, 0.5),
                body(2, Road::Main, 0.85, 0.5),
            ],
            &m,
        );
        let s = mon.summary();
        assert_eq!(s.episodes.len(), 1);
        assert_eq!(s.violation_samples, 2);
        assert!((s.min_b_rear.unwrap() - (0.15 - 0.09 - 0.15)).abs() < 1e-12);
        assert_eq!(s.min_b_merge, None);
    }

    #[test]
    fn merging_margin_uses_the_other_road() {
        let m = model();
        let mut mon = SafetyMonitor::new();
        mon.observe(
            0.0,
            &[
                body(1, Road::Main, 2.0, 0.5),
                body(2, Road::Merge, 1.0, 0.5),
            ],
            &m,
        );
        let s = mon.summary();
        let expect = 2.0 - 1.0 - 0.18 * 1.0 * 0.5 / 3.04 - 0.15;
        assert!((s.min_b_merge.unwrap() - expect).abs() < 1e-12);
        assert!(s.episodes.is_empty());
    }

    /// Feeds ticks of a leader at constant speed and a follower given by `follower(tick)`.
    fn drive(
        m: &Model,
        leader: (f64, f64),
        follower: impl Fn(u64) -> State,
        ticks: u64,
    ) -> SafetySummary {
        let mut mon = SafetyMonitor::new();
        for k in 0..ticks {
            let t = m.timebase.time(k);
            let lead = State::new(leader.0 + leader.1 * t, leader.1);
            let f = follower(k);
            mon.observe(
                t,
                &[
                    body(1, Road::Main, lead.x, lead.v),
                    body(2, Road::Main, f.x, f.v),
                ],
                m,
            );
        }
        mon.summary()
    }

    #[test]
    fn an_entry_too_close_behind_a_slower_leader_is_unavoidable() {
        let m = model();
        // Enters at 1 m/s 0.2 m behind a leader at 0.1 m/s: b1 = 0.2 - 0.18 - 0.15 < 0 at once,
        // and no braking helps in time.
        let s = drive(
            &m,
            (0.2, 0.1),
            |k| {
                let t = m.timebase.time(k);
                State::new(t, 1.0)
            },
            10,
        );
        assert_eq!(s.episodes.len(), 1);
        assert_eq!(s.episodes[0].class, ViolationClass::Unavoidable);
        assert_eq!(s.episodes[0].constraint, Constraint::Rear);
        assert_eq!(s.count(ViolationClass::Controller), 0);
    }

    #[test]
    fn driving_into_a_leader_that_left_room_is_the_controllers_fault() {
        let m = model();
        // Enters 1.5 m behind a leader at 0.2 m/s, at 0.2 m/s (safe, and braking keeps it safe),
        // then speeds up to 1 m/s and closes in: the controller's violation.
        let s = drive(
            &m,
            (1.5, 0.2),
            |k| {
                let t = m.timebase.time(k);
                State::new(0.2 * t + 0.8 * t * t / 2.0, 0.2 + 0.8 * t)
            },
            180,
        );
        assert!(!s.episodes.is_empty());
        assert!(s
            .episodes
            .iter()
            .all(|e| e.class == ViolationClass::Controller));
        assert_eq!(s.count(ViolationClass::Unavoidable), 0);
        let e = &s.episodes[0];
        assert_eq!((e.vehicle, e.neighbour), (2, 1));
        assert!(e.t_start > 0.0 && e.t_end >= e.t_start && e.min_b < 0.0);
    }
}
