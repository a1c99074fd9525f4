//! The scenario schema (TOML) and its validation.
//!
//! A scenario fixes everything a run depends on: the road, the safety and vehicle limits, the
//! controller gains, sensing, noise, event bounds and the arrivals. Unknown fields are refused so
//! that a typo never silently falls back to a default.
//!
//! Two types keep "validated" a fact the compiler checks: [`ScenarioSpec`] is the file as
//! written, and [`ScenarioSpec::validate`] (which names the field and the fix for every
//! impossible value) is the only way to a [`Scenario`], the type the model, the roles and the
//! drivers accept. A `Scenario` cannot be changed in place: [`Scenario::with_overrides`] makes a
//! new one and validates it again.

use mergebed_protocol::keys::Channel;
use mergebed_protocol::{Road, VehicleId};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::ops::Deref;

/// How the event-triggered QP takes its worst cases over the box (docs/model.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Minima {
    /// The paper's form: min of L_f b and min of gamma(b) taken separately.
    #[serde(rename = "component-wise")]
    ComponentWise,
    /// The paper's Remark: the min of L_f b + gamma(b) taken together (never more conservative).
    #[serde(rename = "joint")]
    Joint,
}

/// A pair of bounds on position and speed (event box half-widths, noise bounds).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct XV {
    /// Position component, m.
    pub x: f64,
    /// Speed component, m/s.
    pub v: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoadSpec {
    /// Length L of each road's control zone, origin to merging point, m.
    pub length: f64,
    /// How far past the merging point a simulated body is still carried before it is retired, m.
    /// Defaults to the zone length.
    #[serde(default)]
    pub exit_length: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetySpec {
    /// Reaction time phi, s.
    pub phi: f64,
    /// Minimum safe distance delta, m.
    pub delta: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsSpec {
    pub u_min: f64,
    pub u_max: f64,
    pub v_min: f64,
    pub v_max: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlSpec {
    /// Weight of travel time against energy, in [0, 1). Give this or `beta`.
    #[serde(default)]
    pub alpha: Option<f64>,
    /// The travel-time weight itself (beta >= 0). Give this or `alpha`.
    #[serde(default)]
    pub beta: Option<f64>,
    /// Class-K gains k1..k4 of the four CBF rows.
    pub k: [f64; 4],
    /// Weight lambda of the CLF slack in the QP cost.
    pub lambda: f64,
    /// CLF rate c3 (not given in the paper; the authors' code uses 10).
    pub c3: f64,
    /// Time-driven QP period Delta, s.
    pub delta_t: f64,
    /// Worst-case style of the event-triggered QP.
    pub minima: Minima,
    /// The QP solver: `exact` (closed form, the default) or `clarabel` (the interior-point
    /// reference).
    #[serde(default)]
    pub solver: QpBackend,
    /// Also solve every QP with the other solver and count where the two disagree (the
    /// report's `qp_verify`; `--verify-qp`).
    #[serde(default)]
    pub verify_qp: bool,
    /// Which rear-end and merging CBFs the QP enforces: the paper's, or the braking-aware ones
    /// whose safe sets stay invariant under u = u_min (docs/model.md, "Braking-aware rows").
    #[serde(default)]
    pub rows: CbfRows,
    /// The vehicles' controller (`--controller`): `ocbf`, the paper's (event-triggered or
    /// time-driven by the mode), or `full-throttle`, always u_max (deliberately unsafe: what
    /// the shield is tested on). Written out only when not the default.
    #[serde(default, skip_serializing_if = "ControllerKind::is_default")]
    pub kind: ControllerKind,
    /// Pass every command through the braking-aware rows before it reaches the plant (the
    /// closest control that keeps them; common/src/shield.rs). Unset: off, except in a run with
    /// robots (`run --robots`), where it is on unless the scenario says `shield = false`.
    /// Written out only when given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shield: Option<bool>,
    /// `kind = "external"`: how long a vehicle waits for its controller's replies. Written out
    /// only when given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub external: Option<ExternalSpec>,
    /// `kind = "idm"`: the intelligent driver model's parameters, each optional (defaults in
    /// `Model::idm`). Written out only when given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub idm: Option<IdmSpec>,
}

/// `[control.idm]` (vehicle/src/idm.rs has the model and the sources of the defaults).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IdmSpec {
    /// Desired speed v0, m/s (default limits.v_max).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub v0: Option<f64>,
    /// Time headway T, s (default safety.phi).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t_headway: Option<f64>,
    /// Standstill distance s0, m (default safety.delta, or 2 m when that is 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub s0: Option<f64>,
    /// Maximum acceleration a and comfortable deceleration b, m/s^2 (defaults 0.73 and 1.67).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub a: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub b: Option<f64>,
    /// Acceleration exponent delta (default 4).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exponent: Option<f64>,
    /// How far the sensor sees, m (default road.length).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range: Option<f64>,
}

/// `[control.external]`: the waits of a vehicle whose controller answers over Zenoh
/// (PROTOCOL.md, "External controllers").
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExternalSpec {
    /// Lockstep: how long a vehicle waits for a reply before its controller counts as lost (the
    /// run waits with it, so that it stays deterministic), s.
    #[serde(default = "ExternalSpec::default_timeout_s")]
    pub timeout_s: f64,
    /// Realtime: a reply later than this is late (counted; the vehicle holds its control), s.
    /// Default: control.delta_t.
    #[serde(default)]
    pub deadline_s: Option<f64>,
}

impl ExternalSpec {
    pub const DEFAULT_TIMEOUT_S: f64 = 10.0;

    fn default_timeout_s() -> f64 {
        ExternalSpec::DEFAULT_TIMEOUT_S
    }
}

/// Which controller drives the vehicles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ControllerKind {
    /// The paper's OCBF: event-triggered or time-driven by the run's mode.
    #[default]
    Ocbf,
    /// Always u_max, reporting every Delta: a deliberately unsafe controller, for the shield.
    FullThrottle,
    /// An outside process decides, one Zenoh query per decision (PROTOCOL.md, "External
    /// controllers"; `python/` holds a package to write one in).
    External,
    /// The intelligent driver model on the vehicle's own sensor (a gap and a speed, no V2I):
    /// a human-like baseline (vehicle/src/idm.rs).
    Idm,
}

impl ControllerKind {
    /// The name a scenario file gives it.
    pub fn name(self) -> &'static str {
        match self {
            ControllerKind::Ocbf => "ocbf",
            ControllerKind::FullThrottle => "full-throttle",
            ControllerKind::External => "external",
            ControllerKind::Idm => "idm",
        }
    }

    /// It drives on its own sensor instead of V2I (`idm`): the one rule for what follows from
    /// that. Its plant sends it a reading with every measurement (so one plant must hold every
    /// body), its lockstep decision waits for that reading, and it is sent no neighbour reports,
    /// so the shield (which guards against the reported neighbours) cannot guard it.
    pub fn senses(self) -> bool {
        self == ControllerKind::Idm
    }

    fn is_default(&self) -> bool {
        *self == ControllerKind::Ocbf
    }
}

