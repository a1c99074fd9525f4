//! The emulated network: seeded loss, delay and partitions on the channels between the roles.
//!
//! Faults are decided where a message is received, by the receiving role itself, with no clock
//! and no randomness of the driver: a message's fate is a pure function of the run's network
//! seed, its channel, the vehicle it is from or for (its *stream*: one key, one publisher, so
//! Zenoh and the bus both keep its order), its place in that stream and its instant. So the
//! in-memory bus, a lockstep run over Zenoh and a replay all lose and delay exactly the same
//! messages, and lockstep == sim still holds with faults on.
//!
//! What a fate means:
//! - **dropped**: the message reached the process but the role acts as if it never had;
//! - **delayed** by `d` ticks: the role takes it once its own clock reaches the message's instant
//!   plus `d` (lockstep: at the barrier of that instant; realtime: when an input of that
//!   instant or later arrives, or a plant's tick does), in order within its stream (a reliable
//!   link delays, it does not reorder).
//!
//! Lockstep barriers count a message when it reaches the process, whatever its fate, so a lost
//! message never holds an instant: the emulated fault is in the experiment, not in the clock.
//! Sync messages are never faulted (they are the emulator's clock, not the test bed's network).

use crate::scenario::Scenario;
use mergebed_protocol::keys::Channel;
use mergebed_protocol::timebase::{Tick, Timebase};
use mergebed_protocol::wire::Message;
use mergebed_protocol::VehicleId;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// Loss and delay of one channel, on the tick grid.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ChannelFaults {
    /// Probability that a message is lost.
    pub loss: f64,
    /// Fixed delay, ticks.
    pub delay: u64,
    /// Extra delay drawn uniformly from 0..=jitter, ticks.
    pub jitter: u64,
}

impl ChannelFaults {
    fn is_perfect(&self) -> bool {
        self.loss == 0.0 && self.delay == 0 && self.jitter == 0
    }
}

/// A scheduled cut: messages of `channels` from or for `vehicles` are lost in `[from, to)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Partition {
    pub vehicles: BTreeSet<VehicleId>,
    pub from: Tick,
    pub to: Tick,
    pub channels: Vec<Channel>,
}

/// The channels a fault can touch, in a fixed order (index into per-channel tables).
pub const FAULTABLE: [Channel; 5] = [
    Channel::Measurement,
    Channel::Command,
    Channel::State,
    Channel::Neighbour,
    Channel::Index,
];

/// The V2I channels: what `network.loss`, `delay_s` and `jitter_s` apply to, and what a
/// partition cuts unless it names its channels (a vehicle keeps its localization and its drive).
pub const V2I: [Channel; 3] = [Channel::State, Channel::Neighbour, Channel::Index];

fn slot(channel: Channel) -> Option<usize> {
    FAULTABLE.iter().position(|c| *c == channel)
}

/// The network of a run (scenario `[network]`), as the roles apply it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct NetworkModel {
    pub seed: u64,
    pub channels: [ChannelFaults; 5],
    pub partitions: Vec<Partition>,
    /// The coordinator fills in a report that did not come from localization
    /// (`network.fill_in`; see the coordinator's `report_from_localization`).
    pub fill_in: bool,
}

impl NetworkModel {
    pub fn from_scenario(s: &Scenario, tb: &Timebase) -> NetworkModel {
        let n = &s.network;
        let ticks = |secs: f64| (secs / tb.dt).round() as u64;
        let mut channels = [ChannelFaults::default(); 5];
        for (i, channel) in FAULTABLE.iter().enumerate() {
            let v2i = V2I.contains(channel);
            let own = n.channels.get(*channel);
            let pick =
                |own: Option<f64>, shared: f64| own.unwrap_or(if v2i { shared } else { 0.0 });
            channels[i] = ChannelFaults {
                loss: pick(own.and_then(|c| c.loss), n.loss),
                delay: ticks(pick(own.and_then(|c| c.delay_s), n.delay_s)),
                jitter: ticks(pick(own.and_then(|c| c.jitter_s), n.jitter_s)),
            };
        }
        let partitions = n
            .partitions
            .iter()
            .map(|p| Partition {
                vehicles: p.vehicles.iter().copied().collect(),
                from: tb.tick_at_or_after(p.from_s),
                to: tb.tick_at_or_after(p.to_s),
                channels: p.channels(),
            })
            .collect();
        NetworkModel {
            seed: n.seed.unwrap_or(s.seed ^ 0x6e65_7477_6f72_6b00),
            channels,
            partitions,
            fill_in: n.fill_in,
        }
    }

