//! The wire messages and their one encoding (bincode 2, serde, fixed-width little endian).
//!
//! Every payload is an envelope: a `u16` protocol version, then the message: a `u32` kind (the
//! enum variant index) and the kind's fields in order. Fixed-width integers keep the layout easy
//! to write from any language (PROTOCOL.md documents it byte by byte). Decoding checks version and
//! kind before the body, so a peer that speaks another version or a newer kind is rejected with a
//! reason instead of misread.

use crate::ids::{Neighbour, PlantId, Road, VehicleId};
use crate::timebase::Tick;
use serde::{Deserialize, Serialize};
use std::fmt;

pub const PROTOCOL_VERSION: u16 = 3;

/// The plant's measurement of one vehicle (x~ = x + w).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Measurement {
    pub vehicle: VehicleId,
    pub road: Road,
    pub tick: Tick,
    /// Time of the sample, s.
    pub t: f64,
    pub x: f64,
    pub v: f64,
    /// The vehicle has crossed the merging point (its plant saw it cross).
    pub departed: bool,
    /// Wall-clock stamp when sent, microseconds on the plant's clock (0 in lockstep); echoed by
    /// the command that answers it, for latency figures.
    pub stamp_us: u64,
}

/// A vehicle's new control, held until the next one.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Command {
    pub vehicle: VehicleId,
    /// The instant it was decided at (the measurement it answers).
    pub tick: Tick,
    pub u: f64,
    /// The `stamp_us` of the measurement it answers (latency figures in realtime runs).
    pub stamp_us: u64,
}

/// V2I up: a vehicle's measured state at a QP it solved.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StateReport {
    pub vehicle: VehicleId,
    pub tick: Tick,
    /// The vehicle's report count, from 1: a gap tells the coordinator that reports were lost.
    pub seq: u32,
    pub t: f64,
    pub x: f64,
    pub v: f64,
}

/// I2V down: the state of a follower's leader or merge neighbour (as that vehicle reported it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NeighbourUpdate {
    /// The follower it is addressed to.
    pub to: VehicleId,
    /// The vehicle the state is about.
    pub about: VehicleId,
    /// Which of the follower's neighbours `about` is.
    pub neighbour: Neighbour,
    pub tick: Tick,
    /// The count of updates about `about` sent to `to`, from 1: a gap tells the follower that
    /// updates were lost on the way (it then re-solves on the new one).
    pub seq: u32,
    pub t: f64,
    pub x: f64,
    pub v: f64,
}

/// A vehicle's place in the queue table; index -1 means dropped from the table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IndexUpdate {
    pub vehicle: VehicleId,
    pub tick: Tick,
    pub index: i32,
    /// i_p: the vehicle ahead on the same road.
    pub leader: Option<VehicleId>,
    /// i_c: the vehicle just ahead in the queue, when it is on the other road.
    pub merge: Option<VehicleId>,
}

/// Lockstep barrier messages, and in realtime the plants' localization frames and the run's end
/// (reported apart from the V2I figures). Each barrier says how many messages of each kind the
/// receiver must have before it acts, so delivery order between different senders never
/// matters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Sync {
    /// Plant -> coordinator: instant `tick` is ready, with the measurements the plant took at
    /// it (the coordinator's localization stream, one message per plant and instant instead of
    /// one per vehicle; in realtime one per sensing tick, the same measurements as on
    /// `measurement/<vid>`, and a last one saying `finished`).
    Instant {
        plant: PlantId,
        tick: Tick,
        measured: Vec<Measurement>,
        /// The plant has no body left and no arrival to come.
        finished: bool,
    },
    /// Coordinator -> vehicle: decide at `tick` once you hold these inputs: your own
    /// measurement of tick `measurement` (your latest: `tick` itself when you are measured at
    /// this instant, an earlier one at an instant that does not measure you), and this many
    /// neighbour and index updates of this instant. `own` carries that measurement when the
    /// vehicle does not hold it yet: in lockstep a vehicle's measurements reach it inside its
    /// `Go`s, from the plants' `Instant`s, not on `measurement/<vid>`.
    Go {
        vehicle: VehicleId,
        tick: Tick,
        measurement: Tick,
        neighbour_updates: u32,
        index_updates: u32,
        own: Option<Measurement>,
    },
    /// Vehicle -> coordinator: decided at `tick`, having sent this many reports and commands.
    Decided {
        vehicle: VehicleId,
        tick: Tick,
        reports: u32,
        commands: u32,
    },
    /// Coordinator -> plants: everyone decided; apply these commands (per vehicle), then advance.
    Done {
        tick: Tick,
        commands: Vec<(VehicleId, u32)>,
    },
    /// Coordinator -> everyone: the run is over at `tick`.
    End { tick: Tick },
}

