//! Where a ROS 2 topic lives on Zenoh, for the two ways a robot's ROS 2 graph reaches a Zenoh
//! network without a ROS installation on mergebed's side:
//!
//! - **zenoh-bridge-ros2dds** (a bridge next to DDS nodes): the key is the bridge's namespace
//!   without its leading `/`, then the topic's fully qualified name without its leading `/`
//!   (the bridge *adds* its namespace; every topic is routed); the payload is the CDR sample
//!   with its encapsulation header; no attachment. The bridge tells which topics it routes with
//!   liveliness tokens of its own ([`bridge_route_token`]).
//! - **rmw_zenoh** (Jazzy and later, nodes on Zenoh themselves): the key is
//!   `<domain>/<name without leading />/<DDS type name>/<RIHS01 type hash>`; every sample carries
//!   a 33-byte attachment ([`Attachment`]); subscribers drop samples without one. Liveliness
//!   tokens under `@ros2_lv` make the graph (`ros2 topic list`) show an entity
//!   ([`graph_token`]).
//!
//! From rmw_zenoh's docs/design.md ("Topic and Service name mapping to Zenoh key expressions",
//! "Graph Cache", "Publishers") and zenoh-plugin-ros2dds's code (`ros2_utils.rs`,
//! `liveliness_mgt.rs`), with the bridge's keys as the real bridge produced them; docs/ros2.md
//! holds both.

use std::fmt;

/// A message type as the two transports name it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MsgType {
    /// `package/msg/Name`.
    pub ros: &'static str,
    /// The DDS type name rmw implementations register: `package::msg::dds_::Name_`.
    pub dds: &'static str,
    /// Its type hash (REP-2011, RIHS01), as `RIHS01_<64 hex>`; Jazzy's definitions.
    pub hash: &'static str,
}

pub const POSE_STAMPED: MsgType = MsgType {
    ros: "geometry_msgs/msg/PoseStamped",
    dds: "geometry_msgs::msg::dds_::PoseStamped_",
    hash: "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
};
pub const TWIST: MsgType = MsgType {
    ros: "geometry_msgs/msg/Twist",
    dds: "geometry_msgs::msg::dds_::Twist_",
    hash: "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
};
pub const TWIST_STAMPED: MsgType = MsgType {
    ros: "geometry_msgs/msg/TwistStamped",
    dds: "geometry_msgs::msg::dds_::TwistStamped_",
    hash: "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
};
pub const ODOMETRY: MsgType = MsgType {
    ros: "nav_msgs/msg/Odometry",
    dds: "nav_msgs::msg::dds_::Odometry_",
    hash: "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
};
pub const ACKERMANN_DRIVE_STAMPED: MsgType = MsgType {
    ros: "ackermann_msgs/msg/AckermannDriveStamped",
    dds: "ackermann_msgs::msg::dds_::AckermannDriveStamped_",
    hash: "RIHS01_48ca7612a08d3bb72744fd98b71b7cf2ea24c6ad50fa4e1aa0bbad963c90d8cf",
};
/// The e-stop topic's type (its payload is never read).
pub const EMPTY: MsgType = MsgType {
    ros: "std_msgs/msg/Empty",
    dds: "std_msgs::msg::dds_::Empty_",
    hash: "RIHS01_20b625256f32d5dbc0d04fee44f43c41e51c70d3502f84b4a08e7a9c26a96312",
};

/// Every type mergebed reads or writes.
pub const TYPES: [MsgType; 6] = [
    POSE_STAMPED,
    TWIST,
    TWIST_STAMPED,
    ODOMETRY,
    ACKERMANN_DRIVE_STAMPED,
    EMPTY,
];

/// The DDS type name of a `package/msg/Name` type.
pub fn dds_type_name(ros: &str) -> Option<String> {
    let mut parts = ros.split('/');
    let (Some(package), Some("msg"), Some(name), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return None;
    };
    (!package.is_empty() && !name.is_empty()).then(|| format!("{package}::msg::dds_::{name}_"))
}

/// A ROS 2 name that is wrong, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NameError(pub String);

impl fmt::Display for NameError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for NameError {}

