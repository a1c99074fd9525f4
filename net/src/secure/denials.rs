//! What a secure router refused, on stderr: access-control denials, TLS connections it did not
//! accept, and certificates whose name is no identity of the run.
//!
//! zenoh reports these through `tracing`, mixed with everything else and at levels nobody
//! runs with (a denial is a TRACE line of the access-control interceptor, next to one
//! "is authorized" line per message). mergebed installs no logger otherwise; a secure router
//! installs this one layer, which lets through only those three targets and prints only the
//! refusals. The first [`PRINTED`] are printed, all are counted ([`count`]), and the latest
//! [`KEPT`] are kept in memory ([`seen`]) for the launcher's summary and for tests.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, Once};
use tracing_subscriber::filter::Targets;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::Layer;

const ACL: &str = "zenoh::net::routing::interceptor::access_control";
const TLS: &str = "zenoh_link_tls::unicast";
/// Refusals printed to stderr before the router only counts them (a rogue may flood).
pub const PRINTED: u64 = 200;
/// Refusals kept in memory.
pub const KEPT: usize = 10_000;

static COUNT: AtomicU64 = AtomicU64::new(0);
static SEEN: Mutex<Vec<String>> = Mutex::new(Vec::new());
static INSTALL: Once = Once::new();

/// Every refusal of this process so far.
pub fn count() -> u64 {
    COUNT.load(Ordering::Relaxed)
}

/// The latest refusals of this process, oldest first.
pub fn seen() -> Vec<String> {
    SEEN.lock().map(|s| s.clone()).unwrap_or_default()
}

/// zenoh logs one decision per message kind when it caches the permissions of a newly
/// declared key expression (`compute_keyexpr_cache`): nine lines, one per kind, none of them
/// a message that was refused. They follow the "caching permissions" line synchronously on the
/// same thread, so a per-thread [`Classifier`] skips them; it keeps what remains: decisions on
/// real messages (cached or not), refused TLS connections, unknown identities.
const CACHED_KINDS: u8 = 9;

/// Being inside one permission-caching computation.
struct Caching {
    ingress: bool,
    key: String,
    left: u8,
}

/// Turns the access-control and TLS log lines of one thread into refusals.
#[derive(Default)]
struct Classifier {
    caching: Option<Caching>,
}

/// `... is (un)authorized to <what> (<flow>) on <key>`: (ingress, key).
fn decision(message: &str) -> Option<(bool, &str)> {
    let (_, rest) = message.split_once("authorized to ")?;
    let (what, key) = rest.rsplit_once(" on ")?;
    Some((what.ends_with("(ingress)"), key))
}

/// The text zenoh 1.10 appends to every failed TLS accept, a failed handshake included.
const ACCEPT_HINT: &str = ". Hint: increase the system open file limit.";

impl Classifier {
    /// A log line of the TLS listener: a handshake it did not accept (no certificate, one from
    /// another CA, not TLS at all) is reported by its listener as a failed accept.
    fn tls_refusal(message: &str) -> Option<String> {
        if let Some(why) = message.strip_suffix(ACCEPT_HINT) {
            return Some(format!("TLS connection refused: {why}"));
        }
        message
            .strip_prefix("Can not accept TLS connection: ")
            .map(|why| format!("TLS connection refused: {why}"))
    }

    fn refusal(&mut self, target: &str, message: &str) -> Option<String> {
        if target == TLS {
            return Classifier::tls_refusal(message);
        }
        for (flow, ingress) in [("ACL (ingress)", true), ("ACL (egress)", false)] {
            if let Some(rest) = message.strip_prefix(flow) {
                let key = rest.split('`').nth(1).unwrap_or_default().to_string();
                self.caching = Some(Caching {
                    ingress,
                    key,
                    left: CACHED_KINDS,
                });
                return None;
            }
        }
        if message.contains("did not match any configured ACL subject") {
            return Some(format!("no identity of this run: {message}"));
        }
        let (ingress, key) = decision(message)?;
        let cached_decision = message.starts_with("Using cached result:");
        if let Some(c) = &mut self.caching {
            if !cached_decision && c.left > 0 && c.ingress == ingress && c.key == key {
                c.left -= 1;
                return None;
            }
            self.caching = None;
        }
        message
            .contains(" is unauthorized to ")
            .then(|| format!("access denied: {message}"))
    }
}

