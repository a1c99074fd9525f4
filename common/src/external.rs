//! The external-controller schema (`control.kind = "external"`): what a vehicle asks the outside
//! process that decides for it, and how the vehicle judges the answer. JSON, so that a
//! controller in any language (Python needs no extra package) can read and write it; versioned
//! by [`SCHEMA`]. PROTOCOL.md, "External controllers", documents it field by field, and
//! docs/schemas/controller-{query,reply}.schema.json give it as JSON Schema.
//!
//! A query carries everything a vehicle process knows at the decision, and nothing it does not
//! (no ground truth): its own measurement, its entry, its place in the queue, its neighbours'
//! reports as the coordinator routed them, its last report, the control in force, the run's
//! mode and clock, and the scenario's road, limits and parameters. A reply names the vehicle and
//! the decision it answers, the control to hold (or none: keep the one in force) and whether to
//! publish the vehicle's state now; optionally the outcome of the QP it solved, for the figures.
//!
//! A reply is refused, with a reason the report counts, when it is not this schema, names another
//! vehicle or another decision, or carries a control that is not finite or lies outside
//! [u_min, u_max]: the vehicle then holds its last valid control, and such a value never reaches
//! the plant.

use crate::controller::Situation;
use crate::model::Model;
use crate::qp::QpStatus;
use crate::scenario::CbfRows;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::{Clock, Mode, Road, VehicleId};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The schema's name and version, in every query and reply.
pub const SCHEMA: &str = "mergebed-controller/1";

/// A reply's control may lie this far outside [u_min, u_max] (a solver's rounding) and is then
/// clamped onto the bound; further out it is refused.
pub const BOUND_TOLERANCE: f64 = 1e-9;

/// The scenario as a controller needs it (units: m, s, m/s, m/s^2).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ControllerModel {
    /// The control zone's length L: the merging point is at x = L on both roads.
    pub road_length: f64,
    pub phi: f64,
    pub delta: f64,
    pub u_min: f64,
    pub u_max: f64,
    pub v_min: f64,
    pub v_max: f64,
    /// The reference's travel-time weight.
    pub beta: f64,
    /// Class-K gains k1..k4.
    pub k: [f64; 4],
    pub lambda: f64,
    pub c3: f64,
    /// The time-driven period Delta.
    pub delta_t: f64,
    /// `paper` or `braking-aware`.
    pub rows: &'static str,
    /// The tick and the grids on it: a measurement every `sense_every` ticks, the Delta grid
    /// every `qp_every` ticks (tick 0 is on both).
    pub tick_s: f64,
    pub sense_every: u64,
    pub qp_every: u64,
    /// Measurement noise bounds and event box half-widths.
    pub noise: Xv,
    pub event_s: Xv,
}