/// The rear-end and merging CBFs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CbfRows {
    /// b1 and b2 as the paper writes them.
    #[default]
    Paper,
    /// b1 and b2 at their worst along the emergency trajectory (both vehicles braking at
    /// u_min): the QP is feasible wherever the state is in the safe set.
    BrakingAware,
}

impl CbfRows {
    /// The name a scenario file gives it.
    pub fn name(self) -> &'static str {
        match self {
            CbfRows::Paper => "paper",
            CbfRows::BrakingAware => "braking-aware",
        }
    }
}

/// Which solver the vehicles' QPs go to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum QpBackend {
    /// `qp::solve_exact`: every row but the CLF bounds u alone, so the QP has a closed form.
    #[default]
    Exact,
    /// clarabel, the interior-point solver (`qp::QpSolver`).
    Clarabel,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensingSpec {
    /// Localization rate, Hz.
    pub rate_hz: f64,
    /// Bounds of the uniform measurement noise, |w| <= noise componentwise.
    pub noise: XV,
}

/// How the simulated plant applies commands.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSpec {
    /// Period of the robot's motion loop, s (the paper's DeltaT): a new command takes effect at
    /// the next multiple of it. Absent: commands take effect at once.
    #[serde(default)]
    pub actuation_period: Option<f64>,
    /// Time constant of the robot's drive, s: the acceleration actually applied follows the
    /// command as a first-order lag (updated every tick). Absent: the command is applied exactly.
    #[serde(default)]
    pub tracking_lag: Option<f64>,
    /// What the body of a vehicle whose process was lost does from then on (its robot's
    /// watchdog). Default `hold-speed`.
    #[serde(default)]
    pub lost_fallback: LostFallback,
}

/// The watchdog of a body whose vehicle process was lost before it crossed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LostFallback {
    /// u = 0: the body keeps the speed it had. What the lab's robots do when commands stop:
    /// their velocity loop (v* += u DeltaT) keeps its last set-point. The body drives through
    /// the zone and does not hold up the vehicles behind it.
    #[default]
    HoldSpeed,
    /// The body keeps applying its last command (a braking command stops it in the zone, and
    /// the vehicles behind it with it: the run then ends as `stalled`).
    HoldCommand,
    /// u = u_min until it stands still (a robot that stops when its link is gone).
    Brake,
}

impl LostFallback {
    /// The name a scenario file uses.
    pub fn name(self) -> &'static str {
        match self {
            LostFallback::HoldSpeed => "hold-speed",
            LostFallback::HoldCommand => "hold-command",
            LostFallback::Brake => "brake",
        }
    }

    /// The control a body without its decider gets (`None`: its last command stays), for a
    /// vehicle process lost (the plant's watchdog) or an external controller lost (the vehicle).
    pub fn command(self, u_min: f64) -> Option<f64> {
        match self {
            LostFallback::HoldSpeed => Some(0.0),
            LostFallback::HoldCommand => None,
            LostFallback::Brake => Some(u_min),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EventSpec {
    /// Event box half-widths s = (s_x, s_v).
    pub s: XV,
    /// When a neighbour's new report makes a follower re-solve (docs/model.md, "Cascade-free
    /// triggering"). Default `guarded`.
    #[serde(default)]
    pub cascade: Cascade,
    /// `guarded` only: how far below a neighbour's announced box a follower guards, so that a
    /// neighbour's small drifts need no re-solve. Default x = the noise bound, v = s.v.
    #[serde(default)]
    pub guard_margin: Option<XV>,
}

/// Which neighbour reports trigger a follower's re-solve.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Cascade {
    /// The paper's rule: every new report of the leader or the merge neighbour is an event.
    Paper,
    /// A report is an event only when the box the neighbour announces is not inside the region
    /// the follower's current QP already guards.
    #[default]
    Guarded,
}

/// One explicitly listed arrival.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArrivalSpec {
    pub road: Road,
    /// Arrival time at the road's origin, s.
    pub t: f64,
    /// Speed at arrival, m/s.
    pub v0: f64,
}

