//! The Zenoh side of mergebed: one OS process per role instance, real sessions, real sockets,
//! and everything that starts, joins, secures or watches such processes.
//!
//! - this module and [`roles`]: the driver of the role state machines. It is thin: it opens a
//!   session, subscribes to the keys its role reads, decodes every payload with
//!   [`mergebed_protocol::wire`], hands it to the role's state machine and publishes what comes
//!   back. It counts, per channel, what it sends and receives (and rejects), and at the end
//!   writes its figures (a JSON file for a local launcher, and a publication on `figures/` for a
//!   remote one);
//!   [`threads`]: thread budgets; [`linger`]: the links' socket linger, checked at start;
//!   [`inbox`], [`collect`]: figures gathered over Zenoh;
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
pub mod collect;
pub mod error;
pub mod host;
pub mod host_client;
pub mod inbox;
pub mod launcher;
pub mod linger;
pub mod live;
pub mod process_line;
pub mod robots;
pub mod roles;
pub mod secure;
pub mod threads;
pub mod workdir;

pub use crate::error::Error;
use crate::secure::Secure;
use mergebed_protocol::counts::MessageCounts;
use mergebed_protocol::keys::{Channel, Keys, Member};
use mergebed_protocol::wire::{self, Message};
use mergebed_protocol::Rejection;
use mergebed_run::figures::ProcessFigures;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use tokio::sync::mpsc;
use zenoh::key_expr::KeyExpr;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;
use zenoh::Session;

/// How a process joins the Zenoh network.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct NetArgs {
    /// Listen on this Zenoh endpoint (e.g. tcp/0.0.0.0:7447); the process then acts as a router
    /// that others connect to. Repeatable.
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Connect to this Zenoh endpoint (e.g. tcp/192.168.1.10:7447). Repeatable.
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// A Zenoh configuration file (JSON5); --listen/--connect still apply on top of it.
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Enable multicast scouting (off by default, so that runs never join by accident).
    #[arg(long)]
    pub scouting: bool,
}

impl NetArgs {
    /// The command line these arguments are parsed from.
    pub fn to_args(&self) -> Vec<String> {
        let mut args = Vec::new();
        for e in &self.listen {
            args.extend(["--listen".into(), e.clone()]);
        }
        for e in &self.connect {
            args.extend(["--connect".into(), e.clone()]);
        }
        if let Some(file) = &self.zenoh_config {
            args.extend(["--zenoh-config".into(), file.display().to_string()]);
        }
        if self.scouting {
            args.push("--scouting".into());
        }
        args
    }

    /// How a process with these arguments uses zenoh: as a client only when it neither listens
    /// nor takes its mode from a configuration file.
    pub fn threads(&self) -> threads::Use {
        if self.listen.is_empty() && self.zenoh_config.is_none() {
            threads::Use::Client
        } else {
            threads::Use::Router
        }
    }
}

fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).expect("strings serialize")
}

/// Opens a session: a router when it listens, a client of the given endpoints otherwise. With
/// `secure`, every link is mutual TLS with that identity, and a router enforces the run's access
/// rules. `lease_s` (the scenario's `network.lease_s`) is the link lease: how long a silent peer
/// keeps its session (and its liveliness token).
pub async fn open_session(
    net: &NetArgs,
    secure: Option<&Secure>,
    lease_s: f64,
) -> Result<Session, Error> {
    let config = session_config(net, secure, lease_s)?;
    zenoh::open(config)
        .await
        .map_err(|e| Error::Other(format!("cannot open a Zenoh session: {e}")))
}

/// The configuration [`open_session`] opens (a host agent adds to it before it opens).
pub fn session_config(
    net: &NetArgs,
    secure: Option<&Secure>,
    lease_s: f64,
) -> Result<zenoh::Config, Error> {
    if let Some(secure) = secure {
        if let Some(path) = &net.zenoh_config {
            // A file could listen, or make the session a router, where `configure` cannot see
            // it: the refusal to listen and the access rules would be bypassed.
            return Err(crate::secure::SecureError::Link(format!(
                "--zenoh-config {} cannot be combined with --secure: a secure session's links \
                 are set by --listen and --connect only",
                path.display()
            ))
            .into());
        }
        let mut config = plain_config(net, lease_s)?;
        secure.configure(&mut config, &net.listen, &net.connect)?;
        return Ok(config);
    }
    Ok(plain_config(net, lease_s)?)
}

