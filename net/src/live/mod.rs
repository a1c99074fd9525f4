//! `mergebed run --foxglove [ADDR]`: a Foxglove WebSocket server (the Foxglove SDK) in the
//! launcher, with the decoded channels of [`mergebed_record::views`] and the scene, live.
//!
//! The launcher listens to the run like any monitor: every wire channel (measured, command,
//! event views) and the monitor keys its children publish with `--monitor` (the plants' ground
//! truth, the vehicles' QP outcomes). The true margins b1/b2 need every plant's bodies at the
//! same tick, so truth is merged over plants (with the same [`TruthMerger`] as the report) and
//! shown once every plant still running has delivered that tick. None of this is counted: the
//! run's figures are the same with or without a live view.

pub mod subprotocol;

use foxglove::{ChannelBuilder, Context, PartialMetadata, RawChannel, Schema};
use mergebed_common::dynamics::State;
use mergebed_common::model::Model;
use mergebed_common::role::Observation;
use mergebed_common::safety::TruthSample;
use mergebed_plant::TruthFrame;
use mergebed_protocol::keys::{Keys, Member};
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire;
use mergebed_protocol::{PlantId, VehicleId};
use mergebed_record::file::{parse_member, ViewSchema};
use mergebed_record::scene::Scene;
use mergebed_record::views::{self, RobotMark, Sink, Solve, Views, SCENE_TOPIC, VEHICLE_VIEWS};
use mergebed_run::truth::TruthMerger;
use serde::Deserialize;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};

/// Truth of a plant that stops delivering is not waited for longer than this (simulated s).
const STALL_S: f64 = 2.0;

struct FoxSink {
    ctx: Arc<Context>,
    channels: HashMap<String, Arc<RawChannel>>,
}

impl FoxSink {
    fn channel(&mut self, topic: &str, schema: &ViewSchema) -> Option<Arc<RawChannel>> {
        if let Some(c) = self.channels.get(topic) {
            return Some(c.clone());
        }
        let c = ChannelBuilder::new(topic)
            .context(&self.ctx)
            .message_encoding(&schema.message_encoding)
            .schema(Schema::new(
                schema.name.clone(),
                schema.encoding.clone(),
                schema.data.clone().into_owned(),
            ))
            .build_raw()
            .ok()?;
        self.channels.insert(topic.to_string(), c.clone());
        Some(c)
    }
}

impl Sink for FoxSink {
    fn put(&mut self, topic: &str, schema: &ViewSchema, log_ns: u64, data: &[u8]) {
        if let Some(c) = self.channel(topic, schema) {
            c.log_with_meta(data, PartialMetadata::with_log_time(log_ns));
        }
    }
}

/// What a role process publishes on its monitor key (see [`super::tap`]).
#[derive(Deserialize)]
struct MonitorPayload {
    member: String,
    done: bool,
    observations: Vec<Observation>,
}

struct LiveState {
    views: Views,
    model: Model,
    merger: TruthMerger,
    plants: u32,
    /// Latest truth tick delivered, per plant.
    latest: BTreeMap<PlantId, Tick>,
    done: BTreeSet<PlantId>,
    /// Ticks up to here have been shown (later frames of them are dropped).
    shown: Option<Tick>,
    sink: FoxSink,
}

impl LiveState {
    fn wire(&mut self, bytes: &[u8]) {
        if let Ok(m) = wire::decode(bytes) {
            self.views.wire(&m, &mut self.sink);
        }
    }

    fn monitor(&mut self, bytes: &[u8]) {
        let Ok(p) = serde_json::from_slice::<MonitorPayload>(bytes) else {
            return;
        };
        let member = parse_member(&p.member);
        for o in p.observations {
            match o {
                Observation::Truth { tick, t, bodies } => {
                    let Some(Member::Plant(plant)) = member else {
                        continue;
                    };
                    let slot = self.latest.entry(plant).or_insert(tick);
                    *slot = (*slot).max(tick);
                    if self.shown.is_some_and(|s| tick <= s) {
                        continue;
                    }
                    self.merger.add(vec![TruthFrame {
                        tick,
                        t,
                        bodies: bodies
                            .iter()
                            .map(|b| {
                                (
                                    TruthSample {
                                        vehicle: b.vehicle,
                                        road: b.road,
                                        state: State::new(b.x, b.v),
                                        departed: b.departed,
                                    },
                                    b.u,
                                )
                            })
                            .collect(),
                    }]);
                }
                Observation::Robot {
                    vehicle,
                    t,
                    road,
                    x,
                    lateral,
                    heading_error,
                } => self.views.robot(RobotMark {
                    vehicle,
                    t,
                    road,
                    x,
                    lateral,
                    heading_error,
                }),
                Observation::Solve {
                    vehicle,
                    tick,
                    t,
                    status,
                    u,
                    iterations,
                } => {
                    let solve = Solve {
                        vehicle,
                        tick,
                        t,
                        status,
                        u,
                        iterations,
                    };
                    self.views.solve(&solve, &mut self.sink);
                }
            }
        }
        if let (true, Some(Member::Plant(plant))) = (p.done, member) {
            self.done.insert(plant);
        }
        self.release();
    }