/// Random arrivals: on each road the gap between two arrivals is `min_headway` plus an exponential
/// with the road's rate (a shifted Poisson stream; the shift keeps entries physically possible).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoissonSpec {
    /// Arrival rate on the main road, vehicles/s.
    pub rate_main: f64,
    /// Arrival rate on the merging road, vehicles/s.
    pub rate_merge: f64,
    /// Minimum time between two arrivals on the same road, s.
    #[serde(default)]
    pub min_headway: f64,
    /// Total number of vehicles (both roads). Give this or `horizon`.
    #[serde(default)]
    pub count: Option<usize>,
    /// Keep every arrival before this time, s. Give this or `count`.
    #[serde(default)]
    pub horizon: Option<f64>,
    /// Arrival speeds are uniform in [v0[0], v0[1]].
    pub v0: [f64; 2],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArrivalsSpec {
    #[serde(default)]
    pub poisson: Option<PoissonSpec>,
    #[serde(default)]
    pub explicit: Option<Vec<ArrivalSpec>>,
    /// What the plant does with a scheduled entry that is not viable (see `insertion`).
    #[serde(default)]
    pub insertion: Insertion,
}

/// How scheduled arrivals enter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Insertion {
    /// Every vehicle enters at its scheduled time, safe or not (the paper's setting).
    #[default]
    #[serde(rename = "as-scheduled")]
    AsScheduled,
    /// A vehicle whose entry is not viable waits at the origin (its road's later arrivals wait
    /// behind it) until it is; one plant must own every vehicle.
    #[serde(rename = "when-safe")]
    WhenSafe,
}

/// The whole scenario file, as written (not yet validated: see [`Scenario`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioSpec {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Seed of every random source of the run (arrivals, noise).
    pub seed: u64,
    pub road: RoadSpec,
    pub safety: SafetySpec,
    pub limits: LimitsSpec,
    pub control: ControlSpec,
    pub sensing: SensingSpec,
    pub event: EventSpec,
    #[serde(default)]
    pub plant: PlantSpec,
    pub arrivals: ArrivalsSpec,
    #[serde(default)]
    pub network: NetworkSpec,
}

/// The network between the processes of a run: the Zenoh lease, and the emulated faults
/// (`common/src/network.rs`) that every clock applies the same way, `sim` included.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetworkSpec {
    /// Zenoh link lease, s: a process (or a host) that goes silent this long is cut off, its
    /// liveliness token goes away, and the run treats it as lost (docs/architecture.md). A
    /// killed process is seen at once (its connection closes); a frozen one, or one behind a
    /// cut link, only after the lease. Default 1 s.
    #[serde(default = "default_lease")]
    pub lease_s: f64,
    /// Seed of the fault draws; default: derived from the scenario's `seed`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Loss probability of each V2I message (state, neighbour, index), unless `channels` says
    /// otherwise for a channel. Default 0.
    #[serde(default)]
    pub loss: f64,
    /// Fixed delay of each V2I message, s (rounded to the tick grid). Default 0.
    #[serde(default)]
    pub delay_s: f64,
    /// Extra V2I delay drawn uniformly from [0, jitter_s] per message, s. Default 0.
    #[serde(default)]
    pub jitter_s: f64,
    /// Per-channel settings; the only way to fault `measurement` (plant -> vehicle) and
    /// `command` (vehicle -> plant).
    #[serde(default, skip_serializing_if = "ChannelsSpec::is_empty")]
    pub channels: ChannelsSpec,
    /// Scheduled cuts between vehicles and the rest of the run.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub partitions: Vec<PartitionSpec>,
    /// Event-triggered: the coordinator reports from localization for a vehicle whose report
    /// should have come and did not (lost or late), so that followers never guard a box the
    /// vehicle has left for longer than a sensing period. Default true; false shows what the
    /// paper's scheme does on a lossy network without it.
    #[serde(default = "yes")]
    pub fill_in: bool,
}

fn yes() -> bool {
    true
}

/// Faults of one channel (each unset field takes the `[network]` default for V2I channels, 0
/// for the others).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChannelFaultSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delay_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub jitter_s: Option<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChannelsSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub measurement: Option<ChannelFaultSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<ChannelFaultSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<ChannelFaultSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub neighbour: Option<ChannelFaultSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub index: Option<ChannelFaultSpec>,
}

impl ChannelsSpec {
    pub fn is_empty(&self) -> bool {
        *self == ChannelsSpec::default()
    }

    pub fn get(&self, channel: Channel) -> Option<&ChannelFaultSpec> {
        match channel {
            Channel::Measurement => self.measurement.as_ref(),
            Channel::Command => self.command.as_ref(),
            Channel::State => self.state.as_ref(),
            Channel::Neighbour => self.neighbour.as_ref(),
            Channel::Index => self.index.as_ref(),
            Channel::Sync | Channel::Control | Channel::Sensor => None,
        }
    }
}

