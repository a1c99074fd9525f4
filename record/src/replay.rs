//! `mergebed replay`: one more driver of the role state machines. It feeds a fresh machine each
//! recorded call of a member, in order (start, inputs as the exact bytes received, batch ends,
//! ticks, lost peers, with the recorded `now`), and checks that every call gives what it gave in
//! the run: the same refusal, or the same messages byte for byte. The first difference is
//! reported with its place and both sides. A role's decisions depend on nothing else, so a
//! realtime run replays exactly, and a difference is a bug (or a recording of another build).

use super::feed::{Call, Outcome};
use super::file::{self, MemberRecord, Output, Recording};
use mergebed_common::role::{Now, Role};
use mergebed_protocol::keys::{Keys, Member};
use mergebed_protocol::wire::{self, Message};
use mergebed_protocol::VehicleId;
use mergebed_run::spec::RunSpec;
use std::fmt::Write as _;
use std::path::Path;

/// How one member's replay went.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Every call gave what it gave in the run.
    Same,
    /// No difference, but the recording ends before the driver stopped (its process was killed
    /// or the recording was cut): only the calls it holds were checked.
    Incomplete(String),
    /// The first call that gave something else.
    Differs(String),
}

#[derive(Debug, Clone, PartialEq)]
pub struct MemberReplay {
    pub member: Member,
    pub calls: usize,
    pub outputs: usize,
    pub verdict: Verdict,
}

/// The replay of a recording.
#[derive(Debug, Clone)]
pub struct Replay {
    pub recording: String,
    pub run_id: String,
    pub members: Vec<MemberReplay>,
    /// Processes of the run that a whole-run recording has no feed for (an outside process, or
    /// one killed before its recording held anything).
    pub missing: Vec<Member>,
}

impl Replay {
    pub fn differs(&self) -> bool {
        self.members
            .iter()
            .any(|m| matches!(m.verdict, Verdict::Differs(_)))
    }

    /// What `mergebed replay` prints.
    pub fn text(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "replay of {} (run {})", self.recording, self.run_id);
        for m in &self.members {
            let head = format!("{}: {} calls, {} outputs", m.member, m.calls, m.outputs);
            let _ = match &m.verdict {
                Verdict::Same => writeln!(s, "{head}: same"),
                Verdict::Incomplete(why) => writeln!(s, "{head}: same as far as recorded ({why})"),
                Verdict::Differs(what) => writeln!(s, "{head}: DIFFERS\n{what}"),
            };
        }
        if !self.missing.is_empty() {
            let names: Vec<String> = self.missing.iter().map(|m| m.to_string()).collect();
            let _ = writeln!(
                s,
                "not in the recording (an outside process, or one killed before it wrote anything): {}",
                names.join(", ")
            );
        }
        let differ = self
            .members
            .iter()
            .filter(|m| matches!(m.verdict, Verdict::Differs(_)))
            .count();
        let _ = if differ == 0 {
            writeln!(s, "no difference in {} member(s)", self.members.len())
        } else {
            writeln!(s, "{differ} of {} member(s) differ", self.members.len())
        };
        s
    }
}

fn show(bytes: &[u8]) -> String {
    match wire::decode(bytes) {
        Ok(m) => format!("{m:?}"),
        Err(e) => format!("undecodable ({e}): {bytes:?}"),
    }
}

fn describe(call: &Call, decoded: Option<&Message>) -> String {
    match (call, decoded) {
        (Call::Input { channel, .. }, Some(m)) => format!("input on {channel}: {m:?}"),
        (Call::Input { channel, payload }, None) => {
            format!(
                "input on {channel} that did not decode ({} bytes)",
                payload.len()
            )
        }
        (Call::Start, _) => "start".into(),
        (Call::Idle, _) => "idle (end of a batch)".into(),
        (Call::Tick, _) => "tick".into(),
        (Call::PeerLost { vehicle }, _) => format!("vehicle {vehicle} lost"),
        (Call::PeerBack { vehicle }, _) => format!("vehicle {vehicle} back"),
        (Call::Stop { done }, _) => format!("stop (done = {done})"),
    }
}