    /// No loss, no delay, no partition: every message is taken as it arrives.
    pub fn is_perfect(&self) -> bool {
        self.channels.iter().all(ChannelFaults::is_perfect) && self.partitions.is_empty()
    }

    /// The longest a follower can hear of a neighbour's new report later than on a perfect
    /// network, s: the worst delay up (state) and down (neighbour), plus a sensing period when
    /// reports can be lost and the coordinator fills them in ([`NetworkModel::fill_in`]). Lost
    /// neighbour updates are not bounded: see PROTOCOL.md, "On a lossy network".
    pub fn v2i_lag_s(&self, dt: f64, sensing_period: f64) -> f64 {
        let worst = |c: Channel| {
            let f = self.faults(c);
            (f.delay + f.jitter) as f64 * dt
        };
        let reports_lost = self.faults(Channel::State).loss > 0.0
            || self
                .partitions
                .iter()
                .any(|p| p.channels.contains(&Channel::State));
        let fill_in = if reports_lost && self.fill_in {
            sensing_period
        } else {
            0.0
        };
        worst(Channel::State) + worst(Channel::Neighbour) + fill_in
    }

    pub fn faults(&self, channel: Channel) -> ChannelFaults {
        slot(channel).map_or_else(ChannelFaults::default, |i| self.channels[i])
    }

    /// A uniform draw in [0, 1) for the `n`-th message of a stream (`what` tells the draws of one
    /// message apart).
    fn draw(&self, slot: usize, subject: VehicleId, n: u64, what: u64) -> f64 {
        let mut h = splitmix(self.seed);
        for word in [slot as u64, subject as u64, n, what] {
            h = splitmix(h ^ word);
        }
        (h >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// SplitMix64's finalizer: a well-mixed 64-bit hash step (Steele, Lea and Flood, 2014).
fn splitmix(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The vehicle a faultable message is from or for, and its instant.
fn subject(message: &Message) -> Option<(VehicleId, Tick)> {
    match message {
        Message::Measurement(m) => Some((m.vehicle, m.tick)),
        Message::Command(c) => Some((c.vehicle, c.tick)),
        Message::StateReport(r) => Some((r.vehicle, r.tick)),
        Message::NeighbourUpdate(n) => Some((n.to, n.tick)),
        Message::Index(i) => Some((i.vehicle, i.tick)),
        Message::Sync(_)
        | Message::ControlQuery(_)
        | Message::ControlReply(_)
        | Message::Sensed(_) => None,
    }
}

/// What happened to a message on the emulated network.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admit {
    /// Take it now.
    Deliver,
    /// Lost: act as if it never came.
    Dropped,
    /// Held until the receiver's clock reaches its due instant ([`Edge::release`]).
    Held,
}

/// Faults counted on one channel by its receivers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct FaultCount {
    /// Lost (by loss or by a partition).
    pub dropped: u64,
    /// Taken later than they arrived.
    pub delayed: u64,
}

/// What one receiver's edge did, per channel name and per partition (index in the scenario).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct NetworkCounts {
    #[serde(default)]
    pub channels: BTreeMap<String, FaultCount>,
    #[serde(default)]
    pub partitions: BTreeMap<usize, u64>,
}

impl NetworkCounts {
    pub fn add(&mut self, other: &NetworkCounts) {
        for (name, c) in &other.channels {
            let mine = self.channels.entry(name.clone()).or_default();
            mine.dropped += c.dropped;
            mine.delayed += c.delayed;
        }
        for (p, n) in &other.partitions {
            *self.partitions.entry(*p).or_default() += n;
        }
    }
}

/// One receiving role's side of the emulated network.
#[derive(Debug, Clone)]
pub struct Edge {
    model: NetworkModel,
    /// The channels this receiver's faults apply to.
    applies: Vec<Channel>,
    /// Messages seen per stream (channel slot, vehicle): the place of the next one.
    seen: BTreeMap<(usize, VehicleId), u64>,
    held: BTreeMap<(Tick, u64), ((usize, VehicleId), Message)>,
    /// Per stream with messages held: how many, and the due instant of the last one (a later
    /// message of the stream is not due before it: order within a stream is kept).
    held_in: BTreeMap<(usize, VehicleId), (usize, Tick)>,
    held_seq: u64,
    counts: NetworkCounts,
}

impl Edge {
    /// An edge applying `model` to the messages of `applies` (others are always delivered).
    pub fn new(model: NetworkModel, applies: &[Channel]) -> Edge {
        let applies = if model.is_perfect() {
            Vec::new()
        } else {
            applies.to_vec()
        };
        Edge {
            model,
            applies,
            seen: BTreeMap::new(),
            held: BTreeMap::new(),
            held_in: BTreeMap::new(),
            held_seq: 0,
            counts: NetworkCounts::default(),
        }
    }