/// Messages of `channels` from or for `vehicles` are lost while their instant is in
/// `[from_s, to_s)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PartitionSpec {
    pub vehicles: Vec<VehicleId>,
    pub from_s: f64,
    pub to_s: f64,
    /// Channel names; default the V2I ones: state, neighbour, index (the vehicle still has its
    /// localization and its drive).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub channels: Option<Vec<String>>,
}

impl PartitionSpec {
    /// The channels it cuts (names checked by validation).
    pub fn channels(&self) -> Vec<Channel> {
        match &self.channels {
            None => crate::network::V2I.to_vec(),
            Some(names) => names.iter().filter_map(|n| channel_named(n)).collect(),
        }
    }
}

fn channel_named(name: &str) -> Option<Channel> {
    crate::network::FAULTABLE
        .into_iter()
        .find(|c| c.name() == name)
}

fn default_lease() -> f64 {
    1.0
}

impl Default for NetworkSpec {
    fn default() -> Self {
        NetworkSpec {
            lease_s: default_lease(),
            seed: None,
            loss: 0.0,
            delay_s: 0.0,
            jitter_s: 0.0,
            channels: ChannelsSpec::default(),
            partitions: Vec::new(),
            fill_in: true,
        }
    }
}

impl NetworkSpec {
    fn validate(&self) -> Result<(), ScenarioError> {
        let lease = self.lease_s;
        if !(0.1..=600.0).contains(&lease) {
            return Err(err(
                "network.lease_s",
                format!("must be between 0.1 and 600 s, got {lease}"),
            ));
        }
        let check = |field: String, loss: Option<f64>, delay: Option<f64>, jitter: Option<f64>| {
            if let Some(p) = loss {
                if !(0.0..=1.0).contains(&p) {
                    return Err(err(
                        &format!("{field}loss"),
                        format!("is a probability, between 0 and 1, got {p}"),
                    ));
                }
            }
            for (name, d) in [("delay_s", delay), ("jitter_s", jitter)] {
                if let Some(d) = d {
                    if !(0.0..=60.0).contains(&d) {
                        return Err(err(
                            &format!("{field}{name}"),
                            format!("must be between 0 and 60 s, got {d}"),
                        ));
                    }
                }
            }
            Ok(())
        };
        check(
            "network.".into(),
            Some(self.loss),
            Some(self.delay_s),
            Some(self.jitter_s),
        )?;
        for channel in crate::network::FAULTABLE {
            if let Some(c) = self.channels.get(channel) {
                check(
                    format!("network.channels.{}.", channel.name()),
                    c.loss,
                    c.delay_s,
                    c.jitter_s,
                )?;
            }
        }
        for (i, p) in self.partitions.iter().enumerate() {
            let field = format!("network.partitions[{i}]");
            if p.vehicles.is_empty() {
                return Err(err(&field, "lists no vehicles: give vehicles = [1, 2]"));
            }
            if !(p.from_s >= 0.0 && p.to_s > p.from_s) {
                return Err(err(
                    &field,
                    format!(
                        "needs 0 <= from_s < to_s, got from_s = {} and to_s = {}",
                        p.from_s, p.to_s
                    ),
                ));
            }
            if let Some(bad) = p
                .channels
                .iter()
                .flatten()
                .find(|n| channel_named(n).is_none())
            {
                return Err(err(
                    &format!("{field}.channels"),
                    format!(
                        "unknown channel \"{bad}\": one of measurement, command, state, neighbour, index"
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// A scenario error: its kind, where it is, what is wrong, and how to fix it.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioError {
    pub kind: ScenarioErrorKind,
    /// Dotted path of the field, e.g. `limits.u_min` (empty when the file does not parse at all).
    pub field: String,
    pub message: String,
}

/// What kind of wrong a [`ScenarioError`] is, for a program to branch on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScenarioErrorKind {
    /// The text is no scenario: TOML syntax, an unknown field, a wrong type.
    Unreadable,
    /// A field's value is out of its range, or fields contradict each other (an override
    /// included: it is validated with the whole scenario).
    Invalid,
    /// A valid scenario that cannot run this way: its controller in this mode or clock, or over
    /// this many plants.
    Unsupported,
}

impl ScenarioError {
    /// A valid scenario that cannot run this way (see [`ScenarioErrorKind::Unsupported`]).
    pub fn unsupported(field: &str, message: impl Into<String>) -> ScenarioError {
        ScenarioError {
            kind: ScenarioErrorKind::Unsupported,
            ..err(field, message)
        }
    }

    /// `scenario-unreadable`, `scenario-invalid` or `scenario-unsupported`.
    pub fn code(&self) -> &'static str {
        match self.kind {
            ScenarioErrorKind::Unreadable => "scenario-unreadable",
            ScenarioErrorKind::Invalid => "scenario-invalid",
            ScenarioErrorKind::Unsupported => "scenario-unsupported",
        }
    }
}

impl fmt::Display for ScenarioError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.field.is_empty() {
            write!(f, "{}", self.message)
        } else {
            write!(f, "field `{}`: {}", self.field, self.message)
        }
    }
}

impl std::error::Error for ScenarioError {}

fn err(field: &str, message: impl Into<String>) -> ScenarioError {
    ScenarioError {
        kind: ScenarioErrorKind::Invalid,
        field: field.to_string(),
        message: message.into(),
    }
}

fn finite(field: &str, value: f64) -> Result<(), ScenarioError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(err(field, format!("must be a finite number, got {value}")))
    }
}