    /// Shows every tick all running plants have delivered (or that a stalled plant has held up
    /// for more than [`STALL_S`]).
    fn release(&mut self) {
        let running: Vec<PlantId> = (0..self.plants)
            .filter(|p| !self.done.contains(p))
            .collect();
        let mut ready = if running.is_empty() {
            Some(Tick::MAX)
        } else {
            running
                .iter()
                .map(|p| self.latest.get(p).copied())
                .collect::<Option<Vec<Tick>>>()
                .and_then(|ticks| ticks.into_iter().min())
        };
        if let Some(newest) = self.latest.values().max() {
            let stall = (STALL_S / self.model.timebase.dt) as Tick;
            let floor = newest.saturating_sub(stall);
            if ready.is_none_or(|r| r < floor)
                && self.merger.first_waiting().is_some_and(|w| w <= floor)
            {
                ready = Some(floor);
            }
        }
        let Some(ready) = ready else { return };
        if self.merger.first_waiting().is_none_or(|w| w > ready) {
            return;
        }
        self.merger.observe_until(&self.model, ready);
        let upto = self.latest.values().copied().max().unwrap_or(0).min(ready);
        self.shown = Some(self.shown.map_or(upto, |s| s.max(upto)));
        let rows = std::mem::take(&mut self.merger.rows);
        for instant in views::truth_instants(&rows, self.model.length) {
            self.views.truth(instant[0].t, &instant, &mut self.sink);
        }
    }
}

/// The running live view.
pub struct Live {
    server: foxglove::WebSocketServerHandle,
    port: u16,
    /// The door on the user's address, in front of the SDK's server (see [`subprotocol`]).
    door: tokio::task::JoinHandle<()>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl Live {
    /// Starts the server on `addr` and listens to the run of `keys` on `session`. Every vehicle's
    /// channels (and the scene) are advertised from the start.
    pub async fn start(
        addr: SocketAddr,
        session: &zenoh::Session,
        keys: &Keys,
        model: &Model,
        vehicles: &[VehicleId],
        plants: u32,
    ) -> Result<Live, String> {
        let ctx = Context::new();
        let mut sink = FoxSink {
            ctx: ctx.clone(),
            channels: HashMap::new(),
        };
        for v in vehicles {
            for view in VEHICLE_VIEWS {
                sink.channel(&views::topic(*v, view), &views::schema(view));
            }
        }
        sink.channel(SCENE_TOPIC, &Scene::schema());
        // Clients connect to the door on `addr`; it serves both subprotocol names and passes
        // each connection to the SDK's server on a loopback port of its own.
        let door = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|e| format!("--foxglove {addr}: cannot listen: {e}"))?;
        let port = door
            .local_addr()
            .map_err(|e| format!("--foxglove {addr}: {e}"))?
            .port();
        let server = foxglove::WebSocketServer::new()
            .name("mergebed")
            .bind("127.0.0.1", 0)
            .context(&ctx)
            .start()
            .await
            .map_err(|e| format!("--foxglove {addr}: cannot start the Foxglove server: {e}"))?;
        let door = tokio::spawn(subprotocol::run(door, server.port()));
        let state = Arc::new(Mutex::new(LiveState {
            views: Views::new(model),
            model: model.clone(),
            merger: TruthMerger::new(true, model.timebase.sense_every),
            plants: plants.max(1),
            latest: BTreeMap::new(),
            done: BTreeSet::new(),
            shown: None,
            sink,
        }));
        let mut subscribers = Vec::new();
        let mut keyed: Vec<(String, bool)> = keys
            .all_channels()
            .into_iter()
            .map(|k| (k, false))
            .collect();
        keyed.push((keys.monitor_all(), true));
        for (key, monitor) in keyed {
            let state = state.clone();
            let sub = session
                .declare_subscriber(key.clone())
                .callback(move |sample| {
                    let bytes = sample.payload().to_bytes();
                    let Ok(mut s) = state.lock() else { return };
                    if monitor {
                        s.monitor(&bytes);
                    } else {
                        s.wire(&bytes);
                    }
                })
                .await
                .map_err(|e| format!("live view: cannot subscribe to {key}: {e}"))?;
            subscribers.push(sub);
        }
        Ok(Live {
            server,
            port,
            door,
            _subscribers: subscribers,
        })
    }

    pub fn port(&self) -> u16 {
        self.port
    }

    /// Stops the server (clients are disconnected).
    pub async fn stop(self) {
        drop(self._subscribers);
        self.door.abort();
        self.server.stop().wait().await;
    }
}
