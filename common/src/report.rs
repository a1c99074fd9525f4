//! The report of one run (`report.json`). The contract keys (docs/architecture.md) are fields
//! here and are never renamed; figures that may differ between two equal runs live only under `timing`.

use crate::safety::Violation;
use crate::scenario::{LostFallback, Scenario};
use mergebed_protocol::counts::MessageCounts;
use mergebed_protocol::{Clock, Mode, Road, VehicleId};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct EventCounts {
    /// Event 1: own measured state left its box.
    pub own: u64,
    /// Event 2: a new state of i_p.
    pub leader: u64,
    /// Event 3: a new state of i_c.
    pub merge: u64,
    /// Re-solves at entry.
    pub entry: u64,
    /// Re-solves because i_p or i_c changed.
    pub relation: u64,
}

impl EventCounts {
    pub fn add(&mut self, o: &EventCounts) {
        self.own += o.own;
        self.leader += o.leader;
        self.merge += o.merge;
        self.entry += o.entry;
        self.relation += o.relation;
    }
}

/// A fault the run went through: a vehicle process lost (killed, frozen, or cut off for longer
/// than the lease), a vehicle's external controller gone, a robot stopped by its bridge.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fault {
    /// `vehicle_lost`; `controller_lost` (an external controller that did not answer); for a
    /// robot, what its bridge's guard tripped on: `robot_watchdog`,
    /// `robot_stale_pose`, `robot_off_track`, `robot_estop`, `robot_controller_lost`.
    pub kind: String,
    pub vehicle: VehicleId,
    /// When the run saw it (the coordinator's latest measurement then), s.
    pub detected_t: f64,
    /// The vehicle's last state report before it, s: the fault began at or after this (an
    /// event-triggered vehicle is silent between its events), so `detected_t - last_report_t`
    /// bounds the detection delay from above.
    pub last_report_t: Option<f64>,
    /// When its process came back and was told to stay out, s.
    pub back_t: Option<f64>,
    /// What its body did from then on (`plant.lost_fallback`; a robot's bridge stops it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fallback: Option<LostFallback>,
    /// What the guard saw (a robot's fault).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detail: Option<String>,
    /// Until when the margins below are taken: the body's crossing, or the end of the run, s.
    pub until_t: f64,
    /// The lost body's own smallest true margins over [detected_t, until_t], m.
    pub min_b_rear: Option<f64>,
    pub min_b_merge: Option<f64>,
    /// The smallest true margin of every other vehicle over the same time, m.
    pub min_b_others: Option<f64>,
}

/// p50, p99 and max of a series (nearest rank).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Spread {
    pub samples: usize,
    pub p50: Option<f64>,
    pub p99: Option<f64>,
    pub max: Option<f64>,
}

impl Spread {
    pub fn of(values: &[f64]) -> Spread {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        v.sort_by(f64::total_cmp);
        Spread {
            samples: v.len(),
            p50: crate::metrics::percentile(&v, 50.0),
            p99: crate::metrics::percentile(&v, 99.0),
            max: v.last().copied(),
        }
    }
}

/// A robot's bridge stopped it (`mergebed robots`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotTrip {
    /// Run time, s.
    pub t: f64,
    /// `watchdog`, `stale_pose`, `off_track`, `estop`, `controller_lost`.
    pub kind: String,
    pub detail: String,
}

/// One robot of a run, as its bridge measured it. A robot's "true" state, and so every true
/// margin that involves it, is its motion capture's: the bridge's localization, not a
/// simulated body's exact state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotFigures {
    pub name: String,
    pub vehicle: VehicleId,
    /// Where the robot's true state came from.
    pub truth: String,
    /// |lateral offset| from the road's centre line while driven, m.
    pub lateral_error_m: Spread,
    /// Achieved minus commanded speed at each motion tick under control, m/s (achieved: the
    /// bridge's estimate, from odometry or poses).
    pub speed_error_m_s: Spread,
    /// Mean commanded and achieved speed under control, m/s.
    pub speed_commanded_mean: Option<f64>,
    pub speed_achieved_mean: Option<f64>,
    /// Age of the latest pose at each localization handed to the plant, ms.
    pub pose_age_ms: Spread,
    /// From a pose's capture to the drive command computed on it, ms.
    pub pose_to_command_ms: Spread,
    /// The localization's real noise: residuals of x against a local quadratic fit, m.
    pub noise_rms_m: Option<f64>,
    pub noise_p99_m: Option<f64>,
    /// Poses received, and refused (off the road's gates).
    pub poses: u64,
    pub rejected_poses: u64,
    /// Drive commands sent to the robot.
    pub drive_commands: u64,
    /// Of those, the ones sent while the robots' network showed no subscriber of the robot's
    /// command topic (docs/ros2.md, "The start check"): they reached nobody, or a subscriber
    /// not yet shown. Absent in reports from before it was counted.
    #[serde(default)]
    pub drive_commands_unrouted: u64,
    /// What stopped it (at most one: a stopped robot stays stopped).
    pub trips: Vec<RobotTrip>,
}

