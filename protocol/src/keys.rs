//! Key expressions of a run and the channel each message travels on.
//!
//! Every key lives under `mergebed/<run-id>/`, so that several runs can share one network.

use crate::ids::{PlantId, VehicleId};
use crate::wire::{Message, Sync};
use serde::{Deserialize, Serialize};
use std::fmt;

/// The channels of a run (docs/architecture.md); the report counts messages per channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Channel {
    Measurement,
    Command,
    State,
    Neighbour,
    Index,
    Sync,
    /// A vehicle's queries to its external controller (`control.kind = "external"`) and their
    /// replies: Zenoh queries on `control/<vid>`, never publications.
    Control,
    /// A vehicle's own sensor (`control.kind = "idm"`), plant -> vehicle: not V2I.
    Sensor,
}

impl Channel {
    pub const ALL: [Channel; 8] = [
        Channel::Measurement,
        Channel::Command,
        Channel::State,
        Channel::Neighbour,
        Channel::Index,
        Channel::Sync,
        Channel::Control,
        Channel::Sensor,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Channel::Measurement => "measurement",
            Channel::Command => "command",
            Channel::State => "state",
            Channel::Neighbour => "neighbour",
            Channel::Index => "index",
            Channel::Sync => "sync",
            Channel::Control => "control",
            Channel::Sensor => "sensor",
        }
    }

    pub fn of(message: &Message) -> Channel {
        match message {
            Message::Measurement(_) => Channel::Measurement,
            Message::Command(_) => Channel::Command,
            Message::StateReport(_) => Channel::State,
            Message::NeighbourUpdate(_) => Channel::Neighbour,
            Message::Index(_) => Channel::Index,
            Message::Sync(_) => Channel::Sync,
            Message::ControlQuery(_) | Message::ControlReply(_) => Channel::Control,
            Message::Sensed(_) => Channel::Sensor,
        }
    }
}

impl fmt::Display for Channel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

use crate::members::KeyName;
pub use crate::members::Member;

/// The key expressions of one run: the only place keys are built or parsed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    root: String,
}

impl Keys {
    pub fn new(run_id: &str) -> Keys {
        Keys {
            root: format!("mergebed/{run_id}"),
        }
    }

    /// `mergebed/<run-id>`.
    pub fn root(&self) -> &str {
        &self.root
    }

    /// The key a message is published on.
    pub fn of(&self, message: &Message) -> String {
        let r = &self.root;
        match message {
            Message::Measurement(m) => format!("{r}/measurement/{}", m.vehicle),
            Message::Command(c) => format!("{r}/command/{}", c.vehicle),
            Message::StateReport(s) => format!("{r}/state/{}", s.vehicle),
            Message::NeighbourUpdate(n) => format!("{r}/neighbour/{}", n.to),
            Message::Index(i) => format!("{r}/index/{}", i.vehicle),
            Message::Sync(Sync::Instant { plant, .. }) => format!("{r}/sync/instant/{plant}"),
            Message::Sync(Sync::Decided { vehicle, .. }) => format!("{r}/sync/decided/{vehicle}"),
            Message::Sync(Sync::Go { vehicle, .. }) => format!("{r}/sync/go/{vehicle}"),
            Message::Sync(Sync::Done { .. }) => format!("{r}/sync/done"),
            Message::Sync(Sync::End { .. }) => format!("{r}/sync/end"),
            Message::ControlQuery(q) => self.control(q.vehicle),
            Message::ControlReply(q) => self.control(q.vehicle),
            Message::Sensed(s) => format!("{r}/sensor/{}", s.vehicle),
        }
    }

    /// The channel a key of this run belongs to (`None`: not a message key of this run).
    pub fn channel_of(&self, key: &str) -> Option<Channel> {
        let rest = key.strip_prefix(&self.root)?.strip_prefix('/')?;
        let first = rest.split('/').next()?;
        Channel::ALL.iter().copied().find(|c| c.name() == first)
    }

    /// Vehicle `vehicle`'s decision queries to its external controller.
    pub fn control(&self, vehicle: VehicleId) -> String {
        format!("{}/control/{vehicle}", self.root)
    }

    /// Everything a channel carries in this run (for subscribers and monitors).
    pub fn channel(&self, channel: Channel) -> String {
        format!("{}/{}/**", self.root, channel.name())
    }

    /// Every message key of this run.
    pub fn all_channels(&self) -> Vec<String> {
        Channel::ALL.iter().map(|c| self.channel(*c)).collect()
    }

    /// What a vehicle process subscribes to.
    pub fn vehicle_inputs(&self, vehicle: VehicleId) -> Vec<String> {
        let r = &self.root;
        vec![
            format!("{r}/measurement/{vehicle}"),
            format!("{r}/sensor/{vehicle}"),
            format!("{r}/neighbour/{vehicle}"),
            format!("{r}/index/{vehicle}"),
            format!("{r}/sync/go/{vehicle}"),
            format!("{r}/sync/end"),
        ]
    }

