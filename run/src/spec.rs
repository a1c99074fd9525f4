//! What fixes a run's roles, and the one place they are built.
//!
//! Every driver of the role state machines (the in-memory bus, the Zenoh role processes, roles
//! inside the launcher, a replay of a recording) builds a member's role from a [`RunSpec`], and
//! every driver that places members (the launcher, a host agent, a role process checking its own
//! command line) asks it whether a member is in the run. So a role is the same state machine
//! under every driver, and the same question gets the same answer everywhere.

use crate::figures::RoleFigures;
use mergebed_common::arrivals::{self, Arrival};
use mergebed_common::model::Model;
use mergebed_common::role::{Now, Observation, Role};
use mergebed_common::scenario::{Scenario, ScenarioError};
use mergebed_coordinator::Coordinator;
use mergebed_plant::Plant;
use mergebed_protocol::keys::{Keys, Member};
use mergebed_protocol::wire::Message;
use mergebed_protocol::{Clock, Mode, PlantId, Rejection, VehicleId};
use mergebed_vehicle::Vehicle;
use std::collections::BTreeMap;

/// A run as its roles see it: the scenario, the mode and clock, how many plants, and which plant
/// owns which vehicle. Only [`RunSpecBuilder::build`] makes one, and only of a run that can be:
/// its fields are read, never set, so what a driver builds from it is what the checks passed
/// (a recording's way back is `RunHeader::spec`, in mergebed-record).
#[derive(Debug, Clone)]
pub struct RunSpec {
    scenario: Scenario,
    model: Model,
    schedule: Vec<Arrival>,
    mode: Mode,
    clock: Clock,
    plants: u32,
    owners: Option<BTreeMap<VehicleId, PlantId>>,
    keep_qp_trace: bool,
    go_to_everyone: bool,
}

/// How a [`RunSpec`] is made: the scenario, mode and clock, then what differs from the
/// defaults (one plant, round-robin owners, QP traces kept, `Go` by the rule), then
/// [`build`](RunSpecBuilder::build), which checks it all.
#[derive(Debug, Clone)]
pub struct RunSpecBuilder {
    scenario: Scenario,
    mode: Mode,
    clock: Clock,
    plants: u32,
    owners: Option<BTreeMap<VehicleId, PlantId>>,
    keep_qp_trace: bool,
    go_to_everyone: bool,
}

impl RunSpecBuilder {
    /// Over `plants` plants (1 by default); the scenario must have a vehicle for every plant.
    pub fn plants(mut self, plants: u32) -> RunSpecBuilder {
        self.plants = plants;
        self
    }

    /// Which plant owns which vehicle, where the run fixes it (a secure run's certificate set,
    /// a recording); `None` (the default): round robin by id ([`arrivals::owned_by`]). The
    /// coordinator enforces it.
    pub fn owners(mut self, owners: Option<BTreeMap<VehicleId, PlantId>>) -> RunSpecBuilder {
        self.owners = owners;
        self
    }

    /// Vehicles keep every QP's input and solution (`qp_trace.jsonl`); on by default.
    pub fn keep_qp_trace(mut self, keep: bool) -> RunSpecBuilder {
        self.keep_qp_trace = keep;
        self
    }

    /// The coordinator sends `Go` to every vehicle at every instant (see
    /// `Coordinator::go_to_everyone`); off by default.
    pub fn go_to_everyone(mut self, on: bool) -> RunSpecBuilder {
        self.go_to_everyone = on;
        self
    }

    /// The run, checked: the scenario can run in this mode and clock over this many plants, and
    /// the owners (if fixed) give every vehicle of the schedule, and only those, to a plant of
    /// the run.
    pub fn build(self) -> Result<RunSpec, ScenarioError> {
        let RunSpecBuilder {
            scenario,
            mode,
            clock,
            plants,
            owners,
            keep_qp_trace,
            go_to_everyone,
        } = self;
        scenario.check_plants(plants)?;
        scenario.check_mode(mode)?;
        scenario.check_clock(clock)?;
        let schedule = arrivals::schedule(&scenario);
        if let Some(owners) = &owners {
            check_owners(owners, &schedule, plants)?;
        }
        Ok(RunSpec {
            model: Model::from_scenario(&scenario),
            schedule,
            scenario,
            mode,
            clock,
            plants,
            owners,
            keep_qp_trace,
            go_to_everyone,
        })
    }
}

