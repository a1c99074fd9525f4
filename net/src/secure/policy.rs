//! Who may say what in a secure run: the identities of a run and the access rules the router
//! enforces for each, generated from the scenario's vehicles and which plant owns which vehicle.
//!
//! Pure: no files, no zenoh. [`Policy::access_control`] returns zenoh's `access_control`
//! configuration object (zenoh 1.10 schema) as JSON; the zenoh glue in [`super`] only inserts it.
//!
//! The rules, for a router whose ACL starts from "deny everything":
//! - publish = ingress `put` on the identity's output keys;
//! - subscribe = ingress `declare_subscriber` on its input keys, and receive = egress `put` on
//!   the same keys (without both, nothing is delivered);
//! - its own liveliness token = ingress `liveliness_token` on its one token key;
//! - watching tokens (the run's for coordinator, plants and monitor; the launcher's for a host;
//!   the hosts' for the launcher) = ingress `declare_liveliness_subscriber` and
//!   `liveliness_query`, and egress `liveliness_token`, as two rules, so that a watcher cannot
//!   declare somebody else's token;
//! - asking (queries) = ingress `query` and egress `reply` (and egress `declare_queryable`, so a
//!   client learns who answers); answering = ingress `declare_queryable` and `reply`, and egress
//!   `query`.
//!
//! Host agents (`host-<name>`) get their own control keys only (`mergebed-host/<name>/**`) and
//! the run's launcher token; only `launcher` may ask them anything.

use mergebed_protocol::keys::{Channel, HostKeys, Keys, Member};
use mergebed_protocol::members::IdentityName;
use mergebed_protocol::{PlantId, VehicleId};
use serde_json::{json, Value};
use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

/// A participant of a secure run, as its certificate's common name spells it.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Identity {
    /// `mergebed run`: the run's router (or a client of an outside one, for its progress bar).
    Launcher,
    Coordinator,
    Plant(PlantId),
    Vehicle(VehicleId),
    /// A machine's agent (`mergebed host`); see [`Policy::rights`].
    Host(String),
    /// Sees every key of the run, publishes nothing.
    Monitor,
    /// An external controller (`control.kind = "external"`): answers the vehicles' decision
    /// queries (`control/<vid>`) and nothing else.
    Controller,
}

impl Identity {
    /// The certificate's common name: `launcher`, `coordinator`, `plant-<p>`, `vehicle-<i>`,
    /// `host-<name>`, `monitor`, `controller`.
    pub fn name(&self) -> String {
        match self {
            Identity::Launcher => "launcher".into(),
            Identity::Coordinator => IdentityName(Member::Coordinator).to_string(),
            Identity::Plant(p) => IdentityName(Member::Plant(*p)).to_string(),
            Identity::Vehicle(v) => IdentityName(Member::Vehicle(*v)).to_string(),
            Identity::Host(h) => format!("host-{h}"),
            Identity::Monitor => "monitor".into(),
            Identity::Controller => "controller".into(),
        }
    }

    pub fn parse(s: &str) -> Result<Identity, String> {
        let parsed = match s {
            "launcher" => Some(Identity::Launcher),
            "monitor" => Some(Identity::Monitor),
            "controller" => Some(Identity::Controller),
            _ => match (s.parse::<IdentityName>(), s.split_once('-')) {
                (Ok(IdentityName(member)), _) => Some(Identity::of(member)),
                (_, Some(("host", h))) if host_name_ok(h) => Some(Identity::Host(h.to_string())),
                _ => None,
            },
        };
        parsed.ok_or_else(|| {
            format!(
                "`{s}` is not an identity (launcher, coordinator, plant-<p>, vehicle-<i>, \
                 host-<name>, monitor, controller)"
            )
        })
    }

    /// The identity of a role process.
    pub fn of(member: Member) -> Identity {
        match member {
            Member::Coordinator => Identity::Coordinator,
            Member::Plant(p) => Identity::Plant(p),
            Member::Vehicle(v) => Identity::Vehicle(v),
        }
    }

    /// May act as the run's router: its certificate is also a TLS server certificate (with the
    /// router's host names). Vehicles, plants and the monitor only ever connect: their
    /// certificates are client-only, so none of them can pose as the router.
    pub fn can_route(&self) -> bool {
        matches!(
            self,
            Identity::Launcher | Identity::Coordinator | Identity::Host(_)
        )
    }
}

