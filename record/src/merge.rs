//! One recording for a whole run: `mergebed run` merges its processes' recordings into
//! `run.mcap`, and both it and `mergebed sim` add the decoded views of the assembled run.
//!
//! The merge copies every feed and wire message (each member's numbering kept, so replay reads
//! the same streams as in the process's own file) in log-time order, and rebuilds the decoded
//! views: measured, command and event from the merged wire stream (each message once), truth with
//! the true margins b1/b2 and the scene from the run's assembled samples, QP status from its QP
//! trace. A process's own views are left out (they would repeat these, without margins).

use super::file::{parse_member, RunHeader, Writer, KIND};
use super::tap::WriterSink;
use super::views::{Solve, Views};
use mergebed_common::model::Model;
use mergebed_protocol::keys::Channel;
use mergebed_protocol::wire;
use mergebed_protocol::VehicleId;
use mergebed_run::output::RunData;
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::path::{Path, PathBuf};

/// The decoded views of the assembled run: truth (with margins) and the scene, QP status.
pub fn assembled_views(
    writer: &mut Writer,
    views: &mut Views,
    model: &Model,
    data: &RunData,
) -> Result<(), String> {
    let mut error = None;
    let mut sink = WriterSink {
        writer,
        error: &mut error,
    };
    for instant in super::views::truth_instants(&data.samples, model.length) {
        views.truth(instant[0].t, &instant, &mut sink);
    }
    for line in data.qp_trace.iter().filter(|l| l.record.decides) {
        let s = &line.record.solution;
        let solve = Solve {
            vehicle: line.vehicle,
            tick: line.tick,
            t: line.t,
            status: s.status,
            u: s.u,
            iterations: s.iterations,
        };
        views.solve(&solve, &mut sink);
    }
    match error {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// Merges the processes' recordings `inputs` into `out`, with the assembled views of `data`.
/// Returns warnings about inputs that were cut short (a process killed before it closed its
/// file keeps what it had written).
pub fn merge(
    out: &Path,
    inputs: &[PathBuf],
    header: &RunHeader,
    model: &Model,
    data: &RunData,
) -> Result<Vec<String>, String> {
    let mut warnings = Vec::new();
    let mut files: Vec<(PathBuf, Vec<u8>)> = Vec::new();
    for p in inputs {
        match std::fs::read(p) {
            Ok(b) => files.push((p.clone(), b)),
            Err(e) => warnings.push(format!("recording {} left out: {e}", p.display())),
        }
    }
    let mut streams = Vec::new();
    for (path, bytes) in &files {
        if mcap::read::footer(bytes).is_err() {
            warnings.push(format!(
                "recording {} is incomplete (its process did not close it): kept what it holds",
                path.display()
            ));
        }
        match mcap::MessageStream::new_with_options(
            bytes,
            mcap::read::Options::IgnoreEndMagic.into(),
        ) {
            Ok(s) => streams.push((path, s)),
            Err(e) => warnings.push(format!("recording {} left out: {e}", path.display())),
        }
    }
    let mut writer = Writer::create(out, header, model.timebase.dt)?;
    let mut views = Views::new(model);
    let mut heads: Vec<Option<mcap::Message<'static>>> = Vec::with_capacity(streams.len());
    let mut heap = BinaryHeap::new();
    let next = |streams: &mut Vec<(&PathBuf, mcap::MessageStream)>,
                i: usize,
                warnings: &mut Vec<String>| {
        match streams[i].1.next() {
            Some(Ok(m)) => Some(m),
            Some(Err(e)) => {
                warnings.push(format!(
                    "recording {} is cut short ({e}): kept the messages before",
                    streams[i].0.display()
                ));
                None
            }
            None => None,
        }
    };
    for i in 0..streams.len() {
        let head = next(&mut streams, i, &mut warnings);
        if let Some(m) = &head {
            heap.push(Reverse((m.log_time, i)));
        }
        heads.push(head);
    }
    let mut error = None;
    while let Some(Reverse((_, i))) = heap.pop() {
        let m = heads[i].take().expect("a queued input has a head");
        let meta = &m.channel.metadata;
        match meta.get(KIND).map(String::as_str) {
            Some("feed") => {
                if let Some(member) = meta.get("member").and_then(|s| parse_member(s)) {
                    let vehicles: Option<Vec<VehicleId>> = meta
                        .get("vehicles")
                        .map(|l| l.split(',').filter_map(|v| v.parse().ok()).collect());
                    writer.copy_entry(
                        member,
                        vehicles.as_deref(),
                        m.log_time,
                        &m.data,
                        m.sequence,
                    )?;
                }
            }
            Some("wire") => {
                let sender = meta.get("sender").and_then(|s| parse_member(s));
                let channel = meta
                    .get("channel")
                    .and_then(|c| Channel::ALL.into_iter().find(|x| x.name() == c));
                if let (Some(sender), Some(channel)) = (sender, channel) {
                    writer.output(
                        sender,
                        &m.channel.topic,
                        channel,
                        &m.data,
                        m.log_time,
                        Some(m.sequence),
                    )?;
                    if let Ok(decoded) = wire::decode(&m.data) {
                        let mut sink = WriterSink {
                            writer: &mut writer,
                            error: &mut error,
                        };
                        views.wire(&decoded, &mut sink);
                    }
                }
            }
            _ => {}
        }
        heads[i] = next(&mut streams, i, &mut warnings);
        if let Some(h) = &heads[i] {
            heap.push(Reverse((h.log_time, i)));
        }
    }
    if let Some(e) = error {
        return Err(e);
    }
    assembled_views(&mut writer, &mut views, model, data)?;
    writer.finish()?;
    Ok(warnings)
}
