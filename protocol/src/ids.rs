//! The small names every part of a run shares: who a vehicle is, which road it is on, which of
//! its two neighbours a state is about, and how the run is controlled and clocked.
//!
//! Vocabulary (used for one thing everywhere): a vehicle's **leader** is i_p, the vehicle
//! physically ahead of it on its own road (the rear-end constraint b1 guards it); its **merge**
//! neighbour is i_c, the vehicle just ahead of it in the queue when that one is on the other road
//! (the merging constraint b2 guards it).

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Stable identity of a vehicle for the whole run: its arrival number, from 1.
pub type VehicleId = u32;

/// A plant process's number, 0..plants.
pub type PlantId = u32;

/// Which of the two single-lane roads a vehicle arrives on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Road {
    Main,
    Merge,
}

impl Road {
    pub fn other(self) -> Road {
        match self {
            Road::Main => Road::Merge,
            Road::Merge => Road::Main,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Road::Main => "main",
            Road::Merge => "merge",
        }
    }
}

impl fmt::Display for Road {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Which of a follower's two neighbours a state is about (see the vocabulary above).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Neighbour {
    /// i_p: physically ahead on the same road (rear-end constraint).
    Leader,
    /// i_c: just ahead in the queue, on the other road (merging constraint).
    Merge,
}

impl Neighbour {
    pub fn name(self) -> &'static str {
        match self {
            Neighbour::Leader => "leader",
            Neighbour::Merge => "merge",
        }
    }
}

/// How vehicles decide: event-triggered or time-driven.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    Event,
    Time,
}

impl Mode {
    pub const ALL: [Mode; 2] = [Mode::Event, Mode::Time];

    pub fn name(self) -> &'static str {
        match self {
            Mode::Event => "event",
            Mode::Time => "time",
        }
    }
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Mode, String> {
        match s {
            "event" => Ok(Mode::Event),
            "time" => Ok(Mode::Time),
            _ => Err(format!("unknown mode `{s}`: use event or time")),
        }
    }
}

/// What paces a run: the in-process bus, the lockstep barrier over real processes, or the wall
/// clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Clock {
    Sim,
    Lockstep,
    Realtime,
}

impl Clock {
    pub fn name(self) -> &'static str {
        match self {
            Clock::Sim => "sim",
            Clock::Lockstep => "lockstep",
            Clock::Realtime => "realtime",
        }
    }

    /// Decisions wait for the lockstep barrier (the bus runs the lockstep protocol too).
    pub fn is_lockstep(self) -> bool {
        self != Clock::Realtime
    }
}

impl fmt::Display for Clock {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Clock {
    type Err = String;
    fn from_str(s: &str) -> Result<Clock, String> {
        match s {
            "sim" => Ok(Clock::Sim),
            "lockstep" => Ok(Clock::Lockstep),
            "realtime" => Ok(Clock::Realtime),
            _ => Err(format!("unknown clock `{s}`: use lockstep or realtime")),
        }
    }
}

/// Compact form of a sorted id list for a command line: `1-3,5`.
pub fn ids_text(ids: &[u32]) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut i = 0;
    while i < ids.len() {
        let mut j = i;
        while j + 1 < ids.len() && ids[j + 1] == ids[j] + 1 {
            j += 1;
        }
        parts.push(if i == j {
            ids[i].to_string()
        } else {
            format!("{}-{}", ids[i], ids[j])
        });
        i = j + 1;
    }
    parts.join(",")
}