/// Replays one member's feed into `role`.
fn replay_member<R: Role>(
    mut role: R,
    member: Member,
    rec: &MemberRecord,
    keys: &Keys,
) -> MemberReplay {
    let total = rec.feed.len();
    let mut used = 0;
    let result = |calls: usize, outputs: usize, verdict| MemberReplay {
        member,
        calls,
        outputs,
        verdict,
    };
    for (i, entry) in rec.feed.iter().enumerate() {
        let (got, decoded) = match &entry.call {
            Call::Stop { done } => {
                if role.is_done() != *done {
                    return result(
                        i,
                        used,
                        Verdict::Differs(format!(
                            "  at the end (call {i} of {total}): the run's role {} done, the replayed one {}",
                            if *done { "was" } else { "was not" },
                            if role.is_done() { "is" } else { "is not" },
                        )),
                    );
                }
                if i + 1 != total {
                    return result(
                        i,
                        used,
                        Verdict::Differs(format!(
                            "  the feed goes on after its stop entry (call {i} of {total})"
                        )),
                    );
                }
                return result(
                    total,
                    used,
                    if used == rec.outputs.len() {
                        Verdict::Same
                    } else {
                        Verdict::Differs(format!(
                            "  the recording has {} outputs after the last call",
                            rec.outputs.len() - used
                        ))
                    },
                );
            }
            call => {
                let applied = call.apply(&mut role, entry.now_us);
                (applied.result, applied.input)
            }
        };
        let at = format!(
            "  at call {i} of {total} ({})",
            describe(&entry.call, decoded.as_ref())
        );
        match (&entry.outcome, &got) {
            (Outcome::Refused(reason), Err(why)) if why.reason() == reason => continue,
            (Outcome::Refused(reason), Err(why)) => {
                return result(
                    i,
                    used,
                    Verdict::Differs(format!(
                        "{at}:\n    recorded: refused ({reason})\n    replayed: refused ({}: {why:?})",
                        why.reason()
                    )),
                )
            }
            (Outcome::Refused(reason), Ok(out)) => {
                return result(
                    i,
                    used,
                    Verdict::Differs(format!(
                        "{at}:\n    recorded: refused ({reason})\n    replayed: accepted, {} output(s){}",
                        out.len(),
                        out.first().map(|m| format!(", first {m:?}")).unwrap_or_default()
                    )),
                )
            }
            (Outcome::Published(n), Err(why)) => {
                return result(
                    i,
                    used,
                    Verdict::Differs(format!(
                        "{at}:\n    recorded: accepted, {n} output(s)\n    replayed: refused ({}: {why:?})",
                        why.reason()
                    )),
                )
            }
            (Outcome::Published(n), Ok(out)) => {
                let n = *n as usize;
                if used + n > rec.outputs.len() {
                    return result(
                        i,
                        used,
                        Verdict::Incomplete(format!(
                            "the recording ends inside call {i} of {total}, whose outputs are not all in"
                        )),
                    );
                }
                let recorded: &[Output] = &rec.outputs[used..used + n];
                for k in 0..n.max(out.len()) {
                    let mine = out.get(k).map(|m| (keys.of(m), wire::encode(m)));
                    let theirs = recorded.get(k);
                    let same = match (&mine, theirs) {
                        (Some((key, bytes)), Some(o)) => *key == o.key && *bytes == o.bytes,
                        _ => false,
                    };
                    if !same {
                        let rec_side = theirs
                            .map(|o| format!("{} on {}", show(&o.bytes), o.key))
                            .unwrap_or_else(|| "nothing (the call published fewer messages)".into());
                        let rep_side = mine
                            .map(|(key, bytes)| format!("{} on {key}", show(&bytes)))
                            .unwrap_or_else(|| "nothing (the call published fewer messages)".into());
                        return result(
                            i,
                            used + k,
                            Verdict::Differs(format!(
                                "{at}, output {k} of the call (output {} of {member}):\n    recorded: {rec_side}\n    replayed: {rep_side}",
                                used + k
                            )),
                        );
                    }
                }
                used += n;
            }
        }
    }
    result(
        total,
        used,
        Verdict::Incomplete(format!(
            "the feed ends after {total} calls without its stop entry: the process did not stop cleanly"
        )),
    )
}

/// Replays `member`'s feed into the role the run built for it (from the recording's header).
fn replay_one(
    spec: &RunSpec,
    run_id: &str,
    member: Member,
    rec: &MemberRecord,
) -> Result<MemberReplay, String> {
    let role = spec
        .cast(member, rec.vehicles.as_deref())
        .map_err(|e| format!("the recording has a feed for {member}, but {e}"))?
        .role;
    Ok(replay_member(role, member, rec, &Keys::new(run_id)))
}

/// Replays every member of the recording at `path` (or only `vehicle`).
pub fn replay(path: &Path, vehicle: Option<VehicleId>) -> Result<Replay, String> {
    let Recording { header, members } = file::read(path)?;
    let spec = header
        .spec()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let selected: Vec<(&Member, &MemberRecord)> = match vehicle {
        Some(v) => {
            let m = Member::Vehicle(v);
            let rec = members.get(&m).ok_or_else(|| {
                let have: Vec<String> = members
                    .keys()
                    .filter_map(|m| match m {
                        Member::Vehicle(v) => Some(v.to_string()),
                        _ => None,
                    })
                    .collect();
                format!(
                    "{} has no feed for vehicle {v} (it has vehicles {})",
                    path.display(),
                    if have.is_empty() {
                        "none".to_string()
                    } else {
                        have.join(", ")
                    }
                )
            })?;
            vec![(members.get_key_value(&m).expect("found").0, rec)]
        }
        None => members.iter().collect(),
    };
    if selected.is_empty() {
        return Err(format!("{} holds no feed to replay", path.display()));
    }
    // A whole-run recording should hold every process of the run.
    let missing = if vehicle.is_none() && members.len() > 1 {
        // The coordinator first, then the plants, then the vehicles.
        let mut all = spec.members();
        all.sort_by_key(|m| *m != Member::Coordinator);
        all.into_iter()
            .filter(|m| !members.contains_key(m))
            .collect()
    } else {
        Vec::new()
    };
    let mut out = Vec::new();
    for (member, rec) in selected {
        out.push(
            replay_one(&spec, &header.run_id, *member, rec)
                .map_err(|e| format!("{}: {e}", path.display()))?,
        );
    }
    Ok(Replay {
        recording: path.display().to_string(),
        run_id: header.run_id,
        members: out,
        missing,
    })
}

