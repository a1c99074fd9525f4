//! What the coordinator counts and hands over at the end of the run. Plain data, the same in
//! both clocks: the run's report and the digests read it, so its shape is kept apart from the
//! logic that fills it in.

use mergebed_common::network::NetworkCounts;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::VehicleId;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CoordinatorCounters {
    pub arrivals: u64,
    pub crossings: u64,
    pub out_of_order_crossings: u64,
    pub reports_routed: u64,
    pub lost_vehicles: Vec<VehicleId>,
    /// Each loss, with when the coordinator saw it and whether the process came back.
    #[serde(default)]
    pub losses: Vec<Loss>,
    /// State reports the network lost on the way here, as the gaps in their sequence numbers
    /// show.
    #[serde(default)]
    pub missed_reports: u64,
    /// Reports made from localization for a vehicle whose report did not come (see
    /// [`Coordinator::report_from_localization`](crate::Coordinator::report_from_localization)).
    #[serde(default)]
    pub filled_in: u64,
    /// (tick, vehicle) of each of them: when the coordinator noticed a missing report.
    #[serde(default)]
    pub fill_ins: Vec<(Tick, VehicleId)>,
    /// Reports that came after a newer state of their vehicle had been forwarded (delayed ones,
    /// overtaken by a fill-in): not forwarded.
    #[serde(default)]
    pub superseded: u64,
    /// Reports that came after their vehicle had crossed and left the queue (realtime: it
    /// decided before it heard it had left): taken, not forwarded, not refused.
    #[serde(default)]
    pub after_departure: u64,
}

/// A vehicle process the run lost (its liveliness token went away before its body crossed).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Loss {
    pub vehicle: VehicleId,
    /// The latest measurement tick the coordinator held when the token went away.
    pub detected_tick: Tick,
    /// The tick of the vehicle's last state report before that (none: it never reported).
    pub last_report_tick: Option<Tick>,
    /// The latest measurement tick when its token came up again (it was told to stay out).
    pub back_tick: Option<Tick>,
}

/// What the coordinator measured, handed over at the end of the run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CoordinatorFigures {
    pub counters: CoordinatorCounters,
    /// (decision tick, vehicle) of every state report routed, in arrival order.
    pub reports: Vec<(Tick, VehicleId)>,
    /// State reports the emulated network lost or delayed on their way here.
    #[serde(default)]
    pub network: NetworkCounts,
}