/// Fixed owners give each vehicle of `schedule` to one of the `plants`, and name no other.
fn check_owners(
    owners: &BTreeMap<VehicleId, PlantId>,
    schedule: &[Arrival],
    plants: u32,
) -> Result<(), ScenarioError> {
    let scheduled: Vec<VehicleId> = schedule.iter().map(|a| a.vehicle).collect();
    let named: Vec<VehicleId> = owners.keys().copied().collect();
    let mut sorted = scheduled.clone();
    sorted.sort_unstable();
    let wrong = if sorted != named {
        Some(format!(
            "the run's plant owners name vehicles {named:?}, the scenario has {sorted:?}"
        ))
    } else {
        owners.iter().find(|(_, p)| **p >= plants).map(|(v, p)| {
            format!("vehicle {v} is given to plant {p}, but the run has {plants} plant(s)")
        })
    };
    match wrong {
        Some(message) => Err(ScenarioError::unsupported("", message)),
        None => Ok(()),
    }
}

/// Why a member is not one of the run's: what every driver that places members checks (the
/// launcher, a host agent, a role process), with a stable [`code`](NotInRun::code) for a
/// program to branch on.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NotInRun {
    /// A plant past the run's plants.
    #[error("plant {plant}: the run has {plants} plant(s), numbered from 0")]
    NoSuchPlant { plant: PlantId, plants: u32 },
    /// A vehicle the scenario does not have.
    #[error("vehicle {vehicle}: scenario {scenario} has vehicles 1..={count}")]
    NoSuchVehicle {
        vehicle: VehicleId,
        scenario: String,
        count: usize,
    },
    /// A plant given other vehicles than the run's owners give it (a secure run's set).
    #[error(
        "plant {plant} would own vehicles {would:?}, but the run gives plant {plant} vehicles {granted:?}"
    )]
    NotItsVehicles {
        plant: PlantId,
        would: Vec<VehicleId>,
        granted: Vec<VehicleId>,
    },
}

impl NotInRun {
    /// `not-a-member` (no such plant or vehicle) or `not-its-vehicles`.
    pub fn code(&self) -> &'static str {
        match self {
            NotInRun::NoSuchPlant { .. } | NotInRun::NoSuchVehicle { .. } => "not-a-member",
            NotInRun::NotItsVehicles { .. } => "not-its-vehicles",
        }
    }
}

/// How a member joins its run: what a driver needs to know before the first call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Joining {
    /// Watch the run's liveliness tokens, to hear of vehicles that go away (and come back).
    pub watch_peers: bool,
    /// Start only once every member of the run is up, so that nobody misses the first instant.
    /// The plants wait; everyone else only answers.
    pub wait_for_everyone: bool,
    /// Call [`Role::on_tick`] on the wall clock (realtime runs).
    pub ticks: bool,
}

impl RunSpec {
    /// The run of `scenario` in `mode` and `clock`: see [`RunSpecBuilder`].
    pub fn builder(scenario: Scenario, mode: Mode, clock: Clock) -> RunSpecBuilder {
        RunSpecBuilder {
            scenario,
            mode,
            clock,
            plants: 1,
            owners: None,
            keep_qp_trace: true,
            go_to_everyone: false,
        }
    }