    /// Decides the fate of a message that reached the process; a held one is kept here.
    pub fn admit(&mut self, message: &Message) -> Admit {
        if self.applies.is_empty() {
            return Admit::Deliver;
        }
        let channel = Channel::of(message);
        let (Some(slot), Some((vehicle, tick))) = (slot(channel), subject(message)) else {
            return Admit::Deliver;
        };
        if !self.applies.contains(&channel) {
            return Admit::Deliver;
        }
        let stream = (slot, vehicle);
        let n = {
            let seen = self.seen.entry(stream).or_default();
            *seen += 1;
            *seen - 1
        };
        let cut = self.model.partitions.iter().position(|p| {
            p.channels.contains(&channel)
                && p.vehicles.contains(&vehicle)
                && (p.from..p.to).contains(&tick)
        });
        if let Some(p) = cut {
            *self.counts.partitions.entry(p).or_default() += 1;
            self.count(channel).dropped += 1;
            return Admit::Dropped;
        }
        let f = self.model.channels[slot];
        if f.loss > 0.0 && self.model.draw(slot, vehicle, n, 0) < f.loss {
            self.count(channel).dropped += 1;
            return Admit::Dropped;
        }
        let jitter = if f.jitter > 0 {
            (self.model.draw(slot, vehicle, n, 1) * (f.jitter + 1) as f64) as u64
        } else {
            0
        };
        let mut due = tick + f.delay + jitter;
        match self.held_in.get(&stream) {
            Some((_, last)) => due = due.max(*last),
            None if due <= tick => return Admit::Deliver,
            None => {}
        }
        if due > tick {
            self.count(channel).delayed += 1;
        }
        let entry = self.held_in.entry(stream).or_insert((0, due));
        *entry = (entry.0 + 1, due);
        self.held
            .insert((due, self.held_seq), (stream, message.clone()));
        self.held_seq += 1;
        Admit::Held
    }

    /// The held messages due at or before `now`, in due order (arrival order within an instant).
    pub fn release(&mut self, now: Tick) -> Vec<Message> {
        let later = self.held.split_off(&(now + 1, 0));
        let due = std::mem::replace(&mut self.held, later);
        due.into_values()
            .map(|(stream, m)| {
                if let Some((n, _)) = self.held_in.get_mut(&stream) {
                    *n -= 1;
                    if *n == 0 {
                        self.held_in.remove(&stream);
                    }
                }
                m
            })
            .collect()
    }