fn positive(field: &str, value: f64) -> Result<(), ScenarioError> {
    finite(field, value)?;
    if value > 0.0 {
        Ok(())
    } else {
        Err(err(field, format!("must be > 0, got {value}")))
    }
}

fn non_negative(field: &str, value: f64) -> Result<(), ScenarioError> {
    finite(field, value)?;
    if value >= 0.0 {
        Ok(())
    } else {
        Err(err(field, format!("must be >= 0, got {value}")))
    }
}

/// A scenario that passed [`ScenarioSpec::validate`]: read it through `Deref`, change it only
/// through [`Scenario::with_overrides`]. It serializes as the spec, and deserializing one
/// validates it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "ScenarioSpec", into = "ScenarioSpec")]
pub struct Scenario(ScenarioSpec);

impl Deref for Scenario {
    type Target = ScenarioSpec;
    fn deref(&self) -> &ScenarioSpec {
        &self.0
    }
}

impl From<Scenario> for ScenarioSpec {
    fn from(s: Scenario) -> ScenarioSpec {
        s.0
    }
}

impl TryFrom<ScenarioSpec> for Scenario {
    type Error = ScenarioError;
    fn try_from(spec: ScenarioSpec) -> Result<Scenario, ScenarioError> {
        spec.validate()
    }
}

impl Scenario {
    /// Parses TOML text; refuses unknown fields and wrong types, then validates.
    pub fn from_toml(text: &str) -> Result<Scenario, ScenarioError> {
        let spec: ScenarioSpec = toml::from_str(text).map_err(|e| {
            let message = e.message().to_string();
            let field = toml_error_field(text, &e);
            ScenarioError {
                kind: ScenarioErrorKind::Unreadable,
                field,
                message,
            }
        })?;
        spec.validate()
    }

    /// Serializes the (effective) scenario back to TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string(&self.0).expect("a scenario always serializes")
    }

    /// The spec, to build a variant from (it must be validated again to be used).
    pub fn spec(&self) -> &ScenarioSpec {
        &self.0
    }

    /// Applies `KEY=VALUE` overrides (`control.alpha=0.4`, `seed=3`, ...). The value is parsed as a
    /// TOML value; the result is validated as a whole, so an override can never leave a broken
    /// scenario behind.
    pub fn with_overrides(&self, overrides: &[String]) -> Result<Scenario, ScenarioError> {
        if overrides.is_empty() {
            return Ok(self.clone());
        }
        let mut doc: toml::Table =
            toml::from_str(&self.to_toml()).expect("a serialized scenario parses");
        for item in overrides {
            let (key, value) = item.split_once('=').ok_or_else(|| {
                err(
                    item,
                    "an override is KEY=VALUE, e.g. --set control.alpha=0.4",
                )
            })?;
            let key = key.trim();
            let value: toml::Value = parse_toml_value(value.trim())
                .map_err(|m| err(key, format!("cannot parse value `{value}`: {m}")))?;
            set_path(&mut doc, key, value)?;
        }
        let text = toml::to_string(&doc).expect("a table serializes");
        Scenario::from_toml(&text)
    }

    /// Checks that the scenario can run with `plants` plant processes.
    pub fn check_plants(&self, plants: u32) -> Result<(), ScenarioError> {
        if plants == 0 {
            return Err(ScenarioError::unsupported(
                "",
                "plants must be at least 1 (a run needs a plant)",
            ));
        }
        if plants > 1 && self.control.kind.senses() {
            return Err(ScenarioError::unsupported(
                "control.kind",
                format!(
                    "\"idm\" senses the bodies around a vehicle through the plant, which needs one plant that holds every body (the run has {plants})"
                ),
            ));
        }
        if plants > 1 && self.arrivals.insertion == Insertion::WhenSafe {
            return Err(ScenarioError::unsupported(
                "arrivals.insertion",
                format!(
                    "\"when-safe\" needs one plant that sees every body (the run has {plants}): use \"as-scheduled\" or one plant"
                ),
            ));
        }
        Ok(())
    }

    /// Refuses a controller that cannot run in `mode`. Full throttle decides on the Delta grid,
    /// and an event-triggered lockstep run stops only at sensing instants: it would decide at
    /// a fraction of its instants, and differently in realtime.
    pub fn check_mode(&self, mode: mergebed_protocol::Mode) -> Result<(), ScenarioError> {
        let kind = self.control.kind;
        if matches!(kind, ControllerKind::FullThrottle | ControllerKind::Idm)
            && mode == mergebed_protocol::Mode::Event
        {
            return Err(ScenarioError::unsupported(
                "control.kind",
                format!(
                    "\"{}\" decides on the Delta grid: run it with --mode time",
                    kind.name()
                ),
            ));
        }
        Ok(())
    }

    /// Refuses a controller that cannot run on `clock`: an external controller answers over
    /// Zenoh, which `sim` and `compare` (every role in one process, no session) do not open.
    pub fn check_clock(&self, clock: mergebed_protocol::Clock) -> Result<(), ScenarioError> {
        if self.control.kind == ControllerKind::External && clock == mergebed_protocol::Clock::Sim {
            return Err(ScenarioError::unsupported(
                "control.kind",
                "\"external\" answers over Zenoh: run it with `mergebed run` (sim and compare \
                 keep every role in one process, with no Zenoh session)"
                    .to_string(),
            ));
        }
        Ok(())
    }

    /// A stable hash of the effective scenario (hex SHA-256 of its canonical TOML).
    pub fn hash(&self) -> String {
        use sha2::{Digest, Sha256};
        let digest = Sha256::digest(self.to_toml().as_bytes());
        digest.iter().map(|b| format!("{b:02x}")).collect()
    }
}

