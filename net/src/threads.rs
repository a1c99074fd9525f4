//! Zenoh's threads in a mergebed process.
//!
//! By default zenoh runs its work on five tokio runtimes of its own (rx with two threads, tx,
//! app, acceptor, net), so one message crossing a client process wakes several threads: the
//! receive thread reads it and calls the subscriber, the role's task takes it and publishes, the
//! transmit thread writes the answer. On a small machine running a hundred processes those
//! wake-ups, not the control math, are what a lockstep instant costs (docs/benchmarks.md). A
//! client session never forwards messages for others, so its zenoh work can share one thread:
//! the reading, the callbacks and the writing then run one after the other on it, and a
//! message costs that thread one wake-up.
//!
//! A process that routes must not do the same. A router's receive task pushes each message it
//! forwards into the destination link's transmit queue (two 64 KB batches by default) and, for
//! reliable messages, waits there for room; room is made by the transmit task. On one shared
//! thread that task could not run while the receive task waits, and a burst larger than the
//! queue (a plant's figures, about 1 MB) would stall the router until zenoh gives up on the link
//! (5 s). So a router keeps zenoh's transmit runtime on a thread of its own.
//!
//! In a client the same holds for our own publications: they are never made from a zenoh
//! callback (see [`crate::Link::subscribe`]), and they are made from zenoh's thread only by the
//! roles whose publications cannot fill the queue (below); the others publish from mergebed's
//! runtime, where a full queue blocks the role's task and not the thread that drains it.
//!
//! zenoh reads its layout from the environment variable `ZENOH_RUNTIME` once, when it first
//! starts a runtime, so [`configure`] runs at the top of `main`, before any thread exists. A
//! layout the user sets in `ZENOH_RUNTIME` is kept as is, and is the one every child process
//! gets ([`for_child`]).
//!
//! A client role process goes one step further ([`role_on_zenoh`]): its role's task runs on
//! that same zenoh thread, so a message that reaches the process, the role's decision and its
//! answer all happen on one thread, without waking mergebed's. That is safe only while the
//! role's publications fit in the transmit queue: a publication that finds the queue full waits
//! on the thread, and the thread is also the one that drains the queue, so it would wait until
//! zenoh gives up on the link (5 s). The queue holds two 64 KB batches. A vehicle publishes a
//! few hundred bytes per decision, and in lockstep every instant waits for the previous one to
//! be delivered; what does not fit goes elsewhere: a process's figures (up to megabytes) are
//! published from a blocking-pool thread ([`crate::Link::finish`]), and a realtime
//! coordinator, which forwards every report to its followers as it comes, and a realtime plant
//! keep their tasks on mergebed's runtime, where a full queue only holds the role until the
//! router reads again. A realtime plant publishes every measurement of its vehicles 30 times a
//! second and its frame (about 17 KB per tick for 130 vehicles, so half a second of a stalled
//! router would fill the queue). A lockstep plant publishes one `Instant` per instant, each
//! after the last was answered, so it shares zenoh's thread (lab-5 `road.length=60`: 11 context
//! switches per instant instead of 14, docs/benchmarks.md). It once kept its own thread, because
//! `mergebed collect` then missed its figures in 2 or 3 of 12 runs of tests/e2e/hosts.rs's
//! collect test: what zenoh had not yet written when the session closed (SO_LINGER 0) was lost.
//! Figures are now delivered and confirmed before the session closes
//! ([`crate::deliver_figures`]), and that test passed 24 of 24 runs (both of its variants, 12
//! times each) with the plant on zenoh's thread.

use std::ffi::OsString;
use std::sync::OnceLock;

/// The environment variable zenoh reads its runtime layout from.
const VAR: &str = "ZENOH_RUNTIME";

/// How a process uses zenoh.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Use {
    /// Only client sessions (a role, host agent or `collect` that connects and neither listens
    /// nor reads a zenoh configuration file): every zenoh runtime is handed over to one thread.
    Client,
    /// A router, or a session whose mode comes from a configuration file: everything on one
    /// thread except the transmit runtime.
    Router,
}

impl Use {
    /// The layout, in zenoh's RON syntax.
    fn layout(self) -> &'static str {
        match self {
            Use::Client => {
                "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), \
                 acc: (handover: app), net: (handover: app))"
            }
            Use::Router => {
                "(app: (worker_threads: 1), rx: (handover: app), acc: (handover: app), \
                 net: (handover: app), tx: (worker_threads: 1))"
            }
        }
    }
}

/// The user's own `ZENOH_RUNTIME`, as found at start (`None`: unset), once [`configure`] ran.
static USER: OnceLock<Option<OsString>> = OnceLock::new();

/// Sets zenoh's runtime layout for this process, unless the user set one. Call it at the top of
/// `main`, while the process has one thread.
pub fn configure(how: Use) {
    let user = std::env::var_os(VAR);
    if user.is_none() {
        std::env::set_var(VAR, how.layout());
    }
    let _ = USER.set(user);
}

/// zenoh's runtime for a role process's task, when `wanted` (a client process whose role
/// publishes little, see the module's text): the one its own work runs on. `None`: run the
/// task on mergebed's runtime.
pub fn role_on_zenoh(wanted: bool) -> Option<tokio::runtime::Handle> {
    wanted.then(|| (*zenoh::internal::runtime::ZRuntime::Application).clone())
}

/// Gives a child mergebed process the environment it would have had from the user, so that it
/// picks its own layout (or keeps the user's).
pub fn for_child(cmd: &mut tokio::process::Command) {
    match USER.get() {
        Some(Some(user)) => {
            cmd.env(VAR, user);
        }
        Some(None) => {
            cmd.env_remove(VAR);
        }
        None => {}
    }
}
