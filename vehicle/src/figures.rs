//! What a vehicle counts and hands over at the end of the run: its counters, the QP trace and
//! solve times. The same in both clocks; apart because the digests and reports read these
//! figures, and nothing here feeds back into a decision.

use crate::{Decider, Vehicle};
use mergebed_common::controller::{Decision, Solve};
use mergebed_common::external::ControllerLoss;
use mergebed_common::external::ExternalCounts;
use mergebed_common::network::NetworkCounts;
use mergebed_common::ocbf::QpRecord;
use mergebed_common::qp::{QpStatus, QpVerify};
use mergebed_common::report::EventCounts;
use mergebed_common::role::Observation;
use mergebed_common::shield::ShieldCounts;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::Measurement;
use mergebed_protocol::{Mode, VehicleId};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Per-vehicle counters.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct VehicleCounters {
    pub qp_solved: u64,
    pub qp_infeasible: u64,
    /// Infeasible QPs by the constraints that made them so (`QpInput::blocking`).
    pub infeasible_by_constraint: BTreeMap<String, u64>,
    /// Infeasible QPs in the first second after entry, and later.
    pub infeasible_by_phase: BTreeMap<String, u64>,
    /// Infeasible QPs decided on measured states inside the rows' safe set
    /// (`ocbf::in_safe_set`): 0 by construction with the braking-aware rows.
    #[serde(default)]
    pub infeasible_in_safe_set: u64,
    pub qp_failed: u64,
    pub qp_aux: u64,
    pub events: EventCounts,
    pub reports: u64,
    pub commands: u64,
    /// Lockstep, event-triggered: measurements that showed an own event (outside the box of the
    /// last report) and were replaced by a newer one without a `Go` to decide on them. The
    /// coordinator sends `Go` to every vehicle with an own event, so this is 0 unless the
    /// coordinator breaks the protocol; and it can only count when the vehicle also gets its
    /// measurements on `measurement/<vid>` (a plant of the user's own): a mergebed plant sends
    /// them only inside `Go` in lockstep, and a skipped `Go` then skips its measurement too.
    #[serde(default)]
    pub missed_events: u64,
    /// Neighbour updates the network lost on the way here, as the gaps in their sequence
    /// numbers show (each gap makes the next update an event, whatever the cascade rule).
    #[serde(default)]
    pub missed_updates: u64,
    /// Relations taken from a neighbour update because the index update that set them was lost
    /// or late (see `Vehicle::adopt_relation`).
    #[serde(default)]
    pub relations_adopted: u64,
    /// Decisions taken knowing a neighbour but not its state (its update late or lost): the
    /// vehicle brakes instead of solving a QP blind to it.
    #[serde(default)]
    pub unheard_neighbour: u64,
    /// `control.shield`: the commands it passed and what it changed.
    #[serde(default)]
    pub shield: ShieldCounts,
    /// `control.kind = "external"`: its queries and what came of them (absent otherwise).
    #[serde(default, skip_serializing_if = "is_default")]
    pub external: ExternalCounts,
}

fn is_default<T: Default + PartialEq>(t: &T) -> bool {
    *t == T::default()
}

/// What a vehicle measured, handed over at the end of the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VehicleFigures {
    pub id: VehicleId,
    pub counters: VehicleCounters,
    /// Every solve's time as its solver measured it, microseconds (timing figures only).
    pub solve_us: Vec<f64>,
    pub trace: Vec<QpTraceLine>,
    /// Inputs the emulated network lost or delayed on their way here.
    #[serde(default)]
    pub network: NetworkCounts,
    /// With `control.verify_qp`: where the exact solver and clarabel disagreed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qp_verify: Option<QpVerify>,
    /// `control.kind = "external"`: the times no controller answered.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub controller_losses: Vec<ControllerLoss>,
}

/// One line of the QP trace.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QpTraceLine {
    pub t: f64,
    pub tick: Tick,
    pub vehicle: VehicleId,
    pub mode: Mode,
    #[serde(flatten)]
    pub record: QpRecord,
}

impl Vehicle {
    /// The figures of one decision: its events, its QP, its trace.
    pub(crate) fn count(&mut self, tick: Tick, own: &Measurement, decision: &Decision) {
        let c = &mut self.counters;
        c.events.add(&decision.events);
        c.unheard_neighbour += decision.unheard_neighbour as u64;
        let Some(Solve {
            status,
            records,
            infeasible_in_safe_set,
        }) = &decision.solve
        else {
            return;
        };
        c.qp_solved += 1;
        c.qp_aux += records.iter().filter(|r| !r.decides).count() as u64;
        match status {
            QpStatus::Solved => {}
            QpStatus::Infeasible => {
                c.qp_infeasible += 1;
                let deciding = records.iter().find(|r| r.decides);
                let by = match deciding {
                    Some(r) => r
                        .input
                        .blocking()
                        .unwrap_or_else(|| "numerical".to_string()),
                    // An external controller said only that its QP was infeasible.
                    None => "external".to_string(),
                };
                *c.infeasible_by_constraint.entry(by).or_default() += 1;
                let entered = self.entry.map_or(own.t, |e| e.t);
                let phase = if own.t - entered < 1.0 {
                    "first_second"
                } else {
                    "later"
                };
                *c.infeasible_by_phase.entry(phase.into()).or_default() += 1;
                c.infeasible_in_safe_set += *infeasible_in_safe_set as u64;
            }
            QpStatus::Failed => c.qp_failed += 1,
        }
        self.solve_us
            .extend(records.iter().map(|r| r.solution.solve_us));
        if self.keep_trace {
            for record in records {
                self.trace.push(QpTraceLine {
                    t: own.t,
                    tick,
                    vehicle: self.id,
                    mode: self.mode,
                    record: *record,
                });
            }
        }
    }

    /// The deciding QPs solved since the last call (from the QP trace: none without it).
    pub(crate) fn solve_observations(&mut self) -> Vec<Observation> {
        let from = self.observed.min(self.trace.len());
        self.observed = self.trace.len();
        self.trace[from..]
            .iter()
            .filter(|l| l.record.decides)
            .map(|l| Observation::Solve {
                vehicle: l.vehicle,
                tick: l.tick,
                t: l.t,
                status: l.record.solution.status,
                u: l.record.solution.u,
                iterations: l.record.solution.iterations,
            })
            .collect()
    }

    pub(crate) fn take_figures(&mut self) -> VehicleFigures {
        let mut counters = self.counters.clone();
        if let Decider::Remote(r) = &self.decider {
            counters.external = r.counts.clone();
        }
        VehicleFigures {
            id: self.id,
            counters,
            solve_us: self.solve_us.clone(),
            trace: std::mem::take(&mut self.trace),
            network: self.edge.counts().clone(),
            qp_verify: self.decider.local().and_then(|c| c.qp_verify()),
            controller_losses: match &self.decider {
                Decider::Remote(r) => r.losses.clone(),
                Decider::Local(_) => Vec::new(),
            },
        }
    }
}