    fn count(&mut self, channel: Channel) -> &mut FaultCount {
        self.counts
            .channels
            .entry(channel.name().to_string())
            .or_default()
    }

    pub fn counts(&self) -> &NetworkCounts {
        &self.counts
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mergebed_protocol::wire::StateReport;

    fn report(vehicle: VehicleId, tick: Tick) -> Message {
        Message::StateReport(StateReport {
            vehicle,
            tick,
            seq: 0,
            t: 0.0,
            x: 0.0,
            v: 0.0,
        })
    }

    fn model(state: ChannelFaults) -> NetworkModel {
        let mut m = NetworkModel {
            seed: 7,
            ..NetworkModel::default()
        };
        m.channels[slot(Channel::State).unwrap()] = state;
        m
    }

    fn fates(edge: &mut Edge, n: u64) -> Vec<Admit> {
        (0..n).map(|t| edge.admit(&report(1, t))).collect()
    }

    #[test]
    fn a_perfect_network_delivers_everything_at_once() {
        let mut e = Edge::new(NetworkModel::default(), &[Channel::State]);
        assert!(fates(&mut e, 100).iter().all(|a| *a == Admit::Deliver));
        assert_eq!(e.counts(), &NetworkCounts::default());
    }

    #[test]
    fn loss_is_a_pure_function_of_seed_and_stream_and_close_to_its_rate() {
        let lossy = model(ChannelFaults {
            loss: 0.2,
            ..ChannelFaults::default()
        });
        let a = fates(&mut Edge::new(lossy.clone(), &[Channel::State]), 5000);
        let b = fates(&mut Edge::new(lossy.clone(), &[Channel::State]), 5000);
        assert_eq!(a, b);
        let other = NetworkModel {
            seed: 8,
            ..lossy.clone()
        };
        assert_ne!(a, fates(&mut Edge::new(other, &[Channel::State]), 5000));
        let dropped = a.iter().filter(|f| **f == Admit::Dropped).count() as f64;
        // Binomial(5000, 0.2): sd ~ 28; 5 sd either side.
        assert!((dropped - 1000.0).abs() < 141.0, "{dropped} dropped");
        // Channels the edge does not apply to are untouched.
        let mut coordinator = Edge::new(lossy, &[Channel::Neighbour]);
        assert!(fates(&mut coordinator, 100)
            .iter()
            .all(|a| *a == Admit::Deliver));
    }

    #[test]
    fn a_delay_holds_messages_until_their_instant_in_order() {
        let mut e = Edge::new(
            model(ChannelFaults {
                delay: 3,
                jitter: 4,
                ..ChannelFaults::default()
            }),
            &[Channel::State],
        );
        assert!(fates(&mut e, 50).iter().all(|a| *a == Admit::Held));
        assert!(e.release(2).is_empty());
        let mut taken = Vec::new();
        for now in 3..70 {
            for m in e.release(now) {
                let Message::StateReport(r) = m else { panic!() };
                assert!(now >= r.tick + 3, "{} taken at {now}", r.tick);
                taken.push(r.tick);
            }
        }
        assert_eq!(taken, (0..50).collect::<Vec<_>>(), "FIFO within the stream");
        assert_eq!(e.counts().channels["state"].delayed, 50);
    }

    #[test]
    fn a_partition_drops_its_vehicles_messages_inside_its_window_only() {
        let mut m = NetworkModel {
            seed: 1,
            ..NetworkModel::default()
        };
        m.partitions.push(Partition {
            vehicles: [1].into(),
            from: 10,
            to: 20,
            channels: vec![Channel::State],
        });
        let mut e = Edge::new(m, &[Channel::State]);
        for t in 0..30 {
            let expect = if (10..20).contains(&t) {
                Admit::Dropped
            } else {
                Admit::Deliver
            };
            assert_eq!(e.admit(&report(1, t)), expect, "vehicle 1 at {t}");
            assert_eq!(e.admit(&report(2, t)), Admit::Deliver);
        }
        assert_eq!(e.counts().partitions[&0], 10);
    }
}