/// Everything that travels, as one enum: the variant index is the message kind on the wire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Message {
    Measurement(Measurement),
    Command(Command),
    StateReport(StateReport),
    NeighbourUpdate(NeighbourUpdate),
    Index(IndexUpdate),
    Sync(Sync),
    ControlQuery(ControlQuery),
    ControlReply(ControlReply),
    Sensed(Sensed),
}

/// Number of message kinds this version knows.
pub const KINDS: u32 = 9;

/// Plant -> vehicle (`control.kind = "idm"`): what the vehicle's own sensor sees at the sensing
/// tick `tick` (the tick of the measurement it comes with): the body in front on its lane and
/// the nearest vehicle closer to the merging point on the other road, each as a gap and a speed
/// (with the measurement noise). Not V2I: a radar's reading.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sensed {
    pub vehicle: VehicleId,
    pub tick: Tick,
    pub ahead: Option<Echo>,
    pub beside: Option<Echo>,
}

/// One body a sensor sees: how far in front (m, point to point) and how fast (m/s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Echo {
    pub gap: f64,
    pub v: f64,
}

/// Vehicle -> its external controller: decide. The driver sends `body` (JSON, the schema of
/// docs/schemas/controller-query.schema.json) as the payload of a Zenoh query on
/// `control/<vid>`; it is never published.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControlQuery {
    pub vehicle: VehicleId,
    /// The vehicle's decision count, from 1: the reply must name it.
    pub decision: u32,
    /// The instant decided at.
    pub tick: Tick,
    pub body: String,
    /// The controller is lost (a fault is open): wait briefly, so that a controller that
    /// declared its key but no longer answers does not hold a lockstep run the full timeout at
    /// every instant (`net::Link::ask`).
    pub brief: bool,
}

/// What came of a [`ControlQuery`], as the vehicle's driver saw it: the controller's reply
/// (JSON, docs/schemas/controller-reply.schema.json, parsed and checked by the vehicle) or why
/// there is none. The driver hands it to the vehicle as an input, so a recording holds it and a
/// replay gives the vehicle the same replies.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControlReply {
    pub vehicle: VehicleId,
    pub decision: u32,
    /// The query's instant.
    pub tick: Tick,
    pub outcome: ReplyOutcome,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ReplyOutcome {
    /// The first reply's payload (any bytes: the vehicle judges them).
    Reply(Vec<u8>),
    /// The query ended with no reply: no controller serves this vehicle's key.
    NoController,
    /// No reply within the scenario's timeout (`control.external`).
    Late,
    /// The controller answered with an error reply (its payload, as text, at most
    /// [`MAX_REPLY`] bytes of it).
    Error(String),
    /// A reply (or error) of this many bytes, over [`MAX_REPLY`]: not handed on.
    TooLarge(u64),
}

/// The largest reply a vehicle takes from its external controller, bytes (a decision is a few
/// hundred).
pub const MAX_REPLY: usize = 64 * 1024;

#[derive(Serialize, Deserialize)]
struct Envelope<'a> {
    version: u16,
    message: std::borrow::Cow<'a, Message>,
}

