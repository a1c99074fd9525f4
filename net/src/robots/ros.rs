//! A ROS 2 graph reached over Zenoh, without ROS: a session of its own on the robots' network
//! (a zenoh-bridge-ros2dds or an rmw_zenoh router), topics as keys, CDR samples as payloads,
//! and under rmw_zenoh the attachment every sample carries and the liveliness tokens that make
//! `ros2 node list` and `ros2 topic list` show this process (docs/ros2.md). It also watches
//! the tokens that tell whether a topic has a subscriber ([`RosNode::watch_subscribers`]).

use crate::{open_session, NetArgs};
use mergebed_robots::config::ZenohSpec;
use mergebed_robots::ros2::{
    self, Attachment, Entity, GraphEntity, MsgType, Reliability, Transport,
};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::liveliness::LivelinessToken;
use zenoh::sample::SampleKind;
use zenoh::{Session, Wait};

/// The lease of the robots' session, s.
const LEASE_S: f64 = 10.0;

/// How long the first look at a topic's subscriber tokens may take: a liveliness query answered
/// by the routers of the robots' network, which know every token already.
const FIRST_LOOK: Duration = Duration::from_secs(2);

/// What the robots' network shows of one topic's subscribers ([`RosNode::watch_subscribers`]).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Subscribers {
    /// Subscriptions of the type mergebed publishes.
    pub matching: usize,
    /// The types of the others (a subscriber of another type takes none of mergebed's samples).
    pub other_types: Vec<String>,
}

impl Subscribers {
    fn of(tokens: &BTreeMap<String, ros2::SubscriberToken>) -> Subscribers {
        let mut other_types: Vec<String> = tokens
            .values()
            .filter(|t| !t.matches)
            .map(|t| t.ty.clone())
            .collect();
        other_types.sort();
        other_types.dedup();
        Subscribers {
            matching: tokens.values().filter(|t| t.matches).count(),
            other_types,
        }
    }
}

/// One ROS 2 node on the robots' Zenoh network.
pub struct RosNode {
    pub session: Session,
    transport: Transport,
    name: String,
    next_entity: u32,
    tokens: Vec<LivelinessToken>,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

/// A topic this node publishes.
pub struct RosPublisher {
    publisher: zenoh::pubsub::Publisher<'static>,
    /// rmw_zenoh: the publisher's GID and its next sequence number.
    attach: Option<([u8; 16], AtomicI64)>,
}

impl RosNode {
    /// Opens the robots' session (`spec`'s endpoints, or `overrides` when given) as node
    /// `name`.
    pub async fn open(
        spec: &ZenohSpec,
        overrides: &NetArgs,
        transport: Transport,
        name: &str,
    ) -> Result<RosNode, String> {
        let net = if overrides.connect.is_empty() && overrides.listen.is_empty() {
            NetArgs {
                connect: spec.connect.clone(),
                listen: spec.listen.clone(),
                ..overrides.clone()
            }
        } else {
            overrides.clone()
        };
        if net.connect.is_empty() && net.listen.is_empty() && net.zenoh_config.is_none() {
            return Err(
                "the robots file's [zenoh] gives no endpoint (connect = [\"tcp/ROBOT:7447\"] for \
                 the bridge on the robot), and none was given on the command line"
                    .into(),
            );
        }
        let session = open_session(&net, None, LEASE_S)
            .await
            .map_err(|e| format!("the robots' Zenoh network: {e}"))?;
        let mut node = RosNode {
            session,
            transport,
            name: name.to_string(),
            next_entity: 0,
            tokens: Vec::new(),
            subscribers: Vec::new(),
        };
        node.declare(Entity::Node, None).await?;
        Ok(node)
    }

    pub fn transport(&self) -> &Transport {
        &self.transport
    }