/// Checks a fully qualified ROS 2 name (topic or namespace): `/` then tokens of letters,
/// digits and `_` separated by single `/`, no token starting with a digit, no trailing `/`
/// (the namespace `/` alone is the root).
pub fn check_fully_qualified(name: &str) -> Result<(), NameError> {
    let fail = |why: &str| Err(NameError(format!("ROS name `{name}`: {why}")));
    let Some(rest) = name.strip_prefix('/') else {
        return fail("must start with `/` (a fully qualified name)");
    };
    if rest.is_empty() {
        return Ok(());
    }
    for token in rest.split('/') {
        if token.is_empty() {
            return fail("has an empty token (`//` or a trailing `/`)");
        }
        if token.starts_with(|c: char| c.is_ascii_digit()) {
            return fail("has a token starting with a digit");
        }
        if !token.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return fail("may hold only letters, digits, `_` and `/`");
        }
    }
    Ok(())
}

/// `namespace` + `topic`: a topic that starts with `/` is already fully qualified; any other is
/// relative to the namespace.
pub fn qualify(namespace: &str, topic: &str) -> Result<String, NameError> {
    check_fully_qualified(namespace)?;
    let name = if topic.starts_with('/') {
        topic.to_string()
    } else if namespace == "/" {
        format!("/{topic}")
    } else {
        format!("{namespace}/{topic}")
    };
    check_fully_qualified(&name)?;
    Ok(name)
}

/// How a robot's ROS 2 graph is reached over Zenoh.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Transport {
    /// Through zenoh-bridge-ros2dds, started with `--namespace` `bridge_namespace` (`/` by
    /// default): the bridge puts it in front of every DDS name it routes to Zenoh, and takes it
    /// off what it routes back to DDS.
    Ros2Dds { bridge_namespace: String },
    /// rmw_zenoh nodes on domain `domain` (`ROS_DOMAIN_ID`).
    RmwZenoh { domain: u32 },
}

impl Transport {
    /// The Zenoh key of topic `name` (fully qualified, as the robot's DDS side names it) of type
    /// `ty`.
    pub fn key(&self, name: &str, ty: &MsgType) -> Result<String, NameError> {
        check_fully_qualified(name)?;
        let bare = name.trim_start_matches('/');
        match self {
            Transport::Ros2Dds { bridge_namespace } => {
                check_fully_qualified(bridge_namespace)?;
                // As the bridge does: the namespace without its `/`, then the name without its
                // `/`; under `/`, the name alone. The root topic `/` has no key.
                if bare.is_empty() {
                    return Err(NameError(format!(
                        "topic `{name}`: the root is not a topic"
                    )));
                }
                Ok(match bridge_namespace.trim_start_matches('/') {
                    "" => bare.to_string(),
                    ns => format!("{ns}/{bare}"),
                })
            }
            Transport::RmwZenoh { domain } => Ok(format!("{domain}/{bare}/{}/{}", ty.dds, ty.hash)),
        }
    }

    /// Whether its samples carry (and its subscribers require) an [`Attachment`].
    pub fn attachments(&self) -> bool {
        matches!(self, Transport::RmwZenoh { .. })
    }

    /// The liveliness key expression that matches every token telling that something on the
    /// robots' network subscribes to topic `name` (any type: [`Transport::subscriber_token`]
    /// reads the type). Over zenoh-bridge-ros2dds, the bridge's route tokens for the key (a
    /// route exists once the bridge has discovered a DDS reader of the topic); under rmw_zenoh,
    /// the graph's subscription tokens for the topic.
    pub fn subscriber_tokens(&self, name: &str, ty: &MsgType) -> Result<String, NameError> {
        let key = self.key(name, ty)?;
        Ok(match self {
            Transport::Ros2Dds { .. } => {
                format!("@/*/{BRIDGE_LV}/MS/{}/**", bridge_escape(&key))
            }
            // @ros2_lv/<domain>/<session>/<node id>/<entity id>/MS/<enclave>/<namespace>/
            // <node>/<topic>/<type>/<hash>/<qos>
            Transport::RmwZenoh { domain } => {
                format!("@ros2_lv/{domain}/*/*/*/MS/*/*/*/{}/**", mangle(name))
            }
        })
    }