    /// The same run, to build again with something changed (the owners a certificate set
    /// fixes, say).
    pub fn to_builder(&self) -> RunSpecBuilder {
        RunSpecBuilder {
            scenario: self.scenario.clone(),
            mode: self.mode,
            clock: self.clock,
            plants: self.plants,
            owners: self.owners.clone(),
            keep_qp_trace: self.keep_qp_trace,
            go_to_everyone: self.go_to_everyone,
        }
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Every vehicle of the run, in arrival order.
    pub fn schedule(&self) -> &[Arrival] {
        &self.schedule
    }

    /// The ids of [`RunSpec::schedule`], in arrival order.
    pub fn vehicles(&self) -> Vec<VehicleId> {
        self.schedule.iter().map(|a| a.vehicle).collect()
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    pub fn clock(&self) -> Clock {
        self.clock
    }

    pub fn plants(&self) -> u32 {
        self.plants
    }

    /// Which plant owns which vehicle, where the run fixes it (see
    /// [`RunSpecBuilder::owners`]).
    pub fn owners(&self) -> Option<&BTreeMap<VehicleId, PlantId>> {
        self.owners.as_ref()
    }

    /// Every member of the run: the plants, the coordinator, then the vehicles in arrival order.
    pub fn members(&self) -> Vec<Member> {
        let mut out: Vec<Member> = (0..self.plants).map(Member::Plant).collect();
        out.push(Member::Coordinator);
        out.extend(self.schedule.iter().map(|a| Member::Vehicle(a.vehicle)));
        out
    }

    /// Whether `member` belongs to this run; the error says why not (and names the member: the
    /// caller adds how it was given, `--id 6`, `--place vehicle-6`).
    pub fn check_member(&self, member: Member) -> Result<(), NotInRun> {
        match member {
            Member::Plant(plant) if plant >= self.plants => Err(NotInRun::NoSuchPlant {
                plant,
                plants: self.plants,
            }),
            Member::Vehicle(v) => self.check_vehicle(v),
            _ => Ok(()),
        }
    }

    fn check_vehicle(&self, vehicle: VehicleId) -> Result<(), NotInRun> {
        if self.schedule.iter().any(|a| a.vehicle == vehicle) {
            Ok(())
        } else {
            Err(NotInRun::NoSuchVehicle {
                vehicle,
                scenario: self.scenario.name.clone(),
                count: self.schedule.len(),
            })
        }
    }

    /// The vehicles plant `p` owns: `given` (a plant started with `--vehicles`, a recording's
    /// list), which must be in the scenario and agree with the run's owners; else the owners'
    /// choice; else round robin.
    pub fn plant_vehicles(
        &self,
        p: PlantId,
        given: Option<&[VehicleId]>,
    ) -> Result<Vec<Arrival>, NotInRun> {
        self.check_member(Member::Plant(p))?;
        let owned: Vec<Arrival> = match (given, &self.owners) {
            (Some(list), _) => {
                for v in list {
                    self.check_vehicle(*v)?;
                }
                self.schedule
                    .iter()
                    .filter(|a| list.contains(&a.vehicle))
                    .copied()
                    .collect()
            }
            (None, Some(owners)) => self
                .schedule
                .iter()
                .filter(|a| owners.get(&a.vehicle) == Some(&p))
                .copied()
                .collect(),
            (None, None) => arrivals::owned_by(&self.schedule, p, self.plants),
        };
        if let Some(owners) = &self.owners {
            let ids: Vec<VehicleId> = owned.iter().map(|a| a.vehicle).collect();
            let granted: Vec<VehicleId> = self
                .schedule
                .iter()
                .map(|a| a.vehicle)
                .filter(|v| owners.get(v) == Some(&p))
                .collect();
            if ids != granted {
                return Err(NotInRun::NotItsVehicles {
                    plant: p,
                    would: ids,
                    granted,
                });
            }
        }
        Ok(owned)
    }

    /// `member` as every driver builds it: its role, and a plant's vehicles (`given`, or the
    /// run's choice: see [`RunSpec::plant_vehicles`]).
    pub fn cast(&self, member: Member, given: Option<&[VehicleId]>) -> Result<Cast, NotInRun> {
        self.check_member(member)?;
        let (role, vehicles) = match member {
            Member::Plant(p) => {
                let owned = self.plant_vehicles(p, given)?;
                let ids = owned.iter().map(|a| a.vehicle).collect();
                (AnyRole::Plant(self.plant(p, owned)), Some(ids))
            }
            Member::Coordinator => {
                let roads = self.schedule.iter().map(|a| (a.vehicle, a.road)).collect();
                let mut c =
                    Coordinator::new(roads, self.plants, self.clock, self.mode, &self.model);
                c.set_owners(self.owners.clone());
                c.go_to_everyone(self.go_to_everyone);
                (AnyRole::Coordinator(c), None)
            }
            Member::Vehicle(v) => {
                let mut vehicle = Vehicle::new(v, self.mode, self.clock, self.model.clone());
                vehicle.keep_trace(self.keep_qp_trace);
                (AnyRole::Vehicle(Box::new(vehicle)), None)
            }
        };
        Ok(Cast {
            member,
            role,
            vehicles,
            joining: self.joining(member),
        })
    }

    /// A simulated plant over `owned` (from [`RunSpec::plant_vehicles`]).
    fn plant(&self, p: PlantId, owned: Vec<Arrival>) -> Plant {
        Plant::new(
            p,
            self.model.clone(),
            self.mode,
            self.clock,
            self.scenario.seed,
            owned,
        )
    }

    /// How `member` joins (see [`Joining`]).
    pub fn joining(&self, member: Member) -> Joining {
        let plant = matches!(member, Member::Plant(_));
        Joining {
            watch_peers: !matches!(member, Member::Vehicle(_)),
            wait_for_everyone: plant,
            ticks: plant && self.clock == Clock::Realtime,
        }
    }
}

/// One member of a run, built: what a driver needs to run it, and all it takes (every driver
/// runs a member from its `Cast`, from [`RunSpec::cast`]). `R` is the role: [`AnyRole`], or
/// what a driver made of it ([`Cast::map`]: the robot plant wraps the plant).
pub struct Cast<R = AnyRole> {
    pub member: Member,
    pub role: R,
    /// A plant's vehicles (its recording names them, for replay); `None` for other members.
    pub vehicles: Option<Vec<VehicleId>>,
    pub joining: Joining,
}

impl<R> Cast<R> {
    /// The keys the member subscribes to.
    pub fn inputs(&self, keys: &Keys) -> Vec<String> {
        inputs(keys, self.member, self.vehicles.as_deref().unwrap_or(&[]))
    }

    /// The same member, its role made into another by `f`.
    pub fn map<S>(self, f: impl FnOnce(R) -> S) -> Cast<S> {
        Cast {
            member: self.member,
            role: f(self.role),
            vehicles: self.vehicles,
            joining: self.joining,
        }
    }
}

impl Cast {
    /// A plant's cast, with its role as the [`Plant`] it is (for a driver that wraps it);
    /// `None` for any other member.
    pub fn into_plant(self) -> Option<Cast<Plant>> {
        match self.role {
            AnyRole::Plant(plant) => Some(Cast {
                member: self.member,
                role: plant,
                vehicles: self.vehicles,
                joining: self.joining,
            }),
            _ => None,
        }
    }
}

/// The keys `member` subscribes to; a plant's depend on its `vehicles`.
pub fn inputs(keys: &Keys, member: Member, vehicles: &[VehicleId]) -> Vec<String> {
    match member {
        Member::Plant(_) => keys.plant_inputs(vehicles),
        Member::Coordinator => keys.coordinator_inputs(),
        Member::Vehicle(v) => keys.vehicle_inputs(v),
    }
}

/// Any member's role, so that a driver holds one type whatever it runs.
pub enum AnyRole {
    Plant(Plant),
    Coordinator(Coordinator),
    Vehicle(Box<Vehicle>),
}

macro_rules! each {
    ($self:ident, $r:ident => $e:expr) => {
        match $self {
            AnyRole::Plant($r) => $e,
            AnyRole::Coordinator($r) => $e,
            AnyRole::Vehicle($r) => $e,
        }
    };
}

impl Role for AnyRole {
    type Figures = RoleFigures;

    fn start(&mut self, now: Now) -> Vec<Message> {
        each!(self, r => r.start(now))
    }
    fn handle(&mut self, message: &Message, now: Now) -> Result<Vec<Message>, Rejection> {
        each!(self, r => r.handle(message, now))
    }
    fn on_idle(&mut self) -> Vec<Message> {
        each!(self, r => r.on_idle())
    }
    fn on_tick(&mut self, now: Now) -> Vec<Message> {
        each!(self, r => r.on_tick(now))
    }
    fn peer_lost(&mut self, vehicle: VehicleId) -> Vec<Message> {
        each!(self, r => r.peer_lost(vehicle))
    }
    fn peer_back(&mut self, vehicle: VehicleId) -> Vec<Message> {
        each!(self, r => r.peer_back(vehicle))
    }
    fn is_done(&self) -> bool {
        each!(self, r => r.is_done())
    }
    fn figures(&mut self) -> RoleFigures {
        each!(self, r => r.figures().into())
    }
    fn observations(&mut self) -> Vec<Observation> {
        each!(self, r => r.observations())
    }
    fn waiting_for(&self) -> Option<String> {
        each!(self, r => r.waiting_for())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    fn lab(plants: u32, clock: Clock) -> RunSpec {
        let s = mergebed_common::testing::lab5();
        RunSpec::builder(s, Mode::Event, clock)
            .plants(plants)
            .build()
            .unwrap()
    }

    #[test]
    fn every_member_is_in_the_run_once_and_nothing_else_is() {
        let spec = lab(2, Clock::Lockstep);
        let members = spec.members();
        let mut want = vec![Member::Plant(0), Member::Plant(1), Member::Coordinator];
        want.extend((1..=5).map(Member::Vehicle));
        assert_eq!(members, want);
        for m in &members {
            assert!(spec.check_member(*m).is_ok(), "{m}");
        }
        assert_eq!(
            spec.check_member(Member::Plant(2)),
            Err(NotInRun::NoSuchPlant {
                plant: 2,
                plants: 2
            })
        );
        let e = spec.check_member(Member::Vehicle(6)).unwrap_err();
        assert_eq!(e.code(), "not-a-member");
        assert_eq!(
            e.to_string(),
            "vehicle 6: scenario lab-5-robots has vehicles 1..=5"
        );
        let e = spec.cast(Member::Vehicle(6), None).err().unwrap();
        assert_eq!(e, spec.check_member(Member::Vehicle(6)).unwrap_err());
    }

    #[test]
    fn a_run_refuses_no_plant_and_plants_its_scenario_cannot_split() {
        let s = mergebed_common::testing::lab5();
        let over = |s: &Scenario, mode, plants| {
            RunSpec::builder(s.clone(), mode, Clock::Sim)
                .plants(plants)
                .build()
        };
        assert!(over(&s, Mode::Event, 0).is_err());
        let safe = s
            .with_overrides(&["arrivals.insertion=when-safe".into()])
            .unwrap();
        let e = over(&safe, Mode::Time, 2).unwrap_err();
        assert_eq!(
            (e.code(), e.field.as_str()),
            ("scenario-unsupported", "arrivals.insertion")
        );
        assert!(over(&safe, Mode::Time, 1).is_ok());
    }

    #[test]
    fn plants_own_round_robin_unless_told_or_the_run_fixes_owners() {
        let spec = lab(2, Clock::Lockstep);
        let ids = |p, given: Option<&[VehicleId]>| -> Result<Vec<VehicleId>, NotInRun> {
            Ok(spec
                .plant_vehicles(p, given)?
                .iter()
                .map(|a| a.vehicle)
                .collect())
        };
        for p in 0..2 {
            let round_robin: Vec<VehicleId> = arrivals::owned_by(&spec.schedule, p, 2)
                .iter()
                .map(|a| a.vehicle)
                .collect();
            assert_eq!(ids(p, None).unwrap(), round_robin);
        }
        // Every vehicle is some plant's, and only one's.
        let all: BTreeSet<VehicleId> = (0..2).flat_map(|p| ids(p, None).unwrap()).collect();
        assert_eq!(all.len(), 5);
        assert_eq!(ids(1, Some(&[4, 2])).unwrap(), vec![2, 4]);
        assert_eq!(
            ids(1, Some(&[2, 9])),
            Err(NotInRun::NoSuchVehicle {
                vehicle: 9,
                scenario: "lab-5-robots".into(),
                count: 5
            })
        );

        let owners: BTreeMap<VehicleId, PlantId> = [(1, 1), (2, 1), (3, 0), (4, 1), (5, 0)]
            .into_iter()
            .collect();
        let fixed = lab(2, Clock::Lockstep)
            .to_builder()
            .owners(Some(owners.clone()))
            .build()
            .unwrap();
        let ids = |p, given: Option<&[VehicleId]>| -> Result<Vec<VehicleId>, NotInRun> {
            Ok(fixed
                .plant_vehicles(p, given)?
                .iter()
                .map(|a| a.vehicle)
                .collect())
        };
        assert_eq!(ids(0, None).unwrap(), vec![3, 5]);
        assert_eq!(ids(1, None).unwrap(), vec![1, 2, 4]);
        assert_eq!(ids(1, Some(&[4, 1, 2])).unwrap(), vec![1, 2, 4]);
        assert_eq!(
            ids(0, Some(&[3])),
            Err(NotInRun::NotItsVehicles {
                plant: 0,
                would: vec![3],
                granted: vec![3, 5]
            })
        );
    }

    #[test]
    fn fixed_owners_must_give_every_vehicle_to_a_plant_of_the_run() {
        let spec = lab(2, Clock::Lockstep);
        let with = |owners: &[(VehicleId, PlantId)]| {
            spec.to_builder()
                .owners(Some(owners.iter().copied().collect()))
                .build()
        };
        assert!(with(&[(1, 0), (2, 1), (3, 0), (4, 1), (5, 0)]).is_ok());
        for bad in [
            vec![(1, 0), (2, 1), (3, 0), (4, 1)],
            vec![(1, 0), (2, 1), (3, 0), (4, 1), (5, 0), (6, 1)],
            vec![(1, 0), (2, 1), (3, 0), (4, 1), (5, 2)],
        ] {
            let e = with(&bad).unwrap_err();
            assert_eq!(e.code(), "scenario-unsupported", "{bad:?}: {e}");
        }
    }

    #[test]
    fn members_join_as_their_role_needs() {
        for clock in [Clock::Lockstep, Clock::Realtime] {
            let spec = lab(1, clock);
            let plant = spec.joining(Member::Plant(0));
            assert!(plant.wait_for_everyone && plant.watch_peers);
            assert_eq!(plant.ticks, clock == Clock::Realtime);
            let c = spec.joining(Member::Coordinator);
            assert!(c.watch_peers && !c.wait_for_everyone && !c.ticks);
            let v = spec.joining(Member::Vehicle(1));
            assert!(!v.watch_peers && !v.wait_for_everyone && !v.ticks);
        }
    }

    #[test]
    fn a_cast_subscribes_to_its_own_keys() {
        let spec = lab(2, Clock::Lockstep);
        let keys = Keys::new("t");
        let p = spec.cast(Member::Plant(1), None).unwrap();
        let owned = p.vehicles.clone().unwrap();
        assert!(matches!(p.role, AnyRole::Plant(_)));
        assert_eq!(p.inputs(&keys), keys.plant_inputs(&owned));
        let v = spec.cast(Member::Vehicle(3), None).unwrap();
        assert!(matches!(v.role, AnyRole::Vehicle(_)) && v.vehicles.is_none());
        assert_eq!(v.inputs(&keys), keys.vehicle_inputs(3));
        let c = spec.cast(Member::Coordinator, None).unwrap();
        assert!(matches!(c.role, AnyRole::Coordinator(_)));
        assert_eq!(c.inputs(&keys), keys.coordinator_inputs());
    }
}
