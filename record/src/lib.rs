//! Recordings (MCAP) and their replay.
//!
//! - [`feed`]: what a driver fed one role, call by call; [`file`]: the MCAP file (writer and
//!   checked reader); [`tap`]: the role processes' hook; [`merge`]: `run.mcap` from the
//!   processes' recordings; [`replay`]: `mergebed replay`.
//! - [`views`] and [`scene`]: the decoded channels Foxglove plots and draws, the same in a
//!   recording and in the live view (which serves them over a WebSocket: `mergebed_net::live`).
//!
//! No runtime and no network: a recording is written and read as a file. The Foxglove SDK is
//! used only for its message types (the scene's protobuf), without its server.

pub mod feed;
pub mod file;
pub mod merge;
pub mod replay;
pub mod scene;
pub mod tap;
pub mod views;