/// The emulated network of a run (`[network]`): what it was and what it did. Per-channel
/// `dropped` and `delayed` counts are in `messages`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct NetworkFigures {
    /// No loss, no delay, no partition configured.
    pub perfect: bool,
    /// The seed of the fault draws.
    pub seed: u64,
    pub partitions: Vec<PartitionFigures>,
    /// State reports lost on the way to the coordinator (gaps in their sequence numbers).
    pub missed_reports: u64,
    /// Neighbour updates lost on the way to followers (gaps in their sequence numbers).
    pub missed_updates: u64,
    /// Relations (leader or merge neighbour) vehicles took from a neighbour update because the
    /// index update that set them was lost or late.
    pub relations_adopted: u64,
    /// Reports the coordinator made from localization for vehicles whose report did not come.
    pub filled_in: u64,
    /// Decisions taken knowing a neighbour but not yet its state (its update late or lost):
    /// braking instead of a QP blind to it.
    pub unheard_neighbour: u64,
    /// Late reports not forwarded because a newer state of their vehicle already was.
    pub superseded: u64,
}

/// One scheduled partition and what happened during it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PartitionFigures {
    pub vehicles: Vec<VehicleId>,
    pub from_s: f64,
    pub to_s: f64,
    pub channels: Vec<String>,
    /// Messages it cut.
    pub dropped: u64,
    /// When the coordinator first noticed a report of a cut-off vehicle missing (and filled it
    /// in from localization), s; none if no report was due during the cut.
    pub detected_s: Option<f64>,
    /// Reports the coordinator filled in for the cut-off vehicles during the cut.
    pub filled_in: u64,
    /// The smallest true margins of the cut-off vehicles over [from_s, to_s], m.
    pub min_b_rear: Option<f64>,
    pub min_b_merge: Option<f64>,
    /// The smallest true margin of every other vehicle over the same time, m.
    pub min_b_others: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct InsertionFigures {
    /// Vehicles whose entry was held back.
    pub delayed: u64,
    /// The longest hold, s (0 when none).
    pub max_delay_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafetyFigures {
    pub min_b_rear: Option<f64>,
    pub min_b_merge: Option<f64>,
    /// Violation episodes of the true state: `violations_controller + violations_unavoidable`.
    pub violations: u64,
    /// Episodes that braking at u_min from entry would have avoided (the controller's).
    pub violations_controller: u64,
    /// Episodes no admissible control could have avoided (an unsafe entry).
    pub violations_unavoidable: u64,
    pub violation_samples: u64,
    /// Every episode: which vehicle, which constraint, when, how deep, which class.
    pub violating: Vec<Violation>,
}

/// One vehicle's figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PerVehicle {
    pub vehicle: VehicleId,
    pub road: Road,
    /// When it entered, s.
    pub t0: f64,
    /// How long `when-safe` insertion held it back after its scheduled entry, s.
    pub insertion_delay_s: f64,
    pub v0: f64,
    /// Exact time it crossed the merging point, if it did.
    pub t_cross: Option<f64>,
    pub travel_time: Option<f64>,
    pub energy: f64,
    pub fuel: f64,
    pub qp_solved: u64,
    pub qp_infeasible: u64,
    pub qp_failed: u64,
    pub qp_aux: u64,
    pub events: EventCounts,
    pub min_b_rear: Option<f64>,
    pub min_b_merge: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Timing {
    pub qp_us_p50: Option<f64>,
    pub qp_us_p99: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub latency_ms_p50: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub latency_ms_p99: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tick_lateness_ms_p99: Option<f64>,
    /// External controllers: a query's round trip (vehicle asks, the answer is in), ms.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control_rtt_ms_p50: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control_rtt_ms_p99: Option<f64>,
    /// Wall-clock duration of the run, s.
    pub wall_s: f64,
}

/// What the shield (`control.shield`) did over a run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ShieldFigures {
    /// Commands that went through it.
    pub commands: u64,
    /// Commands it changed (moved to the closest control the braking-aware rows allow).
    pub changed: u64,
    /// The largest and the mean change of a changed command, m/s^2.
    pub change_max: f64,
    pub change_mean: f64,
}