/// [`session_config`] without the keys of a secure run.
fn plain_config(net: &NetArgs, lease_s: f64) -> Result<zenoh::Config, String> {
    linger::check()?;
    let mut config = match &net.zenoh_config {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|e| format!("--zenoh-config {}: {e}", path.display()))?,
        None => zenoh::Config::default(),
    };
    let set = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v)
            .map_err(|e| format!("zenoh configuration {k} = {v}: {e}"))
    };
    if net.listen.is_empty() && net.connect.is_empty() && net.zenoh_config.is_none() {
        return Err("give --listen ENDPOINT or --connect ENDPOINT (or --zenoh-config FILE)".into());
    }
    if !net.listen.is_empty() {
        set(&mut config, "mode", r#""router""#)?;
        set(&mut config, "listen/endpoints", &json_list(&net.listen))?;
    } else if net.zenoh_config.is_none() {
        set(&mut config, "mode", r#""client""#)?;
        set(&mut config, "listen/endpoints", "[]")?;
    }
    if !net.connect.is_empty() {
        set(&mut config, "connect/endpoints", &json_list(&net.connect))?;
        // Wait for the peer rather than fail when it starts a little later.
        set(&mut config, "connect/timeout_ms", "30000")?;
        set(
            &mut config,
            "connect/retry",
            "{period_init_ms: 50, period_max_ms: 500, period_increase_factor: 2}",
        )?;
    }
    // Zenoh's default lease is 10 s: a frozen process, or one behind a cut link, would hold its
    // liveliness token that long. Keep-alives go out four times a lease.
    let lease_ms = (lease_s * 1000.0).round() as u64;
    set(
        &mut config,
        "transport/link/tx/lease",
        &lease_ms.to_string(),
    )?;
    let scouting = if net.scouting { "true" } else { "false" };
    set(&mut config, "scouting/multicast/enabled", scouting)?;
    set(&mut config, "scouting/gossip/enabled", scouting)?;
    if !net.scouting {
        // A router waits this long after it starts for scouted peers (500 ms by default, on
        // every launcher start): with scouting off there are none to wait for.
        set(&mut config, "scouting/delay", "0")?;
    }
    Ok(config)
}

/// A TCP port free on loopback now, taken below the kernel's ephemeral range (32768-60999 by
/// default): a port from bind(0) comes from that range, so between the check and zenoh's own
/// bind any outgoing connection on the machine could be given it. Ports are handed out in turn
/// from a start that depends on the process, so that processes started together do not try the
/// same ones. (The tests' rare "address already in use" came back with this too, so it had
/// another cause: `test_router` retries and names the holder.)
pub fn free_port() -> Result<u16, String> {
    use std::sync::atomic::{AtomicU32, Ordering};
    const FIRST: u32 = 20_000;
    const COUNT: u32 = 12_000;
    static NEXT: AtomicU32 = AtomicU32::new(0);
    let start = std::process::id().wrapping_mul(7919) % COUNT;
    for _ in 0..COUNT {
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let port = (FIRST + (start + n) % COUNT) as u16;
        if std::net::TcpListener::bind(("127.0.0.1", port)).is_ok() {
            return Ok(port);
        }
    }
    Err(format!(
        "no free TCP port on loopback in {FIRST}-{}",
        FIRST + COUNT - 1
    ))
}

/// Resolves on Ctrl-C (SIGINT) or SIGTERM: every process then stops and writes what it has.
pub async fn shutdown_signal() {
    match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
        Ok(mut term) => {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
        }
        Err(_) => {
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

/// Closes a session without ever hanging the process on a peer that is gone.
pub async fn close(session: &Session) {
    let _ = tokio::time::timeout(std::time::Duration::from_secs(2), session.close()).await;
}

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
    /// (see [`threads`]).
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
    /// [`threads`]).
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
