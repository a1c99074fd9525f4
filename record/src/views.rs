//! The decoded channels Foxglove plots, the same in a recording and in the live view:
//!
//! | topic | from | fields |
//! |---|---|---|
//! | `/vehicle/<id>/truth` | the plant's ground truth (sensing instants) | t, x, v, u, departed, b1, b2 (true margins; absent when the vehicle has no such neighbour) |
//! | `/vehicle/<id>/measured` | its measurements | t, tick, x, v, departed |
//! | `/vehicle/<id>/command` | its commands | t, tick, u |
//! | `/vehicle/<id>/event` | its state reports (one per solve: the events) | t, tick, x, v, n (events so far) |
//! | `/vehicle/<id>/qp` | its deciding QPs | t, tick, status, status_code (0 solved, 1 infeasible, 2 failed), u, iterations |
//! | `/scene` | the ground truth | `foxglove.SceneUpdate`: both roads and every vehicle |
//!
//! Log times are simulated time, so plots line up with the wire and feed channels.

use super::file::ViewSchema;
use super::scene::Scene;
use mergebed_common::model::Model;
use mergebed_common::qp::QpStatus;
use mergebed_protocol::timebase::Timebase;
use mergebed_protocol::wire::{Message, Sync};
use mergebed_protocol::{Road, VehicleId};
use mergebed_run::output::SampleRow;
use serde::Serialize;
use std::borrow::Cow;
use std::collections::BTreeMap;

/// The decoded channels of one vehicle.
pub const VEHICLE_VIEWS: [&str; 5] = ["truth", "measured", "command", "event", "qp"];
pub const SCENE_TOPIC: &str = "/scene";
/// Scene updates are kept to this many per simulated second.
const SCENE_RATE_HZ: f64 = 15.0;

pub fn topic(vehicle: VehicleId, view: &str) -> String {
    format!("/vehicle/{vehicle}/{view}")
}

/// Where decoded messages go: a recording or the live server.
pub trait Sink {
    fn put(&mut self, topic: &str, schema: &ViewSchema, log_ns: u64, data: &[u8]);
}

fn json_schema(name: &str, schema: &'static str) -> ViewSchema {
    ViewSchema {
        name: name.to_string(),
        encoding: "jsonschema".to_string(),
        data: Cow::Borrowed(schema.as_bytes()),
        message_encoding: "json".to_string(),
    }
}

/// The schema of each decoded view.
pub fn schema(view: &str) -> ViewSchema {
    match view {
        "truth" => json_schema(
            "mergebed.Truth",
            r#"{"type":"object","properties":{"t":{"type":"number"},"x":{"type":"number"},"v":{"type":"number"},"u":{"type":"number"},"departed":{"type":"boolean"},"b1":{"type":"number"},"b2":{"type":"number"}}}"#,
        ),
        "measured" => json_schema(
            "mergebed.Measured",
            r#"{"type":"object","properties":{"t":{"type":"number"},"tick":{"type":"integer"},"x":{"type":"number"},"v":{"type":"number"},"departed":{"type":"boolean"}}}"#,
        ),
        "command" => json_schema(
            "mergebed.CommandView",
            r#"{"type":"object","properties":{"t":{"type":"number"},"tick":{"type":"integer"},"u":{"type":"number"}}}"#,
        ),
        "event" => json_schema(
            "mergebed.Event",
            r#"{"type":"object","properties":{"t":{"type":"number"},"tick":{"type":"integer"},"x":{"type":"number"},"v":{"type":"number"},"n":{"type":"integer"}}}"#,
        ),
        "qp" => json_schema(
            "mergebed.Qp",
            r#"{"type":"object","properties":{"t":{"type":"number"},"tick":{"type":"integer"},"status":{"type":"string","enum":["solved","infeasible","failed"]},"status_code":{"type":"integer"},"u":{"type":"number"},"iterations":{"type":"integer"}}}"#,
        ),
        other => unreachable!("no view {other}"),
    }
}

/// One body's true state at one instant, with its true margins.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TruthRow {
    #[serde(skip)]
    pub vehicle: VehicleId,
    #[serde(skip)]
    pub road: Road,
    pub t: f64,
    pub x: f64,
    pub v: f64,
    pub u: f64,
    pub departed: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub b1: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub b2: Option<f64>,
}

/// The truth rows of `samples` (a run's assembled samples, in tick order), one `Vec` per
/// instant, with the true margins: what the truth view shows, in a recording and live alike.
/// `length` is the road length (a body at or past it has departed).
pub fn truth_instants(
    samples: &[SampleRow],
    length: f64,
) -> impl Iterator<Item = Vec<TruthRow>> + '_ {
    samples
        .chunk_by(|a, b| a.tick == b.tick)
        .map(move |instant| {
            instant
                .iter()
                .map(|r| TruthRow {
                    vehicle: r.vehicle,
                    road: r.road,
                    t: r.t,
                    x: r.x,
                    v: r.v,
                    u: r.u,
                    departed: r.x >= length,
                    b1: r.b_rear,
                    b2: r.b_merge,
                })
                .collect()
        })
}

/// One deciding QP of a vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solve {
    pub vehicle: VehicleId,
    pub tick: u64,
    pub t: f64,
    pub status: QpStatus,
    pub u: f64,
    pub iterations: u32,
}

fn ns(t: f64) -> u64 {
    (t.max(0.0) * 1e9).round() as u64
}