impl ScenarioSpec {
    /// The travel-time weight beta, from `beta` or from `alpha` (docs/model.md).
    pub fn beta(&self) -> f64 {
        match (self.control.beta, self.control.alpha) {
            (Some(beta), _) => beta,
            (None, Some(alpha)) => {
                let umax2 = self.limits.u_max.powi(2).max(self.limits.u_min.powi(2));
                alpha * umax2 / (2.0 * (1.0 - alpha))
            }
            (None, None) => unreachable!("validate() requires alpha or beta"),
        }
    }

    /// The alpha that corresponds to this scenario's beta (for reports and tables).
    pub fn alpha(&self) -> f64 {
        match self.control.alpha {
            Some(alpha) => alpha,
            None => {
                let umax2 = self.limits.u_max.powi(2).max(self.limits.u_min.powi(2));
                let beta = self.beta();
                beta / (beta + umax2 / 2.0)
            }
        }
    }

    /// Checks every value against what the model can run; names the field and the fix.
    pub fn validate(self) -> Result<Scenario, ScenarioError> {
        self.check()?;
        Ok(Scenario(self))
    }

    fn check(&self) -> Result<(), ScenarioError> {
        // The name becomes part of run folders' and run ids' names: never a path.
        mergebed_protocol::names::check(
            "the name",
            &self.name,
            mergebed_protocol::names::SCENARIO_MAX,
        )
        .map_err(|e| err("name", e))?;
        positive("road.length", self.road.length)?;
        if let Some(exit) = self.road.exit_length {
            non_negative("road.exit_length", exit)?;
        }
        positive("safety.phi", self.safety.phi)?;
        non_negative("safety.delta", self.safety.delta)?;

        let l = &self.limits;
        finite("limits.u_min", l.u_min)?;
        finite("limits.u_max", l.u_max)?;
        if l.u_min >= 0.0 {
            return Err(err(
                "limits.u_min",
                format!(
                    "must be < 0 (a vehicle must be able to brake), got {}",
                    l.u_min
                ),
            ));
        }
        if l.u_max <= 0.0 {
            return Err(err("limits.u_max", format!("must be > 0, got {}", l.u_max)));
        }
        non_negative("limits.v_min", l.v_min)?;
        finite("limits.v_max", l.v_max)?;
        if l.v_max <= l.v_min {
            return Err(err(
                "limits.v_max",
                format!(
                    "must be greater than limits.v_min ({}), got {}",
                    l.v_min, l.v_max
                ),
            ));
        }

        let c = &self.control;
        match (c.alpha, c.beta) {
            (Some(_), Some(_)) => {
                return Err(err(
                    "control.beta",
                    "give control.alpha or control.beta, not both",
                ))
            }
            (None, None) => {
                return Err(err(
                    "control.alpha",
                    "missing: give control.alpha in [0, 1) (or control.beta >= 0)",
                ))
            }
            (Some(alpha), None) => {
                finite("control.alpha", alpha)?;
                if !(0.0..1.0).contains(&alpha) {
                    return Err(err(
                        "control.alpha",
                        format!("must be in [0, 1), got {alpha}"),
                    ));
                }
            }
            (None, Some(beta)) => non_negative("control.beta", beta)?,
        }
        for (q, k) in c.k.iter().enumerate() {
            positive(&format!("control.k[{q}] (k{})", q + 1), *k)?;
        }
        positive("control.lambda", c.lambda)?;
        positive("control.c3", c.c3)?;
        positive("control.delta_t", c.delta_t)?;
        if let Some(e) = &c.external {
            if !(e.timeout_s.is_finite() && (0.001..=3600.0).contains(&e.timeout_s)) {
                return Err(err(
                    "control.external.timeout_s",
                    format!("must be between 0.001 and 3600 s, got {}", e.timeout_s),
                ));
            }
            if let Some(d) = e.deadline_s {
                if !(d.is_finite() && (0.0001..=60.0).contains(&d)) {
                    return Err(err(
                        "control.external.deadline_s",
                        format!("must be between 0.0001 and 60 s, got {d}"),
                    ));
                }
            }
        }
        if c.kind.senses() && c.shield == Some(true) {
            return Err(err(
                "control.shield",
                "the shield guards the neighbours whose V2I reports the vehicle holds, and an \"idm\" vehicle is sent none (it has a sensor, not V2I): its shield would brake for ever".to_string(),
            ));
        }
        if let Some(i) = &c.idm {
            for (name, value) in [
                ("v0", i.v0),
                ("t_headway", i.t_headway),
                ("s0", i.s0),
                ("a", i.a),
                ("b", i.b),
                ("exponent", i.exponent),
                ("range", i.range),
            ] {
                if let Some(v) = value {
                    positive(&format!("control.idm.{name}"), v)?;
                }
            }
        }
        if c.rows == CbfRows::BrakingAware && l.v_min != 0.0 {
            return Err(err(
                "control.rows",
                format!(
                    "\"braking-aware\" needs limits.v_min = 0 (its rows let a vehicle brake to a stop, which a speed floor forbids), got limits.v_min = {}",
                    l.v_min
                ),
            ));
        }

        positive("sensing.rate_hz", self.sensing.rate_hz)?;
        non_negative("sensing.noise.x", self.sensing.noise.x)?;
        non_negative("sensing.noise.v", self.sensing.noise.v)?;
        positive("event.s.x", self.event.s.x)?;
        positive("event.s.v", self.event.s.v)?;
        if self.event.s.x < self.sensing.noise.x {
            return Err(err(
                "event.s.x",
                format!(
                    "must be >= the noise bound sensing.noise.x ({}), got {}: a box smaller than the noise fires on noise alone",
                    self.sensing.noise.x, self.event.s.x
                ),
            ));
        }
        if let Some(g) = self.event.guard_margin {
            non_negative("event.guard_margin.x", g.x)?;
            non_negative("event.guard_margin.v", g.v)?;
            if self.event.cascade == Cascade::Paper {
                return Err(err(
                    "event.guard_margin",
                    "only applies with event.cascade = \"guarded\"",
                ));
            }
        }
        if self.event.s.v < self.sensing.noise.v {
            return Err(err(
                "event.s.v",
                format!(
                    "must be >= the noise bound sensing.noise.v ({}), got {}: a box smaller than the noise fires on noise alone",
                    self.sensing.noise.v, self.event.s.v
                ),
            ));
        }
        // The instant grid (see `Timebase`) must hold Delta as a whole number of ticks.
        let tb = mergebed_protocol::timebase::Timebase::new(self.sensing.rate_hz, c.delta_t)
            .map_err(|m| err("control.delta_t", m))?;
        if let Some(lag) = self.plant.tracking_lag {
            positive("plant.tracking_lag", lag)?;
        }
        self.network.validate()?;
        if let Some(period) = self.plant.actuation_period {
            positive("plant.actuation_period", period)?;
            tb.ticks_in(period).ok_or_else(|| {
                err(
                    "plant.actuation_period",
                    format!(
                        "must be a whole number of ticks of {} s (the grid of the sensing rate and Delta), got {period}",
                        tb.dt
                    ),
                )
            })?;
        }

        self.validate_arrivals()
    }

