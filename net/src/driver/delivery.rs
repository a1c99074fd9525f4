//! A process's figures, delivered: published once its role is done, then confirmed with
//! whoever collects them (a launcher's inbox, `mergebed collect`), because a link that closes
//! drops what is still in flight.

use mergebed_protocol::keys::{Keys, Member};
use zenoh::qos::CongestionControl;
use zenoh::Session;

/// How long a process waits for the answer to its delivery query.
pub const DELIVERY_WAIT: std::time::Duration = std::time::Duration::from_secs(2);
/// How many times in all, at most, it publishes its figures (again each time a collector answers
/// that they are missing).
const DELIVERY_TRIES: usize = 3;

/// What a collector answers a delivery query (`delivered/<role>/<n>`): whether it holds the
/// figures of that member.
pub const DELIVERED: &str = "received";
pub const NOT_DELIVERED: &str = "missing";

/// Publishes `member`'s figures, then asks on `delivered/<role>/<n>` until the answer says they
/// arrived, or nobody holds that key (at most [`DELIVERY_TRIES`] times, each bounded by
/// [`DELIVERY_WAIT`]). Blocking.
///
/// Why: links close with SO_LINGER 0 (vendor/LINGER.md), so bytes still in flight when the
/// session closes are dropped. A query travels behind the publication on the same link, and the
/// router answers it (with the replies of whoever holds the key, `mergebed collect`, or with none)
/// only after it has read the publication before it; a collector answers it only after it has
/// received the publication, and says if it did not.
pub fn deliver_figures(session: &Session, keys: &Keys, member: Member, json: Vec<u8>) {
    use zenoh::Wait;
    for _ in 0..DELIVERY_TRIES {
        let _ = session
            .put(keys.figures(member), json.clone())
            .congestion_control(CongestionControl::Block)
            .wait();
        let Ok(replies) = session
            .get(keys.delivered(member))
            .consolidation(zenoh::query::ConsolidationMode::None)
            .target(zenoh::query::QueryTarget::All)
            .timeout(DELIVERY_WAIT)
            .wait()
        else {
            return;
        };
        let mut missing = false;
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                missing |= sample.payload().to_bytes().as_ref() == NOT_DELIVERED.as_bytes();
            }
        }
        if !missing {
            return;
        }
    }
}
