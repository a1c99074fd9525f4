//! `mergebed sim` and `mergebed compare`: every role of a run in one process.
//!
//! - [`bus`]: the in-memory bus, the reference simulator (optionally recording the run);
//! - [`compare`]: event-triggered against time-driven on identical traffic, Table I style, and
//!   sweeps of scenario fields; [`controllers`]: a row per controller on identical traffic.
//!
//! No runtime and no network: the bus is a queue of real wire messages, so a sweep of many runs
//! links none of zenoh, tokio or TLS.

pub mod bus;
pub mod compare;
pub mod controllers;
