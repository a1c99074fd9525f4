//! The Zenoh side of mergebed: one OS process per role instance, real sessions, real sockets,
//! and everything that starts, joins, secures or watches such processes. By job:
//!
//! - [`driver`]: the driver of the role state machines ([`roles`], the session bound to the run,
//!   [`Link`], figures delivered at the end, and gathered over Zenoh: [`inbox`], [`collect`]);
//! - [`session`]: how any process joins the Zenoh network ([`NetArgs`], [`open_session`]);
//!   [`threads`]: zenoh's thread budgets; [`linger`]: the links' socket linger, checked at start;
//! - [`launcher`]: `mergebed run` (its plan, start, supervision and finish), with
//!   [`host_client`], its side of the host agents;
//! - [`host`]: the host agent; [`workdir`]: its private, owner-checked work folder, and files
//!   written only new and only its own (the certificate sets use them too);
//! - [`process_line`]: a role process's command line, the one the launcher and the agents both
//!   write (so neither imports the other);
//! - [`robots`]: ROS 2 robots as a plant's bodies, its ROS 2 node ([`robots::ros`]) and the fake
//!   robots ([`robots::fake`]);
//! - [`secure`]: the certificate set, the access rules, mutual TLS;
//! - [`live`]: the live Foxglove view (and its WebSocket door, [`live::subprotocol`]);
//! - [`args`]: command-line values, checked where they are parsed, for every command;
//! - [`error`]: what goes wrong, by kind, each kind with a stable code.
pub mod args;
pub mod driver;
pub mod error;
pub mod host;
pub mod host_client;
pub mod launcher;
pub mod linger;
pub mod live;
pub mod process_line;
pub mod robots;
pub mod secure;
pub mod session;
pub mod threads;
pub mod workdir;

// The driver's and the session's names at the top, where every job above them reaches them.
pub use driver::delivery::{deliver_figures, DELIVERED, DELIVERY_WAIT, NOT_DELIVERED};
pub use driver::link::{Incoming, Link, BRIEF_WAIT};
pub use driver::{collect, inbox, roles};
pub use error::Error;
pub use session::{close, free_port, open_session, session_config, shutdown_signal, NetArgs};