    fn validate_arrivals(&self) -> Result<(), ScenarioError> {
        let a = &self.arrivals;
        let (v_lo, v_hi) = (self.limits.v_min, self.limits.v_max);
        match (&a.poisson, &a.explicit) {
            (Some(_), Some(_)) => Err(err(
                "arrivals",
                "give either [arrivals.poisson] or arrivals.explicit, not both",
            )),
            (None, None) => Err(err(
                "arrivals",
                "missing: give [arrivals.poisson] or an arrivals.explicit list",
            )),
            (None, Some(list)) => {
                if list.is_empty() {
                    return Err(err("arrivals.explicit", "must list at least one arrival"));
                }
                for (n, item) in list.iter().enumerate() {
                    non_negative(&format!("arrivals.explicit[{n}].t"), item.t)?;
                    let f = format!("arrivals.explicit[{n}].v0");
                    finite(&f, item.v0)?;
                    if item.v0 < v_lo || item.v0 > v_hi {
                        return Err(err(
                            &f,
                            format!("must lie in [limits.v_min, limits.v_max] = [{v_lo}, {v_hi}], got {}", item.v0),
                        ));
                    }
                    if self.beta() == 0.0 && item.v0 == 0.0 {
                        return Err(err(&f, "with alpha = 0 a vehicle arriving at rest never reaches the merging point: raise v0 or alpha"));
                    }
                }
                Ok(())
            }
            (Some(p), None) => {
                non_negative("arrivals.poisson.rate_main", p.rate_main)?;
                non_negative("arrivals.poisson.rate_merge", p.rate_merge)?;
                if p.rate_main + p.rate_merge <= 0.0 {
                    return Err(err(
                        "arrivals.poisson.rate_main",
                        "at least one road needs a positive rate",
                    ));
                }
                non_negative("arrivals.poisson.min_headway", p.min_headway)?;
                match (p.count, p.horizon) {
                    (Some(_), Some(_)) => {
                        return Err(err(
                            "arrivals.poisson.horizon",
                            "give count or horizon, not both",
                        ))
                    }
                    (None, None) => {
                        return Err(err(
                            "arrivals.poisson.count",
                            "missing: give count (vehicles) or horizon (s)",
                        ))
                    }
                    (Some(0), None) => {
                        return Err(err("arrivals.poisson.count", "must be at least 1"))
                    }
                    (None, Some(h)) => positive("arrivals.poisson.horizon", h)?,
                    _ => {}
                }
                finite("arrivals.poisson.v0[0]", p.v0[0])?;
                finite("arrivals.poisson.v0[1]", p.v0[1])?;
                if p.v0[0] > p.v0[1] {
                    return Err(err(
                        "arrivals.poisson.v0",
                        format!("is [low, high]; got low {} > high {}", p.v0[0], p.v0[1]),
                    ));
                }
                if p.v0[0] < v_lo || p.v0[1] > v_hi {
                    return Err(err(
                        "arrivals.poisson.v0",
                        format!(
                            "must lie in [limits.v_min, limits.v_max] = [{v_lo}, {v_hi}], got [{}, {}]",
                            p.v0[0], p.v0[1]
                        ),
                    ));
                }
                if self.beta() == 0.0 && p.v0[0] == 0.0 {
                    return Err(err("arrivals.poisson.v0", "with alpha = 0 a vehicle arriving at rest never reaches the merging point: raise v0[0] or alpha"));
                }
                Ok(())
            }
        }
    }
}