    /// What a token matched by [`Transport::subscriber_tokens`] says: the type of the
    /// subscription, and whether it is `ty` (so that samples of `ty` reach it). `None` for a key
    /// that is not such a token.
    pub fn subscriber_token(&self, token: &str, ty: &MsgType) -> Option<SubscriberToken> {
        let chunks: Vec<&str> = token.split('/').collect();
        match self {
            // @/<zid>/@ros2_lv/MS/<key>/<type>/<qos>
            Transport::Ros2Dds { .. } => {
                // The QoS text is one chunk today; more after it would still be a route.
                let ["@", _zid, BRIDGE_LV, "MS", _key, typ, _qos, ..] = chunks[..] else {
                    return None;
                };
                let typ = typ.replace(BRIDGE_SLASH, "/");
                Some(SubscriberToken {
                    matches: typ == ty.ros,
                    ty: typ,
                })
            }
            Transport::RmwZenoh { .. } => {
                let ["@ros2_lv", _, _, _, _, "MS", _, _, _, _topic, dds, hash, ..] = chunks[..]
                else {
                    return None;
                };
                Some(SubscriberToken {
                    matches: dds == ty.dds && hash == ty.hash,
                    ty: format!("{dds} {hash}"),
                })
            }
        }
    }
}

/// What one subscriber token says ([`Transport::subscriber_token`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SubscriberToken {
    /// The subscription's type, as the token names it.
    pub ty: String,
    /// It is the type mergebed publishes.
    pub matches: bool,
}

/// The chunk under which zenoh-bridge-ros2dds keeps its liveliness tokens, after `@/<zid>`.
const BRIDGE_LV: &str = "@ros2_lv";

/// What the bridge writes for `/` in a key or type name inside one chunk of its tokens.
const BRIDGE_SLASH: char = '§';

fn bridge_escape(s: &str) -> String {
    s.replace('/', &BRIDGE_SLASH.to_string())
}

/// The QoS text of a route token for a keyless (no key fields), reliable, volatile, keep-last-10
/// DDS reader of a type with hash `hash`, as the real bridge wrote it for such a reader:
/// cyclors' numbers for reliable (1) and keep last (0), the default durability left out, then
/// the reader's USER_DATA (Iron and later put the type hash there).
pub fn bridge_reader_qos(hash: &str) -> String {
    format!(":1::0,10:typehash={hash};")
}

/// The liveliness token zenoh-bridge-ros2dds session `zid` declares while it routes Zenoh key
/// `key` to DDS readers of type `ty` (a "route subscriber": it subscribes to the key on Zenoh
/// and writes to DDS): `@/<zid>/@ros2_lv/MS/<key>/<type>/<qos>`, with each `/` of the key and
/// type written `§`. `qos` is the bridge's text of the DDS reader's QoS
/// (`[K]:<reliability>:<durability>:<history>,<depth>`, cyclors' numbers); the check of a
/// route reads none of it. mergebed's fake robots declare this token as the bridge would.
pub fn bridge_route_token(zid: &str, key: &str, ty: &MsgType, qos: &str) -> String {
    format!(
        "@/{zid}/{BRIDGE_LV}/MS/{}/{}/{qos}",
        bridge_escape(key),
        bridge_escape(ty.ros)
    )
}

/// What rmw_zenoh attaches to each sample: the publisher's sequence number, the source
/// timestamp (ns since the UNIX epoch) and the publisher's GID. 33 bytes: `i64` LE, `i64` LE,
/// the GID's length (16) as one byte, the GID.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attachment {
    pub sequence: i64,
    pub timestamp_ns: i64,
    pub gid: [u8; 16],
}

/// The encoded size of an [`Attachment`].
pub const ATTACHMENT_LEN: usize = 33;

impl Attachment {
    pub fn encode(&self) -> [u8; ATTACHMENT_LEN] {
        let mut out = [0u8; ATTACHMENT_LEN];
        out[..8].copy_from_slice(&self.sequence.to_le_bytes());
        out[8..16].copy_from_slice(&self.timestamp_ns.to_le_bytes());
        out[16] = 16;
        out[17..].copy_from_slice(&self.gid);
        out
    }

