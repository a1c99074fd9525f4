//! Recordings as MCAP files: how one is written, and read back whole and checked.
//!
//! A recording holds three kinds of channels (the `mergebed.kind` entry of each channel's
//! metadata says which):
//! - `wire`: every message a member published, as the exact bytes sent; the topic is the Zenoh
//!   key, the metadata names the `sender` and the `channel`; the MCAP `sequence` numbers the
//!   sender's outputs from 0 over all its keys (so a member's output stream is in order even
//!   where log times tie or go back);
//! - `feed`: one per member, `/mergebed/feed/<role>/<id>`, every call its driver made
//!   ([`super::feed`]); a plant's feed channel also lists the `vehicles` it owned;
//! - `view`: decoded channels for Foxglove (JSON with a JSON Schema, the scene in protobuf),
//!   rebuilt from the others, never read back by replay.
//!
//! A metadata record `mergebed.run` says which run it was: the scenario (TOML, after overrides)
//! and its hash, mode, clock, plants, speed, run id and version.
//!
//! Log times are simulated time (tick x dt, in ns) on every channel, so that a viewer lines them
//! up; a feed entry is stamped with the latest instant its member had seen.

use super::feed::{self, Entry};
use mergebed_common::scenario::Scenario;
use mergebed_protocol::keys::{Channel, Keys, Member};
use mergebed_protocol::members::KeyName;
use mergebed_protocol::timebase::Tick;
use mergebed_protocol::wire::{self, Message, Sync};
use mergebed_protocol::{Clock, Mode, PlantId, VehicleId};
use mergebed_run::spec::RunSpec;
use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// The message and schema encoding of wire channels: the bytes as PROTOCOL.md lays them out.
pub const WIRE_ENCODING: &str = "mergebed-wire-v1";
/// Name of the metadata record that describes the run.
pub const RUN_METADATA: &str = "mergebed.run";
/// Chunk size of a run's recording (the MCAP default).
const DEFAULT_CHUNK: u64 = 1 << 20;
/// Chunk size of a process's own recording (see [`Writer::create_chunked`]).
pub const PROCESS_CHUNK: u64 = 32 << 10;

/// Channel metadata key: `wire`, `feed` or `view`.
pub const KIND: &str = "mergebed.kind";

/// What every recording says about its run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunHeader {
    pub run_id: String,
    /// The effective scenario (after overrides), as TOML.
    pub scenario_toml: String,
    pub scenario_hash: String,
    pub mode: Mode,
    pub clock: Clock,
    pub plants: u32,
    /// Realtime pacing (1 otherwise).
    pub speed: f64,
    /// The mergebed version that wrote it.
    pub version: String,
    /// Which plant owns which vehicle, when the run enforced it (a secure run): the
    /// coordinator's replay refuses what the run's coordinator refused.
    pub owners: Option<BTreeMap<VehicleId, PlantId>>,
}

impl RunHeader {
    /// The header of run `run_id` of `spec`, paced at `speed` (1 but in realtime): the one way
    /// a driver writes one, so that [`RunHeader::spec`] gives the same run back.
    pub fn of(run_id: &str, spec: &RunSpec, speed: f64) -> RunHeader {
        RunHeader {
            run_id: run_id.to_string(),
            scenario_toml: spec.scenario().to_toml(),
            scenario_hash: spec.scenario().hash(),
            mode: spec.mode(),
            clock: spec.clock(),
            plants: spec.plants(),
            speed,
            version: env!("CARGO_PKG_VERSION").to_string(),
            owners: spec.owners().cloned(),
        }
    }

    /// The run the recording is of, as its roles saw it, checked as any run is: the one way
    /// back from a recording to a [`RunSpec`] (replay and rebatch both build from it).
    pub fn spec(&self) -> Result<RunSpec, String> {
        RunSpec::builder(self.scenario()?, self.mode, self.clock)
            .plants(self.plants)
            .owners(self.owners.clone())
            .build()
            .map_err(|e| format!("the recorded run cannot be: {e}"))
    }