    /// What a plant process subscribes to: the commands of the vehicles it owns, and the
    /// coordinator's barriers.
    pub fn plant_inputs(&self, owned: &[VehicleId]) -> Vec<String> {
        let r = &self.root;
        let mut keys: Vec<String> = owned.iter().map(|v| format!("{r}/command/{v}")).collect();
        keys.push(format!("{r}/sync/done"));
        keys.push(format!("{r}/sync/end"));
        keys
    }

    /// What the coordinator subscribes to: the state reports and the plants' and vehicles'
    /// barrier messages. Each plant's `Instant`s carry its measurements (in lockstep one per
    /// instant, in realtime one per sensing tick: the localization frame), so the coordinator
    /// takes them there and the router forwards each `measurement/<vid>` only to its vehicle.
    pub fn coordinator_inputs(&self) -> Vec<String> {
        let r = &self.root;
        vec![
            self.channel(Channel::State),
            format!("{r}/sync/instant/**"),
            format!("{r}/sync/decided/**"),
        ]
    }

    /// What a vehicle process publishes (besides its figures and its liveliness token): its
    /// commands, its state reports and its lockstep answers. A secure run's access rules grant
    /// exactly these.
    pub fn vehicle_outputs(&self, vehicle: VehicleId) -> Vec<String> {
        let r = &self.root;
        vec![
            format!("{r}/command/{vehicle}"),
            format!("{r}/state/{vehicle}"),
            format!("{r}/sync/decided/{vehicle}"),
        ]
    }

    /// What a plant process publishes: the measurements of the vehicles it owns and its
    /// lockstep instants.
    pub fn plant_outputs(&self, plant: PlantId, owned: &[VehicleId]) -> Vec<String> {
        let r = &self.root;
        let mut keys: Vec<String> = owned
            .iter()
            .flat_map(|v| [format!("{r}/measurement/{v}"), format!("{r}/sensor/{v}")])
            .collect();
        keys.push(format!("{r}/sync/instant/{plant}"));
        keys
    }

    /// What the coordinator publishes: neighbour and index updates to any vehicle, and the
    /// barriers (`go`, `done`, `end`).
    pub fn coordinator_outputs(&self) -> Vec<String> {
        let r = &self.root;
        vec![
            format!("{r}/neighbour/*"),
            format!("{r}/index/*"),
            format!("{r}/sync/go/*"),
            format!("{r}/sync/done"),
            format!("{r}/sync/end"),
        ]
    }

    /// Every key of this run (messages, liveliness tokens and figures): what a monitor watches.
    pub fn everything(&self) -> String {
        format!("{}/**", self.root)
    }

    /// The liveliness token of a process.
    pub fn liveliness(&self, member: Member) -> String {
        format!("{}/alive/{}", self.root, KeyName(member))
    }

    /// Every liveliness token of this run.
    pub fn liveliness_all(&self) -> String {
        format!("{}/alive/**", self.root)
    }

    /// The process a liveliness key of this run belongs to.
    pub fn member_of_token(&self, key: &str) -> Option<Member> {
        let rest = key.strip_prefix(&self.root)?.strip_prefix("/alive/")?;
        rest.parse::<KeyName>().ok().map(|k| k.0)
    }

    /// The vehicle a liveliness key of this run belongs to, if it is a vehicle's.
    pub fn vehicle_of_token(&self, key: &str) -> Option<VehicleId> {
        match self.member_of_token(key)? {
            Member::Vehicle(v) => Some(v),
            _ => None,
        }
    }

    /// Where a process publishes its figures at the end of a run.
    pub fn figures(&self, member: Member) -> String {
        format!("{}/figures/{}", self.root, KeyName(member))
    }

    /// Every figures key of this run.
    pub fn figures_all(&self) -> String {
        format!("{}/figures/**", self.root)
    }

    /// Where a process asks, after it published its figures, whether they arrived: the query
    /// follows the publication on its link, so once it is answered the publication was read.
    /// `mergebed collect` answers `received` or `missing`; with nobody on the key the router
    /// answers with no reply.
    pub fn delivered(&self, member: Member) -> String {
        format!("{}/delivered/{}", self.root, KeyName(member))
    }

    /// Every delivery key of this run.
    pub fn delivered_all(&self) -> String {
        format!("{}/delivered/**", self.root)
    }

    /// The figures key a delivery key asks about.
    pub fn figures_of_delivered(&self, key: &str) -> Option<String> {
        let rest = key.strip_prefix(&self.root)?.strip_prefix("/delivered/")?;
        Some(format!("{}/figures/{rest}", self.root))
    }

    /// Where a process started with `--monitor` publishes what its role observed (JSON, for a
    /// live view; not part of the V2I protocol and never counted).
    pub fn monitor(&self, member: Member) -> String {
        format!("{}/monitor/{}", self.root, KeyName(member))
    }