    pub fn decode(bytes: &[u8]) -> Result<Attachment, String> {
        if bytes.len() != ATTACHMENT_LEN {
            return Err(format!(
                "an rmw_zenoh attachment is {ATTACHMENT_LEN} bytes, not {}",
                bytes.len()
            ));
        }
        if bytes[16] != 16 {
            return Err(format!(
                "an rmw_zenoh attachment's GID is 16 bytes, this one says {}",
                bytes[16]
            ));
        }
        let word =
            |r: std::ops::Range<usize>| i64::from_le_bytes(bytes[r].try_into().expect("8 bytes"));
        Ok(Attachment {
            sequence: word(0..8),
            timestamp_ns: word(8..16),
            gid: bytes[17..].try_into().expect("16 bytes"),
        })
    }
}

/// How a subscription or publisher delivers, as ROS 2 QoS says it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reliability {
    Reliable,
    BestEffort,
}

/// The QoS of an entity as rmw_zenoh writes it into graph tokens:
/// `<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<s>,<ns>`,
/// each field empty when it is the default (reliable, volatile, keep last; no deadline, no
/// lifespan, automatic liveliness). mergebed's entities are volatile keep-last ones.
pub fn qos_text(reliability: Reliability, depth: u32) -> String {
    let r = match reliability {
        Reliability::Reliable => "",
        Reliability::BestEffort => "2",
    };
    format!("{r}::,{depth}:,:,:,,")
}

/// The kind of a graph entity.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Entity {
    Node,
    Publisher,
    Subscription,
}

impl Entity {
    fn code(self) -> &'static str {
        match self {
            Entity::Node => "NN",
            Entity::Publisher => "MP",
            Entity::Subscription => "MS",
        }
    }
}

/// A name with each `/` replaced by `%`, as graph tokens carry names (`%` alone for none).
pub fn mangle(name: &str) -> String {
    if name.is_empty() || name == "/" {
        "%".into()
    } else {
        name.replace('/', "%")
    }
}

/// What a graph token says about one entity.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GraphEntity<'a> {
    pub domain: u32,
    /// The Zenoh session id, as zenoh prints it (hex).
    pub session: &'a str,
    pub node_id: u32,
    /// The entity's id in its node (the node's own id for the node).
    pub entity_id: u32,
    pub kind: Entity,
    pub namespace: &'a str,
    pub node: &'a str,
    /// For a publisher or subscription: topic (fully qualified), type and QoS text.
    pub topic: Option<(&'a str, &'a MsgType, String)>,
}

/// The liveliness token that makes rmw_zenoh's graph (and `ros2 topic list`, `ros2 node list`)
/// see `e`: `@ros2_lv/<domain>/<session>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/
/// <node>[/<topic>/<type>/<hash>/<qos>]`, names mangled, no SROS enclave (`%`).
pub fn graph_token(e: &GraphEntity) -> String {
    let mut key = format!(
        "@ros2_lv/{}/{}/{}/{}/{}/%/{}/{}",
        e.domain,
        e.session,
        e.node_id,
        e.entity_id,
        e.kind.code(),
        mangle(e.namespace),
        e.node
    );
    if let Some((topic, ty, qos)) = &e.topic {
        key.push_str(&format!("/{}/{}/{}/{qos}", mangle(topic), ty.dds, ty.hash));
    }
    key
}

#[cfg(test)]
mod tests {
    use super::*;

    /// rmw_zenoh's docs/design.md: `chatter` of `std_msgs/msg/String` on domain 0, with and
    /// without the `/robot1` namespace. Our rule, with the documented hash.
    #[test]
    fn keys_match_rmw_zenoh_documented_examples() {
        let string = MsgType {
            ros: "std_msgs/msg/String",
            dds: "std_msgs::msg::dds_::String_",
            hash: "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
        };
        let zenoh = Transport::RmwZenoh { domain: 0 };
        assert_eq!(
            zenoh.key("/chatter", &string).unwrap(),
            "0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
        );
        assert_eq!(
            zenoh
                .key(&qualify("/robot1", "chatter").unwrap(), &string)
                .unwrap(),
            "0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
        );
        assert_eq!(dds_type_name("std_msgs/msg/String").unwrap(), string.dds);
        for t in TYPES {
            assert_eq!(dds_type_name(t.ros).as_deref(), Some(t.dds), "{}", t.ros);
            assert!(t.hash.starts_with("RIHS01_") && t.hash.len() == 7 + 64);
        }
        assert_eq!(
            Transport::RmwZenoh { domain: 42 }
                .key("/vrpn_mocap/limo3/pose", &POSE_STAMPED)
                .unwrap(),
            format!(
                "42/vrpn_mocap/limo3/pose/geometry_msgs::msg::dds_::PoseStamped_/{}",
                POSE_STAMPED.hash
            )
        );
    }

