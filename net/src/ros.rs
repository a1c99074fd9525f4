//! A ROS 2 graph reached over Zenoh, without ROS: a session of its own on the robots' network
//! (a zenoh-bridge-ros2dds or an rmw_zenoh router), topics as keys, CDR samples as payloads,
//! and under rmw_zenoh the attachment every sample carries and the liveliness tokens that make
//! `ros2 node list` and `ros2 topic list` show this process (docs/ros2.md).

use super::{open_session, NetArgs};
use mergebed_robots::config::ZenohSpec;
use mergebed_robots::ros2::{
    self, Attachment, Entity, GraphEntity, MsgType, Reliability, Transport,
};
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::Arc;
use zenoh::liveliness::LivelinessToken;
use zenoh::sample::SampleKind;
use zenoh::{Session, Wait};

/// The lease of the robots' session, s.
const LEASE_S: f64 = 10.0;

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
