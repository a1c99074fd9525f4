//! A role process's session bound to its run ([`Link`]): what it subscribes to, and delivers to
//! the role's loop as [`Incoming`]; what it publishes, each key declared once; the per-channel
//! counts of both; a vehicle's queries to its external controller and their answers; and its
//! figures at the end ([`super::delivery`]).

use super::delivery::deliver_figures;
use mergebed_protocol::counts::MessageCounts;
use mergebed_protocol::keys::{Channel, Keys, Member};
use mergebed_protocol::wire::{self, Message};
use mergebed_protocol::Rejection;
use mergebed_run::figures::ProcessFigures;
use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use tokio::sync::mpsc;
use zenoh::key_expr::KeyExpr;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;
use zenoh::Session;

/// What a subscription delivers to a role's event loop.
pub enum Incoming {
    /// A payload on one of the run's channels.
    Payload(Channel, Vec<u8>),
    /// A liveliness token appeared (`true`) or went away (`false`).
    Alive(String, bool),
}

/// A session bound to one run's keys, with per-channel counts.
pub struct Link {
    pub session: Session,
    pub keys: Keys,
    counts: Arc<Mutex<MessageCounts>>,
    /// The keys of the messages (and monitor samples) this link has published, each declared
    /// once (see [`Link::publish`]). Keys used once per process (figures) are not declared.
    declared: Mutex<HashMap<String, KeyExpr<'static>>>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    /// Where what comes of a vehicle's control queries goes, and how long each may take (see
    /// [`Link::ask`]).
    queries: Option<(mpsc::UnboundedSender<Incoming>, std::time::Duration)>,
    /// Each control query's round trip, ms.
    control_rtt_ms: Arc<Mutex<Vec<f64>>>,
}

impl Link {
    pub fn new(session: Session, keys: Keys) -> Link {
        Link {
            session,
            keys,
            counts: Arc::new(Mutex::new(MessageCounts::default())),
            declared: Mutex::new(HashMap::new()),
            _subscribers: Vec::new(),
            queries: None,
            control_rtt_ms: Arc::new(Mutex::new(Vec::new())),
        }
    }

    /// Sends what comes of each control query the role asks to `tx`, as an input on the
    /// control channel, within `timeout` (`control.external`).
    pub fn answer_queries_to(
        &mut self,
        tx: &mpsc::UnboundedSender<Incoming>,
        timeout: std::time::Duration,
    ) {
        self.queries = Some((tx.clone(), timeout));
    }

    /// Subscribes to `keys`; every sample goes, in arrival order, to `tx`. The callback only
    /// hands the sample over: it runs on zenoh's thread, which must never wait in a publication
    /// (see [`crate::threads`]).
    pub async fn subscribe(
        &mut self,
        keys: &[String],
        tx: &mpsc::UnboundedSender<Incoming>,
    ) -> Result<(), String> {
        for key in keys {
            let tx = tx.clone();
            let run = self.keys.clone();
            let sub = self
                .session
                .declare_subscriber(key.clone())
                .callback(move |sample| {
                    if sample.kind() != SampleKind::Put {
                        return;
                    }
                    if let Some(channel) = run.channel_of(sample.key_expr().as_str()) {
                        let bytes = sample.payload().to_bytes().into_owned();
                        let _ = tx.send(Incoming::Payload(channel, bytes));
                    }
                })
                .await
                .map_err(|e| format!("cannot subscribe to {key}: {e}"))?;
            self._subscribers.push(sub);
        }
        Ok(())
    }

    /// Watches the run's liveliness tokens (those already alive included).
    pub async fn watch_liveliness(
        &self,
        tx: &mpsc::UnboundedSender<Incoming>,
    ) -> Result<(), String> {
        let tx = tx.clone();
        self.session
            .liveliness()
            .declare_subscriber(self.keys.liveliness_all())
            .history(true)
            .callback(move |sample| {
                let alive = sample.kind() == SampleKind::Put;
                let _ = tx.send(Incoming::Alive(
                    sample.key_expr().as_str().to_string(),
                    alive,
                ));
            })
            .background()
            .await
            .map_err(|e| format!("cannot watch liveliness: {e}"))
    }

    /// Publishes one message on its key (reliable, never dropped under congestion).
    ///
    /// The key is declared to the network the first time it is used: the message then names it
    /// by a number, and the router keeps its route. A key nobody declared is one the router
    /// holds no route for (the receivers subscribe to `command/*`, say, not to `command/5`), so it
    /// would match it against every subscription of the run again for each message.
    pub async fn publish(&self, message: &Message) -> Result<(), String> {
        if let Message::ControlQuery(q) = message {
            return self.ask(q).await;
        }
        let bytes = wire::encode(message);
        let key = self.declare(self.keys.of(message)).await?;
        self.counts
            .lock()
            .expect("counts lock")
            .get_mut(Channel::of(message))
            .count_sent(bytes.len());
        self.session
            .put(key.clone(), bytes)
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(|e| format!("cannot publish on {key}: {e}"))
    }