    /// The documented graph tokens of the `listener` node and its `chatter` subscription.
    #[test]
    fn graph_tokens_match_the_documented_ones() {
        let string = MsgType {
            ros: "std_msgs/msg/String",
            dds: "std_msgs::msg::dds_::String_",
            hash: "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
        };
        let node = GraphEntity {
            domain: 2,
            session: "aac3178e146ba6f1fc6e6a4085e77f21",
            node_id: 0,
            entity_id: 0,
            kind: Entity::Node,
            namespace: "/",
            node: "listener",
            topic: None,
        };
        assert_eq!(
            graph_token(&node),
            "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
        );
        let sub = GraphEntity {
            entity_id: 10,
            kind: Entity::Subscription,
            topic: Some(("/chatter", &string, qos_text(Reliability::Reliable, 10))),
            ..node
        };
        assert_eq!(
            graph_token(&sub),
            "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,10:,:,:,,"
        );
        assert_eq!(mangle("/limo3"), "%limo3");
        assert_eq!(qos_text(Reliability::BestEffort, 1), "2::,1:,:,:,,");
    }

    /// The keys the real zenoh-bridge-ros2dds (zenoh-plugin-ros2dds 1.10.2) produced: started
    /// with `--namespace /limo3`, it routed DDS `/cmd_vel` as `limo3/cmd_vel` and
    /// `/vrpn_mocap/limo3/pose` as `limo3/vrpn_mocap/limo3/pose`; under `/`, the name without
    /// its `/`.
    #[test]
    fn bridge_keys_are_its_namespace_then_the_name() {
        let root = Transport::Ros2Dds {
            bridge_namespace: "/".into(),
        };
        assert_eq!(root.key("/limo3/cmd_vel", &TWIST).unwrap(), "limo3/cmd_vel");
        assert_eq!(root.key("/cmd_vel", &TWIST).unwrap(), "cmd_vel");
        assert_eq!(
            root.key("/vrpn_mocap/limo3/pose", &POSE_STAMPED).unwrap(),
            "vrpn_mocap/limo3/pose"
        );
        assert!(!root.attachments());
        let ns = Transport::Ros2Dds {
            bridge_namespace: "/limo3".into(),
        };
        assert_eq!(ns.key("/cmd_vel", &TWIST).unwrap(), "limo3/cmd_vel");
        assert_eq!(
            ns.key("/vrpn_mocap/limo3/pose", &POSE_STAMPED).unwrap(),
            "limo3/vrpn_mocap/limo3/pose"
        );
        // Every topic is routed, the namespace's own included: it is added, never taken off.
        assert_eq!(
            ns.key("/limo3/cmd_vel", &TWIST).unwrap(),
            "limo3/limo3/cmd_vel"
        );
        let deep = Transport::Ros2Dds {
            bridge_namespace: "/lab/limo3".into(),
        };
        assert_eq!(deep.key("/cmd_vel", &TWIST).unwrap(), "lab/limo3/cmd_vel");
        for bad in ["limo3", "/limo3/", "/3limo"] {
            let t = Transport::Ros2Dds {
                bridge_namespace: bad.into(),
            };
            assert!(t.key("/cmd_vel", &TWIST).is_err(), "{bad}");
        }
        assert!(ns.key("/", &TWIST).is_err());
    }

