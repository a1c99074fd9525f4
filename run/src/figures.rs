//! What one process of a run measured: its role's figures plus what its driver counted. A role
//! process writes this (as JSON) at its end; the launcher, `mergebed report` and the in-memory
//! bus all turn a set of them into one report with [`crate::assemble`].

use mergebed_coordinator::CoordinatorFigures;
use mergebed_plant::PlantFigures;
use mergebed_protocol::counts::MessageCounts;
use mergebed_protocol::keys::Member;
use mergebed_protocol::members::FileName;
use mergebed_protocol::{Clock, Mode};
use mergebed_vehicle::VehicleFigures;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The role's own figures.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
// One per process, built once at its end and moved: the size of the largest is no cost.
#[allow(clippy::large_enum_variant)]
pub enum RoleFigures {
    Plant(PlantFigures),
    Coordinator(CoordinatorFigures),
    Vehicle(VehicleFigures),
}

/// One process's figures.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ProcessFigures {
    pub member: Member,
    /// What this process sent, received and refused, per channel.
    pub counts: MessageCounts,
    /// Realtime: how late each wall-clock tick fired, ms (plants only).
    #[serde(default)]
    pub lateness_ms: Vec<f64>,
    /// An external controller's vehicle: each query's round trip (asked to answered), ms.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub control_rtt_ms: Vec<f64>,
    pub role: RoleFigures,
    /// Which run these figures are of, so that figures gathered by hand (`mergebed report`) can
    /// be checked to belong together. Absent in figures of an outside process that omits it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run: Option<RunStamp>,
}

/// The run a process took part in, as it was told on its command line.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunStamp {
    pub run_id: String,
    /// [`mergebed_common::scenario::Scenario::hash`] of the scenario it ran (overrides applied).
    pub scenario_hash: String,
    pub mode: Mode,
    pub clock: Clock,
    pub plants: u32,
}

impl ProcessFigures {
    /// The file name a process's figures are written under in a figures folder.
    pub fn file_name(&self) -> String {
        Self::file_name_of(self.member)
    }

    /// The file name of `member`'s figures (`coordinator-0.json`, `plant-<p>.json`, ...).
    pub fn file_name_of(member: Member) -> String {
        format!("{}.json", FileName(member))
    }
}

/// The figures files (`*.json`) in a figures folder, sorted by name.
pub fn files_in(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    paths.sort();
    Ok(paths)
}

/// Reads one figures file.
pub fn read_file(path: &Path) -> Result<ProcessFigures, String> {
    std::fs::read(path)
        .map_err(|e| e.to_string())
        .and_then(|b| serde_json::from_slice(&b).map_err(|e| e.to_string()))
}

impl From<PlantFigures> for RoleFigures {
    fn from(f: PlantFigures) -> RoleFigures {
        RoleFigures::Plant(f)
    }
}

impl From<CoordinatorFigures> for RoleFigures {
    fn from(f: CoordinatorFigures) -> RoleFigures {
        RoleFigures::Coordinator(f)
    }
}

impl From<VehicleFigures> for RoleFigures {
    fn from(f: VehicleFigures) -> RoleFigures {
        RoleFigures::Vehicle(f)
    }
}