impl ControllerModel {
    pub fn of(m: &Model) -> ControllerModel {
        ControllerModel {
            road_length: m.length,
            phi: m.phi,
            delta: m.delta,
            u_min: m.u_min,
            u_max: m.u_max,
            v_min: m.v_min,
            v_max: m.v_max,
            beta: m.beta,
            k: m.k,
            lambda: m.lambda,
            c3: m.c3,
            delta_t: m.timebase.dt * m.timebase.qp_every as f64,
            rows: match m.rows {
                CbfRows::Paper => "paper",
                CbfRows::BrakingAware => "braking-aware",
            },
            tick_s: m.timebase.dt,
            sense_every: m.timebase.sense_every,
            qp_every: m.timebase.qp_every,
            noise: Xv {
                x: m.noise.x,
                v: m.noise.v,
            },
            event_s: Xv { x: m.s.x, v: m.s.v },
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Xv {
    pub x: f64,
    pub v: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Own {
    pub tick: u64,
    pub t: f64,
    pub road: Road,
    pub x: f64,
    pub v: f64,
    /// Past the merging point (nothing is controlled any more; it may still report).
    pub departed: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Entry {
    pub t: f64,
    pub x: f64,
    pub v: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PlaceJson {
    pub index: usize,
    pub leader: Option<VehicleId>,
    pub merge: Option<VehicleId>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Reported {
    pub vehicle: VehicleId,
    pub x: f64,
    pub v: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LastReport {
    pub tick: u64,
    pub x: f64,
    pub v: f64,
}

/// One decision query.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Query<'a> {
    pub schema: &'static str,
    pub vehicle: VehicleId,
    pub decision: u32,
    /// `event` or `time`: the run's mode (a controller may ignore it).
    pub mode: Mode,
    /// `lockstep` or `realtime`.
    pub clock: Clock,
    /// The instant decided at (the command answers it).
    pub tick: u64,
    pub own: Own,
    /// The vehicle's first measurement (its entry into the zone).
    pub entry: Option<Entry>,
    pub place: Option<PlaceJson>,
    /// The latest reports of the leader and merge neighbour its place names.
    pub leader: Option<Reported>,
    pub merge: Option<Reported>,
    /// The own measured state it last reported (V2I), and that measurement's tick.
    pub last_report: Option<LastReport>,
    /// The control in force.
    pub u: f64,
    pub model: &'a ControllerModel,
}

impl<'a> Query<'a> {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        vehicle: VehicleId,
        decision: u32,
        mode: Mode,
        clock: Clock,
        s: &Situation,
        entry: Option<Entry>,
        u: f64,
        model: &'a ControllerModel,
    ) -> Query<'a> {
        let reported = |n: Option<(VehicleId, crate::dynamics::State)>| {
            n.map(|(vehicle, st)| Reported {
                vehicle,
                x: st.x,
                v: st.v,
            })
        };
        Query {
            schema: SCHEMA,
            vehicle,
            decision,
            mode,
            clock,
            tick: s.tick,
            own: Own {
                tick: s.own.tick,
                t: s.own.t,
                road: s.own.road,
                x: s.own.x,
                v: s.own.v,
                departed: s.departed,
            },
            entry,
            place: s.place.map(|p| PlaceJson {
                index: p.index,
                leader: p.leader,
                merge: p.merge,
            }),
            leader: reported(s.leader),
            merge: reported(s.merge),
            last_report: s.last_report.map(|(tick, st)| LastReport {
                tick,
                x: st.x,
                v: st.v,
            }),
            u,
            model,
        }
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a query serializes")
    }
}

/// A reply as it travels.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct ReplyJson {
    schema: String,
    vehicle: VehicleId,
    decision: u32,
    /// The control to hold from now on; absent or null: the one in force stays.
    #[serde(default)]
    u: Option<f64>,
    /// Publish the own state now.
    #[serde(default)]
    report: bool,
    /// The QP the controller solved at this decision, if it solved one.
    #[serde(default)]
    qp: Option<QpJson>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
enum QpJson {
    Solved,
    Infeasible,
    Failed,
}

/// A reply the vehicle accepted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reply {
    pub u: Option<f64>,
    pub report: bool,
    pub qp: Option<QpStatus>,
}

/// Why a reply was refused: the key under the report's `external.refused`.
#[derive(Debug, Clone, PartialEq)]
pub enum Refusal {
    /// Not JSON, or not the reply's fields and types.
    Malformed(String),
    /// Another schema or version than [`SCHEMA`].
    Schema(String),
    /// Names another vehicle.
    NotMine(VehicleId),
    /// Answers another decision than the one asked.
    OldDecision(u32),
    /// A control that is NaN or infinite.
    NotFinite,
    /// A control outside [u_min, u_max].
    OutOfBounds(f64),
}

impl Refusal {
    pub fn reason(&self) -> &'static str {
        match self {
            Refusal::Malformed(_) => "malformed",
            Refusal::Schema(_) => "schema",
            Refusal::NotMine(_) => "not_mine",
            Refusal::OldDecision(_) => "old_decision",
            Refusal::NotFinite => "not_finite",
            Refusal::OutOfBounds(_) => "out_of_bounds",
        }
    }
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Refusal::Malformed(e) => write!(f, "malformed reply: {e}"),
            Refusal::Schema(s) => write!(f, "schema \"{s}\", this build speaks \"{SCHEMA}\""),
            Refusal::NotMine(v) => write!(f, "a reply for vehicle {v}"),
            Refusal::OldDecision(d) => write!(f, "a reply to decision {d}"),
            Refusal::NotFinite => f.write_str("a control that is not finite"),
            Refusal::OutOfBounds(u) => write!(f, "control {u} outside [u_min, u_max]"),
        }
    }
}

/// What came of a vehicle's queries (the report's `external`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ExternalCounts {
    pub queries: u64,
    /// Replies taken.
    pub replies: u64,
    /// Replies refused, by [`Refusal::reason`] (and `error`: the
    /// controller answered with an error reply).
    pub refused: BTreeMap<String, u64>,
    /// Realtime: no reply within `control.external.deadline_s` (the control in force stayed).
    pub late: u64,
    /// Queries that found no controller, or (lockstep) none that answered in time.
    pub unanswered: u64,
}

