//! The ground truth and the figures a plant hands over: the true state of every body at every
//! tick (the safety monitor merges all plants'), and each body's crossing, effort and fuel. Apart
//! from the bodies' motion because nothing here feeds back into the run: it only records it.

use crate::Plant;
use mergebed_common::network::NetworkCounts;
use mergebed_common::report::RobotFigures;
use mergebed_common::role::{Observation, TruthBody};
use mergebed_common::safety::TruthSample;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::{PlantId, Road, VehicleId};
use serde::{Deserialize, Serialize};

/// One body's truth-side figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BodyFigures {
    pub vehicle: VehicleId,
    pub road: Road,
    pub t0: f64,
    pub v0: f64,
    pub t_cross: Option<f64>,
    pub energy: f64,
    pub fuel: f64,
}

/// What a plant measured, handed over at the end of the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlantFigures {
    pub id: PlantId,
    pub bodies: Vec<BodyFigures>,
    /// The true state of every body at every tick (the safety monitor merges all plants').
    pub truth: Vec<TruthFrame>,
    /// Realtime: measurement sent -> command applied, ms, per command applied.
    pub latency_ms: Vec<f64>,
    pub last_tick: Tick,
    /// The plant ended the run because nothing had moved for `STALL_S` (see `Plant::stalled`).
    #[serde(default)]
    pub stalled: bool,
    /// Commands the emulated network lost or delayed on their way here.
    #[serde(default)]
    pub network: NetworkCounts,
    /// Its robots, as their bridge measured them (a robot plant's driver fills them in).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub robots: Vec<RobotFigures>,
}

/// Truth of all bodies of this plant at one tick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthFrame {
    pub tick: Tick,
    pub t: f64,
    pub bodies: Vec<(TruthSample, f64)>,
}

impl Plant {
    pub(crate) fn record_truth(&mut self) {
        let bodies: Vec<(TruthSample, f64)> = self
            .bodies
            .iter()
            .filter(|(_, b)| !b.retired)
            .map(|(id, b)| {
                (
                    TruthSample {
                        vehicle: *id,
                        road: b.road,
                        state: b.state,
                        departed: b.t_cross.is_some(),
                    },
                    if b.t_cross.is_some() { 0.0 } else { b.u },
                )
            })
            .collect();
        self.truth.push(TruthFrame {
            tick: self.tick,
            t: self.model.timebase.time(self.tick),
            bodies,
        });
    }

    /// Truth-side figures of every body spawned so far.
    pub(crate) fn body_figures(&self) -> Vec<BodyFigures> {
        self.bodies
            .iter()
            .map(|(id, b)| BodyFigures {
                vehicle: *id,
                road: b.road,
                t0: b.t0,
                v0: b.v0,
                t_cross: b.t_cross,
                energy: b.acc.effort,
                fuel: b.acc.fuel,
            })
            .collect()
    }

    /// The truth frames recorded since the last call.
    pub(crate) fn truth_observations(&mut self) -> Vec<Observation> {
        let from = self.observed.min(self.truth.len());
        self.observed = self.truth.len();
        self.truth[from..]
            .iter()
            .map(|f| Observation::Truth {
                tick: f.tick,
                t: f.t,
                bodies: f
                    .bodies
                    .iter()
                    .map(|(s, u)| TruthBody {
                        vehicle: s.vehicle,
                        road: s.road,
                        x: s.state.x,
                        v: s.state.v,
                        u: *u,
                        departed: s.departed,
                    })
                    .collect(),
            })
            .collect()
    }
}