fn json(value: &impl Serialize) -> Vec<u8> {
    serde_json::to_vec(value).expect("views serialize")
}

/// Turns what a run says and measures into the decoded channels.
pub struct Views {
    timebase: Timebase,
    events: BTreeMap<VehicleId, u64>,
    /// The latest measured tick given a view, per vehicle: a realtime measurement travels
    /// twice (on `measurement/<vid>` and in its plant's frame) and has its view once.
    measured: BTreeMap<VehicleId, u64>,
    scene: Scene,
    last_scene: Option<f64>,
    /// Each robot's latest pose on the track (the scene draws them).
    robots: BTreeMap<VehicleId, RobotMark>,
    schemas: BTreeMap<&'static str, ViewSchema>,
}

/// A robot's pose on its road, for the scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotMark {
    pub vehicle: VehicleId,
    pub t: f64,
    pub road: mergebed_protocol::Road,
    pub x: f64,
    pub lateral: f64,
    pub heading_error: f64,
}

impl Views {
    pub fn new(model: &Model) -> Views {
        let mut schemas: BTreeMap<&'static str, ViewSchema> =
            VEHICLE_VIEWS.iter().map(|v| (*v, schema(v))).collect();
        schemas.insert("scene", Scene::schema());
        Views {
            timebase: model.timebase,
            events: BTreeMap::new(),
            measured: BTreeMap::new(),
            scene: Scene::new(model),
            last_scene: None,
            robots: BTreeMap::new(),
            schemas,
        }
    }

    fn put(
        &self,
        sink: &mut dyn Sink,
        vehicle: VehicleId,
        view: &'static str,
        t: f64,
        data: &[u8],
    ) {
        sink.put(&topic(vehicle, view), &self.schemas[view], ns(t), data);
    }

    /// A wire message: measurements, commands and state reports have views. The measurements
    /// also travel inside the plants' `Instant`s (PROTOCOL.md, Clocks; in lockstep only there):
    /// each has its view once, as if it had come alone, from whichever copy comes first.
    pub fn wire(&mut self, message: &Message, sink: &mut dyn Sink) {
        match message {
            Message::Sync(Sync::Instant { measured, .. }) => {
                for m in measured {
                    self.wire(&Message::Measurement(*m), sink);
                }
            }
            Message::Measurement(m) => {
                if self.measured.get(&m.vehicle).is_some_and(|t| *t >= m.tick) {
                    return;
                }
                self.measured.insert(m.vehicle, m.tick);
                #[derive(Serialize)]
                struct V {
                    t: f64,
                    tick: u64,
                    x: f64,
                    v: f64,
                    departed: bool,
                }
                let v = V {
                    t: m.t,
                    tick: m.tick,
                    x: m.x,
                    v: m.v,
                    departed: m.departed,
                };
                self.put(sink, m.vehicle, "measured", m.t, &json(&v));
            }
            Message::Command(c) => {
                #[derive(Serialize)]
                struct V {
                    t: f64,
                    tick: u64,
                    u: f64,
                }
                let t = self.timebase.time(c.tick);
                let v = V {
                    t,
                    tick: c.tick,
                    u: c.u,
                };
                self.put(sink, c.vehicle, "command", t, &json(&v));
            }
            Message::StateReport(r) => {
                #[derive(Serialize)]
                struct V {
                    t: f64,
                    tick: u64,
                    x: f64,
                    v: f64,
                    n: u64,
                }
                let n = self.events.entry(r.vehicle).or_default();
                *n += 1;
                let v = V {
                    t: r.t,
                    tick: r.tick,
                    x: r.x,
                    v: r.v,
                    n: *n,
                };
                self.put(sink, r.vehicle, "event", r.t, &json(&v));
            }
            _ => {}
        }
    }

    /// The ground truth of every body at one instant (and the scene, at most
    /// [`SCENE_RATE_HZ`] times per simulated second).
    pub fn truth(&mut self, t: f64, rows: &[TruthRow], sink: &mut dyn Sink) {
        for r in rows {
            self.put(sink, r.vehicle, "truth", t, &json(r));
        }
        if self
            .last_scene
            .is_none_or(|last| t - last >= 1.0 / SCENE_RATE_HZ - 1e-9)
        {
            self.last_scene = Some(t);
            let robots: Vec<RobotMark> = self.robots.values().copied().collect();
            let update = self.scene.update(t, rows, &robots);
            sink.put(SCENE_TOPIC, &self.schemas["scene"], ns(t), &update);
        }
    }

    /// A robot's latest pose: drawn in the next scene.
    pub fn robot(&mut self, mark: RobotMark) {
        self.robots.insert(mark.vehicle, mark);
    }

    /// A deciding QP of a vehicle.
    pub fn solve(&mut self, s: &Solve, sink: &mut dyn Sink) {
        #[derive(Serialize)]
        struct V {
            t: f64,
            tick: u64,
            status: QpStatus,
            status_code: u8,
            u: f64,
            iterations: u32,
        }
        let code = match s.status {
            QpStatus::Solved => 0,
            QpStatus::Infeasible => 1,
            QpStatus::Failed => 2,
        };
        let v = V {
            t: s.t,
            tick: s.tick,
            status: s.status,
            status_code: code,
            u: s.u,
            iterations: s.iterations,
        };
        self.put(sink, s.vehicle, "qp", s.t, &json(&v));
    }
}