    /// Every monitor key of this run.
    pub fn monitor_all(&self) -> String {
        format!("{}/monitor/**", self.root)
    }

    /// The liveliness token of the run's launcher (`mergebed run`): the host agents serving the
    /// run stop its processes when it goes away.
    pub fn launcher(&self) -> String {
        format!("{}/launcher", self.root)
    }

    /// The launcher's queryable that confirms a host request: an agent asks it with the
    /// request's digest before it acts, and acts only if the launcher says it sent it.
    pub fn launcher_confirm(&self) -> String {
        format!("{}/launcher/confirm", self.root)
    }
}

/// The keys of one machine's agent (`mergebed host --name <name>`). They live outside every
/// run's namespace (`mergebed-host/<name>/`): an agent outlives the runs it serves.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HostKeys {
    root: String,
}

impl HostKeys {
    /// Every agent's keys start with this.
    pub const PREFIX: &'static str = "mergebed-host";

    pub fn new(name: &str) -> HostKeys {
        HostKeys {
            root: format!("{}/{name}", Self::PREFIX),
        }
    }

    /// The agent's liveliness token: it is up and reachable.
    pub fn alive(&self) -> String {
        format!("{}/alive", self.root)
    }

    /// Every agent's liveliness token.
    pub fn alive_all() -> String {
        format!("{}/*/alive", Self::PREFIX)
    }

    /// The agent a liveliness key belongs to.
    pub fn name_of_token(key: &str) -> Option<&str> {
        let rest = key.strip_prefix(Self::PREFIX)?.strip_prefix('/')?;
        let name = rest.strip_suffix("/alive")?;
        (!name.is_empty() && !name.contains('/')).then_some(name)
    }

    /// The agent's queryable: a launcher's requests (spawn, stop, status), one reply each.
    pub fn request(&self) -> String {
        format!("{}/request", self.root)
    }

    /// Where the agent publishes each of its processes' exit (with its figures).
    pub fn exits(&self) -> String {
        format!("{}/exit", self.root)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::Command;

    #[test]
    fn keys_are_namespaced_by_run() {
        let k = Keys::new("r1");
        let c = Message::Command(Command {
            vehicle: 4,
            tick: 0,
            u: 0.0,
            stamp_us: 0,
        });
        assert_eq!(k.of(&c), "mergebed/r1/command/4");
        assert_eq!(k.channel(Channel::Command), "mergebed/r1/command/**");
        assert_ne!(Keys::new("r2").of(&c), k.of(&c));
        assert_eq!(
            k.channel_of("mergebed/r1/command/4"),
            Some(Channel::Command)
        );
        assert_eq!(k.channel_of("mergebed/r2/command/4"), None);
        assert_eq!(k.channel_of("mergebed/r1/figures/plant/0"), None);
        assert_eq!(k.channel_of(&k.monitor(Member::Plant(0))), None);
        let v7 = k.liveliness(Member::Vehicle(7));
        assert_eq!(k.vehicle_of_token(&v7), Some(7));
        assert_eq!(k.vehicle_of_token(&k.liveliness(Member::Plant(0))), None);
        for m in [Member::Coordinator, Member::Plant(2), Member::Vehicle(9)] {
            assert_eq!(k.member_of_token(&k.liveliness(m)), Some(m));
        }
        assert_eq!(Keys::new("r2").vehicle_of_token(&v7), None);
        assert_eq!(k.member_of_token("mergebed/r1/alive/robot/1"), None);
        assert_eq!(k.launcher(), "mergebed/r1/launcher");
        assert_eq!(k.launcher_confirm(), "mergebed/r1/launcher/confirm");
        let d = k.delivered(Member::Vehicle(3));
        assert_eq!(d, "mergebed/r1/delivered/vehicle/3");
        assert_eq!(
            k.figures_of_delivered(&d),
            Some(k.figures(Member::Vehicle(3)))
        );
        assert_eq!(k.channel_of(&d), None);
        assert_eq!(k.member_of_token(&k.launcher()), None);
        assert_eq!(k.channel_of(&k.launcher()), None);
    }

    #[test]
    fn host_keys_live_outside_every_run() {
        let h = HostKeys::new("b");
        assert_eq!(h.alive(), "mergebed-host/b/alive");
        assert_eq!(h.request(), "mergebed-host/b/request");
        assert_eq!(h.exits(), "mergebed-host/b/exit");
        assert_eq!(HostKeys::name_of_token(&h.alive()), Some("b"));
        assert_eq!(HostKeys::name_of_token("mergebed-host/b/request"), None);
        assert_eq!(HostKeys::name_of_token("mergebed-host//alive"), None);
        assert_eq!(HostKeys::name_of_token("mergebed/b/alive"), None);
        assert!(!h.alive().starts_with(Keys::new("b").root()));
    }
}