/// The most a payload may make the decoder take: a length prefix claiming more (a string or a
/// list) is refused before anything is allocated, so a forged prefix cannot exhaust memory.
pub const DECODE_LIMIT: usize = 16 * 1024 * 1024;

fn config() -> impl bincode::config::Config {
    bincode::config::standard()
        .with_little_endian()
        .with_fixed_int_encoding()
        .with_limit::<DECODE_LIMIT>()
}

/// Why a payload was rejected.
#[derive(Debug, Clone, PartialEq)]
pub enum DecodeError {
    TooShort(usize),
    UnknownVersion(u16),
    UnknownKind(u32),
    Malformed(String),
    TrailingBytes(usize),
}

impl DecodeError {
    /// A short stable name, for the report's `rejected_by_reason`.
    pub fn reason(&self) -> &'static str {
        match self {
            DecodeError::TooShort(_) => "too_short",
            DecodeError::UnknownVersion(_) => "unknown_version",
            DecodeError::UnknownKind(_) => "unknown_kind",
            DecodeError::Malformed(_) => "malformed",
            DecodeError::TrailingBytes(_) => "trailing_bytes",
        }
    }
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DecodeError::TooShort(n) => write!(f, "payload of {n} bytes is shorter than a header"),
            DecodeError::UnknownVersion(v) => {
                write!(
                    f,
                    "protocol version {v}, this build speaks {PROTOCOL_VERSION}"
                )
            }
            DecodeError::UnknownKind(k) => write!(f, "unknown message kind {k}"),
            DecodeError::Malformed(m) => write!(f, "malformed body: {m}"),
            DecodeError::TrailingBytes(n) => write!(f, "{n} bytes after the message"),
        }
    }
}

impl std::error::Error for DecodeError {}

pub fn encode(message: &Message) -> Vec<u8> {
    let env = Envelope {
        version: PROTOCOL_VERSION,
        message: std::borrow::Cow::Borrowed(message),
    };
    // Most messages fit in 256 bytes: growing the buffer from empty was a third of the time a
    // run spent encoding (docs/benchmarks.md, "Sweeps: time and bytes").
    let mut out = Vec::with_capacity(256);
    bincode::serde::encode_into_std_write(&env, &mut out, config())
        .expect("messages always encode");
    out
}

/// A payload as a driver decodes what arrived on `channel`: a message of this protocol version
/// that belongs on that channel, or why not. Replay decodes recorded inputs with it too.
pub fn decode_for(
    channel: crate::keys::Channel,
    bytes: &[u8],
) -> Result<Message, crate::Rejection> {
    let m = decode(bytes).map_err(crate::Rejection::from)?;
    if crate::keys::Channel::of(&m) == channel {
        Ok(m)
    } else {
        Err(crate::Rejection::WrongChannel)
    }
}