    fn to_map(&self) -> BTreeMap<String, String> {
        [
            ("run_id", self.run_id.clone()),
            ("scenario", self.scenario_toml.clone()),
            ("scenario_hash", self.scenario_hash.clone()),
            ("mode", self.mode.name().to_string()),
            ("clock", self.clock.name().to_string()),
            ("plants", self.plants.to_string()),
            ("speed", self.speed.to_string()),
            ("version", self.version.clone()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .chain(self.owners.as_ref().map(|o| {
            let pairs: Vec<String> = o.iter().map(|(v, p)| format!("{v}={p}")).collect();
            ("owners".to_string(), pairs.join(","))
        }))
        .collect()
    }

    fn from_map(map: &BTreeMap<String, String>) -> Result<RunHeader, String> {
        let get = |k: &str| {
            map.get(k)
                .cloned()
                .ok_or_else(|| format!("the {RUN_METADATA} metadata has no `{k}`"))
        };
        let bad = |k: &str, e: String| format!("the {RUN_METADATA} metadata's `{k}`: {e}");
        Ok(RunHeader {
            run_id: get("run_id")?,
            scenario_toml: get("scenario")?,
            scenario_hash: get("scenario_hash")?,
            mode: get("mode")?.parse().map_err(|e| bad("mode", e))?,
            clock: get("clock")?.parse().map_err(|e| bad("clock", e))?,
            plants: get("plants")?
                .parse()
                .map_err(|e: std::num::ParseIntError| bad("plants", e.to_string()))?,
            speed: get("speed")?
                .parse()
                .map_err(|e: std::num::ParseFloatError| bad("speed", e.to_string()))?,
            version: get("version")?,
            owners: match map.get("owners") {
                None => None,
                Some(text) => Some(parse_owners(text).ok_or_else(|| {
                    bad("owners", format!("`{text}` is not a list of vehicle=plant"))
                })?),
            },
        })
    }

    /// The scenario, checked against its recorded hash.
    pub fn scenario(&self) -> Result<Scenario, String> {
        let s = Scenario::from_toml(&self.scenario_toml)
            .map_err(|e| format!("the recorded scenario does not load: {e}"))?;
        if s.hash() != self.scenario_hash {
            return Err(format!(
                "the recorded scenario's hash is {}, the recording says {}: the scenario text is damaged",
                s.hash(),
                self.scenario_hash
            ));
        }
        Ok(s)
    }
}

/// `1=0,2=1`: vehicle 1 is plant 0's, vehicle 2 plant 1's (empty: no vehicle).
fn parse_owners(text: &str) -> Option<BTreeMap<VehicleId, PlantId>> {
    if text.is_empty() {
        return Some(BTreeMap::new());
    }
    text.split(',')
        .map(|pair| {
            let (v, p) = pair.split_once('=')?;
            Some((v.parse().ok()?, p.parse().ok()?))
        })
        .collect()
}

/// `vehicle/3`, `plant/0`, `coordinator/0`: a member as recordings name it (as its keys do).
/// A member as a recording names it (its key form, `vehicle/3`).
pub fn member_name(m: Member) -> String {
    KeyName(m).to_string()
}

/// The member a recording's `member` or `sender` text names, if it is one.
pub fn parse_member(s: &str) -> Option<Member> {
    s.parse::<KeyName>().ok().map(|k| k.0)
}

/// The topic of a member's feed.
pub fn feed_topic(m: Member) -> String {
    format!("/mergebed/feed/{}", member_name(m))
}

/// The instant a message is about (every wire message carries one).
pub fn tick_of(m: &Message) -> Tick {
    match m {
        Message::Measurement(x) => x.tick,
        Message::Command(x) => x.tick,
        Message::StateReport(x) => x.tick,
        Message::NeighbourUpdate(x) => x.tick,
        Message::Index(x) => x.tick,
        Message::Sync(
            Sync::Instant { tick, .. }
            | Sync::Go { tick, .. }
            | Sync::Decided { tick, .. }
            | Sync::Done { tick, .. }
            | Sync::End { tick },
        ) => *tick,
        Message::ControlQuery(x) => x.tick,
        Message::ControlReply(x) => x.tick,
        Message::Sensed(x) => x.tick,
    }
}

/// The schema a wire channel carries.
fn wire_schema(c: Channel) -> (&'static str, &'static str) {
    match c {
        Channel::Measurement => (
            "mergebed.Measurement",
            "u16 version, u32 kind=0, vehicle u32, road u32 (0 main, 1 merge), tick u64, t f64, x f64, v f64, departed u8, stamp_us u64 (PROTOCOL.md)",
        ),
        Channel::Command => (
            "mergebed.Command",
            "u16 version, u32 kind=1, vehicle u32, tick u64, u f64, stamp_us u64 (PROTOCOL.md)",
        ),
        Channel::State => (
            "mergebed.StateReport",
            "u16 version, u32 kind=2, vehicle u32, tick u64, seq u32, t f64, x f64, v f64 (PROTOCOL.md)",
        ),
        Channel::Neighbour => (
            "mergebed.NeighbourUpdate",
            "u16 version, u32 kind=3, to u32, about u32, relation u32 (0 leader, 1 merge), tick u64, seq u32, t f64, x f64, v f64 (PROTOCOL.md)",
        ),
        Channel::Index => (
            "mergebed.IndexUpdate",
            "u16 version, u32 kind=4, vehicle u32, tick u64, index i32, leader Option<u32>, merge Option<u32> (PROTOCOL.md)",
        ),
        Channel::Sync => (
            "mergebed.Sync",
            "u16 version, u32 kind=5, u32 sub-kind (0 Instant, 1 Go, 2 Decided, 3 Done, 4 End), then its fields (PROTOCOL.md)",
        ),
        Channel::Sensor => (
            "mergebed.Sensed",
            "u16 version, u32 kind=8, vehicle u32, tick u64, ahead Option<(gap f64, v f64)>, beside Option<(gap f64, v f64)> (PROTOCOL.md)",
        ),
        Channel::Control => (
            "mergebed.Control",
            "u16 version, u32 kind=6 (ControlQuery: vehicle u32, decision u32, tick u64, body string, brief u8) or 7 (ControlReply: vehicle u32, decision u32, tick u64, outcome u32 (0 Reply bytes, 1 NoController, 2 Late, 3 Error string, 4 TooLarge u64)) (PROTOCOL.md)",
        ),
    }
}

/// A decoded channel's schema (see [`super::views`]).
#[derive(Debug, Clone)]
pub struct ViewSchema {
    pub name: String,
    pub encoding: String,
    pub data: Cow<'static, [u8]>,
    pub message_encoding: String,
}

fn mcap_err(path: &Path) -> impl Fn(mcap::McapError) -> String + '_ {
    move |e| format!("recording {}: {e}", path.display())
}

/// Per member: where its feed and outputs stand.
struct MemberState {
    feed_channel: u16,
    next_seq: u64,
    next_output: u32,
    /// The latest instant this member has seen, ns (the log time of its next feed entry).
    log_ns: u64,
}

/// Writes one recording.
pub struct Writer {
    path: PathBuf,
    w: mcap::Writer<BufWriter<File>>,
    keys: Keys,
    dt: f64,
    schemas: HashMap<String, u16>,
    /// (topic, sender) -> channel id and its next sequence number.
    channels: HashMap<(String, String), (u16, u32)>,
    members: HashMap<Member, MemberState>,
}

impl Writer {
    /// Creates `path` (replacing a file there) for a run whose tick lasts `dt` seconds.
    pub fn create(path: &Path, header: &RunHeader, dt: f64) -> Result<Writer, String> {
        Writer::create_chunked(path, header, dt, DEFAULT_CHUNK)
    }

