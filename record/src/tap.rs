//! The hook a role process's driver ((`mergebed_net::roles`)) calls after every call it makes:
//! it records the call in the process's own recording (`--record FILE`), and gathers what the
//! role observed for the live view (`--monitor`, set by `mergebed run --foxglove`).
//!
//! A process's own recording has its feed, its outputs and the decoded views of what it handled
//! and sent. A plant's truth view there has no b1/b2 (the margins need every plant's bodies):
//! the launcher's `run.mcap` and the live view have them.

use super::feed::{Call, Outcome};
use super::file::{member_name, RunHeader, ViewSchema, Writer, PROCESS_CHUNK};
use super::views::{RobotMark, Sink, Solve, TruthRow, Views};
use mergebed_common::model::Model;
use mergebed_common::role::{Now, Observation, Role};
use mergebed_protocol::keys::Member;
use mergebed_protocol::wire::Message;
use mergebed_protocol::{Rejection, VehicleId};
use serde::Serialize;
use std::path::Path;

/// A recording as a [`Sink`] that keeps the first write error.
pub struct WriterSink<'a> {
    pub writer: &'a mut Writer,
    pub error: &'a mut Option<String>,
}

impl Sink for WriterSink<'_> {
    fn put(&mut self, topic: &str, schema: &ViewSchema, log_ns: u64, data: &[u8]) {
        if self.error.is_none() {
            if let Err(e) = self.writer.view(topic, schema, log_ns, data) {
                *self.error = Some(e);
            }
        }
    }
}

/// Observations as a [`Views`] input: truth (no margins) and deciding QPs.
pub fn observe(views: &mut Views, observations: &[Observation], sink: &mut dyn Sink) {
    for o in observations {
        match o {
            Observation::Truth { t, bodies, .. } => {
                let rows: Vec<TruthRow> = bodies
                    .iter()
                    .map(|b| TruthRow {
                        vehicle: b.vehicle,
                        road: b.road,
                        t: *t,
                        x: b.x,
                        v: b.v,
                        u: b.u,
                        departed: b.departed,
                        b1: None,
                        b2: None,
                    })
                    .collect();
                views.truth(*t, &rows, sink);
            }
            Observation::Robot {
                vehicle,
                t,
                road,
                x,
                lateral,
                heading_error,
            } => views.robot(RobotMark {
                vehicle: *vehicle,
                t: *t,
                road: *road,
                x: *x,
                lateral: *lateral,
                heading_error: *heading_error,
            }),
            Observation::Solve {
                vehicle,
                tick,
                t,
                status,
                u,
                iterations,
            } => views.solve(
                &Solve {
                    vehicle: *vehicle,
                    tick: *tick,
                    t: *t,
                    status: *status,
                    u: *u,
                    iterations: *iterations,
                },
                sink,
            ),
        }
    }
}

/// What a role process publishes on its monitor key (JSON; never a V2I message).
#[derive(Serialize)]
struct MonitorPayload<'a> {
    member: String,
    /// The role is done: a live view stops waiting for its truth.
    done: bool,
    observations: &'a [Observation],
}

pub struct Tap {
    member: Member,
    writer: Option<Writer>,
    /// `None`: a bare recording (feed and wire only; `mergebed run` rebuilds the views).
    views: Option<Views>,
    monitor: bool,
    pending: Vec<Observation>,
    error: Option<String>,
}

impl Tap {
    /// `record`: this process's recording, if any; `bare`: without the decoded views;
    /// `monitor`: gather observations for [`Tap::monitor_payload`].
    pub fn new(
        member: Member,
        vehicles: Option<&[VehicleId]>,
        model: &Model,
        record: Option<(&Path, &RunHeader)>,
        bare: bool,
        monitor: bool,
    ) -> Result<Tap, String> {
        let writer = match record {
            Some((path, header)) => {
                let mut w = Writer::create_chunked(path, header, model.timebase.dt, PROCESS_CHUNK)?;
                w.member(member, vehicles)?;
                Some(w)
            }
            None => None,
        };
        Ok(Tap {
            member,
            writer,
            views: (record.is_some() && !bare).then(|| Views::new(model)),
            monitor,
            pending: Vec::new(),
            error: None,
        })
    }

    /// Recording or monitoring: only then does a call cost anything.
    pub fn active(&self) -> bool {
        self.writer.is_some() || self.monitor
    }

    /// One call the driver made and its result; `input` is the message handed over, when it
    /// decoded.
    pub fn call<R: Role>(
        &mut self,
        role: &mut R,
        call: &Call,
        now: Now,
        input: Option<&Message>,
        result: Result<&[Message], &Rejection>,
    ) {
        if !self.active() {
            return;
        }
        let observations = if self.views.is_some() || self.monitor {
            role.observations()
        } else {
            Vec::new()
        };
        if let Some(w) = self.writer.as_mut().filter(|_| self.error.is_none()) {
            let (outcome, outputs) = Outcome::of(result);
            if let Err(e) = w.call(self.member, call.clone(), now, input, outcome, outputs) {
                self.error = Some(e);
            }
            if let Some(views) = self.views.as_mut() {
                let mut sink = WriterSink {
                    writer: w,
                    error: &mut self.error,
                };
                for m in input.into_iter().chain(outputs) {
                    views.wire(m, &mut sink);
                }
                observe(views, &observations, &mut sink);
            }
        }
        if self.monitor {
            self.pending.extend(observations);
        }
    }

    /// What to publish on the monitor key now, if anything: the observations gathered since
    /// the last payload, and whether the role is done.
    pub fn monitor_payload(&mut self, done: bool) -> Option<Vec<u8>> {
        if !self.monitor || (self.pending.is_empty() && !done) {
            return None;
        }
        let payload = MonitorPayload {
            member: member_name(self.member),
            done,
            observations: &self.pending,
        };
        let json = serde_json::to_vec(&payload).expect("observations serialize");
        self.pending.clear();
        Some(json)
    }

    /// The driver stopped: the last feed entry, then the file is closed. A recording that
    /// failed on the way says so here.
    pub fn finish(mut self, done: bool) -> Result<(), String> {
        let Some(mut w) = self.writer.take() else {
            return Ok(());
        };
        if self.error.is_none() {
            if let Err(e) = w.call(
                self.member,
                Call::Stop { done },
                None,
                None,
                Outcome::Published(0),
                &[],
            ) {
                self.error = Some(e);
            }
        }
        let path = w.path().display().to_string();
        let closed = w.finish();
        match (self.error, closed) {
            (Some(e), _) | (None, Err(e)) => {
                Err(format!("the recording {path} is incomplete: {e}"))
            }
            (None, Ok(())) => Ok(()),
        }
    }
}