impl ShieldFigures {
    pub fn of(c: &crate::shield::ShieldCounts) -> ShieldFigures {
        ShieldFigures {
            commands: c.commands,
            changed: c.changed,
            change_max: c.change_max,
            change_mean: if c.changed > 0 {
                c.change_sum / c.changed as f64
            } else {
                0.0
            },
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub scenario: String,
    pub scenario_hash: String,
    /// The effective scenario after overrides: a report alone reproduces its run.
    pub params: Scenario,
    pub alpha: f64,
    pub seed: u64,
    pub mode: Mode,
    pub clock: Clock,
    pub version: String,
    /// Vehicles in the schedule.
    pub vehicles: usize,
    /// Vehicles that crossed the merging point.
    pub completed: usize,
    /// The most vehicles in the control zone at once (true states with 0 <= x < road.length,
    /// not yet departed, over every tick of the run).
    pub max_in_zone: usize,
    pub travel_time_avg: Option<f64>,
    pub energy_avg: Option<f64>,
    pub fuel_avg: Option<f64>,
    /// QP instances that decided a control (what the paper counts).
    pub qp_solved: u64,
    pub qp_infeasible: u64,
    /// Infeasible QPs by the constraints that made them so: `rear`, `merge`, `speed`, or
    /// several joined by `+`.
    pub qp_infeasible_by_constraint: BTreeMap<String, u64>,
    /// Infeasible QPs in the first second after a vehicle's entry (`first_second`), and later.
    pub qp_infeasible_by_phase: BTreeMap<String, u64>,
    /// Infeasible QPs decided on measured states inside the rows' safe set (b >= 0 with the
    /// paper's rows, h >= 0 with the braking-aware ones).
    #[serde(default)]
    pub qp_infeasible_in_safe_set: u64,
    pub qp_failed: u64,
    /// Auxiliary solves: the sign-of-u QPs, and event QPs discarded for a contradicted sign.
    pub qp_aux: u64,
    pub events: EventCounts,
    pub messages: MessageCounts,
    /// The V2I messages the controllers caused, summed over the channels that carry them
    /// ([`MessageCounts::v2i_sent`]: command, state, neighbour and index): the figure Table I
    /// compares, so that a script need not pick the channels itself.
    #[serde(default)]
    pub v2i_sent: u64,
    pub safety: SafetyFigures,
    /// Entries held back by `when-safe` insertion.
    pub insertion: InsertionFigures,
    /// Vehicles whose process was lost during the run.
    pub lost_vehicles: Vec<VehicleId>,
    /// Each fault: what, when, detected how soon, what the roles did, the true margins during.
    #[serde(default)]
    pub faults: Vec<Fault>,
    /// The emulated network: configured faults, seed, partitions.
    #[serde(default)]
    pub network: NetworkFigures,
    /// With `control.verify_qp` (`--verify-qp`): where the exact QP solver and clarabel
    /// disagreed, over every QP of the run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qp_verify: Option<crate::qp::QpVerify>,
    /// With `control.shield`: how often the shield changed a command, and by how much.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield: Option<ShieldFigures>,
    /// With `control.kind = "external"`: the vehicles' queries to their controllers and what
    /// came of them (replies taken, refused by reason, late, unanswered).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub external: Option<crate::external::ExternalCounts>,
    /// The run's physical robots, if any (`mergebed run --robots`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub robots: Vec<RobotFigures>,
    /// CAVs that crossed out of FIFO order.
    pub out_of_order_crossings: u64,
    /// Simulated time at the end of the run, s.
    pub sim_time: f64,
    /// The run was interrupted (Ctrl-C or timeout): the figures are what was measured so far.
    pub interrupted: bool,
    /// A plant ended the run because nothing had moved for a minute of simulated time (bodies
    /// left standing in the zone are not `completed`).
    pub stalled: bool,
    pub per_vehicle: Vec<PerVehicle>,
    pub timing: Timing,
}

impl Report {
    /// The report as JSON with `timing` removed: what two equal runs must agree on.
    pub fn deterministic_json(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).expect("report serializes");
        if let Some(map) = v.as_object_mut() {
            map.remove("timing");
        }
        v
    }
}

/// Averages over the vehicles that completed.
pub fn averages(per_vehicle: &[PerVehicle]) -> (Option<f64>, Option<f64>, Option<f64>) {
    let done: Vec<&PerVehicle> = per_vehicle
        .iter()
        .filter(|v| v.travel_time.is_some())
        .collect();
    if done.is_empty() {
        return (None, None, None);
    }
    let n = done.len() as f64;
    let mean = |f: &dyn Fn(&PerVehicle) -> f64| done.iter().map(|v| f(v)).sum::<f64>() / n;
    (
        Some(mean(&|v| v.travel_time.unwrap())),
        Some(mean(&|v| v.energy)),
        Some(mean(&|v| v.fuel)),
    )
}