impl fmt::Display for Identity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

fn host_name_ok(h: &str) -> bool {
    mergebed_protocol::names::check_host(h).is_ok()
}

/// A run id usable as one key chunk, a file name and plain certificate text.
fn run_id_ok(id: &str) -> bool {
    mergebed_protocol::names::check_run_id(id).is_ok()
}

/// What one identity may do on the run's keys (key expressions, wildcards allowed).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Rights {
    /// Keys it may publish on.
    pub publish: Vec<String>,
    /// Keys it may subscribe to, and receive on.
    pub subscribe: Vec<String>,
    /// Its own liveliness token.
    pub token: Option<String>,
    /// Liveliness tokens it may watch (subscribe to and look up).
    pub watch: Vec<String>,
    /// Keys it may query, receiving the replies.
    pub ask: Vec<String>,
    /// Keys it may answer queries on.
    pub answer: Vec<String>,
}

/// The identities of one run and who owns which vehicle: everything the access rules follow
/// from. Only [`Policy::new`] builds one, so every policy is consistent (each vehicle owned by
/// exactly one plant, a valid run id).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Policy {
    run_id: String,
    vehicles: Vec<VehicleId>,
    /// `plants[p]`: the vehicles plant `p` owns.
    plants: Vec<Vec<VehicleId>>,
    hosts: Vec<String>,
}

impl Policy {
    /// `plants[p]` lists the vehicles plant `p` owns; together they must own each of
    /// `vehicles` exactly once.
    pub fn new(
        run_id: &str,
        vehicles: &[VehicleId],
        plants: Vec<Vec<VehicleId>>,
        hosts: &[String],
    ) -> Result<Policy, String> {
        if !run_id_ok(run_id) {
            return Err(format!(
                "run id `{run_id}`: use letters, digits, `-`, `_` and `.` only"
            ));
        }
        let set: BTreeSet<VehicleId> = vehicles.iter().copied().collect();
        if set.len() != vehicles.len() || set.contains(&0) {
            return Err("vehicle ids must be distinct and start at 1".into());
        }
        if plants.is_empty() {
            return Err("a run needs at least one plant".into());
        }
        let mut owned = BTreeSet::new();
        for (p, list) in plants.iter().enumerate() {
            for v in list {
                if !set.contains(v) {
                    return Err(format!(
                        "plant {p} owns vehicle {v}, which is not in the run"
                    ));
                }
                if !owned.insert(*v) {
                    return Err(format!("vehicle {v} is owned by two plants"));
                }
            }
        }
        if let Some(v) = set.difference(&owned).next() {
            return Err(format!("vehicle {v} is owned by no plant"));
        }
        let mut seen = BTreeSet::new();
        for h in hosts {
            if !host_name_ok(h) {
                return Err(format!(
                    "host name `{h}`: use letters, digits, `-`, `_` and `.` (at most 63)"
                ));
            }
            if !seen.insert(h) {
                return Err(format!("host `{h}` is listed twice"));
            }
        }
        let mut plants = plants;
        for list in &mut plants {
            list.sort_unstable();
        }
        Ok(Policy {
            run_id: run_id.to_string(),
            vehicles: set.into_iter().collect(),
            plants,
            hosts: hosts.to_vec(),
        })
    }

    /// Vehicles split over `plants` plants as `mergebed run` and `mergebed plant` split them
    /// ([`owner`], round robin), except that each `(p, list)` of `explicit` gives plant `p`
    /// exactly `list` (a robot bridge's plant); the other vehicles go round robin over the
    /// plants not named there.
    pub fn split(
        run_id: &str,
        vehicles: &[VehicleId],
        plants: u32,
        explicit: &[(PlantId, Vec<VehicleId>)],
        hosts: &[String],
    ) -> Result<Policy, String> {
        let filled = mergebed_common::arrivals::split_owners(vehicles, plants, explicit)?;
        Policy::new(run_id, vehicles, filled, hosts)
    }

    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    pub fn vehicles(&self) -> &[VehicleId] {
        &self.vehicles
    }

    pub fn plants(&self) -> u32 {
        self.plants.len() as u32
    }

