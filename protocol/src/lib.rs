//! The wire protocol of a mergebed run, apart from the control math, so that a robot bridge or a
//! monitor can depend on it alone (PROTOCOL.md documents the same thing byte by byte).
//!
//! - [`ids`]: vehicle and plant ids, roads, the two neighbours, modes and clocks.
//! - [`timebase`]: the integer instant grid every clock shares.
//! - [`wire`]: the messages and their one encoding (bincode 2, fixed-width little endian).
//! - [`keys`]: the key expressions of a run and the channel of each message.
//! - [`members`]: a run's members and their text forms (key, file, identity, placement).
//! - [`names`]: run ids and host names, which become key chunks and file names.
//! - [`rejection`]: why a process refuses an input; [`counts`]: per-channel message accounting.

pub mod counts;
pub mod host;
pub mod ids;
pub mod keys;
pub mod members;
pub mod names;
pub mod rejection;
pub mod timebase;
pub mod wire;

pub use ids::{Clock, Mode, Neighbour, PlantId, Road, VehicleId};
pub use rejection::Rejection;
pub use timebase::Tick;
