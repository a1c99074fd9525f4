//! The ground truth of a run, merged from every plant: tick by tick, all bodies together, fed to
//! the safety monitor (which needs every plant's bodies to know each vehicle's true neighbours),
//! and kept as per-sample rows for `samples.csv` and the plots.

use crate::output::SampleRow;
use mergebed_common::model::Model;
use mergebed_common::safety::{SafetyMonitor, TruthSample};
use mergebed_plant::TruthFrame;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::VehicleId;
use std::collections::BTreeMap;

pub struct TruthMerger {
    frames: BTreeMap<Tick, (f64, Vec<(TruthSample, f64)>)>,
    monitor: SafetyMonitor,
    keep_rows: bool,
    sense_every: u64,
    pub rows: Vec<SampleRow>,
    /// The most bodies in the control zone at once so far (see [`in_zone`]).
    pub max_in_zone: usize,
    /// Time windows (of faults) over which the smallest true margins are kept.
    pub windows: Vec<MarginWindow>,
}

/// The smallest true margins over a time window: of one vehicle, and of every other one.
#[derive(Debug, Clone, PartialEq)]
pub struct MarginWindow {
    pub vehicle: VehicleId,
    pub from: f64,
    pub to: f64,
    pub own_rear: Option<f64>,
    pub own_merge: Option<f64>,
    pub others: Option<f64>,
}

fn lower(slot: &mut Option<f64>, value: Option<f64>) {
    if let Some(v) = value {
        *slot = Some(slot.map_or(v, |s| s.min(v)));
    }
}

/// Bodies in the control zone: between x = 0 and the merging point (x = road.length), not yet
/// departed.
pub fn in_zone<'a>(m: &Model, bodies: impl IntoIterator<Item = &'a TruthSample>) -> usize {
    bodies
        .into_iter()
        .filter(|b| !b.departed && b.state.x >= 0.0 && b.state.x < m.length)
        .count()
}

impl TruthMerger {
    /// `keep_rows`: keep a row per body and sensing tick (sweeps that write no folder skip them).
    pub fn new(keep_rows: bool, sense_every: u64) -> TruthMerger {
        TruthMerger {
            frames: BTreeMap::new(),
            monitor: SafetyMonitor::new(),
            keep_rows,
            sense_every,
            rows: Vec::new(),
            max_in_zone: 0,
            windows: Vec::new(),
        }
    }

    /// Keeps the smallest true margins between `from` and `to` (s): `vehicle`'s own, and the
    /// smallest of everyone else's. Register before observing.
    pub fn watch(&mut self, vehicle: VehicleId, from: f64, to: f64) {
        self.windows.push(MarginWindow {
            vehicle,
            from,
            to,
            own_rear: None,
            own_merge: None,
            others: None,
        });
    }

    /// Adds one plant's frames (plants may come in any order).
    pub fn add(&mut self, frames: Vec<TruthFrame>) {
        for f in frames {
            let slot = self.frames.entry(f.tick).or_insert((f.t, Vec::new()));
            slot.1.extend(f.bodies);
        }
    }

    /// Observes every tick added so far, in tick order (every plant's frames must be in).
    pub fn observe_all(&mut self, m: &Model) {
        self.observe_until(m, Tick::MAX);
    }

    /// Observes the ticks added so far up to `last`, in tick order (every plant's frames of
    /// those ticks must be in); later ones wait (the live view merges plants as they go).
    pub fn observe_until(&mut self, m: &Model, last: Tick) {
        let later = match last.checked_add(1) {
            Some(next) => self.frames.split_off(&next),
            None => BTreeMap::new(),
        };
        for (tick, (t, bodies)) in std::mem::replace(&mut self.frames, later) {
            let samples: Vec<TruthSample> = bodies.iter().map(|b| b.0).collect();
            self.max_in_zone = self.max_in_zone.max(in_zone(m, &samples));
            let margins = self.monitor.observe(t, &samples, m);
            for w in self
                .windows
                .iter_mut()
                .filter(|w| (w.from..=w.to).contains(&t))
            {
                for g in &margins {
                    if g.vehicle == w.vehicle {
                        lower(&mut w.own_rear, g.rear);
                        lower(&mut w.own_merge, g.merge);
                    } else {
                        lower(&mut w.others, g.rear);
                        lower(&mut w.others, g.merge);
                    }
                }
            }
            if self.keep_rows && tick.is_multiple_of(self.sense_every) {
                for (s, u) in &bodies {
                    let mg = margins.iter().find(|g| g.vehicle == s.vehicle);
                    self.rows.push(SampleRow {
                        tick,
                        t,
                        vehicle: s.vehicle,
                        road: s.road,
                        x: s.state.x,
                        v: s.state.v,
                        u: *u,
                        b_rear: mg.and_then(|g| g.rear),
                        b_merge: mg.and_then(|g| g.merge),
                    });
                }
            }
        }
    }

    /// The first tick not observed yet, if any is waiting.
    pub fn first_waiting(&self) -> Option<Tick> {
        self.frames.keys().next().copied()
    }

    pub fn monitor(&self) -> &SafetyMonitor {
        &self.monitor
    }
}