thread_local! {
    static CLASSIFIER: std::cell::RefCell<Classifier> = std::cell::RefCell::default();
}

fn record(line: String) {
    let n = COUNT.fetch_add(1, Ordering::Relaxed) + 1;
    if n <= PRINTED {
        eprintln!("mergebed router: {line}");
    }
    if n == PRINTED {
        eprintln!("mergebed router: further refusals are counted, not printed");
    }
    if let Ok(mut seen) = SEEN.lock() {
        if seen.len() >= KEPT {
            seen.remove(0);
        }
        seen.push(line);
    }
}

struct Refusals;

impl<S: tracing::Subscriber> Layer<S> for Refusals {
    fn on_event(&self, event: &tracing::Event<'_>, _: tracing_subscriber::layer::Context<'_, S>) {
        struct Message(String);
        impl tracing::field::Visit for Message {
            fn record_debug(&mut self, f: &tracing::field::Field, v: &dyn std::fmt::Debug) {
                if f.name() == "message" {
                    self.0 = format!("{v:?}");
                }
            }
        }
        let mut m = Message(String::new());
        event.record(&mut m);
        let target = event.metadata().target();
        if let Some(line) = CLASSIFIER.with(|c| c.borrow_mut().refusal(target, &m.0)) {
            record(line);
        }
    }
}

/// Installs the layer as the process's tracing subscriber (once; a no-op when the process
/// already has one).
pub fn install() {
    INSTALL.call_once(|| {
        let targets = Targets::new()
            .with_target(ACL, tracing::Level::TRACE)
            .with_target(TLS, tracing::Level::DEBUG);
        let subscriber = tracing_subscriber::registry().with(Refusals.with_filter(targets));
        let _ = tracing::subscriber::set_global_default(subscriber);
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_refusals_are_recognised_and_permission_caching_is_not_one() {
        let mut c = Classifier::default();
        let line = |verdict: &str, what: &str, key: &str| {
            format!("z1 on CertCommonName(plant-0) is {verdict} to {what} on {key}")
        };
        // The plant declares command/1: zenoh caches nine decisions, none is a refusal.
        assert!(c
            .refusal(
                ACL,
                "ACL (ingress): caching permissions for `r/command/1` ..."
            )
            .is_none());
        for what in ["Query (ingress)", "Reply (ingress)", "Put (ingress)"] {
            assert!(c
                .refusal(ACL, &line("unauthorized", what, "r/command/1"))
                .is_none());
        }
        assert!(c
            .refusal(
                ACL,
                &line(
                    "authorized",
                    "Declare/Undeclare Subscriber (ingress)",
                    "r/command/1"
                )
            )
            .is_none());
        for _ in 0..5 {
            assert!(c
                .refusal(
                    ACL,
                    &line("unauthorized", "Delete (ingress)", "r/command/1")
                )
                .is_none());
        }
        // After the nine, a decision on the same key is a real message.
        let denied = line("unauthorized", "Put (ingress)", "r/command/1");
        assert!(c
            .refusal(ACL, &denied)
            .unwrap()
            .starts_with("access denied: "));
        // So is one on another key, and a cached decision, even right after caching.
        assert!(c
            .refusal(ACL, "ACL (egress): caching permissions for `r/state/3` ...")
            .is_none());
        assert!(c
            .refusal(ACL, &line("unauthorized", "Put (ingress)", "r/state/3"))
            .is_some());
        assert!(c
            .refusal(
                ACL,
                "ACL (ingress): caching permissions for `r/state/3` ..."
            )
            .is_none());
        assert!(c
            .refusal(
                ACL,
                "Using cached result: z1 is unauthorized to Put (ingress) on r/state/3"
            )
            .is_some());
        assert!(c
            .refusal(ACL, &line("authorized", "Put (ingress)", "r/state/4"))
            .is_none());
        let tls = |m: &str| Classifier::default().refusal(TLS, m);
        assert_eq!(
            tls("invalid peer certificate: UnknownIssuer. Hint: increase the system open file limit.")
                .as_deref(),
            Some("TLS connection refused: invalid peer certificate: UnknownIssuer")
        );
        assert!(tls("Can not accept TLS connection: reset").is_some());
        assert!(tls("Accepted TLS connection on 127.0.0.1:1: x").is_none());
        // A decision line counts only from the access-control target.
        assert!(tls(&denied).is_none());
    }
}