    /// Sends a vehicle's decision query to its external controller (a Zenoh query on
    /// `control/<vid>`, the JSON body as its payload) and, from the query's callback, so that
    /// the role's loop goes on meanwhile, hands what came of it back as a [`ControlReply`]
    /// input ([`Answer`]): the first
    /// reply; [`ReplyOutcome::NoController`] when the query ended with none (nobody serves the
    /// key); [`ReplyOutcome::Late`] when none came within the timeout.
    ///
    /// [`ControlReply`]: mergebed_protocol::wire::ControlReply
    /// [`ReplyOutcome::NoController`]: mergebed_protocol::wire::ReplyOutcome::NoController
    /// [`ReplyOutcome::Late`]: mergebed_protocol::wire::ReplyOutcome::Late
    async fn ask(&self, q: &mergebed_protocol::wire::ControlQuery) -> Result<(), String> {
        let Some((tx, timeout)) = self.queries.clone() else {
            return Err(format!(
                "vehicle {} asked its external controller, but this process has no reply path",
                q.vehicle
            ));
        };
        let key = self.declare(self.keys.control(q.vehicle)).await?;
        self.counts
            .lock()
            .expect("counts lock")
            .get_mut(Channel::Control)
            .count_sent(q.body.len());
        let wait = if q.brief {
            timeout.min(BRIEF_WAIT)
        } else {
            timeout
        };
        // The reply is handed on from zenoh's own thread, in the query's callback (no task to
        // wake on the way); when zenoh drops the callback, the query is over, and if no reply
        // came the guard says why: the query ended before its timeout (nobody serves the key),
        // or it timed out.
        let answer = Answer {
            tx,
            vehicle: q.vehicle,
            decision: q.decision,
            tick: q.tick,
            asked: std::time::Instant::now(),
            wait,
            rtt: self.control_rtt_ms.clone(),
            sent: false,
        };
        let answer = Mutex::new(answer);
        self.session
            .get(key.clone())
            .payload(q.body.clone())
            .consolidation(zenoh::query::ConsolidationMode::None)
            .target(zenoh::query::QueryTarget::BestMatching)
            .timeout(wait)
            .callback(move |reply| answer.lock().expect("answer lock").take(&reply))
            .await
            .map_err(|e| format!("cannot query {key}: {e}"))
    }

    /// `key`, declared on this link's session (once; later calls find it).
    async fn declare(&self, key: String) -> Result<KeyExpr<'static>, String> {
        if let Some(k) = self.declared.lock().expect("declared lock").get(&key) {
            return Ok(k.clone());
        }
        let k = self
            .session
            .declare_keyexpr(key.clone())
            .await
            .map_err(|e| format!("cannot declare {key}: {e}"))?;
        self.declared
            .lock()
            .expect("declared lock")
            .insert(key, k.clone());
        Ok(k)
    }

    pub async fn publish_all(&self, messages: &[Message]) -> Result<(), String> {
        for m in messages {
            self.publish(m).await?;
        }
        Ok(())
    }

    /// Decodes a payload and counts it as received; a payload that does not decode, or decodes
    /// to a message of another channel, is counted as rejected (with its reason) and refused.
    pub fn receive(&self, channel: Channel, bytes: &[u8]) -> Result<Message, Rejection> {
        self.counts
            .lock()
            .expect("counts lock")
            .get_mut(channel)
            .received += 1;
        let decoded = wire::decode_for(channel, bytes);
        if let Err(why) = &decoded {
            self.reject(channel, why);
        }
        decoded
    }

    /// Counts an input handed to the role: received, and refused by `refused`'s reason (by the
    /// wire or by the role).
    pub fn count_input(&self, channel: Channel, refused: Option<&Rejection>) {
        self.counts
            .lock()
            .expect("counts lock")
            .get_mut(channel)
            .received += 1;
        if let Some(why) = refused {
            self.reject(channel, why);
        }
    }

    /// Publishes a monitor payload (see [`Keys::monitor`]); not counted, and a failure only
    /// costs the live view a sample.
    pub async fn publish_monitor(&self, member: Member, payload: Vec<u8>) {
        if let Ok(key) = self.declare(self.keys.monitor(member)).await {
            let _ = self.session.put(key, payload).await;
        }
    }

