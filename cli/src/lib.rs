//! The `mergebed` command's library: the drivers of the role state machines (the in-memory bus
//! of `mergebed sim`, the Zenoh processes and their launcher), and what turns a run's figures
//! into a run folder.
//!
//! - [`args`]: command-line values, checked where they are parsed.
//! - [`bus`]: the in-memory bus; [`compare`]: event-triggered against time-driven, Table I style.
//! - [`net`]: the Zenoh driver (`net::roles`) and the launcher (`net::launcher`).
//! - [`figures`]: what one process measured; [`truth`]: the ground truth merged over plants;
//!   [`assemble`]: figures to report; [`collect`]: a report from figures gathered by hand;
//!   [`output`]: the run folder; [`plots`]: its plots;
//!   [`margins`]: the Fig. 5 margin plot, true and as measured.
//! - [`record`]: MCAP recordings, `mergebed replay`, the live Foxglove view.
//! - [`bench`]: `mergebed bench`, speed and scale figures on this machine.
//! - [`secure`]: secure runs: the certificate set, the access rules, mutual TLS.

pub mod args;
pub mod assemble;
pub mod bench;
pub mod bus;
pub mod collect;
pub mod compare;
pub mod figures;
pub mod margins;
pub mod net;
pub mod output;
pub mod plots;
pub mod record;
pub mod secure;
pub mod truth;