    /// The vehicles plant `p` owns (empty for a plant that is not in the run).
    pub fn owned_by(&self, p: PlantId) -> &[VehicleId] {
        self.plants.get(p as usize).map_or(&[], |v| v.as_slice())
    }

    pub fn plant_lists(&self) -> &[Vec<VehicleId>] {
        &self.plants
    }

    /// Which plant owns each vehicle.
    pub fn plant_owners(&self) -> BTreeMap<VehicleId, PlantId> {
        (0..)
            .zip(&self.plants)
            .flat_map(|(p, vs)| vs.iter().map(move |v| (*v, p)))
            .collect()
    }

    pub fn hosts(&self) -> &[String] {
        &self.hosts
    }

    /// Every identity of the run, each with a certificate.
    pub fn identities(&self) -> Vec<Identity> {
        let mut ids = vec![Identity::Launcher, Identity::Coordinator];
        ids.extend((0..self.plants()).map(Identity::Plant));
        ids.extend(self.vehicles.iter().map(|v| Identity::Vehicle(*v)));
        ids.extend(self.hosts.iter().cloned().map(Identity::Host));
        ids.push(Identity::Monitor);
        ids.push(Identity::Controller);
        ids
    }

    /// Whether `identity` belongs to this run.
    pub fn has(&self, identity: &Identity) -> bool {
        match identity {
            Identity::Plant(p) => *p < self.plants(),
            Identity::Vehicle(v) => self.vehicles.binary_search(v).is_ok(),
            Identity::Host(h) => self.hosts.contains(h),
            Identity::Launcher | Identity::Coordinator | Identity::Monitor => true,
            Identity::Controller => true,
        }
    }

    /// Checks that a process of run `run_id` with these vehicles and plant count may use this
    /// policy (a certificate set made for another run would deny every key).
    pub fn check_run(
        &self,
        run_id: &str,
        vehicles: &[VehicleId],
        plants: u32,
    ) -> Result<(), String> {
        if run_id != self.run_id {
            return Err(format!(
                "the certificates are for run `{}`, not `{run_id}` (use --run-id {})",
                self.run_id, self.run_id
            ));
        }
        let mut v = vehicles.to_vec();
        v.sort_unstable();
        if v != self.vehicles {
            return Err(format!(
                "the certificates are for vehicles {:?}, the scenario has {:?}",
                self.vehicles, v
            ));
        }
        if plants != self.plants() {
            return Err(format!(
                "the certificates are for {} plant(s), this run has {plants} (--plants)",
                self.plants()
            ));
        }
        Ok(())
    }

    /// What `identity` may do. Nothing for an identity outside the run.
    ///
    /// Every role process may also ask for the delivery of its figures (`delivered/<role>/<n>`)
    /// before it closes. A host agent has its own control keys and the run's launcher token, and
    /// the processes it starts connect with their own certificates, so every right on the run's
    /// keys stays per process. Only the launcher may send host requests, and only it may answer
    /// the hosts' confirmation queries.
    pub fn rights(&self, identity: &Identity) -> Rights {
        if !self.has(identity) {
            return Rights::default();
        }
        let k = Keys::new(&self.run_id);
        let role = |member: Member, mut publish: Vec<String>, subscribe, watch| {
            publish.push(k.figures(member));
            Rights {
                publish,
                subscribe,
                token: Some(k.liveliness(member)),
                watch,
                ask: vec![k.delivered(member)],
                answer: vec![],
            }
        };
        match identity {
            // A vehicle may also ask its own external controller (`control/<vid>`).
            Identity::Vehicle(v) => {
                let mut r = role(
                    Member::Vehicle(*v),
                    k.vehicle_outputs(*v),
                    k.vehicle_inputs(*v),
                    vec![],
                );
                r.ask.push(k.control(*v));
                r
            }
            // An external controller answers the vehicles' decision queries, one key per
            // vehicle of the run: it publishes, subscribes to and watches nothing.
            Identity::Controller => Rights {
                answer: self.vehicles.iter().map(|v| k.control(*v)).collect(),
                ..Rights::default()
            },
            Identity::Plant(p) => {
                let owned = self.owned_by(*p);
                role(
                    Member::Plant(*p),
                    k.plant_outputs(*p, owned),
                    k.plant_inputs(owned),
                    vec![k.liveliness_all()],
                )
            }
            Identity::Coordinator => role(
                Member::Coordinator,
                k.coordinator_outputs(),
                k.coordinator_inputs(),
                vec![k.liveliness_all()],
            ),
            // The launcher's progress bar follows the index channel; figures are its to collect.
            // It holds the run's launcher token, asks the hosts and confirms what it asked.
            Identity::Launcher => {
                let hosts: Vec<HostKeys> = self.hosts.iter().map(|h| HostKeys::new(h)).collect();
                let mut subscribe = vec![k.channel(Channel::Index), k.figures_all()];
                subscribe.extend(hosts.iter().map(HostKeys::exits));
                Rights {
                    publish: vec![],
                    subscribe,
                    token: Some(k.launcher()),
                    watch: hosts.iter().map(HostKeys::alive).collect(),
                    ask: hosts.iter().map(HostKeys::request).collect(),
                    // It confirms its requests, and answers the delivery of the figures of
                    // plants it did not start (`--external-plant`).
                    answer: vec![k.launcher_confirm(), k.delivered_all()],
                }
            }
            Identity::Monitor => Rights {
                publish: vec![],
                subscribe: vec![k.everything()],
                token: None,
                watch: vec![k.liveliness_all()],
                ask: vec![],
                answer: vec![],
            },
            Identity::Host(name) => {
                let h = HostKeys::new(name);
                Rights {
                    publish: vec![h.exits()],
                    subscribe: vec![],
                    token: Some(h.alive()),
                    watch: vec![k.launcher()],
                    ask: vec![k.launcher_confirm()],
                    answer: vec![h.request()],
                }
            }
        }
    }