    /// [`Writer::create`] with chunks of about `chunk` bytes: a process killed before it closes
    /// its file loses the chunk it was writing, so a process's own recording uses small ones.
    pub fn create_chunked(
        path: &Path,
        header: &RunHeader,
        dt: f64,
        chunk: u64,
    ) -> Result<Writer, String> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
        let file = File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let options = mcap::WriteOptions::new()
            .chunk_size(Some(chunk))
            .compression(None)
            .profile("")
            .library(format!("mergebed {}", env!("CARGO_PKG_VERSION")));
        let mut w = options
            .create(BufWriter::new(file))
            .map_err(mcap_err(path))?;
        w.write_metadata(&mcap::records::Metadata {
            name: RUN_METADATA.to_string(),
            metadata: header.to_map(),
        })
        .map_err(mcap_err(path))?;
        Ok(Writer {
            path: path.to_path_buf(),
            w,
            keys: Keys::new(&header.run_id),
            dt,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            members: HashMap::new(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn ns(&self, tick: Tick) -> u64 {
        (tick as f64 * self.dt * 1e9).round() as u64
    }

    fn schema(&mut self, name: &str, encoding: &str, data: &[u8]) -> Result<u16, String> {
        if let Some(id) = self.schemas.get(name) {
            return Ok(*id);
        }
        let id = self
            .w
            .add_schema(name, encoding, data)
            .map_err(mcap_err(&self.path))?;
        self.schemas.insert(name.to_string(), id);
        Ok(id)
    }

    fn channel(
        &mut self,
        topic: &str,
        owner: &str,
        schema: u16,
        encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<u16, String> {
        let key = (topic.to_string(), owner.to_string());
        if let Some((id, _)) = self.channels.get(&key) {
            return Ok(*id);
        }
        let id = self
            .w
            .add_channel(schema, topic, encoding, metadata)
            .map_err(mcap_err(&self.path))?;
        self.channels.insert(key, (id, 0));
        Ok(id)
    }

    fn write(
        &mut self,
        channel: u16,
        sequence: u32,
        log_ns: u64,
        data: &[u8],
    ) -> Result<(), String> {
        self.w
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence,
                    log_time: log_ns,
                    publish_time: log_ns,
                },
                data,
            )
            .map_err(mcap_err(&self.path))
    }

    /// Declares a member (its feed channel); a plant names the vehicles it owns.
    pub fn member(&mut self, member: Member, vehicles: Option<&[VehicleId]>) -> Result<(), String> {
        if self.members.contains_key(&member) {
            return Ok(());
        }
        let schema = self.schema(
            "mergebed.FeedEntry",
            feed::ENCODING,
            feed::SCHEMA.as_bytes(),
        )?;
        let mut meta = BTreeMap::from([
            (KIND.to_string(), "feed".to_string()),
            ("member".to_string(), member_name(member)),
        ]);
        if let Some(v) = vehicles {
            let list: Vec<String> = v.iter().map(|v| v.to_string()).collect();
            meta.insert("vehicles".to_string(), list.join(","));
        }
        let topic = feed_topic(member);
        let id = self.channel(&topic, "", schema, feed::ENCODING, &meta)?;
        self.members.insert(
            member,
            MemberState {
                feed_channel: id,
                next_seq: 0,
                next_output: 0,
                log_ns: 0,
            },
        );
        Ok(())
    }

    /// One call of a member's driver and what it published (in order). `input` is the message
    /// the call handled, when it decoded.
    pub fn call(
        &mut self,
        member: Member,
        call: feed::Call,
        now: Option<u64>,
        input: Option<&Message>,
        outcome: feed::Outcome,
        outputs: &[Message],
    ) -> Result<(), String> {
        let seen = input
            .into_iter()
            .chain(outputs)
            .map(|m| self.ns(tick_of(m)))
            .max();
        let state = self.members.get_mut(&member).ok_or_else(|| {
            format!(
                "recording {}: undeclared member {member}",
                self.path.display()
            )
        })?;
        if let Some(ns) = seen {
            state.log_ns = state.log_ns.max(ns);
        }
        let entry = Entry {
            seq: state.next_seq,
            now_us: now,
            call,
            outcome,
        };
        state.next_seq += 1;
        let (channel, log_ns) = (state.feed_channel, state.log_ns);
        self.write(channel, entry.seq as u32, log_ns, &feed::encode(&entry))?;
        for m in outputs {
            let key = self.keys.of(m);
            self.output(
                member,
                &key,
                Channel::of(m),
                &wire::encode(m),
                self.ns(tick_of(m)),
                None,
            )?;
        }
        Ok(())
    }

    /// One message a member published. `sequence`: its place in the member's output stream
    /// (`None`: the next one).
    pub fn output(
        &mut self,
        sender: Member,
        key: &str,
        channel: Channel,
        bytes: &[u8],
        log_ns: u64,
        sequence: Option<u32>,
    ) -> Result<(), String> {
        let owner = member_name(sender);
        let id = match self.channels.get(&(key.to_string(), owner.clone())) {
            Some((id, _)) => *id,
            None => {
                let (name, text) = wire_schema(channel);
                let schema = self.schema(name, WIRE_ENCODING, text.as_bytes())?;
                let meta = BTreeMap::from([
                    (KIND.to_string(), "wire".to_string()),
                    ("sender".to_string(), owner.clone()),
                    ("channel".to_string(), channel.name().to_string()),
                ]);
                self.channel(key, &owner, schema, WIRE_ENCODING, &meta)?
            }
        };
        let sequence = match sequence {
            Some(s) => s,
            None => {
                let state = self.members.get_mut(&sender).ok_or_else(|| {
                    format!(
                        "recording {}: undeclared member {sender}",
                        self.path.display()
                    )
                })?;
                state.next_output += 1;
                state.next_output - 1
            }
        };
        self.write(id, sequence, log_ns, bytes)
    }

    /// One feed entry copied from another recording (the merge keeps members' numbering).
    pub fn copy_entry(
        &mut self,
        member: Member,
        vehicles: Option<&[VehicleId]>,
        log_ns: u64,
        data: &[u8],
        sequence: u32,
    ) -> Result<(), String> {
        self.member(member, vehicles)?;
        let channel = self.members[&member].feed_channel;
        self.write(channel, sequence, log_ns, data)
    }

    /// One message on a decoded channel.
    pub fn view(
        &mut self,
        topic: &str,
        schema: &ViewSchema,
        log_ns: u64,
        data: &[u8],
    ) -> Result<(), String> {
        let key = (topic.to_string(), String::new());
        if !self.channels.contains_key(&key) {
            let sid = self.schema(&schema.name, &schema.encoding, &schema.data)?;
            let meta = BTreeMap::from([(KIND.to_string(), "view".to_string())]);
            self.channel(topic, "", sid, &schema.message_encoding, &meta)?;
        }
        let slot = self.channels.get_mut(&key).expect("declared above");
        let (id, sequence) = (slot.0, slot.1);
        slot.1 += 1;
        self.write(id, sequence, log_ns, data)
    }

    /// Writes the summary and closes the file.
    pub fn finish(mut self) -> Result<(), String> {
        self.w.finish().map_err(mcap_err(&self.path))?;
        Ok(())
    }
}

/// One message a member published, as recorded.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    pub key: String,
    pub channel: Channel,
    pub bytes: Vec<u8>,
}

/// What a recording holds about one member.
#[derive(Debug, Clone, Default)]
pub struct MemberRecord {
    /// A plant's vehicles, as its feed channel lists them.
    pub vehicles: Option<Vec<VehicleId>>,
    /// Its feed, in order, checked to be gapless.
    pub feed: Vec<Entry>,
    /// Its output stream, in order, checked to be gapless.
    pub outputs: Vec<Output>,
}

/// A recording read back whole.
#[derive(Debug, Clone)]
pub struct Recording {
    pub header: RunHeader,
    pub members: BTreeMap<Member, MemberRecord>,
}

/// Reads and checks a whole recording: it must be a complete MCAP file (magic, footer,
/// summary), every chunk must match its CRC, and every member's feed and output stream must be
/// gapless. Anything else is refused with what is wrong.
pub fn read(path: &Path) -> Result<Recording, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let name = path.display();
    mcap::read::footer(&bytes).map_err(|e| {
        format!("{name} is not a complete MCAP file ({e}): it is truncated (was the writing process killed?) or not a recording")
    })?;
    let summary = mcap::Summary::read(&bytes)
        .map_err(|e| format!("{name}: the MCAP summary is damaged: {e}"))?
        .ok_or_else(|| {
            format!("{name}: the MCAP file has no summary section: it was not closed properly")
        })?;
    let mut header = None;
    for index in summary
        .metadata_indexes
        .iter()
        .filter(|m| m.name == RUN_METADATA)
    {
        let m = mcap::read::metadata(&bytes, index)
            .map_err(|e| format!("{name}: the {RUN_METADATA} metadata is damaged: {e}"))?;
        header = Some(RunHeader::from_map(&m.metadata).map_err(|e| format!("{name}: {e}"))?);
    }
    let header = header.ok_or_else(|| {
        format!("{name} is an MCAP file but not a mergebed recording (no {RUN_METADATA} metadata)")
    })?;
    let mut feeds: BTreeMap<Member, (Option<Vec<VehicleId>>, Vec<Entry>)> = BTreeMap::new();
    let mut outputs: BTreeMap<Member, Vec<(u32, Output)>> = BTreeMap::new();
    let stream = mcap::MessageStream::new_with_options(
        &bytes,
        mcap::read::Options::ValidateChunkCrcs.into(),
    )
    .map_err(|e| format!("{name} is corrupted: {e}"))?;
    for (n, message) in stream.enumerate() {
        let m = message.map_err(|e| format!("{name} is corrupted (at message {n}): {e}"))?;
        let meta = &m.channel.metadata;
        match meta.get(KIND).map(String::as_str) {
            Some("feed") => {
                let member = meta
                    .get("member")
                    .and_then(|s| parse_member(s))
                    .ok_or_else(|| {
                        format!("{name}: feed channel {} names no member", m.channel.topic)
                    })?;
                let entry = feed::decode(&m.data).map_err(|e| {
                    format!(
                        "{name} is corrupted: feed of {member}, message {n}, does not decode: {e}"
                    )
                })?;
                let slot = feeds.entry(member).or_default();
                if slot.0.is_none() {
                    slot.0 = match meta.get("vehicles") {
                        Some(list) if list.is_empty() => Some(Vec::new()),
                        Some(list) => Some(
                            list.split(',')
                                .map(|v| v.parse::<VehicleId>())
                                .collect::<Result<_, _>>()
                                .map_err(|_| {
                                    format!("{name}: feed of {member}: bad vehicle list `{list}`")
                                })?,
                        ),
                        None => None,
                    };
                }
                slot.1.push(entry);
            }
            Some("wire") => {
                let sender = meta
                    .get("sender")
                    .and_then(|s| parse_member(s))
                    .ok_or_else(|| {
                        format!("{name}: wire channel {} names no sender", m.channel.topic)
                    })?;
                let channel = meta
                    .get("channel")
                    .and_then(|c| Channel::ALL.into_iter().find(|x| x.name() == c))
                    .ok_or_else(|| {
                        format!("{name}: wire channel {} names no channel", m.channel.topic)
                    })?;
                outputs.entry(sender).or_default().push((
                    m.sequence,
                    Output {
                        key: m.channel.topic.clone(),
                        channel,
                        bytes: m.data.into_owned(),
                    },
                ));
            }
            _ => {}
        }
    }
    let mut members = BTreeMap::new();
    for (member, (vehicles, mut feed)) in feeds {
        feed.sort_by_key(|e| e.seq);
        if let Some((i, e)) = feed.iter().enumerate().find(|(i, e)| e.seq != *i as u64) {
            return Err(format!(
                "{name}: the feed of {member} has a gap: entry {i} is missing or repeated (found {})",
                e.seq
            ));
        }
        let mut out = outputs.remove(&member).unwrap_or_default();
        out.sort_by_key(|o| o.0);
        if let Some((i, o)) = out.iter().enumerate().find(|(i, o)| o.0 != *i as u32) {
            return Err(format!(
                "{name}: the outputs of {member} have a gap: output {i} is missing or repeated (found {})",
                o.0
            ));
        }
        members.insert(
            member,
            MemberRecord {
                vehicles,
                feed,
                outputs: out.into_iter().map(|(_, o)| o).collect(),
            },
        );
    }
    if let Some(member) = outputs.keys().next() {
        return Err(format!("{name}: {member} has outputs but no feed"));
    }
    Ok(Recording { header, members })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_header_keeps_the_plant_owners() {
        let spec = RunSpec::builder(
            mergebed_common::testing::lab5(),
            Mode::Event,
            Clock::Lockstep,
        )
        .plants(2)
        .build()
        .unwrap();
        let plain = RunHeader::of("r", &spec, 1.0);
        assert_eq!(RunHeader::from_map(&plain.to_map()), Ok(plain.clone()));
        assert!(!plain.to_map().contains_key("owners"));
        let owners: BTreeMap<VehicleId, PlantId> = [(1, 0), (2, 1), (3, 0), (4, 1), (5, 1)].into();
        let fixed = spec
            .to_builder()
            .owners(Some(owners.clone()))
            .build()
            .unwrap();
        let secure = RunHeader::of("r", &fixed, 1.0);
        assert_eq!(secure.to_map()["owners"], "1=0,2=1,3=0,4=1,5=1");
        assert_eq!(RunHeader::from_map(&secure.to_map()), Ok(secure.clone()));
        // And back: the same run.
        let back = secure.spec().unwrap();
        assert_eq!(back.owners(), Some(&owners));
        assert_eq!(
            (back.mode(), back.clock(), back.plants()),
            (Mode::Event, Clock::Lockstep, 2)
        );
        assert_eq!(back.scenario(), spec.scenario());
        let mut bad = secure.to_map();
        bad.insert("owners".into(), "1=0,2".into());
        let err = RunHeader::from_map(&bad).unwrap_err();
        assert!(err.contains("owners"), "{err}");
    }
}