pub fn decode(bytes: &[u8]) -> Result<Message, DecodeError> {
    if bytes.len() < 6 {
        return Err(DecodeError::TooShort(bytes.len()));
    }
    let version = u16::from_le_bytes([bytes[0], bytes[1]]);
    if version != PROTOCOL_VERSION {
        return Err(DecodeError::UnknownVersion(version));
    }
    let kind = u32::from_le_bytes([bytes[2], bytes[3], bytes[4], bytes[5]]);
    if kind >= KINDS {
        return Err(DecodeError::UnknownKind(kind));
    }
    let (env, used): (Envelope<'static>, usize) =
        bincode::serde::decode_from_slice(bytes, config())
            .map_err(|e| DecodeError::Malformed(e.to_string()))?;
    if used != bytes.len() {
        return Err(DecodeError::TrailingBytes(bytes.len() - used));
    }
    let message = env.message.into_owned();
    check_numbers(&message)?;
    Ok(message)
}

/// Non-finite numbers decode fine as bytes but would poison the math; refuse them here, the
/// measurements a lockstep `Instant` or `Go` carries included.
fn check_numbers(message: &Message) -> Result<(), DecodeError> {
    let all = |values: [f64; 3]| values.iter().all(|v| v.is_finite());
    let measurement = |m: &Measurement| all([m.t, m.x, m.v]);
    let finite = match message {
        Message::Measurement(m) => measurement(m),
        Message::Command(c) => c.u.is_finite(),
        Message::StateReport(s) => all([s.t, s.x, s.v]),
        Message::NeighbourUpdate(n) => all([n.t, n.x, n.v]),
        Message::Sync(Sync::Instant { measured, .. }) => measured.iter().all(measurement),
        Message::Sync(Sync::Go { own: Some(m), .. }) => measurement(m),
        Message::Sensed(s) => [s.ahead, s.beside]
            .iter()
            .flatten()
            .all(|e| e.gap.is_finite() && e.v.is_finite()),
        Message::Index(_)
        | Message::Sync(_)
        | Message::ControlQuery(_)
        | Message::ControlReply(_) => true,
    };
    if finite {
        Ok(())
    } else {
        Err(DecodeError::Malformed("non-finite number".into()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples() -> Vec<Message> {
        vec![
            Message::Measurement(Measurement {
                vehicle: 3,
                road: Road::Merge,
                tick: 120,
                t: 2.0,
                x: 1.25,
                v: 0.5,
                departed: false,
                stamp_us: 0,
            }),
            Message::Command(Command {
                vehicle: 3,
                tick: 120,
                u: -1.5,
                stamp_us: 7,
            }),
            Message::StateReport(StateReport {
                vehicle: 3,
                tick: 120,
                seq: 9,
                t: 2.0,
                x: 1.25,
                v: 0.5,
            }),
            Message::NeighbourUpdate(NeighbourUpdate {
                to: 4,
                about: 3,
                neighbour: Neighbour::Merge,
                tick: 120,
                seq: 4,
                t: 2.0,
                x: 1.25,
                v: 0.5,
            }),
            Message::Index(IndexUpdate {
                vehicle: 4,
                tick: 3,
                index: 2,
                leader: None,
                merge: Some(3),
            }),
            Message::Sync(Sync::Instant {
                plant: 0,
                tick: 4,
                measured: vec![Measurement {
                    vehicle: 1,
                    road: Road::Main,
                    tick: 4,
                    t: 0.0667,
                    x: 0.2,
                    v: 0.6,
                    departed: false,
                    stamp_us: 0,
                }],
                finished: false,
            }),
            Message::ControlQuery(ControlQuery {
                vehicle: 2,
                decision: 7,
                tick: 12,
                body: "{}".into(),
                brief: false,
            }),
            Message::ControlReply(ControlReply {
                vehicle: 2,
                decision: 7,
                tick: 12,
                outcome: ReplyOutcome::Reply(b"{\"u\": 1}".to_vec()),
            }),
            Message::Sensed(Sensed {
                vehicle: 2,
                tick: 12,
                ahead: Some(Echo { gap: 1.5, v: 0.5 }),
                beside: None,
            }),
        ]
    }

    #[test]
    fn round_trip_every_kind() {
        for m in samples() {
            assert_eq!(decode(&encode(&m)).unwrap(), m);
        }
    }

    #[test]
    fn byte_layout_is_the_documented_one() {
        let bytes = encode(&Message::Command(Command {
            vehicle: 3,
            tick: 120,
            u: -1.5,
            stamp_us: 7,
        }));
        // version u16, kind u32 = 1, vehicle u32, tick u64, u f64, stamp u64.
        assert_eq!(bytes.len(), 2 + 4 + 4 + 8 + 8 + 8);
        assert_eq!(&bytes[0..2], &PROTOCOL_VERSION.to_le_bytes());
        assert_eq!(&bytes[2..6], &1u32.to_le_bytes());
        assert_eq!(&bytes[6..10], &3u32.to_le_bytes());
        assert_eq!(&bytes[10..18], &120u64.to_le_bytes());
        assert_eq!(&bytes[18..26], &(-1.5f64).to_le_bytes());
        let m = encode(&samples()[0]);
        // Measurement: ... vehicle u32, road u32 (0 main, 1 merge), tick u64, t, x, v f64,
        // departed u8, stamp u64.
        assert_eq!(m.len(), 6 + 4 + 4 + 8 + 24 + 1 + 8);
        assert_eq!(&m[10..14], &1u32.to_le_bytes());
        // StateReport: vehicle u32, tick u64, seq u32, t, x, v f64 (46 bytes); NeighbourUpdate:
        // to, about, neighbour u32, tick u64, seq u32, t, x, v f64 (54 bytes).
        let (report, update) = (encode(&samples()[2]), encode(&samples()[3]));
        assert_eq!((report.len(), update.len()), (46, 54));
        assert_eq!(&report[18..22], &9u32.to_le_bytes());
        assert_eq!(&update[26..30], &4u32.to_le_bytes());
    }

    #[test]
    fn sensed_sizes_are_the_documented_ones() {
        let size = |ahead: Option<Echo>, beside: Option<Echo>| {
            encode(&Message::Sensed(Sensed {
                vehicle: 1,
                tick: 2,
                ahead,
                beside,
            }))
            .len()
        };
        let e = Some(Echo { gap: 1.0, v: 0.5 });
        assert_eq!((size(None, None), size(e, None), size(e, e)), (20, 36, 52));
    }

    #[test]
    fn sync_sizes_are_the_documented_ones() {
        let size = |s: Sync| encode(&Message::Sync(s)).len();
        let Message::Measurement(m) = samples()[0] else {
            unreachable!()
        };
        for n in [0usize, 3] {
            let instant = Sync::Instant {
                plant: 1,
                tick: 9,
                measured: vec![m; n],
                finished: n == 0,
            };
            // A measurement inside is its 49 bytes of fields, without the envelope.
            assert_eq!(size(instant), 31 + 49 * n);
            let done = Sync::Done {
                tick: 9,
                commands: (1..=n as u32).map(|v| (v, 1)).collect(),
            };
            assert_eq!(size(done), 26 + 8 * n);
        }
        let go = |own| Sync::Go {
            vehicle: 2,
            tick: 9,
            measurement: 8,
            neighbour_updates: 1,
            index_updates: 0,
            own,
        };
        assert_eq!(size(go(None)), 39);
        assert_eq!(size(go(Some(m))), 39 + 49);
        let decided = Sync::Decided {
            vehicle: 2,
            tick: 9,
            reports: 1,
            commands: 1,
        };
        assert_eq!(size(decided), 30);
        assert_eq!(size(Sync::End { tick: 9 }), 18);
    }

    #[test]
    fn bad_payloads_are_rejected_with_a_reason() {
        assert_eq!(decode(&[1, 0]), Err(DecodeError::TooShort(2)));
        let mut b = encode(&samples()[1]);
        b[0] = 9;
        assert_eq!(decode(&b), Err(DecodeError::UnknownVersion(9)));
        let mut b = encode(&samples()[1]);
        b[2] = 77;
        assert_eq!(decode(&b), Err(DecodeError::UnknownKind(77)));
        let b = encode(&samples()[1]);
        assert!(matches!(
            decode(&b[..b.len() - 3]),
            Err(DecodeError::Malformed(_))
        ));
        let mut b = encode(&samples()[1]);
        b.push(0);
        assert_eq!(decode(&b), Err(DecodeError::TrailingBytes(1)));
        let mut b = encode(&samples()[1]);
        b[18..26].copy_from_slice(&f64::NAN.to_le_bytes());
        assert!(matches!(decode(&b), Err(DecodeError::Malformed(_))));
    }

    #[test]
    fn a_non_finite_number_inside_an_instant_or_a_go_is_refused() {
        let Message::Measurement(good) = samples()[0].clone() else {
            panic!("samples()[0] is a measurement")
        };
        for bad in [
            Measurement {
                x: f64::NAN,
                ..good
            },
            Measurement {
                v: f64::INFINITY,
                ..good
            },
            Measurement {
                t: f64::NEG_INFINITY,
                ..good
            },
        ] {
            let instant = |measured| {
                Message::Sync(Sync::Instant {
                    plant: 1,
                    tick: good.tick,
                    measured,
                    finished: false,
                })
            };
            let go = |own| {
                Message::Sync(Sync::Go {
                    vehicle: good.vehicle,
                    tick: good.tick,
                    measurement: good.tick,
                    neighbour_updates: 0,
                    index_updates: 0,
                    own,
                })
            };
            assert_eq!(
                decode(&encode(&instant(vec![good]))),
                Ok(instant(vec![good]))
            );
            assert_eq!(decode(&encode(&go(Some(good)))), Ok(go(Some(good))));
            assert!(matches!(
                decode(&encode(&instant(vec![good, bad]))),
                Err(DecodeError::Malformed(_))
            ));
            assert!(matches!(
                decode(&encode(&go(Some(bad)))),
                Err(DecodeError::Malformed(_))
            ));
        }
    }

    use proptest::prelude::*;

    fn finite() -> impl Strategy<Value = f64> {
        -1e6f64..1e6
    }

    fn any_measurement() -> impl Strategy<Value = Measurement> {
        let road = prop_oneof![Just(Road::Main), Just(Road::Merge)];
        (
            any::<u32>(),
            road,
            any::<u64>(),
            finite(),
            finite(),
            finite(),
            any::<bool>(),
            any::<u64>(),
        )
            .prop_map(
                |(vehicle, road, tick, t, x, v, departed, stamp_us)| Measurement {
                    vehicle,
                    road,
                    tick,
                    t,
                    x,
                    v,
                    departed,
                    stamp_us,
                },
            )
    }

    fn any_message() -> impl Strategy<Value = Message> {
        let neighbour = prop_oneof![Just(Neighbour::Leader), Just(Neighbour::Merge)];
        prop_oneof![
            any_measurement().prop_map(Message::Measurement),
            (any::<u32>(), any::<u64>(), finite(), any::<u64>()).prop_map(
                |(vehicle, tick, u, stamp_us)| {
                    Message::Command(Command {
                        vehicle,
                        tick,
                        u,
                        stamp_us,
                    })
                }
            ),
            (
                any::<u32>(),
                any::<u64>(),
                any::<u32>(),
                finite(),
                finite(),
                finite()
            )
                .prop_map(|(vehicle, tick, seq, t, x, v)| {
                    Message::StateReport(StateReport {
                        vehicle,
                        tick,
                        seq,
                        t,
                        x,
                        v,
                    })
                }),
            (
                any::<u32>(),
                any::<u32>(),
                neighbour,
                any::<u64>(),
                any::<u32>(),
                finite(),
                finite(),
                finite()
            )
                .prop_map(|(to, about, neighbour, tick, seq, t, x, v)| {
                    Message::NeighbourUpdate(NeighbourUpdate {
                        to,
                        about,
                        neighbour,
                        tick,
                        seq,
                        t,
                        x,
                        v,
                    })
                }),
            (
                any::<u32>(),
                any::<u64>(),
                any::<i32>(),
                any::<Option<u32>>(),
                any::<Option<u32>>()
            )
                .prop_map(|(vehicle, tick, index, leader, merge)| {
                    Message::Index(IndexUpdate {
                        vehicle,
                        tick,
                        index,
                        leader,
                        merge,
                    })
                }),
            (
                any::<u32>(),
                any::<u64>(),
                proptest::collection::vec(any_measurement(), 0..8),
                any::<bool>()
            )
                .prop_map(|(plant, tick, measured, finished)| {
                    Message::Sync(Sync::Instant {
                        plant,
                        tick,
                        measured,
                        finished,
                    })
                }),
            (
                any::<u64>(),
                proptest::collection::vec((any::<u32>(), any::<u32>()), 0..8)
            )
                .prop_map(|(tick, commands)| Message::Sync(Sync::Done { tick, commands })),
            (
                any::<(u32, u64, u64, u32, u32)>(),
                proptest::option::of(any_measurement())
            )
                .prop_map(
                    |((vehicle, tick, measurement, neighbour_updates, index_updates), own)| {
                        Message::Sync(Sync::Go {
                            vehicle,
                            tick,
                            measurement,
                            neighbour_updates,
                            index_updates,
                            own,
                        })
                    }
                ),
            any::<u64>().prop_map(|tick| Message::Sync(Sync::End { tick })),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        /// Any bytes: decoding never panics, and a refusal always names the right reason, checked
        /// against the header independently of the decoder.
        #[test]
        fn junk_is_refused_with_the_reason_its_header_gives(
            bytes in proptest::collection::vec(any::<u8>(), 0..80),
            version_ok in any::<bool>(),
            kind in 0u32..9,
        ) {
            let mut bytes = bytes;
            if version_ok && bytes.len() >= 6 {
                bytes[0..2].copy_from_slice(&PROTOCOL_VERSION.to_le_bytes());
                bytes[2..6].copy_from_slice(&kind.to_le_bytes());
            }
            match decode(&bytes) {
                Err(DecodeError::TooShort(n)) => prop_assert!(n < 6 && n == bytes.len()),
                Err(DecodeError::UnknownVersion(v)) => {
                    prop_assert!(bytes.len() >= 6);
                    prop_assert_eq!(v, u16::from_le_bytes([bytes[0], bytes[1]]));
                    prop_assert_ne!(v, PROTOCOL_VERSION);
                }
                Err(DecodeError::UnknownKind(k)) => {
                    prop_assert_eq!(u16::from_le_bytes([bytes[0], bytes[1]]), PROTOCOL_VERSION);
                    prop_assert_eq!(k, u32::from_le_bytes([bytes[2], bytes[3], bytes[4], bytes[5]]));
                    prop_assert!(k >= KINDS);
                }
                Err(DecodeError::Malformed(_)) | Err(DecodeError::TrailingBytes(_)) => {
                    prop_assert!(bytes.len() >= 6);
                    prop_assert_eq!(u16::from_le_bytes([bytes[0], bytes[1]]), PROTOCOL_VERSION);
                    prop_assert!(u32::from_le_bytes([bytes[2], bytes[3], bytes[4], bytes[5]]) < KINDS);
                }
                // What decodes is canonical: it encodes back to the same bytes.
                Ok(m) => prop_assert_eq!(encode(&m), bytes),
            }
        }

        /// Every message round-trips, and each way of damaging it is refused for that reason.
        #[test]
        fn damaged_messages_are_refused_for_the_damage_done(
            m in any_message(),
            cut in 1usize..40,
            extra in 1usize..5,
            version in any::<u16>().prop_filter("another version", |v| *v != PROTOCOL_VERSION),
            kind in KINDS..,
        ) {
            let bytes = encode(&m);
            prop_assert_eq!(&decode(&bytes).unwrap(), &m);
            let short = &bytes[..bytes.len().saturating_sub(cut)];
            match decode(short) {
                Err(DecodeError::TooShort(n)) => prop_assert!(n < 6),
                Err(DecodeError::Malformed(_)) => prop_assert!(short.len() >= 6),
                other => prop_assert!(false, "a cut message decoded: {:?}", other),
            }
            let mut long = bytes.clone();
            long.extend(std::iter::repeat_n(0u8, extra));
            prop_assert_eq!(decode(&long), Err(DecodeError::TrailingBytes(extra)));
            let mut other_version = bytes.clone();
            other_version[0..2].copy_from_slice(&version.to_le_bytes());
            prop_assert_eq!(decode(&other_version), Err(DecodeError::UnknownVersion(version)));
            let mut other_kind = bytes.clone();
            other_kind[2..6].copy_from_slice(&kind.to_le_bytes());
            prop_assert_eq!(decode(&other_kind), Err(DecodeError::UnknownKind(kind)));
        }
    }
}