    /// zenoh's `access_control` object for the run's router: default deny, one subject per
    /// certificate common name, and per identity the rules of [`Policy::rights`].
    pub fn access_control(&self) -> Value {
        let mut rules: Vec<Value> = Vec::new();
        let mut subjects: Vec<Value> = Vec::new();
        let mut policies: Vec<Value> = Vec::new();
        let rule = |id: String, flow: &str, messages: &[&str], keys: &[String]| {
            json!({
                "id": id,
                "permission": "allow",
                "flows": [flow],
                "messages": messages,
                "key_exprs": keys,
            })
        };
        for identity in self.identities() {
            let name = identity.name();
            let rights = self.rights(&identity);
            let mut ids: Vec<String> = Vec::new();
            let mut add = |suffix: &str, flow: &str, messages: &[&str], keys: &[String]| {
                if !keys.is_empty() {
                    let id = format!("{name}/{suffix}");
                    rules.push(rule(id.clone(), flow, messages, keys));
                    ids.push(id);
                }
            };
            add("publish", "ingress", &["put"], &rights.publish);
            add(
                "subscribe",
                "ingress",
                &["declare_subscriber"],
                &rights.subscribe,
            );
            add("receive", "egress", &["put"], &rights.subscribe);
            let token: Vec<String> = rights.token.iter().cloned().collect();
            add("token", "ingress", &["liveliness_token"], &token);
            add(
                "watch",
                "ingress",
                &["declare_liveliness_subscriber", "liveliness_query"],
                &rights.watch,
            );
            add("watched", "egress", &["liveliness_token"], &rights.watch);
            add("ask", "ingress", &["query"], &rights.ask);
            add(
                "answers",
                "egress",
                &["reply", "declare_queryable"],
                &rights.ask,
            );
            add(
                "answer",
                "ingress",
                &["declare_queryable", "reply"],
                &rights.answer,
            );
            add("asked", "egress", &["query"], &rights.answer);
            subjects.push(json!({ "id": name, "cert_common_names": [name] }));
            // An identity with no right would still have its subject, so that it is known by
            // name, and no policy: everything it sends is denied.
            if !ids.is_empty() {
                policies.push(json!({ "id": name, "subjects": [name], "rules": ids }));
            }
        }
        json!({
            "enabled": true,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mergebed_common::arrivals::owner;
    use mergebed_protocol::wire::{
        Command, IndexUpdate, Measurement, Message, NeighbourUpdate, StateReport, Sync,
    };
    use mergebed_protocol::{Neighbour, Road};
    use zenoh::key_expr::KeyExpr;

    fn includes(rule: &str, key: &str) -> bool {
        KeyExpr::try_from(rule)
            .unwrap()
            .includes(&KeyExpr::try_from(key).unwrap())
    }

    fn may_publish(p: &Policy, who: &Identity, key: &str) -> bool {
        p.rights(who).publish.iter().any(|r| includes(r, key))
    }

    fn may_receive(p: &Policy, who: &Identity, key: &str) -> bool {
        p.rights(who).subscribe.iter().any(|r| includes(r, key))
    }

    /// One message of every kind that names vehicle `v` (and plant `p`).
    fn messages(v: VehicleId, p: PlantId) -> Vec<Message> {
        vec![
            Message::Measurement(Measurement {
                vehicle: v,
                road: Road::Main,
                tick: 1,
                t: 0.0,
                x: 0.0,
                v: 0.0,
                departed: false,
                stamp_us: 0,
            }),
            Message::Command(Command {
                vehicle: v,
                tick: 1,
                u: 0.0,
                stamp_us: 0,
            }),
            Message::StateReport(StateReport {
                vehicle: v,
                tick: 1,
                seq: 1,
                t: 0.0,
                x: 0.0,
                v: 0.0,
            }),
            Message::NeighbourUpdate(NeighbourUpdate {
                to: v,
                about: 1,
                neighbour: Neighbour::Leader,
                tick: 1,
                seq: 1,
                t: 0.0,
                x: 0.0,
                v: 0.0,
            }),
            Message::Index(IndexUpdate {
                vehicle: v,
                tick: 1,
                index: 1,
                leader: None,
                merge: None,
            }),
            Message::Sync(Sync::Instant {
                plant: p,
                tick: 1,
                measured: vec![],
                finished: false,
            }),
            Message::Sync(Sync::Go {
                vehicle: v,
                tick: 1,
                measurement: 1,
                neighbour_updates: 0,
                index_updates: 0,
                own: None,
            }),
            Message::Sync(Sync::Decided {
                vehicle: v,
                tick: 1,
                reports: 0,
                commands: 0,
            }),
            Message::Sync(Sync::Done {
                tick: 1,
                commands: vec![],
            }),
            Message::Sync(Sync::End { tick: 1 }),
            Message::Sensed(mergebed_protocol::wire::Sensed {
                vehicle: v,
                tick: 1,
                ahead: None,
                beside: None,
            }),
        ]
    }

    /// Who sends a message, by the protocol (PROTOCOL.md's key table).
    fn sender(p: &Policy, m: &Message) -> Identity {
        match m {
            Message::Measurement(mergebed_protocol::wire::Measurement { vehicle, .. })
            | Message::Sensed(mergebed_protocol::wire::Sensed { vehicle, .. }) => {
                let owner = (0..p.plants())
                    .find(|q| p.owned_by(*q).contains(vehicle))
                    .unwrap();
                Identity::Plant(owner)
            }
            Message::Command(c) => Identity::Vehicle(c.vehicle),
            Message::StateReport(s) => Identity::Vehicle(s.vehicle),
            Message::Sync(Sync::Decided { vehicle, .. }) => Identity::Vehicle(*vehicle),
            Message::Sync(Sync::Instant { plant, .. }) => Identity::Plant(*plant),
            _ => Identity::Coordinator,
        }
    }

    fn lab() -> Policy {
        // Plant 1 is a robot bridge owning vehicle 3; plant 0 has the rest.
        Policy::split("lab1", &[1, 2, 3, 4, 5], 2, &[(1, vec![3])], &["b".into()]).unwrap()
    }

    #[test]
    fn each_message_may_be_published_by_its_sender_only() {
        let p = lab();
        let k = Keys::new("lab1");
        for v in p.vehicles().to_vec() {
            for m in messages(v, 1) {
                let key = k.of(&m);
                let from = sender(&p, &m);
                for who in p.identities() {
                    assert_eq!(
                        may_publish(&p, &who, &key),
                        who == from,
                        "{who} publishing {key}"
                    );
                }
            }
        }
    }

    /// Who receives a message, by the protocol (PROTOCOL.md's key table); the monitor sees all.
    fn receivers(p: &Policy, m: &Message) -> BTreeSet<Identity> {
        let owner_of = |v: VehicleId| {
            (0..p.plants())
                .find(|q| p.owned_by(*q).contains(&v))
                .map(Identity::Plant)
                .unwrap()
        };
        let plants = (0..p.plants()).map(Identity::Plant);
        let mut r: BTreeSet<Identity> = match m {
            // The coordinator takes the localization from the plants' `Instant`s.
            Message::Measurement(x) => [Identity::Vehicle(x.vehicle)].into(),
            Message::Command(c) => [owner_of(c.vehicle)].into(),
            Message::StateReport(_) => [Identity::Coordinator].into(),
            Message::NeighbourUpdate(n) => [Identity::Vehicle(n.to)].into(),
            // The launcher's progress bar follows the index channel.
            Message::Index(i) => [Identity::Vehicle(i.vehicle), Identity::Launcher].into(),
            Message::Sync(Sync::Instant { .. } | Sync::Decided { .. }) => {
                [Identity::Coordinator].into()
            }
            Message::Sync(Sync::Go { vehicle, .. }) => [Identity::Vehicle(*vehicle)].into(),
            Message::Sync(Sync::Done { .. }) => plants.collect(),
            Message::Sync(Sync::End { .. }) => plants
                .chain(p.vehicles().iter().map(|v| Identity::Vehicle(*v)))
                .collect(),
            // Queries, never publications (the `controller` identity's rights cover them).
            Message::ControlQuery(_) | Message::ControlReply(_) => BTreeSet::new(),
            Message::Sensed(s) => [Identity::Vehicle(s.vehicle)].into(),
        };
        r.insert(Identity::Monitor);
        r
    }

    #[test]
    fn each_message_reaches_exactly_its_receivers() {
        let p = lab();
        let k = Keys::new("lab1");
        for v in p.vehicles().to_vec() {
            for m in messages(v, 0) {
                let key = k.of(&m);
                let to = receivers(&p, &m);
                for who in p.identities() {
                    assert_eq!(
                        may_receive(&p, &who, &key),
                        to.contains(&who),
                        "{who} on {key}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_role_processes_subscribe_within_their_rights() {
        // A subscription is declared only if a rule includes its whole key expression.
        let p = lab();
        let k = Keys::new("lab1");
        let within = |who: Identity, subs: Vec<String>| {
            for s in subs {
                assert!(
                    p.rights(&who).subscribe.iter().any(|r| includes(r, &s)),
                    "{who} subscribing {s}"
                );
            }
        };
        within(Identity::Coordinator, k.coordinator_inputs());
        within(Identity::Plant(1), k.plant_inputs(&[3]));
        within(Identity::Vehicle(4), k.vehicle_inputs(4));
        within(Identity::Launcher, vec![k.channel(Channel::Index)]);
        within(Identity::Monitor, vec![k.everything()]);
    }

    #[test]
    fn a_vehicle_may_not_touch_another_vehicles_keys() {
        let p = lab();
        let k = Keys::new("lab1");
        let v2 = Identity::Vehicle(2);
        for key in [
            "mergebed/lab1/command/3",
            "mergebed/lab1/state/3",
            "mergebed/lab1/neighbour/3",
            "mergebed/lab1/index/2",
            "mergebed/lab1/sync/end",
            "mergebed/lab1/measurement/2",
            "mergebed/lab1/figures/vehicle/3",
        ] {
            assert!(!may_publish(&p, &v2, key), "{key}");
        }
        for key in ["mergebed/lab1/measurement/3", "mergebed/lab1/command/2"] {
            assert!(!may_receive(&p, &v2, key), "{key}");
        }
        assert_eq!(p.rights(&v2).token, Some(k.liveliness(Member::Vehicle(2))));
        assert!(p.rights(&v2).watch.is_empty());
        // Another run's keys are nobody's.
        for who in p.identities() {
            assert!(!may_publish(&p, &who, "mergebed/lab2/command/1"));
            assert!(!may_receive(&p, &who, "mergebed/lab2/measurement/1"));
        }
    }

    #[test]
    fn the_robot_plant_owns_only_its_vehicle() {
        let p = lab();
        assert_eq!(p.owned_by(0), &[1, 2, 4, 5]);
        assert_eq!(p.owned_by(1), &[3]);
        let robot = Identity::Plant(1);
        assert!(may_publish(&p, &robot, "mergebed/lab1/measurement/3"));
        assert!(!may_publish(&p, &robot, "mergebed/lab1/measurement/1"));
        assert!(may_receive(&p, &robot, "mergebed/lab1/command/3"));
        assert!(!may_receive(&p, &robot, "mergebed/lab1/command/4"));
    }

    #[test]
    fn the_monitor_sees_everything_and_publishes_nothing() {
        let p = lab();
        let m = p.rights(&Identity::Monitor);
        assert!(m.publish.is_empty() && m.token.is_none() && !m.watch.is_empty());
        assert!(m.ask.is_empty() && m.answer.is_empty());
        assert!(may_receive(
            &p,
            &Identity::Monitor,
            "mergebed/lab1/sync/go/4"
        ));
        assert!(may_receive(
            &p,
            &Identity::Monitor,
            "mergebed/lab1/figures/plant/0"
        ));
        let l = p.rights(&Identity::Launcher);
        assert!(l.publish.is_empty());
        assert_eq!(l.token, Some(Keys::new("lab1").launcher()));
        // Identities outside the run have nothing.
        for stranger in [
            Identity::Vehicle(6),
            Identity::Plant(2),
            Identity::Host("c".into()),
        ] {
            assert!(!p.has(&stranger));
            assert_eq!(p.rights(&stranger), Rights::default());
        }
    }

    #[test]
    fn the_controller_answers_the_vehicles_queries_and_nothing_else() {
        let p = lab();
        let c = p.rights(&Identity::Controller);
        assert!(c.publish.is_empty() && c.subscribe.is_empty() && c.watch.is_empty());
        assert!(c.token.is_none() && c.ask.is_empty());
        for v in 1..=5 {
            let key = format!("mergebed/lab1/control/{v}");
            assert!(may(&c.answer, &key), "{key}");
            // Each vehicle asks its own controller key only.
            for w in 1..=5 {
                assert_eq!(may(&p.rights(&Identity::Vehicle(w)).ask, &key), v == w);
            }
        }
        for key in [
            "mergebed/lab1/control/6",
            "mergebed/other/control/1",
            "mergebed/lab1/command/1",
            "mergebed/lab1/delivered/vehicle/1",
        ] {
            assert!(!may(&c.answer, key), "{key}");
        }
        // Nobody else may answer a control query.
        for who in p.identities() {
            if who != Identity::Controller {
                assert!(
                    !may(&p.rights(&who).answer, "mergebed/lab1/control/1"),
                    "{who}"
                );
            }
        }
        assert_eq!(Identity::parse("controller"), Ok(Identity::Controller));
        assert!(!Identity::Controller.can_route());
    }

    fn may(rights: &[String], key: &str) -> bool {
        rights.iter().any(|r| includes(r, key))
    }

    #[test]
    fn a_host_has_its_own_control_keys_and_only_the_launcher_may_ask_it() {
        let p = lab();
        let k = Keys::new("lab1");
        let b = HostKeys::new("b");
        let host = Identity::Host("b".into());
        let r = p.rights(&host);
        assert_eq!(
            r,
            Rights {
                publish: vec![b.exits()],
                subscribe: vec![],
                token: Some(b.alive()),
                watch: vec![k.launcher()],
                ask: vec![k.launcher_confirm()],
                answer: vec![b.request()],
            }
        );
        // Every key a host may touch is its own or the run's launcher's.
        for key in r.publish.iter().chain(&r.answer).chain(r.token.iter()) {
            assert!(key.starts_with("mergebed-host/b/"), "{key}");
        }
        // A host has no right on any message key of the run.
        for v in p.vehicles().to_vec() {
            for m in messages(v, 0) {
                let key = k.of(&m);
                assert!(!may_publish(&p, &host, &key) && !may_receive(&p, &host, &key));
            }
        }
        for who in p.identities() {
            let rights = p.rights(&who);
            // Only the launcher may ask a host (spawn, stop, status) and read its exits.
            assert_eq!(
                may(&rights.ask, &b.request()),
                who == Identity::Launcher,
                "{who}"
            );
            assert_eq!(
                may(&rights.subscribe, &b.exits()),
                who == Identity::Launcher,
                "{who}"
            );
            // Only host b answers on its key, holds its token and publishes its exits.
            assert_eq!(may(&rights.answer, &b.request()), who == host, "{who}");
            assert_eq!(
                rights.token.as_deref() == Some(b.alive().as_str()),
                who == host
            );
            assert_eq!(may(&rights.publish, &b.exits()), who == host, "{who}");
            // Only the launcher holds the launcher token and confirms host requests.
            assert_eq!(
                rights.token.as_deref() == Some(k.launcher().as_str()),
                who == Identity::Launcher
            );
            assert_eq!(
                may(&rights.answer, &k.launcher_confirm()),
                who == Identity::Launcher,
                "{who}"
            );
        }
        // Every role process may ask for the delivery of its own figures only (and a vehicle
        // its own external controller).
        let v2 = p.rights(&Identity::Vehicle(2));
        assert_eq!(v2.ask, vec![k.delivered(Member::Vehicle(2)), k.control(2)]);
        assert!(!may(&v2.ask, &k.delivered(Member::Vehicle(3))));
    }

    #[test]
    fn split_is_the_launchers_round_robin_without_explicit_lists() {
        let p = Policy::split("r", &[1, 2, 3, 4, 5], 2, &[], &[]).unwrap();
        assert_eq!(p.plant_lists(), &[vec![1, 3, 5], vec![2, 4]]);
        for v in 1..=5 {
            assert!(p.owned_by(owner(v, 2)).contains(&v));
        }
        assert!(Policy::split("r", &[1, 2], 1, &[(1, vec![1])], &[]).is_err());
        assert!(Policy::split("r", &[1, 2], 1, &[(0, vec![1])], &[])
            .unwrap_err()
            .contains("vehicle 2 is owned by no plant"));
        assert!(
            Policy::split("r", &[1, 2], 2, &[(0, vec![1]), (1, vec![1, 2])], &[])
                .unwrap_err()
                .contains("two plants")
        );
        assert!(Policy::split("r", &[1], 2, &[(0, vec![7])], &[])
            .unwrap_err()
            .contains("not in the run"));
        assert!(Policy::new("a/b", &[1], vec![vec![1]], &[]).is_err());
        assert!(Policy::new("r", &[1], vec![vec![1]], &["x y".into()]).is_err());
    }

    #[test]
    fn check_run_names_the_mismatch() {
        let p = lab();
        assert!(p.check_run("lab1", &[5, 4, 3, 2, 1], 2).is_ok());
        assert!(p
            .check_run("lab2", &[1, 2, 3, 4, 5], 2)
            .unwrap_err()
            .contains("lab1"));
        assert!(p
            .check_run("lab1", &[1, 2, 3], 2)
            .unwrap_err()
            .contains("vehicles"));
        assert!(p
            .check_run("lab1", &[1, 2, 3, 4, 5], 1)
            .unwrap_err()
            .contains("--plants"));
    }

    #[test]
    fn identities_round_trip_through_their_names() {
        for id in lab().identities() {
            assert_eq!(Identity::parse(&id.name()), Ok(id.clone()));
        }
        for bad in [
            "vehicle-0",
            "vehicle-x",
            "plant-01",
            "host-",
            "root",
            "vehicle-+1",
            "",
        ] {
            assert!(Identity::parse(bad).is_err(), "{bad}");
        }
        assert!(Identity::Coordinator.can_route() && !Identity::Vehicle(1).can_route());
        assert!(!Identity::Monitor.can_route() && !Identity::Plant(0).can_route());
    }

    #[test]
    fn the_access_control_object_is_what_zenoh_accepts() {
        let acl = lab().access_control();
        let mut config = zenoh::Config::default();
        config
            .insert_json5("access_control", &acl.to_string())
            .unwrap();
        // One subject and one policy per identity.
        let subjects = acl["subjects"].as_array().unwrap();
        assert_eq!(subjects.len(), lab().identities().len());
        let policies = acl["policies"].as_array().unwrap();
        assert_eq!(policies.len(), lab().identities().len());
        assert!(policies.iter().any(|p| p["id"] == "host-b"));
        assert!(policies.iter().any(|p| p["id"] == "vehicle-3"));
        // Rule ids are unique, and every rule a policy names exists.
        let ids: Vec<&str> = acl["rules"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["id"].as_str().unwrap())
            .collect();
        let unique: BTreeSet<&str> = ids.iter().copied().collect();
        assert_eq!(unique.len(), ids.len());
        for p in policies {
            for r in p["rules"].as_array().unwrap() {
                assert!(unique.contains(r.as_str().unwrap()), "{r}");
            }
        }
    }
}
