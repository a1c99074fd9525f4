//! mergebed's model and math: everything the roles compute, with no I/O and no clock. The wire
//! protocol (ids, ticks, messages, keys) is the `mergebed-protocol` crate.
//!
//! - [`scenario`]: the TOML schema and its validation; [`model`]: the numbers the math uses.
//! - [`dynamics`]: exact zero-order-hold integration of the double integrator.
//! - [`reference`]: the unconstrained optimal reference in closed form.
//! - [`cbf`], [`qp`]: the CBF/CLF rows and the clarabel QP; [`event`]: event-triggered worst cases
//!   and event detection; [`ocbf`]: one time-driven or event-triggered OCBF decision.
//! - [`controller`]: the `Controller` trait, what a vehicle's controller sees and decides;
//!   [`shield`]: any controller's commands through the braking-aware rows; [`external`]: the
//!   JSON schema of a controller that answers over Zenoh.
//! - [`queue`]: the FIFO queue table; [`safety`]: the ground-truth safety monitor;
//!   [`metrics`]: effort, fuel, percentiles.
//! - [`arrivals`]: the seeded arrival schedule and which plant owns which vehicle;
//!   [`insertion`]: when a held-back entry is viable; [`sensor`]: what a vehicle's own sensor
//!   sees (`idm`);
//!   [`noise`]: seeded measurement noise; [`network`]: the emulated network (loss, delay,
//!   partitions), applied by each receiving role.
//! - [`role`]: the one interface every role state machine offers its drivers.
//! - [`report`]: the report of a run.
//!
//! The formulas are those of docs/model.md, which says where they depart from the paper.

pub mod arrivals;
pub mod cbf;
pub mod controller;
pub mod dynamics;
pub mod event;
pub mod external;
pub mod insertion;
pub mod metrics;
pub mod model;
pub mod network;
pub mod noise;
pub mod ocbf;
pub mod qp;
pub mod queue;
pub mod reference;
pub mod report;
pub mod role;
pub mod safety;
pub mod scenario;
pub mod sensor;
pub mod shield;
pub mod testing;