    /// Counts a message refused, by reason.
    pub fn reject(&self, channel: Channel, why: &Rejection) {
        self.counts
            .lock()
            .expect("counts lock")
            .get_mut(channel)
            .count_rejected(why);
    }

    /// Each control query's round trip so far, ms.
    pub fn control_rtt_ms(&self) -> Vec<f64> {
        self.control_rtt_ms.lock().expect("rtt lock").clone()
    }

    pub fn counts(&self) -> MessageCounts {
        self.counts.lock().expect("counts lock").clone()
    }

    pub async fn declare_alive(
        &self,
        member: Member,
    ) -> Result<zenoh::liveliness::LivelinessToken, String> {
        self.session
            .liveliness()
            .declare_token(self.keys.liveliness(member))
            .await
            .map_err(|e| format!("cannot declare liveliness: {e}"))
    }

    /// Writes the figures to `dir` (if given), publishes them on the run's figures key and
    /// asks for their delivery before the process may close its session (see
    /// [`deliver_figures`]), from a blocking-pool thread: figures can be larger than zenoh's
    /// transmit queue, and the role's task may run on the thread that drains it (see
    /// [`crate::threads`]).
    pub async fn finish(&self, figures: &ProcessFigures, dir: Option<&Path>) -> Result<(), String> {
        let json = serde_json::to_vec(figures).expect("figures serialize");
        if let Some(dir) = dir {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
            let file = dir.join(figures.file_name());
            let tmp = file.with_extension("tmp");
            std::fs::write(&tmp, &json)
                .and_then(|_| std::fs::rename(&tmp, &file))
                .map_err(|e| format!("{}: {e}", file.display()))?;
        }
        let session = self.session.clone();
        let keys = self.keys.clone();
        let member = figures.member;
        let _ = tokio::task::spawn_blocking(move || deliver_figures(&session, &keys, member, json))
            .await;
        Ok(())
    }
}

/// What came of one control query, handed to the role as a [`ControlReply`] input: the first
/// reply ([`Answer::take`]), or, when the query ends without one ([`Drop`]), why.
///
/// [`ControlReply`]: mergebed_protocol::wire::ControlReply
struct Answer {
    tx: mpsc::UnboundedSender<Incoming>,
    vehicle: mergebed_protocol::VehicleId,
    decision: u32,
    tick: mergebed_protocol::timebase::Tick,
    asked: std::time::Instant,
    wait: std::time::Duration,
    rtt: Arc<Mutex<Vec<f64>>>,
    sent: bool,
}

impl Answer {
    fn send(&mut self, outcome: mergebed_protocol::wire::ReplyOutcome) {
        use mergebed_protocol::wire::ControlReply;
        self.sent = true;
        let reply = Message::ControlReply(ControlReply {
            vehicle: self.vehicle,
            decision: self.decision,
            tick: self.tick,
            outcome,
        });
        let _ = self
            .tx
            .send(Incoming::Payload(Channel::Control, wire::encode(&reply)));
    }

    /// The first reply is the answer (a later one, from a second controller, is not taken).
    fn take(&mut self, reply: &zenoh::query::Reply) {
        use mergebed_protocol::wire::{ReplyOutcome, MAX_REPLY};
        if self.sent {
            return;
        }
        // Only answers are round trips (not the waits that ended without one).
        self.rtt
            .lock()
            .expect("rtt lock")
            .push(self.asked.elapsed().as_secs_f64() * 1e3);
        let outcome = match reply.result() {
            Ok(sample) if sample.payload().len() > MAX_REPLY => {
                ReplyOutcome::TooLarge(sample.payload().len() as u64)
            }
            Err(e) if e.payload().len() > MAX_REPLY => {
                ReplyOutcome::TooLarge(e.payload().len() as u64)
            }
            Ok(sample) => ReplyOutcome::Reply(sample.payload().to_bytes().into_owned()),
            Err(e) => {
                ReplyOutcome::Error(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned())
            }
        };
        self.send(outcome);
    }
}

impl Drop for Answer {
    fn drop(&mut self) {
        use mergebed_protocol::wire::ReplyOutcome;
        if !self.sent {
            // zenoh ends a query with no queryable at once, and one nobody answered at its
            // timeout.
            let outcome = if self.asked.elapsed() >= self.wait.mul_f64(0.9) {
                ReplyOutcome::Late
            } else {
                ReplyOutcome::NoController
            };
            self.send(outcome);
        }
    }
}

/// How long a vehicle waits for its external controller while it is lost (see
/// [`mergebed_protocol::wire::ControlQuery::brief`]).
pub const BRIEF_WAIT: std::time::Duration = std::time::Duration::from_millis(200);