    /// Under rmw_zenoh, the graph token of one more entity of this node.
    async fn declare(
        &mut self,
        kind: Entity,
        topic: Option<(&str, &MsgType, Reliability)>,
    ) -> Result<(), String> {
        let Transport::RmwZenoh { domain } = self.transport else {
            return Ok(());
        };
        let zid = self.session.zid().to_string();
        let entity_id = self.next_entity;
        self.next_entity += 1;
        let key = ros2::graph_token(&GraphEntity {
            domain,
            session: &zid,
            node_id: 0,
            entity_id,
            kind,
            namespace: "/",
            node: &self.name,
            topic: topic.map(|(t, ty, r)| (t, ty, ros2::qos_text(r, 10))),
        });
        let token = self
            .session
            .liveliness()
            .declare_token(key.clone())
            .await
            .map_err(|e| format!("cannot declare the graph token {key}: {e}"))?;
        self.tokens.push(token);
        Ok(())
    }

    /// Calls `on_sample` with every sample of `topic` (CDR with its header), on zenoh's thread:
    /// it must only hand the bytes over.
    pub async fn subscribe(
        &mut self,
        topic: &str,
        ty: &MsgType,
        qos: Reliability,
        on_sample: impl Fn(&[u8]) + Send + Sync + 'static,
    ) -> Result<(), String> {
        let key = self
            .transport
            .key(topic, ty)
            .map_err(|e| format!("{topic}: {e}"))?;
        let sub = self
            .session
            .declare_subscriber(key.clone())
            .callback(move |sample| {
                if sample.kind() == SampleKind::Put {
                    on_sample(&sample.payload().to_bytes());
                }
            })
            .await
            .map_err(|e| format!("cannot subscribe to {key}: {e}"))?;
        self.subscribers.push(sub);
        self.declare(Entity::Subscription, Some((topic, ty, qos)))
            .await?;
        Ok(())
    }

    /// Calls `on_change` with what the robots' network shows of the subscribers of `topic`
    /// (type `ty`): once when this returns, from a liveliness query, then at every token that
    /// appears or goes. Over zenoh-bridge-ros2dds the tokens are the bridge's route tokens (the
    /// bridge declares one once it has discovered a DDS reader of the topic and subscribes to
    /// its key); under rmw_zenoh, the graph's subscription tokens. A mere Zenoh subscriber (a
    /// recorder, `z_sub`) declares neither, so it is not taken for the robot's driver.
    /// `on_change` runs on zenoh's thread: it must only hand the news over.
    pub async fn watch_subscribers(
        &mut self,
        topic: &str,
        ty: &'static MsgType,
        on_change: impl Fn(Subscribers) + Send + Sync + 'static,
    ) -> Result<(), String> {
        let selector = self
            .transport
            .subscriber_tokens(topic, ty)
            .map_err(|e| format!("{topic}: {e}"))?;
        let tokens: Arc<Mutex<BTreeMap<String, ros2::SubscriberToken>>> = Arc::default();
        let on_change = Arc::new(on_change);
        let transport = self.transport.clone();
        let (t, tell) = (tokens.clone(), on_change.clone());
        let sub = self
            .session
            .liveliness()
            .declare_subscriber(selector.clone())
            .history(true)
            .callback(move |sample| {
                let key = sample.key_expr().as_str();
                let now = {
                    let mut t = t.lock().expect("tokens lock");
                    match sample.kind() {
                        SampleKind::Put => match transport.subscriber_token(key, ty) {
                            Some(read) => {
                                t.insert(key.to_string(), read);
                            }
                            None => return,
                        },
                        SampleKind::Delete => {
                            if t.remove(key).is_none() {
                                return;
                            }
                        }
                    }
                    Subscribers::of(&t)
                };
                tell(now);
            })
            .await
            .map_err(|e| format!("cannot watch the subscribers of {topic} ({selector}): {e}"))?;
        self.subscribers.push(sub);
        // The subscriber's history comes in the background; a query awaited here makes what is
        // known already known before the first command goes out. (A token that goes between
        // the query's answer and its reading here would stay counted: the robot plant starts
        // right after, so that is a driver stopping within milliseconds of the plant's start.)
        let replies = self
            .session
            .liveliness()
            .get(selector.clone())
            .timeout(FIRST_LOOK)
            .await
            .map_err(|e| format!("cannot query the subscribers of {topic} ({selector}): {e}"))?;
        let deadline = tokio::time::Instant::now() + FIRST_LOOK;
        while let Ok(Ok(reply)) = tokio::time::timeout_at(deadline, replies.recv_async()).await {
            let Ok(sample) = reply.result() else { continue };
            let key = sample.key_expr().as_str();
            if let Some(read) = self.transport.subscriber_token(key, ty) {
                tokens
                    .lock()
                    .expect("tokens lock")
                    .insert(key.to_string(), read);
            }
        }
        let now = Subscribers::of(&tokens.lock().expect("tokens lock"));
        on_change(now);
        Ok(())
    }

