//! Recordings (MCAP), their replay, and the live Foxglove view.
//!
//! - [`feed`]: what a driver fed one role, call by call; [`file`]: the MCAP file (writer and
//!   checked reader); [`tap`]: the role processes' hook; [`merge`]: `run.mcap` from the
//!   processes' recordings; [`replay`]: `mergebed replay`.
//! - [`views`] and [`scene`]: the decoded channels Foxglove plots and draws, the same in a
//!   recording and live; [`live`]: `mergebed run --foxglove`; [`subprotocol`]: its door for
//!   clients of the older subprotocol name.

pub mod feed;
pub mod file;
pub mod live;
pub mod merge;
pub mod replay;
pub mod scene;
pub mod subprotocol;
pub mod tap;
pub mod views;
