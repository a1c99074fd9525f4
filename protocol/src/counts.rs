//! Message accounting per channel: what a process sent, received and refused (by reason). These
//! are the communication figures of a run; an independent subscriber on the same network counts
//! the same `sent` numbers.

use crate::keys::Channel;
use crate::rejection::Rejection;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Messages on one channel as one process (or the whole run, summed) saw them.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct ChannelCount {
    pub sent: u64,
    pub received: u64,
    /// Payload bytes sent.
    pub bytes: u64,
    /// Received but dropped: undecodable, unknown version/kind/vehicle, or stale.
    pub rejected: u64,
    /// `rejected`, split by [`Rejection::reason`].
    #[serde(default)]
    pub rejected_by_reason: BTreeMap<String, u64>,
    /// Received, then lost by the emulated network (scenario `[network]`; 0 on a perfect one).
    #[serde(default)]
    pub dropped: u64,
    /// Received, then held by the emulated network's delay before the receiver took them.
    #[serde(default)]
    pub delayed: u64,
}

impl ChannelCount {
    pub fn add(&mut self, other: &ChannelCount) {
        self.sent += other.sent;
        self.received += other.received;
        self.bytes += other.bytes;
        self.rejected += other.rejected;
        self.dropped += other.dropped;
        self.delayed += other.delayed;
        for (reason, n) in &other.rejected_by_reason {
            *self.rejected_by_reason.entry(reason.clone()).or_default() += n;
        }
    }

    /// Nothing travelled on it.
    pub fn is_empty(&self) -> bool {
        *self == ChannelCount::default()
    }

    pub fn count_sent(&mut self, bytes: usize) {
        self.sent += 1;
        self.bytes += bytes as u64;
    }

    pub fn count_rejected(&mut self, why: &Rejection) {
        self.rejected += 1;
        *self
            .rejected_by_reason
            .entry(why.reason().to_string())
            .or_default() += 1;
    }
}

/// Per-channel counts, keyed by the contract channel names.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct MessageCounts {
    pub measurement: ChannelCount,
    pub command: ChannelCount,
    pub state: ChannelCount,
    pub neighbour: ChannelCount,
    pub index: ChannelCount,
    pub sync: ChannelCount,
    /// External controllers' queries (sent) and replies (received); absent from a run with
    /// none, so that such a run's report is what it always was.
    #[serde(default, skip_serializing_if = "ChannelCount::is_empty")]
    pub control: ChannelCount,
    /// The plants' sensor readings for `idm` vehicles; absent from a run with none.
    #[serde(default, skip_serializing_if = "ChannelCount::is_empty")]
    pub sensor: ChannelCount,
}

impl MessageCounts {
    pub fn get_mut(&mut self, c: Channel) -> &mut ChannelCount {
        match c {
            Channel::Measurement => &mut self.measurement,
            Channel::Command => &mut self.command,
            Channel::State => &mut self.state,
            Channel::Neighbour => &mut self.neighbour,
            Channel::Index => &mut self.index,
            Channel::Sync => &mut self.sync,
            Channel::Control => &mut self.control,
            Channel::Sensor => &mut self.sensor,
        }
    }

    pub fn get(&self, c: Channel) -> &ChannelCount {
        match c {
            Channel::Measurement => &self.measurement,
            Channel::Command => &self.command,
            Channel::State => &self.state,
            Channel::Neighbour => &self.neighbour,
            Channel::Index => &self.index,
            Channel::Sync => &self.sync,
            Channel::Control => &self.control,
            Channel::Sensor => &self.sensor,
        }
    }

    pub fn add(&mut self, other: &MessageCounts) {
        for c in Channel::ALL {
            self.get_mut(c).add(other.get(c));
        }
    }

    /// Summed per-channel counts of several processes.
    pub fn sum<'a>(parts: impl IntoIterator<Item = &'a MessageCounts>) -> MessageCounts {
        let mut total = MessageCounts::default();
        for p in parts {
            total.add(p);
        }
        total
    }

    /// V2I traffic a controller causes (everything but measurements and sync; nor `control`:
    /// a vehicle's queries to its own controller stay on board).
    pub fn v2i_sent(&self) -> u64 {
        self.command.sent + self.state.sent + self.neighbour.sent + self.index.sent
    }

    /// Every channel with its contract name, in contract order (`control` and `sensor` only
    /// when a run used them).
    pub fn by_name(&self) -> impl Iterator<Item = (&'static str, &ChannelCount)> {
        Channel::ALL
            .into_iter()
            .filter(|&c| {
                !matches!(c, Channel::Control | Channel::Sensor) || !self.get(c).is_empty()
            })
            .map(|c| (c.name(), self.get(c)))
    }
}