/// The TOML parser reports a byte span; turn it into the dotted path of the offending key when it
/// can be recovered from the message (unknown field) or the line (wrong type).
fn toml_error_field(text: &str, e: &toml::de::Error) -> String {
    let Some(span) = e.span() else {
        return String::new();
    };
    // Section header in force at the error, plus the key on the error's line.
    let mut section = String::new();
    let mut offset = 0usize;
    let mut key = String::new();
    for line in text.split_inclusive('\n') {
        let trimmed = line.trim();
        let start = offset;
        offset += line.len();
        if start > span.start {
            break;
        }
        if trimmed.starts_with('[') {
            section = trimmed
                .trim_start_matches('[')
                .trim_end_matches(']')
                .trim()
                .to_string();
            key.clear();
        } else if let Some((k, _)) = trimmed.split_once('=') {
            key = k.trim().to_string();
        }
    }
    match (section.is_empty(), key.is_empty()) {
        (true, _) => key,
        (false, true) => section,
        (false, false) => format!("{section}.{key}"),
    }
}

fn parse_toml_value(text: &str) -> Result<toml::Value, String> {
    let doc: toml::Table = toml::from_str(&format!("v = {text}"))
        .or_else(|_| toml::from_str(&format!("v = \"{text}\"")))
        .map_err(|e| e.message().to_string())?;
    Ok(doc["v"].clone())
}

fn set_path(doc: &mut toml::Table, key: &str, value: toml::Value) -> Result<(), ScenarioError> {
    let parts: Vec<&str> = key.split('.').collect();
    let mut table = doc;
    for part in &parts[..parts.len() - 1] {
        let entry = table
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        table = entry
            .as_table_mut()
            .ok_or_else(|| err(key, format!("`{part}` is not a table")))?;
    }
    let last = parts[parts.len() - 1];
    // Setting alpha replaces a beta given in the file (and the other way round).
    match last {
        "alpha" => {
            table.remove("beta");
        }
        "beta" => {
            table.remove("alpha");
        }
        _ => {}
    }
    table.insert(last.to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) const LAB: &str = crate::testing::LAB5;

    #[test]
    fn lab_scenario_parses() {
        let s = Scenario::from_toml(LAB).unwrap();
        assert_eq!(s.road.length, 3.04);
        assert!((s.beta() - s.alpha() * 4.0 / (2.0 * (1.0 - s.alpha()))).abs() < 1e-12);
    }

    fn refuse(over: &str, field: &str) {
        let s = Scenario::from_toml(LAB).unwrap();
        let e = s.with_overrides(&[over.to_string()]).unwrap_err();
        assert_eq!(e.field, field, "{over}: {e}");
    }

    #[test]
    fn impossible_values_are_refused_with_the_field() {
        refuse("limits.u_min=0.5", "limits.u_min");
        refuse("limits.v_max=0.0", "limits.v_max");
        refuse("arrivals.explicit=[]", "arrivals.explicit");
        refuse("control.alpha=1.0", "control.alpha");
        refuse("control.alpha=-0.1", "control.alpha");
        refuse("event.s.x=0.001", "event.s.x");
        refuse("event.s.v=0.0001", "event.s.v");
        refuse("sensing.rate_hz=-3", "sensing.rate_hz");
        refuse("control.delta_t=0.0123457", "control.delta_t");
    }

    #[test]
    fn unknown_fields_and_wrong_types_are_refused() {
        let bad = LAB.replace("phi = 0.18", "phi = 0.18\nphy = 1.0");
        let e = Scenario::from_toml(&bad).unwrap_err();
        assert!(e.message.contains("phy"), "{e}");
        assert_eq!(e.field, "safety.phy");
        let bad = LAB.replace("phi = 0.18", "phi = \"fast\"");
        let e = Scenario::from_toml(&bad).unwrap_err();
        assert_eq!(e.field, "safety.phi", "{e}");
    }

    #[test]
    fn poisson_rates_must_not_be_negative() {
        let text = crate::testing::TABLE1_SPARSE;
        let s = Scenario::from_toml(text).unwrap();
        let e = s
            .with_overrides(&["arrivals.poisson.rate_main=-1".into()])
            .unwrap_err();
        assert_eq!(e.field, "arrivals.poisson.rate_main");
    }

    #[test]
    fn overrides_replace_alpha_by_beta_and_hash_changes() {
        let s = Scenario::from_toml(LAB).unwrap();
        let t = s.with_overrides(&["control.beta=2.0".into()]).unwrap();
        assert_eq!(t.beta(), 2.0);
        assert_eq!(t.control.alpha, None);
        assert_ne!(s.hash(), t.hash());
        assert_eq!(s.hash(), s.clone().hash());
    }
}
