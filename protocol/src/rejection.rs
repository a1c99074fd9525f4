//! Why a process refused an input. One type for every role and driver, so the report can count
//! rejections by reason (`rejected_by_reason`) whoever refused them.

use crate::ids::{PlantId, VehicleId};
use crate::wire::DecodeError;
use std::fmt;

#[derive(Debug, Clone, PartialEq)]
pub enum Rejection {
    /// The payload is not a message of this protocol version (see [`DecodeError`]).
    Undecodable(DecodeError),
    /// A valid message published on another channel's key.
    WrongChannel,
    /// A message kind this role never receives.
    Unexpected,
    /// Addressed to a vehicle this process does not serve; from a plant, a measurement of a
    /// vehicle it does not own (or measured twice at one instant).
    NotMine(VehicleId),
    /// Names a vehicle that is not in this run's schedule.
    UnknownVehicle(VehicleId),
    /// Names a plant that is not part of this run.
    UnknownPlant(PlantId),
    /// A state report from a vehicle the queue table no longer (or not yet) holds.
    NotInQueue(VehicleId),
    /// A neighbour state about a vehicle that is neither the receiver's leader nor its merge
    /// neighbour.
    NotANeighbour(VehicleId),
    /// Strictly older than what the receiver already holds.
    Stale,
    /// A lockstep barrier message for another instant than the one in progress.
    WrongInstant,
    /// A command for a body whose vehicle process was lost (its watchdog has taken over).
    VehicleLost(VehicleId),
    /// A command for a robot its driver stopped (a guard tripped: stale pose, off track,
    /// watchdog, e-stop).
    RobotStopped(VehicleId),
    /// Came while the process still waited for the rest of the run to join (a plant before its
    /// first instant): nobody has started, so no message is the run's yet.
    BeforeStart,
}

impl Rejection {
    /// A short stable name: the key under `rejected_by_reason` in the report.
    pub fn reason(&self) -> &'static str {
        match self {
            Rejection::Undecodable(e) => e.reason(),
            Rejection::WrongChannel => "wrong_channel",
            Rejection::Unexpected => "unexpected_kind",
            Rejection::NotMine(_) => "not_mine",
            Rejection::UnknownVehicle(_) => "unknown_vehicle",
            Rejection::UnknownPlant(_) => "unknown_plant",
            Rejection::NotInQueue(_) => "not_in_queue",
            Rejection::NotANeighbour(_) => "not_a_neighbour",
            Rejection::Stale => "stale",
            Rejection::WrongInstant => "wrong_instant",
            Rejection::VehicleLost(_) => "vehicle_lost",
            Rejection::RobotStopped(_) => "robot_stopped",
            Rejection::BeforeStart => "before_start",
        }
    }
}

impl fmt::Display for Rejection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Rejection::Undecodable(e) => write!(f, "undecodable payload: {e}"),
            Rejection::WrongChannel => f.write_str("message published on another channel's key"),
            Rejection::Unexpected => f.write_str("a message kind this role never receives"),
            Rejection::NotMine(v) => write!(f, "addressed to vehicle {v}, not served here"),
            Rejection::UnknownVehicle(v) => write!(f, "vehicle {v} is not in this run"),
            Rejection::UnknownPlant(p) => write!(f, "plant {p} is not part of this run"),
            Rejection::NotInQueue(v) => write!(f, "vehicle {v} is not in the queue table"),
            Rejection::NotANeighbour(v) => {
                write!(
                    f,
                    "vehicle {v} is neither this vehicle's leader nor its merge neighbour"
                )
            }
            Rejection::Stale => f.write_str("older than what the receiver already holds"),
            Rejection::WrongInstant => f.write_str("a barrier for another instant"),
            Rejection::VehicleLost(v) => {
                write!(
                    f,
                    "vehicle {v}'s process was lost: its body's watchdog drives it"
                )
            }
            Rejection::RobotStopped(v) => {
                write!(f, "vehicle {v}'s robot was stopped by its bridge")
            }
            Rejection::BeforeStart => f.write_str("came before the run had assembled"),
        }
    }
}

impl std::error::Error for Rejection {}

impl From<DecodeError> for Rejection {
    fn from(e: DecodeError) -> Rejection {
        Rejection::Undecodable(e)
    }
}