/// How to re-cut a vehicle's recorded inputs before feeding them again (realtime decisions
/// must not depend on how the driver happened to batch what it received).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rebatch {
    /// Every input its own batch: the vehicle decides after each one.
    EachInput,
    /// The recorded batches, each in reverse arrival order.
    Reversed,
    /// Two consecutive recorded batches taken as one (a driver that woke up half as often).
    Pairs,
}

/// A vehicle's decisions over its recorded inputs: as recorded and as re-cut.
#[derive(Debug, Clone, PartialEq)]
pub struct Decisions {
    pub vehicle: VehicleId,
    /// Commands it published in the run.
    pub recorded: usize,
    /// Commands a fresh vehicle publishes on the same inputs, re-cut.
    pub rebatched: usize,
}

/// Feeds every recorded vehicle's inputs, re-cut as `how` says, to a fresh vehicle and counts
/// the commands it decides. Only the batching changes: the inputs, their `now` and the other
/// calls (start, lost peers) stay as recorded.
pub fn rebatch(path: &Path, how: Rebatch) -> Result<Vec<Decisions>, String> {
    let Recording { header, members } = file::read(path)?;
    let spec = header
        .spec()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let mut out = Vec::new();
    for (member, rec) in &members {
        let Member::Vehicle(v) = *member else {
            continue;
        };
        let recorded = rec
            .outputs
            .iter()
            .filter(|o| matches!(wire::decode(&o.bytes), Ok(Message::Command(_))))
            .count();
        let mut vehicle = spec.cast(*member, None).map(|c| c.role).map_err(|e| {
            format!(
                "{}: the recording has a feed for {member}, but {e}",
                path.display()
            )
        })?;
        let mut rebatched = 0;
        let mut count = |msgs: Vec<Message>| {
            rebatched += msgs
                .iter()
                .filter(|m| matches!(m, Message::Command(_)))
                .count();
        };
        // A refusal changes nothing in the vehicle: it is skipped, as it was in the run.
        let mut feed = |call: &Call, now: Now| {
            if let Ok(msgs) = call.apply(&mut vehicle, now).result {
                count(msgs);
            }
        };
        for run in recut(&rec.feed, how) {
            match run {
                Cut::Batch(entries) => {
                    for e in entries {
                        feed(&e.call, e.now_us);
                    }
                    feed(&Call::Idle, None);
                }
                Cut::Other(e) => feed(&e.call, e.now_us),
            }
        }
        out.push(Decisions {
            vehicle: v,
            recorded,
            rebatched,
        });
    }
    if out.is_empty() {
        return Err(format!("{} holds no vehicle feed", path.display()));
    }
    Ok(out)
}

/// A feed cut into batches of inputs (each closed by an idle call) and the calls between them.
enum Cut<'a> {
    Batch(Vec<&'a super::feed::Entry>),
    Other(&'a super::feed::Entry),
}

fn recut(feed: &[super::feed::Entry], how: Rebatch) -> Vec<Cut<'_>> {
    // The recorded cut first: inputs up to each idle call form a batch.
    let mut cuts = Vec::new();
    let mut batch = Vec::new();
    for e in feed {
        match e.call {
            Call::Input { .. } => batch.push(e),
            Call::Idle => cuts.push(Cut::Batch(std::mem::take(&mut batch))),
            Call::Stop { .. } => {}
            _ => {
                if !batch.is_empty() {
                    cuts.push(Cut::Batch(std::mem::take(&mut batch)));
                }
                cuts.push(Cut::Other(e));
            }
        }
    }
    if !batch.is_empty() {
        cuts.push(Cut::Batch(batch));
    }
    match how {
        Rebatch::EachInput => cuts
            .into_iter()
            .flat_map(|c| match c {
                Cut::Batch(b) => b.into_iter().map(|e| Cut::Batch(vec![e])).collect(),
                other => vec![other],
            })
            .collect(),
        Rebatch::Reversed => cuts
            .into_iter()
            .map(|c| match c {
                Cut::Batch(mut b) => {
                    b.reverse();
                    Cut::Batch(b)
                }
                other => other,
            })
            .collect(),
        Rebatch::Pairs => {
            let mut merged: Vec<Cut> = Vec::new();
            let mut open = false;
            for c in cuts {
                match (c, merged.last_mut()) {
                    (Cut::Batch(b), Some(Cut::Batch(prev))) if open => {
                        prev.extend(b);
                        open = false;
                    }
                    (Cut::Batch(b), _) => {
                        merged.push(Cut::Batch(b));
                        open = true;
                    }
                    (other, _) => {
                        merged.push(other);
                        open = false;
                    }
                }
            }
            merged
        }
    }
}
