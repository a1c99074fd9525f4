//! The driver of the role state machines over Zenoh, one OS process per role instance. It is
//! thin: it opens a session, subscribes to the keys its role reads, decodes every payload with
//! [`mergebed_protocol::wire`], hands it to the role's state machine and publishes what comes
//! back, counting per channel what it sends, receives and rejects; at the end it writes the
//! role's figures (a JSON file for a local launcher, a publication on `figures/` for a remote
//! one).
//!
//! - [`link`]: the session bound to the run's keys ([`link::Link`]);
//! - [`roles`]: each role process's checks, its join and its loop (`serve`);
//! - [`delivery`]: figures published and confirmed at the end;
//! - [`inbox`], [`collect`]: figures gathered over Zenoh (by a launcher, by `mergebed collect`).

pub mod collect;
pub mod delivery;
pub mod inbox;
pub mod link;
pub mod roles;
