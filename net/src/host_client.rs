//! The launcher's side of the host agents (`mergebed run --hosts`): waiting for the agents,
//! asking one ([`ask`]), and confirming to an agent that a request is the launcher's
//! ([`SentRequests`]). The agent's side is the `host` module; the two share only the protocol
//! (`mergebed_protocol::host`) and the request's digest ([`request_digest`]).

use mergebed_protocol::host::{HostReply, HostRequest, CONFIRMED, NOT_CONFIRMED};
use mergebed_protocol::keys::{HostKeys, Keys};
use sha2::{Digest, Sha256};
use std::collections::BTreeSet;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::mpsc;
use zenoh::sample::SampleKind;
use zenoh::Session;

/// The digest a launcher confirms a request by: SHA-256 of its JSON bytes, as sent, in hex.
pub fn request_digest(json: &[u8]) -> String {
    Sha256::digest(json)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The host requests a launcher sent (their digests): what it confirms when an agent asks.
#[derive(Clone, Default)]
pub struct SentRequests(Arc<Mutex<BTreeSet<String>>>);

impl SentRequests {
    fn note(&self, json: &[u8]) {
        self.0
            .lock()
            .expect("sent lock")
            .insert(request_digest(json));
    }

    fn has(&self, digest: &str) -> bool {
        self.0.lock().expect("sent lock").contains(digest)
    }

    /// Answers the agents' confirmation queries of run `run_keys` for as long as the returned
    /// queryable lives.
    pub async fn confirm(
        &self,
        session: &Session,
        run_keys: &Keys,
    ) -> Result<zenoh::query::Queryable<()>, String> {
        let sent = self.clone();
        let key = run_keys.launcher_confirm();
        session
            .declare_queryable(&key)
            .callback(move |query| {
                use zenoh::Wait;
                let digest = query
                    .payload()
                    .map(|p| String::from_utf8_lossy(&p.to_bytes()).into_owned());
                let answer = if digest.is_some_and(|d| sent.has(&d)) {
                    CONFIRMED
                } else {
                    NOT_CONFIRMED
                };
                let _ = query.reply(query.key_expr().clone(), answer).wait();
            })
            .await
            .map_err(|e| format!("cannot declare {key}: {e}"))
    }
}

/// Sends one request to host `name` and waits (at most `timeout`) for its reply; `sent` keeps
/// its digest, so that the launcher confirms it when the agent asks.
pub async fn ask(
    session: &Session,
    name: &str,
    request: &HostRequest,
    sent: &SentRequests,
    timeout: Duration,
) -> Result<HostReply, String> {
    let key = HostKeys::new(name).request();
    let json = serde_json::to_vec(request).expect("requests serialize");
    sent.note(&json);
    let replies = session
        .get(&key)
        .payload(json)
        .timeout(timeout)
        .await
        .map_err(|e| format!("host {name}: cannot send the request: {e}"))?;
    match replies.recv_async().await {
        Ok(reply) => match reply.result() {
            Ok(sample) => serde_json::from_slice(&sample.payload().to_bytes())
                .map_err(|e| format!("host {name}: a reply that does not parse: {e}")),
            Err(e) => Err(format!(
                "host {name}: an error reply: {}",
                String::from_utf8_lossy(&e.payload().to_bytes())
            )),
        },
        Err(_) => Err(format!(
            "host {name}: no reply within {} s",
            timeout.as_secs_f64()
        )),
    }
}

/// Waits (at most `timeout`) until every host of `names` has its token up.
pub async fn wait_for_hosts(
    session: &Session,
    names: &[String],
    timeout: Duration,
) -> Result<(), crate::Error> {
    let (tx, mut rx) = mpsc::unbounded_channel();
    // Each host's own token (in a secure run, the launcher may watch those only).
    let mut _subs = Vec::new();
    for name in names {
        let tx = tx.clone();
        let sub = session
            .liveliness()
            .declare_subscriber(HostKeys::new(name).alive())
            .history(true)
            .callback(move |sample| {
                if let Some(name) = HostKeys::name_of_token(sample.key_expr().as_str()) {
                    let _ = tx.send((name.to_string(), sample.kind() == SampleKind::Put));
                }
            })
            .await
            .map_err(|e| format!("cannot watch host {name}: {e}"))?;
        _subs.push(sub);
    }
    drop(tx);
    let wanted: BTreeSet<String> = names.iter().cloned().collect();
    let mut up = BTreeSet::new();
    let deadline = tokio::time::Instant::now() + timeout;
    while !wanted.is_subset(&up) {
        match tokio::time::timeout_at(deadline, rx.recv()).await {
            Ok(Some((name, true))) => {
                up.insert(name);
            }
            Ok(Some((name, false))) => {
                up.remove(&name);
            }
            Ok(None) | Err(_) => {
                return Err(crate::Error::AgentsMissing {
                    hosts: wanted.difference(&up).cloned().collect(),
                    within_s: timeout.as_secs_f64(),
                });
            }
        }
    }
    Ok(())
}