    /// Over zenoh-bridge-ros2dds, declares the token the bridge declares while it routes
    /// `topic` (type `ty`) to a DDS reader: what a robot behind a real bridge shows, for
    /// `mergebed fake-robots` to show it too. Under rmw_zenoh a subscription's graph token
    /// ([`RosNode::subscribe`]) already says it.
    pub async fn declare_bridge_route(&mut self, topic: &str, ty: &MsgType) -> Result<(), String> {
        if !matches!(self.transport, Transport::Ros2Dds { .. }) {
            return Ok(());
        }
        let key = self
            .transport
            .key(topic, ty)
            .map_err(|e| format!("{topic}: {e}"))?;
        let zid = self.session.zid().to_string();
        // A keyless, reliable, volatile keep-last-10 reader, in the bridge's QoS text.
        let token = ros2::bridge_route_token(&zid, &key, ty, &ros2::bridge_reader_qos(ty.hash));
        let t = self
            .session
            .liveliness()
            .declare_token(token.clone())
            .await
            .map_err(|e| format!("cannot declare the route token {token}: {e}"))?;
        self.tokens.push(t);
        Ok(())
    }

    /// A publisher of `topic`.
    pub async fn publisher(
        &mut self,
        topic: &str,
        ty: &MsgType,
        qos: Reliability,
    ) -> Result<Arc<RosPublisher>, String> {
        let key = self
            .transport
            .key(topic, ty)
            .map_err(|e| format!("{topic}: {e}"))?;
        let publisher = self
            .session
            .declare_publisher(key.clone())
            .await
            .map_err(|e| format!("cannot publish on {key}: {e}"))?;
        let attach = self.transport.attachments().then(|| {
            // A GID unique to this session and entity: a digest of both.
            use sha2::Digest;
            let digest =
                sha2::Sha256::digest(format!("{}/{}", self.session.zid(), self.next_entity));
            let mut gid = [0u8; 16];
            gid.copy_from_slice(&digest[..16]);
            (gid, AtomicI64::new(1))
        });
        self.declare(Entity::Publisher, Some((topic, ty, qos)))
            .await?;
        Ok(Arc::new(RosPublisher { publisher, attach }))
    }
}

impl RosPublisher {
    fn attachment(&self) -> Option<Vec<u8>> {
        let (gid, seq) = self.attach.as_ref()?;
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as i64);
        Some(
            Attachment {
                sequence: seq.fetch_add(1, Ordering::Relaxed),
                timestamp_ns: now,
                gid: *gid,
            }
            .encode()
            .to_vec(),
        )
    }

    /// Publishes one CDR sample.
    pub async fn put(&self, sample: Vec<u8>) -> Result<(), String> {
        let put = self.publisher.put(sample);
        let put = match self.attachment() {
            Some(a) => put.attachment(a),
            None => put,
        };
        put.await.map_err(|e| format!("cannot publish: {e}"))
    }

    /// Publishes one CDR sample without an async context (a drop guard's last stop).
    pub fn put_now(&self, sample: Vec<u8>) {
        let put = self.publisher.put(sample);
        let put = match self.attachment() {
            Some(a) => put.attachment(a),
            None => put,
        };
        let _ = put.wait();
    }
}

/// The bridge's clock: UNIX seconds, as ROS 2 stamps its messages.
pub fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}