impl ExternalCounts {
    pub fn add(&mut self, o: &ExternalCounts) {
        self.queries += o.queries;
        self.replies += o.replies;
        self.late += o.late;
        self.unanswered += o.unanswered;
        for (k, n) in &o.refused {
            *self.refused.entry(k.clone()).or_default() += n;
        }
    }

    pub fn refused_total(&self) -> u64 {
        self.refused.values().sum()
    }
}

/// A time the vehicle was without its controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ControllerLoss {
    /// The decision instant whose query went unanswered.
    pub detected_tick: Tick,
    /// The instant of the first valid reply after it.
    pub back_tick: Option<Tick>,
}

/// Judges a reply to decision `decision` of `vehicle`.
pub fn check_reply(
    bytes: &[u8],
    vehicle: VehicleId,
    decision: u32,
    m: &Model,
) -> Result<Reply, Refusal> {
    let reply: ReplyJson = serde_json::from_slice(bytes).map_err(|e| {
        // JSON has no NaN or infinity, but Python's json.dumps writes them as bare words:
        // name what was meant rather than call it malformed.
        let text = String::from_utf8_lossy(bytes);
        if e.is_syntax() && ["NaN", "Infinity"].iter().any(|w| text.contains(w)) {
            Refusal::NotFinite
        } else {
            Refusal::Malformed(e.to_string())
        }
    })?;
    if reply.schema != SCHEMA {
        return Err(Refusal::Schema(reply.schema));
    }
    if reply.vehicle != vehicle {
        return Err(Refusal::NotMine(reply.vehicle));
    }
    if reply.decision != decision {
        return Err(Refusal::OldDecision(reply.decision));
    }
    let u = match reply.u {
        None => None,
        Some(u) if !u.is_finite() => return Err(Refusal::NotFinite),
        Some(u) if u < m.u_min - BOUND_TOLERANCE || u > m.u_max + BOUND_TOLERANCE => {
            return Err(Refusal::OutOfBounds(u))
        }
        Some(u) => Some(u.clamp(m.u_min, m.u_max)),
    };
    Ok(Reply {
        u,
        report: reply.report,
        qp: reply.qp.map(|q| match q {
            QpJson::Solved => QpStatus::Solved,
            QpJson::Infeasible => QpStatus::Infeasible,
            QpJson::Failed => QpStatus::Failed,
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::testing::lab5_model as model;

    fn check(text: &str) -> Result<Reply, Refusal> {
        check_reply(text.as_bytes(), 3, 7, &model())
    }

    #[test]
    fn a_good_reply_is_taken_and_its_control_clamped_within_rounding() {
        let r = check(r#"{"schema":"mergebed-controller/1","vehicle":3,"decision":7,"u":-0.5,"report":true,"qp":"infeasible"}"#)
            .unwrap();
        assert_eq!(
            r,
            Reply {
                u: Some(-0.5),
                report: true,
                qp: Some(QpStatus::Infeasible)
            }
        );
        let r = check(
            r#"{"schema":"mergebed-controller/1","vehicle":3,"decision":7,"u":2.0000000001}"#,
        )
        .unwrap();
        assert_eq!((r.u, r.report, r.qp), (Some(2.0), false, None));
        let r = check(r#"{"schema":"mergebed-controller/1","vehicle":3,"decision":7,"u":null}"#)
            .unwrap();
        assert_eq!(r.u, None);
    }

    #[test]
    fn bad_replies_are_refused_by_reason() {
        let cases = [
            ("not json", "malformed"),
            (
                r#"{"schema":"mergebed-controller/1","vehicle":3}"#,
                "malformed",
            ),
            (
                r#"{"schema":"mergebed-controller/1","vehicle":3,"decision":7,"u":"fast"}"#,
                "malformed",
            ),
            (
                r#"{"schema":"mergebed-controller/1","vehicle":3,"decision":7,"u":1,"extra":1}"#,
                "malformed",
            ),
            (
                r#"{"schema":"mergebed-controller/2","vehicle":3,"decision":7,"u":1}"#,
                "schema",
            ),
            (
                r#"{"schema":"mergebed-controller/1","vehicle":4,"decision":7,"u":1}"#,
                "not_mine",
            ),
            (
                r#"{"schema":"mergebed-controller/1","vehicle":3,"decision":6,"u":1}"#,
                "old_decision",
            ),
            (
                r#"{"schema":"mergebed-controller/1","vehicle":3,"decision":7,"u":NaN}"#,
                "not_finite",
            ),
            (
                r#"{"schema":"mergebed-controller/1","vehicle":3,"decision":7,"u":-Infinity}"#,
                "not_finite",
            ),
            (
                r#"{"schema":"mergebed-controller/1","vehicle":3,"decision":7,"u":2.5}"#,
                "out_of_bounds",
            ),
            (
                r#"{"schema":"mergebed-controller/1","vehicle":3,"decision":7,"u":-2.001}"#,
                "out_of_bounds",
            ),
        ];
        for (text, reason) in cases {
            let why = check(text).expect_err(text);
            assert_eq!(why.reason(), reason, "{text}: {why}");
        }
    }

    #[test]
    fn a_query_says_what_the_vehicle_knows_and_names_the_schema() {
        use crate::dynamics::State;
        use crate::queue::Place;
        use mergebed_protocol::wire::Measurement;
        let m = model();
        let cm = ControllerModel::of(&m);
        let s = Situation {
            tick: 12,
            own: Measurement {
                vehicle: 3,
                road: Road::Merge,
                tick: 12,
                t: 0.2,
                x: 0.5,
                v: 0.8,
                departed: false,
                stamp_us: 0,
            },
            place: Some(Place {
                index: 2,
                leader: None,
                merge: Some(2),
            }),
            leader: None,
            merge: Some((2, State::new(1.5, 0.6))),
            last_report: None,
            departed: false,
            sensed: None,
        };
        let entry = Some(Entry {
            t: 0.1,
            x: 0.4,
            v: 0.8,
        });
        let json = Query::new(3, 7, Mode::Time, Clock::Lockstep, &s, entry, 0.25, &cm).to_json();
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert_eq!(v["schema"], SCHEMA);
        assert_eq!(v["vehicle"], 3);
        assert_eq!(v["decision"], 7);
        assert_eq!(v["mode"], "time");
        assert_eq!(v["clock"], "lockstep");
        assert_eq!(v["own"]["road"], "merge");
        assert_eq!(v["merge"]["vehicle"], 2);
        assert_eq!(v["merge"]["x"], 1.5);
        assert!(v["leader"].is_null());
        assert_eq!(v["place"]["merge"], 2);
        assert_eq!(v["entry"]["v"], 0.8);
        assert_eq!(v["u"], 0.25);
        assert_eq!(v["model"]["road_length"], 3.04);
        assert_eq!(v["model"]["rows"], "paper");
        assert_eq!(v["model"]["qp_every"], 3);
        assert_eq!(v["model"]["sense_every"], 2);
    }
}