    /// The route token the real bridge (zenoh-plugin-ros2dds 1.10.2, `--namespace /limo3`)
    /// declared for a Cyclone DDS reader of `/cmd_vel` (reliable, volatile, keep last 10, the
    /// type hash in USER_DATA) is made again from its parts, matched by the selector the start
    /// check watches, and read back with its type.
    #[test]
    fn bridge_route_tokens_are_matched_and_read() {
        let ns = Transport::Ros2Dds {
            bridge_namespace: "/limo3".into(),
        };
        let seen = "@/ff842f6672b8bc04b9fbbb6fa5488a11/@ros2_lv/MS/limo3§cmd_vel/geometry_msgs§msg§Twist/:1::0,10:typehash=RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a;";
        let token = bridge_route_token(
            "ff842f6672b8bc04b9fbbb6fa5488a11",
            "limo3/cmd_vel",
            &TWIST,
            &bridge_reader_qos(TWIST.hash),
        );
        assert_eq!(token, seen);
        assert_eq!(
            ns.subscriber_tokens("/cmd_vel", &TWIST).unwrap(),
            "@/*/@ros2_lv/MS/limo3§cmd_vel/**"
        );
        let read = ns.subscriber_token(&token, &TWIST).unwrap();
        assert_eq!(read.ty, "geometry_msgs/msg/Twist");
        assert!(read.matches);
        let other = ns.subscriber_token(&token, &TWIST_STAMPED).unwrap();
        assert!(!other.matches, "a Twist reader does not take TwistStamped");
        // A publisher route (MP) or a short key is not a subscriber token.
        assert!(ns
            .subscriber_token(&token.replace("/MS/", "/MP/"), &TWIST)
            .is_none());
        assert!(ns.subscriber_token("@/x/@ros2_lv/MS", &TWIST).is_none());
        assert!(ns.subscriber_token("", &TWIST).is_none());
    }

    /// Under rmw_zenoh, the graph token of a subscription (the documented form) is matched by
    /// its topic and read with its type and hash.
    #[test]
    fn rmw_zenoh_subscription_tokens_are_matched_and_read() {
        let t = Transport::RmwZenoh { domain: 2 };
        let sub = GraphEntity {
            domain: 2,
            session: "aac3178e146ba6f1fc6e6a4085e77f21",
            node_id: 0,
            entity_id: 10,
            kind: Entity::Subscription,
            namespace: "/limo3",
            node: "limo_base",
            topic: Some((
                "/limo3/cmd_vel",
                &TWIST,
                qos_text(Reliability::Reliable, 10),
            )),
        };
        let token = graph_token(&sub);
        assert_eq!(
            t.subscriber_tokens("/limo3/cmd_vel", &TWIST).unwrap(),
            "@ros2_lv/2/*/*/*/MS/*/*/*/%limo3%cmd_vel/**"
        );
        let read = t.subscriber_token(&token, &TWIST).unwrap();
        assert!(read.matches, "{read:?}");
        assert!(!t.subscriber_token(&token, &TWIST_STAMPED).unwrap().matches);
        let humble = token.replace(TWIST.hash, "TypeHashNotSupported");
        assert!(!t.subscriber_token(&humble, &TWIST).unwrap().matches);
        let publisher = graph_token(&GraphEntity {
            kind: Entity::Publisher,
            ..sub
        });
        assert!(t.subscriber_token(&publisher, &TWIST).is_none());
    }

    #[test]
    fn names_are_checked() {
        for bad in ["cmd_vel", "/a//b", "/a/", "/3robot", "/a b", "/a-b", ""] {
            assert!(check_fully_qualified(bad).is_err(), "{bad}");
        }
        for good in ["/", "/cmd_vel", "/limo3/cmd_vel", "/vrpn_mocap/Limo_3/pose"] {
            check_fully_qualified(good).unwrap();
        }
        assert_eq!(qualify("/limo3", "cmd_vel").unwrap(), "/limo3/cmd_vel");
        assert_eq!(qualify("/", "cmd_vel").unwrap(), "/cmd_vel");
        assert_eq!(qualify("/limo3", "/odom").unwrap(), "/odom");
        assert!(qualify("limo3", "cmd_vel").is_err());
    }

    #[test]
    fn attachments_are_33_bytes_and_round_trip() {
        let a = Attachment {
            sequence: 7,
            timestamp_ns: 1_734_567_890_123_456_789,
            gid: [0xab; 16],
        };
        let bytes = a.encode();
        assert_eq!(bytes.len(), 33);
        assert_eq!(&bytes[..8], &7i64.to_le_bytes());
        assert_eq!(bytes[16], 16);
        assert_eq!(Attachment::decode(&bytes), Ok(a));
        assert!(Attachment::decode(&bytes[..32]).is_err());
        let mut bad = bytes;
        bad[16] = 8;
        assert!(Attachment::decode(&bad).unwrap_err().contains("16 bytes"));
    }
}
